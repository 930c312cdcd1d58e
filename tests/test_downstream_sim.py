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


def test_triangulate_leaves_out_a_pair_it_cannot_read_and_triangulates_the_rest(tmp_path):
    import csv

    from typer.testing import CliRunner

    from tooltipnet.cli import app

    runner = CliRunner()
    st = tmp_path / "st"
    r = runner.invoke(app, ["simulate-stereo", str(st), "--pairs", "3", "--size", "200x160", "--focal", "260",
                            "--no-progress"])
    assert r.exit_code == 0, r.output
    broken = sorted((st / "right").iterdir())[1]
    broken.write_bytes(broken.read_bytes()[:120])
    base = ["triangulate", str(st / "StereoCalibrationDVRK.ini"), "--left", str(st / "left"), "--right",
            str(st / "right"), "--method", "svd", "--no-progress"]
    r = runner.invoke(app, [*base, "-o", str(tmp_path / "out.csv")])
    assert r.exit_code == 0, r.output
    assert f"warning: {broken}: not a readable image" in r.output and "frame 000001 left out" in r.output
    assert "2 frame(s)" in r.output
    assert {row["frame"] for row in csv.DictReader((tmp_path / "out.csv").open())} == {"000000", "000002"}
    strict = runner.invoke(app, [*base, "-o", str(tmp_path / "strict.csv"), "--strict"])
    assert strict.exit_code == 2 and not (tmp_path / "strict.csv").exists()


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


def test_cli_simulate_stereo_two_instruments_then_triangulate_by_their_palette(tmp_path):
    import csv

    from typer.testing import CliRunner

    from tooltipnet.cli import app

    runner = CliRunner()
    st = tmp_path / "st"
    r = runner.invoke(app, ["simulate-stereo", str(st), "--pairs", "2", "--size", "320x256", "--focal", "400",
                            "--instruments", "2", "--seed", "4"])
    assert r.exit_code == 0, r.output
    assert "psm3" in (st / "palette.yaml").read_text()
    r = runner.invoke(app, ["triangulate", str(st / "StereoCalibrationDVRK.ini"), "--left", str(st / "left"),
                            "--right", str(st / "right"), "--palette", str(st / "palette.yaml"), "-o",
                            str(tmp_path / "out.csv")])
    assert r.exit_code == 0, r.output
    assert "(2 instruments: psm1, psm3)" in r.output

    def grasp_points(path):  # (instrument, frame) -> the mean of its two tips, mm
        points = {}
        for row in csv.DictReader(path.open()):
            points.setdefault((row["instrument"], row["frame"]), []).append(
                [float(row[c]) for c in ("x_mm", "y_mm", "z_mm")])
        return {key: np.mean(value, axis=0) for key, value in points.items()}

    got, true = grasp_points(tmp_path / "out.csv"), grasp_points(st / "tips_3d.csv")
    assert sorted(got) == sorted(true) == [(i, f) for i in ("1", "2") for f in ("000000", "000001")]
    # the bundled model's tips, triangulated: most grasp points near the truth (a tip the model misplaces in one
    # view throws its 3D point off), and every one nearer its own instrument's than the other's
    errors = [np.linalg.norm(got[key] - true[key]) / true[key][2] for key in true]
    assert np.median(errors) < 0.1, errors
    for (instrument, frame), point in got.items():
        other = ("2" if instrument == "1" else "1", frame)
        assert np.linalg.norm(point - true[instrument, frame]) < np.linalg.norm(point - true[other])
    for extra, message in ((["--instruments", "3"], "stereo pairs hold 1 or 2 instruments"),
                           (["--instruments", "2", "--touches", "2"], "--touches moves one instrument")):
        r = runner.invoke(app, ["simulate-stereo", str(tmp_path / "bad"), *extra])
        assert r.exit_code == 2 and message in r.output, r.output


def test_cli_simulate_sequence_bad_size():
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    r = CliRunner().invoke(app, ["simulate-sequence", "/tmp/never-written", "--size", "640by512"])
    assert r.exit_code == 2 and "--size '640by512': write it as WxH" in r.output


@pytest.fixture(scope="module")
def pair_sequence():
    from tooltipnet.sim.sequences import render_pair_sequence

    return render_pair_sequence(np.random.default_rng(0), SequenceConfig(n_frames=12),
                                camera=default_camera(320, 256, 400))


