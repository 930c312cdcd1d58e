"""Tips over time: run a detector on every frame, keep the jaws apart, smooth, and leave gaps where nothing is seen.

Shapes: ``F`` frames, 2 tips, 2 pixel coordinates (project convention). ``frames`` are integer frame numbers,
strictly increasing; a jump (e.g. 4 -> 7) is a stretch the filter bridges with its motion model.

1. **Detection**: any ``Callable[[np.ndarray], TipPrediction]`` (ToolTipNet's ``TipDetector``, the SVD baseline, or
   one of your own) on each part mask; a callable may also return a list of predictions, one per instrument
   (``TipPrediction.instance_id``), which are tracked separately.
2. **Jaw association**: one mask cannot tell the jaws apart, so a detector may hand the same two tips back in
   either order. Each frame's pair is matched to the tracks' *predicted* positions (constant velocity), choosing
   the order with the smaller Mahalanobis cost, so a jaw keeps its identity from frame to frame.
3. **Smoothing**: a constant-velocity Kalman filter per tip (filterpy) with a white-noise acceleration model;
   ``mode="offline"`` adds the Rauch-Tung-Striebel smoother (uses future frames), ``mode="online"`` keeps the causal
   filter, ``mode="none"`` returns the associated detections. The measurement noise is estimated from the data
   (robust second differences) and the acceleration noise by maximum likelihood over a grid, unless given.
   Optionally (``gate``), detections far outside the predicted innovation are not fed to the filter; the frame
   still gets the filtered/smoothed estimate, since the detector did see a tip there. The gate is off by default:
   on detectors whose errors come in runs (the SVD baseline) it made the error larger on simulated sequences.
4. **Gaps**: a frame where the detector gives no tip stays NaN in every output. The filter predicts through it,
   but no point is invented for it.
5. **Hidden jaws** (``fill_hidden``, off by default): where the detector gave both tips on one point while the
   frames around show the jaws apart, the hidden jaw's tip is put back from them before association
   (:mod:`tooltipnet.downstream.hidden_tips`), flagged in ``Trajectory.inferred``, and given the fill's own
   confidence, which also weighs it in the filter.
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.keypoints import frame_number
from tooltipnet.io.masks import MASK_SUFFIXES, SwappedPartsCheck
from tooltipnet.prediction import TipPrediction

Detector = Callable[[np.ndarray], "TipPrediction | list[TipPrediction]"]

SMOOTHING_MODES = ("offline", "online", "none")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")

#: Video codecs smear colours far more than a JPEG still: every pixel snaps to its nearest palette colour
#: (the largest RGB distance is 255 * sqrt(3) = 441.7).
VIDEO_COLOUR_TOLERANCE = 442.0
#: Innovation gate: squared Mahalanobis distance beyond which a detection is not fed to the filter
#: (chi-square with 2 dof has this tail probability about 1e-4).
DEFAULT_GATE = 18.4
#: Prior spread of a new track's velocity (px/frame): tips seldom move faster than this between frames.
INITIAL_SPEED_STD = 10.0
#: Tips closer than this many innovation standard deviations count as "together" for the jaw association.
CLOSE_FACTOR = 3.0
#: After this many gated detections in a row the track restarts at the detection (the motion model was wrong).
MAX_REJECTIONS = 3
#: Grid of acceleration noise (px / frame^2) searched by maximum likelihood.
ACCEL_GRID = np.geomspace(0.05, 20.0, 13)


# --------------------------------------------------------------------------------------------- detectors


def load_detector(method: str = "model", checkpoint: str | Path | None = None, calibrated: bool = True,
                  device: str = "cpu", runtime: str = "torch", calibration: str | Path | None = None) -> Detector:
    """A detector by name: ``"model"`` (ToolTipNet's ``TipDetector``: the checkpoint, else the bundled weights;
    ``calibrated=False``: its raw confidence, which a calibration is fitted to; ``calibration``: ``clean``, the
    calibration fitted on clean masks, or a calibration file, instead of the one fitted on flawed masks;
    ``device``: where its network runs, ``TipDetector.to``; ``runtime``: torch, or onnxruntime on the exported
    ``onnx`` / ``onnx-int8`` pipeline),
    ``"svd"`` (the principal-axis baseline) or ``"package.module:function"`` (any callable mask -> TipPrediction).
    Imported only when asked for, so tracking works without torch."""
    if method != "model" and device != "cpu":
        raise InputError(f"--device {device}: only --method model (ToolTipNet) runs on a device; {method} runs on "
                         "the CPU")
    if method != "model" and runtime != "torch":
        raise InputError(f"--runtime {runtime}: only --method model (ToolTipNet) has an ONNX pipeline")
    if method != "model" and calibration is not None:
        raise InputError(f"--calibration {calibration}: only --method model (ToolTipNet) carries a calibration")
    if method == "svd":
        from tooltipnet.baseline.svd import detect_tips_svd

        return detect_tips_svd
    if method == "model":
        try:
            from tooltipnet.models.detector import TipDetector
        except ImportError as exc:
            raise InputError(f"the ToolTipNet detector is not available ({exc}); use --method svd") from None
        if checkpoint is None:
            # the bundled weights; an error where none ship
            return TipDetector.pretrained(calibrated=calibrated, device=device, runtime=runtime,
                                          calibration=calibration)
        return TipDetector.from_checkpoint(checkpoint, calibrated=calibrated, device=device, runtime=runtime,
                                           calibration=calibration)
    if ":" in method:
        # "package.module:function", a detector of the user's own
        import importlib

        module_name, _, attr = method.partition(":")
        try:
            detector = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as exc:
            raise InputError(f"--method {method}: cannot import the detector ({exc})") from None
        if not callable(detector):
            raise InputError(f"--method {method}: {attr} is not callable")
        return detector
    raise InputError(f"unknown detector method {method!r}; use model, svd or package.module:function")


def as_predictions(answer) -> list[TipPrediction]:
    """A detector's answer as a list of predictions (one per instrument)."""
    if isinstance(answer, TipPrediction):
        return [answer]
    if isinstance(answer, (list, tuple)) and all(isinstance(a, TipPrediction) for a in answer):
        return list(answer)
    raise TypeError(f"a detector must return a TipPrediction or a list of them, got {type(answer).__name__}")


# --------------------------------------------------------------------------------------------- frame sources

