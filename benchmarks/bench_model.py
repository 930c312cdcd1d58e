"""Inference latency of ToolTipNet presets: milliseconds per mask from a decoded label map to tips.

    .venv/bin/python benchmarks/bench_model.py                       # CPU preset (random weights), PyTorch + ONNX
    .venv/bin/python benchmarks/bench_model.py --paper               # ... and the paper preset in the same run
    .venv/bin/python benchmarks/bench_model.py --checkpoint runs/cpu/export --batch 1 32
    .venv/bin/python benchmarks/bench_model.py --train --backbone resnet18 hrnet_w18_small --no-onnx --batch 1

``--train`` also times a training step (forward, loss, backward, Adam; batch 32, channels_last, the median of steps
3-6) for the CPU preset with each ``--backbone``, with the refiner switched off, and in each ``--precision`` (float32
``32``, bfloat16 autocast ``bf16``; ``train.precision: auto`` picks bf16 only on CPUs with bf16 units).

Latency does not depend on the weights' values, so without --checkpoint the presets are built from their configs.
Timed: ``TipDetector.predict_batch`` on label maps (one-hot, network, refiner, mapping back), median over repeats
after warm-up; the ONNX row times onnxruntime on the prepared one-hot tensor (the network alone). The machine is
shared and its speed drifts: compare rows of one run, not runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _median_ms(fn, repeats: int, per: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000 / per)
    return statistics.median(times)


def _masks(n: int, size=(640, 512)) -> list[np.ndarray]:
    from tooltipnet.training.synthetic import synthetic_instrument

    rng = np.random.default_rng(0)
    return [synthetic_instrument(rng, size)[0] for _ in range(n)]


def _detector(preset: str, checkpoint: str | None, threads: int):
    import torch

    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.network import ToolTipNet
    from tooltipnet.training.config import load_config

    if checkpoint:
        return TipDetector.from_checkpoint(checkpoint, threads)
    torch.manual_seed(0)
    cfg = load_config(ROOT / "configs" / f"{preset}.yaml")
    return TipDetector(ToolTipNet(cfg.model), {"preset": preset}, threads)


def train_step_ms(backbone: str, refine: bool, batch: int = 32, steps: int = 6, precision: str = "bf16") -> float:
    import torch

    from tooltipnet.training.config import load_config
    from tooltipnet.training.module import TipNetModule

    torch.manual_seed(0)
    cfg = load_config(ROOT / "configs" / "cpu.yaml", [f"model.backbone={backbone}", f"model.refine={refine}"])
    module = TipNetModule(cfg.to_dict())
    module.log = module.log_dict = lambda *a, **k: None
    rng = np.random.default_rng(0)
    from tooltipnet.training.synthetic import synthetic_instrument

    pairs = [synthetic_instrument(rng, tuple(cfg.model.frame_size)) for _ in range(batch)]  # what the loader gives
    data = {"labels": torch.from_numpy(np.stack([p[0] for p in pairs])),
            "tips": torch.from_numpy(np.stack([p[1] for p in pairs]).astype(np.float32)),
            "valid": torch.ones(batch, 2, dtype=torch.bool)}
    opt = torch.optim.Adam(module.parameters(), 1e-4)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss = module.training_step(data, 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append((time.perf_counter() - t) * 1000 / batch)
    return statistics.median(times[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="trained CPU-preset weights (exported folder or .ckpt)")
    ap.add_argument("--paper", action="store_true", help="also time the paper preset (hrnet_w32, 512x640)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--train", action="store_true", help="also time training steps")
    ap.add_argument("--backbone", nargs="+", default=["resnet18"], help="backbones for --train")
    ap.add_argument("--precision", nargs="+", default=["bf16"], choices=["32", "bf16"], help="arithmetic for --train")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    rows = []
    presets = [("cpu", args.checkpoint)] + ([("paper", None)] if args.paper else [])
    for preset, ckpt in presets:
        det = _detector(preset, ckpt, args.threads)
        for b in args.batch:
            masks = _masks(b)
            reps = args.repeats if preset == "cpu" else max(2, args.repeats // 5)
            det.predict_batch(masks, batch_size=b)  # warm-up (oneDNN picks kernels per shape)
            det.predict_batch(masks, batch_size=b)
            ms = _median_ms(lambda: det.predict_batch(masks, batch_size=b), reps, b)
            rows.append((preset, "pytorch", b, ms))
            print(f"{preset:6s} pytorch      batch {b:3d}: {ms:8.2f} ms/mask", flush=True)
        if preset == "cpu" and not args.no_onnx:
            from tooltipnet.models.export import OnnxTipModel, export_onnx

            with tempfile.TemporaryDirectory() as tmp:
                path = export_onnx(det, Path(tmp) / "model.onnx")
                model = OnnxTipModel(path, args.threads)
                for b in args.batch:
                    parts = torch.stack([det.frame_parts(m)[0] for m in _masks(b)]).numpy()
                    model(parts), model(parts)
                    ms = _median_ms(lambda: model(parts), args.repeats, b)
                    rows.append((preset, "onnxruntime", b, ms))
                    print(f"{preset:6s} onnxruntime  batch {b:3d}: {ms:8.2f} ms/mask (network on the one-hot input)",
                          flush=True)
    if args.train:
        from tooltipnet.hardware import cpu_has_fast_bf16

        print(f"CPU bf16 units (AMX or AVX-512 BF16): {'yes' if cpu_has_fast_bf16() else 'no'}")
        for backbone in args.backbone:
            for refine in (True, False):
                for precision in args.precision:
                    ms = train_step_ms(backbone, refine, precision=precision)
                    print(f"train  {backbone:22s} refiner {str(refine):5s} {precision:4s}: {ms:8.2f} ms/mask "
                          f"(batch 32)", flush=True)
    print()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, {args.threads} threads; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    by = {(p, r, b): ms for p, r, b, ms in rows}
    if args.paper:
        for b in args.batch:
            if ("paper", "pytorch", b) in by:
                ratio = by[("paper", "pytorch", b)] / by[("cpu", "pytorch", b)]
                print(f"batch {b}: paper preset / CPU preset = {ratio:.0f}x")


if __name__ == "__main__":
    main()
