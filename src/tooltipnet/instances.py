"""Split a part-level mask into instruments and find each instrument's tips.

A frame may hold no instrument, one, or several (SurgPose has PSM1 and PSM3 in one view), and real masks add
specks and breaks. The splitter works on *pieces*: the 8-connected components of each part label. An instrument
is a shaft (one or more collinear shaft pieces: a shaft crossed by another instrument shows as two pieces on one
line; two shafts that run together into one piece from two places on the border are cut apart along the lines by
which they enter), the wrist piece that meets the shaft's free end, and the gripper pieces that meet that wrist.
Pieces that join nothing with a shaft form instruments of their own when they are large enough (a shaft hidden or
out of view), otherwise they are specks and are dropped. Blobs of one or two pixels that touch nothing (salt noise)
are dropped before any of this.

Each instrument gets a *case*, a status word of :mod:`tooltipnet.prediction`:

* ``ok`` — shaft (or none visible), wrist and gripper;
* ``no_gripper`` / ``shaft_only`` — nothing to find a tip on (``shaft_only``: no wrist either, e.g. an instrument
  cut by the border so that only its shaft shows);
* ``no_wrist`` — a gripper that meets no wrist; the detector is still run, since the gripper's shape alone can
  place the tips, and the case stays on the result;
* ``instruments_inseparable`` — pieces that two instruments share and that cannot be told apart (two wrists on
  one shaft, one gripper on two wrists); no tips are invented for them.

Instances are numbered 1..K within a frame in the order their shaft enters the image, clockwise round the border
from the top-left corner, so the same scene gives the same ids. Where the user knows which pixels are whose (SAM 2
prompted once per instrument), :func:`split_by_instance_map` takes that map instead of guessing, and keeps its ids.
Shapes: label maps ``(H, W)`` uint8 in :class:`tooltipnet.labels.Part`; points ``(x, y)`` in the project's pixel
convention.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from tooltipnet.coords import distance_to_zero, inside_image, ray_exit_distance
from tooltipnet.errors import InputError
from tooltipnet.labels import Part
from tooltipnet.prediction import (
    INSEPARABLE,
    NO_GRIPPER,
    NO_WRIST,
    OK,
    SHAFT_ONLY,
    TIPS_OUTSIDE,
    TipPrediction,
)

#: The detector raised instead of answering; the instance gets no tip and the message is kept.
DETECTOR_FAILED = "detector_failed"

#: Frame-level cases: what the splitter met in the frame as a whole.
FRAME_EMPTY = "empty"
FRAME_SINGLE = "single"
FRAME_SEPARATE = "separate"  # several instruments, none touching another
FRAME_OVERLAPPING = "overlapping"  # instruments touch or cross and were told apart
FRAME_INSEPARABLE = "inseparable"  # at least one group of pieces could not be told apart

Detector = Callable[[np.ndarray], TipPrediction]


@dataclass(frozen=True)
class SplitConfig:
    """Thresholds of the splitter, relative to the instrument width ``w`` (:func:`instrument_width_px`)."""

    min_piece_area: float = 0.04  # pieces smaller than this (in w**2) are fragments: they follow what they touch
    min_instance_area: float = 0.4  # a group with no shaft smaller than this (in w**2) is a speck
    lone_shaft_area: float = 2.0  # ... and so is a shaft piece alone, off the border, smaller than this
    shaft_line_tolerance: float = 0.25  # a shaft piece lies on another's line within half-width + this * w
    shaft_angle_tolerance_deg: float = 15.0
    gap_filled_share: float = 0.8  # between two pieces of one shaft the mask must hold this share (an occluder)
    free_end_reach: float = 0.75  # a wrist meets a shaft's free end within this * w of it, along the axis
    orphan_reach: float = 0.75  # a gripper meeting no wrist joins the nearest instrument within this * w
    shared_contact_share: float = 0.3  # a piece touching two instruments this evenly is shared by both
    max_pieces: int = 64  # more large pieces than this is not a mask of instruments: one inseparable answer
    # A blob of this many labelled pixels or fewer that touches no other is noise, dropped before anything else
    # (in pixels, not w**2: in clean simulated masks a detached wrist of 3 px can be all the wrist that shows).
    noise_px: int = 2
    min_instance_px: int = 16  # a group of fewer labelled pixels is a speck wherever it lies (no tips to show)
    # Cut two shafts that run together in a V along the lines by which they enter the image. A tracker that knows
    # the instruments from earlier frames shares such a merge out better than the cut guesses it
    # (downstream.tracking, which turns this off: docs/bench-downstream.md, session 17).
    cut_v_shafts: bool = True


@dataclass
class Instance:
    """One instrument of a frame: ``instance_id`` (1..K), its pixels ``mask`` (H, W) bool, ``labels`` (H, W) the
    frame's labels on those pixels and 0 elsewhere, ``entry`` (2,) where its shaft meets the border (NaN if it
    does not), ``case`` (a status word, see the module) and ``note`` saying why."""

    instance_id: int
    mask: np.ndarray
    labels: np.ndarray
    entry: np.ndarray
    case: str
    note: str = ""

    @property
    def parts(self) -> set[Part]:
        return {Part(int(v)) for v in np.unique(self.labels) if v > 0}

    @property
    def area(self) -> int:
        return int(self.mask.sum())


@dataclass
class InstanceSplit:
    """The instruments of a frame, ordered by id, the frame-level ``case`` and the specks dropped (pixels)."""

    instances: list[Instance]
    case: str
    dropped_px: int = 0


@dataclass
class InstanceResult:
    """The answer for one instrument: the splitter's ``instance`` and the detector's ``prediction`` (whose
    ``instance_id`` matches). ``status`` is the case where the splitter refused to answer, else the prediction's."""

    instance: Instance
    prediction: TipPrediction
    note: str = ""

    @property
    def instance_id(self) -> int:
        return self.instance.instance_id

    @property
    def status(self) -> str:
        return self.prediction.status

    @property
    def case(self) -> str:
        return self.instance.case


# ---------------------------------------------------------------------------------------------------------------
# Pieces


@dataclass
class _Piece:
    index: int
    part: int
    rows: np.ndarray
    cols: np.ndarray
    owner: int = -1  # index of the instrument group, -1 = none yet (_CUT_UP: cut into other pieces)

    @property
    def area(self) -> int:
        return int(self.rows.size)

    @property
    def points(self) -> np.ndarray:
        return np.stack([self.cols, self.rows], axis=1).astype(np.float64)


_CUT_UP = -2  # the owner of a piece whose pixels were handed to the pieces cut from it


def _add_cut_piece(pieces: list[_Piece], piece_map: np.ndarray, part: int, rows: np.ndarray, cols: np.ndarray,
                   owner: int = -1, mapped: tuple[np.ndarray, np.ndarray] | None = None) -> _Piece:
    """Append a piece cut from others and name it in the piece map: on its own pixels, or on ``mapped`` (rows,
    cols) where pieces cut apart share pixels (each shared pixel then names one of them)."""
    piece = _Piece(len(pieces), int(part), rows, cols, owner)
    pieces.append(piece)
    piece_map[mapped if mapped is not None else (rows, cols)] = piece.index + 1
    return piece


def _retire(piece: _Piece) -> None:
    """Empty a piece that was cut up: its pixels now belong to the pieces cut from it."""
    piece.rows, piece.cols, piece.owner = piece.rows[:0], piece.cols[:0], _CUT_UP


@dataclass
class _Axis:
    centre: np.ndarray
    direction: np.ndarray  # unit (2,)
    half_width: float
    t_min: float
    t_max: float
    elongation: float


def _axis(points: np.ndarray) -> _Axis:
    centre = points.mean(axis=0)
    rel = points - centre
    cov = rel.T @ rel / max(len(points), 1)
    values, vectors = np.linalg.eigh(cov)
    direction = vectors[:, 1]
    normal = np.array([-direction[1], direction[0]])
    t = rel @ direction
    n = np.abs(rel @ normal)
    elongation = float(np.sqrt(values[1] / max(values[0], 1e-9)))
    return _Axis(centre, direction, float(np.percentile(n, 95)) + 0.5, float(t.min()), float(t.max()), elongation)


