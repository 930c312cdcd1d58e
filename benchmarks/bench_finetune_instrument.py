"""Fine-tuning the bundled model on a user's own masks of another instrument, as the README says to.

    python benchmarks/bench_finetune_instrument.py [--data-root data] [--runs runs] [--budget-min 20]

A user's instrument is not the Large Needle Driver the model was trained on. This script makes one the model has
never seen: the LND with jaws 1.6 times as long and 0.8 times as wide (meshes stretched with trimesh; not a real
product). It then plays the user:

1. 330 flawed, SAM-2-like masks of it (``simulate --realistic --instrument``, seed 21). The 269 of their train
   split are copied into a folder as a user holds them: ``masks/`` and a SurgPose ``keypoints.yaml``. That is about
   the paper's 266 real training masks.
2. 600 more (seed 22) as the held-out test.
3. The README's fine-tune command, ``train.init_from=bundled``, ``train.lr=3e-4``, a ``--budget-min`` minute
   budget, in four arms (``ARMS``): the user's folder mixed with the clean simulated LND set, its masks seen once
   an epoch (``r1``) or 10 times (``r10``, ``data.real_repeat=10``); mixed with 3,000 flawed simulated LND masks
   (``flawed``); and the user's folder alone (``own``).
4. The bundled model and the fine-tuned ones (their last, annealed checkpoints) scored on the 600 held-out masks,
   and on the LND's simulated test split to show what the fine-tune costs there.

Each step is skipped where its output is already there, and a killed training run resumes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

BUNDLED = Path(__file__).resolve().parents[1] / "src" / "tooltipnet" / "assets" / "model"
JAW_STRETCH = 1.6  # along the jaw, beyond the hinge
JAW_NARROW = 0.8  # across it
#: Fine-tune arms: the simulated folders mixed in (under --data-root) and the config overrides.
ARMS = {
    "r1": (["sim9915"], []),
    "r10": (["sim9915"], ["data.real_repeat=10"]),
    "flawed": (["realistic_train3000"], []),
    "own": ([], []),
}


def tooltipnet(*args: str) -> None:
    print("$ tooltipnet " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "tooltipnet.cli", *args], check=True)


def write_long_jaw_instrument(folder: Path) -> Path:
    """The bundled LND's URDF with its jaw meshes stretched; returns the instrument YAML."""
    import trimesh
    import yaml

    from tooltipnet.sim.instrument import builtin_lnd_path

    lnd = builtin_lnd_path().parent
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("shaft.obj", "wrist.obj", "lnd.urdf"):
        shutil.copy(lnd / name, folder / name)
    for jaw in ("jaw1", "jaw2"):
        mesh = trimesh.load(lnd / f"{jaw}.obj", force="mesh", process=False)
        vertices = mesh.vertices.copy()
        vertices[:, 2] = np.where(vertices[:, 2] > 0, vertices[:, 2] * JAW_STRETCH, vertices[:, 2])
        vertices[:, 0] *= JAW_NARROW
        mesh.vertices = vertices
        mesh.export(folder / f"{jaw}.obj")
    spec = yaml.safe_load((lnd / "lnd.yaml").read_text())
    spec["name"] = "long_jaw_grasper"
    for tip in spec["tips"]:
        tip["point"][2] = round(tip["point"][2] * JAW_STRETCH, 6)
    path = folder / "longjaw.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def write_user_folder(simulated: Path, user: Path) -> int:
    """The train split of a simulated folder as a user holds it: masks/ and a SurgPose keypoints.yaml."""
    from tooltipnet.io.coco import read_coco
    from tooltipnet.io.keypoints import keypoints_from_mapping, write_surgpose

    (user / "masks").mkdir(parents=True, exist_ok=True)
    train = set(json.loads((simulated / "split.json").read_text())["train"])
    tips = {}
    for image in read_coco(simulated / "annotations.json"):
        if image.image_id in train and image.instances:
            name = Path(image.file_name).name
            shutil.copy(simulated / image.file_name, user / "masks" / name)
            tips[Path(name).stem] = image.tips
    write_surgpose(user / "keypoints.yaml", keypoints_from_mapping(tips))
    return len(tips)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", type=Path, default=Path("data"))
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    parser.add_argument("--budget-min", type=float, default=20.0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    root = args.data_root
    instrument = write_long_jaw_instrument(root / "longjaw_instrument")
    for name, num, seed in (("longjaw_s21", 330, 21), ("longjaw_s22", 600, 22)):
        tooltipnet("simulate", "--out", str(root / name), "--num", str(num), "--seed", str(seed), "--realistic",
                   "--instrument", str(instrument), "--workers", str(args.workers), "--no-progress")
    user = root / "longjaw_user"
    if not (user / "keypoints.yaml").exists():
        print(f"wrote {write_user_folder(root / 'longjaw_s21', user)} masks to {user}")
    checkpoints = {"bundled": str(BUNDLED)}
    for arm, (mixed, extra) in ARMS.items():
        run = args.runs / f"s22_lj_{arm}"
        log = run / "train.log"
        if not (log.exists() and " INFO finished: " in log.read_text()):
            cmd = ["train", "--config", "configs/cpu.yaml", "--data", str(user), "--out", str(run), "--set",
                   "train.init_from=bundled", "--set", "train.lr=3e-4", "--set",
                   f"train.time_budget_min={args.budget_min:g}", "--no-progress"]
            for folder in mixed:
                cmd += ["--data", str(root / folder)]
            for item in extra:
                cmd += ["--set", item]
            if (run / "checkpoints" / "last.ckpt").exists():
                cmd.append("--resume")
            tooltipnet(*cmd)
        checkpoints[f"fine-tuned, {arm}"] = str(run / "checkpoints" / "last.ckpt")
    flags = [item for name, path in checkpoints.items() for item in ("--checkpoint", f"{name}={path}")]
    out = args.runs / "s22_lj_eval"
    tooltipnet("evaluate", "--out", str(out / "longjaw"), *flags, "--dataset", f"longjaw={root / 'longjaw_s22'}",
               "--split", "all", "--no-progress")
    tooltipnet("evaluate", "--out", str(out / "sim"), *flags, "--dataset", f"sim={root / 'sim9915'}", "--split",
               "test", "--tips-inside", "--no-progress")
    held = json.loads((out / "longjaw" / "report.json").read_text())["results"]["longjaw"]
    sim = json.loads((out / "sim" / "report.json").read_text())["results"]["sim"]
    print("\n| model | long-jaw held-out: RMSE px / accuracy | against the bundled model: paired difference "
          "[95 % bootstrap interval], frames won / lost | LND sim test: RMSE px / accuracy |")
    print("|---|---:|---|---:|")
    base = _hits(held["bundled"])
    rng = np.random.default_rng(0)
    for name in checkpoints:
        a, b = held[name]["summary"], sim[name]["summary"]
        paired = ""
        if name != "bundled":
            hits = _hits(held[name])
            diff = hits.astype(float) - base
            boots = [diff[rng.integers(0, len(diff), len(diff))].mean() for _ in range(4000)]
            low, high = np.percentile(boots, [2.5, 97.5])
            paired = (f"{diff.mean():+.3f} [{low:+.3f}, {high:+.3f}], {int((hits & ~base).sum())} / "
                      f"{int((~hits & base).sum())}")
        print(f"| {name} | {a['rmse_mean']:.2f} / {a['accuracy']:.3f} | {paired} | {b['rmse_mean']:.2f} / "
              f"{b['accuracy']:.3f} |")


def _hits(result: dict) -> np.ndarray:
    """Per frame of an evaluation report: a hit, as the accuracy counts it (a frame without an answer misses)."""
    from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX

    return np.array([f["rmse"] is not None and f["rmse"] < DEFAULT_THRESHOLD_PX for f in result["frames"]])


if __name__ == "__main__":
    main()
