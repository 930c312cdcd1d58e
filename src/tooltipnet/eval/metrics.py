"""The metrics of the project, defined once and used by every command and benchmark.

Shapes: ``N`` frames, ``K = 2`` tips, ``D = 2`` coordinates (project pixel convention, pixels of the
*original* image). A prediction of ``NaN`` for a frame means "no answer".

* per frame: the RMSE of the two tips, ``sqrt((d1**2 + d2**2) / 2)``, with ``d`` the Euclidean distance. By
  default the pairing of predicted to true tips is the one that gives the smaller value, since one gripper label
  cannot tell the jaws apart; ``pairing="identity"`` keeps the given order (for data with jaw identity).
* per dataset: mean and median of the per-frame RMSE over answered frames, accuracy = share of *all* frames with
  RMSE below the threshold (frames with no answer count as misses), coverage = share answered, and a PCK curve.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_THRESHOLD_PX = 10.0
PCK_THRESHOLDS_PX = np.linspace(0.0, 30.0, 61)


def _as_tips(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (N, K, 2), got {a.shape}")
    return a


def frame_rmse(pred: np.ndarray, true: np.ndarray, pairing: str = "best") -> np.ndarray:
    """Per-frame tip RMSE, shape (N,). ``NaN`` where the prediction has no answer (any NaN coordinate).

    ``pairing="best"`` takes the smaller RMSE over the two orders of the predicted tips (K = 2);
    ``pairing="identity"`` compares tip k with tip k.
    """
    pred, true = _as_tips(pred, "pred"), _as_tips(true, "true")
    if pred.shape != true.shape:
        raise ValueError(f"pred {pred.shape} and true {true.shape} differ in shape")
    sq = np.sum((pred - true) ** 2, axis=-1)  # (N, K)
    rmse = np.sqrt(np.mean(sq, axis=-1))
    if pairing == "best":
        if pred.shape[1] != 2:
            raise ValueError("best pairing is defined for two tips")
        sq_swapped = np.sum((pred[:, ::-1] - true) ** 2, axis=-1)
        rmse = np.fmin(rmse, np.sqrt(np.mean(sq_swapped, axis=-1)))
        rmse[np.isnan(pred).any(axis=(1, 2))] = np.nan
    elif pairing != "identity":
        raise ValueError(f"pairing must be 'best' or 'identity', not {pairing!r}")
    return rmse


def best_pairing(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Boolean (N,): True where swapping the two predicted tips matches the truth better."""
    pred, true = _as_tips(pred, "pred"), _as_tips(true, "true")
    direct = np.sum((pred - true) ** 2, axis=(-1, -2))
    swapped = np.sum((pred[:, ::-1] - true) ** 2, axis=(-1, -2))
    return swapped < direct


def pck(rmse: np.ndarray, thresholds: np.ndarray = PCK_THRESHOLDS_PX) -> np.ndarray:
    """Share of frames with RMSE below each threshold; frames with no answer (NaN) count as misses."""
    rmse = np.asarray(rmse, dtype=np.float64)
    if rmse.size == 0:
        return np.zeros(len(thresholds))
    answered = np.where(np.isnan(rmse), np.inf, rmse)
    return (answered[None, :] < np.asarray(thresholds)[:, None]).mean(axis=1)


@dataclass(frozen=True)
class Summary:
    """Dataset-level figures. ``rmse_mean``/``rmse_median`` are over answered frames."""

    n_frames: int
    n_answered: int
    n_no_answer: int
    coverage: float
    rmse_mean: float
    rmse_median: float
    accuracy: float
    threshold_px: float

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(rmse: np.ndarray, threshold_px: float = DEFAULT_THRESHOLD_PX) -> Summary:
    """Summarise per-frame RMSE values (NaN = no answer) as the paper's Table 1 does, plus coverage."""
    rmse = np.asarray(rmse, dtype=np.float64).ravel()
    n = rmse.size
    answered = rmse[~np.isnan(rmse)]
    return Summary(
        n_frames=n,
        n_answered=int(answered.size),
        n_no_answer=int(n - answered.size),
        coverage=float(answered.size / n) if n else float("nan"),
        rmse_mean=float(answered.mean()) if answered.size else float("nan"),
        rmse_median=float(np.median(answered)) if answered.size else float("nan"),
        accuracy=float(pck(rmse, np.array([threshold_px]))[0]) if n else float("nan"),
        threshold_px=float(threshold_px),
    )
