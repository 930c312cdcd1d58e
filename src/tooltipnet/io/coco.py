"""COCO-keypoints JSON: the project's own annotation format (the simulator writes it, training reads it).

One category (the instrument) with two keypoints, the jaw tips. Coordinates follow the project's pixel
convention (:mod:`tooltipnet.coords`: origin at the centre of the top-left pixel), which the file states in its
``info`` block. ``v`` is COCO's flag: 0 not labelled, 1 labelled but not visible (outside the image or hidden
behind another part), 2 labelled and visible. Unlike plain COCO, a tip with ``v = 1`` keeps its true position,
even past the image border, because the ground truth of a tip does not stop at the frame.

Per-image metadata (camera, joints, pose, 3D tips, ...) lives under the key ``"tooltipnet"`` of each image entry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.atomic import write_text_atomic

TIP_NAMES: tuple[str, str] = ("jaw1_tip", "jaw2_tip")
CATEGORY_NAME = "large_needle_driver"
PIXEL_CONVENTION = "x right, y down, pixels; origin at the centre of the top-left pixel"

V_UNLABELLED, V_HIDDEN, V_VISIBLE = 0, 1, 2


@dataclass
class TipInstance:
    """One instrument in an image: its two tips ``(2, 2)`` and their COCO visibility flags ``(2,)``."""

    tips: np.ndarray
    visibility: np.ndarray = field(default_factory=lambda: np.full(2, V_VISIBLE))
    bbox: Sequence[float] | None = None  # [x, y, w, h] of the instrument's mask, COCO style
    area: float | None = None  # pixels of the instrument's mask
    track_id: int | None = None

    def __post_init__(self) -> None:
        self.tips = np.asarray(self.tips, dtype=np.float64).reshape(2, 2)
        self.visibility = np.asarray(self.visibility, dtype=np.int64).reshape(2)


@dataclass
class AnnotatedImage:
    """A mask file and what is known of it. ``file_name`` is relative to the JSON file's folder."""

    file_name: str
    width: int
    height: int
    instances: list[TipInstance] = field(default_factory=list)
    image_id: int = 0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def tips(self) -> np.ndarray:
        """Tips of the first instrument, ``(2, 2)``; NaN when the image holds none."""
        return self.instances[0].tips if self.instances else np.full((2, 2), np.nan)


def _json_number(x: float) -> float | None:
    return None if not math.isfinite(x) else round(float(x), 4)


def to_coco_dict(images: Sequence[AnnotatedImage], category_name: str = CATEGORY_NAME) -> dict:
    ids = [int(img.image_id) for img in images]
    if len(set(ids)) != len(ids):  # annotations find their image by id: a shared id would give them to one image
        repeated = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"COCO image ids must differ: {ids.count(repeated)} images have id {repeated} (set "
                         f"AnnotatedImage.image_id)")
    coco_images, annotations = [], []
    for img in images:
        entry: dict[str, Any] = {
            "id": int(img.image_id),
            "file_name": img.file_name,
            "width": int(img.width),
            "height": int(img.height),
        }
        if img.meta:
            entry["tooltipnet"] = img.meta
        coco_images.append(entry)
        for inst in img.instances:
            kps: list[float | None] = []
            for (x, y), v in zip(inst.tips, inst.visibility):
                if int(v) == V_UNLABELLED or not (math.isfinite(x) and math.isfinite(y)):
                    kps += [0.0, 0.0, V_UNLABELLED]
                else:
                    kps += [_json_number(x), _json_number(y), int(v)]
            ann: dict[str, Any] = {
                "id": len(annotations) + 1,
                "image_id": int(img.image_id),
                "category_id": 1,
                "keypoints": kps,
                "num_keypoints": int(sum(1 for v in inst.visibility if v != V_UNLABELLED)),
                "iscrowd": 0,
            }
            if inst.bbox is not None:
                ann["bbox"] = [round(float(b), 2) for b in inst.bbox]
            if inst.area is not None:
                ann["area"] = float(inst.area)
            if inst.track_id is not None:
                ann["track_id"] = int(inst.track_id)
            annotations.append(ann)
    return {
        "info": {"description": "tooltipnet keypoints", "pixel_convention": PIXEL_CONVENTION},
        "images": coco_images,
        "annotations": annotations,
        "categories": [
            {"id": 1, "name": category_name, "supercategory": "instrument", "keypoints": list(TIP_NAMES),
             "skeleton": [[1, 2]]}
        ],
    }


def write_coco(path: str | Path, images: Sequence[AnnotatedImage], category_name: str = CATEGORY_NAME) -> None:
    """Write the images and their tips as COCO-keypoints JSON, atomically."""
    write_text_atomic(path, json.dumps(to_coco_dict(images, category_name), indent=1))


def read_coco(path: str | Path) -> list[AnnotatedImage]:
    """Read a COCO-keypoints JSON with two keypoints per instance; images without annotations keep an empty list.

    Raises :class:`InputError` naming the file (and image) for anything malformed.
    """
    from tooltipnet.io.yamlfile import read_json_file

    path = Path(path)
    doc = read_json_file(path)
    if not isinstance(doc, dict) or "images" not in doc:
        raise InputError(f"{path}: not a COCO file (no 'images' list)")
    by_id: dict[int, AnnotatedImage] = {}
    images: list[AnnotatedImage] = []
    for entry in doc["images"]:
        try:
            img = AnnotatedImage(
                file_name=str(entry["file_name"]),
                width=int(entry["width"]),
                height=int(entry["height"]),
                image_id=int(entry["id"]),
                meta=dict(entry.get("tooltipnet", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: image entry {entry!r:.80} lacks a valid {exc}") from None
        if img.image_id in by_id:
            raise InputError(f"{path}: images {by_id[img.image_id].file_name} and {img.file_name} share id "
                             f"{img.image_id}; their annotations cannot be told apart")
        by_id[img.image_id] = img
        images.append(img)
    for ann in doc.get("annotations", []):
        image_id = ann.get("image_id")
        if image_id not in by_id:
            raise InputError(f"{path}: annotation {ann.get('id')} refers to unknown image {image_id}")
        kps = ann.get("keypoints")
        try:
            values = np.asarray(kps, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{path}: image {image_id}: keypoints are not numeric: {kps!r:.80}") from None
        if values.shape != (6,):
            raise InputError(f"{path}: image {image_id}: expected 2 keypoints (6 numbers), got {values.size}")
        values = values.reshape(2, 3)
        vis = values[:, 2].astype(np.int64)
        tips = values[:, :2].copy()
        tips[vis == V_UNLABELLED] = np.nan
        by_id[image_id].instances.append(
            TipInstance(tips=tips, visibility=vis, bbox=ann.get("bbox"), area=ann.get("area"),
                        track_id=ann.get("track_id"))
        )
    return images