def _pieces(labels: np.ndarray) -> tuple[list[_Piece], np.ndarray, tuple[int, int, int, int]]:
    """Connected components (8-connected) of each part: the pieces, a map (H, W) int32 of piece index + 1, and
    the box ``(x0, y0, w, h)`` that holds them all (every piece cut from them later lies inside it too)."""
    from scipy import ndimage

    piece_map = np.zeros(labels.shape, np.int32)
    pieces: list[_Piece] = []
    # Within the box that holds the instruments: the same components, numbered in the same order (by their first
    # pixel in rows), over a fraction of the frame.
    box = cv2.boundingRect((labels > 0).view(np.uint8))
    x0, y0, w, h = box
    if w == 0:
        return pieces, piece_map, box
    in_box = labels[y0:y0 + h, x0:x0 + w]
    for part in (Part.SHAFT, Part.WRIST, Part.GRIPPER):
        count, comp = cv2.connectedComponents((in_box == part).view(np.uint8), connectivity=8)
        # Each component searched within its box, not the whole image: a noisy mask has hundreds of components.
        # (find_objects, since connectedComponentsWithStats took 3x as long as connectedComponents here.)
        for k, (rows_box, cols_box) in enumerate(ndimage.find_objects(comp), start=1):
            rows, cols = np.nonzero(comp[rows_box, cols_box] == k)
            rows, cols = rows + rows_box.start + y0, cols + cols_box.start + x0
            piece = _Piece(len(pieces), int(part), rows, cols)
            pieces.append(piece)
            piece_map[rows, cols] = piece.index + 1
    return pieces, piece_map, box


