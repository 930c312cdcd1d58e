"""How plainly a mask shows each true tip: the tip's signed depth inside the instrument's silhouette.

A jaw's tip lies on the silhouette's outline when the mask shows it. It lies deep inside when the jaw points at
or away from the camera (its tip projects onto the other jaw or the wrist, where one gripper label leaves no edge
to mark it), and outside when a flaw clipped the jaw off the mask. The evaluation splits its figures by this
depth, so that a report says how a method does on the tips a mask can show and on those it cannot.

Depth: the distance from the centre of the tip's pixel to the silhouette's boundary, in pixels, positive inside
the instrument (any label but background) and negative outside, divided by the gripper's radius
(:func:`tooltipnet.models.gripper_frame.gripper_extent`) so that one threshold suits a distant gripper and a
close-up. The image border is not a boundary: an instrument cut by it goes on past it.
"""

from __future__ import annotations

import numpy as np

from tooltipnet.coords import distance_to_zero, pixel_index
from tooltipnet.labels import Part
from tooltipnet.models.gripper_frame import gripper_extent

#: The classes of a frame by the depth of its less plainly shown tip, in gripper radii: (label, low, high).
DEPTH_CLASSES: tuple[tuple[str, float, float], ...] = (
    ("off the mask (< -0.1 r)", -np.inf, -0.1),
    ("on the outline (|d| < 0.1 r)", -0.1, 0.1),
    ("inside (0.1-0.2 r)", 0.1, 0.2),
    ("deep inside (>= 0.2 r)", 0.2, np.inf),
)
#: The class of a frame with a tip past the image's border (or no gripper), which has no depth.
NO_DEPTH = "a tip past the border"
#: Every class a frame can fall in, in the order reports list them.
DEPTH_LABELS: tuple[str, ...] = tuple(label for label, _, _ in DEPTH_CLASSES) + (NO_DEPTH,)


def tip_depths(labels: np.ndarray, tips: np.ndarray) -> np.ndarray:
    """Signed depth ``(K,)`` of each tip ``(K, 2)`` inside the instrument's silhouette of ``labels (H, W)``, in
    gripper radii (module docstring). NaN for a tip past the image's border, or every tip where the mask has no
    gripper."""
    tips = np.asarray(tips, dtype=np.float64).reshape(-1, 2)
    depths = np.full(len(tips), np.nan)
    extent = gripper_extent(labels)
    if extent is None:
        return depths
    _, radius = extent
    h, w = labels.shape
    cols, rows = pixel_index(tips).T
    on_image = np.isfinite(tips).all(1) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    if not on_image.any():
        return depths
    instrument = labels != int(Part.BACKGROUND)
    # The image's edge is no boundary (distance_to_zero): a tip near it is as deep as the silhouette makes it.
    inside = distance_to_zero(instrument)  # to the nearest background pixel
    outside = distance_to_zero(~instrument)  # to the nearest instrument pixel
    c, r = cols[on_image], rows[on_image]
    # Half a pixel from centre to edge: a pixel on the outline is 0.5 px inside, its neighbour out 0.5 px outside.
    signed = np.where(instrument[r, c], inside[r, c] - 0.5, -(outside[r, c] - 0.5))
    depths[on_image] = signed / radius
    return depths


def frame_depth(depths: np.ndarray) -> float:
    """A frame's depth: that of its less plainly shown tip (the largest magnitude, its sign kept); NaN where a
    tip has none (past the border, no gripper)."""
    depths = np.asarray(depths, dtype=np.float64)
    if depths.size == 0 or not np.isfinite(depths).all():
        return float("nan")
    return float(depths[np.argmax(np.abs(depths))])


def depth_class(depth: float) -> str:
    """The label of :data:`DEPTH_CLASSES` that holds ``depth``; :data:`NO_DEPTH` for NaN."""
    for label, low, high in DEPTH_CLASSES:
        if low <= depth < high:
            return label
    return NO_DEPTH
