"""The image-processing tip detector of Yang et al. 2025, the baseline of the ToolTipNet paper (Table 1).

From the part mask alone:

1. split the gripper label into its two jaws: the two largest connected components; if the jaws touch (one
   component), erode the blob step by step until it falls into two, then give every gripper pixel back to the
   nearer of the two eroded cores; if erosion never separates them, split the blob along its principal axis
   (each jaw is the set of pixels on one side of the axis, i.e. with one sign of their offset along its normal);
2. for each jaw, its principal axis by SVD of its pixel coordinates;
3. on that axis, the jaw pixel farthest from the centroid of the wrist is the jaw's tip.

A mask without gripper or without wrist gets "no answer" (NaN tips, status ``no_gripper`` / ``no_wrist``) rather
than a guess. The method cannot tell the jaws apart, so the order of the two tips is arbitrary (largest jaw first).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tooltipnet.labels import Part
from tooltipnet.prediction import NO_GRIPPER, NO_WRIST, OK, TipPrediction

#: A second connected component counts as a jaw when it holds at least this share of the largest one's pixels;
#: smaller ones are specks of a noisy mask.
MIN_JAW_FRACTION = 0.05
#: Fewer gripper pixels than this is no gripper at all.
MIN_GRIPPER_PIXELS = 3
#: Erosions tried before falling back to the principal-axis split; a jaw is a few pixels to a few tens of
#: pixels wide at 640 x 512, so a blob that is not split after this many steps is gone or will not split.
MAX_EROSIONS = 40
#: A pixel lies "on" the axis when its centre is within this distance of the line: enough that a digital line of
#: any direction leaves no gaps (half the diagonal of a pixel), and no more.
ON_AXIS_PX = 0.5 * np.sqrt(2.0)

_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))


@dataclass
class JawSplit:
    """The two jaws as pixel coordinates ``(n_i, 2)`` in (x, y), and which step separated them:
    ``components``, ``erosion`` or ``axis``."""

    jaws: tuple[np.ndarray, np.ndarray]
    method: str
    erosions: int = 0


def _components(binary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label map and the pixel counts of the components, largest first: (labels (H, W), ids (M,), areas (M,))."""
    n, comp, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas, kind="stable")
    return comp, np.stack([order + 1, areas[order]], axis=1) if n > 1 else np.zeros((0, 2), np.int64)


def _two_jaws(ranked: np.ndarray) -> bool:
    return len(ranked) >= 2 and ranked[1, 1] >= max(1, MIN_JAW_FRACTION * ranked[0, 1])


def _xy(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.stack([cols + offset[0], rows + offset[1]], axis=1).astype(np.float64)


def _principal_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (2,) and unit principal direction (2,) of points (n, 2), by SVD of the centred coordinates."""
    centroid = points.mean(axis=0)
    if len(points) < 2:
        return centroid, np.array([1.0, 0.0])
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return centroid, vt[0]


def split_jaws(gripper: np.ndarray) -> JawSplit:
    """Split a gripper mask (H, W) bool into two jaws (see the module docstring)."""
    comp, ranked = _components(gripper)
    if _two_jaws(ranked):
        return JawSplit((_xy(comp == ranked[0, 0]), _xy(comp == ranked[1, 0])), "components")

    # One jaw-sized blob (plus specks): work on its bounding box, padded so erosion sees background around it.
    blob = comp == ranked[0, 0]
    rows, cols = np.nonzero(blob)
    y0, y1, x0, x1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    crop = np.pad(blob[y0:y1, x0:x1], 1).astype(np.uint8)
    offset = (x0 - 1, y0 - 1)
    eroded = crop
    for step in range(1, MAX_EROSIONS + 1):
        eroded = cv2.erode(eroded, _KERNEL)
        if not eroded.any():
            break
        core, core_ranked = _components(eroded)
        if _two_jaws(core_ranked):
            # Grow the two cores back over the whole blob: each pixel goes to the nearer core.
            dist = [cv2.distanceTransform((core != core_ranked[k, 0]).astype(np.uint8), cv2.DIST_L2, 5)
                    for k in range(2)]
            first = crop.astype(bool) & (dist[0] <= dist[1])
            second = crop.astype(bool) & ~first
            return JawSplit((_xy(first, offset), _xy(second, offset)), "erosion", step)

    points = _xy(blob)
    centroid, axis = _principal_axis(points)
    normal = np.array([-axis[1], axis[0]])
    side = (points - centroid) @ normal >= 0
    if side.all() or not side.any():  # a one-pixel-wide line: both "jaws" are the line itself
        return JawSplit((points, points), "axis")
    return JawSplit((points[side], points[~side]), "axis")


def jaw_tip(jaw: np.ndarray, wrist_centroid: np.ndarray) -> np.ndarray:
    """The tip (2,) of one jaw (n, 2): on its principal axis, the pixel farthest from the wrist centroid."""
    centroid, axis = _principal_axis(jaw)
    offset = jaw - centroid
    off_axis = np.abs(offset @ np.array([-axis[1], axis[0]]))
    candidates = jaw[off_axis <= ON_AXIS_PX]
    if len(candidates) == 0:  # a curved jaw whose centroid lies off it: the pixel reaching farthest along the axis
        along = offset @ (axis if axis @ (centroid - wrist_centroid) >= 0 else -axis)
        return jaw[np.argmax(along)]
    return candidates[np.argmax(np.sum((candidates - wrist_centroid) ** 2, axis=1))]


def detect_tips_svd(labels: np.ndarray) -> TipPrediction:
    """The two jaw tips of a part mask ``labels`` (H, W) of :class:`~tooltipnet.labels.Part` values.

    Returns tips (2, 2) in (x, y) pixels of the mask; confidence is NaN (the method has none); no answer with
    status ``no_gripper`` / ``no_wrist`` where that part is missing.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got {labels.shape}")
    gripper = labels == Part.GRIPPER
    if int(gripper.sum()) < MIN_GRIPPER_PIXELS:
        return TipPrediction.no_answer(NO_GRIPPER)
    wrist = labels == Part.WRIST
    if not wrist.any():
        return TipPrediction.no_answer(NO_WRIST)
    wrist_centroid = _xy(wrist).mean(axis=0)
    split = split_jaws(gripper)
    tips = np.stack([jaw_tip(jaw, wrist_centroid) for jaw in split.jaws])
    return TipPrediction(tips, np.full(2, np.nan), OK)
