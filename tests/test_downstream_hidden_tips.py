"""A hidden jaw put back from the frames around it: placed where the jaw is, and never for jaws that really shut."""

import csv

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream import tracking
from tooltipnet.downstream.hidden_tips import collapsed, fill_confidence, fill_hidden_tips
from tooltipnet.downstream.tracking import track_detections
from tooltipnet.errors import InputError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.labels import Part
from tooltipnet.prediction import TipPrediction


def _moving_jaws(n=60, opening=40.0):
    """Jaws (n, 2, 2) px moving across the image while the instrument turns slowly, opening held."""
    t = np.arange(n, dtype=float)
    middle = np.stack([200 + 3.0 * t, 250 + 1.5 * t], axis=1)
    angle = 0.4 + 0.01 * t
    half = 0.5 * opening * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return np.arange(n), np.stack([middle - half, middle + half], axis=1)


def _collapse(true, frames_on_jaw):
    """Detections = the truth, except that each listed frame gives both tips on the jaw it names."""
    det = true.copy()
    for k, jaw in frames_on_jaw.items():
        det[k] = true[k, jaw]
    return det


def test_a_hidden_jaw_is_put_back_where_it_is():
    frames, true = _moving_jaws()
    # the detector sees jaw 0 in frames 20-27, then jaw 1 in 28-33 (the other one hidden each time)
    hidden = {**{k: 0 for k in range(20, 28)}, **{k: 1 for k in range(28, 34)}}
    det = _collapse(true, hidden)
    assert collapsed(det).sum() == len(hidden)
    before = frame_rmse(det, true)
    assert (before[list(hidden)] > 15).all()
    fill = fill_hidden_tips(frames, det)
    after = frame_rmse(fill.tips, true)
    np.testing.assert_array_equal(np.flatnonzero(fill.inferred.any(axis=1)), sorted(hidden))
    assert (fill.inferred.sum(axis=1) <= 1).all()
    # the jaws turn by 0.14 rad over the run, which the linear interpolation of the opening follows to < 1 px
    assert after[list(hidden)].max() < 1.0
    np.testing.assert_array_equal(fill.tips[~fill.inferred.any(axis=1)], det[~fill.inferred.any(axis=1)])
    assert fill.anchor_distance[20] == 1 and fill.anchor_distance[27] == 7 and np.isnan(fill.anchor_distance[5])


def test_a_hidden_jaw_holds_still_while_the_instrument_does():
    """Between two anchors the opening changes at the pace the visible jaw moves: through a hold (a tip pressed on
    tissue) the put-back tip stays where it was, where interpolating by frame number would drift it."""
    frames = np.arange(60)
    pace = np.clip(np.arange(60) - 20, 0, 10) + np.clip(np.arange(60) - 40, 0, 10)  # still from 30 to 40
    middle = np.stack([200 + 3.0 * pace, 250 + 1.5 * pace], axis=1)
    angle = 0.4 + 0.03 * pace  # the jaws turn only as the instrument moves
    half = 20.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    true = np.stack([middle - half, middle + half], axis=1)
    det = _collapse(true, {k: 0 for k in range(22, 48)})
    by_path = fill_hidden_tips(frames, det)
    by_frames = fill_hidden_tips(frames, det, pace="frames")
    still = list(range(30, 41))
    assert np.ptp(by_path.tips[still, 1], axis=0).max() < 0.5  # the hidden tip holds still with the instrument
    assert np.ptp(by_frames.tips[still, 1], axis=0).max() > 3.0
    assert frame_rmse(by_path.tips, true)[22:48].max() < frame_rmse(by_frames.tips, true)[22:48].max()
    with pytest.raises(InputError, match="pace 'time': choose path or frames"):
        fill_hidden_tips(frames, det, pace="time")


