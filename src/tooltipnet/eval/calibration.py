"""Confidence that means something: the chance that a tip is within 10 px of the truth.

A detector's raw confidence (a heatmap peak, or the consistency of a geometric method under small perturbations)
ranks answers but is not a probability. Calibration maps it onto one, fitted on held-out frames:

* :func:`fit_calibrator` fits a monotone map ``raw -> P(hit)`` by isotonic regression (pool-adjacent-violators,
  written here in NumPy: scikit-learn is not a dependency and PAV is twenty lines) or by Platt scaling (a logistic
  curve on the logit of the raw value, fitted with SciPy);
* :class:`TipCalibration` holds a per-tip map (hit = that tip within the threshold of its true tip, best pairing)
  and a per-frame map (hit = frame RMSE below the threshold, raw = the smaller tip confidence), and is stored as a
  small JSON file beside the checkpoint (:func:`calibration_path`);
* :func:`expected_calibration_error`, :func:`reliability_bins` and :func:`plot_reliability` say how well it worked;
* :func:`calibrate_prediction` puts calibrated confidences on a :class:`~tooltipnet.prediction.TipPrediction`
  and turns an answer below a chosen frame confidence into "no tip" (``low_confidence``), and
  :func:`selective_curve` gives accuracy against coverage for every such choice;
* :func:`consistency_confidence` gives any detector a raw confidence: how little its tips move when the mask is
  perturbed by mild real-mask flaws (:mod:`tooltipnet.sim.flaws`). The SVD baseline has no confidence of its own;
* :func:`check_confidence` says how far a detector's confidence holds on labelled frames (ECE, Brier,
  AUROC), for ``tooltipnet evaluate``'s report.

Shapes: ``N`` frames, 2 tips; raw confidences ``(N, 2)`` or flat ``(M,)``; hits boolean of the same shape.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse
from tooltipnet.prediction import LOW_CONFIDENCE, OK, TipPrediction

CALIBRATION_FORMAT = "tooltipnet-calibration/1"
_EPS = 1e-6


# ---------------------------------------------------------------------------------------------------------------
# Fitting


def isotonic_fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Non-decreasing least-squares fit of ``y`` (M,) on ``x`` (M,) by pool-adjacent-violators.

    Returns knots ``(xs, ys)``: each pooled block gives its first and last ``x`` with the block's mean ``y``, so
    the fit is flat across a block and linear between neighbouring blocks (flat beyond the ends).
    """
    order = np.argsort(x, kind="stable")
    xs, ys = np.asarray(x, float)[order], np.asarray(y, float)[order]
    # Ties in x share one value: pool them first.
    ux, start = np.unique(xs, return_index=True)
    counts = np.diff(np.r_[start, xs.size])
    sums_y = np.add.reduceat(ys, start)
    blocks: list[list[float]] = []  # [n, sum_y, x_first, x_last]
    for n, sy, xv in zip(counts, sums_y, ux):
        blocks.append([float(n), float(sy), float(xv), float(xv)])
        while len(blocks) > 1 and blocks[-2][1] / blocks[-2][0] > blocks[-1][1] / blocks[-1][0]:
            n2, y2, _, x_last = blocks.pop()
            blocks[-1][0] += n2
            blocks[-1][1] += y2
            blocks[-1][3] = x_last
    knots_x, knots_y = [], []
    for n, sy, x_first, x_last in blocks:
        for xv in ((x_first,) if x_first == x_last else (x_first, x_last)):
            knots_x.append(xv)
            knots_y.append(sy / n)
    return np.array(knots_x), np.array(knots_y)


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, float), _EPS, 1 - _EPS)
    return np.log(p / (1 - p))


