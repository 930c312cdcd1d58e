"""Stereo triangulation of tips: left and right pixels -> millimetres in the left camera frame.

Pixels are in the project convention (origin at the centre of the top-left pixel, as OpenCV's). Two kinds of input:

* **raw** (``rectified=False``, the default): tips found on the masks as the endoscope recorded them, with lens
  distortion. The pixels are undistorted (``cv2.undistortPoints``), triangulated linearly with the calibrated pose
  (``cv2.triangulatePoints``) and refined by Gauss-Newton on the pixel reprojection error through the full camera
  model, distortion included. For points this is what rectifying the images first would give, without resampling
  the masks.
* **rectified** (``rectified=True``): tips found on masks already rectified by :func:`rectify_mask` (or by
  ``cv2.stereoRectify`` with ``alpha=0`` and ``CALIB_ZERO_DISPARITY``, then ``cv2.initUndistortRectifyMap``). They
  are triangulated with the rectified projection matrices and rotated back into the (unrectified) left camera frame.

Every 3D point comes with its reprojection error per view (pixels, in the images the tips came from): a large value
says the left and right tips do not belong to one 3D point (a wrong detection, or a wrong calibration).
Shapes: ``N`` points; pixels ``(N, 2)``; 3D points ``(N, 3)`` in the units of the calibration's ``T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tooltipnet.downstream.calibration import StereoCalibration
from tooltipnet.errors import InputError


@dataclass(frozen=True)
class StereoRectification:
    """``cv2.stereoRectify`` output: rotations R1, R2 (unrectified -> rectified camera), projections P1, P2 (3, 4),
    disparity-to-depth Q (4, 4), for images of ``size = (W, H)``."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple[int, int]


def rectification(calib: StereoCalibration, size: tuple[int, int] | None = None) -> StereoRectification:
    """Rectifying rotations and projections (``alpha=0``: only valid pixels, ``CALIB_ZERO_DISPARITY``)."""
    import cv2

    size = size or calib.image_size
    if size is None:
        raise InputError(f"{calib.source}: rectification needs the image size; the calibration does not give it")
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, tuple(int(v) for v in size), calib.R, calib.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )
    return StereoRectification(r1, r2, p1, p2, q, (int(size[0]), int(size[1])))


