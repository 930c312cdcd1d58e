"""A model of the flaws of real part-level masks (SAM 2 or a segmentation network), applied to clean simulated masks.

Real masks are smooth-edged but wrong by a few pixels: the silhouette wanders in and out, a blob of reflection is
taken for instrument or a hole is left in it, the thin jaw tips are cut off or bleed into the tissue beside them,
the wrist/gripper border sits in the wrong place, a part is missed, and masks computed at a lower resolution come
back blocky. Each flaw here has one *amount*, a length **relative to the instrument's width in the image**
(:func:`instrument_width_px`, the shaft diameter for a visible shaft), so the same configuration makes the same
flaws on a near and a far instrument. Amounts and the chance of each flaw are drawn per mask from a seeded
``numpy.random.Generator``; the same seed gives the same flawed mask.

Public API:

* :func:`make_realistic` ``(labels, rng, strength) -> labels`` — the one call used by ``simulate --realistic`` and
  by the training augmentation;
* :class:`FlawConfig` — every chance and range;
* :func:`draw_flaws` / :func:`apply_flaws` — the same in two steps, so a caller can log which flaws were drawn;
* :func:`apply_flaw` ``(labels, name, amount, rng)`` — one named flaw with a given amount (for tests);
* :func:`flaw_contact_sheet` — clean vs flawed masks side by side, as an RGB image.

Label maps are ``(H, W)`` uint8 in :class:`tooltipnet.labels.Part`. The ground truth of a flawed mask stays the
clean tips: the flaws change what the detector sees, not where the instrument is.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.labels import Part

#: The flaws, in the order :func:`apply_flaws` applies them: label errors first, then holes and specks, then the
#: silhouette wander (which also roughens the holes and specks, so none is a perfect ellipse), and the
#: low-resolution round trip last, since it happens to the whole finished mask.
FLAW_NAMES: tuple[str, ...] = (
    "part_swap",
    "missing_part",
    "tip_clip",
    "tip_bleed",
    "holes",
    "specks",
    "edge_wander",
    "blocky",
)


@dataclass(frozen=True)
class FlawConfig:
    """Chances and ranges of every flaw. ``*_chance`` is the probability that a mask gets the flaw; ``(lo, hi)``
    ranges are drawn uniformly. Unless said otherwise amounts are in units of the instrument width ``w``
    (:func:`instrument_width_px`): ``edge_wander = (0.02, 0.07)`` moves the silhouette by up to 2-7 % of ``w``
    (1-3 px on a 40 px wide shaft)."""

    # Silhouette wander: the boundary moves in and out by at most ``amplitude * w``; the wander changes direction
    # over a length of ``correlation * w`` along the edge (long compared with the amplitude, so edges stay smooth).
    edge_wander_chance: float = 0.9
    edge_wander: tuple[float, float] = (0.02, 0.07)
    edge_wander_correlation: tuple[float, float] = (0.6, 1.5)
    # Holes inside the instrument (radius in w) and specks of instrument label in the tissue nearby (radius in w,
    # placed within ``specks_reach * w`` of the instrument).
    holes_chance: float = 0.12
    holes: tuple[float, float] = (0.04, 0.12)
    holes_count: tuple[int, int] = (1, 2)
    specks_chance: float = 0.3
    specks: tuple[float, float] = (0.05, 0.2)
    specks_count: tuple[int, int] = (1, 3)
    specks_reach: float = 1.5
    # Jaw tips cut short / grown into the background by a length in w (a jaw is about 1.2 w long).
    tip_clip_chance: float = 0.3
    tip_clip: tuple[float, float] = (0.05, 0.3)
    tip_bleed_chance: float = 0.2
    tip_bleed: tuple[float, float] = (0.05, 0.3)
    tip_bleed_width: tuple[float, float] = (0.12, 0.3)
    # How far (in w) one label of a border pair eats into the other, e.g. wrist pixels labelled gripper.
    part_swap_chance: float = 0.5
    part_swap: tuple[float, float] = (0.05, 0.3)
    part_swap_pairs: tuple[tuple[int, int], ...] = ((int(Part.WRIST), int(Part.GRIPPER)),
                                                    (int(Part.SHAFT), int(Part.WRIST)))
    part_swap_pair_weights: tuple[float, ...] = (0.75, 0.25)
    # Low-resolution mask upsampled by nearest neighbour; the amount is the downsampling factor itself (pixels).
    blocky_chance: float = 0.2
    blocky: tuple[float, float] = (2.0, 4.0)
    # A part missed (its pixels become background or the neighbouring label); the amount is the share lost.
    missing_part_chance: float = 0.04
    missing_part: tuple[float, float] = (0.5, 1.0)
    missing_part_choices: tuple[int, ...] = (int(Part.WRIST), int(Part.GRIPPER))
    missing_part_weights: tuple[float, ...] = (0.6, 0.4)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Flaw:
    """One drawn flaw: its name and amount (units as in :class:`FlawConfig`)."""

    name: str
    amount: float


@dataclass
class FlawPlan:
    """The flaws drawn for one mask, in the order they are applied."""

    flaws: list[Flaw] = field(default_factory=list)

    def names(self) -> list[str]:
        return [f.name for f in self.flaws]


# ---------------------------------------------------------------------------------------------------------------
# Measures of the instrument


def instrument_width_px(labels: np.ndarray) -> float:
    """The instrument's width in pixels: twice the largest distance from an instrument pixel to the background.

    The shaft is the widest part of the LND (8.36 mm against a 6 mm wrist), so where a shaft shows this is its
    diameter; with no shaft in view it falls back to the widest part that is there. The image border counts as
    background, since otherwise a shaft leaving the image across a corner would measure wider than it is (a
    shaft stub shorter than half its width is then measured short). At least 1 px; 0 for an empty mask.
    """
    fg = (np.asarray(labels) > 0).view(np.uint8)
    if not fg.any():
        return 0.0
    # Within the instrument's bounding box and a ring of background round it: every pixel outside the box is
    # background, so the nearest one is never farther than the ring, and the answer is the whole image's for a
    # fifth of its time (the splitter measures every mask it is given).
    x, y, w, h = cv2.boundingRect(fg)
    padded = np.pad(fg[y:y + h, x:x + w], 1)
    inside = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # Distances run between pixel centres; the edge lies half a pixel beyond the last centre on either side.
    return max(1.0, 2.0 * float(inside.max()) - 1.0)


def _smooth_noise(shape: tuple[int, int], correlation_px: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field ``(H, W)`` scaled to ``[-1, 1]``, varying over about ``correlation_px`` pixels."""
    h, w = shape
    step = max(2.0, float(correlation_px))
    coarse = rng.standard_normal((int(np.ceil(h / step)) + 3, int(np.ceil(w / step)) + 3)).astype(np.float32)
    # Smooth on the coarse grid (cheap), then cubic upsampling gives a field with no corners at grid cells.
    coarse = cv2.GaussianBlur(coarse, (0, 0), sigmaX=0.6, borderType=cv2.BORDER_REFLECT)
    fine = cv2.resize(coarse, (int(round(coarse.shape[1] * step)), int(round(coarse.shape[0] * step))),
                      interpolation=cv2.INTER_CUBIC)
    off_y, off_x = int(step), int(step)
    field_ = fine[off_y:off_y + h, off_x:off_x + w]
    peak = float(np.abs(field_).max())
    return field_ / peak if peak > 0 else field_