@dataclass
class Calibrator:
    """A monotone map from raw confidence to the probability of a hit.

    ``method`` ``"isotonic"`` uses the knots ``xs``/``ys``; ``"platt"`` uses ``P = 1 / (1 + exp(-(a logit(raw) +
    b)))``. ``n`` is the number of samples it was fitted on and ``base_rate`` their share of hits."""

    method: str
    xs: list[float] = field(default_factory=list)
    ys: list[float] = field(default_factory=list)
    a: float = 1.0
    b: float = 0.0
    n: int = 0
    base_rate: float = float("nan")

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw, float)
        out = np.full(raw.shape, np.nan)
        ok = np.isfinite(raw)
        if self.method == "isotonic":
            if self.xs:
                out[ok] = np.interp(raw[ok], self.xs, self.ys)
            else:
                out[ok] = self.base_rate
        elif self.method == "platt":
            out[ok] = logistic(self.a * _logit(raw[ok]) + self.b)
        else:
            raise InputError(f"calibration: unknown method {self.method!r}")
        return out

    def to_dict(self) -> dict:
        return {"method": self.method, "xs": [float(v) for v in self.xs], "ys": [float(v) for v in self.ys],
                "a": float(self.a), "b": float(self.b), "n": int(self.n), "base_rate": float(self.base_rate)}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibrator":
        return cls(str(d["method"]), [float(v) for v in d.get("xs", [])], [float(v) for v in d.get("ys", [])],
                   float(d.get("a", 1.0)), float(d.get("b", 0.0)), int(d.get("n", 0)),
                   float(d.get("base_rate", float("nan"))))


def fit_calibrator(raw: np.ndarray, hit: np.ndarray, method: str = "isotonic") -> Calibrator:
    """Fit ``P(hit | raw)`` on held-out samples: ``raw`` (M,) finite raw confidences, ``hit`` (M,) booleans.
    Samples with a non-finite raw value are left out. Isotonic knots are kept off 0 and 1 by half a sample, so a
    block of all hits still says "very likely", not "certain"."""
    raw = np.asarray(raw, float).ravel()
    hit = np.asarray(hit, bool).ravel()
    if raw.shape != hit.shape:
        raise InputError(f"calibration: raw {raw.shape} and hit {hit.shape} differ in shape")
    keep = np.isfinite(raw)
    raw, hit = raw[keep], hit[keep]
    if raw.size == 0:
        raise InputError("calibration: no sample with a finite raw confidence to fit on")
    base = float(hit.mean())
    if method == "isotonic":
        xs, ys = isotonic_fit(raw, hit.astype(float))
        margin = 0.5 / (raw.size + 1)
        ys = np.clip(ys, margin, 1 - margin)
        return Calibrator("isotonic", xs.tolist(), ys.tolist(), n=int(raw.size), base_rate=base)
    if method == "platt":
        a, b = logistic_fit(_logit(raw), hit)
        return Calibrator("platt", a=a, b=b, n=int(raw.size), base_rate=base)
    raise InputError(f"calibration: method must be 'isotonic' or 'platt', not {method!r}")


def logistic_fit(z: np.ndarray, hit: np.ndarray) -> tuple:
    """``(a, b)`` of ``P(hit) = 1 / (1 + exp(-(a z + b)))`` by maximum likelihood on ``z`` (M,), ``hit`` (M,);
    for ``z`` (M, K), ``a`` is a list of K weights of ``z @ a``."""
    from scipy.optimize import minimize

    z = np.asarray(z, float)
    features = z.reshape(len(z), -1)
    hit = np.asarray(hit, bool).ravel()
    # Platt's targets: (hits + 1) / (n + 2) rather than 0/1, so a separable set does not run to infinity.
    n_pos, n_neg = hit.sum(), (~hit).sum()
    target = np.where(hit, (n_pos + 1) / (n_pos + 2), 1 / (n_neg + 2))

    def loss(params):
        p = np.clip(logistic(features @ params[:-1] + params[-1]), _EPS, 1 - _EPS)
        return -np.mean(target * np.log(p) + (1 - target) * np.log(1 - p))

    res = minimize(loss, x0=np.r_[np.ones(features.shape[1]), 0.0], method="L-BFGS-B")
    a = float(res.x[0]) if z.ndim == 1 else [float(v) for v in res.x[:-1]]
    return a, float(res.x[-1])


