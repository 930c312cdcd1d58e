"""The SVD baseline on a tooltipnet dataset folder: RMSE, accuracy, coverage, ms per mask, and what the data is made
of (share of closed / open jaws, how the jaws were split, gripper sizes), so the paper's 28.14 px / 0.287 on its
simulated data can be compared with ours.

    .venv/bin/python benchmarks/bench_baseline.py /tmp/sim2000 --split test
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tooltipnet.baseline.svd import split_jaws
from tooltipnet.eval.report import evaluate_method
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.io.coco import read_coco
from tooltipnet.io.masks import read_mask
from tooltipnet.labels import Part


def _row(label: str, rmse: np.ndarray, threshold: float) -> str:
    answered = rmse[np.isfinite(rmse)]
    acc = float(np.mean(np.where(np.isfinite(rmse), rmse, np.inf) < threshold)) if rmse.size else float("nan")
    mean = float(answered.mean()) if answered.size else float("nan")
    med = float(np.median(answered)) if answered.size else float("nan")
    return f"  {label:<34} n={rmse.size:5d}  RMSE {mean:7.2f}  median {med:7.2f}  acc {acc:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="tooltipnet dataset folder (annotations.json + split.json)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--threshold", type=float, default=10.0)
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args()

    t0 = time.perf_counter()
    report = evaluate_method("svd", args.dataset, split=args.split, threshold_px=args.threshold, progress=True,
                             limit=args.limit)
    wall = time.perf_counter() - t0
    (dname, _), cell = next(iter(report.cells.items()))
    s = cell.summary
    print(f"dataset {args.dataset} split {args.split}: {s.n_frames} frames evaluated, "
          f"{len(report.skipped[dname])} skipped")
    print(f"SVD baseline: RMSE {s.rmse_mean:.2f} px (median {s.rmse_median:.2f}), accuracy {s.accuracy:.3f} "
          f"(< {args.threshold:g} px), coverage {s.coverage:.3f}, no answer {cell.no_answer_counts()}")
    si = cell.summary_identity
    if si is not None:
        print(f"  identity-aware: RMSE {si.rmse_mean:.2f} px, accuracy {si.accuracy:.3f}")
    print(f"time: {cell.ms_per_frame:.2f} ms per mask in the method, {1000 * wall / max(1, s.n_frames):.2f} ms per "
          f"mask with reading")
    print("paper (Yang et al. on the authors' sim data): RMSE 28.14 px, accuracy 0.287")

    # What the frames are made of.
    meta = {img.file_name: img.meta for img in read_coco(f"{args.dataset}/annotations.json")}
    truth = {f.name: f for f in load_dataset_dir(args.dataset, args.split, limit=args.limit).frames}
    q4, method, area, tip_gap, jaw_len = [], [], [], [], []
    for name in cell.frames:
        labels = read_mask(truth[name].mask_path)
        grip = labels == Part.GRIPPER
        method.append(split_jaws(grip).method)
        area.append(int(grip.sum()))
        tips = truth[name].tips
        tip_gap.append(float(np.linalg.norm(tips[0] - tips[1])))
        wrist = np.argwhere(labels == Part.WRIST)
        if len(wrist):
            wc = wrist.mean(axis=0)[::-1]
            jaw_len.append(float(np.linalg.norm(tips - wc, axis=1).mean()))
        else:
            jaw_len.append(float("nan"))
        q4.append(float(meta[name].get("joints", {}).get("q4", np.nan)))
    q4, area, tip_gap, jaw_len = map(np.asarray, (q4, area, tip_gap, jaw_len))
    method = np.asarray(method)
    rmse = cell.rmse
    print("\nby jaw opening q4 (rad):")
    for lo, hi, label in [(-1, 0.05, "closed (q4 <= 0.05)"), (0.05, 0.2, "nearly closed (0.05-0.2)"),
                          (0.2, 0.6, "open (0.2-0.6)"), (0.6, 2, "wide open (> 0.6)")]:
        sel = (q4 > lo) & (q4 <= hi)
        print(_row(f"{label} {sel.mean():.0%}", rmse[sel], args.threshold))
    print("by how the gripper fell into two jaws:")
    for m in ("components", "erosion", "axis"):
        sel = method == m
        print(_row(f"{m} {sel.mean():.0%}", rmse[sel], args.threshold))
    print("by distance between the two true tips (px):")
    for lo, hi in [(0, 10), (10, 30), (30, 80), (80, 1e9)]:
        sel = (tip_gap >= lo) & (tip_gap < hi)
        print(_row(f"{lo}-{hi if hi < 1e9 else 'inf'} px {sel.mean():.0%}", rmse[sel], args.threshold))
    pct = np.percentile(area, [10, 50, 90]).astype(int)
    jl = np.nanpercentile(jaw_len, [10, 50, 90]).round(0)
    print(f"gripper area px (10/50/90 %): {pct.tolist()}; wrist centroid to tip px (10/50/90 %): {jl.tolist()}")


if __name__ == "__main__":
    main()
