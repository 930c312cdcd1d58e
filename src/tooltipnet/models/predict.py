"""Predicting tips for mask files: the library side of ``tooltipnet predict``."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from warnings import catch_warnings, simplefilter
from typing import Sequence

import cv2
import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.masks import SwappedPartsCheck, collect_mask_files, optional_palette
from tooltipnet.labels import TIP_COLOURS_PRED, colourize
from tooltipnet.prediction import TipPrediction

def _mark_tips(img: np.ndarray, tips: np.ndarray) -> None:
    radius = max(3, round(min(img.shape[:2]) / 90))
    for k, (x, y) in enumerate(tips):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        centre = (int(round(x * 16)), int(round(y * 16)))  # 4 fractional bits: sub-pixel marks
        cv2.circle(img, centre, radius * 16, TIP_COLOURS_PRED[k], 1, cv2.LINE_AA, shift=4)
        cv2.circle(img, centre, 16, TIP_COLOURS_PRED[k], -1, cv2.LINE_AA, shift=4)


def draw_overlay(labels: np.ndarray, prediction: TipPrediction) -> np.ndarray:
    """The mask in part colours with the predicted tips marked: RGB ``(H, W, 3)`` uint8."""
    img = np.ascontiguousarray(colourize(labels))
    _mark_tips(img, prediction.tips)
    return img


def draw_instances_overlay(labels: np.ndarray, results: Sequence) -> np.ndarray:
    """A frame of several instruments: the mask in part colours, each instrument's outline in white with its id
    (and its status where it has no answer) at its centre, its tips marked. ``results``: the
    :class:`tooltipnet.instances.InstanceResult` list of the frame. RGB ``(H, W, 3)`` uint8."""
    img = np.ascontiguousarray(colourize(labels))
    scale = max(0.4, min(labels.shape) / 800)
    for result in results:
        mask = result.instance.mask.astype(np.uint8)
        outline = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        img[outline & (mask > 0)] = (255, 255, 255)
        _mark_tips(img, result.prediction.tips)
        rows, cols = np.nonzero(mask)
        if rows.size == 0:
            continue
        # The label sits on the instrument's own pixel nearest its centroid (a bent one's centroid may be another's).
        at = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
        text = f"{result.instance_id}" + ("" if result.prediction.answered else f" {result.status}")
        cv2.putText(img, text, (int(cols[at]), int(rows[at])), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def predict_files(inputs: Sequence[str | Path], out: str | Path, checkpoint: str | Path | None = None,
                  overlay: bool = False, batch_size: int = 16, mask_encoding: str = "auto", strict: bool = False,
                  threads: int = 2, progress: bool = True, min_confidence: float | None = None,
                  precision: str = "32", runtime: str = "torch", device: str = "cpu",
                  palette: str | Path | None = None, calibration: str | Path | None = None) -> str:
    """Run the detector on mask files; write ``out/predictions.csv`` and ``out/predictions.json`` (and overlays).
    ``min_confidence``: frames whose calibrated confidence (P(both tips within 10 px)) is lower answer "no tip"
    (status ``low_confidence``); needs a calibrated model. ``precision="bf16"``: bfloat16 autocast, faster on
    CPUs with bf16 units (``TipDetector.precision``) and slower elsewhere (a warning says so). ``runtime``:
    ``torch``, or ``onnx`` / ``onnx-int8`` for the exported pipeline beside the weights in onnxruntime. ``device``:
    where the torch runtime runs the network (``cpu``, ``cuda``, ``cuda:N``, ``mps``). ``palette``: which mask
    value or colour is which part (:func:`tooltipnet.io.masks.parse_palette`). ``calibration``: ``clean``, or a
    calibration file, instead of the calibration fitted on flawed masks (:meth:`TipDetector.from_checkpoint`).
    A mask that cannot be read is skipped with a line on stderr (``strict``: the run stops at it, as at a mask
    without a gripper); where none can be read, the error is the run's. Returns a one-line summary."""
    from tooltipnet.hardware import ContentionWatch, slow_bf16_warning
    from tooltipnet.models.detector import check_precision, check_runtime_device

    check_precision(precision, "--precision")  # before the model loads
    on_cpu = check_runtime_device(runtime, device, "--runtime", "--device").type == "cpu"
    slow = slow_bf16_warning("--precision bf16") if precision == "bf16" and on_cpu else None
    if slow:
        print(f"warning: {slow}", file=sys.stderr)
    if runtime != "torch" and precision != "32":
        raise InputError(f"--precision {precision} applies to the torch runtime; --runtime {runtime} runs its "
                         f"ONNX file's own arithmetic")
    from tqdm import tqdm

    from tooltipnet.io.keypoints import keypoints_from_predictions, write_keypoints
    from tooltipnet.models.detector import TipDetector

    files = collect_mask_files(inputs)
    # A bad palette is an error before the model loads.
    mask_format = (mask_encoding, optional_palette(palette, "predict"))
    detector = (TipDetector.pretrained(threads, runtime=runtime, device=device, calibration=calibration)
                if checkpoint is None else
                TipDetector.from_checkpoint(checkpoint, threads, runtime=runtime, device=device,
                                            calibration=calibration))
    if min_confidence is not None:
        if detector.calibration is None:
            raise InputError("--min-confidence needs a calibrated model (no <name>.calibration.json beside the "
                             "weights; fit one with 'tooltipnet calibrate-confidence')")
        detector.min_frame_confidence = float(min_confidence)
    with catch_warnings():  # the slow-bf16 warning was printed above, as one line
        simplefilter("ignore", RuntimeWarning)
        detector.precision = precision
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from tooltipnet.io.atomic import atomic_path

    predictions: list[TipPrediction] = []
    answered_files: list[Path] = []
    sizes: list[tuple[int, int]] = []
    notes = _Notes()
    bar = tqdm(total=len(files), unit="mask", disable=not progress, leave=False)
    watch = ContentionWatch("predict", threads)
    interrupted = False
    try:
        for f, labels, pred in _predicted(files, batch_size, mask_format, strict, detector, notes):
            predictions.append(pred)
            answered_files.append(f)
            sizes.append((labels.shape[1], labels.shape[0]))
            if overlay:
                with atomic_path(out / "overlays" / f"{f.stem}.png") as tmp:
                    cv2.imwrite(str(tmp), cv2.cvtColor(draw_overlay(labels, pred), cv2.COLOR_RGB2BGR))
            bar.update(1)
            busy = watch.check()
            if busy:
                bar.write(f"warning: {busy}", file=sys.stderr)
    except KeyboardInterrupt:  # the masks answered so far are written below, then the interrupt goes on
        interrupted = True
    finally:
        bar.close()  # leave=False: an error below the bar is the only line left on screen
    warnings, several, skipped = notes.warnings, notes.several, notes.skipped
    if interrupted and not predictions:
        raise KeyboardInterrupt
    if not predictions:
        raise InputError(skipped[0] if len(skipped) == 1 else
                         f"none of the {len(skipped)} masks could be read; the first: {skipped[0]}")
    frames = [str(f) for f in answered_files]
    kps = keypoints_from_predictions(frames, predictions, sizes=sizes)
    write_keypoints(out / "predictions.csv", kps)
    write_keypoints(out / "predictions.json", kps)
    if several:
        names = ", ".join(several[:3]) + (", ..." if len(several) > 3 else "")
        warnings.append(f"{len(several)} of {len(files)} masks look as if they hold several instruments ({names}); "
                        f"predict answers for one instrument per mask: run 'tooltipnet instruments' on them")
    swap = notes.swapped.warning()
    if swap:
        warnings.insert(0, swap)
    for problem in skipped:
        print(f"skipped {problem}", file=sys.stderr)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if interrupted:
        print(f"interrupted after {len(predictions)} of {len(files)} masks: their answers are in "
              f"{out / 'predictions.csv'} and {out / 'predictions.json'}", file=sys.stderr)
        raise KeyboardInterrupt
    answered = sum(p.answered for p in predictions)
    unread = f" ({len(skipped)} skipped: could not be read)" if skipped else ""
    return (f"{answered} of {len(files)} masks answered{unread}; wrote {out / 'predictions.csv'} and "
            f"{out / 'predictions.json'}" + (f" and {len(predictions)} overlays in {out / 'overlays'}" if overlay
                                             else ""))


