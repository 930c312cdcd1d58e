"""Simulated sequences and stereo pairs: smooth motion, ground truth that matches the masks, known 3D tips."""

import numpy as np
import pytest

from tooltipnet.downstream.stereo import triangulate_tips
from tooltipnet.downstream.tracking import count_swaps, track_masks
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.labels import Jaw, Part
from tooltipnet.prediction import TipPrediction
from tooltipnet.sim.sequences import SequenceConfig, default_camera, render_sequence, write_sequence
from tooltipnet.sim.stereo import endoscope_rig, sample_stereo


@pytest.fixture(scope="module")
def sequence():
    return render_sequence(np.random.default_rng(0), SequenceConfig(n_frames=40), camera=default_camera(200, 160, 260))


def test_sequence_is_smooth_and_tips_sit_on_their_jaws(sequence):
    assert sequence.labels.shape == (40, 160, 200)
    step = np.linalg.norm(np.diff(sequence.tips, axis=0), axis=-1)
    assert step.max() < 6.0  # px per frame at 30 fps: smooth motion, no jumps
    accel = np.linalg.norm(np.diff(sequence.tips, n=2, axis=0), axis=-1)
    assert accel.max() < 1.0
    assert sequence.tips_inside.mean() > 0.9
    # Each visible, unoccluded tip lies on (or a pixel from) its own jaw in the rendered jaw map.
    for k in range(0, 40, 5):
        for t in range(2):
            if not sequence.tips_inside[k, t] or sequence.tips_occluded[k, t]:
                continue
            x, y = np.round(sequence.tips[k, t]).astype(int)
            window = sequence.jaws[k, max(0, y - 2):y + 3, max(0, x - 2):x + 3]
            assert (window == Jaw.JAW1 + t).any()
    assert (sequence.labels == Part.GRIPPER).any(axis=(1, 2)).all()


def test_noisy_detector_on_a_sequence_tracks_without_swaps(sequence):
    rng = np.random.default_rng(1)

    def detector(labels, k=iter(range(len(sequence)))):
        tips = sequence.tips[next(k)] + rng.normal(0, 1.5, (2, 2))
        return TipPrediction(tips[::-1] if rng.random() < 0.5 else tips)

    (tr,), _ = track_masks(sequence.frames(), detector)
    assert count_swaps(tr.tips, sequence.tips) == 0
    assert np.nanmean(frame_rmse(tr.tips, sequence.tips)) < np.nanmean(frame_rmse(tr.associated, sequence.tips))


def test_write_sequence(tmp_path, sequence):
    from tooltipnet.io.masks import read_mask

    out = write_sequence(tmp_path / "seq", sequence)
    assert len(list((out / "masks").glob("*.png"))) == 40
    np.testing.assert_array_equal(read_mask(out / "masks" / "000007.png"), sequence.labels[7])
    assert len((out / "ground_truth.csv").read_text().splitlines()) == 81


@pytest.mark.parametrize("toe_in", [0.0, 3.0])
def test_stereo_pair_triangulates_to_the_known_tips(toe_in):
    rig = endoscope_rig(baseline=0.0045, toe_in_deg=toe_in, camera=default_camera(200, 160, 260))
    assert rig.baseline == pytest.approx(0.0045)
    sample = sample_stereo(np.random.default_rng(2), rig)
    # The same point appears further left in the right view (positive disparity) on a parallel rig.
    if toe_in == 0.0:
        assert (sample.left_tips[:, 0] > sample.right_tips[:, 0]).all()
        np.testing.assert_allclose(sample.left_tips[:, 1], sample.right_tips[:, 1], atol=1e-9)
    res = triangulate_tips(rig.calibration(), sample.left_tips, sample.right_tips)
    np.testing.assert_allclose(res.points, sample.tips_3d_mm, atol=1e-6)
    assert 30 < sample.tips_3d_mm[:, 2].min() < 130


def test_cli_triangulate_stereo_masks(tmp_path):
    import csv

    from typer.testing import CliRunner

    from tooltipnet.cli import app
    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.io.masks import write_mask

    rig = endoscope_rig(camera=default_camera(320, 256, 400))
    sample = sample_stereo(np.random.default_rng(5), rig)
    write_mask(tmp_path / "left.png", sample.left_labels)
    write_mask(tmp_path / "right.png", sample.right_labels)
    write_stereo_calibration(tmp_path / "StereoCalibrationDVRK.ini", rig.calibration())
    out = tmp_path / "tips3d.csv"
    r = CliRunner().invoke(app, ["triangulate", str(tmp_path / "StereoCalibrationDVRK.ini"), "--left",
                                 str(tmp_path / "left.png"), "--right", str(tmp_path / "right.png"),
                                 "--method", "svd", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert [row["tip"] for row in rows] == ["1", "2"]
    z = np.array([float(row["z_mm"]) if row["z_mm"] else np.nan for row in rows])
    # The SVD tips are a few pixels off (or, in one view here, far off: that tip has no consistent 3D point and
    # stays empty); at 4.5 mm baseline the triangulated depth stays close to the truth.
    assert np.isfinite(z).any()
    assert np.all(np.abs(z[np.isfinite(z)] - sample.tips_3d_mm[:, 2].mean()) < 0.2 * sample.tips_3d_mm[:, 2].mean())
    assert all(row["reprojection_left_px"] == "" for row, zz in zip(rows, z) if not np.isfinite(zz))


def test_cli_simulate_stereo_then_triangulate_tips(tmp_path):
    import csv

    from typer.testing import CliRunner

    from tooltipnet.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["simulate-stereo", str(tmp_path / "st"), "--pairs", "2", "--size", "200x160",
                            "--focal", "260", "--baseline-mm", "5"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "st" / "left").glob("*.png"))) == 2
    r = runner.invoke(app, ["triangulate", str(tmp_path / "st" / "StereoCalibrationDVRK.ini"), "--tips",
                            str(tmp_path / "st" / "tips.csv"), "-o", str(tmp_path / "out.csv")])
    assert r.exit_code == 0, r.output
    got = [[float(row[c]) for c in ("x_mm", "y_mm", "z_mm")] for row in csv.DictReader((tmp_path / "out.csv").open())]
    true = [[float(row[c]) for c in ("x_mm", "y_mm", "z_mm")]
            for row in csv.DictReader((tmp_path / "st" / "tips_3d.csv").open())]
    np.testing.assert_allclose(got, true, atol=2e-3)  # 4-decimal pixels in tips.csv


def test_cli_simulate_sequence_bad_size():
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    r = CliRunner().invoke(app, ["simulate-sequence", "/tmp/never-written", "--size", "640by512"])
    assert r.exit_code == 2 and "--size '640by512': write it as WxH" in r.output
