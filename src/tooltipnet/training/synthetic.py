"""Synthetic instrument masks drawn in 2D, for tests and smoke runs (the real data comes from :mod:`tooltipnet.sim`).

A shaft band enters from the border, a wrist block sits at its end and two jaw wedges open from the wrist; the tips
are the far vertices of the wedges, drawn with OpenCV's sub-pixel polygon filling, so they are known exactly in the
project's pixel convention. Written in the simulator's on-disk format (``docs/architecture.md``) so the same
dataset reader serves both.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tooltipnet.io.atomic import write_text_atomic
from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco
from tooltipnet.labels import Part

_SHIFT = 4  # cv2.fillPoly fractional bits: vertices on a 1/16 pixel grid


def _poly(img: np.ndarray, pts: np.ndarray, value: int) -> None:
    # cv2 samples pixel centres at integer coordinates: the project convention, no offset needed.
    cv2.fillPoly(img, [np.round(pts * (1 << _SHIFT)).astype(np.int32)], int(value), lineType=cv2.LINE_8,
                 shift=_SHIFT)


def synthetic_instrument(rng: np.random.Generator, size: tuple[int, int] = (640, 512)
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Draw one instrument: labels ``(H, W) uint8`` and its two tips ``(2, 2)`` (x, y pixels)."""
    w, h = size
    scale = min(w, h) / 512.0
    labels = np.zeros((h, w), np.uint8)
    wrist_pt = np.array([rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h])
    angle = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(angle), np.sin(angle)])
    normal = np.array([-axis[1], axis[0]])
    shaft_w = rng.uniform(18, 34) * scale
    back = wrist_pt - axis * 2.0 * (w + h)
    _poly(labels, np.array([back + normal * shaft_w, wrist_pt + normal * shaft_w,
                            wrist_pt - normal * shaft_w, back - normal * shaft_w]), Part.SHAFT)
    wrist_len = rng.uniform(20, 40) * scale
    pin = wrist_pt + axis * wrist_len
    ww = shaft_w * 0.75
    _poly(labels, np.array([wrist_pt + normal * ww, pin + normal * ww, pin - normal * ww, wrist_pt - normal * ww]),
          Part.WRIST)
    jaw_len = rng.uniform(40, 90) * scale
    half_open = rng.uniform(0.0, 0.6)
    yaw = rng.uniform(-0.6, 0.6)
    tips = []
    for sign in (1.0, -1.0):
        a = angle + yaw + sign * half_open
        d = np.array([np.cos(a), np.sin(a)])
        n = np.array([-d[1], d[0]])
        base_w = rng.uniform(6, 10) * scale
        tip = pin + d * jaw_len
        _poly(labels, np.array([pin + n * base_w, tip, pin - n * base_w]), Part.GRIPPER)
        tips.append(tip)
    return labels, np.array(tips)


def write_synthetic_dataset(out: str | Path, num: int, seed: int = 0, size: tuple[int, int] = (640, 512),
                            test_fraction: float = 0.2) -> Path:
    """Write ``num`` synthetic masks in the simulator's dataset layout; returns the folder."""
    out = Path(out)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    images = []
    for i in range(num):
        labels, tips = synthetic_instrument(rng, size)
        name = f"masks/{i:06d}.png"
        cv2.imwrite(str(out / name), labels)
        images.append(AnnotatedImage(name, size[0], size[1], [TipInstance(tips)], image_id=i))
    write_coco(out / "annotations.json", images)
    n_test = int(round(num * test_fraction))
    write_text_atomic(out / "split.json", json.dumps({"train": list(range(num - n_test)),
                                                       "test": list(range(num - n_test, num))}))
    return out