def test_pair_sequence_moves_two_instruments_as_each_moves_alone(pair_sequence):
    seq = pair_sequence
    assert seq.labels.shape == seq.instances.shape == (12, 256, 320) and seq.tips.shape == (12, 2, 2, 2)
    np.testing.assert_array_equal(seq.instances > 0, seq.labels > 0)
    for i in range(2):
        alone = seq.alone[i]
        np.testing.assert_allclose(alone.tips, seq.tips[:, i])  # the same motion, rendered without the other
        own = seq.instances == i + 1
        assert own.any(axis=(1, 2)).all()
        assert not (own & (alone.labels == 0)).any()  # the other instrument can only hide pixels, never add them
        np.testing.assert_array_equal(seq.labels[own], alone.labels[own])
    # In this seed the first instrument passes behind the second: hundreds of its pixels are hidden.
    hidden = (seq.alone[0].labels > 0).sum(axis=(1, 2)) - (seq.instances == 1).sum(axis=(1, 2))
    assert hidden.max() > 500


def test_write_pair_sequence_is_read_back_by_the_instance_and_surgpose_readers(tmp_path, pair_sequence):
    from tooltipnet.io.keypoints import read_instrument_tips, read_surgpose
    from tooltipnet.io.masks import read_instance_map, read_mask
    from tooltipnet.sim.sequences import write_pair_sequence

    seq = pair_sequence
    out = write_pair_sequence(tmp_path / "pair", seq)
    np.testing.assert_array_equal(read_mask(out / "masks" / "000005.png"), seq.labels[5])
    np.testing.assert_array_equal(read_instance_map(out / "instances" / "000005.png"), seq.instances[5])
    for i, arm in enumerate(("PSM1", "PSM3")):
        kps = read_surgpose(out / "keypoints.yaml", arm, lenient=True)
        inside = seq.tips_inside[:, i]
        np.testing.assert_allclose(kps.tips[inside], seq.tips[:, i][inside], atol=1e-6)
        assert np.isnan(kps.tips[~inside]).all()
    per_frame, _ = read_instrument_tips(out / "keypoints.yaml")
    both = seq.tips_inside.all(axis=(1, 2))
    assert all(len(per_frame[str(k)]) == 2 for k in np.flatnonzero(both))
    assert len((out / "ground_truth.csv").read_text().splitlines()) == 1 + 12 * 4


def test_instrument_tracks_are_scored_per_instrument_and_a_takeover_is_a_miss():
    from tooltipnet.downstream.tracking import score_instrument_tracks, track_detections

    frames = np.arange(20)
    x = 100.0 + 2 * frames
    a = np.stack([np.stack([x, np.full(20, 100.0)], -1), np.stack([x + 20, np.full(20, 110.0)], -1)], 1)
    b = a + np.array([0.0, 200.0])
    truth = np.stack([a, b], axis=1)  # (F, 2 instruments, 2 tips, 2)
    follow = [track_detections(frames, a, mode="none", instance_id=4), track_detections(frames, b, mode="none",
                                                                                         instance_id=9)]
    scores = score_instrument_tracks(follow, truth)
    got = [(s.track_id, s.accuracy, s.followed, s.track_changes) for s in scores]
    assert got == [(4, 1.0, 1.0, 0), (9, 1.0, 1.0, 0)]
    # From frame 10 on the two tracks trade instruments: each keeps half of the frames of the one it started on.
    first = np.where((frames < 10)[:, None, None], a, b)
    second = np.where((frames < 10)[:, None, None], b, a)
    traded = [track_detections(frames, first, mode="none", instance_id=1),
              track_detections(frames, second, mode="none", instance_id=2)]
    for s in score_instrument_tracks(traded, truth):
        assert s.accuracy == 0.5 and s.followed == 0.5 and s.track_changes == 1
    # A track with no tips in a frame misses it; frames where the truth says a tip is off the image do not count.
    gappy = a.copy()
    gappy[:5] = np.nan
    valid = np.ones((20, 1), bool)
    valid[15:] = False
    (s,) = score_instrument_tracks([track_detections(frames, gappy, mode="none")], a[:, None], valid)
    assert s.frames == 15 and s.accuracy == 10 / 15 and s.track_changes == 0
    with pytest.raises(Exception, match="frames"):
        score_instrument_tracks([track_detections(frames[:5], a[:5], mode="none")], truth)