def list_mask_frames(folder: str | Path) -> list[Path]:
    """Mask files of a folder in frame order: by the last number in each name (``frame_2`` before ``frame_10``),
    or by name when no file name holds a number. Raises :class:`InputError` on two files with one number."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder of masks")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MASK_SUFFIXES]
    if not files:
        raise InputError(f"{folder}: no mask files ({', '.join(MASK_SUFFIXES)})")
    numbers = [frame_number(p) for p in files]
    if all(n is None for n in numbers):
        return sorted(files)
    if any(n is None for n in numbers):
        odd = next(p for p, n in zip(files, numbers) if n is None)
        raise InputError(f"{odd}: has no frame number while the other masks in {folder} do; "
                         "cannot tell where it goes in the sequence")
    by_number: dict[int, Path] = {}
    for p, n in zip(files, numbers):
        if n in by_number:
            raise InputError(f"{by_number[n].name} and {p.name} both claim frame {n}; frames must be unique")
        by_number[n] = p
    return [by_number[n] for n in sorted(by_number)]


def check_file_order(files: Sequence[str | Path]) -> list[int]:
    """Frame numbers of mask files given in a chosen order (e.g. a shell glob); :class:`InputError` naming the two
    files where the numbers do not increase (``frame_10`` listed before ``frame_2``)."""
    paths = [Path(f) for f in files]
    numbers = [frame_number(p, i) for i, p in enumerate(paths)]
    for i in range(1, len(paths)):
        if numbers[i] <= numbers[i - 1]:
            what = "repeats" if numbers[i] == numbers[i - 1] else "comes after"
            raise InputError(f"frames out of order: {paths[i].name} (frame {numbers[i]}) {what} {paths[i - 1].name} "
                             f"(frame {numbers[i - 1]}); list the masks in frame order, or give their folder")
    return numbers


def iter_mask_frames(source: str | Path | Sequence[str | Path], encoding: str = "auto", palette=None,
                     with_instances: bool = False,
                     on_unreadable: Callable[[int, Path, InputError], None] | None = None) -> Iterable[tuple]:
    """Yield ``(frame number, part labels (H, W))`` from a folder of masks, a list of mask files (in frame order,
    checked), or a video of colour-coded masks; ``encoding`` and ``palette`` as :func:`tooltipnet.io.masks.read_mask`
    takes them. ``with_instances``: ``(frame number, labels, instance map or None)``, the map of a palette that
    names instruments (:func:`tooltipnet.io.masks.read_mask_instances`); :func:`unzip_instance_maps` parts them.

    Video frames are decoded with OpenCV, turned RGB and snapped to the colour palette (video codecs blend the
    colours at every edge).

    ``on_unreadable``: a mask file that cannot be read is passed to it with its frame number and error, and comes
    out as a frame of background the size of the nearest readable one (a gap in a track, not the end of it);
    without it the error is raised. Where no file can be read, the first error is raised either way.
    """
    from tooltipnet.io.masks import read_mask_detailed, read_mask_instances

    def read(path: Path) -> tuple:
        labels, instances = read_mask_instances(path, encoding, palette)
        return (labels, instances) if with_instances else (labels,)

    def read_files(numbered: Iterable[tuple[int, Path]]) -> Iterable[tuple]:
        unread: list[tuple[int, InputError]] = []  # before the first readable frame, whose size they take
        shape = None
        for number, path in numbered:
            try:
                frame = read(path)
            except InputError as exc:
                if on_unreadable is None:
                    raise
                on_unreadable(number, path, exc)
                if shape is None:
                    unread.append((number, exc))
                else:
                    yield number, *_blank(shape)
                continue
            if shape is None:
                shape = frame[0].shape
                for pending, _ in unread:
                    yield pending, *_blank(shape)
            yield number, *frame
        if shape is None and unread:
            raise unread[0][1]

    def _blank(shape: tuple) -> tuple:
        labels = np.zeros(shape, np.uint8)
        return (labels, np.zeros(shape, np.uint8)) if with_instances else (labels,)

    if isinstance(source, (list, tuple)):
        if len(source) == 1 and (Path(source[0]).is_dir() or Path(source[0]).suffix.lower() in VIDEO_SUFFIXES):
            source = source[0]
        else:
            numbers = check_file_order(source)
            for path in source:
                if not Path(path).is_file():
                    raise InputError(f"{path}: no such mask file")
            yield from read_files(zip(numbers, map(Path, source)))
            return
    source = Path(source)
    if source.is_dir():
        files = list_mask_frames(source)
        yield from read_files((frame_number(path, i), path) for i, path in enumerate(files))
        return
    if source.is_file() and source.suffix.lower() in VIDEO_SUFFIXES:
        import cv2

        cap = cv2.VideoCapture(str(source))
        if not cap.isOpened():
            raise InputError(f"{source}: OpenCV cannot open this video")
        try:
            index = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                enc = "colour" if encoding == "auto" and palette is None else encoding
                colours = enc == "colour" or palette is not None
                try:
                    # every frame of a video has smeared edges: snap them without a warning per frame
                    decoded = read_mask_detailed(rgb, enc, palette, VIDEO_COLOUR_TOLERANCE if colours else None)
                except InputError as exc:
                    raise InputError(f"{source}: frame {index}: {exc}") from None
                yield (index, decoded.labels, decoded.instances) if with_instances else (index, decoded.labels)
                index += 1
        finally:
            cap.release()
        if index == 0:
            raise InputError(f"{source}: the video has no readable frames")
        return
    if source.is_file():
        raise InputError(f"{source}: not a folder of masks nor a video ({', '.join(VIDEO_SUFFIXES)})")
    raise InputError(f"{source}: no such folder or video")


def unzip_instance_maps(frames: Iterable[tuple[int, np.ndarray, np.ndarray | None]]
                        ) -> tuple[Iterable[tuple[int, np.ndarray]], Iterable[np.ndarray]]:
    """``(frame number, labels, instance map)`` -> the ``(frame number, labels)`` and the instance maps that
    :func:`track_masks` takes, read once: each map is handed on as its frame is. For masks whose palette names
    instruments (:func:`iter_mask_frames` with ``with_instances``)."""
    maps = _Handoff()

    def labelled() -> Iterable[tuple[int, np.ndarray]]:
        for number, labels, instance_map in frames:
            if instance_map is None:
                raise InputError(f"frame {number}: no instance map (the palette names no instruments)")
            maps.pending.append(instance_map)
            yield number, labels

    return labelled(), maps


class _Handoff:
    """The maps of :func:`unzip_instance_maps`: each one as soon as its frame has been read, and no further. Unlike
    a generator it is not finished by coming up empty once, since the next frame brings the next map."""

    def __init__(self) -> None:
        self.pending: deque = deque()

    def __iter__(self) -> "_Handoff":
        return self

    def __next__(self) -> np.ndarray:
        if not self.pending:
            raise StopIteration
        return self.pending.popleft()


def video_fps(source: str | Path) -> float | None:
    """Frame rate of a video file (None for a folder or when the container does not say)."""
    source = Path(source)
    if not (source.is_file() and source.suffix.lower() in VIDEO_SUFFIXES):
        return None
    import cv2

    cap = cv2.VideoCapture(str(source))
    fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    cap.release()
    return float(fps) if fps and fps > 0 else None


def check_frame_order(frames: Sequence[int], where: str = "frames") -> np.ndarray:
    """Frame numbers as int array (F,); :class:`InputError` naming the first frame that is not after the last."""
    arr = np.asarray(frames)
    if arr.ndim != 1:
        raise InputError(f"{where}: frame numbers must be a 1-D sequence")
    if arr.size and not np.all(np.equal(np.mod(arr, 1), 0)):
        raise InputError(f"{where}: frame numbers must be whole numbers")
    arr = arr.astype(np.int64)
    bad = np.flatnonzero(np.diff(arr) <= 0)
    if bad.size:
        i = int(bad[0])
        what = "repeats" if arr[i + 1] == arr[i] else "comes after"
        raise InputError(f"{where}: frames out of order: frame {arr[i + 1]} {what} frame {arr[i]} "
                         f"(position {i + 1}); frames must be strictly increasing")
    return arr


# --------------------------------------------------------------------------------------------- the filter


def _cv_model(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """State (x, y, vx, vy): transition F (4, 4) over ``dt`` frames and white-acceleration process noise Q."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q1 = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * accel_std**2
    q = np.zeros((4, 4))
    q[np.ix_([0, 2], [0, 2])] = q1
    q[np.ix_([1, 3], [1, 3])] = q1
    return f, q


def estimate_measurement_std(frames: np.ndarray, tips: np.ndarray, floor: float = 0.25) -> float:
    """Robust per-coordinate noise of detections (px) from second differences over consecutive frames:
    ``z[k+1] - 2 z[k] + z[k-1]`` has variance ``6 sigma^2`` (plus the motion's own acceleration, which makes
    the estimate an upper bound). ``tips`` (F, K, 2)."""
    consecutive = (np.diff(frames)[:-1] == 1) & (np.diff(frames)[1:] == 1)
    if tips.shape[0] < 3 or not consecutive.any():
        return 2.0
    d2 = tips[2:] - 2 * tips[1:-1] + tips[:-2]
    d2 = d2[consecutive].ravel()
    d2 = d2[np.isfinite(d2)]
    if d2.size < 4:
        return 2.0
    return max(float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0)), floor)


