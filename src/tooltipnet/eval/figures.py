"""Pictures of an evaluation: the PCK curves (matplotlib, Agg) and contact sheets of the worst frames (OpenCV).

Overlays show the mask in the project's part colours (:func:`tooltipnet.labels.colourize`), the true tips as
rings (white = jaw 1, yellow = jaw 2) and the predicted tips as crosses (cyan, magenta), each joined to the true
tip it was paired with, cropped around the gripper and the tips so that a few pixels of error stay visible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from tooltipnet.io.atomic import atomic_path
from tooltipnet.labels import TIP_COLOURS_PRED, TIP_COLOURS_TRUE, Part, colourize

TILE_PX = 256
CAPTION_PX = 34


def plot_pck(curves: Mapping[str, Mapping[str, np.ndarray]], thresholds: np.ndarray, path: str | Path,
             threshold_px: float, title: str = "PCK: share of frames with tip RMSE below the threshold") -> None:
    """``curves[dataset][method]`` (T,) over ``thresholds`` (T,) px -> one panel per dataset, a line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, len(curves))
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n + 0.6, 3.8), squeeze=False, sharey=True)
    for ax, (dataset, by_method) in zip(axes[0], curves.items()):
        for method, curve in by_method.items():
            ax.plot(thresholds, curve, label=method, linewidth=1.8)
        ax.axvline(threshold_px, color="0.5", linestyle="--", linewidth=1)
        ax.set_title(dataset)
        ax.set_xlabel("threshold (px)")
        ax.set_xlim(float(thresholds[0]), float(thresholds[-1]))
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[0, 0].set_ylabel("share of frames")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _crop_box(labels: np.ndarray, points: np.ndarray, margin: float = 24.0) -> tuple[int, int, int, int]:
    """A square box (x0, y0, x1, y1) round the gripper and the finite points, inside the image where it can be."""
    h, w = labels.shape
    rows, cols = np.nonzero(labels == Part.GRIPPER)
    xs = list(cols) + [p[0] for p in points if np.isfinite(p).all()]
    ys = list(rows) + [p[1] for p in points if np.isfinite(p).all()]
    if not xs:
        return 0, 0, w, h
    x0, x1 = min(xs) - margin, max(xs) + margin
    y0, y1 = min(ys) - margin, max(ys) + margin
    side = max(x1 - x0, y1 - y0, 64.0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return (int(np.floor(cx - side / 2)), int(np.floor(cy - side / 2)),
            int(np.ceil(cx + side / 2)), int(np.ceil(cy + side / 2)))


def overlay_tile(labels: np.ndarray, true: np.ndarray, pred: np.ndarray, caption: Sequence[str],
                 swapped: bool = False) -> np.ndarray:
    """One tile (TILE_PX + CAPTION_PX, TILE_PX, 3) RGB: the cropped mask with true (2, 2) and predicted (2, 2) tips."""
    x0, y0, x1, y1 = _crop_box(labels, np.concatenate([true, pred]))
    h, w = labels.shape
    canvas = np.full((y1 - y0, x1 - x0, 3), 40, np.uint8)  # grey beyond the image border
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = colourize(labels[sy0:sy1, sx0:sx1])
    scale = TILE_PX / canvas.shape[1]
    tile = cv2.resize(canvas, (TILE_PX, TILE_PX), interpolation=cv2.INTER_NEAREST)

    def to_tile(p):  # pixel centres map to the centres of their scaled blocks
        return (int(round((p[0] - x0 + 0.5) * scale - 0.5)), int(round((p[1] - y0 + 0.5) * scale - 0.5)))

    order = [1, 0] if swapped else [0, 1]
    for k in range(2):
        t, p = true[k], pred[order[k]]
        if np.isfinite(p).all():
            cv2.line(tile, to_tile(t), to_tile(p), (160, 160, 160), 1, cv2.LINE_AA)
    for k in range(2):
        cv2.circle(tile, to_tile(true[k]), 6, TIP_COLOURS_TRUE[k], 2, cv2.LINE_AA)
        p = pred[order[k]]
        if np.isfinite(p).all():
            cv2.drawMarker(tile, to_tile(p), TIP_COLOURS_PRED[k], cv2.MARKER_CROSS, 13, 2, cv2.LINE_AA)
    return np.concatenate([tile, _caption_strip(caption)], axis=0)


TIPS_LEGEND = "true tips: rings (white jaw 1, yellow jaw 2)   predicted: crosses (cyan, magenta)"
PARTS_LEGEND = "blue shaft, green wrist, red gripper"


def _caption_strip(caption: Sequence[str]) -> np.ndarray:
    strip = np.full((CAPTION_PX, TILE_PX, 3), 255, np.uint8)
    for i, line in enumerate(caption[:2]):
        cv2.putText(strip, line[:40], (4, 13 + 15 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def mask_tile(labels: np.ndarray, caption: Sequence[str]) -> np.ndarray:
    """One tile (TILE_PX + CAPTION_PX, TILE_PX, 3) RGB: the whole mask in part colours, fitted into the square
    (grey where its aspect leaves room), for a sheet of masks as a command wrote them."""
    h, w = labels.shape
    scale = TILE_PX / max(h, w)
    size = (max(int(round(w * scale)), 1), max(int(round(h * scale)), 1))
    tile = np.full((TILE_PX, TILE_PX, 3), 40, np.uint8)
    # INTER_AREA keeps a thin part visible as a blend where nearest neighbour would drop it
    small = cv2.resize(colourize(labels), size, interpolation=cv2.INTER_AREA)
    y, x = (TILE_PX - size[1]) // 2, (TILE_PX - size[0]) // 2
    tile[y:y + size[1], x:x + size[0]] = small
    return np.concatenate([tile, _caption_strip(caption)], axis=0)


def contact_sheet(tiles: Sequence[np.ndarray], path: str | Path, title: str, columns: int = 4,
                  legend: str = TIPS_LEGEND) -> None:
    """Lay tiles out in a grid under a title and a legend; write a PNG atomically."""
    columns = max(1, min(columns, len(tiles) or 1))
    rows = max(1, -(-len(tiles) // columns))
    th, tw = TILE_PX + CAPTION_PX, TILE_PX
    gap = 4
    head = 40
    sheet = np.full((head + rows * (th + gap), columns * (tw + gap) + gap, 3), 255, np.uint8)
    cv2.putText(sheet, title[:110], (gap, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(sheet, legend, (gap, 33), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    if not tiles:
        cv2.putText(sheet, "no answered frames", (gap, head + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = head + r * (th + gap), gap + c * (tw + gap)
        sheet[y:y + th, x:x + tw] = tile
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