def _contacts(piece_map: np.ndarray, box: tuple[int, int, int, int]) -> dict[tuple[int, int], np.ndarray]:
    """Pixels where two pieces meet (8-neighbours): ``{(a, b): (n, 2) array of (row, col) on a's side}``, looked
    for inside ``box``, the box that holds every piece (:func:`_pieces`), a fraction of a frame's pixels."""
    x0, y0, w, h = box
    piece_map = piece_map[y0:y0 + h, x0:x0 + w]
    sides_a, sides_b, where_a, where_b = [], [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        c0a, c1a = max(0, -dc), w - max(0, dc)
        c0b, c1b = max(0, dc), w - max(0, -dc)
        a = piece_map[0:h - dr, c0a:c1a]
        b = piece_map[dr:h, c0b:c1b]
        # Neighbours that differ are few (the outlines): test them for two pieces there, not the whole box.
        rows, cols = np.nonzero(a != b)
        side_a, side_b = a[rows, cols], b[rows, cols]
        both = (side_a > 0) & (side_b > 0)
        rows, cols = rows[both], cols[both]
        sides_a.append(side_a[both])
        sides_b.append(side_b[both])
        where_a.append(np.stack([rows + y0, cols + c0a + x0], axis=1))
        where_b.append(np.stack([rows + dr + y0, cols + c0b + x0], axis=1))
    ids_a = np.concatenate(sides_a + sides_b).astype(np.int64) - 1
    ids_b = np.concatenate(sides_b + sides_a).astype(np.int64) - 1
    where = np.concatenate(where_a + where_b)
    contacts: dict[tuple[int, int], np.ndarray] = {}
    if ids_a.size == 0:
        return contacts
    key = ids_a * (int(piece_map.max()) + 1) + ids_b
    order = np.argsort(key, kind="stable")
    key, ids_a, ids_b, where = key[order], ids_a[order], ids_b[order], where[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    for s0, s1 in zip(starts, ends):
        contacts[(int(ids_a[s0]), int(ids_b[s0]))] = np.unique(where[s0:s1], axis=0)
    return contacts


def _neighbours(contacts: dict[tuple[int, int], np.ndarray]) -> dict[int, dict[int, int]]:
    """``{piece: {touching piece: contact pixels}}``."""
    index: dict[int, dict[int, int]] = {}
    for (a, b), px in contacts.items():
        index.setdefault(a, {})[b] = len(px)
    return index


def _border_perimeter(points: np.ndarray, size: tuple[int, int]) -> float:
    """Position of a point on the border, clockwise from the top-left corner, in pixels along the perimeter."""
    w, h = size
    x, y = float(points[0]), float(points[1])
    distances = (y, (w - 1) - x, (h - 1) - y, x)  # top, right, bottom, left
    side = int(np.argmin(distances))
    if side == 0:
        return x
    if side == 1:
        return (w - 1) + y
    if side == 2:
        return (w - 1) + (h - 1) + ((w - 1) - x)
    return 2 * (w - 1) + (h - 1) + ((h - 1) - y)


# ---------------------------------------------------------------------------------------------------------------
# Splitting


def _piece_axis(piece: _Piece, axes: dict[int, _Axis]) -> _Axis:
    """``piece``'s axis, fitted once and kept in ``axes`` (by piece index)."""
    if piece.index not in axes:
        axes[piece.index] = _axis(piece.points)
    return axes[piece.index]


def _on_one_line(big: _Piece, small: _Piece, fg: np.ndarray, w: float, config: SplitConfig,
                 axes: dict[int, _Axis]) -> bool:
    """True where ``small`` continues ``big``'s shaft across something lying over it. A shaft enters the image
    once, so two pieces that both reach the border are two instruments (e.g. two facing each other). ``axes``
    keeps each piece's axis between calls: the search tries every pair of shaft pieces."""
    if _piece_on_border(big, fg.shape) and _piece_on_border(small, fg.shape):
        return False
    a = _piece_axis(big, axes)
    pts = small.points
    rel = pts - a.centre
    normal = np.array([-a.direction[1], a.direction[0]])
    offset = np.abs(rel @ normal)
    if np.percentile(offset, 90) > a.half_width + config.shaft_line_tolerance * w:
        return False
    b = _piece_axis(small, axes)
    if b.elongation > 2.0 and small.area > (0.8 * w) ** 2:
        cos = abs(float(a.direction @ b.direction))
        if cos < np.cos(np.radians(config.shaft_angle_tolerance_deg)):
            return False
    # They must not overlap along the axis, and what lies between them must be instrument (the occluder).
    t = rel @ a.direction
    if t.min() > a.t_max:
        gap = (a.t_max, float(t.min()))
    elif t.max() < a.t_min:
        gap = (float(t.max()), a.t_min)
    else:
        return False
    samples = np.linspace(gap[0], gap[1], max(3, int(gap[1] - gap[0]) + 1))
    offsets = np.linspace(-0.5, 0.5, 5) * a.half_width
    # Five lines along the gap; rint rounds half to even, as round() does.
    xy = a.centre + a.direction * samples[:, None, None] + normal * offsets[None, :, None]
    cols, rows = np.rint(xy[..., 0]).astype(np.int64).ravel(), np.rint(xy[..., 1]).astype(np.int64).ravel()
    inside = (rows >= 0) & (rows < fg.shape[0]) & (cols >= 0) & (cols < fg.shape[1])
    filled = fg[rows[inside], cols[inside]]
    return bool(filled.size) and float(np.mean(filled)) >= config.gap_filled_share


@dataclass
class _ShaftEnd:
    """A shaft group's axis and which of its ends are free (not at the border): ``free`` holds ``"min"``,
    ``"max"`` or both, naming the end of the axis coordinate ``t``."""

    axis: _Axis
    free: tuple[str, ...]
    enters: bool = True  # the shaft reaches the image border


def _shaft_ends(group_pieces: list[_Piece], shape: tuple[int, int]) -> _ShaftEnd:
    """The free end of a shaft is the one away from where it enters the image; ends that an occluder makes in
    the middle of a shaft are not free ends, since the shaft's pieces are taken together."""
    points = np.concatenate([p.points for p in group_pieces])
    ax = _axis(points)
    h, w = shape
    on_border = _near_border(points, (w, h), 1.0)
    if not on_border.any():
        return _ShaftEnd(ax, ("min", "max"), enters=False)
    t_border = float(np.median((points[on_border] - ax.centre) @ ax.direction))
    return _ShaftEnd(ax, ("max",) if t_border - ax.t_min < ax.t_max - t_border else ("min",))


def _free_end_scores(wp: _Piece, pieces: list[_Piece], contacts, neighbours: dict[int, int],
                     ends: dict[int, _ShaftEnd], w: float, config: SplitConfig
                     ) -> tuple[dict[int, float], dict[int, int]]:
    """How strongly a wrist piece meets each shaft group at the shaft's free end: contact pixels within reach of
    the free end along the group's axis, plus a little for any contact; and, per group, the free-end pixels alone."""
    scores: dict[int, float] = {}
    at_end_px: dict[int, int] = {}
    reach = config.free_end_reach * w
    for b, n in neighbours.items():
        sp = pieces[b]
        if sp.part != Part.SHAFT or sp.owner < 0:
            continue
        end = ends[sp.owner]
        px = contacts[(wp.index, b)][:, ::-1].astype(np.float64)
        t = (px - end.axis.centre) @ end.axis.direction
        at_end = np.zeros(t.shape, bool)
        if "max" in end.free:
            at_end |= t > end.axis.t_max - reach
        if "min" in end.free:
            at_end |= t < end.axis.t_min + reach
        scores[sp.owner] = scores.get(sp.owner, 0.0) + float(at_end.sum()) + 0.1 * n
        at_end_px[sp.owner] = at_end_px.get(sp.owner, 0) + int(at_end.sum())
    return scores, at_end_px


def _split_by_nearest_shaft(wp: _Piece, groups: list[int], pieces: list[_Piece], shape: tuple[int, int]
                            ) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Split a wrist piece's pixels by which shaft group's pixels lie nearest: ``rows, cols`` per group."""
    from scipy import ndimage

    distances = []
    for g in groups:
        shaft = np.ones(shape, bool)
        for p in pieces:
            if p.part == Part.SHAFT and p.owner == g:
                shaft[p.rows, p.cols] = False
        distances.append(ndimage.distance_transform_edt(shaft)[wp.rows, wp.cols])
    nearest = np.argmin(np.stack(distances), axis=0)
    out = []
    for k, g in enumerate(groups):
        sel = nearest == k
        if sel.any():
            out.append((wp.rows[sel], wp.cols[sel], g))
    return out


def _ridge_half_width(shape: tuple[int, int], pieces: list[_Piece]) -> float:
    """Half the width of a band-like region: the median distance-to-background on its ridge (the pixels whose
    distance is a local maximum), which a crossing of two bands does not inflate the way the maximum would."""
    if not pieces:
        return 0.0
    rows = np.concatenate([p.rows for p in pieces])
    cols = np.concatenate([p.cols for p in pieces])
    dist = distance_to_zero(_ringed_box(rows, cols))
    ridge = (dist > 1.0) & (dist >= cv2.dilate(dist, np.ones((3, 3), np.uint8)))
    return float(np.median(dist[ridge])) if ridge.any() else float(dist.max())


def _half_line_length(start: np.ndarray, direction: np.ndarray, shape: tuple[int, int]) -> float:
    t = ray_exit_distance(start, direction, (shape[1], shape[0]))
    return t if np.isfinite(t) else 0.0


def _split_shaft_by_wrists(shaft_pieces: list[_Piece], wrists: list[_Piece], contacts, shape: tuple[int, int],
                           config: SplitConfig, min_fill: float = 0.7):
    """Cut shaft pixels that two or more instruments share into one straight strip per wrist.

    Each wrist meets its shaft's free end; from the middle of that contact the shaft runs in the direction, of
    those pointing away from the wrist, along which a strip of the shaft's width is best filled with shaft
    pixels. Wrist pieces whose lines coincide share one strip. Shaft pixels go to the strip whose centre line is
    nearest, and those inside two strips (where the shafts cross) to both. Returns ``[(wrists, rows, cols)]``
    per strip. ``None`` where a strip is not filled to
    ``min_fill`` (the shape is not straight shafts) or a wrist does not touch the shaft."""
    if not shaft_pieces:
        return None
    points = np.concatenate([p.points for p in shaft_pieces])
    ridge_half_width = max(1.0, _ridge_half_width(shape, shaft_pieces))
    lines = []
    for wp in wrists:
        # Shafts running side by side widen the ridge; the wrist's own width bounds the shaft's (the LND's wrist
        # is 6 mm across, its shaft 8.36 mm: a half-width of 0.7 wrist widths, 0.75 leaves room for perspective).
        wrist_width = _ridge_half_width(shape, [wp]) * 2.0
        half_width = max(1.0, min(ridge_half_width, 0.75 * wrist_width))
        touch = [contacts[(sp.index, wp.index)] for sp in shaft_pieces if (sp.index, wp.index) in contacts]
        if not touch:
            return None
        contact = np.concatenate(touch)[:, ::-1].astype(np.float64).mean(axis=0)
        away = contact - wp.points.mean(axis=0)
        away_angle = float(np.arctan2(away[1], away[0]))
        # The wrist's own axis breaks ties (shafts side by side fill many strips equally well).
        wrist_axis = _axis(wp.points).direction
        angles = away_angle + np.radians(np.arange(-88, 89, 2))
        fills = []
        # The offsets from the contact, once for all 89 directions, and their columns contiguous.
        rel = points - contact
        rel_x, rel_y = np.ascontiguousarray(rel[:, 0]), np.ascontiguousarray(rel[:, 1])
        for angle in angles:
            d = np.array([np.cos(angle), np.sin(angle)])
            t = rel @ d
            offset = np.abs(rel_x * d[1] - rel_y * d[0])
            count = np.count_nonzero((t >= 0) & (offset <= half_width))
            length = _half_line_length(contact, d, shape)
            fills.append(count / max(1.0, length * 2 * half_width))
        fills = np.array(fills)
        near_best = np.flatnonzero(fills >= fills.max() - 0.02)
        alignment = [abs(np.cos(angles[i]) * wrist_axis[0] + np.sin(angles[i]) * wrist_axis[1]) for i in near_best]
        pick = int(near_best[int(np.argmax(alignment))])
        best = (float(fills[pick]), np.array([np.cos(angles[pick]), np.sin(angles[pick])]))
        if best[0] < min_fill:
            return None
        lines.append((contact, best[1], half_width))
    # Wrist pieces whose shaft lines coincide continue one shaft (a wrist broken by something lying over it).
    clusters: list[list[int]] = []
    for k, (contact, d, hw) in enumerate(lines):
        for cluster in clusters:
            c0, d0, hw0 = lines[cluster[0]]
            normal = np.array([-d0[1], d0[0]])
            if abs(float(d @ d0)) > np.cos(np.radians(config.shaft_angle_tolerance_deg)) \
                    and abs(float((contact - c0) @ normal)) <= max(hw, hw0):
                cluster.append(k)
                break
        else:
            clusters.append([k])
    if len(clusters) > 1:
        # Each shaft enters the image: its line must leave the image where this shaft group meets the border,
        # and two shafts must leave it apart (a single foreshortened shaft can fit two lines, not two exits).
        h, w = shape
        on_border = _near_border(points, (w, h), 1.0)
        border_points = points[on_border]
        exits = []
        for cluster in clusters:
            contact, d, hw = lines[cluster[0]]
            exit_point = contact + d * _half_line_length(contact, d, shape)
            if border_points.size == 0 or \
                    np.min(np.linalg.norm(border_points - exit_point, axis=1)) > hw + 2.0:
                return None
            exits.append((exit_point, hw))
        for i, (a, hw_a) in enumerate(exits):
            for b, hw_b in exits[i + 1:]:
                if np.linalg.norm(a - b) < 0.5 * (hw_a + hw_b):
                    return None
    distances = []
    for cluster in clusters:
        contact, d, _ = lines[cluster[0]]
        rel = points - contact
        offset = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
        behind = np.clip(-(rel @ d), 0, None)  # beyond the free end the distance grows again
        distances.append(np.hypot(offset, behind))
    distances = np.stack(distances)
    nearest = np.argmin(distances, axis=0)
    rows, cols = points[:, 1].astype(np.intp), points[:, 0].astype(np.intp)
    # Where the strips cross, the pixels belong to both shafts (the nearer one hides the other there).
    out = []
    for k, cluster in enumerate(clusters):
        half_width = lines[cluster[0]][2]
        mine = (nearest == k) | (distances[k] <= half_width + 1.0)
        out.append(([wrists[i] for i in cluster], rows[mine], cols[mine]))
    return out


@dataclass
class _ShaftLine:
    """A shaft's centre line as it enters the image: from ``start`` on the border along ``direction`` (unit, into
    the image), ``half_width`` px across; its sides run straight for ``length`` px (the longer of the two)."""

    start: np.ndarray
    direction: np.ndarray
    half_width: float
    length: float

    def distance(self, points: np.ndarray) -> np.ndarray:
        rel = points - self.start
        return np.abs(rel[:, 0] * self.direction[1] - rel[:, 1] * self.direction[0])


def _straight_start(points: np.ndarray, tolerance: float) -> tuple[np.ndarray, float]:
    """The longest leading stretch of an ordered run of outline points (N, 2) that keeps within ``tolerance`` px of
    one straight line: its unit direction (from the first point on) and its length. Zero length if under 3 points.
    Prefixes of 3, 5, 7, ... points are fitted (principal axis, as :func:`_axis`) until the first that strays; the
    fits come from running sums, a block of prefixes at a time: a fifth of the cost of fitting each afresh."""
    n = len(points)
    if n < 3:
        return np.zeros(2), 0.0
    cumulative = np.cumsum(points, axis=0)
    cumulative_outer = np.cumsum(points[:, :, None] * points[:, None, :], axis=0)
    best = (np.zeros(2), 0.0)
    lo, block = 3, 32
    while lo <= n:
        ks = np.arange(lo, min(n, lo + block) + 1, 2)
        centre = cumulative[ks - 1] / ks[:, None]
        cov = cumulative_outer[ks - 1] / ks[:, None, None] - centre[:, :, None] * centre[:, None, :]
        direction = np.linalg.eigh(cov)[1][:, :, 1]  # (K, 2), the major axis
        normal = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
        rel = points[None, : ks[-1]] - centre[:, None]  # (K, ks[-1], 2)
        inside = np.arange(ks[-1])[None] < ks[:, None]
        deviation = np.where(inside, np.abs(np.einsum("kij,kj->ki", rel, normal)), 0.0).max(axis=1)
        strays = np.flatnonzero(deviation > tolerance)
        last = (strays[0] if strays.size else len(ks)) - 1
        if last >= 0:
            k, d = int(ks[last]), direction[last]
            t = rel[last, :k] @ d
            d = d if float((points[k - 1] - points[0]) @ d) >= 0 else -d
            best = (d, float(t.max() - t.min()))
        if strays.size:
            break
        lo, block = int(ks[-1]) + 2, 2 * block
    return best


def _border_stretches(region: np.ndarray) -> list[tuple[np.ndarray, list[int], list[int]]]:
    """Where a region (H, W) bool meets the border: per outer outline that both meets and leaves it, its points
    (N, 2), starting off the border, and the first and last index of each run of points on it (a stretch)."""
    h, w = region.shape
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for contour in contours:
        pts = contour[:, 0, :].astype(np.float64)
        on = _near_border(pts, (w, h), 1.0)
        if len(pts) < 8 or not on.any() or on.all():
            continue
        shift = int(np.flatnonzero(~on)[0])
        pts, on = np.roll(pts, -shift, axis=0), np.roll(on, -shift)
        edges = np.flatnonzero(np.diff(on.astype(np.int8)))
        starts, ends = list(edges[::2] + 1), list(edges[1::2])  # on[s..e] is a stretch
        if len(ends) < len(starts):
            ends.append(len(pts) - 1)
        out.append((pts, starts, ends))
    return out


def _lines_from_border(outlines: list[tuple[np.ndarray, list[int], list[int]]], shape: tuple[int, int],
                       min_gap: float) -> list[_ShaftLine]:
    """The centre lines of the straight bands by which a region enters the image, from its
    :func:`_border_stretches`: for each stretch of the border the region's outline runs along, the outline's two
    edges leaving it are the band's sides; the line runs from the stretch's middle along their mean direction,
    weighted by how far each stays straight (the inner side of a V soon meets the other band). Stretches joined by
    a shallow excursion of the outline (a ragged edge, a hole at the border, a corner cut off: shallower than
    ``min_gap`` px or half the longer stretch) are one; where the two edges part ways, the stretch is a band's side
    grazing the border and gives no line. At most one line per stretch."""
    h, w = shape
    lines = []
    for pts, starts, ends in outlines:
        n = len(pts)

        def close(a: list[int], b: list[int]) -> bool:
            # The outline between two stretches keeps near the border (a hole or a dent at the border, a corner of
            # the image cut off by a wide band), against the gap or the stretches themselves; two bands part
            # deep into the picture.
            between = pts[np.arange(a[1] + 1, b[0] + (n if b[0] <= a[1] else 0)) % n]
            depth = float(np.max(_side_distances(between, (h, w)).min(axis=-1)))
            return depth < max(min_gap, 0.5 * max(a[1] - a[0] + 1, b[1] - b[0] + 1))

        merged: list[list[int]] = []
        for s, e in zip(starts, ends):
            if merged and close(merged[-1], [s, e]):
                merged[-1][1] = e
            else:
                merged.append([s, e])
        if len(merged) > 1 and close(merged[-1], merged[0]):
            last = merged.pop()  # joined round the start of the outline
            merged[0] = [last[0] - n, merged[0][1]]
        for s, e in merged:
            stretch = pts[np.arange(s, e + 1) % n]
            if len(stretch) < 3:
                continue
            ahead = pts[np.arange(e + 1, e + 1 + n // 2) % n]
            behind = pts[np.arange(s - 1, s - 1 - n // 2, -1) % n]
            sides = [_straight_start(side, max(1.5, 0.05 * len(stretch))) for side in (ahead, behind)]
            if min(length for _, length in sides) > 0 and float(sides[0][0] @ sides[1][0]) < 0.5:
                continue  # the sides part ways: a band's side grazing the border, not a band entering
            direction = sum(d * length for d, length in sides)
            norm = float(np.linalg.norm(direction))
            if norm < 1e-9:
                continue
            direction = direction / norm
            start = stretch[len(stretch) // 2]
            crossing = abs(float(direction @ _inward_normal(start, (h, w))))
            half_width = max(1.0, 0.5 * len(stretch) * crossing)
            lines.append(_ShaftLine(start, direction, half_width, max(length for _, length in sides)))
    return lines


def _side_distances(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Distances (..., 4) of points (..., 2) from the image's top, right, bottom and left rows of pixels."""
    h, w = shape
    x, y = points[..., 0], points[..., 1]
    return np.stack([y, (w - 1) - x, (h - 1) - y, x], axis=-1)


def _inward_normal(point: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The unit normal into the image at the side nearest ``point`` (2,)."""
    side = int(np.argmin(_side_distances(point, shape)))
    return np.array(((0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 0.0))[side])


def _cut_shafts_entering_apart(group_pieces: list[_Piece], shape: tuple[int, int], config: SplitConfig
                               ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None:
    """Cut a shaft region that enters the image at two or more places along different lines into one straight
    strip per line: two shafts that run together in a V (one partly behind the other), which share the shaft label
    and so form one piece. A shaft enters the image once, and it is straight, so stretches of border whose lines
    coincide are one shaft seen through (both of its ends out of view). Returns, per line, the ``rows, cols`` of
    its strip (pixels inside two strips, where the shafts cross, go to both) and the ``rows, cols`` nearest its
    line (by which other pieces touch it); ``None`` where the region is one shaft."""
    points = np.concatenate([p.points for p in group_pieces])
    region = np.zeros(shape, bool)
    region[points[:, 1].astype(np.intp), points[:, 0].astype(np.intp)] = True
    outlines = _border_stretches(region)
    if sum(len(starts) for _, starts, _ in outlines) < 2:
        return None  # a line per stretch at most, and two lines are needed: most frames end here, cheaply
    rough_half_width = max(1.0, _ridge_half_width(shape, group_pieces))
    # A band, not a nub: the shaft's sides run straight into the picture for most of its half-width.
    lines = [line for line in _lines_from_border(outlines, shape, min_gap=rough_half_width)
             if line.length >= 0.75 * line.half_width]
    kept: list[_ShaftLine] = []
    for line in sorted(lines, key=lambda ln: -ln.length):
        # Parallel lines whose bands overlap are one shaft (both of its ends out of view, or its side meeting a
        # second stretch of border).
        if not any(abs(float(line.direction @ k.direction)) > np.cos(np.radians(config.shaft_angle_tolerance_deg))
                   and min(float(k.distance(line.start[None])[0]), float(line.distance(k.start[None])[0]))
                   <= max(line.half_width + k.half_width, 2.0 * rough_half_width)
                   for k in kept):
            kept.append(line)
    # A second shaft shows pixels of its own outside every other band, a band's worth at least; a stretch of one
    # shaft's outline that meets the border again (its end, in a corner) does not. The bands are taken at least as
    # wide as the region's own ridge says, since the width read off a stretch of border is only as good as its angle.
    while len(kept) >= 2:
        distances = np.stack([line.distance(points) for line in kept])
        nearest = np.argmin(distances, axis=0)
        outside = distances > np.array([max(line.half_width, rough_half_width) + 1.0 for line in kept])[:, None]
        own = [int(np.count_nonzero((nearest == k) & np.delete(outside, k, axis=0).all(axis=0)))
               for k in range(len(kept))]
        weakest = int(np.argmin(own))
        if own[weakest] >= max(rough_half_width, kept[weakest].half_width) ** 2:
            break
        kept.pop(weakest)
    if len(kept) < 2:
        return None
    rows, cols = points[:, 1].astype(np.intp), points[:, 0].astype(np.intp)
    strips = []
    for k, line in enumerate(kept):
        mine = (nearest == k) | (distances[k] <= line.half_width + 1.0)
        strips.append((rows[mine], cols[mine], rows[nearest == k], cols[nearest == k]))
    return strips


def _thickness(piece: _Piece, shape: tuple[int, int]) -> float:
    """Twice the largest distance from a pixel of the piece to its outside (the border of the image counts as
    outside): the width of a band-like piece, in pixels."""
    return 2.0 * float(distance_to_zero(_ringed_box(piece.rows, piece.cols)).max())


def _ringed_box(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The pixels ``rows, cols`` (non-empty) as 1 in a uint8 map of their bounding box and a ring of 0 round it.
    Every pixel outside the box is 0 too, so a distance to the nearest 0 comes out as over the whole frame with the
    image's border as 0 (the ring or a nearer 0 is always reached first), for a fraction of the frame's pixels."""
    r0, c0 = int(rows.min()), int(cols.min())
    box = np.zeros((int(rows.max()) - r0 + 3, int(cols.max()) - c0 + 3), np.uint8)
    box[rows - r0 + 1, cols - c0 + 1] = 1
    return box


def _wrist_families(wrists: list[_Piece], pieces: list[_Piece], touching) -> list[list[_Piece]]:
    """The wrist pieces on one shaft grouped by their grippers: pieces that touch a common gripper piece (or one
    that another piece of the group touches) are one wrist, broken by its own gripper lying over it. Two or more
    families, each with a gripper of its own, are two or more instruments. Pieces that touch no gripper are left
    out."""
    families: list[tuple[set[int], list[_Piece]]] = []
    for wp in wrists:
        grippers = {b for b in touching(wp.index) if pieces[b].part == Part.GRIPPER}
        if not grippers:
            continue
        joined = [f for f in families if f[0] & grippers]
        merged = (grippers.union(*(g for g, _ in joined)), [q for _, ws in joined for q in ws] + [wp])
        families = [f for f in families if not (f[0] & grippers)] + [merged]
    return [ws for _, ws in families]


def _riding_wrists(wrists: list[_Piece], families: list[list[_Piece]], fg: np.ndarray, w: float
                   ) -> dict[int, _Piece]:
    """Wrist pieces that take no shaft line of their own, since fitted from a piece of a wrist, the line would cut
    the instrument's own shaft into a second instrument. Returns ``{piece index: the wrist piece it follows}``:
    - in one of ``families``, the wrists' :func:`_wrist_families` (one wrist that its gripper cuts in two), every
      piece but the largest follows the largest;
    - a piece that touches no gripper and lies within half an instrument width of one that does, with no
      background between them (one wrist that its own shaft, nearer the camera, cuts in two), follows that one's
      family."""
    host_of = {q.index: max(family, key=lambda p: p.area) for family in families for q in family}
    riders = {i: host for i, host in host_of.items() if host.index != i}
    with_gripper = [p for p in wrists if p.index in host_of]
    if not with_gripper:
        return riders
    for p in wrists:
        if p.index in host_of:
            continue
        distance, near = min(((_piece_distance(p, q), q) for q in with_gripper), key=lambda t: t[0])
        if distance <= 0.5 * w and _background_between(p, near, fg) == 0.0:
            riders[p.index] = host_of[near.index]
    return riders


def _piece_on_border(piece: _Piece, shape: tuple[int, int]) -> bool:
    h, w = shape
    return bool((piece.rows == 0).any() or (piece.rows == h - 1).any() or (piece.cols == 0).any()
                or (piece.cols == w - 1).any())


class _UnionFind:
    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i: int, j: int) -> None:
        self.parent[self.find(i)] = self.find(j)


def _case_of_parts(parts: set[int]) -> str:
    """An instrument's case from the parts it shows (see the module docstring)."""
    if Part.GRIPPER not in parts:
        return SHAFT_ONLY if Part.WRIST not in parts else NO_GRIPPER
    return NO_WRIST if Part.WRIST not in parts else OK


def _checked_labels(labels: np.ndarray) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"a label map must be 2-D (H, W), got shape {labels.shape}")
    if labels.size and (int(labels.max()) >= len(Part) or int(labels.min()) < 0):
        raise InputError(f"label map holds value {int(labels.max())}, not a tooltipnet.labels.Part")
    return labels.astype(np.uint8, copy=False)