@dataclass
class _TrackState:
    kf: object = None
    started: bool = False
    rejections: int = 0
    xs: list = field(default_factory=list)
    ps: list = field(default_factory=list)
    fs: list = field(default_factory=list)
    qs: list = field(default_factory=list)
    log_likelihood: float = 0.0


def _new_kf(z: np.ndarray, meas_std: float, velocity_std: float):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    kf.x = np.array([z[0], z[1], 0.0, 0.0])
    kf.P = np.diag([meas_std**2, meas_std**2, velocity_std**2, velocity_std**2])
    kf.R = np.eye(2) * meas_std**2
    return kf


@dataclass
class _ForwardPass:
    order: np.ndarray  # (F, 2) detection index assigned to each track (-1: none)
    filtered: np.ndarray  # (F, 2, 4)
    smoothed: np.ndarray  # (F, 2, 4)
    accepted: np.ndarray  # (F, 2) detection fed to the filter
    log_likelihood: float


def _forward(frames: np.ndarray, detections: np.ndarray, weights: np.ndarray, meas_std: float, accel_std: float,
             gate: float | None, associate: bool, smooth: bool) -> _ForwardPass:
    """Associate detections (F, 2, 2) to two tracks and run one Kalman filter per track."""
    n = len(frames)
    order = np.full((n, 2), -1)
    filtered = np.full((n, 2, 4), np.nan)
    accepted = np.zeros((n, 2), bool)
    tracks = [_TrackState(), _TrackState()]
    velocity_std = INITIAL_SPEED_STD
    last_frame = [None, None]
    total_ll = 0.0
    jaw_axis = None  # tip 1 minus tip 2 at the last frame where the two were well apart

    for k in range(n):
        dets = [j for j in range(2) if np.isfinite(detections[k, j]).all()]
        # predict every started track to this frame
        for t, tr in enumerate(tracks):
            if tr.started:
                f, q = _cv_model(float(frames[k] - last_frame[t]), accel_std)
                tr.kf.predict(F=f, Q=q)
                last_frame[t] = frames[k]
                tr.fs.append(f)
                tr.qs.append(q)
        assignment = _assign(tracks, detections[k], dets, associate, jaw_axis)
        for t, j in enumerate(assignment):
            tr = tracks[t]
            if j < 0:
                if tr.started:
                    tr.xs.append(tr.kf.x.copy())
                    tr.ps.append(tr.kf.P.copy())
                continue
            order[k, t] = j
            z = detections[k, j]
            r = np.eye(2) * (meas_std**2) / max(weights[k, j], 1e-3)
            if not tr.started:
                tr.kf = _new_kf(z, meas_std, velocity_std)
                tr.started = True
                last_frame[t] = frames[k]
                tr.fs.append(np.eye(4))
                tr.qs.append(np.zeros((4, 4)))
                accepted[k, t] = True
            else:
                s = tr.kf.H @ tr.kf.P @ tr.kf.H.T + r
                y = z - tr.kf.H @ tr.kf.x
                d2 = float(y @ np.linalg.solve(s, y))
                # Every detection counts in the likelihood, a gated one at the gate: otherwise a model that
                # rejects more would look more likely.
                capped = min(d2, gate) if gate is not None else d2
                total_ll += -0.5 * (capped + np.log(np.linalg.det(2 * np.pi * s)))
                if gate is not None and d2 > gate and tr.rejections < MAX_REJECTIONS - 1:
                    tr.rejections += 1
                else:
                    if gate is not None and d2 > gate:
                        # the motion model lost the tip: restart the track where the detector sees it
                        tr.kf.x = np.array([z[0], z[1], 0.0, 0.0])
                        tr.kf.P = np.diag([meas_std**2, meas_std**2, velocity_std**2, velocity_std**2])
                    else:
                        tr.kf.update(z, R=r)
                    tr.rejections = 0
                    accepted[k, t] = True
            tr.xs.append(tr.kf.x.copy())
            tr.ps.append(tr.kf.P.copy())
        for t, tr in enumerate(tracks):
            if tr.started:
                filtered[k, t] = tr.xs[-1]
        if tracks[0].started and tracks[1].started:
            apart = filtered[k, 0, :2] - filtered[k, 1, :2]
            # only a clearly open pair sets the reference: the difference of two noisy tips has sqrt(2) their noise
            if np.linalg.norm(apart) > CLOSE_FACTOR * np.sqrt(2.0) * meas_std:
                jaw_axis = apart
    smoothed = filtered.copy()
    if smooth:
        for t, tr in enumerate(tracks):
            if not tr.started or len(tr.xs) < 2:
                continue
            xs, ps = np.array(tr.xs), np.array(tr.ps)
            xs_s, _, _, _ = tr.kf.rts_smoother(xs, ps, Fs=tr.fs, Qs=tr.qs)
            started_at = int(np.flatnonzero(np.isfinite(filtered[:, t, 0]))[0])
            smoothed[started_at:started_at + len(xs_s), t] = xs_s
    return _ForwardPass(order, filtered, smoothed, accepted, total_ll)


def _assign(tracks: list[_TrackState], dets_k: np.ndarray, dets: list[int], associate: bool,
            jaw_axis: np.ndarray | None = None) -> list[int]:
    """Which detection (index into the frame's two, or -1) goes to each of the two tracks.

    Apart, the tips go to the tracks whose predictions they fit best (Mahalanobis). Close together (the jaws
    closing or closed) the predictions say nothing about identity, and a constant-velocity model would even carry
    the two tracks *through* each other as the jaws bounce open again; jaws cannot pass through each other, so
    there the pairing that keeps the tip-1-minus-tip-2 direction of the last well-separated frame (``jaw_axis``) wins.
    """
    if not associate:
        return [j if j in dets else -1 for j in range(2)]
    started = [tr.started for tr in tracks]

    def cost(t: int, j: int) -> float:
        tr = tracks[t]
        y = dets_k[j] - tr.kf.H @ tr.kf.x
        s = tr.kf.H @ tr.kf.P @ tr.kf.H.T + tr.kf.R
        return float(y @ np.linalg.solve(s, y))

    if len(dets) == 2:
        if started[0] and started[1]:
            predicted = [tr.kf.H @ tr.kf.x for tr in tracks]
            spread = np.sqrt(np.mean([np.trace(tr.kf.H @ tr.kf.P @ tr.kf.H.T + tr.kf.R) / 2 for tr in tracks]))
            close = np.linalg.norm(predicted[0] - predicted[1]) < CLOSE_FACTOR * spread
            if close and jaw_axis is not None:
                return [0, 1] if float((dets_k[0] - dets_k[1]) @ jaw_axis) >= 0 else [1, 0]
            direct = cost(0, 0) + cost(1, 1)
            swapped = cost(0, 1) + cost(1, 0)
            return [1, 0] if swapped < direct else [0, 1]
        if started[0] or started[1]:
            t = 0 if started[0] else 1
            near = 0 if cost(t, 0) <= cost(t, 1) else 1
            out = [-1, -1]
            out[t], out[1 - t] = near, 1 - near
            return out
        return [0, 1]
    if len(dets) == 1:
        j = dets[0]
        if started[0] and started[1]:
            t = 0 if cost(0, j) <= cost(1, j) else 1
        elif started[0] or started[1]:
            # a single tip near the started track continues it; far from it, it starts the other track
            t = 0 if started[0] else 1
            if cost(t, j) > DEFAULT_GATE:
                t = 1 - t
        else:
            t = j
        out = [-1, -1]
        out[t] = j
        return out
    return [-1, -1]


