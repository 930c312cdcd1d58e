"""The renderer against exact ray casting (trimesh + embreex) and against geometry."""

import numpy as np
import pytest
import trimesh

from tooltipnet.errors import TooltipnetError
from tooltipnet.labels import Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import CameraRange, PinholeCamera
from tooltipnet.sim.instrument import Instrument, TipPoint, Visual, builtin_lnd
from tooltipnet.sim.render import PlacedInstrument, Renderer, Scene, create_context
from tooltipnet.sim.scene import SceneConfig, sample_scene

embree = pytest.importorskip("trimesh.ray.ray_pyembree")


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


def ray_cast(scene: Scene):
    """Label, jaw and instance of the first surface hit by the ray through every pixel centre (H, W) each."""
    meshes, labels, jaws, inst = [], [], [], []
    for placed in scene.instruments:
        poses = placed.link_poses_in_camera()
        for v in placed.instrument.visuals:
            m = v.mesh.copy()
            m.apply_transform(poses[v.link])
            meshes.append(m)
            labels += [int(v.part)] * len(m.faces)
            jaws += [int(v.jaw)] * len(m.faces)
            inst += [placed.instance_id] * len(m.faces)
    mesh = trimesh.util.concatenate(meshes)
    w, h = scene.camera.size
    xs, ys = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = scene.camera.ray(np.stack([xs.ravel(), ys.ravel()], 1))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tri = embree.RayMeshIntersector(mesh).intersects_first(np.zeros_like(d), d)
    out = []
    for per_face in (labels, jaws, inst):
        arr = np.asarray(per_face)
        out.append(np.where(tri >= 0, arr[np.maximum(tri, 0)], 0).reshape(h, w))
    return out


def test_label_map_matches_ray_casting_on_sampled_scenes(renderer):
    cfg = SceneConfig(camera=CameraRange(width=160, height=128, focal=(100.0, 300.0)))
    agree, total, instrument_px = 0, 0, 0
    for i in range(6):
        scene = sample_scene(np.random.default_rng([7, i]), cfg)
        result = renderer.render(scene)
        ref_labels, ref_jaws, _ = ray_cast(scene)
        agree += int((result.labels == ref_labels).sum())
        total += ref_labels.size
        instrument_px += int((ref_labels > 0).sum())
        gripper = ref_labels == Part.GRIPPER
        # jaw identity: where both jaws overlap (closed jaws) the two may tie, so compare on a majority only
        if gripper.sum() > 50:
            assert (result.jaws[gripper] == ref_jaws[gripper]).mean() > 0.95
    assert instrument_px > 500  # the test saw the instrument, not only background
    assert agree / total >= 0.999


def test_two_instruments_fill_the_instance_map_like_ray_casting(renderer):
    cam = PinholeCamera(200.0, 200.0, 79.5, 63.5, 160, 128)
    lnd = builtin_lnd()
    a = PlacedInstrument(lnd, [0.2, 0.3, 0.1, 0.6], kin.transform(kin.rotation_about(np.array([0, 1.0, 0]), 1.3),
                                                                  (-0.01, 0.0, 0.07)), instance_id=1)
    b = PlacedInstrument(lnd, [1.0, -0.4, 0.2, 0.0], kin.transform(kin.rotation_about(np.array([0, 1.0, 0]), -1.6),
                                                                   (0.012, 0.003, 0.06)), instance_id=2)
    scene = Scene(cam, [a, b])
    result = renderer.render(scene)
    ref_labels, _, ref_inst = ray_cast(scene)
    assert set(np.unique(result.instances)) == {0, 1, 2}
    assert (result.instances == ref_inst).mean() >= 0.999
    assert (result.labels == ref_labels).mean() >= 0.999
    assert result.tips.shape == (2, 2, 2) and result.tips_3d.shape == (2, 2, 3)


def sphere_instrument(radius: float) -> Instrument:
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    return Instrument("sphere", kin.lnd_chain(), [Visual("shaft", sphere, Part.SHAFT)],
                      (TipPoint("shaft", np.zeros(3)), TipPoint("shaft", np.zeros(3))))


def test_sphere_area_matches_geometry_within_one_percent(renderer):
    r, dist, f = 0.01, 0.1, 600.0
    cam = PinholeCamera(f, f, 159.5, 127.5, 320, 256)
    scene = Scene(cam, [PlacedInstrument(sphere_instrument(r), np.zeros(4), kin.transform(translation=(0, 0, dist)))])
    area = int((renderer.render(scene).labels == Part.SHAFT).sum())
    # a sphere on the optical axis projects to a disc of radius f r / sqrt(d^2 - r^2)
    expected = np.pi * f ** 2 * r ** 2 / (dist ** 2 - r ** 2)
    assert area == pytest.approx(expected, rel=0.01)


def test_projected_point_lands_where_the_rasteriser_draws_it(renderer):
    """A small sphere off-axis: the centroid of its pixels is the projection of its centre (pixel convention)."""
    cam = PinholeCamera(700.0, 650.0, 150.2, 110.7, 320, 256)
    centre = np.array([0.011, -0.007, 0.09])
    scene = Scene(cam, [PlacedInstrument(sphere_instrument(0.002), np.zeros(4), kin.transform(translation=centre))])
    result = renderer.render(scene)
    ys, xs = np.nonzero(result.labels)
    expected = cam.project(centre[None])[0]
    # a sphere's image is an ellipse whose centre lies slightly outward of the projected centre (r/d small here)
    np.testing.assert_allclose([xs.mean(), ys.mean()], expected, atol=0.15)
    np.testing.assert_allclose(result.tips[0, 0], expected, atol=1e-9)


def test_tip_flags_inside_and_hidden(renderer):
    cam = PinholeCamera(500.0, 500.0, 79.5, 63.5, 160, 128)
    lnd = builtin_lnd()
    # jaws open, looking along the yaw pin's normal: both tips visible
    side = kin.transform(kin.rotation_about(np.array([0, 1.0, 0]), np.pi / 2), (0.0, 0.0, 0.08)) @ \
        kin.transform(translation=(0, 0, -0.012))
    open_scene = Scene(cam, [PlacedInstrument(lnd, [0, 0, 0, 1.0], side)])
    res = renderer.render(open_scene)
    assert res.tips_inside.all() and not res.tips_occluded.any()
    # a big sphere between the camera and the tips hides both
    blocker = PlacedInstrument(sphere_instrument(0.01), np.zeros(4), kin.transform(translation=(0, 0, 0.04)),
                               instance_id=2)
    res = renderer.render(Scene(cam, [open_scene.instruments[0], blocker]))
    assert res.tips_occluded[0].all()
    # moved far off to the side: outside the image
    off = kin.transform(translation=(0.2, 0, 0)) @ side
    res = renderer.render(Scene(cam, [PlacedInstrument(lnd, [0, 0, 0, 1.0], off)]))
    assert not res.tips_inside.any()


def test_missing_gl_context_says_how_to_get_one(monkeypatch):
    import moderngl

    def fail(*args, **kwargs):
        raise Exception("eglGetDisplay failed\nmore lines")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(TooltipnetError) as err:
        create_context()
    msg = str(err.value)
    assert "\n" not in msg and "apt-get install libegl1" in msg and "eglGetDisplay failed" in msg
