"""Motion metrics for skill assessment: known motions give their known figures, gaps are not bridged, and the
command reads what track and triangulate write."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream.motion import motion_metrics, read_tip_tracks, unbroken_runs
from tooltipnet.errors import InputError

runner = CliRunner()


def _tips_about(grasp: np.ndarray, opening: float) -> np.ndarray:
    """Two tips ``opening`` apart, either side of each grasp point (F, D) along the first axis."""
    offset = np.zeros(grasp.shape[1])
    offset[0] = opening / 2
    return np.stack([grasp - offset, grasp + offset], axis=1)


def _circle(n: int = 361, radius: float = 50.0) -> np.ndarray:
    angle = np.linspace(0, 2 * np.pi, n)
    return np.stack([320 + radius * np.cos(angle), 256 + radius * np.sin(angle)], axis=1)


def test_a_circle_at_constant_speed_gives_its_length_speed_area_and_opening():
    grasp = _circle()
    m = motion_metrics(np.arange(len(grasp)), _tips_about(grasp, 12.0), fps=30.0)
    assert m.path_length == pytest.approx(2 * np.pi * 50, rel=1e-4)
    assert m.mean_speed == pytest.approx(2 * np.pi * 50 / (360 / 30), rel=1e-4)
    assert m.duration == pytest.approx(12.0) and m.coverage == 1.0 and m.idle_share == 0.0
    assert m.workspace == pytest.approx(np.pi * 50 ** 2, rel=1e-3)
    assert m.opening_mean == pytest.approx(12.0) and m.opening_p5 == pytest.approx(12.0)
    # The jaws opening and closing about the grasp point add nothing to its path.
    breathing = _tips_about(grasp, 12.0) + np.array([[-1.0], [1.0]])[None] * np.sin(np.arange(len(grasp)))[:, None, None]
    assert motion_metrics(np.arange(len(grasp)), breathing, 30.0).path_length == pytest.approx(m.path_length, rel=1e-9)
    # In frames, without a frame rate.
    per_frame = motion_metrics(np.arange(len(grasp)), _tips_about(grasp, 12.0))
    assert per_frame.time_unit == "frame" and per_frame.mean_speed == pytest.approx(2 * np.pi * 50 / 360, rel=1e-4)


def test_frames_without_tips_and_skipped_frame_numbers_are_gaps_not_bridged():
    grasp = np.stack([np.arange(100.0) * 2, np.zeros(100)], axis=1)  # 2 px a frame along x
    tips = _tips_about(grasp, 10.0)
    tips[40:50] = np.nan
    m = motion_metrics(np.arange(100), tips)
    assert m.path_length == pytest.approx(2 * (39 + 49))  # runs 0-39 and 50-99; the 11 steps across the gap left out
    assert m.coverage == pytest.approx(0.9)
    frames = np.concatenate([np.arange(50), np.arange(60, 110)])  # a jump in the frame numbers
    jumped = motion_metrics(frames, _tips_about(grasp, 10.0))
    assert jumped.path_length == pytest.approx(2 * (49 + 49))
    assert [len(r) for r in unbroken_runs(frames, np.ones(100, bool))] == [50, 50]
    assert np.isnan(motion_metrics([3], tips[:1]).path_length)


def _minimum_jerk(n: int, length: float) -> np.ndarray:
    tau = np.linspace(0, 1, n)
    return np.stack([length * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5), np.zeros(n)], axis=1)


def test_smoothness_is_dimensionless_and_ranks_a_wobbly_reach_below_a_minimum_jerk_one():
    reach = _minimum_jerk(150, 100.0)
    smooth = motion_metrics(np.arange(150), _tips_about(reach, 8.0), fps=100.0)
    # The minimum-jerk speed profile 30 t^2 (1 - t)^2 has LDLJ -ln(720 / 1.875^2) = -5.32.
    assert smooth.log_dimensionless_jerk == pytest.approx(-np.log(720 / 1.875 ** 2), abs=0.1)
    larger = motion_metrics(np.arange(300), _tips_about(_minimum_jerk(300, 400.0), 8.0), fps=100.0)
    assert larger.log_dimensionless_jerk == pytest.approx(smooth.log_dimensionless_jerk, abs=0.1)
    assert larger.spectral_arc_length == pytest.approx(smooth.spectral_arc_length, abs=0.05)
    wobble = reach.copy()
    wobble[:, 1] += 3.0 * np.sin(2 * np.pi * 4.0 * np.arange(150) / 100.0)
    wobbly = motion_metrics(np.arange(150), _tips_about(wobble, 8.0), fps=100.0)
    assert wobbly.log_dimensionless_jerk < smooth.log_dimensionless_jerk - 1.0
    assert wobbly.spectral_arc_length < smooth.spectral_arc_length - 0.3
    short = motion_metrics(np.arange(5), _tips_about(reach[:5], 8.0), fps=100.0)
    assert np.isnan(short.log_dimensionless_jerk) and np.isnan(short.spectral_arc_length)


def test_the_command_reads_track_and_triangulate_csvs_and_writes_json_csv_and_a_plot(tmp_path):
    from tooltipnet.io.atomic import write_csv_atomic
    from tooltipnet.downstream.tracking import track_detections, trajectory_rows

    grasp = _circle(91, 40.0)
    tips = _tips_about(grasp, 20.0)
    tips[30:33] = np.nan
    trajectory = track_detections(np.arange(91), tips, None, mode="none")
    rows = trajectory_rows([trajectory], fps=30.0)
    write_csv_atomic(tmp_path / "trajectory.csv", rows[0].keys(), rows)
    r = runner.invoke(app, ["motion", str(tmp_path / "trajectory.csv"), "--fps", "30", "--json",
                            str(tmp_path / "m.json"), "--csv", str(tmp_path / "m.csv"), "--plot",
                            str(tmp_path / "m.png")])
    assert r.exit_code == 0, r.output
    assert "path (px)" in r.output and "LDLJ" in r.output
    (metrics,) = json.loads((tmp_path / "m.json").read_text())["instruments"]
    expect = motion_metrics(np.arange(91), tips, 30.0, instrument=trajectory.instance_id)
    assert metrics["path_length"] == pytest.approx(expect.path_length, rel=1e-5)  # the CSV holds 3 decimals
    assert metrics["coverage"] == pytest.approx(88 / 91) and metrics["length_unit"] == "px"
    with open(tmp_path / "m.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["workspace"]) == pytest.approx(expect.workspace, rel=1e-4)
    picture = cv2.imread(str(tmp_path / "m.png"))
    assert picture is not None and picture.shape[0] > 300
    # triangulate's CSV: frames named by file, millimetres, in a scrambled row order.
    points = np.concatenate([_tips_about(_circle(40, 5.0), 2.0), np.full((40, 2, 1), 80.0)], axis=2)
    lines = ["frame,tip,x_mm,y_mm,z_mm,reprojection_left_px,reprojection_right_px,right_swapped"]
    for k in np.random.default_rng(0).permutation(40):
        for t in range(2):
            lines.append(f"left_{k:04d},{t + 1},{points[k, t, 0]:.4f},{points[k, t, 1]:.4f},{points[k, t, 2]:.4f},0.1,0.1,0")
    (tmp_path / "tips_3d.csv").write_text("\n".join(lines) + "\n")
    (track,) = read_tip_tracks(tmp_path / "tips_3d.csv")
    assert track.length_unit == "mm" and track.tips.shape == (40, 2, 3) and list(track.frames) == list(range(40))
    r = runner.invoke(app, ["motion", str(tmp_path / "tips_3d.csv")])
    assert r.exit_code == 0 and "path (mm)" in r.output, r.output
    assert motion_metrics(track.frames, track.tips).path_length == pytest.approx(
        motion_metrics(np.arange(40), points).path_length, rel=1e-5)


def test_the_command_counts_or_drops_the_tips_that_track_put_back(tmp_path):
    from tooltipnet.io.atomic import write_csv_atomic
    from tooltipnet.downstream.tracking import track_detections, trajectory_rows

    tips = _tips_about(_circle(91, 40.0), 20.0)
    tips[30:33] = np.nan
    detected = tips.copy()
    detected[50:60] = tips[50:60, :1]  # both tips on jaw 1: jaw 2 hidden for 10 frames
    trajectory = track_detections(np.arange(91), detected, None, mode="none", fill_hidden=True)
    assert trajectory.inferred.any(axis=1).sum() == 10
    rows = trajectory_rows([trajectory], fps=30.0)
    write_csv_atomic(tmp_path / "trajectory.csv", rows[0].keys(), rows)
    (track,) = read_tip_tracks(tmp_path / "trajectory.csv")
    np.testing.assert_array_equal(np.flatnonzero(track.inferred), np.arange(50, 60))
    for extra, coverage, share in (([], 88 / 91, 10 / 88), (["--drop-inferred"], 78 / 91, 0.0)):
        r = runner.invoke(app, ["motion", str(tmp_path / "trajectory.csv"), "--json", str(tmp_path / "m.json"),
                                "--plot", str(tmp_path / "m.png"), *extra])
        assert r.exit_code == 0, r.output
        (metrics,) = json.loads((tmp_path / "m.json").read_text())["instruments"]
        assert metrics["coverage"] == pytest.approx(coverage) and metrics["inferred_share"] == pytest.approx(share)
        # the filled tips lie where the hidden jaw was, so the opening stays the true one (the collapse gave 0)
        assert metrics["opening_mean"] == pytest.approx(motion_metrics(np.arange(91), tips).opening_mean, abs=0.05)
        assert cv2.imread(str(tmp_path / "m.png")) is not None
    # a source that does not say which tips were put back (a CSV without the column) reports no share
    assert np.isnan(motion_metrics(np.arange(91), tips).inferred_share)


def test_bad_tip_files_give_one_line(tmp_path):
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    (tmp_path / "tip3.csv").write_text("frame,tip,x,y\n0,3,1,2\n")
    (tmp_path / "words.csv").write_text("frame,tip,x,y\n0,1,left,2\n")
    for name, words in (("other.csv", "neither a track trajectory.csv"), ("tip3.csv", "tip must be 1 or 2"),
                        ("words.csv", "line 2"), ("absent.csv", "no such file")):
        r = runner.invoke(app, ["motion", str(tmp_path / name)])
        assert r.exit_code == 2 and words in r.output and len(r.output.strip().splitlines()) == 1, r.output
    with pytest.raises(InputError, match="frame numbers must increase"):
        motion_metrics([2, 1], np.zeros((2, 2, 2)))
    with pytest.raises(InputError, match=r"\(F, 2, 2\) or \(F, 2, 3\)"):
        motion_metrics([0, 1], np.zeros((2, 3, 2)))
