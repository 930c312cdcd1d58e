import numpy as np
import pytest

from tooltipnet.coords import inside_image
from tooltipnet.errors import InputError
from tooltipnet.sim.camera import CameraRange, PinholeCamera, sample_camera


def test_known_points_project_to_known_pixels():
    cam = PinholeCamera(800.0, 780.0, 319.5, 255.5)
    pts = np.array([[0.0, 0.0, 0.1], [0.01, -0.02, 0.1], [-0.05, 0.05, 0.5], [0.0, 0.0, -0.1]])
    uv = cam.project(pts)
    np.testing.assert_allclose(uv[0], [319.5, 255.5])  # the optical axis hits the image centre (pixel convention)
    np.testing.assert_allclose(uv[1], [319.5 + 80.0, 255.5 - 156.0])
    np.testing.assert_allclose(uv[2], [319.5 - 80.0, 255.5 + 78.0])
    assert np.isnan(uv[3]).all()  # behind the camera


def test_ray_inverts_project():
    cam = PinholeCamera(612.0, 600.0, 300.0, 270.0)
    px = np.array([[0.0, 0.0], [639.0, 511.0], [12.25, 400.75]])
    np.testing.assert_allclose(cam.project(cam.ray(px) * 0.07), px, atol=1e-9)


def test_sampled_intrinsics_stay_in_range():
    rng = np.random.default_rng(0)
    r = CameraRange()
    cams = [sample_camera(rng, r) for _ in range(500)]
    fx = np.array([c.fx for c in cams])
    assert fx.min() >= 400 and fx.max() <= 1200 and fx.min() < 450 and fx.max() > 1100
    centres = np.array([[c.cx, c.cy] for c in cams])
    assert inside_image(centres, (640, 512)).all()
    assert all(c.size == (640, 512) for c in cams)


def test_bad_intrinsics_are_refused():
    with pytest.raises(InputError):
        PinholeCamera(-1.0, 500.0, 0, 0)
    with pytest.raises(InputError):
        CameraRange(focal=(900.0, 400.0))
