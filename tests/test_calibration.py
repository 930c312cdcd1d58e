"""Calibrated tip confidence: the fit, its storage beside a checkpoint, ECE, and a confidence that tracks mask
quality."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tooltipnet.baseline.svd import detect_tips_svd
from tooltipnet.errors import InputError
from tooltipnet.eval.calibration import (
    TipCalibration,
    brier_score,
    calibrate_prediction,
    calibration_path,
    auroc,
    consistency_confidence,
    expected_calibration_error,
    fit_calibrator,
    fit_tip_calibration,
    frame_hits,
    isotonic_fit,
    measure_calibration,
    plot_reliability,
    reliability_bins,
    selective_curve,
    svd_shape_confidence,
    tip_hits,
)
from tooltipnet.prediction import LOW_CONFIDENCE, NO_GRIPPER, TipPrediction
from tooltipnet.sim.flaws import make_realistic
from tooltipnet.sim.multi import drawn_instrument


def _overconfident(n: int, seed: int):
    """Raw confidence r ~ U(0, 1) whose true hit rate is r**3: the raw value claims far too much."""
    rng = np.random.default_rng(seed)
    raw = rng.uniform(0, 1, n)
    hit = rng.uniform(0, 1, n) < raw**3
    return raw, hit


def test_isotonic_fit_is_monotone_and_recovers_a_step():
    x = np.linspace(0, 1, 200)
    y = (x > 0.5).astype(float)
    y[[10, 150]] = 1 - y[[10, 150]]  # two violators
    xs, ys = isotonic_fit(x, y)
    assert np.all(np.diff(ys) >= 0) and np.all(np.diff(xs) > 0)
    fitted = np.interp(x, xs, ys)
    assert np.mean(np.abs(fitted - (x > 0.5))) < 0.05


@pytest.mark.parametrize("method", ["isotonic", "platt"])
def test_calibration_on_held_out_data_removes_the_overconfidence(method):
    raw_fit, hit_fit = _overconfident(4000, 0)
    raw_test, hit_test = _overconfident(4000, 1)
    cal = fit_calibrator(raw_fit, hit_fit, method)
    ece_raw = expected_calibration_error(raw_test, hit_test)
    ece_cal = expected_calibration_error(cal(raw_test), hit_test)
    assert ece_raw > 0.2
    assert ece_cal < 0.04
    assert brier_score(cal(raw_test), hit_test) < brier_score(raw_test, hit_test)
    probe = np.array([0.2, 0.5, 0.9])
    assert np.all(np.diff(cal(probe)) >= 0)
    assert np.allclose(cal(probe), probe**3, atol=0.07 if method == "isotonic" else 0.12)


def test_logistic_fit_recovers_the_curve_the_hits_were_drawn_from():
    from tooltipnet.eval.calibration import logistic, logistic_fit

    rng = np.random.default_rng(3)
    z = rng.uniform(-4.0, 4.0, (20_000, 2))
    hit = rng.random(len(z)) < logistic(z @ np.array([1.5, -0.7]) + 0.4)
    a, b = logistic_fit(z, hit)
    np.testing.assert_allclose([*a, b], [1.5, -0.7, 0.4], atol=0.08)
    a1, b1 = logistic_fit(z[:, 0], hit)  # one input: a plain number; the other input's effect averages out
    assert isinstance(a1, float) and 0.9 < a1 < 1.5


def test_ece_is_zero_for_perfect_bins_and_counts_the_gap():
    prob = np.repeat([0.25, 0.75], 400)
    hit = np.concatenate([np.arange(400) < 100, np.arange(400) < 300])
    assert expected_calibration_error(prob, hit) == pytest.approx(0.0, abs=1e-12)
    assert expected_calibration_error(np.full(100, 0.9), np.arange(100) < 50) == pytest.approx(0.4)
    bins = reliability_bins(prob, hit, 4)
    assert bins.count.tolist() == [0, 400, 0, 400]


def test_hits_use_the_better_pairing_and_no_answer_is_a_miss():
    true = np.array([[[10.0, 10.0], [50.0, 10.0]]] * 3)
    pred = np.array([[[50.0, 12.0], [10.0, 30.0]],   # swapped order: tip 0 hits, tip 1 is 20 px off
                     [[10.0, 10.0], [50.0, 10.0]],
                     [[np.nan, np.nan], [np.nan, np.nan]]])
    assert tip_hits(pred, true).tolist() == [[True, False], [True, True], [False, False]]
    assert frame_hits(pred, true).tolist() == [False, True, False]


def test_calibration_is_stored_beside_the_checkpoint_and_read_back(tmp_path):
    rng = np.random.default_rng(0)
    n = 300
    true = rng.uniform(50, 500, (n, 2, 2))
    noise = rng.normal(0, 1, (n, 2, 2)) * rng.uniform(1, 15, (n, 1, 1))
    pred = true + noise
    raw = np.repeat(1.0 / (1.0 + np.linalg.norm(noise, axis=-1).mean(axis=1, keepdims=True) / 10), 2, axis=1)
    calib = fit_tip_calibration(raw, pred, true, source={"detector": "synthetic"})
    ckpt = tmp_path / "runs" / "model.ckpt"
    path = calib.save(calibration_path(ckpt))
    assert path == tmp_path / "runs" / "model.calibration.json"
    loaded = TipCalibration.load(path)
    probe = np.linspace(0, 1, 11)
    assert np.allclose(loaded.tip(probe), calib.tip(probe)) and np.allclose(loaded.frame(probe), calib.frame(probe))
    assert loaded.source == {"detector": "synthetic"} and loaded.metrics["n_frames"] == n
    assert path.stat().st_size < 64_000
    bad = tmp_path / "bad.calibration.json"
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(InputError, match="not a tooltipnet calibration"):
        TipCalibration.load(bad)
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        TipCalibration.load(bad)


def test_low_confidence_answers_become_no_tip():
    raw_fit, hit_fit = _overconfident(2000, 3)
    cal = TipCalibration(fit_calibrator(raw_fit, hit_fit), fit_calibrator(raw_fit, hit_fit))
    sure = TipPrediction(np.zeros((2, 2)), np.array([0.95, 0.97]))
    unsure = TipPrediction(np.zeros((2, 2)), np.array([0.3, 0.9]))
    assert calibrate_prediction(sure, cal, min_frame_confidence=0.5).answered
    out = calibrate_prediction(unsure, cal, min_frame_confidence=0.5)
    assert not out.answered and out.status == LOW_CONFIDENCE
    kept = calibrate_prediction(unsure, cal)
    assert kept.answered and kept.confidence[0] < 0.1  # 0.3 raw claims 30 %, the data say about 3 %
    none = TipPrediction.no_answer(NO_GRIPPER)
    assert calibrate_prediction(none, cal, 0.5).status == NO_GRIPPER


def test_selective_curve_trades_coverage_for_accuracy():
    rng = np.random.default_rng(0)
    conf = rng.uniform(0, 1, 2000)
    rmse = np.where(rng.uniform(0, 1, 2000) < conf, 3.0, 30.0)
    rmse[:100] = np.nan  # no answer
    conf[:100] = np.nan
    curve = selective_curve(conf, rmse)
    assert curve.coverage[0] == pytest.approx(0.95)
    assert np.all(np.diff(curve.coverage) <= 0)
    answered = curve.accuracy_answered[np.isfinite(curve.accuracy_answered)]
    assert answered[-2] > answered[0] + 0.3
    assert np.all(curve.accuracy_all <= curve.coverage + 1e-12)


def test_a_calibration_measured_on_held_out_frames_counts_only_answers_and_improves_the_ece():
    rng = np.random.default_rng(3)
    true = rng.uniform(0, 500, (800, 2, 2))
    pred = true + rng.normal(0, 8, (800, 2, 2)) * rng.uniform(0.2, 2.5, (800, 1, 1))
    raw = np.clip(1 - np.linalg.norm(pred - true, axis=-1) / 30 + rng.normal(0, 0.1, (800, 2)), 0, 1) ** 0.3
    pred[:40] = np.nan  # no answer
    calib = fit_tip_calibration(raw[::2], pred[::2], true[::2])
    held = measure_calibration(calib, raw[1::2], pred[1::2], true[1::2])
    assert held.tip_hit.size == 2 * 380 and held.frame_hit.size == 380
    assert held.selective.coverage[0] == pytest.approx(380 / 400)  # unanswered frames never answer
    m = held.metrics()
    assert m["tip_ece_calibrated"] < m["tip_ece_raw"] - 0.1  # raw ** 0.3 is over-confident
    assert m["tip_auroc"] > 0.8


def test_reliability_plot_is_written(tmp_path):
    raw, hit = _overconfident(500, 0)
    cal = fit_calibrator(raw, hit)
    path = plot_reliability(tmp_path / "reliability.png", {"raw": (raw, hit), "calibrated": (cal(raw), hit)})
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_fits_are_clear_errors():
    with pytest.raises(InputError, match="differ in shape"):
        fit_calibrator(np.zeros(3), np.zeros(4, bool))
    with pytest.raises(InputError, match="no sample"):
        fit_calibrator(np.full(3, np.nan), np.zeros(3, bool))
    with pytest.raises(InputError, match="method"):
        fit_calibrator(np.zeros(3), np.zeros(3, bool), "magic")


def _clean_and_flawed(n: int = 10):
    rng = np.random.default_rng(4)
    for i in range(n):
        inst = drawn_instrument((320, 256), pivot=(rng.uniform(120, 200), rng.uniform(100, 160)),
                                shaft_angle=rng.uniform(0, 2 * np.pi), shaft_width=rng.uniform(30, 45),
                                yaw=rng.uniform(-0.6, 0.6), opening=rng.uniform(0.2, 1.0))
        yield i, inst.labels, make_realistic(inst.labels, np.random.default_rng(100 + i), strength=3.0)


def _mean_confidence(p: TipPrediction) -> float:
    return float(np.mean(p.confidence)) if p.answered else 0.0


def test_consistency_confidence_is_higher_on_clean_masks_than_on_heavily_flawed_ones():
    clean_conf, flawed_conf = [], []
    for i, clean, flawed in _clean_and_flawed():
        clean_conf.append(_mean_confidence(consistency_confidence(detect_tips_svd, clean, n_perturbations=3, seed=i)))
        flawed_conf.append(_mean_confidence(consistency_confidence(detect_tips_svd, flawed, n_perturbations=3,
                                                                   seed=i)))
    assert np.mean(clean_conf) > np.mean(flawed_conf) + 0.1
    assert all(0.0 <= c <= 1.0 for c in clean_conf + flawed_conf)


def test_svd_shape_confidence_is_higher_on_clean_masks_than_on_heavily_flawed_ones():
    clean_conf, flawed_conf = [], []
    for _, clean, flawed in _clean_and_flawed():
        p = svd_shape_confidence(clean)
        assert np.allclose(p.tips, detect_tips_svd(clean).tips)  # the answer is the baseline's own
        clean_conf.append(_mean_confidence(p))
        flawed_conf.append(_mean_confidence(svd_shape_confidence(flawed)))
    assert np.mean(clean_conf) > np.mean(flawed_conf) + 0.1
    assert all(0.0 <= c <= 1.0 for c in clean_conf + flawed_conf)


def test_auroc():
    hit = np.array([False, False, True, True])
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), hit) == pytest.approx(1.0)
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), hit) == pytest.approx(0.0)
    assert auroc(np.full(4, 0.5), hit) == pytest.approx(0.5)
    assert np.isnan(auroc(np.ones(3), np.ones(3, bool)))
