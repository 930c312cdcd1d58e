"""Ground truth for an evaluation: which masks, and where their tips truly are.

Two sources: a tooltipnet dataset folder (``annotations.json`` + ``split.json`` + ``masks/``, see
``docs/architecture.md``), or a folder of masks in any encoding :mod:`tooltipnet.io.masks` reads plus a keypoint
file in any format :mod:`tooltipnet.io.keypoints` reads, matched by frame name (:func:`frame_key`).

Frames that cannot be evaluated at all (no mask file, no true tips, several instruments) are listed in
:attr:`GroundTruth.issues` instead of being evaluated; with ``strict=True`` the first one raises.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from tooltipnet.coords import inside_image
from tooltipnet.errors import InputError
from tooltipnet.io.coco import V_VISIBLE, read_coco
from tooltipnet.io.keypoints import FrameIssue, frame_key, frame_matcher, read_keypoints
from tooltipnet.io.masks import MASK_SUFFIXES, Palette, read_mask_detailed

SPLITS = ("test", "train", "all")


@dataclass
class TruthFrame:
    """One mask to evaluate: its display ``name``, the mask file (or an in-memory label map), the true tips (2, 2),
    and the image size ``(W, H)`` the annotation states, if any."""

    name: str
    tips: np.ndarray
    mask_path: Path | None = None
    labels: np.ndarray | None = None
    size: tuple[int, int] | None = None
    #: Per tip (2,), True where the annotation calls it visible (COCO ``v = 2``); None where it says nothing.
    visible: np.ndarray | None = None

    @property
    def key(self) -> str:
        return frame_key(self.name)

    @property
    def where(self) -> str:
        return str(self.mask_path) if self.mask_path is not None else f"<array {self.name}>"


@dataclass
class GroundTruth:
    """The frames of one dataset. ``identity`` says whether the tips are ordered by jaw (so that the
    identity-aware RMSE means something)."""

    name: str
    frames: list[TruthFrame]
    identity: bool = True
    issues: list[FrameIssue] = field(default_factory=list)
    source: str = "<memory>"
    mask_encoding: str = "auto"
    palette: str | Path | Mapping | Palette | None = None
    #: Frames left out because a true tip lies outside the image (``tips_inside=True``).
    excluded_tips_outside: int = 0

    def read_labels(self, frame: TruthFrame) -> tuple[np.ndarray, int]:
        """Label map (H, W) uint8 and the number of pixels snapped while decoding it."""
        if frame.labels is not None:
            return np.asarray(frame.labels), 0
        result = read_mask_detailed(frame.mask_path, self.mask_encoding, self.palette)
        return result.labels, result.snapped_pixels


def _note(issues: list[FrameIssue], issue: FrameIssue, strict: bool) -> None:
    if strict:
        raise InputError(str(issue))
    issues.append(issue)


def load_dataset_dir(path: str | Path, split: str = "test", name: str | None = None, strict: bool = False,
                     limit: int | None = None, tips_inside: bool = False) -> GroundTruth:
    """A tooltipnet dataset folder; ``split`` is ``test``, ``train`` or ``all``; ``limit`` keeps the first frames.

    ``tips_inside`` keeps only frames whose two true tips lie inside the image (the paper's protocol: each frame
    shows an instrument with two tips); how many were left out is in :attr:`GroundTruth.excluded_tips_outside`."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: no such dataset folder")
    ann_path = root / "annotations.json"
    if not ann_path.is_file():
        raise InputError(f"{root}: not a tooltipnet dataset (no annotations.json); for a folder of masks use "
                         f"--masks DIR --truth FILE")
    if split not in SPLITS:
        raise InputError(f"--split {split!r}: choose one of {', '.join(SPLITS)}")
    images = read_coco(ann_path)
    if split != "all":
        split_path = root / "split.json"
        try:
            splits = json.loads(split_path.read_text())
            wanted = {int(i) for i in splits[split]}
        except FileNotFoundError:
            raise InputError(f"{split_path}: no such file (use --split all to evaluate every frame)") from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{split_path}: no usable {split!r} list ({exc})") from None
        images = [img for img in images if img.image_id in wanted]
    n_before = len(images)
    if tips_inside:
        images = [img for img in images if _tips_inside(img)]
    excluded = n_before - len(images)
    if limit is not None:
        images = images[:limit]
    frames, issues = [], []
    for img in images:
        where = str(root / img.file_name)
        if len(img.instances) > 1:
            _note(issues, FrameIssue(where, img.file_name, f"{len(img.instances)} instruments; the evaluation "
                                     "takes masks of one"), strict)
            continue
        if not np.isfinite(img.tips).all():
            _note(issues, FrameIssue(str(ann_path), img.file_name, "no labelled tips"), strict)
            continue
        frames.append(TruthFrame(img.file_name, img.tips.copy(), root / img.file_name, size=(img.width, img.height),
                                 visible=img.instances[0].visibility == V_VISIBLE))
    return GroundTruth(name or root.name, frames, identity=True, issues=issues, source=str(root),
                       excluded_tips_outside=excluded)


