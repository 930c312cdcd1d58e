"""Putting back a jaw hidden for some frames (``tooltipnet track --fill-hidden``), measured on simulated sequences.

    python benchmarks/bench_hidden_tips.py [--sequences 20] [--frames 90] [--seed 6] [--checkpoint DIR_OR_CKPT]
        [--figure docs/figures/bench-hidden-tips.png] [--realistic [--flicker]]

Each sequence is rendered by the simulator (``tooltipnet simulate-sequence``'s motion, 30 fps) and every mask goes
through the bundled model (or ``--checkpoint``). The detections are then tracked as ``tooltipnet track`` tracks
them, with and without ``fill_hidden``, and scored frame by frame against the true tips (the frames whose two tips
lie on the image, best pairing, as Table 1). Printed:

* accuracy (< 10 px) and mean RMSE for each smoothing mode (and offline with ``--gate``) with and without the
  fill, the frames filled, and the frames the fill moved across 10 px either way;
* the filled frames' accuracy by how many frames away the nearest frame showing both jaws was;
* the same at 7.5 fps (every fourth frame), where jaws close four times as fast per frame, and the fills on the
  true tips themselves (with 1 px of noise), which only a real closure mistaken for a hidden jaw can cause;
* the median error and rank correlation (Spearman, over the sequences) of the jaw-opening and smoothness metrics
  of ``tooltipnet motion``, with and without the fill;
* ``--realistic``: the masks get the flaws of ``tooltipnet simulate-sequence --realistic`` before the model sees
  them (:func:`tooltipnet.sim.flaws.flaw_sequence`: one kind and amount of flaw per sequence, the same random
  choices in every frame); ``--flicker`` places them afresh in each frame, a harsher test;
* ``--figure``: the jaw opening over time in the sequence with the most filled frames (truth, detections, filled).

The fill's parameters were chosen on the first 20 sequences of seed 5 (``--seed 5``); the default seed is another.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from tooltipnet.downstream.hidden_tips import fill_hidden_tips
from tooltipnet.downstream.motion import jaw_opening, motion_metrics
from tooltipnet.downstream.tracking import DEFAULT_GATE, track_detections
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse
from tooltipnet.models.detector import TipDetector
from tooltipnet.sim.flaws import flaw_sequence
from tooltipnet.sim.sequences import SequenceConfig, default_camera, render_sequence

#: (label, smoothing mode, innovation gate): ``tooltipnet track --smoothing MODE [--gate]``
MODES = (("none", "none", None), ("online", "online", None), ("offline", "offline", None),
         ("offline, gated", "offline", DEFAULT_GATE))
DISTANCE_BINS = ((1, 3), (3, 6), (6, 10), (10, 20), (20, 10_000))
METRICS = ("opening_mean", "log_dimensionless_jerk", "spectral_arc_length", "path_length")


def _rmse(tips: np.ndarray, true: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-frame RMSE of the valid frames, inf where there is no answer (a miss)."""
    r = frame_rmse(tips[valid], true[valid])
    return np.where(np.isnan(r), np.inf, r)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=20)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--figure", type=Path, default=None, help="PNG of the opening over time")
    parser.add_argument("--realistic", action="store_true", help="flawed masks, as simulate-sequence --realistic")
    parser.add_argument("--flicker", action="store_true", help="with --realistic: flaws placed afresh per frame")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)

    rng = np.random.default_rng(args.seed)  # the sequences alone draw from it, so a seed gives the same ones here
    noise_rng = np.random.default_rng(args.seed + 1_000)  # as in any script that renders with render_sequence
    flaw_rng = np.random.default_rng(args.seed + 2_000)
    config = SequenceConfig(n_frames=args.frames)
    camera = default_camera(640, 512, 800.0)
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    scores: dict[tuple[str, str, bool], list[np.ndarray]] = {}
    moved = {rate: [0, 0, 0] for rate in ("30 fps", "7.5 fps")}  # filled frames, fixed, broken (offline)
    by_distance: list[tuple[float, float]] = []
    truth_fills = {rate: 0 for rate in moved}
    metrics: dict[str, list] = {}
    shown: tuple | None = None  # (filled frames, sequence, true, detected, filled tips, inferred)
    t_fill = 0.0
    n_fill = 0
    start = time.perf_counter()
    for s in range(args.sequences):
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
                    tr = track_detections(f, d, c, mode=mode, gate=gate, fill_hidden=fill)
                    out = tr.associated if mode == "none" else tr.tips
                    scores.setdefault((rate, label, fill), []).append(_rmse(out, t, v))
                    if label == "offline" and rate == "30 fps":
                        name = "ToolTipNet, offline" + (", hidden tips filled" if fill else "")
                        metrics.setdefault(name, []).append(motion_metrics(f, tr.tips, seq.fps))
            t0 = time.perf_counter()
            fill = fill_hidden_tips(f, d)
            t_fill += time.perf_counter() - t0
            n_fill += len(f)
            before, after = _rmse(d, t, v), _rmse(fill.tips, t, v)
            filled = fill.inferred.any(axis=1)[v]
            moved[rate][0] += int(filled.sum())
            moved[rate][1] += int(((before >= DEFAULT_THRESHOLD_PX) & (after < DEFAULT_THRESHOLD_PX)).sum())
            moved[rate][2] += int(((before < DEFAULT_THRESHOLD_PX) & (after >= DEFAULT_THRESHOLD_PX)).sum())
            if rate == "30 fps":
                by_distance += list(zip(fill.anchor_distance[v][filled], after[filled]))
                if shown is None or fill.filled_frames > shown[0]:
                    shown = (fill.filled_frames, s, t, d, fill.tips, fill.inferred.any(axis=1))
            noisy = t + noise_rng.normal(0.0, 1.0, t.shape)
            truth_fills[rate] += fill_hidden_tips(f, noisy).filled_frames
        print(f"sequence {s}: {len(seq)} frames, both tips on the image in {int(valid.sum())}, "
              f"{time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n{args.sequences} sequences of {args.frames} frames, seed {args.seed}"
          + ((", flickering flawed masks" if args.flicker else ", flawed masks") if args.realistic else "") + "; "
          f"fill_hidden_tips {1000 * t_fill / n_fill:.3f} ms per frame\n")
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
    print("\n| frames to the nearest frame showing both jaws (30 fps) | filled frames | their accuracy |")
    print("|---|---:|---:|")
    dist = np.array(by_distance, float).reshape(-1, 2)
    for lo, hi in DISTANCE_BINS:
        sel = (dist[:, 0] >= lo) & (dist[:, 0] < hi)
        label = f"{lo}-{hi - 1}" if hi < 10_000 else f"{lo}+"
        acc = f"{np.mean(dist[sel, 1] < DEFAULT_THRESHOLD_PX):.2f}" if sel.any() else "-"
        print(f"| {label} | {int(sel.sum())} | {acc} |")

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
