"""How far a detector's confidence can be trusted on masks its calibration was not fitted on: per set, the tip hit
rate (within 10 px), the tip ECE of the raw and of the calibrated confidence, the AUROC of the confidence for
telling hits from misses, and the coverage / accuracy of answering only above a calibrated frame confidence
(``predict --min-confidence T``).

    python benchmarks/bench_confidence.py [--checkpoint DIR_OR_CKPT] \
        [-d clean=data/clean77 -d realistic=data/real78] [--out figures_dir]

The default sets are the held-out folders of ``reproduce_table1.py``'s data root: simulator seed 77 (clean) and 78
(realistic), every frame with a gripper (``--tips-inside``: only those whose two tips lie inside the image); the
bundled calibration was fitted on every frame of seed 79. Prints Markdown tables and,
with ``--out``, writes the reliability diagram of each set (raw and calibrated tip confidence).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tooltipnet.eval.calibration import (auroc, expected_calibration_error, frame_raw_confidence, plot_reliability,
                                         selective_curve, tip_hits)
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.models.detector import TipDetector

DEFAULT_SETS = ("clean=clean77", "realistic=real78")
THRESHOLDS = (0.0, 0.3, 0.5, 0.7, 0.8)


def measure(detector: TipDetector, folder: Path, split: str, tips_inside: bool) -> dict:
    """Raw and calibrated confidences of one dataset folder's frames (with ``tips_inside``, only those whose two
    tips lie inside the image)."""
    truth = load_dataset_dir(folder, split=split, tips_inside=tips_inside)
    labels = [truth.read_labels(f)[0] for f in truth.frames]
    true = np.stack([f.tips for f in truth.frames])
    calibration, detector.calibration = detector.calibration, None  # raw answers; the maps are applied below
    try:
        preds = detector.predict_batch(labels, batch_size=32)
    finally:
        detector.calibration = calibration
    tips = np.stack([p.tips for p in preds])
    raw = np.stack([p.confidence for p in preds])
    answered = np.isfinite(tips).all(axis=(1, 2))
    hits = tip_hits(tips[answered], true[answered])
    raw_a = raw[answered]
    frame_conf = np.full(len(preds), np.nan)
    frame_conf[answered] = calibration.frame(frame_raw_confidence(raw_a))
    return {"frames": len(preds), "answered": int(answered.sum()), "tip_hits": hits, "raw": raw_a,
            "calibrated": calibration.tip(raw_a.ravel()).reshape(raw_a.shape),
            "frame_conf": frame_conf, "rmse": frame_rmse(tips, true)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the bundled model (with its calibration)")
    parser.add_argument("-d", "--dataset", action="append", default=None, help="NAME=DIR (repeat)")
    parser.add_argument("--data-root", type=Path, default=Path("data"), help="where the default sets live")
    parser.add_argument("--split", default="all")
    parser.add_argument("--tips-inside", action="store_true",
                        help="only frames whose two tips lie inside the image (the calibration is fitted on all)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the reliability diagrams")
    args = parser.parse_args()
    detector = (TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint))
    if detector.calibration is None:
        parser.error(f"{args.checkpoint}: no calibration beside it (run `tooltipnet calibrate-confidence` first)")
    specs = args.dataset or [f"{name}={args.data_root / sub}" for name, sub in (s.split("=") for s in DEFAULT_SETS)]
    results = {}
    for spec in specs:
        name, folder = spec.split("=", 1)
        results[name] = measure(detector, Path(folder), args.split, args.tips_inside)
    print(f"detector: {detector.meta.get('source', args.checkpoint or 'bundled')}; calibration: "
          f"{detector.meta.get('calibration')}\n")
    print("| set | frames | tips | hit rate (< 10 px) | tip ECE raw -> calibrated | AUROC |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        hits = r["tip_hits"].ravel()
        print(f"| {name} | {r['frames']} | {hits.size} | {hits.mean():.3f} | "
              f"{expected_calibration_error(r['raw'].ravel(), hits):.3f} -> "
              f"{expected_calibration_error(r['calibrated'].ravel(), hits):.3f} | "
              f"{auroc(r['raw'].ravel(), hits):.2f} |")
    print("\nAnswering only where the calibrated frame confidence reaches T (coverage / accuracy of the answered):\n")
    print("| T | " + " | ".join(results) + " |")
    print("|---|" + "---|" * len(results))
    curves = {name: selective_curve(r["frame_conf"], r["rmse"], thresholds=np.array(THRESHOLDS))
              for name, r in results.items()}
    for i, t in enumerate(THRESHOLDS):
        cells = [f"{c.coverage[i]:.3f} / {c.accuracy_answered[i]:.3f}" for c in curves.values()]
        print(f"| {'none' if t == 0 else t} | " + " | ".join(cells) + " |")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for name, r in results.items():
            hits = r["tip_hits"].ravel()
            path = plot_reliability(args.out / f"calibration-heldout-{name}.png",
                                    {"raw": (r["raw"].ravel(), hits), "calibrated": (r["calibrated"].ravel(), hits)},
                                    title=f"Tip confidence on held-out {name} masks")
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
