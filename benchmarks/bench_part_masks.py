"""Masks that come as one binary file per part (SAM 2 prompted once for the shaft, the wrist and the gripper):
what their overlap at the part borders costs, and whether the order in which ``merge_part_masks`` hands out the
pixels two parts claim matters.

    python benchmarks/bench_part_masks.py [--checkpoint DIR_OR_CKPT] [--dataset data/sim9915] [--split test]
        [--limit 600] [--spill 2 4]

Each part's mask is the clean label map's part grown by SPILL px (a disc), so neighbouring parts overlap by twice
that and every part bleeds SPILL px into the background, as per-object masks do. They are merged with each of the
six priority orders and run through the model; the clean labels are the reference. Prints a Markdown table of
accuracy (< 10 px) and mean RMSE per order, with the frames both tips inside the image.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from tooltipnet.eval.metrics import frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.io.masks import PART_PRIORITY, merge_part_masks
from tooltipnet.labels import INSTRUMENT_PARTS
from tooltipnet.models.detector import TipDetector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="model folder or checkpoint (default: the bundled model)")
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=600)
    parser.add_argument("--spill", type=int, nargs="*", default=[2, 4], help="px each part's mask grows by")
    args = parser.parse_args()

    truth = load_dataset_dir(args.dataset, args.split, limit=args.limit, tips_inside=True)
    labels = [truth.read_labels(f)[0] for f in tqdm(truth.frames, desc="read", unit="mask")]
    true = np.array([f.tips for f in truth.frames])
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)

    def score(masks):
        preds = detector.predict_batch(masks, batch_size=16)
        return summarize(frame_rmse(np.array([p.tips for p in preds]), true))

    print(f"{args.dataset} {args.split}, first {len(labels)} frames with both tips inside the image\n")
    print("| masks | priority | accuracy | mean RMSE px |")
    print("|---|---|---:|---:|")
    s = score(labels)
    print(f"| clean labels | | {s.accuracy:.4f} | {s.rmse_mean:.2f} |", flush=True)
    for spill in args.spill:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spill + 1, 2 * spill + 1))
        per_part = [{p: cv2.dilate((lab == p).astype(np.uint8), disc) > 0 for p in INSTRUMENT_PARTS}
                    for lab in labels]
        for order in itertools.permutations(PART_PRIORITY):
            merged = [merge_part_masks(parts, priority=order).labels for parts in per_part]
            s = score(merged)
            name = " > ".join(p.name.lower() for p in order) + (" (the default)" if order == PART_PRIORITY else "")
            print(f"| each part grown by {spill} px | {name} | {s.accuracy:.4f} | {s.rmse_mean:.2f} |", flush=True)


if __name__ == "__main__":
    main()