def _tips_inside(img) -> bool:
    """Both true tips on the image: the simulator's flags where present, else the coordinates themselves."""
    flags = img.meta.get("tips_inside")
    if flags is not None:
        return bool(all(flags))
    return bool(inside_image(img.tips, (img.width, img.height)).all())


def load_mask_folder(masks: str | Path, truth: str | Path, name: str | None = None, strict: bool = False,
                     mask_encoding: str = "auto", palette: str | Path | Mapping | Palette | None = None,
                     instrument: str = "PSM1", identity: bool = True, limit: int | None = None) -> GroundTruth:
    """Masks in a folder (any encoding) and their true tips in a keypoint file (COCO, SurgPose YAML or CSV)."""
    folder = Path(masks)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such mask folder")
    kps = read_keypoints(truth, lenient=not strict, instrument=instrument)
    issues = list(kps.issues)
    mask_files: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in MASK_SUFFIXES and not p.name.startswith("."):
            key = frame_key(p.name)
            if key in mask_files:
                raise InputError(f"{folder}: {mask_files[key].name} and {p.name} are the same frame {key!r}")
            mask_files[key] = p
    match = frame_matcher([p.name for p in mask_files.values()], kps.frames, str(folder), str(truth), kps.issues)
    with_issue = {frame_key(i.frame) for i in kps.issues if i.frame}
    index = kps.index()
    frames = []
    met: set[str] = set()
    for p in mask_files.values():
        truth_key = match(p.name)
        row = index.get(truth_key)
        if row is None:
            if truth_key not in with_issue:
                _note(issues, FrameIssue(str(truth), p.name, "no ground truth for this mask"), strict)
            continue
        met.add(truth_key)
        tips = kps.tips[row]
        if not np.isfinite(tips).all():
            _note(issues, FrameIssue(str(truth), kps.frames[row], "a true tip is not labelled (null)"), strict)
            continue
        frames.append(TruthFrame(p.name, tips.copy(), p, size=kps.sizes[row],
                                 visible=None if kps.visible is None else kps.visible[row].copy()))
    for key, row in index.items():
        if key not in met:
            _note(issues, FrameIssue(str(folder), kps.frames[row], "no mask file for this frame"), strict)
    if limit is not None:
        frames = frames[:limit]
    return GroundTruth(name or folder.name, frames, identity, issues, f"{folder} + {truth}", mask_encoding, palette)


def ground_truth_from_arrays(name: str, labels: Mapping[str, np.ndarray], tips: Mapping[str, np.ndarray],
                             identity: bool = True) -> GroundTruth:
    """In-memory ground truth: ``{frame: labels (H, W)}`` and ``{frame: tips (2, 2)}`` with the same keys."""
    missing = sorted(set(labels) ^ set(tips))
    if missing:
        raise InputError(f"{name}: frames {missing[:5]} have a mask or tips but not both")
    frames = [TruthFrame(str(k), np.asarray(tips[k], dtype=np.float64).reshape(2, 2), labels=np.asarray(labels[k]))
              for k in labels]
    return GroundTruth(name, frames, identity, source="<arrays>")
