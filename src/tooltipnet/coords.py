"""The pixel coordinate convention, defined once.

Points are ``(x, y)`` in pixels, x to the right and y down, with the origin at the **centre** of the top-left
pixel. Pixel ``labels[i, j]`` therefore covers ``x in [j - 0.5, j + 0.5]``, ``y in [i - 0.5, i + 0.5]`` and the
image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. This is OpenCV's convention for ``projectPoints`` and
``remap``, so a pinhole camera ``u = fx X/Z + cx`` lands on it directly.

All arrays of points have their coordinates in the last axis: ``(..., 2)``.
"""

from __future__ import annotations

import cv2
import numpy as np


def resize_points(points: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Map points from an image of ``src_size = (W, H)`` to the same image resized to ``dst_size = (W', H')``.

    A resize stretches pixel *edges*: ``x' + 0.5 = (x + 0.5) * W' / W``. Using ``x' = x * W' / W`` instead shifts
    every point by up to half a destination pixel, a bias that the tests catch.
    """
    points = np.asarray(points, dtype=np.float64)
    scale = np.array([dst_size[0] / src_size[0], dst_size[1] / src_size[1]])
    return (points + 0.5) * scale - 0.5


def flip_points_horizontal(points: np.ndarray, width: int) -> np.ndarray:
    """Mirror points as ``image[:, ::-1]`` mirrors the pixels."""
    points = np.array(points, dtype=np.float64, copy=True)
    points[..., 0] = (width - 1) - points[..., 0]
    return points


def inside_image(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """True where a point lies on the image, ``size = (W, H)``; pixel edges count as inside."""
    points = np.asarray(points, dtype=np.float64)
    w, h = size
    x, y = points[..., 0], points[..., 1]
    return (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)


def pixel_index(points: np.ndarray) -> np.ndarray:
    """The column and row ``(..., 2)`` (int) of the pixel that holds each point (a point on an edge between two
    pixels goes to the right or lower one)."""
    return np.floor(np.asarray(points, dtype=np.float64) + 0.5).astype(np.int64)


def pixel_grid(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates of every pixel centre of an image of ``size = (W, H)``: two (H, W) arrays ``x, y``."""
    w, h = size
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def ray_exit_distance(start: np.ndarray, direction: np.ndarray, size: tuple[int, int]) -> float:
    """How far along ``direction`` (2,) the ray from ``start`` (2,) leaves the image ``[-0.5, W - 0.5] x
    [-0.5, H - 0.5]`` of ``size = (W, H)``, in units of ``direction``; ``inf`` where it never does."""
    w, h = size
    best = np.inf
    for d, lo, hi, s in ((direction[0], -0.5, w - 0.5, start[0]), (direction[1], -0.5, h - 0.5, start[1])):
        if abs(d) < 1e-12:
            continue
        for bound in (lo, hi):
            t = (bound - s) / d
            if t > 0:
                best = min(best, t)
    return float(best)


def distance_to_zero(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(H, W)`` float32 from each pixel's centre to the centre of the nearest zero pixel of
    ``mask`` (0 on the zero pixels; the image's edge is no boundary), the same on every call.

    Such distances are square roots of whole numbers, and masks hold exact ties between them. OpenCV's exact
    transform (``DIST_MASK_PRECISE``) rounds its float32 result differently from call to call (one wrist piece of
    a simulated mask measured 18.973665 and 18.973667 px, exactly three times a sliver's 6.324555), so a tie fell
    either way and the instrument splitter answered one mask two ways in one process. Rounding the square to the
    whole number it must be makes the answer the same every time.
    """
    d = cv2.distanceTransform(np.asarray(mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d = d.astype(np.float64)
    return np.sqrt(np.rint(d * d)).astype(np.float32)
