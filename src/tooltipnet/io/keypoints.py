"""Tip keypoints in the formats of the field, read into (and written from) one in-memory form, :class:`Keypoints`.

Formats, picked by suffix (``format="auto"``) or by name:

``coco``      the project's own COCO-keypoints JSON (:mod:`tooltipnet.io.coco`; ``.json``). Predictions keep their
              confidence and status in each image's ``"tooltipnet"`` block.
``surgpose``  SurgPose keypoint YAML (``.yaml``/``.yml``): ``{frame: {id: [x, y] or null}}``; ids 4 and 5 are the
              two jaw tips of PSM1, 11 and 12 those of PSM3. ``null`` is a tip that is not labelled (NaN).
``csv``       plain CSV (``.csv``) with the header ``frame,tip,x,y,confidence`` (``tip`` is 1 or 2; an optional
              ``status`` column follows). Empty ``x, y`` is "no answer" (NaN).

Coordinates are read as they stand, in the project's pixel convention (:mod:`tooltipnet.coords`). SurgPose
publishes no convention for its keypoints; they are taken to mean pixel centres as well.

Bad content (a frame lacking a tip, a non-numeric value) raises an :class:`~tooltipnet.errors.InputError` naming the
file and frame; with ``lenient=True`` such frames are left out and listed in :attr:`Keypoints.issues` instead.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import yaml

from tooltipnet.errors import InputError
from tooltipnet.io.atomic import write_text_atomic
from tooltipnet.io.coco import V_UNLABELLED, V_VISIBLE, AnnotatedImage, TipInstance, read_coco, write_coco

FORMATS = ("auto", "coco", "surgpose", "csv")

#: SurgPose keypoint ids of the two jaw tips, per instrument arm.
SURGPOSE_TIP_IDS: dict[str, tuple[int, int]] = {"PSM1": (4, 5), "PSM3": (11, 12)}

CSV_COLUMNS = ("frame", "tip", "x", "y", "confidence")
_TIP_NAMES = {"1": 0, "2": 1, "jaw1_tip": 0, "jaw2_tip": 1, "jaw1": 0, "jaw2": 1}


def _frame_stem(name: object) -> str:
    text = PurePosixPath(str(name).replace("\\", "/")).name
    return text.rsplit(".", 1)[0] if re.search(r"\.[A-Za-z][A-Za-z0-9]{0,4}$", text) else text


def frame_key(name: object) -> str:
    """The key under which a frame is matched across files: the file stem without folders, and a number without
    its leading zeros, so ``masks/000012.png``, ``000012.png``, ``000012`` and ``12`` all meet."""
    stem = _frame_stem(name)
    return str(int(stem)) if stem.isdigit() else stem


_LAST_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def frame_number(name: object, default: int | None = None) -> int | None:
    """A frame's number: the last number in its name without folders or extension (``masks/frame_0012.png`` and
    ``12`` are frame 12); ``default`` where the name holds none."""
    m = _LAST_NUMBER.search(_frame_stem(name))
    return int(m.group(1)) if m else default


def _unique_numbers(names: Sequence[object]) -> dict[int, object] | None:
    numbers: dict[int, object] = {}
    for name in names:
        n = frame_number(name)
        if n is None or n in numbers:
            return None
        numbers[n] = name
    return numbers


def frame_matcher(mask_names: Sequence[object], truth_frames: Iterable[object], masks_where: str,
                  truth_where: str, issues: Iterable["FrameIssue"] = ()) -> Callable[[object], str | None]:
    """How mask files meet the frames of a keypoint file: ``match(mask_name) -> frame_key`` of its truth frame,
    or ``None`` where it has none. Masks meet frames by :func:`frame_key` wherever one of them does so; where none
    does, by the number in their names (``frame_0012.png`` meets ``12`` or ``img_12``), if every name on both
    sides holds a number of its own. The frames of ``issues`` (those a reader left out) count as the truth's
    frames too, so that their masks meet them and are not reported as lacking a truth. :class:`InputError` where
    they meet neither way, since every mask would go unscored; said before anything is detected, with an example
    of each side."""
    named = [*truth_frames, *(issue.frame for issue in issues if issue.frame)]
    truth_frames = list({frame_key(f): f for f in named}.values())
    truth_keys = {frame_key(f) for f in truth_frames}
    if not mask_names or not truth_frames or any(frame_key(m) in truth_keys for m in mask_names):
        return lambda name: key if (key := frame_key(name)) in truth_keys else None
    mask_numbers, truth_numbers = _unique_numbers(mask_names), _unique_numbers(truth_frames)
    if mask_numbers is not None and truth_numbers is not None and mask_numbers.keys() & truth_numbers.keys():
        by_number = {n: frame_key(f) for n, f in truth_numbers.items()}
        return lambda name: by_number.get(frame_number(name))
    raise InputError(f"{truth_where}: none of its {len(truth_keys)} frames matches one of the {len(mask_names)} "
                     f"masks in {masks_where} (a mask meets a frame by its file name without folders, extension or "
                     f"leading zeros, or else by the last number in each name: mask {frame_key(mask_names[0])!r}, "
                     f"frame {frame_key(truth_frames[0])!r}); name the frames as the mask files are")


@dataclass
class FrameIssue:
    """A frame that could not be used, and why (kept for the report)."""

    file: str
    frame: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: frame {self.frame}: {self.message}"


@dataclass
class Keypoints:
    """Two tips per frame. ``frames`` (N,) names as in the file, ``tips`` (N, 2, 2) pixels (NaN: no tip / no
    answer), ``confidence`` (N, 2) (NaN: unknown), ``status`` (N,) status words ('' when unknown)."""

    frames: list[str]
    tips: np.ndarray
    confidence: np.ndarray | None = None
    status: list[str] | None = None
    source: str = "<memory>"
    issues: list[FrameIssue] = field(default_factory=list)
    sizes: list[tuple[int, int] | None] | None = None  # (W, H) per frame where the file states it (COCO)
    visible: np.ndarray | None = None  # (N, 2) bool: the tip is labelled visible (COCO v = 2); None: not stated

    def __post_init__(self) -> None:
        n = len(self.frames)
        self.frames = [str(f) for f in self.frames]
        self.tips = np.asarray(self.tips, dtype=np.float64).reshape(n, 2, 2)
        self.confidence = (np.full((n, 2), np.nan) if self.confidence is None
                           else np.asarray(self.confidence, dtype=np.float64).reshape(n, 2))
        self.status = [""] * n if self.status is None else [str(s) for s in self.status]
        self.sizes = [None] * n if self.sizes is None else list(self.sizes)
        if self.visible is not None:
            self.visible = np.asarray(self.visible, dtype=bool).reshape(n, 2)
        self._index: dict[str, int] | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def index(self) -> dict[str, int]:
        """``frame_key -> row``; raises InputError when two frames share a key."""
        if self._index is None:
            index: dict[str, int] = {}
            for i, name in enumerate(self.frames):
                key = frame_key(name)
                if key in index:
                    raise InputError(f"{self.source}: frames {self.frames[index[key]]!r} and {name!r} are the same "
                                     f"frame {key!r}")
                index[key] = i
            self._index = index
        return self._index

    def find(self, frame: object) -> int | None:
        return self.index().get(frame_key(frame))


# ---------------------------------------------------------------------------------------------------- helpers


def _number(raw, path: Path, frame: str, what: str) -> float:
    if raw is None or (isinstance(raw, str) and raw.strip() == ""):
        return math.nan
    if isinstance(raw, bool):
        raise InputError(f"{path}: frame {frame}: {what} is {raw!r}, not a number")
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise InputError(f"{path}: frame {frame}: {what} is {raw!r}, not a number") from None
    if math.isinf(value):
        raise InputError(f"{path}: frame {frame}: {what} is infinite")
    return value


def _collect(path: Path, rows: Iterable[tuple[str, object]], lenient: bool, parse) -> tuple[list, list[FrameIssue]]:
    """Run ``parse(frame, raw)`` on every frame, turning its InputErrors into issues when lenient."""
    out, issues = [], []
    for frame, raw in rows:
        try:
            out.append((frame, *parse(frame, raw)))
        except InputError as exc:
            if not lenient:
                raise
            issues.append(FrameIssue(str(path), str(frame), str(exc).split(f"frame {frame}: ", 1)[-1]))
    return out, issues


def _format_for(path: Path, fmt: str) -> str:
    if fmt not in FORMATS:
        raise InputError(f"{path}: unknown keypoint format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt != "auto":
        return fmt
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "coco"
    if suffix in (".yaml", ".yml"):
        return "surgpose"
    if suffix == ".csv":
        return "csv"
    raise InputError(f"{path}: cannot tell the keypoint format from the suffix {suffix or '(none)'}; "
                     f"use .json (COCO), .yaml (SurgPose) or .csv, or give the format")


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a keypoint file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not readable ({exc})") from None


# ---------------------------------------------------------------------------------------------------- SurgPose


def read_surgpose(path: str | Path, instrument: str = "PSM1", lenient: bool = False) -> Keypoints:
    """SurgPose YAML -> the two tips of one arm (``PSM1``: ids 4, 5; ``PSM3``: ids 11, 12) per frame."""
    path = Path(path)
    if instrument not in SURGPOSE_TIP_IDS:
        raise InputError(f"unknown SurgPose instrument {instrument!r}; choose {' or '.join(SURGPOSE_TIP_IDS)}")
    return _surgpose_arm(path, _read_surgpose_doc(path), instrument, lenient)


def _read_surgpose_doc(path: Path) -> dict:
    try:
        doc = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not a readable YAML file ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a SurgPose keypoint file (expected {{frame: {{id: [x, y]}}}})")
    return doc


def _surgpose_arm(path: Path, doc: dict, instrument: str, lenient: bool) -> Keypoints:
    ids = SURGPOSE_TIP_IDS[instrument]

    def parse(frame: str, entry):
        if not isinstance(entry, dict):
            raise InputError(f"{path}: frame {frame}: expected {{id: [x, y] or null}}, got {entry!r:.60}")
        by_id = {str(k).strip(): v for k, v in entry.items()}
        tips = np.full((2, 2), np.nan)
        for k, kp_id in enumerate(ids):
            if str(kp_id) not in by_id:
                raise InputError(f"{path}: frame {frame}: keypoint {kp_id} ({instrument} tip {k + 1}) is missing")
            value = by_id[str(kp_id)]
            if value is None:
                continue
            if not isinstance(value, (list, tuple)) or len(value) < 2:
                raise InputError(f"{path}: frame {frame}: keypoint {kp_id} is {value!r:.60}, not [x, y]")
            tips[k] = [_number(value[0], path, frame, f"keypoint {kp_id} x"),
                       _number(value[1], path, frame, f"keypoint {kp_id} y")]
        return (tips,)

    rows, issues = _collect(path, ((str(f), e) for f, e in doc.items()), lenient, parse)
    return Keypoints([r[0] for r in rows], np.array([r[1] for r in rows]).reshape(-1, 2, 2), source=str(path),
                     issues=issues)


def write_surgpose(path: str | Path, keypoints: Keypoints, instrument: str = "PSM1") -> None:
    """Write one arm's tips as SurgPose YAML (numeric frame names become integer keys, NaN tips ``null``)."""
    write_surgpose_arms(path, {instrument: keypoints})


