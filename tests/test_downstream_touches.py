"""Touches: the holds found in a tip trajectory, their pairing with another image's points for registration, and the
simulated sequences that hold still to make them."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream.touches import find_touches
from tooltipnet.errors import InputError


def _trajectory(rng, holds, frames=400, speed=1.0, tremor=0.1):
    """3D tips (F, 2, 3) mm: the grasp point moves at ``speed`` mm/frame along a wandering line and stops through
    each ``[first, last]`` of ``holds``; the two tips sit 3 mm either side of it."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    moving = np.ones(frames, bool)
    for first, last in holds:
        moving[first:last + 1] = False
    steps = np.where(moving[:, None], speed * (direction + 0.3 * rng.normal(size=(frames, 3))), 0.0)
    grasp = np.cumsum(steps, axis=0) + np.array([0.0, 0.0, 80.0])
    grasp += rng.normal(0, tremor, grasp.shape)
    offset = np.array([3.0, 0.0, 0.0])
    return np.stack([grasp - offset, grasp + offset], axis=1), grasp


def test_holds_are_found_where_the_grasp_point_stops_and_not_where_it_moves():
    rng = np.random.default_rng(0)
    holds = [(30, 55), (110, 140), (200, 215), (300, 330)]
    tips, grasp = _trajectory(rng, holds)
    frames = np.arange(len(tips))
    found = find_touches(frames, tips, radius=1.5, min_frames=12)
    assert len(found) == len(holds)
    for touch, (first, last) in zip(found, holds):
        assert abs(touch.first - first) <= 3 and abs(touch.last - last) <= 3
        assert np.linalg.norm(touch.position - np.median(grasp[first:last + 1], axis=0)) < 0.15
        assert touch.spread < 0.3 and touch.frames == touch.last - touch.first + 1
    # One frame far off, and two frames without tips, inside a hold do not cut it in two.
    tips[120] += 10.0
    tips[125:127] = np.nan
    again = find_touches(frames, tips, radius=1.5, min_frames=12)
    assert [(t.first, t.last) for t in again] == [(t.first, t.last) for t in found]
    assert again[1].frames == found[1].frames - 2
    assert np.linalg.norm(again[1].position - found[1].position) < 0.1  # the median ignores the far frame
    # A hold shorter than min_frames is motion; more frames without tips than max_missing end a hold.
    assert len(find_touches(frames, tips, radius=1.5, min_frames=20)) == 3
    tips[120:126] = np.nan
    parts = find_touches(frames, tips, radius=1.5, min_frames=8)
    assert sum(1 for t in parts if 108 <= t.first <= 142) == 2


def test_a_slow_pass_within_the_radius_is_not_a_hold():
    """Slow motion stays within the radius of its median for as many frames as a hold, but it drifts across it."""
    from tooltipnet.downstream import touches as module

    rng = np.random.default_rng(4)
    grasp = np.zeros((120, 3)) + np.array([0.0, 0.0, 80.0])
    grasp[:, 0] += np.cumsum(np.full(120, 0.12))  # 0.12 mm a frame: 25 frames span 3 mm, twice the radius
    grasp += rng.normal(0, 0.02, grasp.shape)
    tips = np.stack([grasp - [3.0, 0, 0], grasp + [3.0, 0, 0]], axis=1)
    assert find_touches(np.arange(120), tips, radius=1.5) == []
    drift, module.DRIFT_SHARE = module.DRIFT_SHARE, np.inf
    try:
        assert len(find_touches(np.arange(120), tips, radius=1.5)) >= 3  # without the drift test: false holds
    finally:
        module.DRIFT_SHARE = drift


def test_a_grasp_point_that_steps_once_in_mid_hold_is_one_touch():
    """Where --fill-hidden puts a hidden tip back in mid-hold, the grasp point steps by half the tip's move."""
    rng = np.random.default_rng(1)
    tips, _ = _trajectory(rng, [(50, 90)], frames=140, tremor=0.05)
    tips[70:91, 1] += np.array([0.0, 2.4, 0.0])  # the grasp point steps by 1.2 mm
    found = find_touches(np.arange(140), tips, radius=1.5, min_frames=12)
    assert len(found) == 1 and found[0].first <= 51 and found[0].last >= 89


