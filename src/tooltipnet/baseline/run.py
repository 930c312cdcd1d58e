"""Run the SVD baseline over mask files, folders and dataset folders (the library side of ``tooltipnet baseline``)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from tooltipnet.baseline.svd import detect_tips_svd
from tooltipnet.errors import InputError
from tooltipnet.io.keypoints import FrameIssue, Keypoints, frame_key, keypoints_from_predictions
from tooltipnet.io.masks import Palette, read_mask_detailed


def _mask_paths(inputs: Sequence[str | Path], split: str) -> list[tuple[str, Path]]:
    from tooltipnet.eval.truth import load_dataset_dir
    from tooltipnet.io.masks import MASK_SUFFIXES

    found: list[tuple[str, Path]] = []
    for item in map(Path, inputs):
        if item.is_dir() and (item / "annotations.json").is_file():
            truth = load_dataset_dir(item, split)
            found += [(f.name, f.mask_path) for f in truth.frames]
        elif item.is_dir():
            found += [(p.name, p) for p in sorted(item.iterdir())
                      if p.is_file() and p.suffix.lower() in MASK_SUFFIXES and not p.name.startswith(".")]
        elif item.exists():
            found.append((item.name, item))
        else:
            raise InputError(f"{item}: no such file or folder")
    seen: dict[str, Path] = {}
    for name, path in found:
        if frame_key(name) in seen:
            raise InputError(f"{path} and {seen[frame_key(name)]} are the same frame {frame_key(name)!r}; "
                             f"run them separately")
        seen[frame_key(name)] = path
    return found


def run_baseline_on_paths(inputs: Sequence[str | Path], split: str = "all", mask_encoding: str = "auto",
                          palette: str | Path | Mapping | Palette | None = None, strict: bool = False,
                          progress: bool = False) -> tuple[Keypoints, list[FrameIssue], int]:
    """Tips of every mask found, the masks skipped as unreadable (raise instead when ``strict``), and the number of
    pixels snapped to the nearest palette colour (lossy masks)."""
    from tqdm import tqdm

    names, predictions, problems, snapped = [], [], [], 0
    for name, path in tqdm(_mask_paths(inputs, split), desc="svd baseline", unit="mask", disable=not progress,
                           leave=False):
        try:
            decoded = read_mask_detailed(path, mask_encoding, palette)
        except InputError as exc:
            if strict:
                raise
            problems.append(FrameIssue(str(path), name, str(exc).split(": ", 1)[-1]))
            continue
        snapped += decoded.snapped_pixels
        names.append(name)
        predictions.append(detect_tips_svd(decoded.labels))
    return keypoints_from_predictions(names, predictions, "svd"), problems, snapped