def write_surgpose_arms(path: str | Path, arms: Mapping[str, Keypoints]) -> None:
    """Write several arms' tips into one SurgPose YAML, as SurgPose labels PSM1 and PSM3 in one view: ``arms``
    maps an arm (``PSM1``, ``PSM3``) to its tips; each frame holds the keypoint ids of every arm that has it."""
    doc: dict = {}
    for instrument, keypoints in arms.items():
        if instrument not in SURGPOSE_TIP_IDS:
            raise InputError(f"unknown SurgPose instrument {instrument!r}; choose {' or '.join(SURGPOSE_TIP_IDS)}")
        for name, tips in zip(keypoints.frames, keypoints.tips):
            key = int(name) if str(name).isdigit() else str(name)
            doc.setdefault(key, {}).update(
                {kp_id: (None if not np.isfinite(t).all() else [float(t[0]), float(t[1])])
                 for kp_id, t in zip(SURGPOSE_TIP_IDS[instrument], tips)})
    write_text_atomic(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


# ---------------------------------------------------------------------------------------------------- CSV


def read_keypoints_csv(path: str | Path, lenient: bool = False) -> Keypoints:
    """CSV ``frame,tip,x,y,confidence[,status]``, one row per tip, two rows per frame."""
    path = Path(path)
    text = _read_text(path)
    reader = csv.reader(io.StringIO(text))
    try:
        rows = [(reader.line_num, r) for r in reader if any(c.strip() for c in r)]
    except csv.Error as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    if not rows:
        raise InputError(f"{path}: empty CSV, expected the header {','.join(CSV_COLUMNS)}")
    header = [c.strip().lower() for c in rows[0][1]]
    if "frame" in header:
        missing = [c for c in ("frame", "tip", "x", "y") if c not in header]
        if missing:
            raise InputError(f"{path}: header lacks the column(s) {', '.join(missing)}")
        body = rows[1:]
    else:  # no header: the columns in their documented order
        header, body = list(CSV_COLUMNS) + ["status"], rows
    col = {name: header.index(name) for name in header}

    def cell(row, name):
        i = col.get(name)
        return row[i].strip() if i is not None and i < len(row) else ""

    grouped: dict[str, list] = {}
    for line_no, row in body:
        grouped.setdefault(cell(row, "frame"), []).append((line_no, row))

    def parse(frame: str, entries):
        if frame == "":
            raise InputError(f"{path}: frame {frame}: row(s) {[ln for ln, _ in entries]} have no frame name")
        tips, conf, status = np.full((2, 2), np.nan), np.full(2, np.nan), ""
        seen = set()
        for line_no, row in entries:
            tip = _TIP_NAMES.get(cell(row, "tip").lower())
            if tip is None:
                raise InputError(f"{path}: frame {frame}: line {line_no}: tip is {cell(row, 'tip')!r}, not 1 or 2")
            if tip in seen:
                raise InputError(f"{path}: frame {frame}: tip {tip + 1} is given twice (line {line_no})")
            seen.add(tip)
            x = _number(cell(row, "x"), path, frame, f"line {line_no}: x")
            y = _number(cell(row, "y"), path, frame, f"line {line_no}: y")
            if math.isnan(x) != math.isnan(y):
                raise InputError(f"{path}: frame {frame}: line {line_no}: only one of x, y is given")
            tips[tip] = (x, y)
            conf[tip] = _number(cell(row, "confidence"), path, frame, f"line {line_no}: confidence")
            status = cell(row, "status") or status
        if len(seen) != 2:
            raise InputError(f"{path}: frame {frame}: tip {2 - min(seen) if seen else 1} is missing (need rows for "
                             f"tips 1 and 2)")
        return tips, conf, status

    parsed, issues = _collect(path, grouped.items(), lenient, parse)
    return Keypoints([r[0] for r in parsed], np.array([r[1] for r in parsed]).reshape(-1, 2, 2),
                     np.array([r[2] for r in parsed]).reshape(-1, 2), [r[3] for r in parsed], str(path), issues)


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.6f}".rstrip("0").rstrip(".")


