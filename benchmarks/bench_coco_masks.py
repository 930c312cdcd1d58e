"""Masks handed over as COCO segmentations: does ``coco-masks`` give the part labels back, how fast, and what do
polygons (as labelling tools store masks) cost the detector against run-length masks (as networks write them)?

    python benchmarks/bench_coco_masks.py [--dataset data/sim9915] [--split test] [--limit 600]
        [--checkpoint DIR_OR_CKPT]

Each frame's parts are written as a COCO dataset three ways: compressed RLE (pycocotools' encoder), polygons traced
along every pixel's outer corners by OpenCV (``CHAIN_APPROX_SIMPLE`` on the mask upsampled 2x, so the outline runs
on pixel corners and fills exactly the part's pixels where the tracing holds), and polygons through the boundary
pixels' centres (the plain ``findContours`` output many export scripts write, half a pixel inside the outline).
Each file goes through :class:`tooltipnet.io.coco_segmentation.CocoPartMasks`; the script prints the share of
frames that come back identical, the pixels that differ, the decode time per frame, and the detector's accuracy
(< 10 px) and mean RMSE on the frames with both tips inside the image, against the masks as they are.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as coco_mask
from tqdm import tqdm

from tooltipnet.eval.metrics import frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.io.coco_segmentation import CocoPartMasks
from tooltipnet.labels import INSTRUMENT_PARTS
from tooltipnet.models.detector import TipDetector


def rle(mask: np.ndarray) -> dict:
    encoded = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": encoded["size"], "counts": encoded["counts"].decode()}


def corner_polygons(mask: np.ndarray) -> list[list[float]]:
    """Outlines on pixel corners: traced on the mask upsampled 2x, where pixel (i, j) covers the samples 2i and
    2i+1, so that a traced sample s lies on the corner s/2 + 1/4 rounded to a whole or half pixel."""
    big = np.repeat(np.repeat(mask.astype(np.uint8), 2, axis=0), 2, axis=1)
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polygons = []
    for contour in contours:
        points = contour.reshape(-1, 2).astype(np.float64)
        points = np.floor(points / 2 + 0.5)  # samples 2j and 2j+1 -> corners j and j+1
        if len(points) >= 3:
            polygons.append(points.ravel().tolist())
    return polygons


def centre_polygons(mask: np.ndarray) -> list[list[float]]:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [c.reshape(-1).astype(np.float64).tolist() for c in contours if len(c) >= 3]


def write_dataset(path: Path, labels: list[np.ndarray], encode) -> None:
    images, annotations = [], []
    for k, lab in enumerate(labels):
        images.append({"id": k, "file_name": f"{k:06d}.png", "width": lab.shape[1], "height": lab.shape[0]})
        for part in INSTRUMENT_PARTS:
            if (lab == part).any():
                annotations.append({"id": len(annotations) + 1, "image_id": k, "category_id": int(part),
                                    "segmentation": encode(lab == part), "iscrowd": 0})
    categories = [{"id": int(p), "name": p.name.lower()} for p in INSTRUMENT_PARTS]
    path.write_text(json.dumps({"images": images, "categories": categories, "annotations": annotations}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=600)
    parser.add_argument("--checkpoint", default=None, help="model folder or checkpoint (default: the bundled model)")
    args = parser.parse_args()

    truth = load_dataset_dir(args.dataset, args.split, limit=args.limit, tips_inside=True)
    labels = [truth.read_labels(f)[0] for f in tqdm(truth.frames, desc="read", unit="mask")]
    true = np.array([f.tips for f in truth.frames])
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)

    def score(masks) -> str:
        s = summarize(frame_rmse(np.array([p.tips for p in detector.predict_batch(masks, batch_size=16)]), true))
        return f"{s.accuracy:.4f} | {s.rmse_mean:.2f}"

    print(f"{args.dataset} {args.split}, first {len(labels)} frames with both tips inside the image\n")
    print("| masks | frames identical | pixels differing per frame | decode ms / frame | file MB | accuracy | "
          "mean RMSE px |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(f"| as they are | | | | | {score(labels)} |", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, encode in (("compressed RLE", rle), ("polygons on pixel corners", corner_polygons),
                             ("polygons through pixel centres", centre_polygons)):
            path = Path(tmp) / "coco.json"
            write_dataset(path, labels, encode)
            start = time.perf_counter()
            decoded = [m.labels for m in CocoPartMasks(path)]
            ms = (time.perf_counter() - start) * 1000 / len(labels)
            differing = np.array([(a != b).sum() for a, b in zip(decoded, labels)])
            print(f"| {name} | {np.mean(differing == 0):.3f} | {differing.mean():.1f} | {ms:.1f} | "
                  f"{path.stat().st_size / 1e6:.1f} | {score(decoded)} |", flush=True)


if __name__ == "__main__":
    main()
