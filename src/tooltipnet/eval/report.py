"""Evaluate tip detectors on ground truth and write the report: the paper's Table 1 (methods x datasets, RMSE and
accuracy, with coverage beside accuracy) in Markdown and JSON, a PCK plot, contact sheets of the worst frames, and
for each method that gives a confidence how far it holds on these frames (:func:`.calibration.check_confidence`, a
reliability plot).

A *method* is anything ``Callable[[np.ndarray], TipPrediction]`` (a label map (H, W) in, two tips out): the SVD
baseline (``"svd"``), a ToolTipNet checkpoint (:func:`tooltipnet_method`), or your own function. Predictions
already made can be given instead, as a :class:`~tooltipnet.io.keypoints.Keypoints` or a keypoint file.

Which frames count (the metrics themselves are :mod:`tooltipnet.eval.metrics`):

* Input that cannot be used - an unreadable mask, a mask whose size differs from its annotation, a mask with no
  gripper, a frame without true tips - is *skipped* for every method alike, named with its file and frame in the
  report; the figures are over the frames that remain.
* A method that gives no answer on a usable frame (status ``no_wrist``, a crash, a frame missing from or
  non-numeric in a predictions file) scores a *miss*: it lowers accuracy and coverage, never the RMSE mean. A
  predictions file therefore cannot improve its score by leaving hard frames out.
* ``strict=True`` stops at the first such problem with an :class:`~tooltipnet.errors.InputError` instead.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence, Union

import numpy as np

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.eval.calibration import ConfidenceCheck, check_confidence
from tooltipnet.eval.depth import DEPTH_LABELS, depth_class, frame_depth, tip_depths
from tooltipnet.eval.metrics import (
    DEFAULT_THRESHOLD_PX,
    PCK_THRESHOLDS_PX,
    Summary,
    best_pairing,
    frame_rmse,
    pck,
    summarize,
)
from tooltipnet.eval.truth import GroundTruth, load_dataset_dir
from tooltipnet.io.keypoints import FrameIssue, Keypoints, frame_key, read_keypoints
from tooltipnet.labels import Part
from tooltipnet.prediction import TipPrediction

Method = Callable[[np.ndarray], TipPrediction]
Predictions = Union[Keypoints, str, Path]
MethodLike = Union[Method, str, Keypoints, Path, Mapping[str, Predictions]]

#: Status of a frame a method could not answer because of the evaluation, not the method.
MISSING = "missing_prediction"
FAILED = "method_failed"


def builtin_methods() -> dict[str, Method]:
    """Methods known by name."""
    from tooltipnet.baseline.svd import detect_tips_svd

    return {"svd": detect_tips_svd}


def tooltipnet_method(checkpoint: str | Path, device: str = "cpu", calibration: str | Path | None = None) -> Method:
    """ToolTipNet from a checkpoint, as a method (imported lazily: torch is heavy and optional here), its network
    on ``device`` (``TipDetector.to``), its confidence calibrated by ``calibration`` (``TipDetector.from_checkpoint``:
    None for the default one beside the weights, ``"clean"``, or a calibration ``.json``)."""
    path = Path(checkpoint)
    try:
        from tooltipnet.models.detector import TipDetector
    except ImportError as exc:
        raise InputError(f"--checkpoint {path}: the ToolTipNet detector cannot be loaded ({exc})") from None
    return TipDetector.from_checkpoint(path, device=device, calibration=calibration)


# ---------------------------------------------------------------------------------------------------- results


@dataclass
class Cell:
    """One method on one dataset. Per frame: ``frames`` (N,), ``true``/``pred`` (N, 2, 2), ``status`` (N,),
    ``rmse`` (N,) with the best pairing, ``rmse_identity`` (N,) where the data has jaw identity (else None)."""

    dataset: str
    method: str
    frames: list[str]
    true: np.ndarray
    pred: np.ndarray
    status: list[str]
    threshold_px: float
    identity: bool
    issues: list[FrameIssue] = field(default_factory=list)
    ms_per_frame: float | None = None
    #: Per frame (N,), True where the annotation calls every tip visible; None where it has no such flags.
    all_visible: np.ndarray | None = None
    #: Per frame (N,), the signed depth of its less plainly shown true tip in the mask (:mod:`.depth`); None where
    #: the evaluation did not measure it.
    tip_depth: np.ndarray | None = None
    #: Per frame (N, 2), the confidence the method gave each predicted tip (NaN where it gave none).
    confidence: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.frames)
        if self.all_visible is not None:
            self.all_visible = np.asarray(self.all_visible, dtype=bool).reshape(n)
        if self.tip_depth is not None:
            self.tip_depth = np.asarray(self.tip_depth, dtype=np.float64).reshape(n)
        if self.confidence is not None:
            self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(n, 2)
        self.true = np.asarray(self.true, dtype=np.float64).reshape(n, 2, 2)
        self.pred = np.asarray(self.pred, dtype=np.float64).reshape(n, 2, 2)
        self.rmse = frame_rmse(self.pred, self.true) if n else np.zeros(0)
        self.rmse_identity = frame_rmse(self.pred, self.true, "identity") if (self.identity and n) else (
            np.zeros(0) if self.identity else None)
        self.swapped = best_pairing(self.pred, self.true) if n else np.zeros(0, bool)
        self._confidence_check = (None if self.confidence is None else
                                  check_confidence(self.confidence, self.pred, self.true, self.threshold_px))

    @property
    def summary(self) -> Summary:
        return summarize(self.rmse, self.threshold_px)

    @property
    def summary_identity(self) -> Summary | None:
        return None if self.rmse_identity is None else summarize(self.rmse_identity, self.threshold_px)

    def summary_by_visibility(self) -> tuple[Summary, Summary] | None:
        """Frames whose every tip the annotation calls visible, and frames with a hidden tip (behind a part, or
        past the border): no mask shows a hidden tip, so the two say what a method does on what it can see."""
        if self.all_visible is None:
            return None
        v = self.all_visible
        return summarize(self.rmse[v], self.threshold_px), summarize(self.rmse[~v], self.threshold_px)

    def summary_by_depth(self) -> list[tuple[str, Summary]] | None:
        """Per class of :data:`.depth.DEPTH_LABELS` that holds frames, their summary: how a method does on the tips
        the mask puts on its outline, on those it hides inside the silhouette, and on those a flaw cut off."""
        if self.tip_depth is None:
            return None
        classes = np.array([depth_class(d) for d in self.tip_depth])
        return [(label, summarize(self.rmse[classes == label], self.threshold_px))
                for label in DEPTH_LABELS if (classes == label).any()]

    def confidence_check(self) -> ConfidenceCheck | None:
        """How far the method's confidence can be trusted on these frames; None where it gave none (measured once,
        with the RMSE, since the Markdown, the JSON and the reliability plot all read it)."""
        return self._confidence_check

    def pck(self, identity: bool = False) -> np.ndarray:
        return pck(self.rmse_identity if identity else self.rmse, PCK_THRESHOLDS_PX)

    def worst(self, k: int) -> list[int]:
        """Rows of the k answered frames with the largest RMSE, worst first."""
        answered = np.flatnonzero(np.isfinite(self.rmse))
        return answered[np.argsort(-self.rmse[answered], kind="stable")][:k].tolist()

    def no_answer_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s, r in zip(self.status, self.rmse):
            if not np.isfinite(r):
                counts[s or "unknown"] = counts.get(s or "unknown", 0) + 1
        return counts


#: Decimal places of every float in ``report.json``.
JSON_DECIMALS = 6


def _num(x):
    if x is None:
        return None
    if isinstance(x, (float, np.floating)):
        # Six places, not four: scripts print these figures to three, and a share such as 696/995 = 0.699497, kept
        # as 0.6995, was then printed as 0.700 where the Markdown, from the unrounded share, says 0.699.
        return None if not math.isfinite(float(x)) else round(float(x), JSON_DECIMALS)
    if isinstance(x, np.ndarray):
        return [_num(v) for v in x.tolist()] if x.ndim else _num(x.item())
    if isinstance(x, (list, tuple)):
        return [_num(v) for v in x]
    if isinstance(x, dict):
        return {k: _num(v) for k, v in x.items()}
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "x"


def _f(x: float | None, digits: int) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


@dataclass
class Report:
    """Every (dataset, method) :class:`Cell`, and the frames each dataset skipped (input problems)."""

    datasets: list[str]
    methods: list[str]
    cells: dict[tuple[str, str], Cell]
    skipped: dict[str, list[FrameIssue]]
    sources: dict[str, str]
    threshold_px: float = DEFAULT_THRESHOLD_PX
    snapped_pixels: dict[str, int] = field(default_factory=dict)

    def cell(self, dataset: str, method: str) -> Cell | None:
        return self.cells.get((dataset, method))

    # -------------------------------------------------------------------------------------------- Markdown

    def table(self, identity: bool = False) -> list[str]:
        """Table 1 as Markdown lines: a row per method, RMSE / accuracy / coverage per dataset."""
        datasets = [d for d in self.datasets if not identity or any(
            c.rmse_identity is not None for (dd, _), c in self.cells.items() if dd == d)]
        if not datasets:
            return []
        head = ["Method"]
        for d in datasets:
            head += [f"{d} RMSE (px) ↓", f"{d} Accuracy ↑", f"{d} Coverage"]
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
        for m in self.methods:
            row = [m]
            for d in datasets:
                c = self.cell(d, m)
                s = None if c is None else (c.summary_identity if identity else c.summary)
                if s is None:
                    row += ["—", "—", "—"]
                else:
                    row += [_f(s.rmse_mean, 2), _f(s.accuracy, 3), _f(s.coverage, 3)]
            lines.append("| " + " | ".join(row) + " |")
        return lines

    def markdown(self, figures: Mapping[str, str] | None = None) -> str:
        t = self.threshold_px
        out = ["# Tip detection: evaluation", "",
               f"Laid out like Table 1 of the ToolTipNet paper. RMSE: mean per-frame tip RMSE (px) over answered "
               f"frames, best pairing of predicted to true tips. Accuracy: share of *all* evaluated frames with "
               f"RMSE < {t:g} px (no answer = miss). Coverage: share of frames answered.", ""]
        out += self.table(identity=False)
        ident = self.table(identity=True)
        if ident:
            out += ["", "Identity-aware (predicted tip k compared with true jaw k; a method that cannot tell the "
                    "jaws apart scores about chance here):", ""] + ident
        out += ["", "## Details", "",
                "| Dataset | Method | Frames | Answered | No answer (why) | Median RMSE (px) | ms / mask |",
                "|---|---|---:|---:|---|---:|---:|"]
        for d in self.datasets:
            for m in self.methods:
                c = self.cell(d, m)
                if c is None:
                    continue
                s = c.summary
                why = ", ".join(f"{k} {v}" for k, v in sorted(c.no_answer_counts().items())) or "0"
                ms = _f(c.ms_per_frame, 2) if c.ms_per_frame is not None else "—"
                out.append(f"| {d} | {m} | {s.n_frames} | {s.n_answered} | {why} | {_f(s.rmse_median, 2)} | {ms} |")
        by_vis = [(d, m, c.summary_by_visibility()) for d in self.datasets for m in self.methods
                  if (c := self.cell(d, m)) is not None and c.all_visible is not None]
        if by_vis:
            out += ["", "## By tip visibility", "",
                    "Frames whose tips the annotation calls visible (COCO v = 2) and frames with a tip hidden behind "
                    "a part or past the border (v = 1), which no mask shows.", "",
                    "| Dataset | Method | Tips visible: frames | RMSE (px) | Accuracy | A tip hidden: frames | RMSE (px) "
                    "| Accuracy |", "|---|---|---:|---:|---:|---:|---:|---:|"]
            for d, m, (vis, hid) in by_vis:
                out.append(f"| {d} | {m} | {vis.n_frames} | {_f(vis.rmse_mean, 2)} | {_f(vis.accuracy, 3)} | "
                           f"{hid.n_frames} | {_f(hid.rmse_mean, 2)} | {_f(hid.accuracy, 3)} |")
        by_depth = [(d, m, c.summary_by_depth()) for d in self.datasets for m in self.methods
                    if (c := self.cell(d, m)) is not None and c.tip_depth is not None]
        if by_depth:
            labels = [k for k in DEPTH_LABELS if any(k in dict(rows) for _, _, rows in by_depth)]
            out += ["", "## By how plainly the mask shows the tips", "",
                    "Frames by the depth of their less plainly shown true tip inside the instrument's silhouette, in "
                    "gripper radii r: on the outline, inside (a jaw pointing at or away from the camera puts its tip "
                    "where no edge marks it), off the mask (a flaw cut it off), or past the image's border. "
                    "Frames / RMSE (px) / accuracy.",
                    "", "| Dataset | Method | " + " | ".join(labels) + " |", "|---|---|" + "---:|" * len(labels)]
            for d, m, rows in by_depth:
                got = dict(rows)
                cells = [f"{got[k].n_frames} / {_f(got[k].rmse_mean, 2)} / {_f(got[k].accuracy, 3)}" if k in got
                         else "0" for k in labels]
                out.append(f"| {d} | {m} | " + " | ".join(cells) + " |")
        checks = [(d, m, k) for d in self.datasets for m in self.methods
                  if (c := self.cell(d, m)) is not None and (k := c.confidence_check()) is not None]
        if checks:
            out += ["", "## Confidence", "",
                    f"Whether each method's confidence is the chance that a tip lies within {t:g} px of the truth on "
                    f"these frames: over the answered tips that carry one, the mean confidence against the share "
                    f"that hit (equal for a calibrated method), ECE (0 = calibrated) and Brier score, and AUROC "
                    f"(how well it ranks hits above misses, 0.5 = chance) per tip and per frame (a frame is as sure "
                    f"as its less sure tip).", "",
                    "| Dataset | Method | Tips | Mean confidence | Share within | ECE ↓ | Brier ↓ | Tip AUROC ↑ "
                    "| Frame AUROC ↑ |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
            for d, m, k in checks:
                out.append(f"| {d} | {m} | {k.n_tips} | {_f(k.mean_confidence, 3)} | {_f(k.hit_rate, 3)} | "
                           f"{_f(k.ece, 3)} | {_f(k.brier, 3)} | {_f(k.tip_auroc, 3)} | {_f(k.frame_auroc, 3)} |")
        out += ["", "## Skipped and problem frames", ""]
        any_issue = False
        for d in self.datasets:
            skipped = self.skipped.get(d, [])
            if skipped:
                any_issue = True
                out.append(f"- **{d}**: {len(skipped)} frame(s) skipped for every method:")
                out += [f"  - {i}" for i in skipped[:20]]
                if len(skipped) > 20:
                    out.append(f"  - … and {len(skipped) - 20} more (report.json lists all)")
            if self.snapped_pixels.get(d):
                out.append(f"- **{d}**: {self.snapped_pixels[d]} mask pixels snapped to the nearest palette colour "
                           f"(lossy files)")
            for m in self.methods:
                c = self.cell(d, m)
                if c is not None and c.issues:
                    any_issue = True
                    out.append(f"- **{d} / {m}**: {len(c.issues)} frame(s) counted as no answer:")
                    out += [f"  - {i}" for i in c.issues[:20]]
                    if len(c.issues) > 20:
                        out.append(f"  - … and {len(c.issues) - 20} more (report.json lists all)")
        if not any_issue:
            out.append("None.")
        out += ["", "## Sources", ""] + [f"- {d}: `{self.sources.get(d, '?')}`" for d in self.datasets]
        if figures:
            out += ["", "## Figures", ""] + [f"- {label}: [{Path(p).name}]({Path(p).name})"
                                              for label, p in figures.items()]
            if "PCK" in figures:
                out += ["", f"![PCK]({Path(figures['PCK']).name})"]
        return "\n".join(out) + "\n"

    # -------------------------------------------------------------------------------------------- JSON

    def to_dict(self) -> dict:
        from tooltipnet import __version__

        results: dict = {}
        for (d, m), c in self.cells.items():
            si = c.summary_identity
            by_vis = c.summary_by_visibility()
            by_depth = c.summary_by_depth()
            check = c.confidence_check()
            results.setdefault(d, {})[m] = {
                "summary": _num(c.summary.to_dict()),
                "summary_identity": None if si is None else _num(si.to_dict()),
                "summary_tips_visible": None if by_vis is None else _num(by_vis[0].to_dict()),
                "summary_tip_hidden": None if by_vis is None else _num(by_vis[1].to_dict()),
                "summary_by_tip_depth": None if by_depth is None else {k: _num(v.to_dict()) for k, v in by_depth},
                "pck": _num(c.pck()),
                "pck_identity": None if c.rmse_identity is None else _num(c.pck(identity=True)),
                "ms_per_frame": _num(c.ms_per_frame),
                "confidence_check": None if check is None else _num(check.to_dict()),
                "no_answer": c.no_answer_counts(),
                "issues": [{"file": i.file, "frame": i.frame, "message": i.message} for i in c.issues],
                "frames": [
                    {"frame": f, "rmse": _num(c.rmse[i]),
                     "rmse_identity": None if c.rmse_identity is None else _num(c.rmse_identity[i]),
                     "status": c.status[i], "pred": _num(c.pred[i]), "true": _num(c.true[i]),
                     "tips_visible": None if c.all_visible is None else bool(c.all_visible[i]),
                     "tip_depth": None if c.tip_depth is None else _num(c.tip_depth[i]),
                     "confidence": None if c.confidence is None else _num(c.confidence[i])}
                    for i, f in enumerate(c.frames)
                ],
            }
        return {
            "tooltipnet_version": __version__,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "threshold_px": self.threshold_px,
            "pck_thresholds_px": _num(PCK_THRESHOLDS_PX),
            "methods": self.methods,
            "datasets": {d: {"source": self.sources.get(d), "snapped_pixels": self.snapped_pixels.get(d, 0),
                             "skipped": [{"file": i.file, "frame": i.frame, "message": i.message}
                                         for i in self.skipped.get(d, [])]} for d in self.datasets},
            "results": results,
        }

    # -------------------------------------------------------------------------------------------- files

    def write(self, out_dir: str | Path, truths: Mapping[str, GroundTruth] | None = None,
              worst: int = 8, misses: int = 0) -> dict[str, Path]:
        """Write ``report.md``, ``report.json``, ``pck.png``, ``reliability.png`` where a method gave confidences,
        and, given the ground truth (for the masks), ``worst_<dataset>_<method>.png`` per cell and (``misses > 0``)
        ``misses_<dataset>_<method>.png``: that many misses drawn at random (seed 0) from those whose tips the
        annotation calls visible, where it says (the worst frames are the strangest; a random sample shows the
        usual failure). Returns the paths by label."""
        from tooltipnet.eval.figures import contact_sheet, overlay_tile, plot_pck
        from tooltipnet.io.atomic import write_text_atomic

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        curves = {d: {m: self.cells[(d, m)].pck() for m in self.methods if (d, m) in self.cells}
                  for d in self.datasets}
        paths["PCK"] = out / "pck.png"
        plot_pck(curves, PCK_THRESHOLDS_PX, paths["PCK"], self.threshold_px)
        reliability = {f"{m} on {d}": (k.tip_confidence, k.tip_hit) for (d, m), c in self.cells.items()
                       if (k := c.confidence_check()) is not None}
        if reliability:
            from tooltipnet.eval.calibration import plot_reliability

            paths["reliability"] = plot_reliability(
                out / "reliability.png", reliability,
                title=f"Tip confidence against the share within {self.threshold_px:g} px")
        for (d, m), c in self.cells.items():
            truth = (truths or {}).get(d)
            if truth is None:
                continue
            by_name = {f.name: f for f in truth.frames}

            def sheet(rows: list[int], label: str, path: Path, title: str) -> None:
                tiles = []
                for row in rows:
                    labels, _ = truth.read_labels(by_name[c.frames[row]])
                    caption = [f"{c.frames[row]}", f"RMSE {c.rmse[row]:.1f} px  ({c.status[row]})"]
                    tiles.append(overlay_tile(labels, c.true[row], c.pred[row], caption, bool(c.swapped[row])))
                paths[label] = path
                contact_sheet(tiles, path, title)

            if worst > 0:
                rows = c.worst(worst)
                sheet(rows, f"worst frames {d} / {m}", out / f"worst_{_safe(d)}_{_safe(m)}.png",
                      f"{m} on {d}: the {len(rows)} answered frames with the largest RMSE")
            if misses > 0:
                missed = np.flatnonzero(np.isfinite(c.rmse) & (c.rmse >= self.threshold_px))
                seen = "" if c.all_visible is None else " with every tip visible"
                if c.all_visible is not None:
                    missed = missed[c.all_visible[missed]]
                rows = sorted(np.random.default_rng(0).permutation(missed)[:misses].tolist())
                if rows:
                    sheet(rows, f"misses {d} / {m}", out / f"misses_{_safe(d)}_{_safe(m)}.png",
                          f"{m} on {d}: {len(rows)} of the {missed.size} misses{seen}, drawn at random")
        paths["JSON"] = out / "report.json"
        write_text_atomic(paths["JSON"], json.dumps(self.to_dict(), indent=1))
        paths["Markdown"] = out / "report.md"
        write_text_atomic(paths["Markdown"], self.markdown({k: str(v) for k, v in paths.items()
                                                            if k not in ("Markdown",)}))
        return paths


# ---------------------------------------------------------------------------------------------------- running


def _resolve_method(name: str, spec: MethodLike, strict: bool, instrument: str):
    """-> ("run", callable) or ("file", {dataset or None: Keypoints})."""
    if callable(spec) and not isinstance(spec, (Keypoints, Mapping)):
        return "run", spec
    if isinstance(spec, str) and spec in builtin_methods():
        return "run", builtin_methods()[spec]
    per_dataset = spec if isinstance(spec, Mapping) else {None: spec}
    files = {}
    for d, p in per_dataset.items():
        files[d] = p if isinstance(p, Keypoints) else read_keypoints(p, lenient=not strict, instrument=instrument)
    return "file", files


def _as_truth(name: str, spec: GroundTruth | str | Path, split: str, strict: bool, limit: int | None) -> GroundTruth:
    if isinstance(spec, GroundTruth):
        return spec if limit is None else dataclasses.replace(spec, frames=spec.frames[:limit])
    return load_dataset_dir(spec, split, name, strict, limit)


def _all_visible(flags: list[np.ndarray | None]) -> np.ndarray | None:
    """Per frame, every tip visible; None unless every frame carries visibility flags."""
    if not flags or any(f is None for f in flags):
        return None
    return np.array([bool(np.all(f)) for f in flags])


def evaluate(
    methods: Mapping[str, MethodLike],
    datasets: Mapping[str, GroundTruth | str | Path],
    *,
    split: str = "test",
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    strict: bool = False,
    progress: bool = True,
    instrument: str = "PSM1",
    limit: int | None = None,
) -> tuple[Report, dict[str, GroundTruth]]:
    """Run (or read) every method on every dataset. Returns the :class:`Report` and the loaded ground truth (which
    :meth:`Report.write` needs for the worst-frame overlays)."""
    from tqdm import tqdm

    from tooltipnet.hardware import ContentionWatch

    if not methods:
        raise InputError("no method to evaluate: give --method, --checkpoint or --predictions")
    if not datasets:
        raise InputError("no ground truth: give --dataset DIR, or --masks DIR with --truth FILE")
    if not threshold_px > 0:
        raise InputError(f"--threshold {threshold_px}: must be a positive number of pixels")
    resolved = {m: _resolve_method(m, spec, strict, instrument) for m, spec in methods.items()}
    watch = ContentionWatch("evaluate")  # after the models load: torch's thread count is theirs
    truths: dict[str, GroundTruth] = {}
    cells: dict[tuple[str, str], Cell] = {}
    skipped: dict[str, list[FrameIssue]] = {}
    snapped: dict[str, int] = {}
    for d, dspec in datasets.items():
        truth = _as_truth(d, dspec, split, strict, limit)
        truths[d] = truth
        issues = list(truth.issues)
        active = {}
        for m, (kind, obj) in resolved.items():
            if kind == "run":
                active[m] = (kind, obj)
            else:
                kps = obj.get(d, obj.get(None))
                if kps is not None:
                    active[m] = (kind, kps)
        rows: dict[str, dict] = {m: {"frames": [], "true": [], "pred": [], "status": [], "issues": [], "ms": [],
                                     "visible": [], "depth": [], "confidence": []} for m in active}
        for m, (kind, kps) in active.items():
            if kind == "file":
                rows[m]["issues"] += list(kps.issues)
                rows[m]["known_bad"] = {frame_key(i.frame) for i in kps.issues}
        snapped[d] = 0
        bar = tqdm(truth.frames, desc=f"evaluate {d}", unit="mask", disable=not progress, leave=False)
        for frame in bar:
            busy = watch.check()
            if busy:  # the ms-per-mask column is then the machine's load as much as the method's cost
                bar.write(f"warning: {busy}", file=sys.stderr)
            try:
                labels, n_snapped = truth.read_labels(frame)
            except InputError as exc:
                problem = FrameIssue(frame.where, frame.name, str(exc).split(": ", 1)[-1])
                if strict:
                    raise InputError(str(problem)) from None
                issues.append(problem)
                continue
            snapped[d] += n_snapped
            problem = None
            if frame.size is not None and frame.size[0] > 0 and (labels.shape[1], labels.shape[0]) != tuple(frame.size):
                problem = (f"mask is {labels.shape[1]}x{labels.shape[0]} px but its annotation says "
                           f"{frame.size[0]}x{frame.size[1]}")
            elif not (labels == Part.GRIPPER).any():
                problem = "mask has no gripper pixels"
            if problem:
                issue = FrameIssue(frame.where, frame.name, problem)
                if strict:
                    raise InputError(str(issue))
                issues.append(issue)
                continue
            depth = frame_depth(tip_depths(labels, frame.tips))
            for m, (kind, obj) in active.items():
                r = rows[m]
                if kind == "run":
                    t0 = time.perf_counter()
                    try:
                        prediction = obj(labels)
                    except Exception as exc:  # noqa: BLE001 - one failing frame must not end the evaluation
                        if strict:
                            if isinstance(exc, TooltipnetError):
                                raise
                            raise InputError(f"{frame.where}: frame {frame.name}: {m} failed: "
                                             f"{type(exc).__name__}: {exc}") from exc
                        r["issues"].append(FrameIssue(frame.where, frame.name,
                                                      f"{m} failed: {type(exc).__name__}: {exc}"))
                        prediction = TipPrediction.no_answer(FAILED)
                    r["ms"].append((time.perf_counter() - t0) * 1000.0)
                    tips, status, confidence = prediction.tips, prediction.status, prediction.confidence
                else:
                    row = obj.find(frame.name)
                    if row is None:
                        if frame.key not in r["known_bad"]:
                            issue = FrameIssue(obj.source, frame.name, "no prediction for this frame")
                            if strict:
                                raise InputError(str(issue))
                            r["issues"].append(issue)
                        tips, status, confidence = np.full((2, 2), np.nan), MISSING, np.full(2, np.nan)
                    else:
                        tips, status = obj.tips[row], obj.status[row] or ("ok" if np.isfinite(obj.tips[row]).all()
                                                                          else "no_answer")
                        confidence = obj.confidence[row]
                r["frames"].append(frame.name)
                r["visible"].append(frame.visible)
                r["depth"].append(depth)
                r["true"].append(frame.tips)
                r["pred"].append(tips)
                r["status"].append(status)
                r["confidence"].append(confidence)
        bar.close()
        skipped[d] = issues
        for m, r in rows.items():
            cells[(d, m)] = Cell(d, m, r["frames"], np.array(r["true"]).reshape(-1, 2, 2),
                                 np.array(r["pred"]).reshape(-1, 2, 2), r["status"], threshold_px, truth.identity,
                                 r["issues"], float(np.mean(r["ms"])) if r["ms"] else None,
                                 _all_visible(r["visible"]), np.array(r["depth"]),
                                 np.array(r["confidence"], dtype=np.float64).reshape(-1, 2))
    report = Report(list(truths), list(methods), cells, skipped, {d: t.source for d, t in truths.items()},
                    threshold_px, snapped)
    return report, truths


def evaluate_method(
    method: MethodLike,
    dataset: GroundTruth | str | Path,
    *,
    name: str | None = None,
    dataset_name: str | None = None,
    out_dir: str | Path | None = None,
    worst: int = 8,
    **kwargs,
) -> Report:
    """One method on one dataset (the Python side of ``tooltipnet evaluate --method M --dataset DIR``); writes the
    report files when ``out_dir`` is given. ``kwargs`` go to :func:`evaluate`."""
    method_name = name or (method if isinstance(method, str) and method in builtin_methods() else
                           getattr(method, "__name__", "method"))
    if isinstance(dataset, GroundTruth):
        dname = dataset_name or dataset.name
    else:
        dname = dataset_name or Path(dataset).name
    report, truths = evaluate({method_name: method}, {dname: dataset}, **kwargs)
    if out_dir is not None:
        report.write(out_dir, truths, worst)
    return report


def parse_named(specs: Sequence[str], option: str) -> dict[str, str]:
    """``["NAME=VALUE", "VALUE"]`` -> ``{NAME: VALUE, stem of VALUE: VALUE}``; names must be unique."""
    named: dict[str, str] = {}
    for spec in specs:
        name, sep, value = spec.partition("=")
        if not sep:
            name, value = Path(spec.rstrip("/")).name or spec, spec
        name, value = name.strip(), value.strip()
        if not name or not value:
            raise InputError(f"{option} {spec!r}: expected [NAME=]VALUE")
        if name in named:
            raise InputError(f"{option}: the name {name!r} is given twice; name them NAME=VALUE")
        named[name] = value
    return named
