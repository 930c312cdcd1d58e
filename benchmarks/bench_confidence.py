"""How far a detector's confidence can be trusted on masks its calibration was not fitted on: per set, the tip hit
rate (within 10 px), the tip ECE of the raw and of the calibrated confidence, the AUROC of the confidence for
telling hits from misses, and the coverage / accuracy of answering only above a calibrated frame confidence
(``predict --min-confidence T``).

    python benchmarks/bench_confidence.py [--checkpoint DIR_OR_CKPT] [--calibration clean] \
        [-d clean=data/clean77 -d realistic=data/real78] [--out figures_dir]

The default sets are the held-out folders of ``reproduce_table1.py``'s data root: simulator seed 77 (clean) and 78
(realistic), every frame with a gripper (``--tips-inside``: only those whose two tips lie inside the image); the
bundled calibration was fitted on every frame of seed 79 (realistic), its ``--calibration clean`` on every frame of
seed 80 (clean). Prints Markdown tables and,
with ``--out``, writes the reliability diagram of each set (raw and calibrated tip confidence).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tooltipnet.eval.calibration import HeldOutCalibration, measure_calibration, plot_reliability
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.models.detector import TipDetector

DEFAULT_SETS = ("clean=clean77", "realistic=real78")
THRESHOLDS = (0.0, 0.3, 0.5, 0.7, 0.8)


def measure(detector: TipDetector, folder: Path, split: str, tips_inside: bool) -> tuple[int, HeldOutCalibration]:
    """The number of frames of one dataset folder (with ``tips_inside``, only those whose two tips lie inside the
    image) and the detector's calibration measured on them."""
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
    return len(preds), measure_calibration(calibration, raw, tips, true, thresholds=np.array(THRESHOLDS))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the bundled model (with its calibration)")
    parser.add_argument("-d", "--dataset", action="append", default=None, help="NAME=DIR (repeat)")
    parser.add_argument("--data-root", type=Path, default=Path("data"), help="where the default sets live")
    parser.add_argument("--split", default="all")
    parser.add_argument("--tips-inside", action="store_true",
                        help="only frames whose two tips lie inside the image (the calibration is fitted on all)")
    parser.add_argument("--calibration", default=None,
                        help="clean, or a calibration .json (default: the one fitted on flawed masks)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the reliability diagrams")
    args = parser.parse_args()
    detector = (TipDetector.pretrained(calibration=args.calibration) if args.checkpoint is None
                else TipDetector.from_checkpoint(args.checkpoint, calibration=args.calibration))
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
    for name, (frames, m) in results.items():
        metrics = m.metrics()
        print(f"| {name} | {frames} | {m.tip_hit.size} | {m.tip_hit.mean():.3f} | {metrics['tip_ece_raw']:.3f} -> "
              f"{metrics['tip_ece_calibrated']:.3f} | {metrics['tip_auroc']:.2f} |")
    print("\nAnswering only where the calibrated frame confidence reaches T (coverage / accuracy of the answered):\n")
    print("| T | " + " | ".join(results) + " |")
    print("|---|" + "---|" * len(results))
    for i, t in enumerate(THRESHOLDS):
        cells = [f"{m.selective.coverage[i]:.3f} / {m.selective.accuracy_answered[i]:.3f}" for _, m in results.values()]
        print(f"| {'none' if t == 0 else t} | " + " | ".join(cells) + " |")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for name, (_, m) in results.items():
            suffix = f"-{Path(args.calibration).stem}" if args.calibration else ""  # clean -> ...-clean.png
            path = plot_reliability(args.out / f"calibration-heldout-{name}{suffix}.png",
                                    {"raw": (m.tip_raw, m.tip_hit), "calibrated": (m.tip_calibrated, m.tip_hit)},
                                    title=f"Tip confidence on held-out {name} masks")
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
