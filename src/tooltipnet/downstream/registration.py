"""Point-based rigid registration: the step that turns tips in the camera frame into a camera-to-ultrasound transform.

The user pokes tissue with the instrument N times; each touch gives the tip in the camera frame (``source``, e.g.
triangulated by :mod:`tooltipnet.downstream.stereo`) and the same point seen in another frame (``target``, e.g. the
transrectal ultrasound). We find ``target ~= s R source + t`` in the least-squares sense (Umeyama 1991; ``s = 1``
unless a scale is asked for), and report the errors that registration papers use:

* **FRE** (fiducial registration error): RMS of the residuals of the points used in the fit.
* **TRE, leave-one-out**: each point is left out in turn, the transform fitted to the others and the error of
  the left-out point measured. It estimates the error at a point the fit did not see, which FRE underestimates.
* **outliers**: points whose residual is far above the rest, by a robust threshold (k times 1.4826 MAD of the
  residual components) iterated with refits on the inliers, or by RANSAC over minimal samples of three points.

Shapes: ``source`` and ``target`` are ``(N, 3)`` in the same units (millimetres in this project). Pure NumPy.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tooltipnet.errors import InputError

#: Spread below which a point set counts as collinear: the second singular value of the centred points, relative
#: to the first. A line has 0; noise of 1e-3 of the extent on a line would give about 1e-3.
COLLINEAR_TOLERANCE = 1e-6

#: 1.4826 * MAD estimates the standard deviation of normally distributed values.
MAD_TO_SIGMA = 1.4826

OUTLIER_METHODS = ("mad", "ransac", "none")


@dataclass(frozen=True)
class RigidTransform:
    """``target = scale * rotation @ source + translation``; rotation (3, 3) proper (det +1), translation (3,)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) in the source frame -> (..., 3) in the target frame."""
        points = np.asarray(points, dtype=np.float64)
        return self.scale * points @ self.rotation.T + self.translation

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix ``target_T_source`` (scale folded into the upper-left block)."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> "RigidTransform":
        rot = self.rotation.T
        return RigidTransform(rot, -(rot @ self.translation) / self.scale, 1.0 / self.scale)

    @property
    def rotation_angle_deg(self) -> float:
        cos = np.clip((np.trace(self.rotation) - 1.0) / 2.0, -1.0, 1.0)
        return float(np.degrees(np.arccos(cos)))


def _as_points(points, name: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} points must be an (N, 3) array of x, y, z, got shape {a.shape}")
    return a


def is_collinear(points: np.ndarray, tolerance: float = COLLINEAR_TOLERANCE) -> bool:
    """True when the (N, 3) points lie on one line (or one point) within ``tolerance`` of their extent."""
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return bool(sv[0] == 0.0 or sv[1] <= tolerance * sv[0])


def check_pairs(source, target) -> tuple[np.ndarray, np.ndarray]:
    """Validate two point sets for registration; return them as float (N, 3) arrays.

    Raises :class:`InputError` naming the fault: unequal numbers of points, fewer than three pairs, non-finite
    values, or points on a line in either frame (the rotation about that line would be undetermined).
    """
    source, target = _as_points(source, "source"), _as_points(target, "target")
    if len(source) != len(target):
        raise InputError(
            f"unequal numbers of points: {len(source)} source points but {len(target)} target points; "
            "each source point needs its corresponding target point"
        )
    if len(source) < 3:
        raise InputError(f"a rigid registration needs at least 3 point pairs, got {len(source)}")
    for name, pts in (("source", source), ("target", target)):
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            raise InputError(f"{name} point {int(np.flatnonzero(bad)[0])} is not finite (NaN or inf)")
        if is_collinear(pts):
            raise InputError(
                f"the {name} points are collinear (all on one line): the rotation about that line is undetermined; "
                "touch at least three points that are not on one line"
            )
    return source, target


def fit_transform(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> RigidTransform:
    """Least-squares similarity (``with_scale``) or rigid transform mapping source (N, 3) onto target (N, 3).

    Umeyama's closed form: SVD of the cross-covariance, with the sign correction that keeps ``det R = +1``
    (a reflection fits mirrored points better but is not a motion of a rigid body).
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    src_c, tgt_c = source - mu_s, target - mu_t
    cov = tgt_c.T @ src_c / len(source)
    u, sv, vt = np.linalg.svd(cov)
    signs = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        signs[2] = -1.0
    rotation = u @ np.diag(signs) @ vt
    if with_scale:
        var_s = np.mean(np.sum(src_c**2, axis=1))
        scale = float(np.sum(sv * signs) / var_s)
    else:
        scale = 1.0
    translation = mu_t - scale * rotation @ mu_s
    return RigidTransform(rotation, translation, scale)