# --------------------------------------------------------------------------------------------- the result


@dataclass
class Trajectory:
    """One instrument's two tips over ``frames`` (F,).

    ``raw`` (F, 2, 2): the detector's tips in its own order; ``associated`` (F, 2, 2): the same tips in track
    order (jaw identity kept); ``tips`` (F, 2, 2): the output (smoothed, filtered or associated, by ``mode``),
    NaN where the detector gave no tip; ``velocity`` (F, 2, 2) px/frame (NaN without smoothing or where ``tips``
    is NaN); ``confidence`` (F, 2) in track order; ``status`` (F,) the detector's words; ``reordered`` (F,) True
    where the association swapped the detector's order.
    """

    instance_id: int
    frames: np.ndarray
    raw: np.ndarray
    associated: np.ndarray
    tips: np.ndarray
    velocity: np.ndarray
    confidence: np.ndarray
    status: list[str]
    reordered: np.ndarray
    mode: str
    measurement_std: float
    accel_std: float
    inferred: np.ndarray | None = None
    inferred_gap: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.inferred is None:
            self.inferred = np.zeros(self.tips.shape[:2], bool)
        if self.inferred_gap is None:
            self.inferred_gap = np.full(len(self.frames), np.nan)

    @property
    def speed(self) -> np.ndarray:
        """(F, 2) px/frame: from the filter's velocity when smoothing, else from finite differences."""
        if np.isfinite(self.velocity).any():
            return np.linalg.norm(self.velocity, axis=-1)
        speed = np.full(self.tips.shape[:2], np.nan)
        step = np.diff(self.tips, axis=0) / np.diff(self.frames)[:, None, None]
        speed[1:] = np.linalg.norm(step, axis=-1)
        return speed


def track_detections(
    frames: Sequence[int], tips: np.ndarray, confidence: np.ndarray | None = None, mode: str = "offline",
    measurement_std: float | None = None, accel_std: float | None = None, gate: float | None = None,
    associate: bool = True, status: Sequence[str] | None = None, instance_id: int = 0, fill_hidden: bool = False,
    fill_options: dict | None = None,
) -> Trajectory:
    """Associate and smooth one instrument's detections: ``tips`` (F, 2, 2) (NaN = no tip), ``confidence`` (F, 2)
    (NaN = none given; it scales the measurement noise as 1 / confidence). ``fill_hidden``: put back the tip of
    a jaw hidden for some frames (module docstring, step 5; causal in ``mode="online"``), with ``fill_options``
    as keywords of :func:`~tooltipnet.downstream.hidden_tips.fill_hidden_tips`; a filled tip's confidence is the
    fill's own (:func:`~tooltipnet.downstream.hidden_tips.fill_confidence`).

    ``measurement_std`` (px) and ``accel_std`` (px/frame^2): None estimates them from the data (see the module
    docstring).
    """
    if mode not in SMOOTHING_MODES:
        raise InputError(f"smoothing mode must be one of {', '.join(SMOOTHING_MODES)}, not {mode!r}")
    frames = check_frame_order(frames)
    tips = np.asarray(tips, dtype=np.float64)
    if tips.shape != (len(frames), 2, 2):
        raise InputError(f"tips must have shape ({len(frames)}, 2, 2) for {len(frames)} frames, got {tips.shape}")
    tips = tips.copy()
    tips[~np.isfinite(tips).all(axis=-1)] = np.nan
    raw = tips.copy()
    conf = np.full((len(frames), 2), np.nan) if confidence is None else np.asarray(confidence, np.float64)
    inferred = np.zeros((len(frames), 2), bool)
    inferred_gap = np.full(len(frames), np.nan)
    if fill_hidden:
        from tooltipnet.downstream.hidden_tips import fill_hidden_tips

        fill = fill_hidden_tips(frames, tips, causal=mode == "online", **(fill_options or {}))
        tips, inferred, inferred_gap = fill.tips, fill.inferred, fill.anchor_distance
        conf = np.where(inferred, fill.confidence[:, None], conf)
    weights = np.where(np.isfinite(conf), np.clip(conf, 0.0, 1.0), 1.0)

    # Pass 1 associates with rough noise settings so the noise estimate sees each jaw's own motion.
    first = _forward(frames, tips, weights, measurement_std or 2.0, accel_std or 2.0, gate, associate, False)
    assoc = _reorder(tips, first.order)
    if measurement_std is None:
        measurement_std = estimate_measurement_std(frames, assoc)
    if accel_std is None:
        lls = [_forward(frames, tips, weights, measurement_std, a, gate, associate, False).log_likelihood
               for a in ACCEL_GRID]
        accel_std = float(ACCEL_GRID[int(np.argmax(lls))])
    run = _forward(frames, tips, weights, measurement_std, accel_std, gate, associate, mode == "offline")
    if mode == "offline" and associate:
        # Offline, the smoothed tracks are far less noisy than the predictions the forward pass associated
        # against: re-associate every frame against them and filter again, until the order settles.
        # The forward pass decided each frame from the past alone. Over the whole sequence, choose the flips that
        # keep the jaw-opening vector (tip 1 minus tip 2) continuous: the jaws cannot pass through each other.
        order = _continuous_opening(tips, run.order, CLOSE_FACTOR * np.sqrt(2.0) * measurement_std)
        if not np.array_equal(order, run.order):
            run = _forward(frames, _reorder(tips, order), _reorder_weights(weights, order), measurement_std,
                           accel_std, gate, False, True)
            run.order = order
        # A frame with one tip: it goes to the nearer smoothed track.
        order = _associate_to_tracks(tips, run.smoothed[..., :2], run.order, single_only=True)
        if not np.array_equal(order, run.order):
            run = _forward(frames, _reorder(tips, order), _reorder_weights(weights, order), measurement_std,
                           accel_std, gate, False, True)
            run.order = order
    assoc = _reorder(tips, run.order)
    seen = np.isfinite(assoc).all(axis=-1)  # (F, 2)
    if mode == "none":
        out, vel = assoc.copy(), np.full_like(assoc, np.nan)
    else:
        state = run.smoothed if mode == "offline" else run.filtered
        out, vel = state[..., :2].copy(), state[..., 2:].copy()
    out[~seen] = np.nan
    vel[~seen] = np.nan
    conf_assoc = np.full_like(conf, np.nan)
    inferred_assoc = np.zeros_like(inferred)
    for t in range(2):
        has = run.order[:, t] >= 0
        conf_assoc[has, t] = conf[np.flatnonzero(has), run.order[has, t]]
        inferred_assoc[has, t] = inferred[np.flatnonzero(has), run.order[has, t]]
    reordered = (run.order[:, 0] == 1) | (run.order[:, 1] == 0)
    return Trajectory(instance_id, frames, raw, assoc, out, vel, conf_assoc,
                      list(status) if status is not None else ["ok"] * len(frames), reordered, mode,
                      float(measurement_std), float(accel_std), inferred_assoc,
                      inferred_gap)


