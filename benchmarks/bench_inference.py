"""Inference speed from a decoded mask array to tips: the bundled model in PyTorch (float32, bf16 autocast) and in
onnxruntime (float32, int8), and the paper's preset (HRNet-w32 at 512x640, untrained weights: speed does not
depend on them), in one run, two threads. Every row goes through ``TipDetector.predict_batch`` (label checks,
resizing, decoding), as a user's call does.

    python benchmarks/bench_inference.py [--checkpoint DIR_OR_CKPT] [--masks data/sim9915] [--paper-reps 3]

Prints milliseconds per mask at batch 1 and batch 32 and the ratio paper / bundled. Timings on this machine drift by
up to 2x over minutes, so only ratios measured in the same run are compared.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from tooltipnet.demo import SAMPLES_DIR
from tooltipnet.io.coco import read_coco
from tooltipnet.models.detector import TipDetector
from tooltipnet.models.export import export_onnx, export_onnx_int8
from tooltipnet.models.network import ToolTipNet
from tooltipnet.training.config import load_config


def load_masks(folder: Path, n: int) -> list[np.ndarray]:
    images = read_coco(folder / "annotations.json")
    return [cv2.imread(str(folder / img.file_name), cv2.IMREAD_UNCHANGED) for img in images[:n]]


def ms_per_mask(fn, masks: list[np.ndarray], batch: int, reps: int) -> float:
    chunks = [masks[i:i + batch] for i in range(0, len(masks), batch)]
    chunks = [c for c in chunks if len(c) == batch] or [masks[:batch]]
    fn(chunks[0])  # warm-up
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        n = 0
        for c in chunks:
            fn(c)
            n += len(c)
        best = min(best, (time.perf_counter() - t0) * 1000 / n)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: the bundled model")
    parser.add_argument("--masks", type=Path, default=SAMPLES_DIR / "clean")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--paper-reps", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    masks = load_masks(args.masks, 64)
    while len(masks) < 64:
        masks = masks + masks
    masks = masks[:64]

    detector = (TipDetector.from_checkpoint(args.checkpoint, threads=args.threads) if args.checkpoint
                else TipDetector.pretrained(threads=args.threads))
    results: dict[str, dict[int, float]] = {}
    results["bundled, PyTorch"] = {b: ms_per_mask(lambda c: detector.predict_batch(c, batch_size=b), masks, b,
                                                  args.reps) for b in (1, 32)}
    fp32 = np.stack([p.tips for p in detector.predict_batch(masks, batch_size=32)])
    detector.precision = "bf16"
    results["bundled, PyTorch, bf16 autocast"] = {
        b: ms_per_mask(lambda c: detector.predict_batch(c, batch_size=b), masks, b, args.reps) for b in (1, 32)}
    bf16 = np.stack([p.tips for p in detector.predict_batch(masks, batch_size=32)])
    detector.precision = "32"
    int8_masks = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for name in ("clean", "flawed")
                  for f in sorted((SAMPLES_DIR / name / "masks").glob("*.png"))]
    answers = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, runtime, export in (("bundled, onnxruntime", "onnx", lambda p: export_onnx(detector, p)),
                                      ("bundled, onnxruntime int8", "onnx-int8",
                                       lambda p: export_onnx_int8(detector, p, int8_masks))):
            detector.use_onnx(export(Path(tmp) / f"{runtime}.onnx"), runtime)
            results[name] = {b: ms_per_mask(lambda c: detector.predict_batch(c, batch_size=b), masks, b, args.reps)
                             for b in (1, 32)}
            answers[name] = np.stack([p.tips for p in detector.predict_batch(masks, batch_size=32)])

    paper_cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "paper.yaml").model
    paper = TipDetector(ToolTipNet(paper_cfg), threads=args.threads)
    results["paper preset (HRNet-w32, 512x640), PyTorch"] = {
        1: ms_per_mask(lambda c: paper.predict_batch(c, batch_size=1), masks[:4], 1, args.paper_reps),
        32: ms_per_mask(lambda c: paper.predict_batch(c, batch_size=32), masks[:32], 32, args.paper_reps),
    }
    print(f"threads: {args.threads}; masks: {args.masks}")
    print("| model | ms/mask, batch 1 | ms/mask, batch 32 |")
    print("|---|---:|---:|")
    for name, r in results.items():
        print(f"| {name} | {r[1]:.1f} | {r[32]:.1f} |")
    ref = results["paper preset (HRNet-w32, 512x640), PyTorch"]
    shift = np.linalg.norm(bf16 - fp32, axis=-1)
    print(f"bf16 autocast moves the tips by {np.median(shift):.3f} px median, {shift.max():.3f} px max "
          f"(against float32, {len(masks)} masks)")
    shift = np.linalg.norm(answers["bundled, onnxruntime int8"] - fp32, axis=-1)
    print(f"int8 onnxruntime moves the tips by {np.median(shift):.3f} px median, {shift.max():.3f} px max")
    for name in ("bundled, PyTorch", "bundled, PyTorch, bf16 autocast", "bundled, onnxruntime",
                 "bundled, onnxruntime int8"):
        r = results[name]
        print(f"paper / {name}: {ref[1] / r[1]:.0f}x at batch 1, {ref[32] / r[32]:.0f}x at batch 32")


if __name__ == "__main__":
    main()