def write_keypoints_csv(path: str | Path, keypoints: Keypoints) -> None:
    with_status = any(keypoints.status)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(CSV_COLUMNS) + (["status"] if with_status else []))
    for name, tips, conf, status in zip(keypoints.frames, keypoints.tips, keypoints.confidence, keypoints.status):
        for k in range(2):
            row = [name, k + 1, _fmt(tips[k, 0]), _fmt(tips[k, 1]), _fmt(conf[k])]
            writer.writerow(row + ([status] if with_status else []))
    write_text_atomic(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------------- COCO


def read_keypoints_coco(path: str | Path) -> Keypoints:
    """The project's COCO JSON: the first instrument of each image (NaN tips where an image has none)."""
    images = read_coco(path)
    conf, status = [], []
    for img in images:
        meta = img.meta if isinstance(img.meta, dict) else {}
        c = meta.get("confidence")
        try:
            conf.append(np.asarray([np.nan if v is None else v for v in c], dtype=np.float64).reshape(2)
                        if c is not None else np.full(2, np.nan))
        except (TypeError, ValueError):
            raise InputError(f"{path}: image {img.image_id}: confidence {c!r:.60} is not two numbers") from None
        status.append(str(meta.get("status", "")))
    return Keypoints([img.file_name for img in images], np.array([img.tips for img in images]).reshape(-1, 2, 2),
                     np.array(conf).reshape(-1, 2), status, str(path),
                     sizes=[(img.width, img.height) for img in images],
                     visible=np.array([img.instances[0].visibility == V_VISIBLE if img.instances else [False, False]
                                       for img in images]).reshape(-1, 2))


def write_keypoints_coco(path: str | Path, keypoints: Keypoints, image_size: tuple[int, int] | None = None) -> None:
    """``image_size`` (W, H) fills the COCO ``width``/``height`` where the keypoints do not know them (0 else)."""
    images = []
    for i, (name, tips, conf, status, size) in enumerate(
        zip(keypoints.frames, keypoints.tips, keypoints.confidence, keypoints.status, keypoints.sizes)
    ):
        w, h = size or image_size or (0, 0)
        key = frame_key(name)
        file_name = name if re.search(r"\.[A-Za-z][A-Za-z0-9]{0,4}$", name) else f"{name}.png"
        vis = np.where(np.isfinite(tips).all(axis=1), V_VISIBLE, V_UNLABELLED)
        meta = {}
        if np.isfinite(conf).any():
            meta["confidence"] = [None if not math.isfinite(c) else float(c) for c in conf]
        if status:
            meta["status"] = status
        instances = [] if not np.isfinite(tips).any() else [TipInstance(tips, vis)]
        images.append(AnnotatedImage(file_name, int(w), int(h), instances, int(key) if key.isdigit() else i, meta))
    ids = [img.image_id for img in images]
    if len(set(ids)) != len(ids):  # names that are not all numbers: number the images in order
        for i, img in enumerate(images):
            img.image_id = i
    write_coco(path, images)


@dataclass
class LabelledInstrument:
    """One instrument labelled in one frame: ``who`` it is where the file says (a SurgPose arm, ``"track N"`` of
    a COCO ``track_id``; None elsewhere) and its ``tips`` (2, 2), NaN where a tip is not labelled."""

    frame: str
    who: str | None
    tips: np.ndarray


@dataclass
class LabelledFrames:
    """Every frame of a keypoint file in its order, with every instrument labelled in it (:func:`read_labelled`).
    ``sizes`` (W, H) per frame where the file states it (COCO), else None."""

    frames: list[str]
    instruments: list[LabelledInstrument]
    sizes: list[tuple[int, int] | None]
    issues: list[FrameIssue]
    source: str

    def by_frame(self) -> dict[str, list[LabelledInstrument]]:
        """``{frame_key: [instruments]}``, every frame present (an empty list where none is labelled)."""
        out: dict[str, list[LabelledInstrument]] = {frame_key(f): [] for f in self.frames}
        for inst in self.instruments:
            out[frame_key(inst.frame)].append(inst)
        return out


def read_labelled(path: str | Path, lenient: bool = True) -> LabelledFrames:
    """A keypoint file read once, every instrument of every frame kept. COCO: each annotation of an image;
    SurgPose: each arm (PSM1, PSM3) whose ids the frame holds; CSV: one instrument per frame. Bad content is an
    :class:`InputError`, or with ``lenient`` a frame left out and listed in ``issues`` (an arm whose ids a
    SurgPose frame lacks is not in view, not an issue). The readers of several instruments
    (:func:`read_instrument_tips`, :func:`read_instrument_tracks`) and of real training folders are views of
    it."""
    path = Path(path)
    fmt = _format_for(path, "auto")
    if fmt == "coco":
        images = read_coco(path)
        return LabelledFrames([img.file_name for img in images],
                              [LabelledInstrument(img.file_name, None if inst.track_id is None
                                                  else f"track {inst.track_id}", np.asarray(inst.tips, np.float64))
                               for img in images for inst in img.instances],
                              [(img.width, img.height) for img in images], [], str(path))
    if fmt == "surgpose":
        doc = _read_surgpose_doc(path)
        frames = [str(f) for f in doc]
        order = {f: k for k, f in enumerate(frames)}
        instruments, issues = [], []
        for arm in SURGPOSE_TIP_IDS:
            kps = _surgpose_arm(path, doc, arm, lenient=True)
            issues += [i for i in kps.issues if "is missing" not in i.message]  # an arm not in view has no ids
            instruments += [LabelledInstrument(f, arm, t) for f, t in zip(kps.frames, kps.tips)]
        if issues and not lenient:
            raise InputError(str(issues[0]))
        instruments.sort(key=lambda inst: order[inst.frame])  # stable: PSM1 before PSM3 within a frame
        return LabelledFrames(frames, instruments, [None] * len(frames), issues, str(path))
    kps = read_keypoints_csv(path, lenient)
    return LabelledFrames(kps.frames, [LabelledInstrument(f, None, t) for f, t in zip(kps.frames, kps.tips)],
                          [None] * len(kps), list(kps.issues), str(path))


def read_instrument_tips(path: str | Path, lenient: bool = True) -> tuple[dict[str, np.ndarray], list[FrameIssue]]:
    """The tips of every instrument labelled in each frame, for frames with several: ``{frame_key: (K, 2, 2)}``
    and the issues met (:func:`read_labelled`). An instrument with a tip not labelled is left out of its frame
    (its match could not be scored) and listed as an issue."""
    labelled = read_labelled(path, lenient)
    issues = list(labelled.issues)
    out = {}
    for key, instruments in labelled.by_frame().items():
        whole = []
        for k, inst in enumerate(instruments):
            if np.isfinite(inst.tips).all():
                whole.append(inst.tips)
            elif np.isfinite(inst.tips).any():
                issues.append(FrameIssue(labelled.source, inst.frame,
                                         f"{inst.who or f'instrument {k + 1}'}: a tip is not labelled; left out"))
        out[key] = np.array(whole, np.float64).reshape(-1, 2, 2)
    return out, issues


def read_instrument_tracks(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Each instrument's tips through a video, keyed by who it is, for scoring tracks: ``{instrument: {frame_key:
    (2, 2)}}``. SurgPose: one entry per arm with a labelled tip (``PSM1``, ``PSM3``); COCO: one per ``track_id``
    (``track 1``, ...), or a single ``instrument`` where the file has no track ids and one annotation per image;
    CSV: a single ``instrument``. A tip not labelled is NaN."""
    labelled = read_labelled(path)
    named = [inst for inst in labelled.instruments if inst.who is not None]
    tracks: dict[str, dict[str, np.ndarray]] = {}
    if named and len(named) < len(labelled.instruments):
        odd = next(inst for inst in labelled.instruments if inst.who is None)
        raise InputError(f"{path}: {odd.frame} has an annotation without a track_id while others have one; "
                         "cannot tell which instrument it is")
    if not named:
        if any(len(v) > 1 for v in labelled.by_frame().values()):
            raise InputError(f"{path}: images with several annotations and no track_id; cannot tell which "
                             "instrument is which from frame to frame")
    for inst in labelled.instruments:
        tracks.setdefault(inst.who or "instrument", {})[frame_key(inst.frame)] = inst.tips
    tracks = {who: track for who, track in tracks.items()
              if any(np.isfinite(tips).any() for tips in track.values())}
    if not tracks:
        raise InputError(f"{path}: no labelled tips")
    return dict(sorted(tracks.items(), key=lambda kv: (len(kv[0]), kv[0])))  # track 2 before track 10


# ---------------------------------------------------------------------------------------------------- dispatch


def read_keypoints(path: str | Path, format: str = "auto", lenient: bool = False,
                   instrument: str = "PSM1") -> Keypoints:
    """Read a keypoint file in any supported format (see the module docstring)."""
    path = Path(path)
    fmt = _format_for(path, format)
    if fmt == "coco":
        return read_keypoints_coco(path)
    if fmt == "surgpose":
        return read_surgpose(path, instrument, lenient)
    return read_keypoints_csv(path, lenient)


def write_keypoints(path: str | Path, keypoints: Keypoints, format: str = "auto", instrument: str = "PSM1",
                    image_size: tuple[int, int] | None = None) -> None:
    """Write keypoints atomically in the format given or implied by the suffix."""
    path = Path(path)
    fmt = _format_for(path, format)
    if fmt == "coco":
        write_keypoints_coco(path, keypoints, image_size)
    elif fmt == "surgpose":
        write_surgpose(path, keypoints, instrument)
    else:
        write_keypoints_csv(path, keypoints)


def keypoints_from_predictions(frames: Sequence[str], predictions: Sequence, source: str = "<predictions>",
                               sizes: Sequence[tuple[int, int] | None] | None = None) -> Keypoints:
    """Pack :class:`tooltipnet.prediction.TipPrediction` answers, one per frame, for writing."""
    return Keypoints(list(frames), np.array([p.tips for p in predictions]).reshape(-1, 2, 2),
                     np.array([p.confidence for p in predictions]).reshape(-1, 2),
                     [p.status for p in predictions], source, sizes=None if sizes is None else list(sizes))


def keypoints_from_mapping(tips: Mapping[str, np.ndarray], source: str = "<memory>") -> Keypoints:
    """``{frame: (2, 2) tips}`` -> :class:`Keypoints`."""
    names = list(tips)
    return Keypoints(names, np.array([np.asarray(tips[n], dtype=np.float64) for n in names]).reshape(-1, 2, 2),
                     source=source)