def _continuous_opening(tips: np.ndarray, order: np.ndarray, min_opening: float = 0.0) -> np.ndarray:
    """Flip the pairing of frames with two tips so that the opening vector ``d = tip1 - tip2`` changes least from
    one frame to the next (Viterbi over flip / keep, cost ``|d_k - d_k-1|^2``).

    Only frames whose opening exceeds ``min_opening`` (px) take part: where the tips are closer than the noise
    the direction of ``d`` is noise, and a chain through those frames would let the identity flip for free. A
    frame left out is oriented like the chain frame nearest in time.
    Of the two mirror-image answers the one that agrees with ``order`` on more frames is kept.
    """
    both = np.flatnonzero((order >= 0).all(axis=1))
    if len(both) < 2:
        return order
    assoc = _reorder(tips, order)
    d_all = assoc[both, 0] - assoc[both, 1]
    apart = np.linalg.norm(d_all, axis=1) > min_opening
    chain = both[apart]
    if len(chain) < 2:
        return order
    d = d_all[apart]  # (M, 2)
    m = len(chain)
    signs = np.array([1.0, -1.0])
    cost = np.zeros(2)
    back = np.zeros((m, 2), int)
    for i in range(1, m):
        # trans[a, b]: previous state a, this state b
        trans = np.sum((signs[None, :, None] * d[i] - signs[:, None, None] * d[i - 1]) ** 2, axis=-1)
        total = cost[:, None] + trans
        back[i] = np.argmin(total, axis=0)
        cost = total[back[i], [0, 1]]
    states = np.zeros(m, int)
    states[-1] = int(np.argmin(cost))
    for i in range(m - 1, 0, -1):
        states[i - 1] = back[i, states[i]]
    if np.count_nonzero(states) > m / 2:
        states = 1 - states
    flip = np.zeros(len(order), bool)
    flip[chain] = states == 1
    # A frame outside the chain keeps the opening direction of the nearest chain frame (in time).
    oriented = d * np.where(states == 1, -1.0, 1.0)[:, None]
    pos = np.searchsorted(chain, both[~apart])
    for k, d_k, p in zip(both[~apart], d_all[~apart], pos):
        near = p - 1 if p == m or (p > 0 and k - chain[p - 1] <= chain[p] - k) else p
        flip[k] = float(d_k @ oriented[near]) < 0
    out = order.copy()
    out[flip] = out[flip][:, ::-1]
    return out


def _associate_to_tracks(tips: np.ndarray, tracks: np.ndarray, previous: np.ndarray,
                         single_only: bool = False) -> np.ndarray:
    """Order (F, 2) of each frame's detections (F, 2, 2) against known track positions (F, 2, 2): the pairing
    with the smaller squared distance; a single detection goes to the nearer track. Frames where a track has no
    position (and, with ``single_only``, frames with two detections) keep the ``previous`` order."""
    order = previous.copy()
    for k in range(len(tips)):
        have = [j for j in range(2) if np.isfinite(tips[k, j]).all()]
        if not np.isfinite(tracks[k]).all() or not have or (single_only and len(have) == 2):
            continue
        if len(have) == 2:
            direct = np.sum((tips[k] - tracks[k]) ** 2)
            swapped = np.sum((tips[k, ::-1] - tracks[k]) ** 2)
            order[k] = [1, 0] if swapped < direct else [0, 1]
        else:
            j = have[0]
            t = int(np.argmin(np.sum((tracks[k] - tips[k, j]) ** 2, axis=1)))
            order[k] = -1
            order[k, t] = j
    return order


def _reorder_weights(weights: np.ndarray, order: np.ndarray) -> np.ndarray:
    out = np.ones_like(weights)
    for t in range(2):
        has = order[:, t] >= 0
        out[has, t] = weights[np.flatnonzero(has), order[has, t]]
    return out


def _reorder(tips: np.ndarray, order: np.ndarray) -> np.ndarray:
    out = np.full_like(tips, np.nan)
    for t in range(2):
        has = order[:, t] >= 0
        out[has, t] = tips[np.flatnonzero(has), order[has, t]]
    return out


class InstrumentAssociation:
    """Keeps the splitter's instruments apart through a video: each frame's instruments are matched to the tracks
    of the frames before by the overlap of their masks, so an id stays with its instrument where the splitter's
    own numbering (by where each shaft enters the image) would swap two. An instrument that overlaps no track's
    last mask by ``min_iou`` starts a new track; a track unseen for ``max_gap`` frames is closed.

    Where two instruments cross, the splitter sees one: their union. Matched on the whole mask alone, that union
    went to one track and the other was lost, so that when they parted one of them started a new track (3.9 tracks
    per two-instrument sequence, ``docs/bench-downstream.md``). So each track also remembers where its shaft
    enters the image (its pixels within ``border_px`` of the border, from the last frame it was seen alone or its
    share of a merge), which moves slowly while the grippers cross. A mask whose entry covers that of two tracks
    is a merge: it goes to the one whose last tips lie nearest its answer (or the best overlap where no tips are
    given), and the others stay alive, unseen, with what they remembered; when the instruments part, the entries
    tell them apart. :meth:`partition` then shares a merge's pixels out among its instruments, each pixel to the
    one whose own pixels, last known, lie nearest, so that each can still be answered for while they cross."""

    def __init__(self, min_iou: float = 0.1, max_gap: int = 15, border_px: int = 12, merged_cover: float = 0.5):
        self.min_iou, self.max_gap, self.border_px, self.merged_cover = min_iou, max_gap, border_px, merged_cover
        self.last: dict[int, tuple[int, np.ndarray]] = {}  # track id -> (frame index last seen, its mask there)
        self.entry: dict[int, np.ndarray] = {}  # track id -> its mask's border band, the last time it was alone
        self.tips: dict[int, np.ndarray] = {}  # track id -> its last answered tips (2, 2)
        self.own: dict[int, np.ndarray] = {}  # track id -> its own pixels, last known (alone, or its share of a merge)
        self.merges: dict[int, list[int]] = {}  # the last frame's merges: mask index -> its tracks, its own first
        self.next_id = 1

    def _track_stores(self) -> tuple[dict, ...]:
        """What the association remembers per track id: last seen, entry, tips, own pixels."""
        return self.last, self.entry, self.tips, self.own

    def restarted_from(self, k: int) -> "InstrumentAssociation":
        """A new association with these settings that knows only the tracks seen at frame index ``k``, with all
        they remember, and numbers new tracks on from here (the rewind's start)."""
        other = InstrumentAssociation(self.min_iou, self.max_gap, self.border_px, self.merged_cover)
        seen_now = {t for t, (seen, _) in self.last.items() if seen == k}
        for mine, theirs in zip(self._track_stores(), other._track_stores()):
            theirs.update({t: v for t, v in mine.items() if t in seen_now})
        other.next_id = self.next_id
        return other

    def _band(self, mask: np.ndarray) -> np.ndarray:
        band = np.ones(mask.shape, bool)
        b = self.border_px
        band[b:-b, b:-b] = False
        return mask & band

    @staticmethod
    def _iou(a: np.ndarray, b: np.ndarray) -> float:
        if a.shape != b.shape:
            return 0.0
        union = np.count_nonzero(a | b)
        return np.count_nonzero(a & b) / union if union else 0.0

    def assign(self, k: int, masks: Sequence[np.ndarray], tips: Sequence[np.ndarray] | None = None) -> list[int]:
        """Track ids for the instruments ``masks`` (each (H, W) bool) of frame index ``k``; ``tips``, each
        instrument's answer (2, 2) (NaN where none), decide which track a merge of two instruments goes to."""
        from scipy.optimize import linear_sum_assignment

        from tooltipnet.eval.metrics import frame_rmse

        alive = {t for t, (seen, _) in self.last.items() if k - seen <= self.max_gap}
        for store in self._track_stores():
            for t in [t for t in store if t not in alive]:
                del store[t]
        tracks = list(self.last)
        entries = [self._band(m) for m in masks]
        whole = np.array([[self._iou(m, self.last[t][1]) for t in tracks] for m in masks]).reshape(len(masks), -1)
        entry = np.array([[self._iou(e, self.entry[t]) for t in tracks] for e in entries]).reshape(len(masks), -1)
        # which tracks' remembered entry each mask's entry covers: two or more make the mask a merge
        covers = [[t for t in tracks if np.count_nonzero(self.entry[t]) and
                   np.count_nonzero(e & self.entry[t]) >= self.merged_cover * np.count_nonzero(self.entry[t])]
                  for e in entries]
        merged = [len(c) >= 2 for c in covers]
        ids = [0] * len(masks)
        score = whole + entry
        for i in range(len(masks)):
            if merged[i] and tips is not None and np.isfinite(tips[i]).all():
                known = [t for t in covers[i] if t in self.tips]
                if known:  # the answer is for one of the crossing instruments: the track that was nearest it
                    best = min(known, key=lambda t: float(frame_rmse(tips[i], self.tips[t])[0]))
                    score[i, tracks.index(best)] += 2.0
        if score.size:
            for i, j in zip(*linear_sum_assignment(-score)):
                if whole[i, j] >= self.min_iou or entry[i, j] >= self.min_iou:
                    ids[i] = tracks[j]
        self.merges = {}
        for i, m in enumerate(masks):
            if not ids[i]:
                ids[i], self.next_id = self.next_id, self.next_id + 1
            self.last[ids[i]] = (k, m)
            if not merged[i] or ids[i] not in self.entry:
                self.entry[ids[i]] = entries[i]
            if not merged[i]:
                self.own[ids[i]] = m
            if tips is not None and np.isfinite(tips[i]).all():
                self.tips[ids[i]] = np.asarray(tips[i], float)
            if merged[i]:  # the other crossing instruments are inside this mask: keep them, unseen, alive
                self.merges[i] = [ids[i]] + [t for t in covers[i] if t not in ids and t in self.last]
                for t in self.merges[i][1:]:
                    self.last[t] = (k, self.last[t][1])
        return ids

    def partition(self, i: int, mask: np.ndarray) -> np.ndarray | None:
        """For mask ``i`` of the last :meth:`assign`, where it was a merge: an id map (H, W), each of its pixels
        given to the track whose own pixels, last known, lie nearest (0 off the mask); None where it was one
        instrument. Each track's share becomes its own pixels for the next frame, and its border pixels its entry,
        so the shares follow the instruments while they cross."""
        import cv2

        tracks = [t for t in self.merges.get(i, []) if t in self.own]
        if len(tracks) < 2:
            return None
        distance = np.stack([cv2.distanceTransform((~self.own[t]).astype(np.uint8), cv2.DIST_L2, 3)
                             for t in tracks])
        nearest = np.argmin(distance, axis=0)
        owners = np.zeros(mask.shape, np.int32)
        for j, t in enumerate(tracks):
            share = mask & (nearest == j)
            owners[share] = t
            if share.any():
                self.own[t] = share
                if self._band(share).any():  # the shafts slide along the border while the grippers cross
                    self.entry[t] = self._band(share)
        return owners

    def remember_tips(self, track: int, tips: np.ndarray) -> None:
        """A track's answer found after :meth:`assign` (its share of a merge), for the next merge's choice."""
        if np.isfinite(tips).all():
            self.tips[track] = np.asarray(tips, float)