def test_cli_simulate_sequence_of_two_instruments(tmp_path):
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    r = CliRunner().invoke(app, ["simulate-sequence", str(tmp_path / "two"), "--frames", "3", "--size", "320x256",
                                 "--focal", "400", "--instruments", "2"])
    assert r.exit_code == 0, r.output
    assert "instances/" in r.output and len(list((tmp_path / "two" / "instances").glob("*.png"))) == 3
    assert (tmp_path / "two" / "keypoints.yaml").is_file()
    bad = CliRunner().invoke(app, ["simulate-sequence", str(tmp_path / "three"), "--instruments", "3"])
    assert bad.exit_code == 2 and "1 or 2 instruments" in bad.output and not (tmp_path / "three").exists()


def test_cli_simulate_sequence_realistic_flaws_the_masks_not_the_truth(tmp_path):
    import json

    import cv2
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    args = ["--frames", "4", "--size", "320x256", "--focal", "400", "--seed", "5"]
    r = CliRunner().invoke(app, ["simulate-sequence", str(tmp_path / "clean"), *args])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["simulate-sequence", str(tmp_path / "real"), *args, "--realistic",
                                 "--flaw-strength", "3"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "real" / "sequence.json").read_text())
    names = [name for name, _ in meta["flaws"]["plan"]]
    assert names and "flaws: " + ", ".join(names) in r.output
    assert (tmp_path / "real" / "ground_truth.csv").read_text() == (tmp_path / "clean" / "ground_truth.csv").read_text()
    changed = [not np.array_equal(cv2.imread(str(tmp_path / "real" / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED),
                                  cv2.imread(str(tmp_path / "clean" / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED))
               for k in range(4)]
    assert all(changed)
    bad = CliRunner().invoke(app, ["simulate-sequence", str(tmp_path / "pair"), "--instruments", "2", "--realistic"])
    assert bad.exit_code == 2 and "one instrument" in bad.output and not (tmp_path / "pair").exists()


def test_cli_triangulate_two_instruments_by_name_and_by_the_splitter(tmp_path):
    """Two rendered instruments in a stereo pair: a palette that names each one's parts pairs them across the views
    by name; --split finds them in each view and pairs them by how well they triangulate, to the same points."""
    import csv

    import cv2
    from typer.testing import CliRunner

    from tooltipnet.cli import app
    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.sim.stereo import sample_stereo_instruments

    rig = endoscope_rig(camera=default_camera(320, 256, 400))
    sample = sample_stereo_instruments(np.random.default_rng(3), rig)
    for side, render in (("left", sample.left), ("right", sample.right)):
        ids = np.zeros(render.labels.shape, np.uint8)  # SAM 2 object ids, three per instrument
        for k in (1, 2):
            for part, offset in ((Part.GRIPPER, 0), (Part.WRIST, 1), (Part.SHAFT, 2)):
                ids[(render.instances == k) & (render.labels == part)] = 3 * (k - 1) + 1 + offset
        (tmp_path / side).mkdir()
        cv2.imwrite(str(tmp_path / side / "frame_0000.png"), ids)
    write_stereo_calibration(tmp_path / "rig.ini", rig.calibration())
    base = ["triangulate", str(tmp_path / "rig.ini"), "--left", str(tmp_path / "left"), "--right",
            str(tmp_path / "right")]
    names = "psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=4;psm3.wrist=5;psm3.shaft=6"
    points = {}
    for way, extra in (("named", ["--palette", names]),
                       ("split", ["--palette", "gripper=1|4;wrist=2|5;shaft=3|6", "--split"])):
        r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / f"{way}.csv"), *extra])
        assert r.exit_code == 0, r.output
        assert "4 of 4 tips triangulated (2 instruments" + (": psm1, psm3)" if way == "named" else ")") in r.output
        rows = list(csv.DictReader((tmp_path / f"{way}.csv").open()))
        assert [(row["instrument"], row["tip"]) for row in rows] == [("1", "1"), ("1", "2"), ("2", "1"), ("2", "2")]
        points[way] = np.array([[float(row[c]) for c in ("x_mm", "y_mm", "z_mm")] for row in rows]).reshape(2, 2, 3)
    true_centre = sample.tips_3d_mm.mean(axis=1)  # (2, 3): each instrument's grasp point, mm
    named_centre = points["named"].mean(axis=1)
    assert (np.linalg.norm(named_centre - true_centre, axis=1) < 0.12 * true_centre[:, 2]).all()
    assert np.linalg.norm(true_centre[0] - true_centre[1]) > 20.0  # far enough apart for a wrong pairing to show
    # the splitter numbers the instruments its own way; the pairs are the named ones
    split_sorted = sorted(points["split"].tolist(), key=lambda p: p[0][2])
    np.testing.assert_allclose(split_sorted, sorted(points["named"].tolist(), key=lambda p: p[0][2]), atol=1e-3)
    r = CliRunner().invoke(app, [*base, "--palette", names, "--split"])
    assert r.exit_code == 2 and "--split and a --palette that names instruments" in r.output, r.output