def _distance_to(target: np.ndarray) -> np.ndarray:
    """Distance (H, W) float32 from every pixel centre to the nearest pixel of ``target`` (exact Euclidean; OpenCV
    is several times faster than SciPy here). Pixels beyond the image edge are not part of ``target``."""
    if not target.any():
        return np.full(target.shape, np.float32(1e9))
    return cv2.distanceTransform((~target).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _nearest_pixel(target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pixel, the distance to and the (row, col) of a nearest pixel of ``target`` (non-empty), three
    (H, W) arrays. OpenCV's 5x5 mask: the pixel found is within a few per cent of the nearest, enough to copy a
    label from."""
    src = (~target).astype(np.uint8)
    distance, index = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    rows, cols = np.nonzero(src == 0)  # OpenCV numbers the target pixels 1..N in raster order
    return distance, rows[index - 1], cols[index - 1]


def _signed_distance(fg: np.ndarray) -> np.ndarray:
    """Signed distance ``(H, W)`` to the boundary of ``fg``, positive inside, in pixels; the boundary lies half a
    pixel outside the outermost pixel centres. Pixels beyond the image edge are not background."""
    fg = fg.astype(bool)
    inside = _distance_to(~fg)
    outside = _distance_to(fg)
    return np.where(fg, inside - 0.5, 0.5 - outside)


def _nearest_label_fill(labels: np.ndarray, new_fg: np.ndarray) -> np.ndarray:
    """Labels on ``new_fg``: the old label where there was one, else the label of the nearest old instrument pixel."""
    fg = labels > 0
    if not fg.any():
        return np.zeros_like(labels)
    _, iy, ix = _nearest_pixel(fg)
    nearest = labels[iy, ix]
    out = np.where(new_fg, np.where(fg, labels, nearest), 0)
    return out.astype(np.uint8)


def _ellipse(canvas_shape: tuple[int, int], centre: np.ndarray, axes: tuple[float, float], angle_deg: float
             ) -> np.ndarray:
    mask = np.zeros(canvas_shape, np.uint8)
    shift = 4
    c = tuple(int(round(v * (1 << shift))) for v in centre)
    a = tuple(max(1, int(round(v * (1 << shift)))) for v in axes)
    cv2.ellipse(mask, c, a, angle_deg, 0, 360, 1, thickness=-1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _lumpy_blob(shape: tuple[int, int], centre: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """A blob of about ``radius`` (an ellipse of axes ``radius`` and 0.6-1 ``radius`` whose edge wanders by up to a
    quarter of the radius), not a perfect ellipse: the specks a segmenter leaves are irregular."""
    r = int(np.ceil(radius * 1.3)) + 2
    cx, cy = int(round(centre[0])), int(round(centre[1]))
    box = (2 * r + 1, 2 * r + 1)
    local = _ellipse(box, np.array([r + centre[0] - cx, r + centre[1] - cy]),
                     (radius, radius * rng.uniform(0.6, 1.0)), rng.uniform(0, 180))
    lumpy = (_signed_distance(local) + 0.25 * radius * _smooth_noise(box, max(2.0, radius), rng)) > 0
    out = np.zeros(shape, bool)
    y0, x0 = cy - r, cx - r
    ys, xs = np.nonzero(lumpy)
    ys, xs = ys + y0, xs + x0
    keep = (ys >= 0) & (ys < shape[0]) & (xs >= 0) & (xs < shape[1])
    out[ys[keep], xs[keep]] = True
    return out


@dataclass
class JawTips:
    """Where the jaws are, as the flaws see them: the pivot ``(2,)`` (where the gripper meets the wrist), and per
    jaw its tip ``(2,)``, unit direction ``(2,)`` and a boolean pixel map ``(H, W)``."""

    pivot: np.ndarray
    tips: list[np.ndarray]
    directions: list[np.ndarray]
    pixels: list[np.ndarray]


def find_jaws(labels: np.ndarray) -> JawTips | None:
    """Split the gripper into its two jaws about the pivot and find each jaw's far end; ``None`` without a gripper.

    The pivot is the centre of the gripper pixels that touch the wrist (or, with no wrist, the gripper pixel
    nearest the rest of the instrument). Gripper pixels are split by the side of the gripper's mean direction
    they lie on; each jaw's tip is the centre of its pixels farthest from the pivot.
    """
    labels = np.asarray(labels)
    gripper = labels == Part.GRIPPER
    if gripper.sum() < 4:
        return None
    ys, xs = np.nonzero(gripper)
    points = np.stack([xs, ys], axis=1).astype(np.float64)
    wrist = labels == Part.WRIST
    touching = gripper & cv2.dilate(wrist.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if touching.any():
        ty, tx = np.nonzero(touching)
        pivot = np.array([tx.mean(), ty.mean()])
    else:
        rest = (labels > 0) & ~gripper
        if rest.any():
            ry, rx = np.nonzero(rest)
            centre = np.array([rx.mean(), ry.mean()])
        else:
            centre = points.mean(axis=0) - 1.0
        pivot = points[np.argmin(np.sum((points - centre) ** 2, axis=1))]
    rel = points - pivot
    radius = np.hypot(rel[:, 0], rel[:, 1])
    far = radius > 0.5 * radius.max()
    mean_dir = rel[far].mean(axis=0)
    norm = np.linalg.norm(mean_dir)
    mean_dir = mean_dir / norm if norm > 0 else np.array([1.0, 0.0])
    side = rel[:, 0] * mean_dir[1] - rel[:, 1] * mean_dir[0]
    tips, directions, pixels = [], [], []
    for half in (side >= 0, side < 0):
        if half.sum() < 2:
            continue
        reach = radius[half].max()
        # The centre of the jaw's far end, not its farthest corner, so a tongue grows along the jaw.
        end = half & (radius >= reach - max(1.5, 0.05 * reach))
        tip = points[end].mean(axis=0)
        d = tip - pivot
        dn = np.linalg.norm(d)
        directions.append(d / dn if dn > 0 else mean_dir)
        tips.append(tip)
        jaw_map = np.zeros(labels.shape, bool)
        jaw_map[ys[half], xs[half]] = True
        pixels.append(jaw_map)
    if not tips:
        return None
    return JawTips(pivot, tips, directions, pixels)


# ---------------------------------------------------------------------------------------------------------------
# The flaws. Each takes the label map, its width w, the amount and the generator, and returns a new label map.


def _edge_wander(labels, w, amount, rng, config):
    """The silhouette moves in and out by a smooth random amount, at most ``amount * w`` pixels."""
    fg = labels > 0
    if not fg.any() or amount <= 0:
        return labels.copy()
    amplitude = amount * w
    correlation = rng.uniform(*config.edge_wander_correlation) * w
    noise = _smooth_noise(labels.shape, correlation, rng) * amplitude
    new_fg = (_signed_distance(fg) + noise) > 0
    return _nearest_label_fill(labels, new_fg)


def _holes(labels, w, amount, rng, config):
    """Background ellipses of radius ``amount * w`` cut wholly inside the instrument (so each one is a hole)."""
    out = labels.copy()
    radius = max(1.0, amount * w)
    count = int(rng.integers(config.holes_count[0], config.holes_count[1] + 1))
    depth = cv2.distanceTransform((labels > 0).astype(np.uint8), cv2.DIST_L2, 5)
    allowed = depth > 1.3 * radius + 2.0  # a lumpy blob reaches 1.25 radius
    for _ in range(count):
        ys, xs = np.nonzero(allowed)
        if ys.size == 0:
            break
        k = int(rng.integers(ys.size))
        centre = np.array([xs[k], ys[k]], np.float64)
        blob = _lumpy_blob(labels.shape, centre, radius, rng)
        out[blob] = Part.BACKGROUND
        keep_apart = _ellipse(labels.shape, centre, (2.6 * radius + 3, 2.6 * radius + 3), 0.0)
        allowed &= ~keep_apart
    return out


def _specks(labels, w, amount, rng, config):
    """Ellipses of radius ``amount * w`` with the nearest part's label, in the background near the instrument,
    not touching it or each other."""
    fg = labels > 0
    out = labels.copy()
    if not fg.any():
        return out
    radius = max(1.0, amount * w)
    count = int(rng.integers(config.specks_count[0], config.specks_count[1] + 1))
    gap, iy, ix = _nearest_pixel(fg)
    allowed = (gap > 1.3 * radius + 2.0) & (gap < 1.3 * radius + 2.0 + config.specks_reach * w)
    # Keep the whole speck on the image, so its area is what its radius says.
    border = int(np.ceil(1.3 * radius)) + 1
    allowed[:border], allowed[-border:], allowed[:, :border], allowed[:, -border:] = False, False, False, False
    for _ in range(count):
        ys, xs = np.nonzero(allowed)
        if ys.size == 0:
            break
        k = int(rng.integers(ys.size))
        centre = np.array([xs[k], ys[k]], np.float64)
        blob = _lumpy_blob(labels.shape, centre, radius, rng)
        out[blob] = labels[iy[ys[k], xs[k]], ix[ys[k], xs[k]]]
        allowed &= ~_ellipse(labels.shape, centre, (2.6 * radius + 3, 2.6 * radius + 3), 0.0)
    return out


def _pick_jaws(jaws: JawTips, rng: np.random.Generator) -> list[int]:
    """One jaw or both (SAM tends to lose or grow one thin tip more than the other)."""
    n = len(jaws.tips)
    if n == 1:
        return [0]
    choice = int(rng.integers(3))
    return [0, 1] if choice == 2 else [choice]


def _tip_clip(labels, w, amount, rng, config):
    """The far ``amount * w`` of one or both jaws (measured from the pivot) becomes background."""
    jaws = find_jaws(labels)
    if jaws is None or amount <= 0:
        return labels.copy()
    out = labels.copy()
    ys, xs = np.mgrid[0:labels.shape[0], 0:labels.shape[1]]
    radius = np.hypot(xs - jaws.pivot[0], ys - jaws.pivot[1])
    for j in _pick_jaws(jaws, rng):
        reach = float(radius[jaws.pixels[j]].max())
        cut = jaws.pixels[j] & (radius > reach - amount * w)
        out[cut] = Part.BACKGROUND
    return out


def _tip_bleed(labels, w, amount, rng, config):
    """Gripper label grows ``amount * w`` past the tip of one or both jaws, as a smooth tongue into the tissue."""
    jaws = find_jaws(labels)
    if jaws is None or amount <= 0:
        return labels.copy()
    out = labels.copy()
    length = amount * w
    for j in _pick_jaws(jaws, rng):
        direction = jaws.directions[j]
        bend = rng.uniform(-0.2, 0.2)  # the tongue need not follow the jaw exactly
        c, s = np.cos(bend), np.sin(bend)
        direction = np.array([c * direction[0] - s * direction[1], s * direction[0] + c * direction[1]])
        half_width = rng.uniform(*config.tip_bleed_width) * w / 2
        # An ellipse from a little inside the tip to ``length`` past it.
        inside = min(length, half_width)
        centre = jaws.tips[j] + direction * (length - inside) / 2
        semi_major = (length + inside) / 2
        angle = float(np.degrees(np.arctan2(direction[1], direction[0])))
        tongue = _ellipse(labels.shape, centre, (semi_major, half_width), angle)
        out[tongue & (out == Part.BACKGROUND)] = Part.GRIPPER
    return out


def _part_swap(labels, w, amount, rng, config):
    """Near the border of a part pair, one label eats into the other by a smooth depth of up to ``amount * w``."""
    pairs = [p for p in config.part_swap_pairs if (labels == p[0]).any() and (labels == p[1]).any()]
    if not pairs or amount <= 0:
        return labels.copy()
    weights = np.array([config.part_swap_pair_weights[config.part_swap_pairs.index(p)] for p in pairs], float)
    a, b = pairs[int(rng.choice(len(pairs), p=weights / weights.sum()))]
    winner, loser = (a, b) if rng.random() < 0.5 else (b, a)
    depth_field = amount * w * (0.75 + 0.25 * _smooth_noise(labels.shape, 0.5 * w, rng))
    distance_to_winner = _distance_to(labels == winner)
    out = labels.copy()
    out[(labels == loser) & (distance_to_winner <= depth_field)] = winner
    return out


def _blocky(labels, w, amount, rng, config):
    """Round trip through a mask ``amount`` times smaller: each label's share is averaged over the coarse pixel
    (the majority wins), then upsampled by nearest neighbour, so edges come back in blocks of ``amount`` pixels."""
    factor = max(1.0, float(amount))
    if factor <= 1.0:
        return labels.copy()
    h, w_img = labels.shape
    small = (max(1, int(round(w_img / factor))), max(1, int(round(h / factor))))
    shares = np.stack([cv2.resize((labels == p).astype(np.float32), small, interpolation=cv2.INTER_AREA)
                       for p in range(len(Part))], axis=0)
    coarse = np.argmax(shares, axis=0).astype(np.uint8)
    return cv2.resize(coarse, (w_img, h), interpolation=cv2.INTER_NEAREST)


def _missing_part(labels, w, amount, rng, config):
    """A share ``amount`` of one part is lost: it becomes background or the label of the part next to it.
    The lost share is the part's end farthest from the shaft (a segmenter loses the distal end of a part, not a
    scatter of pixels), so a missed gripper loses its jaw tips first."""
    present = [p for p in config.missing_part_choices if (labels == p).any()]
    if not present or amount <= 0:
        return labels.copy()
    weights = np.array([config.missing_part_weights[config.missing_part_choices.index(p)] for p in present], float)
    part = present[int(rng.choice(len(present), p=weights / weights.sum()))]
    ys, xs = np.nonzero(labels == part)
    anchor = labels == Part.SHAFT if part != Part.SHAFT else np.zeros(labels.shape, bool)
    if not anchor.any():
        anchor = (labels > 0) & (labels != part)
    if anchor.any():
        distance = _distance_to(anchor)[ys, xs]
    else:
        theta = rng.uniform(0, 2 * np.pi)
        distance = xs * np.cos(theta) + ys * np.sin(theta)
    share = min(1.0, float(amount))
    lost = distance >= np.quantile(distance, 1.0 - share) if share < 1.0 else np.ones_like(xs, bool)
    out = labels.copy()
    others = (labels > 0) & (labels != part)
    if rng.random() < 0.5 or not others.any():
        out[ys[lost], xs[lost]] = Part.BACKGROUND
    else:
        _, iy, ix = _nearest_pixel(others)
        out[ys[lost], xs[lost]] = labels[iy[ys[lost], xs[lost]], ix[ys[lost], xs[lost]]]
    return out


_FLAWS = {
    "edge_wander": _edge_wander,
    "holes": _holes,
    "specks": _specks,
    "tip_clip": _tip_clip,
    "tip_bleed": _tip_bleed,
    "part_swap": _part_swap,
    "blocky": _blocky,
    "missing_part": _missing_part,
}


def _check_labels(labels: np.ndarray) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"a label map must be 2-D (H, W), got shape {labels.shape}")
    if labels.size and int(labels.max()) >= len(Part):
        raise InputError(f"label map holds value {int(labels.max())}, not a tooltipnet.labels.Part")
    return labels.astype(np.uint8, copy=False)


def apply_flaw(labels: np.ndarray, name: str, amount: float, rng: np.random.Generator,
               config: FlawConfig | None = None) -> np.ndarray:
    """Apply the one flaw ``name`` (see :data:`FLAW_NAMES`) with ``amount`` (units as in :class:`FlawConfig`)
    to ``labels`` ``(H, W)``; returns a new uint8 label map. Flaws that need a part the mask lacks (a gripper for
    the tip flaws) return the mask unchanged."""
    if name not in _FLAWS:
        raise InputError(f"unknown flaw {name!r}; known: {', '.join(FLAW_NAMES)}")
    labels = _check_labels(labels)
    config = config or FlawConfig()
    w = instrument_width_px(labels)
    if w == 0.0:
        return labels.copy()
    return _FLAWS[name](labels, w, float(amount), rng, config).astype(np.uint8)


def draw_flaws(rng: np.random.Generator, strength: float = 1.0, config: FlawConfig | None = None) -> FlawPlan:
    """Draw which flaws a mask gets and how much, from ``rng``. ``strength`` scales every amount (blocky: the
    factor beyond 1) and turns each chance ``p`` into ``1 - (1 - p) ** strength``: 0 gives a clean mask, 1 the
    configured mix, 2 about twice the flaws, each twice as large."""
    config = config or FlawConfig()
    plan = FlawPlan()
    if strength <= 0:
        return plan
    for name in FLAW_NAMES:
        chance = getattr(config, f"{name}_chance")
        chance = 1.0 - (1.0 - chance) ** strength
        lo, hi = getattr(config, name)
        # Draw the amount whether or not the flaw is used, so one flaw's chance does not shift the others' draws.
        amount = float(rng.uniform(lo, hi))
        if rng.random() >= chance:
            continue
        amount = 1.0 + (amount - 1.0) * strength if name == "blocky" else amount * strength
        if name == "missing_part":
            amount = min(1.0, amount)
        plan.flaws.append(Flaw(name, amount))
    return plan


def apply_flaws(labels: np.ndarray, plan: FlawPlan, rng: np.random.Generator,
                config: FlawConfig | None = None) -> np.ndarray:
    """Apply the flaws of ``plan`` in order to ``labels`` ``(H, W)``; the instrument width is measured once on
    the clean mask, so later flaws are not scaled by earlier ones."""
    labels = _check_labels(labels)
    config = config or FlawConfig()
    w = instrument_width_px(labels)
    out = labels.copy()
    if w == 0.0:
        return out
    for flaw in plan.flaws:
        out = _FLAWS[flaw.name](out, w, flaw.amount, rng, config).astype(np.uint8)
    return out


def make_realistic(labels: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
                   config: FlawConfig | None = None) -> np.ndarray:
    """A clean label map ``(H, W)`` (uint8, :class:`~tooltipnet.labels.Part`) -> the same mask with real-mask
    flaws drawn from ``rng`` (see :class:`FlawConfig`); ``strength`` 0 returns a copy. Deterministic for a seed."""
    plan = draw_flaws(rng, strength, config)
    return apply_flaws(labels, plan, rng, config)



def flaw_sequence(labels: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
                  config: FlawConfig | None = None, flicker: bool = False) -> tuple[np.ndarray, FlawPlan]:
    """The frames ``(F, H, W)`` of one video with real-mask flaws -> flawed frames and the plan they share.

    One plan (which flaws, how much) is drawn for the whole video, as a segmenter run on one video makes the same
    kind of mistake throughout (a missing wrist label, clipped tips, blocky upsampling). Every frame also draws
    where its flaws fall from the same seed, so the same random choices come back each frame: the same part goes
    missing, the same jaw is clipped, the wandering edge keeps its pattern. ``flicker=True`` draws those choices
    afresh in every frame instead, a harsher test than any video segmenter gives (a gripper read as wrist in
    every other frame).
    """
    plan = draw_flaws(rng, strength, config)
    seed = int(rng.integers(2**63))
    frames = [apply_flaws(frame, plan, rng if flicker else np.random.default_rng(seed), config) for frame in labels]
    return np.stack(frames), plan


# ---------------------------------------------------------------------------------------------------------------
# Contact sheet


def flaw_contact_sheet(masks: list[np.ndarray], seed: int = 0, strength: float = 1.0, columns: int = 4,
                       tile_width: int = 320, config: FlawConfig | None = None) -> np.ndarray:
    """Clean vs flawed masks side by side: an RGB image ``(H', W', 3)`` of ``columns`` pairs per row, each pair a
    clean mask and its flawed copy, the flawed tile captioned with the flaws drawn (amounts in w; blocky: factor)."""
    from tooltipnet.labels import colourize

    rng = np.random.default_rng(seed)
    tiles = []
    for labels in masks:
        labels = _check_labels(labels)
        plan = draw_flaws(rng, strength, config)
        flawed = apply_flaws(labels, plan, rng, config)
        scale = tile_width / labels.shape[1]
        size = (tile_width, max(1, int(round(labels.shape[0] * scale))))
        clean_rgb = cv2.resize(colourize(labels), size, interpolation=cv2.INTER_NEAREST)
        flawed_rgb = cv2.resize(colourize(flawed), size, interpolation=cv2.INTER_NEAREST)
        caption = ", ".join(f"{f.name} {f.amount:.2g}" for f in plan.flaws) or "no flaw"
        cv2.putText(clean_rgb, "clean", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        _put_wrapped(flawed_rgb, caption)
        pair = np.concatenate([clean_rgb, np.full((size[1], 2, 3), 128, np.uint8), flawed_rgb], axis=1)
        tiles.append(np.pad(pair, ((3, 3), (3, 3), (0, 0)), constant_values=60))
    if not tiles:
        raise ValueError("flaw_contact_sheet needs at least one mask")
    blank = np.zeros_like(tiles[0])
    rows = []
    for start in range(0, len(tiles), columns):
        row = tiles[start:start + columns]
        row += [blank] * (columns - len(row))
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)


def _put_wrapped(image: np.ndarray, text: str, width_chars: int = 44) -> None:
    words, lines, line = text.split(", "), [], ""
    for word in words:
        candidate = f"{line}, {word}" if line else word
        if len(candidate) > width_chars and line:
            lines.append(line)
            line = word
        else:
            line = candidate
    lines.append(line)
    for i, text_line in enumerate(lines):
        cv2.putText(image, text_line, (4, 14 + 13 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1,
                    cv2.LINE_AA)
