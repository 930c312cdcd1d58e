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


TRIANGULATION_COLUMNS = ("frame", "tip", "x_mm", "y_mm", "z_mm", "reprojection_left_px", "reprojection_right_px",
                         "right_swapped", "inferred")


def inferred_3d(results: list[TipsTriangulation], left_inferred: np.ndarray, right_inferred: np.ndarray
                ) -> np.ndarray:
    """(F, 2) bool: the 3D tips built from a 2D tip that was put back (``fill_hidden_tips``) in either view; the
    right view's flags follow each frame's pairing (``right_swapped``)."""
    right = np.array([r[::-1] if res.right_swapped else r for res, r in zip(results, right_inferred)], bool)
    return np.asarray(left_inferred, bool) | right.reshape(-1, 2)


def triangulation_rows(frames: list[str], results: list[TipsTriangulation], inferred: np.ndarray | None = None
                       ) -> list[dict]:
    """One row per frame and tip, in :data:`TRIANGULATION_COLUMNS` (empty cells for NaN); ``inferred`` (F, 2):
    the tips that rest on a 2D tip put back from the neighbouring frames (:func:`inferred_3d`)."""

    def cell(v: float) -> str:
        return "" if not np.isfinite(v) else f"{v:.4f}"

    rows = []
    for f, (frame, res) in enumerate(zip(frames, results)):
        for k in range(2):
            x, y, z = res.points[k]
            rows.append({"frame": frame, "tip": k + 1, "x_mm": cell(x), "y_mm": cell(y), "z_mm": cell(z),
                         "reprojection_left_px": cell(res.reprojection_left[k]),
                         "reprojection_right_px": cell(res.reprojection_right[k]),
                         "right_swapped": int(res.right_swapped),
                         "inferred": int(inferred[f, k]) if inferred is not None else 0})
    return rows
