"""Masks as SAM 2 gives them, part by part: what the overlap of per-part masks at the part borders costs, whether
the order in which ``merge_part_masks`` hands out the pixels two parts claim matters, and what a mask without a
wrist label costs (SAM 2 prompted for the shaft and the gripper alone).

    python benchmarks/bench_part_masks.py [--checkpoint NAME=DIR_OR_CKPT ...] [--dataset data/sim9915] [--split test]
        [--limit 600] [--spill 2 4] [--no-merge]

Each part's mask is the clean label map's part grown by SPILL px (a disc), so neighbouring parts overlap by twice
that and every part bleeds SPILL px into the background, as per-object masks do. They are merged with each of the
six priority orders and run through the model; the clean labels are the reference. Then the wrist is relabelled
as shaft, as background and as gripper. Prints Markdown tables of accuracy (< 10 px) and mean RMSE, on the frames
with both tips inside the image, one column pair per checkpoint (default: the bundled model).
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
from tooltipnet.labels import INSTRUMENT_PARTS, Part
from tooltipnet.models.detector import TipDetector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="NAME=PATH of model folders or checkpoints "
                        "(default: the bundled model)")
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=600)
    parser.add_argument("--spill", type=int, nargs="*", default=[2, 4], help="px each part's mask grows by")
    parser.add_argument("--no-merge", action="store_true", help="only the table of masks without a wrist")
    args = parser.parse_args()

    truth = load_dataset_dir(args.dataset, args.split, limit=args.limit, tips_inside=True)
    labels = [truth.read_labels(f)[0] for f in tqdm(truth.frames, desc="read", unit="mask")]
    true = np.array([f.tips for f in truth.frames])
    named = [c.partition("=")[::2] if "=" in c else (Path(c).stem, c) for c in args.checkpoint]
    detectors = {"bundled": TipDetector.pretrained()} if not named else {
        name: TipDetector.from_checkpoint(path) for name, path in named}

    def row(what: str, how: str, masks) -> str:
        cells = []
        for detector in detectors.values():
            s = summarize(frame_rmse(np.array([p.tips for p in detector.predict_batch(masks, batch_size=16)]), true))
            cells += [f"{s.accuracy:.4f}", f"{s.rmse_mean:.2f}"]
        return f"| {what} | {how} | " + " | ".join(cells) + " |"

    head = "| masks | | " + " | ".join(f"{name}: accuracy | mean RMSE px" for name in detectors) + " |"
    rule = "|---|---|" + "---:|---:|" * len(detectors)
    print(f"{args.dataset} {args.split}, first {len(labels)} frames with both tips inside the image\n")
    print(head, rule, row("the masks as they are", "", labels), sep="\n", flush=True)
    if not args.no_merge:
        for spill in args.spill:
            disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spill + 1, 2 * spill + 1))
            per_part = [{p: cv2.dilate((lab == p).astype(np.uint8), disc) > 0 for p in INSTRUMENT_PARTS}
                        for lab in labels]
            for order in itertools.permutations(PART_PRIORITY):
                merged = [merge_part_masks(parts, priority=order).labels for parts in per_part]
                name = " > ".join(p.name.lower() for p in order) + (" (the default)" if order == PART_PRIORITY
                                                                   else "")
                print(row(f"each part grown by {spill} px", name, merged), flush=True)
    for into in (Part.SHAFT, Part.BACKGROUND, Part.GRIPPER):
        print(row("no wrist label", f"the wrist read as {into.name.lower()}",
                  [np.where(lab == Part.WRIST, np.uint8(into), lab).astype(np.uint8) for lab in labels]), flush=True)


if __name__ == "__main__":
    main()
