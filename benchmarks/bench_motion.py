"""Skill metrics from tracked tips against the same metrics from the true tips, on simulated sequences.

    python benchmarks/bench_motion.py [--sequences 12] [--frames 90] [--seed 5] [--checkpoint DIR_OR_CKPT]

Each sequence is rendered by the simulator (``tooltipnet simulate-sequence``'s motion: joints and pose as sums of
sinusoids, 30 fps). Its true tips give the reference metrics (:func:`tooltipnet.downstream.motion.motion_metrics`).
The same metrics are then computed from:

* ToolTipNet (the bundled model unless ``--checkpoint``), tracked as ``tooltipnet track`` tracks, with offline
  smoothing, without (``--smoothing none``), and with ``--fill-hidden --gate`` (a jaw hidden for some frames put
  back from the frames around them);
* an oracle: the true tips plus Gaussian noise of 2 px per coordinate, with and without smoothing, which shows
  what detection noise alone does to each metric.

Printed per source: the median relative error of each length and speed metric, the median absolute difference
of the two smoothness measures (LDLJ, SPARC), and Spearman's rank correlation of each metric with the truth over
the sequences. Skill studies compare people and trials, so a metric that ranks the sequences as the truth does is
useful even where its values are biased.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import spearmanr

from tooltipnet.downstream.motion import motion_metrics
from tooltipnet.downstream.tracking import DEFAULT_GATE, run_detector, track_detections
from tooltipnet.models.detector import TipDetector
from tooltipnet.sim.sequences import SequenceConfig, default_camera, render_sequence

RELATIVE = ("path_length", "mean_speed", "speed_p95", "opening_mean", "workspace")
ABSOLUTE = ("log_dimensionless_jerk", "spectral_arc_length")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=12)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--sigma", type=float, default=2.0, help="oracle noise per coordinate, px")
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    config = SequenceConfig(n_frames=args.frames)
    camera = default_camera(640, 512, 800.0)
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    found: dict[str, list] = {}
    start = time.perf_counter()
    for s in range(args.sequences):
        seq = render_sequence(rng, config, camera=camera)
        frames = np.arange(len(seq))
        found.setdefault("truth", []).append(motion_metrics(frames, seq.tips, seq.fps))
        (detections,) = run_detector(seq.frames(), detector)[1].values()  # once, for every way of tracking them
        tips, confidence = np.array(detections["tips"]), np.array(detections["confidence"])
        for name, mode, extra in (("ToolTipNet, offline smoothing", "offline", {}),
                                  ("ToolTipNet, no smoothing", "none", {}),
                                  ("ToolTipNet, offline, --fill-hidden --gate", "offline",
                                   {"fill_hidden": True, "gate": DEFAULT_GATE})):
            trajectory = track_detections(frames, tips, confidence, mode, **extra)
            found.setdefault(name, []).append(motion_metrics(trajectory.frames, trajectory.tips, seq.fps))
        noisy = seq.tips + rng.normal(0.0, args.sigma, seq.tips.shape)
        for mode, name in (("offline", f"oracle sigma={args.sigma:g}, offline smoothing"),
                           ("none", f"oracle sigma={args.sigma:g}, no smoothing")):
            trajectory = track_detections(frames, noisy, None, mode=mode)
            found.setdefault(name, []).append(motion_metrics(frames, trajectory.tips if mode != "none" else noisy,
                                                             seq.fps))
        print(f"sequence {s}: {len(seq)} frames, true path {found['truth'][-1].path_length:.0f} px, "
              f"{time.perf_counter() - start:.0f} s", flush=True)

    def values(name: str, metric: str) -> np.ndarray:
        return np.array([getattr(m, metric) for m in found[name]], float)

    print(f"\n{args.sequences} sequences of {args.frames} frames at {config.fps:g} fps, seed {args.seed}; "
          "median |relative error| (lengths, speeds, workspace) or median |difference| (LDLJ, SPARC) against the "
          "true tips' metrics, and in brackets Spearman's rank correlation with them over the sequences\n")
    print("| source | " + " | ".join(RELATIVE + ABSOLUTE) + " |")
    print("|---|" + "---:|" * (len(RELATIVE) + len(ABSOLUTE)))
    truth_row = " | ".join(f"{np.median(values('truth', m)):.3g}" for m in RELATIVE + ABSOLUTE)
    print(f"| truth (median value) | {truth_row} |")
    for name in found:
        if name == "truth":
            continue
        cells = []
        for metric in RELATIVE + ABSOLUTE:
            est, true = values(name, metric), values("truth", metric)
            ok = np.isfinite(est) & np.isfinite(true)
            error = np.abs(est[ok] - true[ok]) / (np.abs(true[ok]) if metric in RELATIVE else 1.0)
            rho = spearmanr(est[ok], true[ok]).statistic if ok.sum() > 2 else float("nan")
            cells.append(f"{np.median(error):.3f} ({rho:.2f})" if ok.any() else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