def logistic(s: np.ndarray) -> np.ndarray:
    from scipy.special import expit  # no overflow far out on either side

    return expit(np.asarray(s, float))


# ---------------------------------------------------------------------------------------------------------------
# What counts as a hit


def tip_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-tip distance (N, 2) in pixels, under the pairing that gives the smaller frame RMSE (the gripper label
    cannot tell the jaws apart); NaN where the frame has no answer. Tip k is the k-th *predicted* tip."""
    pred = np.asarray(pred, float).reshape(-1, 2, 2)
    true = np.asarray(true, float).reshape(-1, 2, 2)
    direct = np.linalg.norm(pred - true, axis=-1)
    swapped = np.linalg.norm(pred - true[:, ::-1], axis=-1)
    use_swap = np.sum(swapped**2, axis=1) < np.sum(direct**2, axis=1)
    errors = np.where(use_swap[:, None], swapped, direct)
    errors[~np.isfinite(pred).all(axis=(1, 2))] = np.nan
    return errors


def tip_hits(pred: np.ndarray, true: np.ndarray, threshold_px: float = DEFAULT_THRESHOLD_PX) -> np.ndarray:
    """(N, 2) booleans: each predicted tip within ``threshold_px`` of its true tip; no answer is a miss."""
    errors = tip_errors(pred, true)
    return np.nan_to_num(errors, nan=np.inf) < threshold_px


def frame_hits(pred: np.ndarray, true: np.ndarray, threshold_px: float = DEFAULT_THRESHOLD_PX) -> np.ndarray:
    """(N,) booleans: frame RMSE (best pairing) below ``threshold_px``, the paper's accuracy criterion."""
    rmse = frame_rmse(np.asarray(pred, float).reshape(-1, 2, 2), np.asarray(true, float).reshape(-1, 2, 2))
    return np.nan_to_num(rmse, nan=np.inf) < threshold_px


def frame_raw_confidence(raw_tips: np.ndarray) -> np.ndarray:
    """A frame is only as sure as its less sure tip: ``min`` over the two raw tip confidences, (N, 2) -> (N,)."""
    return np.min(np.asarray(raw_tips, float).reshape(-1, 2), axis=1)


# ---------------------------------------------------------------------------------------------------------------
# Measures of calibration


@dataclass
class ReliabilityBins:
    """Equal-width confidence bins: ``edges`` (B+1,), per bin ``count`` (B,), mean ``confidence`` (B,) and share
    of hits ``accuracy`` (B,) (NaN in empty bins)."""

    edges: np.ndarray
    count: np.ndarray
    confidence: np.ndarray
    accuracy: np.ndarray


def reliability_bins(prob: np.ndarray, hit: np.ndarray, n_bins: int = 10) -> ReliabilityBins:
    prob = np.asarray(prob, float).ravel()
    hit = np.asarray(hit, bool).ravel()
    keep = np.isfinite(prob)
    prob, hit = prob[keep], hit[keep]
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    index = np.clip(np.digitize(prob, edges[1:-1], right=False), 0, n_bins - 1)
    count = np.bincount(index, minlength=n_bins).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        confidence = np.bincount(index, weights=prob, minlength=n_bins) / count
        accuracy = np.bincount(index, weights=hit.astype(float), minlength=n_bins) / count
    return ReliabilityBins(edges, count.astype(int), confidence, accuracy)


def expected_calibration_error(prob: np.ndarray, hit: np.ndarray, n_bins: int = 10) -> float:
    """ECE: the count-weighted mean gap ``|accuracy - confidence|`` over equal-width bins (0 = calibrated)."""
    bins = reliability_bins(prob, hit, n_bins)
    total = bins.count.sum()
    if total == 0:
        return float("nan")
    filled = bins.count > 0
    return float(np.sum(bins.count[filled] * np.abs(bins.accuracy[filled] - bins.confidence[filled])) / total)