def test_the_default_radius_follows_the_trajectorys_own_noise():
    """Stereo depth noise grows with the tips' distance, so no one radius suits every video: where none is given,
    1.5 times the noise the trajectory shows, at least 1 mm."""
    from tooltipnet.downstream.touches import auto_radius, noise_level

    rng = np.random.default_rng(5)
    smooth = np.cumsum(np.full((600, 3), 0.3), axis=0)  # steady motion adds nothing to the second differences
    for sigma in (0.5, 2.0):
        noisy = smooth + rng.normal(0, sigma, smooth.shape)
        assert noise_level(noisy) == pytest.approx(sigma * np.sqrt(3), rel=0.12)
    tips, _ = _trajectory(rng, [(100, 130), (250, 290)], frames=360, tremor=0.02)
    assert auto_radius(tips, "mm") == 1.0
    noisy = tips + rng.normal(0, 1.5, (360, 1, 3))  # both tips moved alike: the grasp point's own noise
    assert auto_radius(noisy, "mm") == pytest.approx(1.5 * 1.5 * np.sqrt(3), rel=0.15)
    assert len(find_touches(np.arange(360), noisy, auto_radius(noisy, "mm"))) == 2
    assert len(find_touches(np.arange(360), noisy, 1.0)) != 2  # the tremor's radius cuts the noisy holds up


def test_bad_trajectories_are_one_line_errors():
    with pytest.raises(InputError, match="frames must increase"):
        find_touches([0, 2, 1], np.zeros((3, 2, 3)), radius=1.0)
    with pytest.raises(InputError, match=r"tips must be \(F, 2, D\)"):
        find_touches([0, 1], np.zeros((2, 3)), radius=1.0)
    with pytest.raises(InputError, match="radius must be > 0"):
        find_touches([0, 1], np.zeros((2, 2, 3)), radius=0.0)


def _triangulate_csv(path, tips):
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["frame", "tip", "x_mm", "y_mm", "z_mm"])
        for k, frame_tips in enumerate(tips):
            for t in range(2):
                writer.writerow([f"{k:06d}", t + 1, *("" if not np.isfinite(v) else f"{v:.4f}"
                                                      for v in frame_tips[t])])


def test_cli_touches_pair_with_the_targets_in_order_and_register_reads_them(tmp_path):
    rng = np.random.default_rng(2)
    holds = [(20, 45), (90, 115), (160, 185), (230, 255), (300, 330), (370, 390)]
    tips, grasp = _trajectory(rng, holds, frames=420, speed=1.5, tremor=0.05)
    _triangulate_csv(tmp_path / "tips_3d.csv", tips)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.linalg.det(q))
    held = np.array([np.median(grasp[a:b + 1], axis=0) for a, b in holds])
    ultrasound = held @ rotation.T + np.array([10.0, -20.0, 30.0])
    with (tmp_path / "us.csv").open("w") as fh:
        fh.write("x,y,z\n" + "".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in ultrasound))
    runner = CliRunner()
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--out", str(tmp_path / "pairs.csv"),
                            "--targets", str(tmp_path / "us.csv"), "--plot", str(tmp_path / "touches.png")])
    assert r.exit_code == 0, r.output
    assert "6 touches" in r.output
    from PIL import Image

    assert Image.open(tmp_path / "touches.png").size[0] > 600
    r = runner.invoke(app, ["register", str(tmp_path / "pairs.csv"), "--out", str(tmp_path / "reg.json")])
    assert r.exit_code == 0, r.output
    result = json.loads((tmp_path / "reg.json").read_text())
    assert result["fre_rms"] < 0.2  # the touches' medians lie within the tremor of the held points
    np.testing.assert_allclose(np.array(result["rotation"]), rotation, atol=0.01)
    # Without targets the target columns wait to be filled in; a target file of the wrong length is one line.
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--out", str(tmp_path / "blank.csv")])
    assert r.exit_code == 0 and "fill in the target columns" in r.output
    rows = list(csv.DictReader((tmp_path / "blank.csv").open()))
    assert len(rows) == 6 and rows[0]["target_x"] == "" and float(rows[0]["source_z"]) > 50
    (tmp_path / "us5.csv").write_text("x,y,z\n" + "1,2,3\n" * 5)
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--out", str(tmp_path / "bad.csv"),
                            "--targets", str(tmp_path / "us5.csv")])
    assert r.exit_code == 2 and "5 target points for 6 touches found" in r.output
    assert not (tmp_path / "bad.csv").exists()
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--instrument", "2"])
    assert r.exit_code == 2 and "--instrument 2: " in r.output and "holds instrument(s) 1" in r.output
    (tmp_path / "us_bad.csv").write_text("a,b\n1,2\n")
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--targets", str(tmp_path / "us_bad.csv")])
    assert r.exit_code == 2 and "needs the columns x, y, z" in r.output