def residuals(transform: RigidTransform, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Distance of each mapped source point to its target, shape (N,)."""
    return np.linalg.norm(transform.apply(source) - target, axis=1)


def rms(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def leave_one_out_errors(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """Target registration error of each point when it is left out of the fit, shape (N,).

    NaN where the remaining points cannot determine a transform (fewer than three, or collinear).
    """
    n = len(source)
    errors = np.full(n, np.nan)
    for i in range(n):
        keep = np.arange(n) != i
        if keep.sum() < 3 or is_collinear(source[keep]) or is_collinear(target[keep]):
            continue
        t = fit_transform(source[keep], target[keep], with_scale)
        errors[i] = float(np.linalg.norm(t.apply(source[i]) - target[i]))
    return errors


def _scale_floor(target: np.ndarray) -> float:
    # Noise-free data has residuals near machine precision; a threshold from their MAD would flag rounding.
    extent = float(np.ptp(target, axis=0).max()) if len(target) else 1.0
    return 1e-9 * max(extent, 1.0)


def robust_sigma(residual_vectors: np.ndarray) -> float:
    """Robust standard deviation of the residual components (N, 3): ``1.4826 * median(|component|)``.

    The components of a least-squares fit's residuals have zero mean, so their median absolute value is their
    MAD; using the 3N components instead of the N distances gives a steadier estimate from a handful of touches.
    """
    return MAD_TO_SIGMA * float(np.median(np.abs(residual_vectors)))


def flag_outliers_mad(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False, k: float = 4.0, max_rounds: int = 10,
    min_threshold: float = 0.0,
) -> np.ndarray:
    """Boolean (N,), True for outliers: residual distance above ``k`` robust sigmas (:func:`robust_sigma`).

    Fit, flag, refit on the rest and repeat until the flags stop changing, so one gross outlier cannot hide by
    dragging the first fit. With isotropic Gaussian noise the distance of an inlier is sigma * chi(3); the default
    ``k = 4`` flags about 0.1 % of good touches. ``min_threshold`` (data units) keeps residuals below it inliers
    whatever the spread. At least three non-collinear points always stay inliers.
    """
    n = len(source)
    outlier = np.zeros(n, bool)
    floor = max(min_threshold, _scale_floor(target))
    for _ in range(max_rounds):
        inl = ~outlier
        t = fit_transform(source[inl], target[inl], with_scale)
        vec = t.apply(source) - target
        r = np.linalg.norm(vec, axis=1)
        threshold = max(k * robust_sigma(vec[inl]), floor)
        new = r > threshold
        if (~new).sum() < 3 or is_collinear(source[~new]) or is_collinear(target[~new]):
            break
        if np.array_equal(new, outlier):
            break
        outlier = new
    return outlier


def flag_outliers_ransac(
    source: np.ndarray, target: np.ndarray, threshold: float, with_scale: bool = False, iterations: int = 500,
    seed: int = 0,
) -> np.ndarray:
    """Boolean (N,), True for outliers: RANSAC over minimal samples of three pairs; a point is an inlier of a
    candidate transform when its residual is below ``threshold`` (data units). The largest consensus wins (ties:
    the lower inlier RMS); the transform refitted on it decides the final flags."""
    if not threshold > 0:
        raise InputError(f"the RANSAC threshold must be a positive distance, got {threshold}")
    n = len(source)
    rng = np.random.default_rng(seed)
    best_inliers, best_rms = None, np.inf
    for _ in range(iterations):
        idx = rng.choice(n, size=3, replace=False)
        if is_collinear(source[idx]) or is_collinear(target[idx]):
            continue
        r = residuals(fit_transform(source[idx], target[idx], with_scale), source, target)
        inl = r < threshold
        score = rms(r[inl])
        better = best_inliers is None or inl.sum() > best_inliers.sum()
        if better or (inl.sum() == best_inliers.sum() and score < best_rms):
            best_inliers, best_rms = inl, score
    if best_inliers is None or best_inliers.sum() < 3 or is_collinear(source[best_inliers]):
        return np.zeros(n, bool)
    refit = fit_transform(source[best_inliers], target[best_inliers], with_scale)
    inl = residuals(refit, source, target) < threshold
    if inl.sum() < 3 or is_collinear(source[inl]) or is_collinear(target[inl]):
        inl = best_inliers
    return ~inl


@dataclass
class RegistrationResult:
    """A fitted transform and its errors. ``residuals``/``loo_errors``/``outliers`` are (N,) over all pairs;
    the transform and FRE are over the pairs used (all, or the inliers when outliers were excluded)."""

    transform: RigidTransform
    residuals: np.ndarray
    loo_errors: np.ndarray
    outliers: np.ndarray
    used: np.ndarray
    with_scale: bool
    outlier_method: str
    ids: list[str] = field(default_factory=list)

    @property
    def fre(self) -> float:
        return rms(self.residuals[self.used])

    @property
    def tre_loo(self) -> float:
        """RMS of the leave-one-out errors of the pairs used."""
        vals = self.loo_errors[self.used]
        return rms(vals[np.isfinite(vals)])

    def to_dict(self) -> dict:
        t = self.transform
        ids = self.ids or [str(i) for i in range(len(self.residuals))]
        return {
            "target_T_source": t.matrix.tolist(),
            "source_T_target": t.inverse().matrix.tolist(),
            "rotation": t.rotation.tolist(),
            "translation": t.translation.tolist(),
            "scale": t.scale,
            "rotation_angle_deg": t.rotation_angle_deg,
            "with_scale": self.with_scale,
            "outlier_method": self.outlier_method,
            "n_pairs": int(len(self.residuals)),
            "n_used": int(self.used.sum()),
            "fre_rms": self.fre,
            "tre_loo_rms": self.tre_loo,
            "pairs": [
                {
                    "id": ids[i],
                    "residual": float(self.residuals[i]),
                    "loo_error": None if not np.isfinite(self.loo_errors[i]) else float(self.loo_errors[i]),
                    "outlier": bool(self.outliers[i]),
                    "used": bool(self.used[i]),
                }
                for i in range(len(self.residuals))
            ],
        }


def register_points(
    source, target, with_scale: bool = False, outlier_method: str = "mad", k: float = 4.0,
    ransac_threshold: float | None = None, exclude_outliers: bool = True, min_outlier_distance: float = 0.0,
    ids: list[str] | None = None, seed: int = 0,
) -> RegistrationResult:
    """Validate the pairs, flag outliers, fit ``target ~= s R source + t`` (on the inliers when
    ``exclude_outliers``) and compute residuals and leave-one-out errors.

    ``outlier_method``: ``"mad"`` (iterated threshold of ``k`` robust sigmas), ``"ransac"`` (needs
    ``ransac_threshold`` in data units) or ``"none"``.
    """
    source, target = check_pairs(source, target)
    if outlier_method not in OUTLIER_METHODS:
        raise InputError(f"outlier method must be one of {', '.join(OUTLIER_METHODS)}, not {outlier_method!r}")
    if outlier_method == "mad":
        outliers = flag_outliers_mad(source, target, with_scale, k=k, min_threshold=min_outlier_distance)
    elif outlier_method == "ransac":
        if ransac_threshold is None:
            raise InputError("--outliers ransac needs --ransac-threshold (an inlier distance in the data's units)")
        outliers = flag_outliers_ransac(source, target, ransac_threshold, with_scale, seed=seed)
    else:
        outliers = np.zeros(len(source), bool)
    used = ~outliers if exclude_outliers else np.ones(len(source), bool)
    transform = fit_transform(source[used], target[used], with_scale)
    loo = np.full(len(source), np.nan)
    loo_used = leave_one_out_errors(source[used], target[used], with_scale)
    loo[used] = loo_used
    # The excluded points' target error: predicted by the fit on the inliers, which never saw them.
    res = residuals(transform, source, target)
    loo[~used] = res[~used]
    if ids is not None and len(ids) != len(source):
        raise InputError(f"{len(ids)} ids for {len(source)} point pairs")
    return RegistrationResult(transform, res, loo, outliers, used, with_scale, outlier_method, list(ids or []))


# --------------------------------------------------------------------------------------------- files

#: CSV columns of a pairs file; an optional ``id`` column names each touch.
PAIR_COLUMNS = ("source_x", "source_y", "source_z", "target_x", "target_y", "target_z")


def read_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read corresponding points from a CSV or JSON file -> source (N, 3), target (M, 3), ids.

    CSV: a header with ``source_x, source_y, source_z, target_x, target_y, target_z`` (and optionally ``id``),
    one touch per row; a row whose source or target cells are all empty has that point missing, which the
    registration reports as unequal numbers of points.
    JSON: ``{"source": [[x, y, z], ...], "target": [[x, y, z], ...], "ids": [...]}`` (``ids`` optional), or
    ``{"pairs": [{"id": ..., "source": [x, y, z], "target": [x, y, z]}, ...]}``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such pairs file")
    if path.suffix.lower() == ".json":
        return _read_pairs_json(path)
    return _read_pairs_csv(path)


def _floats(cells: list[str], path: Path, row: int, what: str) -> list[float] | None:
    if all(c.strip() == "" for c in cells):
        return None
    try:
        return [float(c) for c in cells]
    except ValueError:
        raise InputError(f"{path}: row {row}: {what} has a value that is not a number: {cells}") from None


def _read_pairs_csv(path: Path):
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in PAIR_COLUMNS if c not in header]
        if missing:
            raise InputError(
                f"{path}: missing column(s) {', '.join(missing)}; a pairs CSV needs {', '.join(PAIR_COLUMNS)} "
                "(and optionally id)"
            )
        source, target, ids = [], [], []
        for row_no, raw in enumerate(reader, start=2):
            row = {k.strip(): (v or "") for k, v in raw.items() if k is not None}
            s = _floats([row[c] for c in PAIR_COLUMNS[:3]], path, row_no, "the source point")
            t = _floats([row[c] for c in PAIR_COLUMNS[3:]], path, row_no, "the target point")
            if s is None and t is None:
                continue
            if s is not None:
                source.append(s)
            if t is not None:
                target.append(t)
            ids.append(row.get("id", "").strip() or str(len(ids)))
    return np.array(source, float).reshape(-1, 3), np.array(target, float).reshape(-1, 3), ids


def _read_pairs_json(path: Path):
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        if isinstance(data, dict) and "pairs" in data:
            pairs = data["pairs"]
            source = [p["source"] for p in pairs]
            target = [p["target"] for p in pairs]
            ids = [str(p.get("id", i)) for i, p in enumerate(pairs)]
        elif isinstance(data, dict) and "source" in data and "target" in data:
            source, target = data["source"], data["target"]
            ids = [str(i) for i in data.get("ids", range(max(len(source), len(target))))]
        else:
            raise InputError(f"{path}: a pairs JSON needs 'source' and 'target' lists, or a 'pairs' list")
        src = np.array(source, dtype=float).reshape(-1, 3) if len(source) else np.zeros((0, 3))
        tgt = np.array(target, dtype=float).reshape(-1, 3) if len(target) else np.zeros((0, 3))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: malformed point pairs ({exc}); each point is a list [x, y, z]") from None
    return src, tgt, ids