def _looks_like_several(labels: np.ndarray) -> bool:
    """The one-instrument mode's warning check; a map that is not of part labels is the detector's to judge (a
    ``module:function`` detector may take its own), so it only goes unchecked."""
    from tooltipnet.instances import looks_like_several_instruments

    try:
        return looks_like_several_instruments(labels)
    except InputError:
        return False


#: Frames ``run_detector`` holds, at most, to go back through where a video starts with its instruments merged.
MAX_REWIND_FRAMES = 150


def _tracking_split():
    """The splitter as tracking runs it: two shafts run together in a V stay one merged instrument, which the
    association shares out by the instruments it knows from earlier frames. That follows them better than the
    splitter's cut from the labels alone (0.651 against 0.642 of instrument-frames on the pair videos of
    benchmarks/bench_downstream.py; docs/bench-downstream.md, session 17)."""
    from tooltipnet.instances import SplitConfig

    return SplitConfig(cut_v_shafts=False)


def _split_frame_answers(association: InstrumentAssociation, k: int, labels: np.ndarray, results: list,
                         detector: Detector) -> list[TipPrediction]:
    """One frame's instruments as the splitter found them (``results``), each answer under its track id; a union
    of crossing instruments is shared out among them and each share detected alone."""
    from tooltipnet.instances import detect_instance, split_by_instance_map

    track_ids = association.assign(k, [r.instance.mask for r in results], [r.prediction.tips for r in results])
    answers = []
    for i, (r, t) in enumerate(zip(results, track_ids)):
        owners = association.partition(i, r.instance.mask)
        if owners is None:
            answers.append(TipPrediction(r.prediction.tips, r.prediction.confidence, r.prediction.status, t))
            continue
        for share in split_by_instance_map(labels, owners).instances:  # crossing: each its own share
            answers.append(detect_instance(share, detector).prediction)
            association.remember_tips(share.instance_id, answers[-1].tips)
    return answers


def _rewind(forward: InstrumentAssociation, k: int, held: list[tuple[int, np.ndarray]],
            answers_by_frame: list[list[TipPrediction]], detector: Detector) -> None:
    """Go back from frame index ``k``, the first to show the instruments apart, through the ``held`` frames before
    it, which showed one: a second association, started from frame ``k``'s instruments, shares their unions out.
    Its answers replace the forward ones for those frames, under the same ids. The splitter runs again on them:
    holding its results too would double the memory held (two maps a frame), for about 20 ms a frame, once."""
    from tooltipnet.instances import detect_instances

    backward = forward.restarted_from(k)
    for kj, labels in reversed(held):
        results = detect_instances(labels, detector, _tracking_split())[1]
        answers_by_frame[kj] = _split_frame_answers(backward, 2 * k - kj, labels, results, detector)
    forward.next_id = backward.next_id


