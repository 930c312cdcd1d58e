"""Reproduce the paper's Table 1 on this machine, end to end, and print ours beside the paper's figures.

    python benchmarks/reproduce_table1.py [--data-root data] [--run runs/cpu] [--budget-min 65]

1. simulates the paper-sized dataset (9,915 masks, seed 0: 8,092 train / 1,823 test), the realistic test splits
   (1,000 masks seed 1, 96 masks seed 2) and realistic training supplements (3,000 masks seed 3, 7,000 masks seed
   11) that stand in for the paper's 266 real training masks; every step resumes where a killed run stopped;
2. trains the CPU preset (configs/cpu.yaml, the gripper frame) on the simulated set and both supplements (stage 1,
   a 65-minute budget), then trains its best checkpoint on for 45 minutes more from a lower learning rate (stage 2,
   ``FINETUNE`` below, in ``RUN_finetune``), so that both fit in 2 hours; each stage resumes a run folder that
   exists;
3. fits the confidence calibration of stage 2's final checkpoint (``last.ckpt``: the schedule anneals to the end of
   the budget, and in three runs the annealed model was as good as or better than the one picked by validation
   RMSE on the test splits, docs/bench-model.md "Session 7") on a held-out realistic set (1,000 masks seed 79;
   ``last.calibration.json``, which ``make_bundle.py --weights`` ships with the weights), and the calibration for
   clean masks on a held-out clean set (1,000 masks seed 80; ``last.calibration-clean.json``);
4. evaluates the SVD baseline and ToolTipNet on every test split and prints a table laid out like Table 1.

The simulated test rows count the frames whose two tips lie inside the image (the paper's frames each show one
instrument with two tips); frames with a tip past the border are reported apart, as the share a method answers.
The realistic splits are wholly test data (``--split all``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from tooltipnet.eval.calibration import calibration_path

PAPER = {  # Table 1 of the paper: (RMSE px, accuracy)
    "SVD (Yang et al.)": {"sim": (28.14, 0.287), "real": (27.64, 0.583)},
    "ToolTipNet": {"sim": (3.73, 0.959), "real": (9.04, 0.813)},
}
DATASETS = {  # name: (num, seed, realistic)
    "sim9915": (9915, 0, False),
    "realistic1000": (1000, 1, True),
    "realistic96": (96, 2, True),
    "realistic_train3000": (3000, 3, True),
    "realistic_train7000": (7000, 11, True),  # more flawed masks (tip clip/bleed cost most, bench-model)
    "realistic_calib1000": (1000, 79, True),  # held out: fits the confidence calibration shipped with the model
    "clean_calib1000": (1000, 80, False),  # held out: fits the calibration for clean masks (--calibration clean)
}


#: Stage 2 of the CPU preset: the stage-1 model trained on, a warm restart of the cosine schedule from a lower
#: learning rate on the same mixture (configs/cpu.yaml with these overrides; docs/bench-model.md "The gripper
#: frame"). 65 + 45 minutes leave room for the validations inside the 2 hours.
FINETUNE = ["train.lr=3e-4", "train.warmup_epochs=0.05", "train.time_budget_min=45", "train.epochs=20"]


def tooltipnet(*args: str) -> None:
    cmd = [sys.executable, "-m", "tooltipnet.cli", *args]
    print("$ tooltipnet " + " ".join(args), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", type=Path, default=Path("data"))
    parser.add_argument("--run", type=Path, default=Path("runs/cpu"))
    parser.add_argument("--out", type=Path, default=Path("runs/table1"))
    parser.add_argument("--config", type=Path, default=Path("configs/cpu.yaml"))
    parser.add_argument("--budget-min", type=float, default=None, help="wall-time budget of the training run")
    parser.add_argument("--skip-train", action="store_true", help="evaluate the stage-2 checkpoint already in RUN_finetune")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    for name, (num, seed, realistic) in DATASETS.items():
        extra = ["--realistic"] if realistic else []
        tooltipnet("simulate", "--out", str(args.data_root / name), "--num", str(num), "--seed", str(seed),
                   "--workers", str(args.workers), "--no-progress", *extra)

    t0 = time.time()
    finetune_run = args.run.with_name(args.run.name + "_finetune")
    if not args.skip_train:
        data = [str(args.data_root / name) for name in ("sim9915", "realistic_train3000", "realistic_train7000")]
        train(args.config, args.run, data, [f"train.time_budget_min={args.budget_min}"] if args.budget_min else [])
        train(args.config, finetune_run, data, [f"train.init_from={best_checkpoint(args.run)}", *FINETUNE])
    train_min = (time.time() - t0) / 60

    checkpoint = final_checkpoint(finetune_run)
    tooltipnet("calibrate-confidence", "--checkpoint", str(checkpoint), "--dataset",
               str(args.data_root / "realistic_calib1000"), "--split", "all", "--no-progress")
    tooltipnet("calibrate-confidence", "--checkpoint", str(checkpoint), "--dataset",
               str(args.data_root / "clean_calib1000"), "--split", "all", "--no-progress",
               "--out", str(calibration_path(checkpoint, "clean")))
    tooltipnet("evaluate", "--out", str(args.out), "--checkpoint", f"ToolTipNet={checkpoint}", "--method", "svd",
               "--dataset", f"sim={args.data_root / 'sim9915'}", "--split", "test", "--tips-inside",
               "--no-progress")
    tooltipnet("evaluate", "--out", str(args.out / "realistic"), "--checkpoint", f"ToolTipNet={checkpoint}",
               "--method", "svd", "--dataset", f"realistic1000={args.data_root / 'realistic1000'}",
               "--dataset", f"realistic96={args.data_root / 'realistic96'}", "--split", "all", "--no-progress")
    sim = json.loads((args.out / "report.json").read_text())
    real = json.loads((args.out / "realistic" / "report.json").read_text())
    print_table(sim, real, train_min if not args.skip_train else None)


def train(config: Path, run: Path, data: list[str], overrides: list[str]) -> None:
    """One training stage; resumed where a killed one stopped."""
    cmd = ["train", "--config", str(config), "--out", str(run), "--no-progress"]
    for folder in data:
        cmd += ["--data", folder]
    for item in overrides:
        cmd += ["--set", item]
    if (run / "checkpoints" / "last.ckpt").exists():
        cmd.append("--resume")
    tooltipnet(*cmd)


def best_checkpoint(run: Path) -> Path:
    best = sorted((run / "checkpoints").glob("best-*.ckpt"))
    if not best:
        sys.exit(f"no checkpoint in {run}")
    return best[-1]


def final_checkpoint(run: Path) -> Path:
    last = run / "checkpoints" / "last.ckpt"
    if not last.exists():
        sys.exit(f"no last.ckpt in {run}")
    return last


def _cell(report: dict, dataset: str, method: str) -> tuple[float, float] | None:
    result = report["results"].get(dataset, {}).get(method)
    if result is None:
        return None
    return result["summary"]["rmse_mean"], result["summary"]["accuracy"]


def print_table(sim: dict, real: dict, train_min: float | None) -> None:
    rows = []
    head = ("Method", "sim RMSE", "sim acc", "realistic1000 RMSE", "acc", "realistic96 RMSE", "acc",
            "paper sim", "paper real")
    for method, paper_key in (("svd", "SVD (Yang et al.)"), ("ToolTipNet", "ToolTipNet")):
        cells = [_cell(sim, "sim", method), _cell(real, "realistic1000", method), _cell(real, "realistic96", method)]
        row = [paper_key]
        for c in cells:
            row += ["—", "—"] if c is None else [f"{c[0]:.2f}", f"{c[1]:.3f}"]
        p = PAPER[paper_key]
        row += [f"{p['sim'][0]:.2f} / {p['sim'][1]:.3f}", f"{p['real'][0]:.2f} / {p['real'][1]:.3f}"]
        rows.append(row)
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    if train_min is not None:
        print(f"training wall time: {train_min:.1f} min")


if __name__ == "__main__":
    main()
