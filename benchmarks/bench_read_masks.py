"""What reading a mask file costs, per encoding: :func:`tooltipnet.io.masks.read_mask` against OpenCV's decode of
the same file alone (the floor), and the sort of every pixel that the reader used to make.

    python benchmarks/bench_read_masks.py DATASET [--num 300] [--rounds 3]

It takes the first ``--num`` masks of a dataset folder (``masks/`` of ``tooltipnet simulate``), writes each once
more as EndoVis grey levels and as colour PNGs into a temporary folder, and times every route in rounds that
alternate (the machine's speed drifts; the best round of each is printed, in ms per mask). "np.unique sort" is
``np.unique(pixels, return_inverse=True, return_counts=True)`` on the decoded pixels (colours packed into one
64-bit key first), the step with which the reader counted them until session 37.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tooltipnet.io.masks import collect_mask_files, read_mask
from tooltipnet.labels import colourize


def _best_ms(function, items, results: dict, name) -> None:
    start = time.perf_counter()
    for item in items:
        function(item)
    ms = (time.perf_counter() - start) / len(items) * 1e3
    results[name] = min(results.get(name, ms), ms)


def _sorted_values(pixels: np.ndarray) -> None:
    """The reader's count before session 37: colours packed into one 64-bit key, every pixel sorted."""
    if pixels.ndim == 3:
        pixels = (pixels[..., 0].astype(np.int64) << 32) | (pixels[..., 1].astype(np.int64) << 16) | pixels[..., 2]
    np.unique(pixels.ravel(), return_inverse=True, return_counts=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--num", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    files = collect_mask_files([args.dataset / "masks"])[:args.num]
    with tempfile.TemporaryDirectory() as tmp:
        routes = {"indexed PNG": files, "EndoVis PNG": [], "colour PNG": []}
        for f in files:
            labels = read_mask(f)
            for name, image in (("EndoVis PNG", labels * 10), ("colour PNG", colourize(labels)[:, :, ::-1])):
                path = Path(tmp) / name.split()[0] / f.name
                path.parent.mkdir(exist_ok=True)
                cv2.imwrite(str(path), np.ascontiguousarray(image))
                routes[name].append(path)
        decoded = {name: [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths] for name, paths in routes.items()}
        read_mask(files[0])  # imports
        results: dict = {}
        for _ in range(args.rounds):
            for name, paths in routes.items():
                _best_ms(lambda p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED), paths, results,
                         (name, "OpenCV decode alone"))
                _best_ms(read_mask, paths, results, (name, "read_mask"))
                _best_ms(_sorted_values, decoded[name], results, (name, "np.unique sort"))
    h, w = decoded["indexed PNG"][0].shape
    print(f"{len(files)} masks of {args.dataset} ({w}x{h}), best of {args.rounds} alternated rounds, ms per mask")
    print("| file | OpenCV decode alone | read_mask | np.unique sort of the pixels |")
    print("|---|---:|---:|---:|")
    for name in routes:
        print(f"| {name} | {results[(name, 'OpenCV decode alone')]:.2f} | {results[(name, 'read_mask')]:.2f} | "
              f"{results[(name, 'np.unique sort')]:.2f} |")


if __name__ == "__main__":
    main()