def rectify_points(calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray,
                   rect: StereoRectification | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw pixels (N, 2) of each view -> pixels (N, 2) in the rectified images (same row for one 3D point)."""
    import cv2

    rect = rect or rectification(calib)
    left = cv2.undistortPoints(_px(left_px), calib.K1, calib.D1, R=rect.R1, P=rect.P1).reshape(-1, 2)
    right = cv2.undistortPoints(_px(right_px), calib.K2, calib.D2, R=rect.R2, P=rect.P2).reshape(-1, 2)
    return left, right


def rectify_mask(calib: StereoCalibration, labels: np.ndarray, side: str,
                 rect: StereoRectification | None = None) -> np.ndarray:
    """Resample a label mask (H, W) of the ``"left"`` or ``"right"`` view into the rectified image. Nearest
    neighbour, so labels stay labels; pixels that come from outside the source image are background."""
    import cv2

    if side not in ("left", "right"):
        raise InputError(f"side must be 'left' or 'right', not {side!r}")
    rect = rect or rectification(calib, (labels.shape[1], labels.shape[0]))
    k, d, r, p = (calib.K1, calib.D1, rect.R1, rect.P1) if side == "left" else (calib.K2, calib.D2, rect.R2, rect.P2)
    map_x, map_y = cv2.initUndistortRectifyMap(k, d, r, p, rect.size, cv2.CV_32FC1)
    return cv2.remap(np.ascontiguousarray(labels), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


def _px(points: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 2))


def project(calib: StereoCalibration, points_left: np.ndarray, side: str = "left") -> np.ndarray:
    """3D points (N, 3) in the left camera frame -> raw (distorted) pixels (N, 2) of the ``side`` view."""
    import cv2

    pts = np.ascontiguousarray(np.asarray(points_left, dtype=np.float64).reshape(-1, 3))
    if side == "left":
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    else:
        out, _ = cv2.projectPoints(pts, cv2.Rodrigues(calib.R)[0], calib.T, calib.K2, calib.D2)
    return out.reshape(-1, 2)


@dataclass(frozen=True)
class Triangulation:
    """3D points (N, 3) in the left camera frame (units of T) and the reprojection error (N,) in each view (px);
    NaN rows where a pixel was missing or the point fell behind a camera."""

    points: np.ndarray
    reprojection_left: np.ndarray
    reprojection_right: np.ndarray

    @property
    def reprojection_error(self) -> np.ndarray:
        """RMS over the two views, (N,)."""
        return np.sqrt((self.reprojection_left**2 + self.reprojection_right**2) / 2.0)


def _refine(calib: StereoCalibration, points: np.ndarray, left: np.ndarray, right: np.ndarray,
            iterations: int = 5) -> np.ndarray:
    """Gauss-Newton on the 4 pixel residuals of each point, through the distorted camera models.

    ``cv2.projectPoints`` gives the Jacobian with respect to its translation; with a zero rotation that is the
    Jacobian with respect to the point itself, and for the right view it is chained through R.
    """
    import cv2

    rvec_r = cv2.Rodrigues(calib.R)[0]
    x = points.copy()
    for _ in range(iterations):
        pl, jl = cv2.projectPoints(x, np.zeros(3), np.zeros(3), calib.K1, calib.D1)
        pr, jr = cv2.projectPoints(x, rvec_r, calib.T, calib.K2, calib.D2)
        n = len(x)
        jac_l = jl[:, 3:6].reshape(n, 2, 3)
        jac_r = (jr[:, 3:6].reshape(n, 2, 3)) @ calib.R
        jac = np.concatenate([jac_l, jac_r], axis=1)  # (N, 4, 3)
        res = np.concatenate([pl.reshape(n, 2) - left, pr.reshape(n, 2) - right], axis=1)  # (N, 4)
        jtj = np.einsum("nki,nkj->nij", jac, jac)
        jtr = np.einsum("nki,nk->ni", jac, res)
        step = np.linalg.solve(jtj + 1e-12 * np.eye(3), -jtr[..., None])[..., 0]
        x = x + step
        if np.abs(step).max() < 1e-9:
            break
    return x


def triangulate_points(calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray,
                       rectified: bool = False, refine: bool = True,
                       rect: StereoRectification | None = None) -> Triangulation:
    """Triangulate matching pixels (N, 2) of the left and right views; see the module docstring."""
    import cv2

    left = np.asarray(left_px, dtype=np.float64).reshape(-1, 2)
    right = np.asarray(right_px, dtype=np.float64).reshape(-1, 2)
    if left.shape != right.shape:
        raise InputError(f"{len(left)} left points but {len(right)} right points; triangulation needs pairs")
    n = len(left)
    points = np.full((n, 3), np.nan)
    err_l, err_r = np.full(n, np.nan), np.full(n, np.nan)
    ok = np.isfinite(left).all(axis=1) & np.isfinite(right).all(axis=1)
    if not ok.any():
        return Triangulation(points, err_l, err_r)
    if rectified:
        rect = rect or rectification(calib)
        h = cv2.triangulatePoints(rect.P1, rect.P2, left[ok].T.copy(), right[ok].T.copy())
        x_rect = (h[:3] / h[3]).T
        x = x_rect @ rect.R1  # rectified left frame -> left camera frame: X = R1^T X_rect
        pl = _project_rect(rect.P1, x_rect)
        pr = _project_rect(rect.P2, x_rect)
    else:
        nl = cv2.undistortPoints(_px(left[ok]), calib.K1, calib.D1).reshape(-1, 2)
        nr = cv2.undistortPoints(_px(right[ok]), calib.K2, calib.D2).reshape(-1, 2)
        p1 = np.hstack([np.eye(3), np.zeros((3, 1))])
        p2 = np.hstack([calib.R, calib.T.reshape(3, 1)])
        h = cv2.triangulatePoints(p1, p2, nl.T.copy(), nr.T.copy())
        x = (h[:3] / h[3]).T
        if refine:
            x = _refine(calib, x, left[ok], right[ok])
        pl = project(calib, x, "left")
        pr = project(calib, x, "right")
    depth_left = x[:, 2]
    depth_right = (x @ calib.R.T + calib.T)[:, 2]
    in_front = (depth_left > 0) & (depth_right > 0) & np.isfinite(x).all(axis=1)
    idx = np.flatnonzero(ok)[in_front]
    points[idx] = x[in_front]
    err_l[idx] = np.linalg.norm(pl - left[ok], axis=1)[in_front]
    err_r[idx] = np.linalg.norm(pr - right[ok], axis=1)[in_front]
    return Triangulation(points, err_l, err_r)


def _project_rect(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    h = np.hstack([x, np.ones((len(x), 1))]) @ p.T
    return h[:, :2] / h[:, 2:3]


#: Two jaw tips of the LND are at most about 14 mm apart (2 x 10.6 mm x sin(40 deg)); used only to break ties.
MAX_TIP_SEPARATION_MM = 25.0


@dataclass(frozen=True)
class TipsTriangulation:
    """The two tips of one instrument: ``points`` (2, 3) in the left camera frame, ``reprojection_left/right`` (2,)
    px, and ``right_swapped``: True when right tip 2 matched left tip 1 (the two views name the jaws apart)."""

    points: np.ndarray
    reprojection_left: np.ndarray
    reprojection_right: np.ndarray
    right_swapped: bool

    @property
    def reprojection_error(self) -> np.ndarray:
        return np.sqrt((self.reprojection_left**2 + self.reprojection_right**2) / 2.0)


def triangulate_tips(calib: StereoCalibration, left_tips: np.ndarray, right_tips: np.ndarray,
                     rectified: bool = False, rect: StereoRectification | None = None) -> TipsTriangulation:
    """Triangulate the two tips (2, 2) found in each view, choosing which right tip goes with which left tip.

    The pairing with the smaller reprojection error wins (a wrong pairing breaks the epipolar constraint) unless
    the tips lie along the epipolar lines, where both pairings fit: then the one that keeps the tips closer in 3D
    (jaw tips are millimetres apart) wins. A tip missing in either view gives NaN for that tip.
    """
    left = np.asarray(left_tips, dtype=np.float64).reshape(2, 2)
    right = np.asarray(right_tips, dtype=np.float64).reshape(2, 2)
    options = []
    for swapped in (False, True):
        r = right[::-1] if swapped else right
        tri = triangulate_points(calib, left, r, rectified=rectified, rect=rect)
        err = tri.reprojection_error
        valid = np.isfinite(err)
        both = valid.all()
        mean_err = float(np.nanmean(err)) if valid.any() else np.inf
        sep = float(np.linalg.norm(tri.points[0] - tri.points[1])) if both else np.inf
        options.append((swapped, tri, int(valid.sum()), mean_err, sep))
    # More tips triangulated first, then the reprojection error, with near-ties settled by the 3D separation.
    options.sort(key=lambda o: (-o[2], o[3]))
    best, other = options
    if best[2] == other[2] == 2 and other[3] - best[3] < max(0.5, 0.25 * best[3]):
        if other[4] < best[4] and other[4] <= MAX_TIP_SEPARATION_MM:
            best = other
    swapped, tri = best[0], best[1]
    return TipsTriangulation(tri.points, tri.reprojection_left, tri.reprojection_right, swapped)


# --------------------------------------------------------------------------------------------- several instruments

#: A left and a right instrument whose tips and part centres reproject worse than this (px, RMS) are not taken for
#: one instrument. On 300 simulated pairs (``benchmarks/bench_stereo_instruments.py``, seed 0) 10 px left 0.02 of
#: the instruments unpaired even with instance maps (a tip the detector misses in one view), 20 px 0.002, 40 px
#: none; with the splitter's instruments, 20 px paired 0.897 rightly against 0.875 at 10 px, and paired the left
#: view's second instrument after it was taken out of the right view in 0.030 of the frames (0.037 at 40 px).
#: A pair's tips keep their own reprojection errors, which say how far to trust its 3D tips.
MAX_PAIRING_ERROR_PX = 20.0
#: The parts whose centres join the tips in telling which left instrument is which right one: small and whole in
#: both views, where a shaft is cut by the image border at different places.
PAIRING_PARTS = ("gripper", "wrist")
#: How much a part centre counts in the pairing cost beside a tip. The centres pair instruments whose tips are
#: missing or lie on shared epipolar lines. On 150 simulated pairs (seed 0) with the splitter's instruments, weight
#: 0 (the tips alone) paired 0.850 of them rightly, 0.1 and 0.3 0.903, 1 0.907; on 300 (seed 1) weights 0, 0.3
#: and 1 paired 0.827, 0.895 and 0.895, and with instance maps 0.960, 0.968 and 0.972 (all at 10 px). At 20 px on
#: 300 pairs of seed 0, weight 1 paired 0.998 (instance maps) and 0.897 (splitter), 0.3 0.995 and 0.892.
CENTRE_WEIGHT = 1.0


def part_centres(labels: np.ndarray) -> np.ndarray:
    """(len(PAIRING_PARTS), 2) the centroid (px, project convention) of each of :data:`PAIRING_PARTS` in one
    instrument's ``labels`` (H, W), NaN for a part it does not show."""
    from tooltipnet.labels import Part

    labels = np.asarray(labels)
    centres = np.full((len(PAIRING_PARTS), 2), np.nan)
    for k, name in enumerate(PAIRING_PARTS):
        rows, cols = np.nonzero(labels == Part[name.upper()])
        if rows.size:
            centres[k] = cols.mean(), rows.mean()
    return centres


@dataclass(frozen=True)
class InstrumentTriangulation:
    """One instrument of a stereo pair: its index in the left and the right view's lists (None where one view has
    no partner), its tips (None without a partner), and ``pairing_error_px``, the RMS reprojection error of its
    tips and part centres that the pairing was chosen by."""

    left_index: int | None
    right_index: int | None
    tips: TipsTriangulation | None
    pairing_error_px: float


def pair_instruments(calib: StereoCalibration, left_tips: list[np.ndarray], right_tips: list[np.ndarray],
                     left_centres: list[np.ndarray] | None = None, right_centres: list[np.ndarray] | None = None,
                     rectified: bool = False, rect: StereoRectification | None = None,
                     max_error_px: float = MAX_PAIRING_ERROR_PX,
                     centre_weight: float = CENTRE_WEIGHT) -> list[InstrumentTriangulation]:
    """Tell which instrument of the left view is which of the right one, and triangulate each pair's tips.

    ``left_tips``/``right_tips``: each view's instruments, tips (2, 2) px each (NaN where none); ``left_centres``/
    ``right_centres``: the same instruments' :func:`part_centres`. Every left-right choice is triangulated; the
    one-to-one choice with the least summed RMS reprojection error of the tips and part centres wins (Hungarian
    assignment), and a pair above ``max_error_px`` is two instruments, each seen in one view only. The answer
    lists the left instruments in order, then the right ones left without a partner.
    """
    from scipy.optimize import linear_sum_assignment

    n_left, n_right = len(left_tips), len(right_tips)
    for name, centres, n in (("left", left_centres, n_left), ("right", right_centres, n_right)):
        if centres is not None and len(centres) != n:
            raise InputError(f"{n} {name} instruments but {len(centres)} sets of {name} part centres")
    cost = np.full((n_left, n_right), np.inf)
    tips = {}
    for i in range(n_left):
        for j in range(n_right):
            tri = triangulate_tips(calib, left_tips[i], right_tips[j], rectified=rectified, rect=rect)
            squares, weights = [tri.reprojection_error**2], [np.ones(2)]
            if left_centres is not None and right_centres is not None:
                centre = triangulate_points(calib, left_centres[i], right_centres[j], rectified=rectified, rect=rect)
                squares.append(centre.reprojection_error**2)
                weights.append(np.full(len(centre.reprojection_error), centre_weight))
            squares, weights = np.concatenate(squares), np.concatenate(weights)
            known = np.isfinite(squares) & (weights > 0)
            if known.any():
                cost[i, j] = float(np.sqrt(np.sum(weights[known] * squares[known]) / np.sum(weights[known])))
            tips[i, j] = tri
    paired: dict[int, tuple[int, float]] = {}
    if n_left and n_right:
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
        paired = {int(i): (int(j), float(cost[i, j])) for i, j in zip(rows, cols) if cost[i, j] <= max_error_px}
    answer = [InstrumentTriangulation(i, paired[i][0], tips[i, paired[i][0]], paired[i][1]) if i in paired
              else InstrumentTriangulation(i, None, None, float("nan")) for i in range(n_left)]
    used = {j for j, _ in paired.values()}
    answer += [InstrumentTriangulation(None, j, None, float("nan")) for j in range(n_right) if j not in used]
    return answer


def link_instrument_pairs(calib: StereoCalibration, left: list[list], right: list[list], rectified: bool = False,
                          rect: StereoRectification | None = None) -> tuple[list[dict[int, tuple]], int]:
    """Several instruments through a stereo video, their parts not named: each frame's left and right instruments
    (``left[f]``, ``right[f]``: :class:`tooltipnet.instances.InstanceResult` lists, as the splitter gives them) are
    paired by :func:`pair_instruments`, and the pairs are followed from frame to frame by the left instruments'
    masks (:class:`tooltipnet.downstream.tracking.InstrumentAssociation`, as ``track --split`` follows them).

    Returns per frame ``{track id: (left tips (2, 2), right tips (2, 2))}``, and how many instruments were seen in
    one view only."""
    from tooltipnet.downstream.tracking import InstrumentAssociation

    if len(left) != len(right):
        raise InputError(f"{len(left)} left frames but {len(right)} right frames")
    association = InstrumentAssociation()
    linked, unpaired = [], 0
    for k, (lr, rr) in enumerate(zip(left, right)):
        left_tips, right_tips = [r.prediction.tips for r in lr], [r.prediction.tips for r in rr]
        pairs = pair_instruments(calib, left_tips, right_tips, [part_centres(r.instance.labels) for r in lr],
                                 [part_centres(r.instance.labels) for r in rr], rectified=rectified, rect=rect)
        ids = association.assign(k, [r.instance.mask for r in lr], left_tips)
        frame = {}
        for p in pairs:
            if p.left_index is None or p.right_index is None:
                unpaired += 1
            else:
                frame[ids[p.left_index]] = (left_tips[p.left_index], right_tips[p.right_index])
        linked.append(frame)
    return linked, unpaired


@dataclass
class InstrumentTrack3D:
    """One instrument through a stereo video: ``frames`` the indices of the frames that show it in either view,
    ``tips`` their triangulations, ``inferred`` (len(frames), 2) the 3D tips resting on a 2D tip put back by
    ``fill_hidden`` (:func:`inferred_3d`; all False without it)."""

    frames: list[int]
    tips: list[TipsTriangulation]
    inferred: np.ndarray


def triangulate_instruments(calib: StereoCalibration, frame_numbers: np.ndarray, views: list[dict[int, tuple]],
                            fill_hidden: bool = False, rectified: bool = False,
                            rect: StereoRectification | None = None) -> dict[int, InstrumentTrack3D]:
    """Each instrument's tips in 3D through a video: ``views`` per frame ``{instrument id: (left tips (2, 2), right
    tips (2, 2))}`` (NaN for a view that does not show it), as :func:`link_instrument_pairs` gives them or a
    palette's names do; ``frame_numbers`` (F,) increasing. ``fill_hidden``: each view's hidden jaws put back first
    (:func:`tooltipnet.downstream.hidden_tips.fill_hidden_tips`), per instrument."""
    from tooltipnet.downstream.hidden_tips import fill_hidden_tips

    if len(frame_numbers) != len(views):
        raise InputError(f"{len(frame_numbers)} frame numbers for {len(views)} frames")
    none = np.full((2, 2), np.nan)
    tracks = {}
    for k in sorted({k for frame in views for k in frame}):
        tips_of = [np.array([frame.get(k, (none, none))[side] for frame in views], np.float64).reshape(-1, 2, 2)
                   for side in (0, 1)]
        fills = [fill_hidden_tips(frame_numbers, t) for t in tips_of] if fill_hidden else None
        if fills:
            tips_of = [f.tips for f in fills]
        # The fill needs the whole sequence; the triangulation only the frames that show the instrument.
        shown = [f for f, frame in enumerate(views) if k in frame]
        mine = [triangulate_tips(calib, tips_of[0][f], tips_of[1][f], rectified=rectified, rect=rect) for f in shown]
        inferred = (inferred_3d(mine, fills[0].inferred[shown], fills[1].inferred[shown]) if fills
                    else np.zeros((len(mine), 2), bool))
        tracks[k] = InstrumentTrack3D(shown, mine, inferred)
    return tracks


def views_by_id(left: list[tuple[int, np.ndarray]], right: list[tuple[int, np.ndarray]]) -> dict[int, tuple]:
    """One frame's instruments as each view names them, ``(id, tips (2, 2))`` lists, -> ``{id: (left tips, right
    tips)}`` for :func:`triangulate_instruments`, NaN for a view that does not show the instrument."""
    none = np.full((2, 2), np.nan)
    left_of, right_of = dict(left), dict(right)
    return {k: (left_of.get(k, none), right_of.get(k, none)) for k in sorted(set(left_of) | set(right_of))}


# --------------------------------------------------------------------------------------------- files

#: Columns of a stereo tips CSV: one row per frame, empty cells where a view has no tip.
STEREO_TIP_COLUMNS = tuple(f"{side}_tip{k}_{c}" for side in ("left", "right") for k in (1, 2) for c in ("x", "y"))


def read_stereo_tips_csv(path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Read ``frame`` + :data:`STEREO_TIP_COLUMNS` -> frame names, left tips (F, 2, 2), right tips (F, 2, 2)."""
    import csv
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such tips file")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in ("frame", *STEREO_TIP_COLUMNS) if c not in header]
        if missing:
            raise InputError(f"{path}: missing column(s) {', '.join(missing)}; a stereo tips CSV has frame, "
                             + ", ".join(STEREO_TIP_COLUMNS))
        frames, values = [], []
        for row_no, raw in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
            try:
                values.append([float(row[c]) if row[c] else np.nan for c in STEREO_TIP_COLUMNS])
            except ValueError:
                raise InputError(f"{path}: row {row_no}: a tip coordinate is not a number") from None
            frames.append(row["frame"] or str(len(frames)))
    arr = np.array(values, dtype=np.float64).reshape(-1, 2, 2, 2)
    return frames, arr[:, 0], arr[:, 1]


TRIANGULATION_COLUMNS = ("instrument", "frame", "tip", "x_mm", "y_mm", "z_mm", "reprojection_left_px",
                         "reprojection_right_px", "right_swapped", "inferred")


def inferred_3d(results: list[TipsTriangulation], left_inferred: np.ndarray, right_inferred: np.ndarray
                ) -> np.ndarray:
    """(F, 2) bool: the 3D tips built from a 2D tip that was put back (``fill_hidden_tips``) in either view; the
    right view's flags follow each frame's pairing (``right_swapped``)."""
    right = np.array([r[::-1] if res.right_swapped else r for res, r in zip(results, right_inferred)], bool)
    return np.asarray(left_inferred, bool) | right.reshape(-1, 2)


def triangulation_rows(frames: list[str], results: list[TipsTriangulation], inferred: np.ndarray | None = None,
                       instrument: int = 1) -> list[dict]:
    """One row per frame and tip, in :data:`TRIANGULATION_COLUMNS` (empty cells for NaN); ``inferred`` (F, 2):
    the tips that rest on a 2D tip put back from the neighbouring frames (:func:`inferred_3d`); ``instrument``:
    the id written in every row."""

    def cell(v: float) -> str:
        return "" if not np.isfinite(v) else f"{v:.4f}"

    rows = []
    for f, (frame, res) in enumerate(zip(frames, results)):
        for k in range(2):
            x, y, z = res.points[k]
            rows.append({"instrument": instrument, "frame": frame, "tip": k + 1,
                         "x_mm": cell(x), "y_mm": cell(y), "z_mm": cell(z),
                         "reprojection_left_px": cell(res.reprojection_left[k]),
                         "reprojection_right_px": cell(res.reprojection_right[k]),
                         "right_swapped": int(res.right_swapped),
                         "inferred": int(inferred[f, k]) if inferred is not None else 0})
    return rows