def test_cli_triangulate_split_follows_each_instrument_through_a_video(tmp_path):
    """A stereo video of two rendered instruments drifting across the image, the first one gone from frames 2-3:
    with --split the second keeps its id throughout (numbered by each frame's order it would become 1 there)."""
    import csv

    import cv2
    from typer.testing import CliRunner

    from tooltipnet.cli import app
    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.sim.stereo import sample_stereo_instruments

    rig = endoscope_rig(camera=default_camera(320, 256, 400))
    sample = sample_stereo_instruments(np.random.default_rng(3), rig)
    for side, render in (("left", sample.left), ("right", sample.right)):
        (tmp_path / side).mkdir()
        for k in range(5):
            # both views shift alike: the same depths, the instruments moving across
            labels = np.roll(render.labels, (k, 2 * k), axis=(0, 1))
            instances = np.roll(render.instances, (k, 2 * k), axis=(0, 1))
            if k in (2, 3):
                labels = np.where(instances == 1, 0, labels)
            cv2.imwrite(str(tmp_path / side / f"frame_{k:04d}.png"), labels.astype(np.uint8))
    write_stereo_calibration(tmp_path / "rig.ini", rig.calibration())
    out = tmp_path / "tips3d.csv"
    r = CliRunner().invoke(app, ["triangulate", str(tmp_path / "rig.ini"), "--left", str(tmp_path / "left"),
                                 "--right", str(tmp_path / "right"), "--split", "--fill-hidden", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    grasp = {}  # instrument id -> frame -> grasp point (mm)
    for row in rows:
        if row["z_mm"]:
            point = np.array([float(row[c]) for c in ("x_mm", "y_mm", "z_mm")])
            grasp.setdefault(row["instrument"], {}).setdefault(row["frame"], []).append(point)
    assert len(grasp) == 2
    seen_frames = {i: sorted(f) for i, f in grasp.items()}
    assert sorted(map(len, seen_frames.values())) == [3, 5]  # one instrument is gone from two frames
    true_centre = sample.tips_3d_mm.mean(axis=1)
    for frames_of in grasp.values():
        centres = np.array([np.mean(frames_of[f], axis=0) for f in sorted(frames_of)])
        # each id stays on one instrument: its grasp point keeps to one true one's depth, frame after frame
        nearest = np.argmin(np.abs(centres[:, None, 2] - true_centre[None, :, 2]), axis=1)
        assert len(set(nearest)) == 1


def test_the_long_downstream_commands_take_no_progress_and_track_takes_out(tmp_path):
    """simulate-stereo, triangulate, simulate-sequence and track show a progress bar unless --no-progress says
    otherwise, as every other command that works through many frames does; track names its folder --out, as the
    others do, and keeps --out-dir, its earlier name."""
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    runner = CliRunner()
    BAR = "%|"  # in every tqdm bar, and in nothing else these commands print

    def run(*args):
        r = runner.invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, r.output
        return r.output

    st = tmp_path / "st"
    assert BAR in run("simulate-stereo", st, "--pairs", "2", "--size", "200x160", "--focal", "250")
    assert BAR not in run("simulate-stereo", tmp_path / "st2", "--pairs", "2", "--size", "200x160", "--focal",
                          "250", "--no-progress")
    tri = ["triangulate", st / "StereoCalibrationDVRK.ini", "--left", st / "left", "--right", st / "right",
           "--method", "svd", "-o", tmp_path / "tips.csv"]
    assert BAR in run(*tri)
    assert BAR not in run(*tri, "--no-progress")
    seq = tmp_path / "seq"
    assert BAR not in run("simulate-sequence", seq, "--frames", "4", "--size", "200x160", "--focal", "250",
                          "--no-progress")
    track = ["track", seq / "masks", "--method", "svd", "--overlay", "none"]
    assert BAR in run(*track, "--out", tmp_path / "t1")
    assert BAR not in run(*track, "--out-dir", tmp_path / "t2", "--no-progress")
    assert (tmp_path / "t1" / "trajectory.csv").is_file() and (tmp_path / "t2" / "trajectory.csv").is_file()
