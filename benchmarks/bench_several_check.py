"""How often the one-instrument commands' check (:func:`tooltipnet.instances.looks_like_several_instruments`) flags
a frame as holding several instruments, and what it costs per mask.

    python benchmarks/bench_several_check.py DATASET [DATASET ...] [--num 300] [--scale 2]

For each dataset folder (``masks/`` of ``tooltipnet simulate``, one- or two-instrument) it reads the first ``--num``
masks by name and prints, as a Markdown row: the masks flagged, those whose full split
(:func:`tooltipnet.instances.split_instruments`) finds two or more instruments holding a gripper (what the check
can at best flag), the check's mean milliseconds per mask and the full split's. ``--scale K`` resizes every mask K
times (nearest neighbour), as high-definition video masks are: 1280x1024 from the simulator's 640x512 at K = 2.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2

from tooltipnet.instances import looks_like_several_instruments, split_instruments
from tooltipnet.io.masks import collect_mask_files, read_mask
from tooltipnet.labels import Part


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--num", type=int, default=300)
    parser.add_argument("--scale", type=float, default=1.0, help="enlarge every mask this many times (nearest)")
    args = parser.parse_args()
    print(f"masks enlarged {args.scale} times" if args.scale != 1 else "masks as they are")
    print("| dataset | masks | flagged | split finds 2+ grippers | check ms/mask | split ms/mask |")
    print("|---|---:|---:|---:|---:|---:|")
    for folder in args.datasets:
        masks = [read_mask(f) for f in collect_mask_files([folder / "masks"])[:args.num]]
        if args.scale != 1:
            masks = [cv2.resize(m, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
                     for m in masks]
        split_instruments(masks[0])  # the splitter's first call imports scipy: not a cost per mask
        t0 = time.perf_counter()
        flagged = sum(looks_like_several_instruments(m) for m in masks)
        ms = (time.perf_counter() - t0) / len(masks) * 1e3
        t0 = time.perf_counter()
        splits = [split_instruments(m) for m in masks]
        split_ms = (time.perf_counter() - t0) / len(masks) * 1e3
        several = sum(sum(Part.GRIPPER in inst.parts for inst in split.instances) >= 2 for split in splits)
        print(f"| {folder.name} | {len(masks)} | {flagged} | {several} | {ms:.1f} | {split_ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