def test_one_sided_runs_hold_the_opening_and_causal_uses_the_past_only():
    frames, true = _moving_jaws()
    det = _collapse(true, {k: 0 for k in range(0, 6)} | {k: 1 for k in range(54, 60)})
    offline = fill_hidden_tips(frames, det)
    assert offline.filled_frames == 12
    assert frame_rmse(offline.tips, true)[list(range(6)) + list(range(54, 60))].max() < 2.0
    causal = fill_hidden_tips(frames, det, causal=True)
    # the run at the start has only the frames after it: nothing to go on online
    assert not causal.inferred[:6].any() and causal.inferred[54:].any(axis=1).all()


@pytest.mark.parametrize("closing_frames", [1, 3, 20])
def test_jaws_that_really_shut_are_left_closed(closing_frames):
    frames, true = _moving_jaws(60)
    middle = true.mean(axis=1, keepdims=True)
    # the jaws shut symmetrically about their middle, starting at frame 20, in `closing_frames` frames
    share = np.clip((frames - 20 + 1) / closing_frames, 0.0, 1.0)[:, None, None]
    shut = true + share * (middle - true)
    shut[40:] = true[40:]  # and snap open again
    assert collapsed(shut).sum() >= 20 - closing_frames
    fill = fill_hidden_tips(frames, shut)
    assert fill.filled_frames == 0


def test_gaps_are_not_filled_and_a_far_anchor_is_not_used():
    frames, true = _moving_jaws()
    det = _collapse(true, {k: 0 for k in range(20, 30)})
    det[24] = np.nan
    fill = fill_hidden_tips(frames, det)
    assert np.isnan(fill.tips[24]).all() and not fill.inferred[24].any()
    assert fill.inferred[[20, 23, 25, 29]].any(axis=1).all()
    det[15:20] = np.nan  # the last frame showing both jaws before the run is now 6 frames away ...
    det[30:35] = np.nan  # ... and after it too
    assert fill_hidden_tips(frames, det).filled_frames == 0
    assert fill_hidden_tips(frames, det, max_gap=6).filled_frames == 0
    # 6 frames of motion (20 px) also move the collapsed point 0.5 of the opening off the anchors' tips
    assert fill_hidden_tips(frames, det, max_gap=6, near_share=0.6).filled_frames == 9


def test_bad_shapes_and_frame_order_are_one_line_errors():
    frames, true = _moving_jaws(10)
    with pytest.raises(InputError, match="shape"):
        fill_hidden_tips(frames, true[:, 0])
    with pytest.raises(InputError, match="frames out of order"):
        fill_hidden_tips(frames[::-1], true)


def test_the_fill_measures_how_far_the_visible_jaw_moved_and_stops_at_the_limit():
    frames, true = _moving_jaws()
    det = _collapse(true, {k: 0 for k in range(20, 30)})
    fill = fill_hidden_tips(frames, det, max_anchor_distance=None)
    step = np.linalg.norm(np.diff(true[:, 0], axis=0), axis=1)  # jaw 0's path, frame to frame
    from_before, from_after = np.cumsum(step[19:29]), np.cumsum(step[20:30][::-1])[::-1]
    np.testing.assert_allclose(fill.anchor_path[20:30], np.minimum(from_before, from_after), atol=1e-6)
    assert np.isnan(fill.anchor_path[:20]).all() and np.isnan(fill.anchor_path[30:]).all()
    capped = fill_hidden_tips(frames, det, max_anchor_distance=3)
    np.testing.assert_array_equal(np.flatnonzero(capped.inferred.any(axis=1)), [20, 21, 22, 27, 28, 29])
    np.testing.assert_array_equal(capped.tips[23:27], det[23:27])  # beyond the limit: as the detector gave them
    np.testing.assert_array_equal(capped.tips[[20, 21, 22, 27, 28, 29]], fill.tips[[20, 21, 22, 27, 28, 29]])
    with pytest.raises(InputError, match="max_anchor_distance must be at least 1 frame, not 0"):
        fill_hidden_tips(frames, det, max_anchor_distance=0)


def test_a_filled_tip_is_trusted_less_the_farther_its_jaw_moved_from_the_anchor():
    path = np.linspace(0.0, 400.0, 401)
    conf = fill_confidence(path)
    assert ((conf > 0) & (conf < 1)).all() and (np.diff(conf) <= 0).all() and conf[0] - conf[-1] > 0.3
    assert np.isnan(fill_confidence(np.array([np.nan]))).all()