def _without_noise(labels: np.ndarray, fg: np.ndarray, max_px: int) -> tuple[np.ndarray, int, np.ndarray]:
    """``labels`` (``fg``: its labelled pixels) without the blobs of at most ``max_px`` labelled pixels that touch
    no other blob, how many pixels went, and the map (H, W) int32 of the 8-connected blobs (those that stay keep
    their numbers). Salt noise is such blobs. Each one was a piece of its own in the pairwise shaft search (1 % of
    salt on a drawn 320x256 frame took 6-8 s, against 0.01 s now), and a one-pixel gripper among them passed for
    an instrument (tests/test_instances.py, salt noise; docs/bench-realistic.md, "Salt noise")."""
    count, blob = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    area = np.bincount(blob.ravel(), minlength=count)[1:]
    noise = area <= max_px
    if not noise.any():
        return labels, 0, blob
    keep = np.r_[True, ~noise]  # blob 0 is the background
    return np.where(keep[blob], labels, 0).astype(np.uint8), int(area[noise].sum()), blob


def split_instruments(labels: np.ndarray, config: SplitConfig | None = None) -> InstanceSplit:
    """Split a frame's label map ``(H, W)`` into instruments (see the module docstring). Never raises on a mask
    of valid labels (:class:`InputError` for anything else); an empty mask gives no instance."""
    from tooltipnet.sim.flaws import instrument_width_px

    config = config or SplitConfig()
    labels = _checked_labels(labels)
    h, w_img = labels.shape
    fg = labels > 0
    if not fg.any():
        return InstanceSplit([], FRAME_EMPTY)
    w = max(2.0, instrument_width_px(labels))
    labels, noise_px, blob = _without_noise(labels, fg, config.noise_px)
    if noise_px:
        fg = labels > 0
        if not fg.any():
            return InstanceSplit([], FRAME_EMPTY, noise_px)
    pieces, piece_map, pieces_box = _pieces(labels)
    contacts = _contacts(piece_map, pieces_box)
    min_piece = config.min_piece_area * w * w

    neighbour_index = _neighbours(contacts)

    def touching(i: int) -> dict[int, int]:
        return neighbour_index.get(i, {})

    if sum(p.area >= min_piece for p in pieces) > config.max_pieces:
        mask = fg.copy()
        inst = Instance(1, mask, labels.copy(), _entry_point(labels, mask), INSEPARABLE,
                        f"mask too fragmented to split ({len(pieces)} pieces)")
        return InstanceSplit([inst], FRAME_INSEPARABLE)

    # Fragments (small pieces beside a much thicker one, e.g. a sliver left by a part-border error) join the larger
    # piece they touch most. "Small" is measured against the neighbour's own thickness, not the frame's widest
    # instrument, so the wrist of a far instrument beside a near one is not taken for a sliver.
    # Only a piece whose label has a much larger piece in the same blob can be a sliver: the one wrist of an
    # instrument seen end-on beside a shaft ten times its width is not one.
    thickness = {p.index: _thickness(p, labels.shape) for p in pieces}
    blob_of = {p.index: int(blob[p.rows[0], p.cols[0]]) for p in pieces}
    largest_of_label: dict[tuple[int, int], int] = {}
    for p in pieces:
        key = (blob_of[p.index], p.part)
        largest_of_label[key] = max(largest_of_label.get(key, 0), p.area)
    fragment_of: dict[int, int] = {}
    for p in pieces:
        larger = {b: n for b, n in touching(p.index).items() if pieces[b].area > p.area}
        if not larger or largest_of_label[(blob_of[p.index], p.part)] < 4 * p.area:
            continue
        if p.part in (Part.WRIST, Part.GRIPPER) and all(pieces[b].part == Part.SHAFT for b in larger) and any(
                pieces[b].part in (Part.WRIST, Part.GRIPPER) and pieces[b].part != p.part for b in touching(p.index)):
            continue  # a wrist and a gripper that meet, lying on a shaft: a far instrument's end, not a sliver
        scale = max(thickness[b] for b in larger)
        host = max(larger, key=larger.get)
        # A thin shaft sliver inside the picture, touching only a wrist or gripper that meets a shaft ten times its
        # size, is the clevis glimpsed past that wrist: a shaft seen whole is about as thick as its wrist. (Where
        # the wrist's other shaft piece is not much larger, the two are one shaft seen on both sides of its wrist.)
        glimpse = p.part == Part.SHAFT and thickness[p.index] < scale / 3 and p.area < scale * scale and all(
            pieces[b].part != Part.SHAFT for b in touching(p.index)) and not _piece_on_border(p, labels.shape) and any(
            pieces[b].part == Part.SHAFT and pieces[b].area >= 10 * p.area for b in touching(host))
        if glimpse or p.area < config.min_piece_area * scale * scale:
            fragment_of[p.index] = host
    # A fragment of a fragment follows the piece its chain ends at.
    for i in list(fragment_of):
        j, seen = fragment_of[i], {i}
        while j in fragment_of and j not in seen:
            seen.add(j)
            j = fragment_of[j]
        fragment_of[i] = j
    big = [p for p in pieces if p.index not in fragment_of]
    min_piece = 0.0  # from here on every piece that is not a fragment counts

    # Shafts: collinear shaft pieces joined across what lies over them.
    shafts = sorted([p for p in big if p.part == Part.SHAFT], key=lambda p: -p.area)
    uf = _UnionFind(len(pieces))
    shaft_axes: dict[int, _Axis] = {}
    for i, a in enumerate(shafts):
        for b in shafts[i + 1:]:
            if uf.find(a.index) != uf.find(b.index) and _on_one_line(a, b, fg, w, config, shaft_axes):
                uf.union(b.index, a.index)
    groups: dict[int, list[_Piece]] = {}
    for p in shafts:
        groups.setdefault(uf.find(p.index), []).append(p)
    # Two shafts that run together in a V (one partly behind the other) form one piece: cut it along the lines by
    # which they enter the image.
    cut_of_strip: dict[int, int] = {}  # strip piece -> the shaft group it was cut from
    for root in list(groups) if config.cut_v_shafts else []:
        cut_up = _cut_shafts_entering_apart(groups[root], labels.shape, config)
        if cut_up is None:
            continue
        for p in groups.pop(root):
            _retire(p)
            big.remove(p)
        for rows, cols, near_rows, near_cols in cut_up:
            # Where the strips cross, the piece map names the nearer line's.
            strip = _add_cut_piece(pieces, piece_map, Part.SHAFT, rows, cols, mapped=(near_rows, near_cols))
            big.append(strip)
            groups[strip.index] = [strip]
            cut_of_strip[strip.index] = root
    if cut_of_strip:
        contacts = _contacts(piece_map, pieces_box)
        neighbour_index = _neighbours(contacts)
        for i, host in list(fragment_of.items()):
            if pieces[host].owner != _CUT_UP:
                continue
            if pieces[i].part == Part.GRIPPER:
                # The far instrument's jaws showing past the near one's shaft: placed by where the shafts end.
                del fragment_of[i]
                big.append(pieces[i])
                continue
            strips = {b: n for b, n in touching(i).items() if b in cut_of_strip}
            if strips:  # its shaft was cut: it follows the strip it touches most
                fragment_of[i] = max(strips, key=strips.get)
    group_ids = list(groups)
    for g, root in enumerate(group_ids):
        for p in groups[root]:
            p.owner = g
    notes: dict[int, list[str]] = {g: [] for g in range(len(group_ids))}
    cut_of_group = {g: cut_of_strip[root] for g, root in enumerate(group_ids) if root in cut_of_strip}
    for g in cut_of_group:
        notes[g].append("shaft ran into another instrument's shaft from where they enter; cut along its line")
    shared: set[int] = set()

    # Wrists: to the shaft whose free end they meet (not a shaft they lie across). A wrist piece that meets the
    # free ends of two shafts about equally is two wrists run together: its pixels go to the nearer shaft.
    ends = {g: _shaft_ends(groups[root], labels.shape) for g, root in enumerate(group_ids)}
    free_end = {g: ends[g].axis.centre + ends[g].axis.direction * (
        ends[g].axis.t_max if "max" in ends[g].free else ends[g].axis.t_min) for g in cut_of_group}
    wrists = [p for p in big if p.part == Part.WRIST]
    wrists_of: dict[int, list[_Piece]] = {}
    unowned_wrists = []
    split_any = False
    at_end_of: dict[int, int] = {}  # wrist piece -> its contact pixels at its shaft's free end
    shaft_pieces_of_one: list[tuple[int, int]] = []  # (shaft group, the group it is part of)
    for wp in wrists:
        scores, at_end_px = _free_end_scores(wp, pieces, contacts, touching(wp.index), ends, w, config)
        if not scores:
            unowned_wrists.append(wp)
            continue
        ranked = sorted(scores.items(), key=lambda kv: -kv[1])
        contested = len(ranked) > 1 and ranked[1][1] >= config.shared_contact_share * ranked[0][1] \
            and ranked[1][1] >= 0.1 * w
        if contested:
            # A shaft that enters from the border beats one that does not: the latter is a piece of a shaft seen
            # past something lying over it, and the end by which it meets this wrist is where it goes under.
            entering = [g for g, _ in ranked[:2] if ends[g].enters]
            sizes = {g: sum(p.area for p in groups[group_ids[g]]) for g, _ in ranked[:2]}
            if len(entering) == 1:
                ranked = [(entering[0], 1.0)]
                contested = False
            elif min(sizes.values()) < 0.3 * max(sizes.values()):
                # A shaft piece a fraction of the other's size beside the wrist is the clevis seen past the
                # wrist, not a second instrument.
                ranked = [(max(sizes, key=sizes.get), 1.0)]
                contested = False
            elif _piece_on_border(wp, labels.shape) or sum(
                    1 for b in touching(wp.index) if pieces[b].part == Part.GRIPPER and b not in fragment_of) <= 1:
                # A wrist that two shaft pieces meet, with one gripper or reaching the border itself: one
                # instrument whose wrist, nearer the camera, cuts its own shaft in two where it enters (two wrists
                # run together sit at their shafts' free ends, inside the picture, and carry two grippers).
                shaft_pieces_of_one.append((ranked[1][0], ranked[0][0]))
                ranked = ranked[:1]
                contested = False
        if contested:
            for rows, cols, g in _split_by_nearest_shaft(wp, [g for g, _ in ranked], pieces, labels.shape):
                part_piece = _add_cut_piece(pieces, piece_map, wp.part, rows, cols, g)
                big.append(part_piece)
                wrists_of.setdefault(g, []).append(part_piece)
                notes[g].append("wrist run together with another instrument's, split by the nearer shaft")
            big.remove(wp)
            _retire(wp)
            split_any = True
            continue
        best = ranked[0][0]
        wp.owner = best
        wrists_of.setdefault(best, []).append(wp)
        at_end_of[wp.index] = at_end_px.get(best, 0)
    for part_of, whole in shaft_pieces_of_one:
        if part_of in wrists_of or part_of == whole:
            continue  # that shaft has a wrist of its own: two instruments after all
        for p in groups[group_ids[part_of]]:
            p.owner = whole
        notes[whole].append("shaft seen in two pieces beside its wrist")
    if split_any:
        contacts = _contacts(piece_map, pieces_box)
        neighbour_index = _neighbours(contacts)
    n_shaft_groups = len(group_ids)
    resplit = False
    cut: set[int] = set()
    for g, ws in list(wrists_of.items()):
        # Two wrist pieces on one shaft are one wrist broken by something lying over it when instrument fills the
        # gap between them; with background between them they are two instruments whose shafts run together
        # (crossing shafts share the shaft label, so they form one piece): try to cut it into straight strips.
        families = _wrist_families(ws, pieces, touching) if len(ws) >= 2 else []
        if len(families) < 2:
            # One instrument's wrist, broken by its own gripper or clevis lying over it: nothing to cut.
            continue
        shaft_pieces = [p for p in pieces if p.part == Part.SHAFT and p.owner == g]
        riders = _riding_wrists(ws, families, fg, w)
        strips = _split_shaft_by_wrists(shaft_pieces, [p for p in ws if p.index not in riders], contacts,
                                        labels.shape, config)
        if strips is None:
            apart = any(_background_between(a, b, fg) > 0.5 for i, a in enumerate(ws) for b in ws[i + 1:])
            if apart:
                shared.add(g)
                notes[g].append(f"{len(ws)} wrists meet one shaft that cannot be cut into straight shafts")
            continue
        if len(strips) == 1:
            continue  # every wrist piece continues the same shaft: one wrist broken by something over it
        for p in shaft_pieces:
            _retire(p)
        for k, (strip_wrists, rows, cols) in enumerate(strips):
            owner = g if k == 0 else n_shaft_groups
            if k:
                n_shaft_groups += 1
                notes[owner] = []
            notes[owner].append("shaft runs into another instrument's shaft; cut along its line")
            _add_cut_piece(pieces, piece_map, Part.SHAFT, rows, cols, owner)
            for wp in strip_wrists:
                wp.owner = owner
        for rider, host in riders.items():
            pieces[rider].owner = host.owner
        resplit = True
        cut.add(g)
    # A wrist that only lies against a shaft's side while another wrist meets that shaft's free end belongs to
    # an instrument whose own shaft is hidden (a far instrument seen past a near one): it starts a group of its
    # own. Not on shafts just cut into strips: their wrists were scored against the uncut shaft's axis.
    for g, ws in wrists_of.items():
        if g in cut or len(ws) < 2 or not any(at_end_of.get(p.index, 1) > 0 for p in ws):
            continue
        beside = [p for p in ws if at_end_of.get(p.index, 1) == 0]
        for p in beside:
            ws.remove(p)
            p.owner = -1
            unowned_wrists.append(p)
        if beside and len(ws) == 1 and g in shared:
            shared.discard(g)
            notes[g] = [n for n in notes[g] if "cannot be cut into straight shafts" not in n]
    if resplit:
        big = [p for p in pieces if p.index not in fragment_of and p.owner != _CUT_UP]
        contacts = _contacts(piece_map, pieces_box)
        neighbour_index = _neighbours(contacts)

    # Wrists with no shaft, and grippers with neither, start groups of their own (joined by adjacency below).
    n_groups = n_shaft_groups
    for wp in unowned_wrists:
        wp.owner = n_groups
        notes[n_groups] = ["no shaft in view"]
        n_groups += 1

    # Grippers: to the wrist they touch most; else to a gripper already placed; else the nearest instrument.
    grippers = [p for p in big if p.part == Part.GRIPPER]
    pending = list(grippers)
    for _ in range(len(grippers) + 1):
        progressed = False
        for gp in list(pending):
            scores = {}
            wrist_scores = {}
            for b, n in touching(gp.index).items():
                other = pieces[b]
                if other.owner < 0 or other.area < min_piece:
                    continue
                if other.part == Part.WRIST:
                    wrist_scores[other.owner] = wrist_scores.get(other.owner, 0) + n
                scores[other.owner] = scores.get(other.owner, 0) + n
            # A wrist piece with no shaft of its own that this gripper also touches is the rest of a wrist the
            # gripper cuts in two: it joins the instrument whose shaft it belongs with.
            with_shaft = {g: n for g, n in wrist_scores.items() if g < n_shaft_groups}
            if with_shaft:
                target = max(with_shaft, key=with_shaft.get)
                for g in [g for g in wrist_scores if g >= n_shaft_groups]:
                    for q in pieces:
                        if q.owner == g:
                            q.owner = target
                    wrist_scores[target] += wrist_scores.pop(g)
                    scores.pop(g, None)
            use = wrist_scores or scores
            if not use:
                continue
            best = max(use, key=use.get)
            cuts = {cut_of_group[g] for g in scores if g in cut_of_group}
            if not wrist_scores and cuts:
                # A gripper on shafts cut apart, with no wrist in view: the instrument whose shaft ends nearest it
                # (the far instrument's jaws can show past the near one's shaft, touching only that one's side).
                best = min((g for g, c in cut_of_group.items() if c in cuts),
                           key=lambda g: float(np.min(np.linalg.norm(gp.points - free_end[g], axis=1))))
            # Two shaftless wrist groups on one gripper are one instrument (they are merged below by touch).
            contest = sorted((n for g, n in wrist_scores.items() if g < n_shaft_groups), reverse=True)
            if len(contest) > 1 and contest[1] >= config.shared_contact_share * contest[0]:
                for g in [g for g in wrist_scores if g < n_shaft_groups]:
                    shared.add(g)
                    notes.setdefault(g, []).append("a gripper piece meets two instruments' wrists")
            gp.owner = best
            pending.remove(gp)
            progressed = True
        if not progressed:
            break
    # Grippers that touch nothing placed: the nearest instrument within reach, else a group of their own.
    placed = [p for p in big if p.owner >= 0]
    for gp in pending:
        best, best_d = -1, np.inf
        for other in placed:
            if other.part == Part.SHAFT:
                continue
            d = _piece_distance(gp, other)
            if d < best_d:
                best, best_d = other.owner, d
        # Within reach of the gripper's own size: a far instrument's gripper is not pulled into a near one.
        reach = min(config.orphan_reach * w, 3.0 * thickness.get(gp.index, w))
        if best >= 0 and best_d <= reach:
            gp.owner = best
        else:
            gp.owner = n_groups
            notes[n_groups] = ["no shaft in view"]
            n_groups += 1
        placed.append(gp)
    # Shaftless groups that touch each other are one instrument (a wrist and its gripper).
    merge = _UnionFind(n_groups)
    for (a, b), _px in contacts.items():
        pa, pb = pieces[a], pieces[b]
        if pa.owner >= n_shaft_groups and pb.owner >= n_shaft_groups:
            merge.union(pa.owner, pb.owner)
    for p in big:
        if p.owner >= n_shaft_groups:
            p.owner = merge.find(p.owner)
    # Fragments follow their big piece; pieces still without an owner are specks.
    for i, j in fragment_of.items():
        pieces[i].owner = pieces[j].owner

    owners = sorted({p.owner for p in pieces if p.owner >= 0})
    instances: list[Instance] = []
    dropped = 0
    for g in owners:
        members = [p for p in pieces if p.owner == g]
        mask = np.zeros(labels.shape, bool)
        for p in members:
            mask[p.rows, p.cols] = True
        parts = {p.part for p in members}
        has_shaft = Part.SHAFT in parts
        # A wrist with its gripper against another instrument is measured against its own wrist's width, not the
        # frame's widest instrument: a far instrument seen past a near one is small only against the near one.
        # (Alone in the tissue, such a blob is a flaw's speck and keeps the frame's scale.)
        own = [thickness.get(p.index, w) for p in members if p.part == Part.WRIST]
        against = own and Part.GRIPPER in parts and not has_shaft and any(
            pieces[b].owner not in (g, -1, _CUT_UP) for p in members for b in touching(p.index))
        scale = min(w, max(own)) if against else w
        small = mask.sum() < config.min_instance_area * scale * scale
        speck = (not _touches_border(mask) and (
            (not has_shaft and small)
            # A shaft enters from the border; a lone shaft-labelled blob inside the image is a speck.
            or (parts == {int(Part.SHAFT)} and mask.sum() < config.lone_shaft_area * w * w))
            # At the border too, a small blob with no gripper is nothing to answer for.
        ) or (small and Part.GRIPPER not in parts)
        if speck or mask.sum() < config.min_instance_px:
            dropped += int(mask.sum())
            continue
        inst_labels = np.where(mask, labels, 0).astype(np.uint8)
        entry = _entry_point(inst_labels, mask)
        note = "; ".join(notes.get(g, []))
        case = INSEPARABLE if g in shared else _case_of_parts(parts)
        instances.append(Instance(0, mask, inst_labels, entry, case, note))
    dropped += sum(p.area for p in pieces if p.owner < 0) + noise_px

    size = (w_img, h)
    instances.sort(key=lambda inst: _order_key(inst, size))
    for k, inst in enumerate(instances, start=1):
        inst.instance_id = k
    return InstanceSplit(instances, _frame_case(instances, labels), dropped)