def run_detector(frames_and_masks: Iterable[tuple[int, np.ndarray]], detector: Detector,
                 progress: bool = False, total: int | None = None,
                 instance_maps: Iterable[np.ndarray] | None = None, split: bool = False, rewind: bool = False,
                 ) -> tuple[np.ndarray, dict[int, dict[str, list]], np.ndarray | None]:
    """Detect tips on each mask -> frame numbers (F,), per instrument ``{"tips", "confidence", "status"}`` lists
    of length F, and the first mask (for plots). With ``instance_maps`` (one (H, W) id map per frame, in the same
    order; e.g. SAM 2's object ids) each frame's instruments are the map's and each id is one track
    (:func:`tooltipnet.instances.detect_instances`). With ``split`` the splitter finds each frame's instruments
    from the part labels and :class:`InstrumentAssociation` links them from frame to frame. ``rewind`` (offline
    only: it changes answers already given) goes back through a video that starts with its instruments merged,
    once it first shows them apart (up to :data:`MAX_REWIND_FRAMES` frames), so that the union can be shared out
    there too."""
    from tqdm import tqdm

    from tooltipnet.instances import detect_instances

    if split and instance_maps is not None:
        raise InputError("instance maps or the splitter: give one way to tell the instruments apart, not both")
    maps = iter(instance_maps) if instance_maps is not None else None
    association = InstrumentAssociation() if split else None
    held: list[tuple[int, np.ndarray]] | None = [] if split and rewind else None  # frames showing one
    frames: list[int] = []
    answers_by_frame: list[list[TipPrediction]] = []
    first_mask = None
    several: list[int] = []  # one-instrument mode: frames that seem to hold more
    swapped = SwappedPartsCheck()
    for k, (frame, labels) in enumerate(tqdm(frames_and_masks, desc="detect", unit="frame", total=total,
                                             disable=not progress)):
        if frames and frame <= frames[-1]:
            check_frame_order([frames[-1], frame], where=f"frame {frame}")
        if first_mask is None:
            first_mask = labels
        frames.append(int(frame))
        swapped.add(f"frame {frame}", labels)
        if association is not None:
            results = detect_instances(labels, detector, _tracking_split())[1]
            answers_by_frame.append(_split_frame_answers(association, k, labels, results, detector))
            if held is not None:
                if len(results) >= 2:
                    if held:
                        _rewind(association, k, held, answers_by_frame, detector)
                    held = None  # from here on the association has seen the instruments apart
                else:
                    held.append((k, labels))
                    del held[:-MAX_REWIND_FRAMES]
        elif maps is None:
            if _looks_like_several(labels):
                several.append(int(frame))
            answers_by_frame.append(as_predictions(detector(labels)))
        else:
            instance_map = next(maps, None)
            if instance_map is None:
                raise InputError(f"frame {frame}: no instance map left (fewer maps than frames)")
            answers_by_frame.append([r.prediction for r in
                                     detect_instances(labels, detector, instance_map=instance_map)[1]])
    if not frames:
        raise InputError("no frames to track")
    swap = swapped.warning()
    if swap:
        warnings.warn(swap, UserWarning, stacklevel=2)
    if several:
        shown = ", ".join(map(str, several[:5])) + (", ..." if len(several) > 5 else "")
        warnings.warn(f"{len(several)} of {len(frames)} frames look as if they hold several instruments (frames "
                      f"{shown}); one track follows whichever the detector answers for: track them apart with "
                      f"--split or --instances", UserWarning, stacklevel=2)
    per_instance: dict[int, dict[str, list]] = {}
    for k, answers in enumerate(answers_by_frame):
        for pred in answers:
            entry = per_instance.setdefault(pred.instance_id, {
                "tips": [np.full((2, 2), np.nan)] * len(frames), "confidence": [np.full(2, np.nan)] * len(frames),
                "status": ["not_seen"] * len(frames)})
            entry["tips"][k], entry["confidence"][k], entry["status"][k] = pred.tips, pred.confidence, pred.status
    return np.array(frames), per_instance, first_mask


def track_masks(frames_and_masks: Iterable[tuple[int, np.ndarray]], detector: Detector, mode: str = "offline",
                measurement_std: float | None = None, accel_std: float | None = None,
                gate: float | None = None, progress: bool = False, total: int | None = None,
                instance_maps: Iterable[np.ndarray] | None = None, split: bool = False, fill_hidden: bool = False,
                fill_options: dict | None = None) -> tuple[list[Trajectory], np.ndarray | None]:
    """Run ``detector`` on every ``(frame number, labels)`` and track each instrument; also return the first mask.
    ``instance_maps``: which instrument each pixel is, one map per frame; ``split``: find the instruments with the
    splitter and link them across frames (:func:`run_detector`; offline, it also goes back through a start where
    the instruments are merged); ``fill_hidden``, ``fill_options``: :func:`track_detections`'s."""
    frames, per_instance, first = run_detector(frames_and_masks, detector, progress, total, instance_maps, split,
                                               rewind=mode == "offline")
    trajectories = []
    for instance_id in sorted(per_instance):
        e = per_instance[instance_id]
        trajectories.append(track_detections(frames, np.array(e["tips"]), np.array(e["confidence"]), mode,
                                             measurement_std, accel_std, gate, status=e["status"],
                                             instance_id=instance_id, fill_hidden=fill_hidden,
                                             fill_options=fill_options))
    return trajectories, first


# --------------------------------------------------------------------------------------------- evaluation


def count_swaps(tracked: np.ndarray, true: np.ndarray, min_separation: float = 10.0) -> int:
    """How often the tracked jaw identity flips against the truth, (F, 2, 2) each, identity order in ``true``.

    Only frames with both tips tracked and the true tips at least ``min_separation`` px apart take part (default
    10 px, the paper's accuracy threshold): closer than that, nearly closed jaws have tips that no mask can tell
    apart. The better pairing is read off in each such frame; a change between two consecutive such frames is
    one swap, so jaws that close and reopen with their identities exchanged count once.
    """
    from tooltipnet.eval.metrics import best_pairing

    tracked, true = np.asarray(tracked, float), np.asarray(true, float)
    ok = np.isfinite(tracked).all(axis=(1, 2)) & np.isfinite(true).all(axis=(1, 2))
    ok &= np.linalg.norm(true[:, 0] - true[:, 1], axis=-1) >= min_separation
    if ok.sum() < 2:
        return 0
    pairing = best_pairing(tracked[ok], true[ok])
    return int(np.count_nonzero(np.diff(pairing.astype(int))))


@dataclass
class InstrumentTrackScore:
    """How well the tracks follow one true instrument: ``track_id``, the track matched to it in most frames (None
    if never); ``frames``, the frames where its two tips are on the image; ``accuracy``, the share of those frames
    where that one track's tips lie within the accuracy threshold (frame RMSE, the better jaw pairing), so a frame
    where another track has taken the instrument over counts as a miss; ``followed``, the share of those frames
    where it is the matched track; ``track_changes``, how often the matched track changes from one matched frame
    to the next (each handover counts, there and back again twice)."""

    instrument: int
    track_id: int | None
    frames: int
    accuracy: float
    followed: float
    track_changes: int


def score_instrument_tracks(trajectories: Sequence[Trajectory], true_tips: np.ndarray, valid: np.ndarray | None = None,
                            match_px: float = 50.0) -> list[InstrumentTrackScore]:
    """Score tracks of several instruments against the truth ``true_tips`` (F, K, 2, 2): frame, instrument, jaw,
    (x, y), in the frames of the trajectories (all tracks of one run share them). ``valid`` (F, K): the frames that
    count per instrument (default: both tips finite). In each frame the tracks are matched one to one to the true
    instruments by the Hungarian method on frame RMSE, a pair closer than ``match_px`` only: a track on the
    instrument but off its tips still follows it, one elsewhere does not."""
    from scipy.optimize import linear_sum_assignment

    from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse

    true_tips = np.asarray(true_tips, float)
    n_frames, k = true_tips.shape[:2]
    valid = np.isfinite(true_tips).all(axis=(2, 3)) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n_frames, k):
        raise InputError(f"valid has shape {valid.shape}, the truth holds {n_frames} frames of {k} instruments")
    tracks = list(trajectories)
    for tr in tracks:
        if len(tr.tips) != n_frames:
            raise InputError(f"track {tr.instance_id} has {len(tr.tips)} frames, the truth {n_frames}")
    # rmse[f, t, i]: track t against true instrument i in frame f (NaN where either has no tip).
    rmse = np.full((n_frames, len(tracks), k), np.nan)
    for t, tr in enumerate(tracks):
        for i in range(k):
            rmse[:, t, i] = frame_rmse(tr.tips, true_tips[:, i])
    matched = np.full((n_frames, k), -1)
    for f in range(n_frames):
        cost = np.where(np.isfinite(rmse[f]), rmse[f], 1e9)
        for t, i in zip(*linear_sum_assignment(cost)):
            if cost[t, i] < match_px:
                matched[f, i] = t
    scores = []
    for i in range(k):
        frames = np.flatnonzero(valid[:, i])
        seq = matched[frames, i]
        seen = seq[seq >= 0]
        if not len(frames) or not len(seen):
            scores.append(InstrumentTrackScore(i, None, len(frames), 0.0, 0.0, 0))
            continue
        best = int(np.bincount(seen).argmax())
        hits = rmse[frames, best, i] < DEFAULT_THRESHOLD_PX  # NaN compares False: no tip is a miss
        scores.append(InstrumentTrackScore(i, tracks[best].instance_id, len(frames), float(hits.mean()),
                                           float((seq == best).mean()), int(np.count_nonzero(np.diff(seen)))))
    return scores


