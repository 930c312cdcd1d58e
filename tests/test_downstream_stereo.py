"""Stereo: calibration readers (SurgPose INI, OpenCV YAML/JSON), triangulation exact and noisy, raw and rectified."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream.calibration import StereoCalibration, read_stereo_calibration, write_stereo_calibration
from tooltipnet.downstream.stereo import (
    STEREO_TIP_COLUMNS,
    pair_instruments,
    project,
    rectification,
    rectify_mask,
    rectify_points,
    triangulate_points,
    triangulate_tips,
)
from tooltipnet.errors import InputError


def _rig(distortion=True) -> StereoCalibration:
    """A da Vinci-like endoscope: 1400x986, f ~ 1100 px, 4.5 mm baseline, a slight toe-in and lens distortion."""
    k1 = np.array([[1100.0, 0, 690.0], [0, 1098.0, 500.0], [0, 0, 1]])
    k2 = np.array([[1105.0, 0, 705.0], [0, 1102.0, 495.0], [0, 0, 1]])
    d1 = np.array([-0.25, 0.12, 0.001, -0.0008, 0.0]) if distortion else np.zeros(5)
    d2 = np.array([-0.24, 0.10, -0.0005, 0.0007, 0.0]) if distortion else np.zeros(5)
    import cv2

    r = cv2.Rodrigues(np.array([0.004, -0.02, 0.002]))[0]
    t = np.array([-4.5, 0.05, 0.1])
    return StereoCalibration(k1, d1, k2, d2, r, t, (1400, 986))


def _points(n=20, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(40, 140, n)
    return np.stack([rng.uniform(-0.25, 0.25, n) * z, rng.uniform(-0.2, 0.2, n) * z, z], axis=1)


def test_triangulation_recovers_exact_points_raw_and_rectified():
    calib, pts = _rig(), _points()
    left, right = project(calib, pts, "left"), project(calib, pts, "right")
    tri = triangulate_points(calib, left, right)
    np.testing.assert_allclose(tri.points, pts, atol=1e-5)
    assert tri.reprojection_error.max() < 1e-5
    rect = rectification(calib)
    lr, rr = rectify_points(calib, left, right, rect)
    np.testing.assert_allclose(lr[:, 1], rr[:, 1], atol=1e-6)  # rectified: one row per 3D point
    tri_r = triangulate_points(calib, lr, rr, rectified=True, rect=rect)
    np.testing.assert_allclose(tri_r.points, pts, atol=1e-5)


def test_refinement_beats_linear_under_noise_and_error_grows_with_noise():
    calib, pts = _rig(), _points(200, seed=1)
    left, right = project(calib, pts, "left"), project(calib, pts, "right")
    rng = np.random.default_rng(2)
    errors = []
    for sigma in (0.5, 2.0):
        nl, nr = left + rng.normal(0, sigma, left.shape), right + rng.normal(0, sigma, right.shape)
        tri = triangulate_points(calib, nl, nr)
        err = np.linalg.norm(tri.points - pts, axis=1)
        errors.append(np.median(err))
        # Depth error of a stereo pair: about Z^2 sigma sqrt(2) / (f b); the median error is of that order.
        expected = np.median(pts[:, 2] ** 2 * sigma * np.sqrt(2) / (1100 * 4.5))
        assert 0.2 * expected < np.median(err) < 2.0 * expected
        # Reprojection error reflects the pixel noise (one residual dof per point: ~ sigma / sqrt(2) RMS).
        assert 0.2 * sigma < np.median(tri.reprojection_error) < 1.5 * sigma
    assert errors[1] > 2.5 * errors[0]


def test_missing_or_behind_camera_gives_nan():
    calib, pts = _rig(False), _points(3)
    left, right = project(calib, pts, "left"), project(calib, pts, "right")
    left[1] = np.nan
    right[2, 0] = left[2, 0] + 40  # negative disparity: the point would be behind the cameras
    tri = triangulate_points(calib, left, right)
    assert np.isfinite(tri.points[0]).all()
    assert np.isnan(tri.points[1]).all() and np.isnan(tri.reprojection_left[1])
    assert np.isnan(tri.points[2]).all()


def test_tip_pairing_across_views():
    calib = _rig()
    tips = np.array([[3.0, 2.0, 80.0], [5.0, 9.0, 82.0]])  # jaws apart mostly vertically
    left, right = project(calib, tips, "left"), project(calib, tips, "right")
    res = triangulate_tips(calib, left, right[::-1])
    assert res.right_swapped
    np.testing.assert_allclose(res.points, tips, atol=1e-4)
    # Jaws apart along the epipolar lines: both pairings fit the geometry, the 3D separation decides.
    tips = np.array([[3.0, 2.0, 80.0], [12.0, 2.0, 80.5]])
    left, right = project(calib, tips, "left"), project(calib, tips, "right")
    res = triangulate_tips(calib, left, right[::-1])
    np.testing.assert_allclose(res.points, tips, atol=1e-4)


def test_two_instruments_pair_across_views_by_their_tips_and_part_centres():
    calib = _rig()
    right_centre = -calib.R.T @ calib.T  # the right camera's centre in the left camera frame
    a = np.array([[3.0, 2.0, 80.0], [5.0, 9.0, 82.0]])
    b = 1.3 * a + 0.4 * right_centre  # on the epipolar planes of a's tips: the tips alone fit either pairing
    centres = {"a": np.array([[10.0, 5.0, 90.0], [14.0, 7.0, 100.0]]),  # gripper, wrist
               "b": np.array([[-20.0, -15.0, 95.0], [-25.0, -18.0, 105.0]])}
    c = np.array([[0.0, 20.0, 80.0], [2.0, 22.0, 80.0]])  # seen in the left view only
    d = np.array([[0.0, -20.0, 70.0], [2.0, -22.0, 70.0]])  # seen in the right view only
    wrong = triangulate_tips(calib, project(calib, a, "left"), project(calib, b, "right"))
    assert wrong.reprojection_error.max() < 0.05  # a's left tips with b's right ones triangulate as well
    left_tips = [project(calib, a, "left"), project(calib, b, "left"), project(calib, c, "left")]
    right_tips = [project(calib, b, "right"), project(calib, d, "right"), project(calib, a, "right")]
    none = np.full((2, 2), np.nan)
    left_centres = [project(calib, centres["a"], "left"), project(calib, centres["b"], "left"), none]
    right_centres = [project(calib, centres["b"], "right"), none, project(calib, centres["a"], "right")]
    pairs = pair_instruments(calib, left_tips, right_tips, left_centres, right_centres)
    assert [(p.left_index, p.right_index) for p in pairs] == [(0, 2), (1, 0), (2, None), (None, 1)]
    np.testing.assert_allclose(pairs[0].tips.points, a, atol=1e-3)
    np.testing.assert_allclose(pairs[1].tips.points, b, atol=1e-3)
    assert pairs[0].pairing_error_px < 0.05 and pairs[2].tips is None and np.isnan(pairs[3].pairing_error_px)
    with pytest.raises(InputError, match="3 left instruments but 2 sets of left part centres"):
        pair_instruments(calib, left_tips, right_tips, left_centres[:2], right_centres)


def test_rectify_mask_moves_a_blob_onto_the_rectified_point():
    calib = _rig()
    pt = np.array([[2.0, -1.0, 60.0]])
    left = project(calib, pt, "left")[0]
    mask = np.zeros((986, 1400), np.uint8)
    x, y = np.round(left).astype(int)
    mask[y - 3:y + 4, x - 3:x + 4] = 3
    rect = rectification(calib)
    out = rectify_mask(calib, mask, "left", rect)
    assert set(np.unique(out)) <= {0, 3}
    ys, xs = np.nonzero(out == 3)
    lr, _ = rectify_points(calib, left[None], project(calib, pt, "right"), rect)
    assert abs(xs.mean() - lr[0, 0]) < 1.0 and abs(ys.mean() - lr[0, 1]) < 1.0


INI = """[StereoLeft]
res_x = 1400
res_y = 986
fc_x = 1100.0
fc_y = 1098.0
cc_x = 690.0
cc_y = 500.0
kc_0 = -0.25
kc_1 = 0.12
kc_2 = 0.001
kc_3 = -0.0008
kc_4 = 0.0
kc_5 = 0.0
kc_6 = 0.0
kc_7 = 0.0