def split_by_instance_map(labels: np.ndarray, instance_map: np.ndarray) -> InstanceSplit:
    """The instruments of a frame as an instance map ``(H, W)`` gives them (ids > 0, 0 for none; see
    :func:`tooltipnet.io.masks.read_instance_map`), instead of the splitter's guess.

    Where instruments overlap, part labels alone can leave them inseparable or run them together; whoever
    prompted SAM 2 once per instrument already knows which pixels are whose. Each id becomes one instance with
    that id (so an id that a video tracker keeps stays the instrument's through the sequence), holding the
    labelled pixels of that id; its case is read from the parts it holds (``ok``, ``no_wrist``, ``no_gripper``,
    ``shaft_only``). Labelled pixels of no id are dropped and counted; ids with no labelled pixel give no
    instance. ``InputError`` where the shapes differ or an id is negative."""
    labels = _checked_labels(labels)
    ids = np.asarray(instance_map)
    if ids.shape != labels.shape:
        raise InputError(f"the instance map is {ids.shape[:2]} but the mask is {labels.shape}: they must match")
    if ids.dtype.kind not in "iub":
        raise InputError(f"instance ids must be integers, got {ids.dtype}")
    if ids.size and int(ids.min()) < 0:
        raise InputError(f"instance ids must be >= 0 (0: no instrument), got {int(ids.min())}")
    fg = labels > 0
    instances = []
    for instance_id in np.unique(ids[fg]):
        if instance_id == 0:
            continue
        mask = fg & (ids == instance_id)
        inst_labels = np.where(mask, labels, 0).astype(np.uint8)
        parts = set(np.unique(inst_labels).tolist()) - {0}
        instances.append(Instance(int(instance_id), mask, inst_labels, _entry_point(inst_labels, mask),
                                  _case_of_parts(parts), "from the instance map"))
    dropped = int((fg & (ids == 0)).sum())
    return InstanceSplit(instances, _frame_case(instances, labels), dropped)