def test_tracking_flags_the_filled_tips_and_gives_them_the_fills_confidence():
    frames, true = _moving_jaws()
    hidden = {k: 0 for k in range(20, 30)}
    det = _collapse(true, hidden)
    det[::2] = det[::2, ::-1]  # the detector's order means nothing
    conf = np.full((len(frames), 2), 0.9)
    plain = track_detections(frames, det, conf, mode="offline")
    filled = track_detections(frames, det, conf, mode="offline", fill_hidden=True)
    assert not plain.inferred.any()
    assert filled.inferred.any(axis=1)[list(hidden)].all() and filled.inferred.sum() == len(hidden)
    fill = fill_hidden_tips(frames, det)
    np.testing.assert_allclose(np.sort(filled.confidence[filled.inferred]), np.sort(fill.confidence[20:30]))
    assert (filled.confidence[filled.inferred] < 0.9).all()  # below the detector's own 0.9 on what it saw
    np.testing.assert_array_equal(filled.confidence[~filled.inferred], 0.9)
    np.testing.assert_array_equal(filled.raw, np.where(np.isfinite(det), det, np.nan))
    assert np.mean(frame_rmse(filled.tips, true)[list(hidden)]) < 2.0
    assert np.mean(frame_rmse(plain.tips, true)[list(hidden)]) > 15.0
    # one jaw keeps one track through the run
    assert tracking.count_swaps(filled.tips, true) == 0


def _frame_mask(size=(320, 256)):
    labels = np.zeros(size[::-1], np.uint8)
    cv2.rectangle(labels, (100, 100), (140, 140), int(Part.GRIPPER), -1)
    cv2.rectangle(labels, (60, 110), (99, 130), int(Part.WRIST), -1)
    return labels


def test_cli_track_fill_hidden_writes_the_inferred_column(tmp_path, monkeypatch):
    frames, true = _moving_jaws(24, opening=30.0)
    true = true * 0.5
    det = _collapse(true, {k: 1 for k in range(8, 14)})

    calls = []

    def detector(labels):  # called once per frame, in frame order
        calls.append(1)
        return TipPrediction(det[(len(calls) - 1) % len(det)].copy(), np.array([0.8, 0.7]))

    monkeypatch.setattr(tracking, "load_detector", lambda *a, **k: detector)
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in frames:
        cv2.imwrite(str(masks / f"frame_{k:03d}.png"), _frame_mask())
    for extra, expect in (([], 0), (["--fill-hidden"], 6), (["--fill-hidden", "--fill-within", "2"], 4)):
        out = tmp_path / f"out{len(extra)}"
        r = CliRunner().invoke(app, ["track", str(masks), "--out-dir", str(out), "--overlay", "none", *extra])
        assert r.exit_code == 0, r.output
        rows = list(csv.DictReader((out / "trajectory.csv").open()))
        inferred = [row for row in rows if row["inferred"] == "1"]
        assert len(inferred) == expect and {row["inferred"] for row in rows} <= {"0", "1"}
        by_gap = {int(row["inferred_gap"]): float(row["confidence"]) for row in inferred}
        assert all(0.0 < c < 1.0 for c in by_gap.values())
        assert all(by_gap[g] > by_gap[g + 1] for g in by_gap if g + 1 in by_gap)  # the farther, the less sure
        assert sorted(int(row["inferred_gap"]) for row in inferred) == [1, 1, 2, 2, 3, 3][:expect]
        assert all(row["inferred_gap"] == "" for row in rows if row["inferred"] == "0")
        filled_frames = {0: [], 4: [8, 9, 12, 13], 6: list(range(8, 14))}[expect]  # gaps 1, 2, 3, 3, 2, 1
        assert sorted({int(row["frame"]) for row in inferred}) == filled_frames
        if expect:
            assert f"a hidden tip put back in {expect} frames" in r.output
            for row in inferred:
                k = int(row["frame"])
                error = np.linalg.norm(true[k] - [float(row["x"]), float(row["y"])], axis=1).min()
                assert error < 2.0