def test_simulated_touches_hold_still_and_track_then_touches_finds_them(tmp_path):
    from tooltipnet.sim.sequences import SequenceConfig, plan_sequence

    config = SequenceConfig(n_frames=240, touches=3)
    plan = plan_sequence(np.random.default_rng(3), config)
    assert len(plan.touches) == 3 and (np.diff(plan.touches.ravel()) > 0).all()
    grasp = np.array([plan.placed(k).tips_in_camera().mean(axis=0) for k in range(240)]) * 1000.0
    step = np.linalg.norm(np.diff(grasp, axis=0), axis=1)
    for first, last in plan.touches:
        assert 18 <= last - first + 1 <= 36  # 0.6-1.2 s at 30 fps
        assert np.linalg.norm(grasp[first:last + 1] - grasp[first:last + 1].mean(axis=0), axis=1).max() < 0.1
    gaps = np.concatenate([[0], plan.touches[:, 1]]), np.concatenate([plan.touches[:, 0], [240]])
    assert all(b - a >= 24 for a, b in zip(*gaps))  # 0.8 s of motion round each hold
    moving = np.ones(239, bool)
    for first, last in plan.touches:
        moving[max(first - 8, 0):last + 8] = False
    assert np.median(step[moving]) > 0.2
    with pytest.raises(InputError, match="need 198 frames at 30 fps, not 100"):
        SequenceConfig(n_frames=100, touches=3, touch_gap_seconds=0.9, touch_seconds=(0.5, 1.0))
    # The command line, end to end, in pixels.
    runner = CliRunner()
    r = runner.invoke(app, ["simulate-sequence", str(tmp_path / "seq"), "--frames", "240", "--touches", "3",
                            "--seed", "4"])
    assert r.exit_code == 0, r.output
    spans = json.loads((tmp_path / "seq" / "sequence.json").read_text())["touches"]
    r = runner.invoke(app, ["track", str(tmp_path / "seq" / "masks"), "--method", "svd", "--out-dir",
                            str(tmp_path / "track"), "--overlay", "none"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["touches", str(tmp_path / "track" / "trajectory.csv"), "--out",
                            str(tmp_path / "touches.csv")])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp_path / "touches.csv").open()))
    assert len(rows) == 3 and "x_px" in rows[0]
    for row, (first, last) in zip(rows, spans):
        assert int(row["first_frame"]) <= first + 3 and int(row["last_frame"]) >= last - 3


def test_simulated_stereo_touches_go_through_triangulate_touches_and_register(tmp_path):
    """The whole chain on files, as a user runs it: a stereo video that holds three times, its true 2D tips
    triangulated, the holds found, paired with 'ultrasound' points in order, and registered."""
    runner = CliRunner()
    r = runner.invoke(app, ["simulate-stereo", str(tmp_path / "st"), "--pairs", "240", "--touches", "3",
                            "--seed", "2"])
    assert r.exit_code == 0 and "sequence.json" in r.output, r.output
    spans = json.loads((tmp_path / "st" / "sequence.json").read_text())["touches"]
    r = runner.invoke(app, ["triangulate", str(tmp_path / "st" / "StereoCalibrationDVRK.ini"), "--tips",
                            str(tmp_path / "st" / "tips.csv"), "-o", str(tmp_path / "tips_3d.csv")])
    assert r.exit_code == 0, r.output
    true = {}
    for row in csv.DictReader((tmp_path / "st" / "tips_3d.csv").open()):
        true.setdefault(int(row["frame"]), []).append([float(row[c]) for c in ("x_mm", "y_mm", "z_mm")])
    grasp = np.array([np.mean(true[k], axis=0) for k in sorted(true)])
    held = np.array([np.median(grasp[a:b + 1], axis=0) for a, b in spans])
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ultrasound = held @ rotation.T + np.array([5.0, 6.0, -7.0])
    (tmp_path / "us.csv").write_text("x,y,z\n" + "".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in ultrasound))
    r = runner.invoke(app, ["touches", str(tmp_path / "tips_3d.csv"), "--targets", str(tmp_path / "us.csv"),
                            "--out", str(tmp_path / "pairs.csv")])
    assert r.exit_code == 0 and "3 touches" in r.output, r.output
    rows = list(csv.DictReader((tmp_path / "pairs.csv").open()))
    for row, (first, last) in zip(rows, spans):  # a hold may take in the 6 frames (0.2 s) of easing round it
        assert abs(int(row["first_frame"]) - first) <= 7 and abs(int(row["last_frame"]) - last) <= 7
    r = runner.invoke(app, ["register", str(tmp_path / "pairs.csv"), "--out", str(tmp_path / "reg.json")])
    assert r.exit_code == 0, r.output
    result = json.loads((tmp_path / "reg.json").read_text())
    assert result["fre_rms"] < 0.1
    np.testing.assert_allclose(np.array(result["rotation"]), rotation, atol=0.01)