# --------------------------------------------------------------------------------------------- outputs

TRAJECTORY_COLUMNS = ("instrument", "frame", "tip", "x", "y", "speed_px_per_frame", "speed_px_per_s", "confidence",
                      "raw_x", "raw_y", "status", "inferred", "inferred_gap")


def trajectory_rows(trajectories: list[Trajectory], fps: float | None = None) -> list[dict]:
    """CSV rows, one per instrument, frame and tip (empty cells where there is no tip)."""

    def cell(v: float, digits: int = 3) -> str:
        return "" if not np.isfinite(v) else f"{v:.{digits}f}"

    rows = []
    for tr in trajectories:
        speed = tr.speed
        for k, frame in enumerate(tr.frames):
            for t in range(2):
                rows.append({
                    "instrument": tr.instance_id, "frame": int(frame), "tip": t + 1,
                    "x": cell(tr.tips[k, t, 0]), "y": cell(tr.tips[k, t, 1]),
                    "speed_px_per_frame": cell(speed[k, t]),
                    "speed_px_per_s": cell(speed[k, t] * fps) if fps else "",
                    "confidence": cell(tr.confidence[k, t], 4),
                    "raw_x": cell(tr.associated[k, t, 0]), "raw_y": cell(tr.associated[k, t, 1]),
                    "status": tr.status[k], "inferred": int(tr.inferred[k, t]),
                    "inferred_gap": str(int(tr.inferred_gap[k])) if tr.inferred[k, t] else "",
                })
    return rows


def plot_trajectories(path: str | Path, trajectories: list[Trajectory], background: np.ndarray | None,
                      title: str = "", truth: np.ndarray | None = None) -> None:
    """PNG: the tips' paths over the first frame's mask (colour-coded parts), jaw 1 cyan, jaw 2 magenta (several
    tracks: a colour per track, jaw 2 dotted); the detector's raw tips as faint dots. ``truth`` (F, 2, 2)
    optional, drawn as thin white/yellow lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tooltipnet.io.atomic import atomic_path
    from tooltipnet.labels import TIP_COLOURS_PRED, TIP_COLOURS_TRUE, colourize

    if background is not None:
        h, w = background.shape[:2]
    else:
        pts = np.concatenate([t.tips.reshape(-1, 2) for t in trajectories])
        pts = pts[np.isfinite(pts).all(axis=1)]
        w, h = (int(pts[:, 0].max()) + 20, int(pts[:, 1].max()) + 20) if len(pts) else (640, 512)
    fig, ax = plt.subplots(figsize=(8, 8 * h / w), dpi=110)
    if background is not None:
        ax.imshow(colourize(background) // 2 + 30)
    else:
        ax.imshow(np.zeros((h, w, 3), np.uint8))
    several = len(trajectories) > 1  # then a colour per track, jaw 1 solid and jaw 2 dotted
    for n, tr in enumerate(trajectories):
        for t in range(2):
            colour = plt.cm.tab10(n % 10) if several else np.array(TIP_COLOURS_PRED[t]) / 255
            ax.scatter(tr.associated[:, t, 0], tr.associated[:, t, 1], s=3, color=colour, alpha=0.35, linewidths=0)
            ax.plot(tr.tips[:, t, 0], tr.tips[:, t, 1], color=colour, lw=1.6, ls=":" if several and t else "-",
                    label=f"instrument {tr.instance_id} jaw {t + 1}" if several else f"jaw {t + 1}")
            first = np.flatnonzero(np.isfinite(tr.tips[:, t, 0]))
            if first.size:
                ax.plot(*tr.tips[first[0], t], "o", color=colour, ms=6, mec="k")
    if truth is not None:
        for t in range(2):
            ax.plot(truth[:, t, 0], truth[:, t, 1], color=np.array(TIP_COLOURS_TRUE[t]) / 255, lw=0.8, ls="--",
                    label=f"truth jaw {t + 1}")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(title or "tip trajectories over the first frame (dots: detections, lines: output, o: start)",
                 fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def draw_overlay(labels: np.ndarray, trajectories: list[Trajectory], k: int, trail: int = 15) -> np.ndarray:
    """RGB (H, W, 3) of frame index ``k``: the mask, each tip's last ``trail`` output positions, the raw detection
    (small ring) and the output tip (filled dot; a ring with a cross where the tip was put back from the
    neighbouring frames, ``Trajectory.inferred``)."""
    import cv2

    from tooltipnet.labels import TIP_COLOURS_PRED, colourize

    img = np.ascontiguousarray(colourize(labels) // 2 + 30)
    shift = 4  # cv2 draws at sub-pixel positions with fixed-point coordinates

    def pt(p):
        return tuple(int(round(v * (1 << shift))) for v in p)

    for tr in trajectories:
        for t in range(2):
            colour = tuple(int(c) for c in TIP_COLOURS_PRED[t])
            path = tr.tips[max(0, k - trail):k + 1, t]
            for a, b in zip(path[:-1], path[1:]):
                if np.isfinite(a).all() and np.isfinite(b).all():
                    cv2.line(img, pt(a), pt(b), colour, 1, cv2.LINE_AA, shift)
            if np.isfinite(tr.associated[k, t]).all():
                cv2.circle(img, pt(tr.associated[k, t]), 5 << shift, colour, 1, cv2.LINE_AA, shift)
            if np.isfinite(tr.tips[k, t]).all():
                cv2.circle(img, pt(tr.tips[k, t]), 3 << shift, colour, 1 if tr.inferred[k, t] else -1, cv2.LINE_AA,
                           shift)
                if tr.inferred[k, t]:
                    cv2.drawMarker(img, tuple(int(round(v)) for v in tr.tips[k, t]), colour, cv2.MARKER_CROSS, 7)
    if trajectories and img.shape[1] >= 240:
        caption = f"frame {int(trajectories[0].frames[k])}  ring: detection  dot: output ({trajectories[0].mode})"
        cv2.putText(img, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def write_overlay(out: str | Path, frames_and_masks: Iterable[tuple[int, np.ndarray]],
                  trajectories: list[Trajectory], fps: float = 15.0, progress: bool = False,
                  total: int | None = None) -> Path:
    """Overlay video (``.mp4`` / ``.avi``) or, for any other path, a folder of PNG frames."""
    import cv2
    from tqdm import tqdm

    from tooltipnet.io.atomic import atomic_path

    out = Path(out)
    index = {int(f): i for i, f in enumerate(trajectories[0].frames)} if trajectories else {}
    items = tqdm(frames_and_masks, desc="overlay", unit="frame", total=total, disable=not progress)
    if out.suffix.lower() in (".mp4", ".avi"):
        fourcc = cv2.VideoWriter_fourcc(*("mp4v" if out.suffix.lower() == ".mp4" else "MJPG"))
        with atomic_path(out) as tmp:
            writer = None
            try:
                for frame, labels in items:
                    img = draw_overlay(labels, trajectories, index[int(frame)])
                    if writer is None:
                        writer = cv2.VideoWriter(str(tmp), fourcc, fps, (img.shape[1], img.shape[0]))
                        if not writer.isOpened():
                            raise InputError(f"{out}: OpenCV cannot write this video format here; "
                                             "use .avi or a folder")
                    writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            finally:
                if writer is not None:
                    writer.release()
        return out
    out.mkdir(parents=True, exist_ok=True)
    for frame, labels in items:
        img = draw_overlay(labels, trajectories, index[int(frame)])
        with atomic_path(out / f"{int(frame):06d}.png") as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return out
