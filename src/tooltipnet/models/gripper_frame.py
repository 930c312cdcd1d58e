"""The gripper frame: a square crop of the mask centred on the gripper, scaled to the gripper's size and turned
so that the wrist->gripper axis points up (``model.frame: gripper``).

Why: the simulator poses the instrument anywhere, so the jaws appear at every scale (a 20 px gripper far away, a
300 px one in a close-up) and every orientation. In the image frame a network has to learn the jaws' shapes at
all of them; in the gripper frame it sees one size and one orientation (the way top-down pose estimators crop
each person before placing keypoints), and every tip lands on the same part of the heatmap at a resolution tied
to the gripper rather than to the image. The frame is computed from the mask alone, so training and inference
build it the same way; the tips go in and out by the one affine map, in the pixel-centre convention of
:mod:`tooltipnet.coords` (OpenCV's ``warpAffine`` maps pixel centres to pixel centres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tooltipnet.coords import distance_to_zero
from tooltipnet.labels import Part

#: Fewer wrist pixels than this do not define the axis (the shaft's centroid is used instead).
MIN_AXIS_PIXELS = 10
#: The default of ``model.gripper_ahead``: the frame's centre lies this many gripper radii ahead of the gripper's
#: centroid, along the axis. The tips sit about 0.8 radii ahead (sim9915, median), so the crop spends its pixels on
#: them rather than on the wrist; but a tip hidden behind the wrist projects behind the centroid.
AHEAD = 0.4
#: Gripper pieces smaller than this share of the largest one are specks, left out of centre and size.
SPECK_SHARE = 0.1
#: Where a mask shows neither wrist nor shaft (a close-up whose gripper enters from the border), the frame keeps
#: the image's orientation ("image", every model until session 8) or turns away from the gripper's pixels on the
#: image border ("border"), where the rest of the instrument must be.
LONE_AXES = ("image", "border")
#: Fewer gripper pixels on the border than this do not define the axis.
MIN_BORDER_PIXELS = 3


@dataclass(frozen=True)
class GripperFrame:
    """One mask's gripper frame: ``affine (2, 3)`` maps image pixels to frame pixels; ``side`` is the frame's
    width and height in pixels; ``scale`` frame pixels per image pixel."""

    affine: np.ndarray
    side: int
    scale: float

    def to_frame(self, points: np.ndarray) -> np.ndarray:
        """Image points ``(..., 2)`` -> frame points."""
        points = np.asarray(points, np.float64)
        return points @ self.affine[:, :2].T + self.affine[:, 2]

    def to_image(self, points: np.ndarray) -> np.ndarray:
        """Frame points ``(..., 2)`` -> image points."""
        inverse = cv2.invertAffineTransform(self.affine)
        points = np.asarray(points, np.float64)
        return points @ inverse[:, :2].T + inverse[:, 2]

    def outside_px(self, points: np.ndarray) -> float:
        """How far image points ``(..., 2)`` reach past the frame's square, in frame pixels (0 where every point
        lies on it, the square running from pixel centre 0 to ``side - 1``). A model working in the frame cannot
        place a tip that lies outside: its heatmaps cover the square only."""
        frame = self.to_frame(points).reshape(-1, 2)
        return float(max((-frame).max(initial=0.0), (frame - (self.side - 1)).max(initial=0.0)))

    def warp(self, labels: np.ndarray) -> np.ndarray:
        """Labels ``(H, W)`` -> the frame's labels ``(side, side)`` (nearest, so labels stay labels; background
        past the image's border)."""
        return cv2.warpAffine(np.ascontiguousarray(labels, np.uint8), self.affine, (self.side, self.side),
                              flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _gripper_pixels(labels: np.ndarray) -> np.ndarray | None:
    """``(N, 2)`` x, y of the gripper's pixels without specks; None without a gripper."""
    gripper = (labels == int(Part.GRIPPER)).view(np.uint8)
    # The pieces are labelled inside the gripper's bounding box only, where every piece lies: labelling the whole
    # 640x512 image made the frame cost 2.8 ms a mask instead of 1.3 (the sample masks, AVX2 CPU, one run).
    bx, by, bw, bh = cv2.boundingRect(gripper)
    if bw == 0:
        return None
    count, comp, stats, _ = cv2.connectedComponentsWithStats(gripper[by:by + bh, bx:bx + bw], connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= SPECK_SHARE * areas.max()) + 1
    # Only the kept pieces' bounding box is searched for their pixels.
    x0, y0 = stats[keep, cv2.CC_STAT_LEFT].min(), stats[keep, cv2.CC_STAT_TOP].min()
    x1 = (stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max()
    y1 = (stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max()
    box = comp[y0:y1, x0:x1]
    ys, xs = np.nonzero(box > 0 if len(keep) == count - 1 else np.isin(box, keep))
    return np.stack([xs + x0 + bx, ys + y0 + by], -1).astype(np.float64)


def _centroid(labels: np.ndarray, part: Part) -> np.ndarray | None:
    present = (labels == int(part)).view(np.uint8)
    # The moments of the part's bounding box only: over the whole 640x512 image they cost 0.9 ms a mask, in the
    # box 0.2 ms (the sample masks' wrists, AVX2 CPU, one run); the sums are of whole numbers, so the centroid
    # comes out the same to the bit.
    x, y, w, h = cv2.boundingRect(present)
    moments = cv2.moments(present[y:y + h, x:x + w], binaryImage=True)
    if moments["m00"] < MIN_AXIS_PIXELS:
        return None
    mass = moments["m00"]
    return np.array([(moments["m10"] + x * mass) / mass, (moments["m01"] + y * mass) / mass])


def gripper_extent(labels: np.ndarray, min_extent_px: float = 12.0) -> tuple[np.ndarray, float] | None:
    """The gripper's centroid ``(2,)`` (x, y) and radius in pixels: the 98th percentile of its pixels' distances
    from the centroid, at least ``min_extent_px``, specks left out. None without a gripper. The unit of size of
    everything measured relative to the gripper (the frame, the evaluation's tip depth)."""
    pixels = _gripper_pixels(labels)
    if pixels is None:
        return None
    centre = pixels.mean(0)
    return centre, max(float(np.percentile(np.linalg.norm(pixels - centre, axis=1), 98)), min_extent_px)


def _border_contact(labels: np.ndarray) -> np.ndarray | None:
    """x, y ``(2,)``: the mean of the gripper's pixels on the image's outermost rows and columns; None if fewer
    than :data:`MIN_BORDER_PIXELS`."""
    # The four edges alone (each corner once), not a mask of the whole image.
    h, w = labels.shape
    gripper = int(Part.GRIPPER)
    top, bottom = np.flatnonzero(labels[0] == gripper), np.flatnonzero(labels[-1] == gripper)
    left, right = np.flatnonzero(labels[1:-1, 0] == gripper) + 1, np.flatnonzero(labels[1:-1, -1] == gripper) + 1
    xs = np.concatenate([top, bottom, np.zeros(len(left)), np.full(len(right), w - 1)])
    ys = np.concatenate([np.zeros(len(top)), np.full(len(bottom), h - 1), left, right])
    return np.array([xs.mean(), ys.mean()]) if len(xs) >= MIN_BORDER_PIXELS else None


def shaft_width(labels: np.ndarray) -> float | None:
    """The shaft's apparent width in pixels: twice the largest distance from a shaft pixel to the background,
    through the whole instrument's silhouette (the image border is no boundary). None without a shaft.

    A cylinder's silhouette is as wide from every side, so this measures the instrument's scale at its depth
    where the gripper's own extent does not: a jaw turned to the camera or hidden behind the wrist leaves a
    small gripper, while its tip still lies up to a jaw's length (about 1.3 shaft widths) from the yaw pin."""
    shaft = labels == int(Part.SHAFT)
    if not shaft.any():
        return None
    instrument = (labels != int(Part.BACKGROUND)).view(np.uint8)
    # Within the instrument's bounding box, a fifth of the time of the whole image (5 ms a mask there). A row or
    # column of background goes round the box where the image goes on; where the box meets the image's border it
    # gets none, since the image's edge is no boundary to distance_to_zero.
    x, y, w, h = cv2.boundingRect(instrument)
    rows, cols = labels.shape
    (top, bottom), (left, right) = pads = ((int(y > 0), int(y + h < rows)), (int(x > 0), int(x + w < cols)))
    inside = distance_to_zero(np.pad(instrument[y:y + h, x:x + w], pads))[top:top + h, left:left + w]
    return 2.0 * float(inside[shaft[y:y + h, x:x + w]].max())


def gripper_frame(labels: np.ndarray, side: int, margin: float = 1.4, ahead: float = AHEAD,
                  min_extent_px: float = 12.0, lone_axis: str = "image",
                  shaft_floor: float = 0.0) -> GripperFrame | None:
    """The gripper frame of a label map ``(H, W)``, or None where it has no gripper.

    Centre: ``ahead`` gripper radii ahead of the gripper's centroid. Size: the frame spans ``2 * margin`` times the
    gripper's radius (:func:`gripper_extent`), so the jaws' tips, which lie on the gripper's outline, stay inside.
    With ``shaft_floor > 0`` the radius is at least that many shaft widths (:func:`shaft_width`), but the floor
    never shrinks the frame below one frame pixel per image pixel: the gripper's extent misses a jaw hidden behind
    the wrist, whose tip then falls outside the crop. The floor widens the crop round the same centre. Up: from the
    wrist's centroid (else the shaft's) to the gripper's; a gripper alone keeps the image's orientation, or with
    ``lone_axis="border"`` points away from where it touches the image's border.
    """
    extent = gripper_extent(labels, min_extent_px)
    if extent is None:
        return None
    centre, gripper_radius = extent
    radius = gripper_radius
    if shaft_floor > 0:
        width = shaft_width(labels)
        if width is not None:
            radius = max(radius, min(shaft_floor * width, side / (2.0 * margin)))
    base = _centroid(labels, Part.WRIST)
    if base is None:
        base = _centroid(labels, Part.SHAFT)
    if base is None and lone_axis == "border":
        base = _border_contact(labels)
    axis = centre - base if base is not None else np.array([0.0, -1.0])
    norm = float(np.linalg.norm(axis))
    ux, uy = axis / norm if norm > 1.0 else (0.0, -1.0)
    # A rotation (det +1, so left and right stay as they are) that takes the axis to (0, -1), up on screen.
    rotation = np.array([[-uy, ux], [-ux, -uy]])
    # Ahead by the gripper's own radius, not the floored one: the floor widens the crop round where the gripper
    # puts the tips, and a floored radius would push the centre away from a tip hidden behind the wrist.
    centre = centre + ahead * gripper_radius * np.array([ux, uy])
    scale = side / (2.0 * margin * radius)
    middle = (side - 1) / 2.0
    linear = scale * rotation
    affine = np.concatenate([linear, (np.array([middle, middle]) - linear @ centre)[:, None]], 1)
    return GripperFrame(affine, int(side), float(scale))


def image_fit_frame(shape: tuple[int, int], side: int) -> GripperFrame:
    """The whole image ``shape = (H, W)`` fitted, centred, into the square frame: the fallback for a mask
    without a gripper, which has no tip to place."""
    h, w = shape
    scale = side / max(h, w)
    offset = (side - 1) / 2.0 - scale * (np.array([w, h]) - 1) / 2.0
    affine = np.array([[scale, 0.0, offset[0]], [0.0, scale, offset[1]]])
    return GripperFrame(affine, int(side), float(scale))
