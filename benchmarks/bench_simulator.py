"""Simulator throughput at 640 x 512, all steps included: pose sampling, rendering, PNG encoding, atomic writes.

    .venv/bin/python benchmarks/bench_simulator.py [--num 1000] [--workers 2] [--repeats 3]

Prints, per repeat, masks/s of a whole ``generate_dataset`` run into a fresh temporary folder (process start-up
and the final annotations.json included), then one process's time per mask for each stage.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and its finished children."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def whole_runs(num: int, workers: int, repeats: int) -> tuple[list[float], list[float]]:
    """Wall-clock masks/s per run, and CPU-milliseconds per mask (all processes), which the machine's load does
    not change much: on a shared machine the wall-clock figure is what this run got, not what the code can do."""
    from tooltipnet.sim.dataset import DatasetSpec, generate_dataset

    rates, cpu_ms = [], []
    for r in range(repeats):
        folder = Path(tempfile.mkdtemp(prefix="bench_sim_"))
        try:
            c0, t0 = _cpu_seconds(), time.perf_counter()
            generate_dataset(folder / "ds", DatasetSpec(num=num, seed=r), workers=workers, show_progress=False)
            dt, dc = time.perf_counter() - t0, _cpu_seconds() - c0
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        rates.append(num / dt)
        cpu_ms.append(1e3 * dc / num)
        print(f"run {r + 1}: {num} masks, {workers} processes: {dt:.2f} s -> {num / dt:.1f} masks/s; "
              f"{1e3 * dc / num:.2f} CPU-ms per mask; load average {os.getloadavg()[0]:.1f}", flush=True)
    return rates, cpu_ms


def stages(n: int = 200) -> None:
    from tooltipnet.sim.dataset import _encode_png
    from tooltipnet.sim.render import Renderer
    from tooltipnet.sim.scene import SceneConfig, render_sample, sample_scene

    renderer = Renderer()
    cfg = SceneConfig()
    render_sample(np.random.default_rng(0), cfg, renderer=renderer)  # warm up: meshes uploaded
    t_sample = t_render = t_png = t_write = 0.0
    folder = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        from tooltipnet.io.atomic import write_bytes_atomic

        for i in range(n):
            rng = np.random.default_rng([1, i])
            t0 = time.perf_counter()
            scene = sample_scene(rng, cfg)
            t1 = time.perf_counter()
            res = renderer.render(scene)
            t2 = time.perf_counter()
            a, b = _encode_png(res.labels), _encode_png(res.jaws)
            t3 = time.perf_counter()
            write_bytes_atomic(folder / f"{i}.png", a)
            write_bytes_atomic(folder / f"{i}_j.png", b)
            t4 = time.perf_counter()
            t_sample += t1 - t0
            t_render += t2 - t1
            t_png += t3 - t2
            t_write += t4 - t3
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    total = t_sample + t_render + t_png + t_write
    print(f"one process, per mask over {n}: pose sampling {1e3 * t_sample / n:.2f} ms, render+read-back "
          f"{1e3 * t_render / n:.2f} ms, 2 PNG encodes {1e3 * t_png / n:.2f} ms, 2 atomic writes "
          f"{1e3 * t_write / n:.2f} ms; total {1e3 * total / n:.2f} ms ({n / total:.0f} masks/s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from tooltipnet.sim.render import default_renderer

    print(f"GL renderer: {default_renderer().ctx.info['GL_RENDERER']}; CPUs: {os.cpu_count()}")
    rates, cpu_ms = whole_runs(args.num, args.workers, args.repeats)
    print(f"masks/s (whole run, 640x512): median {np.median(rates):.1f}, min {min(rates):.1f}, max {max(rates):.1f}")
    cores = min(args.workers, os.cpu_count() or 1)
    print(f"CPU per mask (all processes, start-up included): median {np.median(cpu_ms):.2f} ms -> "
          f"{cores} idle cores would give ~{cores * 1e3 / np.median(cpu_ms):.0f} masks/s")
    stages()


if __name__ == "__main__":
    main()