def _piece_distance(a: _Piece, b: _Piece) -> float:
    from scipy.spatial import cKDTree

    pa, pb = a.points, b.points
    if len(pa) > 400:
        pa = pa[:: len(pa) // 400 + 1]
    if len(pb) > 400:
        pb = pb[:: len(pb) // 400 + 1]
    # A k-d tree gives the same nearest pair as all 400 x 400 differences, in a tenth of the time.
    return float(cKDTree(pb).query(pa, k=1)[0].min())


def _background_between(a: _Piece, b: _Piece, fg: np.ndarray) -> float:
    """Share of background on the straight line between the centres of two pieces, off both pieces."""
    start, end = a.points.mean(axis=0), b.points.mean(axis=0)
    n = max(3, int(np.ceil(np.linalg.norm(end - start))) + 1)
    line = start + (end - start) * np.linspace(0, 1, n)[:, None]
    rows = np.clip(np.round(line[:, 1]).astype(int), 0, fg.shape[0] - 1)
    cols = np.clip(np.round(line[:, 0]).astype(int), 0, fg.shape[1] - 1)
    own = np.zeros(fg.shape, bool)
    own[a.rows, a.cols] = True
    own[b.rows, b.cols] = True
    off = ~own[rows, cols]
    if not off.any():
        return 0.0
    return float(np.mean(~fg[rows, cols][off]))


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _entry_point(inst_labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Where the shaft (else any part) meets the border: the median of those border pixels, NaN if none."""
    rows, cols = _border_pixels(mask.shape)
    for region in (inst_labels[rows, cols] == Part.SHAFT, mask[rows, cols]):
        if region.any():
            return np.array([np.median(cols[region]), np.median(rows[region])], np.float64)
    return np.full(2, np.nan)


@functools.lru_cache(maxsize=8)
def _border_pixels(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The (rows, cols) of an image's border pixels, each once: reading a mask there instead of over a whole
    frame's copy made the splitter's entry points a tenth of its cost cheaper."""
    border = np.zeros(shape, bool)
    border[0], border[-1], border[:, 0], border[:, -1] = True, True, True, True
    rows, cols = np.nonzero(border)
    rows.flags.writeable = cols.flags.writeable = False
    return rows, cols


def _order_key(inst: Instance, size: tuple[int, int]) -> tuple[float, float]:
    if np.isfinite(inst.entry).all():
        return (0.0, _border_perimeter(inst.entry, size))
    rows, cols = np.nonzero(inst.mask)
    centre = np.array([cols.mean(), rows.mean()])
    return (1.0, _border_perimeter(centre, size))


def _frame_case(instances: list[Instance], labels: np.ndarray) -> str:
    if not instances:
        return FRAME_EMPTY
    if any(inst.case == INSEPARABLE for inst in instances):
        return FRAME_INSEPARABLE
    if len(instances) == 1:
        return FRAME_SINGLE
    count, _ = cv2.connectedComponents(np.any([inst.mask for inst in instances], axis=0).astype(np.uint8),
                                       connectivity=8)
    return FRAME_SEPARATE if count - 1 >= len(instances) else FRAME_OVERLAPPING


# ---------------------------------------------------------------------------------------------------------------
# Tips per instrument


def _near_border(points: np.ndarray, size: tuple[int, int], margin: float) -> np.ndarray:
    w, h = size
    x, y = points[..., 0], points[..., 1]
    return (x < margin - 0.5) | (y < margin - 0.5) | (x > w - 0.5 - margin) | (y > h - 0.5 - margin)


def detect_instance(instance: Instance, detector: Detector, border_margin_px: float = 1.5) -> InstanceResult:
    """Run ``detector`` on the mask holding only ``instance`` and check its answer.

    No tip is asked for where the splitter met ``no_gripper``, ``shaft_only`` or ``instruments_inseparable``.
    An answer is turned into ``tips_outside`` where a tip lies off the image, or on its border while the gripper
    runs off the image there (the real tip is then beyond the frame). A detector that raises gives
    ``detector_failed`` with its message in ``note``; nothing here raises."""
    size = (instance.mask.shape[1], instance.mask.shape[0])
    if instance.case in (NO_GRIPPER, SHAFT_ONLY, INSEPARABLE):
        return InstanceResult(instance, TipPrediction.no_answer(instance.case, instance.instance_id), instance.note)
    try:
        prediction = detector(instance.labels)
    except Exception as exc:  # noqa: BLE001 - a per-instrument failure must not lose the other instruments
        message = " ".join(str(exc).split()) or type(exc).__name__
        return InstanceResult(instance, TipPrediction.no_answer(DETECTOR_FAILED, instance.instance_id), message)
    if not isinstance(prediction, TipPrediction):
        return InstanceResult(instance, TipPrediction.no_answer(DETECTOR_FAILED, instance.instance_id),
                              f"detector returned {type(prediction).__name__}, not a TipPrediction")
    prediction = TipPrediction(prediction.tips.copy(), prediction.confidence.copy(), prediction.status,
                               instance.instance_id)
    if prediction.answered:
        gripper = instance.labels == Part.GRIPPER
        cut_by_border = _touches_border(gripper)
        outside = ~inside_image(prediction.tips, size)
        on_edge = _near_border(prediction.tips, size, border_margin_px) & cut_by_border
        if outside.any() or on_edge.any():
            note = "a tip lies off the image" if outside.any() else "the gripper runs off the image at a tip"
            return InstanceResult(instance, TipPrediction.no_answer(TIPS_OUTSIDE, instance.instance_id), note)
    return InstanceResult(instance, prediction, instance.note)


#: The longest side, in pixels, at which :func:`looks_like_several_instruments` looks at a mask.
CHECK_SIDE_PX = 640


def looks_like_several_instruments(labels: np.ndarray) -> bool:
    """Whether a frame ``(H, W)`` seems to hold two or more instruments with a gripper each: a cheap check for the
    one-instrument commands, which would otherwise answer for one of them, or for neither, without a word.

    Only frames whose gripper label falls into two sizeable pieces (the second at least a fifth of the first and 50
    px) pay for the splitter (about 10 ms; the rest about 0.3 ms), which must then find two instruments that each
    hold a gripper. The check is there to warn, so it trades recall for speed: on 300 masks each
    (``docs/benchmarks.md``, "Several instruments given to a one-instrument command") it flags none of the
    simulated single instruments and 4 of the flawed ones, and about 70 % of the two-instrument frames whose
    grippers the splitter finds (168 of 246 clean, 164 of 239 flawed); a looser piece test would flag 95 % for
    four times the cost on flawed single masks. A mask larger than :data:`CHECK_SIDE_PX` on its longest side is
    looked at every k-th pixel, so a 1920x1536 pair costs 26 ms instead of 174."""
    labels = _checked_labels(labels)
    # The check only warns, so a high-definition mask is looked at no finer than the simulator's 640x512: the
    # splitter's cost grows with the pixels (130 ms on a 1920x1080 pair against 20 ms, session 21).
    step = -(-max(labels.shape) // CHECK_SIDE_PX)
    if step > 1:
        labels = labels[step // 2::step, step // 2::step]
    # connectedComponents and a bincount: a tenth of the time connectedComponentsWithStats takes here (0.3 ms).
    count, pieces = cv2.connectedComponents((labels == Part.GRIPPER).astype(np.uint8), connectivity=8)
    if count < 3:  # background and at most one piece
        return False
    areas = np.sort(np.bincount(pieces.ravel(), minlength=count)[1:])[::-1]
    if areas[1] < max(50, 0.2 * areas[0]):
        return False
    split = split_instruments(labels)
    return sum(Part.GRIPPER in inst.parts for inst in split.instances) >= 2


def detect_instances(labels: np.ndarray, detector: Detector, config: SplitConfig | None = None,
                     instance_map: np.ndarray | None = None) -> tuple[InstanceSplit, list[InstanceResult]]:
    """Split ``labels`` ``(H, W)`` into instruments and detect each one's tips: the split and one result per
    instrument, in id order. An empty frame gives no result. With an ``instance_map`` (H, W) the instruments are
    the map's (:func:`split_by_instance_map`) and ``config`` is not used."""
    split = split_instruments(labels, config) if instance_map is None else split_by_instance_map(labels, instance_map)
    return split, [detect_instance(inst, detector) for inst in split.instances]


def match_instances(results: list[InstanceResult], true_tips: np.ndarray) -> list[tuple[int, int]]:
    """Pair predicted instruments with true ones for evaluation: ``true_tips`` (K, 2, 2); returns
    ``(result index, true index)`` pairs, greedily by the smallest RMSE (best tip pairing), unanswered results
    matched by the distance of their mask to the true tips."""
    from tooltipnet.eval.metrics import frame_rmse

    true_tips = np.asarray(true_tips, np.float64).reshape(-1, 2, 2)
    costs = np.full((len(results), len(true_tips)), np.inf)
    for i, res in enumerate(results):
        for j, t in enumerate(true_tips):
            if res.prediction.answered:
                costs[i, j] = float(frame_rmse(res.prediction.tips[None], t[None])[0])
            else:
                rows, cols = np.nonzero(res.instance.mask)
                if rows.size and np.isfinite(t).all():
                    pts = np.stack([cols, rows], axis=1)[:: max(1, rows.size // 2000)]
                    costs[i, j] = 1e6 + float(np.min(np.linalg.norm(pts[:, None] - t[None], axis=-1)))
    pairs: list[tuple[int, int]] = []
    used_i: set[int] = set()
    used_j: set[int] = set()
    order = np.dstack(np.unravel_index(np.argsort(costs, axis=None), costs.shape))[0] if costs.size else []
    for i, j in order:
        if i in used_i or j in used_j or not np.isfinite(costs[i, j]):
            continue
        pairs.append((int(i), int(j)))
        used_i.add(int(i))
        used_j.add(int(j))
    return pairs
