"""Train the CPU preset end to end, export it, and score it on test splits.

    # the full run (about 85 minutes of wall time on 2 shared cores; the schedule follows the clock):
    .venv/bin/python benchmarks/train_cpu_preset.py --data /work/data/sim9915 --data /work/data/realistic_train3000 \
        --out runs/cpu --test /work/data/sim9915 --test /work/data/realistic1000

    # score a run that already finished (or its best checkpoint so far) without training:
    .venv/bin/python benchmarks/train_cpu_preset.py --out runs/cpu --skip-train --test /work/data/sim9915

Prints the training time (from the run's checkpoint), then per test folder the RMSE mean / median, accuracy (< 10 px)
and coverage, with the metrics of tooltipnet.eval.metrics, in pixels of the 640x512 masks. The exported weights
(safetensors + JSON) go to OUT/export.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def best_checkpoint(run: Path) -> Path:
    found = sorted((run / "checkpoints").glob("best-*.ckpt"))
    if found:
        return found[-1]
    last = run / "checkpoints" / "last.ckpt"
    if last.is_file():
        return last
    sys.exit(f"error: {run}: no checkpoint yet")


def score(detector, folder: Path, split: str, limit: int | None, batch: int = 32) -> dict:
    from tqdm import tqdm

    from tooltipnet.eval.metrics import frame_rmse, summarize
    from tooltipnet.training.data import load_samples, read_labels

    samples = load_samples(folder, split)[:limit]
    preds, truth = [], []
    for i in tqdm(range(0, len(samples), batch), desc=f"{folder.name}:{split}", unit="batch"):
        chunk = samples[i:i + batch]
        out = detector.predict_batch([read_labels(s.path) for s in chunk], batch_size=batch)
        preds += [p.tips for p in out]
        truth += [s.tips for s in chunk]
    rmse = frame_rmse(np.array(preds), np.array(truth))
    return summarize(rmse).to_dict()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", default=[], help="training folder(s)")
    ap.add_argument("--out", required=True, type=Path, help="run folder")
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.yaml"))
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--test", action="append", default=[], type=Path, help="folder(s) whose test split to score")
    ap.add_argument("--split", default="test", help="test, train or all")
    ap.add_argument("--limit", type=int, default=None, help="score only the first N test masks")
    args = ap.parse_args()

    import torch

    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.export import export_weights

    if not args.skip_train:
        from tooltipnet.training.run import train

        t0 = time.time()
        train(args.config, args.data, args.out, args.overrides, resume=args.resume, progress=False)
        print(f"wall time of this invocation: {(time.time() - t0) / 60:.1f} min")
    ckpt = best_checkpoint(args.out)
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    print(f"checkpoint {ckpt}: epoch {state['epoch']}, step {state['global_step']}, "
          f"training time {state.get('train_seconds', float('nan')) / 60:.1f} min")
    detector = TipDetector.from_checkpoint(ckpt)
    weights = export_weights(detector, args.out / "export", {"checkpoint": str(ckpt)})
    print(f"exported {weights} ({weights.stat().st_size / 1e6:.1f} MB)")
    for folder in args.test:
        s = score(detector, folder, args.split, args.limit)
        print(f"{folder} [{args.split}]: {s['n_frames']} masks, RMSE mean {s['rmse_mean']:.2f} px, median "
              f"{s['rmse_median']:.2f} px, accuracy {s['accuracy']:.3f}, coverage {s['coverage']:.3f}")


if __name__ == "__main__":
    main()