def brier_score(prob: np.ndarray, hit: np.ndarray) -> float:
    prob = np.asarray(prob, float).ravel()
    hit = np.asarray(hit, bool).ravel()
    keep = np.isfinite(prob)
    return float(np.mean((prob[keep] - hit[keep]) ** 2)) if keep.any() else float("nan")


def plot_reliability(path: str | Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], n_bins: int = 10,
                     title: str = "Reliability of tip confidence") -> Path:
    """Write a reliability diagram PNG: for each named ``(prob, hit)`` pair, the share of hits per confidence bin
    against the bin's mean confidence (the diagonal is perfect calibration), ECE in the legend, and below it the
    number of samples per bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tooltipnet.io.atomic import atomic_path

    fig, (ax, ax_n) = plt.subplots(2, 1, figsize=(5.2, 6.2), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect")
    width = 1.0 / n_bins / (len(curves) + 1)
    for k, (name, (prob, hit)) in enumerate(curves.items()):
        bins = reliability_bins(prob, hit, n_bins)
        filled = bins.count > 0
        ece = expected_calibration_error(prob, hit, n_bins)
        ax.plot(bins.confidence[filled], bins.accuracy[filled], marker="o", lw=1.5, label=f"{name} (ECE {ece:.3f})")
        ax_n.bar(bins.edges[:-1] + (k + 0.5) * width, bins.count, width=width, label=name)
    ax.set_ylabel("share within the threshold")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    ax_n.set_xlabel("confidence")
    ax_n.set_ylabel("samples")
    ax_n.set_yscale("symlog")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------------------------
# A calibration beside a checkpoint


@dataclass
class TipCalibration:
    """Per-tip and per-frame calibration of one detector's raw confidence, for hits within ``threshold_px``.
    ``source`` names what was fitted (detector, dataset); ``metrics`` keeps ECE/Brier measured when fitting."""

    tip: Calibrator
    frame: Calibrator
    threshold_px: float = DEFAULT_THRESHOLD_PX
    source: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "threshold_px": float(self.threshold_px), "tip": self.tip.to_dict(),
                "frame": self.frame.to_dict(), "source": self.source, "metrics": self.metrics}

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "TipCalibration":
        if d.get("format") != CALIBRATION_FORMAT:
            raise InputError(f"{where}: not a tooltipnet calibration (format {d.get('format')!r}, "
                             f"expected {CALIBRATION_FORMAT!r})")
        try:
            return cls(Calibrator.from_dict(d["tip"]), Calibrator.from_dict(d["frame"]), float(d["threshold_px"]),
                       dict(d.get("source", {})), dict(d.get("metrics", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: malformed calibration ({exc})") from None

    def save(self, path: str | Path) -> Path:
        from tooltipnet.io.atomic import write_text_atomic

        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TipCalibration":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(d, str(path))


#: The calibrations a model can carry beside its weights, by the masks they were fitted on. ``flawed`` (masks with
#: the flaws of SAM 2 output, :mod:`tooltipnet.sim.flaws`) is the default and keeps the plain file name; ``clean``
#: (rendered or hand-labelled masks) is ``<stem>.calibration-clean.json``. Fitted on one kind and used on the
#: other, the confidence is off by about 0.09 (docs/benchmarks.md, "A second calibration, for clean masks").
CALIBRATION_KINDS: tuple[str, ...] = ("flawed", "clean")
DEFAULT_CALIBRATION = "flawed"
_CHOOSE_CALIBRATION = f"choose {' or '.join(CALIBRATION_KINDS)}, or give a calibration .json file"


def calibration_path(checkpoint: str | Path, kind: str = DEFAULT_CALIBRATION) -> Path:
    """Where a calibration of a checkpoint lives: ``best.ckpt`` -> ``best.calibration.json`` beside it (``kind``
    ``clean``: ``best.calibration-clean.json``); an exported folder keeps it beside its weights
    (``DIR/model.calibration.json``)."""
    from tooltipnet.models.weights import WEIGHTS_NAME

    if kind not in CALIBRATION_KINDS:
        raise InputError(f"calibration {kind!r}: {_CHOOSE_CALIBRATION}")
    checkpoint = Path(checkpoint)
    if checkpoint.is_dir():
        checkpoint = checkpoint / WEIGHTS_NAME
    suffix = "" if kind == DEFAULT_CALIBRATION else f"-{kind}"
    return checkpoint.with_name(f"{checkpoint.stem}.calibration{suffix}.json")


def resolve_calibration(checkpoint: str | Path, choice: str | Path | None) -> Path | None:
    """The calibration file a user's ``choice`` names for ``checkpoint``: None -> the default kind's file if it
    exists (else None: raw confidences); a kind (:data:`CALIBRATION_KINDS`) -> its file beside the weights, which
    must exist; anything else -> a calibration ``.json`` of the user's own (``tooltipnet calibrate-confidence
    --out``)."""
    if choice is None:
        path = calibration_path(checkpoint)
        return path if path.is_file() else None
    if str(choice) in CALIBRATION_KINDS:
        path = calibration_path(checkpoint, str(choice))
        if not path.is_file():
            raise InputError(f"--calibration {choice}: {path} does not exist; fit it with 'tooltipnet "
                             f"calibrate-confidence --checkpoint {checkpoint} --dataset HELD_OUT --out {path}'")
        return path
    path = Path(choice)
    if path.suffix.lower() != ".json":
        raise InputError(f"--calibration {choice}: {_CHOOSE_CALIBRATION}")
    if not path.is_file():
        raise InputError(f"--calibration {choice}: no such file")
    return path


def fit_tip_calibration(raw_tips: np.ndarray, pred: np.ndarray, true: np.ndarray,
                        threshold_px: float = DEFAULT_THRESHOLD_PX, method: str = "isotonic",
                        source: dict | None = None) -> TipCalibration:
    """Fit both maps on held-out frames: raw tip confidences ``(N, 2)``, predicted and true tips ``(N, 2, 2)``.
    Frames without an answer are left out of the fit (they carry no confidence to calibrate)."""
    raw_tips = np.asarray(raw_tips, float).reshape(-1, 2)
    pred = np.asarray(pred, float).reshape(-1, 2, 2)
    answered = np.isfinite(pred).all(axis=(1, 2)) & np.isfinite(raw_tips).all(axis=1)
    if not answered.any():
        raise InputError("calibration: no answered frame with a raw confidence to fit on")
    t_hit = tip_hits(pred, true, threshold_px)[answered]
    f_hit = frame_hits(pred, true, threshold_px)[answered]
    tip = fit_calibrator(raw_tips[answered].ravel(), t_hit.ravel(), method)
    frame = fit_calibrator(frame_raw_confidence(raw_tips[answered]), f_hit, method)
    metrics = {
        "n_frames": int(answered.sum()),
        "fit_tip_ece_raw": expected_calibration_error(raw_tips[answered].ravel(), t_hit.ravel()),
        "fit_tip_ece": expected_calibration_error(tip(raw_tips[answered].ravel()), t_hit.ravel()),
        "fit_frame_ece": expected_calibration_error(frame(frame_raw_confidence(raw_tips[answered])), f_hit),
    }
    return TipCalibration(tip, frame, threshold_px, dict(source or {}), metrics)


def calibrate_prediction(prediction: TipPrediction, calibration: TipCalibration,
                         min_frame_confidence: float | None = None) -> TipPrediction:
    """The same answer with calibrated tip confidences; with ``min_frame_confidence``, an answer whose frame
    confidence falls below it becomes "no tip" with status ``low_confidence``."""
    if not prediction.answered:
        return prediction
    conf = calibration.tip(prediction.confidence)
    if min_frame_confidence is not None:
        frame_conf = float(calibration.frame(frame_raw_confidence(prediction.confidence[None]))[0])
        if not np.isfinite(frame_conf) or frame_conf < min_frame_confidence:
            return TipPrediction.no_answer(LOW_CONFIDENCE, prediction.instance_id)
    return TipPrediction(prediction.tips.copy(), conf, prediction.status, prediction.instance_id)


@dataclass
class SelectiveCurve:
    """Answering only frames with confidence >= each ``threshold`` (T,): the ``coverage`` (share of all frames
    answered), ``accuracy_answered`` (share of answered frames that hit) and ``accuracy_all`` (hits over all
    frames, unanswered counting as misses, as :func:`tooltipnet.eval.metrics.summarize` counts them)."""

    threshold: np.ndarray
    coverage: np.ndarray
    accuracy_answered: np.ndarray
    accuracy_all: np.ndarray


def selective_curve(frame_conf: np.ndarray, rmse: np.ndarray, threshold_px: float = DEFAULT_THRESHOLD_PX,
                    thresholds: np.ndarray | None = None) -> SelectiveCurve:
    """Accuracy against coverage as the confidence needed to answer rises. ``frame_conf`` (N,) (NaN: the
    detector gave no answer), ``rmse`` (N,) per-frame RMSE (NaN: no answer)."""
    frame_conf = np.asarray(frame_conf, float).ravel()
    rmse = np.asarray(rmse, float).ravel()
    thresholds = np.linspace(0, 1, 21) if thresholds is None else np.asarray(thresholds, float)
    hit = np.nan_to_num(rmse, nan=np.inf) < threshold_px
    n = max(1, rmse.size)
    cov, acc_a, acc_all = [], [], []
    for t in thresholds:
        answer = np.isfinite(frame_conf) & np.isfinite(rmse) & (np.nan_to_num(frame_conf, nan=-1) >= t)
        cov.append(answer.sum() / n)
        acc_a.append(hit[answer].mean() if answer.any() else np.nan)
        acc_all.append((hit & answer).sum() / n)
    return SelectiveCurve(thresholds, np.array(cov), np.array(acc_a), np.array(acc_all))


@dataclass
class HeldOutCalibration:
    """A calibration measured on frames it was not fitted on: over the answered frames, each tip's hit, raw and
    calibrated confidence ``(M,)`` (two per frame), each frame's ``(F,)``; and the selective curve over all frames
    (unanswered ones never answer)."""

    tip_hit: np.ndarray
    tip_raw: np.ndarray
    tip_calibrated: np.ndarray
    frame_hit: np.ndarray
    frame_raw: np.ndarray
    frame_calibrated: np.ndarray
    selective: SelectiveCurve

    def metrics(self) -> dict:
        """AUROC of the raw confidence and ECE raw / calibrated, per tip and per frame."""
        return {
            "tip_auroc": auroc(self.tip_raw, self.tip_hit), "frame_auroc": auroc(self.frame_raw, self.frame_hit),
            "tip_ece_raw": expected_calibration_error(self.tip_raw, self.tip_hit),
            "tip_ece_calibrated": expected_calibration_error(self.tip_calibrated, self.tip_hit),
            "frame_ece_raw": expected_calibration_error(self.frame_raw, self.frame_hit),
            "frame_ece_calibrated": expected_calibration_error(self.frame_calibrated, self.frame_hit),
        }


def measure_calibration(calibration: TipCalibration, raw_tips: np.ndarray, pred: np.ndarray, true: np.ndarray,
                        answered: np.ndarray | None = None, thresholds: np.ndarray | None = None
                        ) -> HeldOutCalibration:
    """Measure ``calibration`` on held-out frames: raw tip confidences ``(N, 2)``, predicted and true tips
    ``(N, 2, 2)``; ``answered`` ``(N,)`` says which frames count (default: finite tips); ``thresholds`` of the
    selective curve (default: :func:`selective_curve`'s)."""
    raw_tips = np.asarray(raw_tips, float).reshape(-1, 2)
    pred = np.asarray(pred, float).reshape(-1, 2, 2)
    true = np.asarray(true, float).reshape(-1, 2, 2)
    if answered is None:
        answered = np.isfinite(pred).all(axis=(1, 2))
    threshold = calibration.threshold_px
    tip_hit = tip_hits(pred, true, threshold)[answered].ravel()
    frame_hit = frame_hits(pred, true, threshold)[answered]
    tip_raw, frame_raw = raw_tips[answered].ravel(), frame_raw_confidence(raw_tips[answered])
    frame_calibrated = calibration.frame(frame_raw)
    frame_conf = np.full(len(pred), np.nan)
    frame_conf[answered] = frame_calibrated
    curve = selective_curve(frame_conf, frame_rmse(pred, true), threshold, thresholds)
    return HeldOutCalibration(tip_hit, tip_raw, calibration.tip(tip_raw), frame_hit, frame_raw, frame_calibrated,
                              curve)


# ---------------------------------------------------------------------------------------------------------------
# A raw confidence for detectors that have none


def consistency_confidence(detector: Callable[[np.ndarray], TipPrediction], labels: np.ndarray,
                           prediction: TipPrediction | None = None, n_perturbations: int = 4, seed: int = 0,
                           strength: float = 0.35, scale_px: float = 3.0) -> TipPrediction:
    """``detector``'s answer on ``labels`` (H, W) with a raw confidence per tip from its stability: the mask is
    perturbed ``n_perturbations`` times by mild real-mask flaws (:func:`tooltipnet.sim.flaws.make_realistic` at
    ``strength``, seeded so the result repeats), the detector runs on each, and a tip that moves by a root-mean-
    square ``d`` pixels (best pairing; a perturbation with no answer counts as ``4 scale_px``) gets
    ``1 / (1 + (d / scale_px) ** 2)``. A tip the mask pins down stays put; one guessed from a ragged or clipped
    gripper moves. The detector's own answer, status and tips are kept; only its confidence is replaced."""
    from tooltipnet.sim.flaws import make_realistic

    base = prediction if prediction is not None else detector(labels)
    if not base.answered:
        return base
    rng = np.random.default_rng(seed)
    moves = []
    for _ in range(n_perturbations):
        other = detector(make_realistic(labels, rng, strength))
        if not other.answered:
            moves.append(np.full(2, 4.0 * scale_px))
            continue
        moves.append(tip_errors(base.tips[None], other.tips[None])[0])
    moves = np.array(moves)  # (n, 2): how far each base tip's partner moved
    d = np.sqrt(np.mean(moves**2, axis=0))
    conf = 1.0 / (1.0 + (d / scale_px) ** 2)
    return TipPrediction(base.tips.copy(), conf, base.status if base.status else OK, base.instance_id)


def svd_shape_confidence(labels: np.ndarray, prediction: TipPrediction | None = None) -> TipPrediction:
    """The SVD baseline's answer on ``labels`` (H, W) with a raw confidence per tip from the shape of the jaw it
    came from. The method fails when it cannot split the gripper into two jaws (the paper's observation), and
    then its "jaws" are stubby or lopsided halves; so tip k gets ``(1 - exp(-(e_k - 1) / 1.5)) * sqrt(b)``, with
    ``e_k`` the elongation of jaw k (square root of the ratio of its principal variances) and ``b`` the smaller
    jaw's pixel count over the larger's. On 600 realistic masks the frame hit rate ran from 0.06 in the stubbiest
    quarter of jaws to 0.59 in the most elongated, and from 0.11 to 0.50 from the most lopsided quarter to the
    most even."""
    from tooltipnet.baseline.svd import detect_tips_svd, split_jaws
    from tooltipnet.labels import Part

    base = prediction if prediction is not None else detect_tips_svd(labels)
    if not base.answered:
        return base
    split = split_jaws(np.asarray(labels) == Part.GRIPPER)
    sizes = np.array([len(j) for j in split.jaws], float)
    balance = float(sizes.min() / sizes.max()) if sizes.max() > 0 else 0.0
    conf = []
    for jaw in split.jaws:
        centred = jaw - jaw.mean(axis=0)
        values = np.linalg.eigvalsh(centred.T @ centred / max(len(jaw), 1))
        elongation = float(np.sqrt(max(values[1], 1e-9) / max(values[0], 1e-9)))
        conf.append((1.0 - np.exp(-(elongation - 1.0) / 1.5)) * np.sqrt(balance))
    return TipPrediction(base.tips.copy(), np.array(conf), base.status, base.instance_id)


def auroc(score: np.ndarray, hit: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for telling hits from misses (0.5 = no better than chance), by the
    rank-sum formula with ties shared; NaN scores are left out."""
    from scipy.stats import rankdata

    score = np.asarray(score, float).ravel()
    hit = np.asarray(hit, bool).ravel()
    keep = np.isfinite(score)
    score, hit = score[keep], hit[keep]
    n_pos, n_neg = int(hit.sum()), int((~hit).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[hit].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# ---------------------------------------------------------------------------------------------------------------
# A detector's confidence checked on labelled frames (``tooltipnet evaluate``)


@dataclass
class ConfidenceCheck:
    """Whether a detector's per-tip confidence says the chance of a hit on one set of frames: over the ``n_tips``
    answered tips that carry a confidence, their ``mean_confidence`` against the share of them that hit
    (``hit_rate``; equal for a calibrated detector), ECE and Brier score, and how well the confidence ranks hits
    above misses per tip and per frame (AUROC; a frame is as sure as its less sure tip). ``tip_confidence`` and
    ``tip_hit`` (``(n_tips,)``) are what the figures draw."""

    n_tips: int
    mean_confidence: float
    hit_rate: float
    ece: float
    brier: float
    tip_auroc: float
    frame_auroc: float
    tip_confidence: np.ndarray
    tip_hit: np.ndarray

    def to_dict(self) -> dict:
        return {"n_tips": self.n_tips, "mean_confidence": self.mean_confidence, "hit_rate": self.hit_rate,
                "ece": self.ece, "brier": self.brier, "tip_auroc": self.tip_auroc, "frame_auroc": self.frame_auroc}


def check_confidence(confidence: np.ndarray, pred: np.ndarray, true: np.ndarray,
                     threshold_px: float = DEFAULT_THRESHOLD_PX) -> ConfidenceCheck | None:
    """:class:`ConfidenceCheck` of per-tip ``confidence`` ``(N, 2)`` for predicted and true tips ``(N, 2, 2)``;
    a hit is a tip within ``threshold_px`` of its true tip (best pairing). Frames without an answer, and tips
    without a confidence, are left out (coverage is the report's own column); None where no tip is left."""
    confidence = np.asarray(confidence, float).reshape(-1, 2)
    pred = np.asarray(pred, float).reshape(-1, 2, 2)
    true = np.asarray(true, float).reshape(-1, 2, 2)
    answered = np.isfinite(pred).all(axis=(1, 2))
    tip_ok = answered[:, None] & np.isfinite(confidence)
    if not tip_ok.any():
        return None
    hits = tip_hits(pred, true, threshold_px)
    conf, hit = confidence[tip_ok], hits[tip_ok]
    frame_ok = tip_ok.all(axis=1)
    frame_auc = (auroc(frame_raw_confidence(confidence[frame_ok]), frame_hits(pred, true, threshold_px)[frame_ok])
                 if frame_ok.any() else float("nan"))
    return ConfidenceCheck(int(conf.size), float(conf.mean()), float(hit.mean()),
                           expected_calibration_error(conf, hit), brier_score(conf, hit), auroc(conf, hit),
                           frame_auc, conf, hit)
