"""Putting back a jaw hidden for some frames (``tooltipnet track --fill-hidden``), measured on simulated sequences.

    python benchmarks/bench_hidden_tips.py [--sequences 20] [--frames 90] [--seed 6 [7 ...]] [--checkpoint DIR]
        [--figure docs/figures/bench-hidden-tips.png] [--realistic [--flicker]] [--max-anchor-distance N]
        [--fit-out FILE.json] [--fit-check FILE.json]

Each sequence is rendered by the simulator (``tooltipnet simulate-sequence``'s motion, 30 fps) and every mask goes
through the bundled model (or ``--checkpoint``). The detections are then tracked as ``tooltipnet track`` tracks
them, with and without ``fill_hidden``, and scored frame by frame against the true tips (the frames whose two tips
lie on the image, best pairing, as Table 1). Printed:

* accuracy (< 10 px) and mean RMSE for each smoothing mode (and offline with ``--gate``) with and without the
  fill, the frames filled, and the frames the fill moved across 10 px either way;
* the filled frames' accuracy by how many frames away the nearest frame showing both jaws was, and the same frames'
  accuracy without the fill;
* how well the filled tips' confidence (:func:`tooltipnet.downstream.hidden_tips.fill_confidence`) predicts that
  they lie within 10 px: Brier score (against a constant at the share of hits), ECE, AUROC and reliability bins;
  ``--fit-out`` fits a logistic curve on this run's filled tips to each candidate input (``FILL_FEATURES``: the
  frames or the visible jaw's path since the anchor, their logarithms, or both logarithms), scores each on every
  seed when fitted on the others (with several seeds), and writes the fits on all of them; ``--fit-check``
  scores such a file's curves on this run's tips;
* the same at 7.5 fps (every fourth frame), where jaws close four times as fast per frame, and the fills on the
  true tips themselves (with 1 px of noise), which only a real closure mistaken for a hidden jaw can cause;
* the median error and rank correlation (Spearman, over the sequences) of the jaw-opening and smoothness metrics
  of ``tooltipnet motion``, with and without the fill;
* ``--realistic``: the masks get the flaws of ``tooltipnet simulate-sequence --realistic`` before the model sees
  them (:func:`tooltipnet.sim.flaws.flaw_sequence`: one kind and amount of flaw per sequence, the same random
  choices in every frame); ``--flicker`` places them afresh in each frame, a harsher test;
* ``--figure``: the jaw opening over time in the sequence with the most filled frames (truth, detections, filled).

The fill's parameters were chosen on the first 20 sequences of seed 5 (``--seed 5``); the default seed is another.
Several seeds (``--seed 5 7``) run ``--sequences`` each, one after the other.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from tooltipnet.downstream.hidden_tips import MAX_ANCHOR_DISTANCE, fill_confidence, fill_hidden_tips
from tooltipnet.downstream.motion import jaw_opening, motion_metrics
from tooltipnet.downstream.tracking import DEFAULT_GATE, track_detections
from tooltipnet.eval.calibration import (auroc, brier_score, expected_calibration_error, logistic, logistic_fit,
                                         reliability_bins, tip_errors)
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse
from tooltipnet.models.detector import TipDetector
from tooltipnet.sim.flaws import flaw_sequence
from tooltipnet.sim.sequences import SequenceConfig, default_camera, render_sequence

#: (label, smoothing mode, innovation gate): ``tooltipnet track --smoothing MODE [--gate]``
MODES = (("none", "none", None), ("online", "online", None), ("offline", "offline", None),
         ("offline, gated", "offline", DEFAULT_GATE))
DISTANCE_BINS = ((1, 3), (3, 6), (6, 10), (10, 20), (20, 10_000))
METRICS = ("opening_mean", "log_dimensionless_jerk", "spectral_arc_length", "path_length")
#: Candidate inputs of the filled tips' confidence, from (frames to the anchor, px the visible jaw moved since).
FILL_FEATURES = {"frames": lambda d, p: d, "path": lambda d, p: p, "log frames": lambda d, p: np.log1p(d),
                 "log path": lambda d, p: np.log1p(p),
                 "log frames + log path": lambda d, p: np.stack([np.log1p(d), np.log1p(p)], axis=1)}


def _rmse(tips: np.ndarray, true: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-frame RMSE of the valid frames, inf where there is no answer (a miss)."""
    r = frame_rmse(tips[valid], true[valid])
    return np.where(np.isnan(r), np.inf, r)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=20)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--seed", type=int, nargs="+", default=[6])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--figure", type=Path, default=None, help="PNG of the opening over time")
    parser.add_argument("--realistic", action="store_true", help="flawed masks, as simulate-sequence --realistic")
    parser.add_argument("--flicker", action="store_true", help="with --realistic: flaws placed afresh per frame")
    parser.add_argument("--max-anchor-distance", type=int, default=MAX_ANCHOR_DISTANCE,
                        help="fill_hidden_tips's limit (0: none)")
    parser.add_argument("--fit-out", type=Path, default=None, help="write the confidence curves fitted here (JSON)")
    parser.add_argument("--fit-check", type=Path, default=None, help="score a --fit-out file's curves on this run")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)

    cap = args.max_anchor_distance or None
    config = SequenceConfig(n_frames=args.frames)
    camera = default_camera(640, 512, 800.0)
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    scores: dict[tuple[str, str, bool], list[np.ndarray]] = {}
    moved = {rate: [0, 0, 0] for rate in ("30 fps", "7.5 fps")}  # filled frames, fixed, broken (offline)
    by_distance: list[tuple[float, ...]] = []  # per filled frame: frames, path px, RMSE with and without the fill,
    #                                            the filled tip's error
    truth_fills = {rate: 0 for rate in moved}
    metrics: dict[str, list] = {}
    shown: tuple | None = None  # (filled frames, sequence, true, detected, filled tips, inferred)
    t_fill = 0.0
    n_fill = 0
    start = time.perf_counter()
    sequences = [(seed, s) for seed in args.seed for s in range(args.sequences)]
    for seed, s in sequences:
        if s == 0:
            rng = np.random.default_rng(seed)  # the sequences alone draw from it, so a seed gives the same ones here
            noise_rng = np.random.default_rng(seed + 1_000)  # as in any script that renders with render_sequence
            flaw_rng = np.random.default_rng(seed + 2_000)
        seq = render_sequence(rng, config, camera=camera)
        masks = list(flaw_sequence(seq.labels, flaw_rng, flicker=args.flicker)[0] if args.realistic else seq.labels)
        preds = detector.predict_batch(masks, batch_size=16)
        tips = np.array([p.tips for p in preds])
        conf = np.array([p.confidence for p in preds])
        true = seq.tips
        valid = seq.tips_inside.all(axis=1)
        frames = np.arange(len(seq))
        metrics.setdefault("truth", []).append(motion_metrics(frames, true, seq.fps))
        for rate, step in (("30 fps", 1), ("7.5 fps", 4)):
            # a 7.5 fps video numbers its frames 0, 1, 2, ... as a 30 fps one does
            f, d, c, t, v = frames[:len(frames[::step])], tips[::step], conf[::step], true[::step], valid[::step]
            for label, mode, gate in MODES:
                for fill in (False, True):
                    tr = track_detections(f, d, c, mode=mode, gate=gate, fill_hidden=fill,
                                          fill_options={"max_anchor_distance": cap})
                    out = tr.associated if mode == "none" else tr.tips
                    scores.setdefault((rate, label, fill), []).append(_rmse(out, t, v))
                    if label == "offline" and rate == "30 fps":
                        name = "ToolTipNet, offline" + (", hidden tips filled" if fill else "")
                        metrics.setdefault(name, []).append(motion_metrics(f, tr.tips, seq.fps))
            t0 = time.perf_counter()
            fill = fill_hidden_tips(f, d, max_anchor_distance=cap)
            t_fill += time.perf_counter() - t0
            n_fill += len(f)
            before, after = _rmse(d, t, v), _rmse(fill.tips, t, v)
            filled = fill.inferred.any(axis=1)[v]
            moved[rate][0] += int(filled.sum())
            moved[rate][1] += int(((before >= DEFAULT_THRESHOLD_PX) & (after < DEFAULT_THRESHOLD_PX)).sum())
            moved[rate][2] += int(((before < DEFAULT_THRESHOLD_PX) & (after >= DEFAULT_THRESHOLD_PX)).sum())
            if rate == "30 fps":
                filled_error = tip_errors(fill.tips[v], t[v])[:, 1]
                by_distance += list(zip(fill.anchor_distance[v][filled], fill.anchor_path[v][filled],
                                        after[filled], before[filled], filled_error[filled],
                                        np.full(int(filled.sum()), seed)))
                if shown is None or fill.filled_frames > shown[0]:
                    shown = (fill.filled_frames, s, t, d, fill.tips, fill.inferred.any(axis=1))
            noisy = t + noise_rng.normal(0.0, 1.0, t.shape)
            truth_fills[rate] += fill_hidden_tips(f, noisy, max_anchor_distance=cap).filled_frames
        print(f"seed {seed}, sequence {s}: {len(seq)} frames, both tips on the image in {int(valid.sum())}, "
              f"{time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n{args.sequences} sequences of {args.frames} frames, seed {' '.join(map(str, args.seed))}"
          + ((", flickering flawed masks" if args.flicker else ", flawed masks") if args.realistic else "") + "; "
          f"fill_hidden_tips {1000 * t_fill / n_fill:.3f} ms per frame; max_anchor_distance {cap}\n")
    print("| frame rate | smoothing | accuracy | mean RMSE px | with the fill: accuracy | mean RMSE px |")
    print("|---|---|---:|---:|---:|---:|")
    for rate in moved:
        for label, _, _ in MODES:
            cells = []
            for fill in (False, True):
                r = np.concatenate(scores[(rate, label, fill)])
                cells += [f"{np.mean(r < DEFAULT_THRESHOLD_PX):.3f}", f"{np.mean(r[np.isfinite(r)]):.2f}"]
            print(f"| {rate} | {label} | " + " | ".join(cells) + " |")
    print("\n| frame rate | frames filled | fixed | broken | fills on the true tips (1 px noise) |")
    print("|---|---:|---:|---:|---:|")
    for rate, (filled, fixed, broken) in moved.items():
        print(f"| {rate} | {filled} | {fixed} | {broken} | {truth_fills[rate]} |")
    print("\n| frames to the nearest frame showing both jaws (30 fps) | filled frames | their accuracy | without the "
          "fill | filled tips within 10 px | their mean confidence |")
    print("|---|---:|---:|---:|---:|---:|")
    dist = np.array(by_distance, float).reshape(-1, 6)
    confidence = fill_confidence(dist[:, 1])
    tip_hit = np.nan_to_num(dist[:, 4], nan=np.inf) < DEFAULT_THRESHOLD_PX
    for lo, hi in DISTANCE_BINS:
        sel = (dist[:, 0] >= lo) & (dist[:, 0] < hi)
        label = f"{lo}-{hi - 1}" if hi < 10_000 else f"{lo}+"
        cells = ([f"{np.mean(dist[sel, col] < DEFAULT_THRESHOLD_PX):.2f}" for col in (2, 3)]
                 + [f"{np.mean(tip_hit[sel]):.2f}", f"{np.mean(confidence[sel]):.2f}"] if sel.any() else ["-"] * 4)
        print(f"| {label} | {int(sel.sum())} | " + " | ".join(cells) + " |")
    _report_fill_confidence(dist, tip_hit, confidence, args.fit_out, args.fit_check)

    print("\nmotion metrics against the true tips' (median |relative error| for opening and path length, median "
          "|difference| for LDLJ and SPARC; in brackets Spearman's rank correlation over the sequences)\n")
    print("| source | " + " | ".join(METRICS) + " |")
    print("|---|" + "---:|" * len(METRICS))
    for name in metrics:
        if name == "truth":
            continue
        cells = []
        for metric in METRICS:
            est = np.array([getattr(m, metric) for m in metrics[name]], float)
            ref = np.array([getattr(m, metric) for m in metrics["truth"]], float)
            ok = np.isfinite(est) & np.isfinite(ref)
            relative = metric in ("opening_mean", "path_length")
            err = np.abs(est[ok] - ref[ok]) / (np.abs(ref[ok]) if relative else 1.0)
            rho = spearmanr(est[ok], ref[ok]).statistic if ok.sum() > 2 else float("nan")
            cells.append(f"{np.median(err):.3f} ({rho:.2f})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.figure is not None and shown is not None:
        _plot_opening(args.figure, *shown[1:])
        print(f"\nwrote {args.figure}")


def _report_fill_confidence(dist: np.ndarray, tip_hit: np.ndarray, confidence: np.ndarray, fit_out: Path | None,
                            fit_check: Path | None) -> None:
    """How well the filled tips' confidence predicts a hit (30 fps), and the fits and checks of candidate maps."""
    if not len(dist):
        return
    constant = np.full(len(tip_hit), tip_hit.mean())
    print(f"\nfilled tips' confidence, {len(tip_hit)} tips, {tip_hit.mean():.3f} within 10 px: Brier "
          f"{brier_score(confidence, tip_hit):.4f} (a constant {brier_score(constant, tip_hit):.4f}), ECE "
          f"{expected_calibration_error(confidence, tip_hit):.4f}, AUROC {auroc(confidence, tip_hit):.3f}")
    bins = reliability_bins(confidence, tip_hit, 5)
    print("| confidence | tips | mean confidence | within 10 px |\n|---|---:|---:|---:|")
    for lo, hi, n, c, a in zip(bins.edges[:-1], bins.edges[1:], bins.count, bins.confidence, bins.accuracy):
        if n:
            print(f"| {lo:.1f}-{hi:.1f} | {n} | {c:.2f} | {a:.2f} |")
    features = {name: feature(dist[:, 0], dist[:, 1]) for name, feature in FILL_FEATURES.items()}
    scored = []
    seeds = np.unique(dist[:, 5])
    if fit_out is not None and len(seeds) > 1:
        print("\neach seed's filled tips scored by the curve fitted on the other seeds (Brier / AUROC):")
        print("| input | " + " | ".join(f"seed {int(s)}" for s in seeds) + " | mean Brier |")
        print("|---|" + "---:|" * (len(seeds) + 1))
        for name, z in features.items():
            cells, briers = [], []
            for held in seeds:
                out = dist[:, 5] == held
                a, b = logistic_fit(z[~out], tip_hit[~out])
                p = logistic(_weighted(z[out], a) + b)
                briers.append(brier_score(p, tip_hit[out]))
                cells.append(f"{briers[-1]:.4f} / {auroc(p, tip_hit[out]):.3f}")
            print(f"| {name} | " + " | ".join(cells) + f" | {np.mean(briers):.4f} |")
    if fit_out is not None:
        fits = {name: logistic_fit(z, tip_hit) for name, z in features.items()}
        fit_out.parent.mkdir(parents=True, exist_ok=True)
        fit_out.write_text(json.dumps(fits, indent=1))
        print(f"\nwrote {fit_out}: (a, b) of P = 1 / (1 + exp(-(a z + b))) for z = {', '.join(FILL_FEATURES)}")
        scored.append(("fitted here", fits))
    if fit_check is not None:
        scored.append((str(fit_check), json.loads(fit_check.read_text())))
    for source, fits in scored:
        for name, (a, b) in fits.items():
            p = logistic(_weighted(features[name], a) + b)
            print(f"{source}, {name}: a {np.round(a, 4).tolist()}, b {b:.4f}; Brier {brier_score(p, tip_hit):.4f}, ECE "
                  f"{expected_calibration_error(p, tip_hit):.4f}, AUROC {auroc(p, tip_hit):.3f}")


def _weighted(z: np.ndarray, a) -> np.ndarray:
    """``a z`` for one input (M,), ``z @ a`` for several (M, K)."""
    return z @ np.asarray(a, float) if z.ndim > 1 else float(a) * z


def _plot_opening(path: Path, sequence: int, true: np.ndarray, detected: np.ndarray, filled: np.ndarray,
                  inferred: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.arange(len(true))
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=120)
    ax.plot(frames, jaw_opening(true), "k--", lw=1.2, label="true tips")
    ax.plot(frames, jaw_opening(detected), color="tab:red", lw=1.2, label="ToolTipNet, frame by frame")
    filled_opening = jaw_opening(filled)
    ax.plot(frames, filled_opening, color="tab:blue", lw=1.2, alpha=0.8, label="hidden tips filled")
    ax.plot(frames[inferred], filled_opening[inferred], "o", ms=3, color="tab:blue", label="a filled frame")
    ax.set_xlabel("frame (30 fps)")
    ax.set_ylabel("jaw opening (px)")
    ax.set_title(f"simulated sequence {sequence}: where a jaw hides, the detector gives both tips on the other")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
