"""Two instruments in SAM 2's own output: one mask per frame whose values are the object ids of every part of every
instrument. Does a palette that names each instrument's ids tell them apart as instance maps do?

    python benchmarks/bench_sam2_palette.py [--data data/pairs300] [--num 300] [--seed 7] [--realistic]
        [--checkpoint DIR]

A two-instrument dataset (``tooltipnet simulate --instruments 2``: masks, ``instances/`` maps and one COCO
annotation per instrument) is written once if ``--data`` does not hold it, then rewritten as SAM 2 would write it
had it been prompted for the gripper, wrist and shaft of each instrument in turn: ids 1-3 the first instrument's
parts, 4-6 the second's, in one grey PNG per frame. ``tooltipnet instruments --truth`` then scores the detector
three ways, as a user runs it: those files with a palette of parts alone (the splitter must find the instruments),
with the palette that names the instruments (``psm1.gripper=1;...``), and the dataset's own masks with its
instance maps (``--instances``). The last two should agree to the digit; the script prints all three and the time
each run took.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from tooltipnet.io.masks import read_instance_map, read_mask
from tooltipnet.labels import Part

PART_IDS = {Part.GRIPPER: 1, Part.WRIST: 2, Part.SHAFT: 3}  # SAM 2 prompted gripper, wrist, shaft
NAMED = ";".join(f"{name}.{part.name.lower()}={k * 3 + i}" for k, name in enumerate(("psm1", "psm3"))
                 for part, i in PART_IDS.items())
PARTS_ONLY = ";".join(f"{part.name.lower()}={i}|{i + 3}" for part, i in PART_IDS.items())


def sam2_ids(labels: np.ndarray, instances: np.ndarray) -> np.ndarray:
    """Part labels and an instance map of ids 1 and 2 -> one object id per pixel, 0 for background."""
    ids = np.zeros(labels.shape, np.uint8)
    for part, i in PART_IDS.items():
        for instrument in (1, 2):
            ids[(labels == part) & (instances == instrument)] = (instrument - 1) * 3 + i
    return ids


def run(args: list[str]) -> tuple[dict, float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "answers.json"
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "tooltipnet", "instruments", *args, "--json", str(out)],
                              capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            raise SystemExit(f"tooltipnet instruments {' '.join(args)} failed:\n{done.stdout}{done.stderr}")
        return json.loads(out.read_text())["evaluation"], seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/pairs300"))
    parser.add_argument("--num", type=int, default=300)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--realistic", action="store_true")
    parser.add_argument("--checkpoint", type=Path, default=None)
    a = parser.parse_args()

    if not (a.data / "annotations.json").is_file():
        cmd = [sys.executable, "-m", "tooltipnet", "simulate", "--out", str(a.data), "--num", str(a.num), "--seed",
               str(a.seed), "--instruments", "2"] + (["--realistic"] if a.realistic else [])
        subprocess.run(cmd, check=True)
    masks = sorted((a.data / "masks").glob("*.png"))
    sam2 = a.data / "sam2"
    sam2.mkdir(exist_ok=True)
    for path in tqdm(masks, desc="write SAM 2 ids", unit="mask"):
        instances = read_instance_map(next((a.data / "instances").glob(f"{path.stem}.*")))
        if set(np.unique(instances)) - {0, 1, 2}:
            raise SystemExit(f"{path.name}: instance ids other than 1 and 2")
        Image.fromarray(sam2_ids(read_mask(path), instances)).save(sam2 / path.name)

    common = ["--truth", str(a.data / "annotations.json")]
    if a.checkpoint is not None:
        common += ["--checkpoint", str(a.checkpoint)]
    routes = {
        "SAM 2 ids, a palette of parts (the splitter)": [str(sam2), "--palette", PARTS_ONLY],
        "SAM 2 ids, the palette naming the instruments": [str(sam2), "--palette", NAMED],
        "the dataset's masks with --instances": [str(a.data / "masks"), "--instances", str(a.data / "instances")],
    }
    print(f"{len(masks)} frames of {a.data}; palette naming the instruments: '{NAMED}'")
    print("| route | true instruments | accuracy | coverage | mean RMSE px | run s |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, args in routes.items():
        scores, seconds = run(args + common)
        print(f"| {name} | {scores['true_instruments']} | {scores['accuracy']:.3f} | {scores['coverage']:.3f} | "
              f"{scores['rmse_mean']:.2f} | {seconds:.0f} |")


if __name__ == "__main__":
    main()