[StereoRight]
res_x = 1400
res_y = 986
fc_x = 1105.0
fc_y = 1102.0
cc_x = 705.0
cc_y = 495.0
kc_0 = -0.24
kc_1 = 0.10
kc_2 = -0.0005
kc_3 = 0.0007
kc_4 = 0.0
R_0 = 1.0
R_1 = 0.0
R_2 = 0.0
R_3 = 0.0
R_4 = 1.0
R_5 = 0.0
R_6 = 0.0
R_7 = 0.0
R_8 = 1.0
T_0 = -4.5
T_1 = 0.05
T_2 = 0.1
"""


def test_read_surgpose_ini(tmp_path):
    path = tmp_path / "StereoCalibrationDVRK.ini"
    path.write_text(INI)
    c = read_stereo_calibration(path)
    assert c.image_size == (1400, 986)
    assert c.K1[0, 0] == 1100.0 and c.K1[1, 2] == 500.0 and c.K2[0, 2] == 705.0
    np.testing.assert_allclose(c.D1, [-0.25, 0.12, 0.001, -0.0008, 0.0])
    np.testing.assert_allclose(c.T, [-4.5, 0.05, 0.1])
    assert c.baseline == pytest.approx(np.sqrt(4.5**2 + 0.05**2 + 0.1**2))


@pytest.mark.parametrize("drop,message", [
    ("T_1", r"missing key T_1 in \[StereoRight\]"),
    ("fc_x", r"missing key fc_x in \[StereoLeft\]"),
])
def test_ini_missing_key_is_named(tmp_path, drop, message):
    lines = INI.splitlines()
    first = next(i for i, l in enumerate(lines) if l.startswith(drop + " "))
    del lines[first]
    path = tmp_path / "calib.ini"
    path.write_text("\n".join(lines))
    with pytest.raises(InputError, match=message):
        read_stereo_calibration(path)


def test_opencv_yaml_round_trip_and_handwritten(tmp_path):
    calib = _rig()
    write_stereo_calibration(tmp_path / "stereo.yaml", calib)
    back = read_stereo_calibration(tmp_path / "stereo.yaml")
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(back, key), getattr(calib, key), atol=1e-12)
    assert back.image_size == (1400, 986)
    (tmp_path / "hand.yml").write_text(
        "%YAML:1.0\n---\n"
        "M1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 800., 0., 320., 0., 800., 256., 0., 0., 1. ]\n"
        "D1: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n"
        "M2: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 800., 0., 320., 0., 800., 256., 0., 0., 1. ]\n"
        "D2: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n"
        "R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n"
    )
    with pytest.raises(InputError, match=r"missing key T \(translation left -> right\)"):
        read_stereo_calibration(tmp_path / "hand.yml")


def test_plain_json_calibration_and_resize(tmp_path):
    calib = _rig()
    (tmp_path / "c.json").write_text(json.dumps(calib.to_dict()))
    back = read_stereo_calibration(tmp_path / "c.json")
    np.testing.assert_allclose(back.K2, calib.K2)
    # Masks at 640x512 instead of 1400x986: projecting with the resized calibration equals resizing the pixels.
    from tooltipnet.coords import resize_points

    small = back.resized((640, 512))
    pts = _points(5)
    np.testing.assert_allclose(project(small, pts, "right"),
                               resize_points(project(calib, pts, "right"), (1400, 986), (640, 512)), atol=1e-9)
    bad = calib.to_dict()
    del bad["K2"]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="missing key K2"):
        read_stereo_calibration(tmp_path / "bad.json")


def test_cli_triangulate_tips_csv(tmp_path):
    calib = _rig()
    write_stereo_calibration(tmp_path / "StereoCalibrationDVRK.ini", calib)
    tips = np.array([[[3.0, 2.0, 80.0], [5.0, 9.0, 82.0]], [[-4.0, 1.0, 60.0], [-1.0, 6.0, 61.0]]])
    lines = ["frame," + ",".join(STEREO_TIP_COLUMNS)]
    for f, t in enumerate(tips):
        lp, rp = project(calib, t, "left"), project(calib, t, "right")
        cells = [*lp.ravel(), *rp.ravel()]
        lines.append(f"{f}," + ",".join(f"{v:.6f}" for v in cells))
    lines.append("2," + ",".join([""] * 4 + ["100"] * 4))  # no tip in the left view
    (tmp_path / "tips.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "tips3d.csv"
    r = CliRunner().invoke(app, ["triangulate", str(tmp_path / "StereoCalibrationDVRK.ini"),
                                 "--tips", str(tmp_path / "tips.csv"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    import csv

    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 6
    got = np.array([[float(r[c]) for c in ("x_mm", "y_mm", "z_mm")] for r in rows[:4]]).reshape(2, 2, 3)
    np.testing.assert_allclose(got, tips, atol=1e-3)
    assert rows[4]["z_mm"] == "" and rows[5]["z_mm"] == ""
    assert float(rows[0]["reprojection_left_px"]) < 1e-3


def test_cli_triangulate_missing_key_error(tmp_path):
    (tmp_path / "c.ini").write_text(INI.replace("cc_y = 495.0\n", ""))
    (tmp_path / "tips.csv").write_text("frame," + ",".join(STEREO_TIP_COLUMNS) + "\n")
    r = CliRunner().invoke(app, ["triangulate", str(tmp_path / "c.ini"), "--tips", str(tmp_path / "tips.csv"),
                                 "--out", str(tmp_path / "o.csv")])
    assert r.exit_code == 2
    assert "error:" in r.output and r"missing key cc_y in [StereoRight]" in r.output
    assert not (tmp_path / "o.csv").exists()


def test_transposed_rotation_option(tmp_path):
    calib = _rig()
    write_stereo_calibration(tmp_path / "c.ini", calib)
    np.testing.assert_allclose(read_stereo_calibration(tmp_path / "c.ini", transpose_rotation=True).R, calib.R.T)
    # Read the wrong way, the same pixels no longer meet: the reprojection error says so.
    pts = _points(10)
    left, right = project(calib, pts, "left"), project(calib, pts, "right")
    wrong = read_stereo_calibration(tmp_path / "c.ini", transpose_rotation=True)
    assert np.nanmedian(triangulate_points(wrong, left, right).reprojection_error) > 1.0


def test_cli_triangulate_fill_hidden_puts_back_a_jaw_hidden_in_one_view(tmp_path):
    import csv

    calib = _rig(distortion=False)
    write_stereo_calibration(tmp_path / "StereoCalibrationDVRK.ini", calib)
    t = np.arange(30, dtype=float)
    middle = np.stack([2.0 + 0.2 * t, 1.0 + 0.1 * t, 80.0 + 0.1 * t], axis=1)
    half = np.stack([4.0 * np.cos(0.02 * t), 4.0 * np.sin(0.02 * t), np.zeros_like(t)], axis=1)
    tips = np.stack([middle - half, middle + half], axis=1)  # (30, 2, 3) mm, jaws 8 mm apart
    lines = ["frame," + ",".join(STEREO_TIP_COLUMNS)]
    for f, tip in enumerate(tips):
        lp, rp = project(calib, tip, "left"), project(calib, tip, "right")
        if 10 <= f < 16:
            lp = np.stack([lp[0], lp[0]])  # the left view sees jaw 1 only, and answers it twice
        lines.append(f"left_{f:04d}," + ",".join(f"{v:.6f}" for v in [*lp.ravel(), *rp.ravel()]))
    (tmp_path / "tips.csv").write_text("\n".join(lines) + "\n")
    errors = {}
    for extra in ([], ["--fill-hidden"]):
        out = tmp_path / f"tips3d{len(extra)}.csv"
        r = CliRunner().invoke(app, ["triangulate", str(tmp_path / "StereoCalibrationDVRK.ini"), "--tips",
                                     str(tmp_path / "tips.csv"), "--out", str(out), *extra])
        assert r.exit_code == 0, r.output
        rows = list(csv.DictReader(out.open()))
        got = np.array([[float(row[c] or "nan") for c in ("x_mm", "y_mm", "z_mm")] for row in rows]).reshape(30, 2, 3)
        direct = np.linalg.norm(got - tips, axis=-1).mean(axis=1)
        swapped = np.linalg.norm(got[:, ::-1] - tips, axis=-1).mean(axis=1)
        errors[bool(extra)] = np.nan_to_num(np.fmin(direct, swapped), nan=np.inf)
        flagged = sorted({int(row["frame"][5:]) for row in rows if row["inferred"] == "1"})
        assert flagged == (list(range(10, 16)) if extra else [])
    assert errors[False][10:16].min() > 2.0  # a left tip on the wrong jaw breaks (or loses) that tip's 3D point
    assert errors[True][10:16].max() < 0.5 and np.allclose(errors[True][:10], errors[False][:10])
    assert "a hidden tip put back in 6 frames" in " ".join(r.output.split())  # rich wraps the line