@dataclass
class _Notes:
    """What a prediction run has to say once it is done: a warning per mask without an answer, the masks it could
    not read (one line each, as ``tooltipnet baseline`` and ``evaluate`` skip them), the masks that seem
    to hold several instruments (one line for all), and the swapped-parts check."""

    warnings: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    several: list[str] = field(default_factory=list)
    swapped: SwappedPartsCheck = field(default_factory=SwappedPartsCheck)


def _predicted(files, batch_size: int, mask_format: tuple, strict: bool, detector, notes: _Notes):
    """``(file, labels, prediction)`` for each of ``files``, read and answered ``batch_size`` at a time; what the
    masks show goes to ``notes``."""
    from tooltipnet.instances import looks_like_several_instruments
    from tooltipnet.io.masks import read_mask
    from tooltipnet.models.detector import check_labels, no_answer_status

    for start in range(0, len(files), batch_size):
        read, masks = [], []
        for f in files[start:start + batch_size]:
            try:
                labels = check_labels(read_mask(f, *mask_format), str(f))
            except InputError as exc:
                if strict:
                    raise
                notes.skipped.append(str(exc))
                continue
            if looks_like_several_instruments(labels):
                notes.several.append(f.name)
            notes.swapped.add(f.name, labels)
            status = no_answer_status(labels)
            if status is not None:
                if strict:
                    raise InputError(f"{f}: no gripper in the mask ({status}); nothing to find tips on")
                notes.warnings.append(f"{f}: no answer ({status})")
            read.append(f)
            masks.append(labels)
        if masks:
            yield from zip(read, masks, detector.predict_batch(masks, batch_size, wheres=[str(f) for f in read]))
