"""Part masks from COCO instance segmentations of the shaft, wrist and gripper.

A segmentation network (Detectron2, MMDetection) or a labelling tool (CVAT, Label Studio) writes its masks as
COCO JSON: one annotation per part and instrument, its ``segmentation`` a polygon list, an uncompressed RLE
(``counts`` a list) or a compressed one (``counts`` a string). This module turns such a file into one part-label
mask per image, which every other tool reads. pycocotools decodes the segmentations, as COCO's own evaluation does,
so that a polygon is filled exactly as the tool that drew it expects.

Two kinds of file are read:

* a dataset, with ``images``, ``categories`` and ``annotations``;
* a results list (one dict per detection, with ``score``), as networks write for COCO's evaluation. It names
  neither the images nor the categories; they come from the dataset the network was run on (``images_from``).

Per image, the annotations of one part are joined. A pixel that two parts claim goes to the gripper, then the wrist
(:data:`tooltipnet.io.masks.PART_PRIORITY`, as in :func:`tooltipnet.io.masks.merge_part_masks`). Where the
annotations say which instrument each part belongs to (``instance_key``: a field of the annotation or of its
``attributes``, such as CVAT's ``track_id``), an instance map is drawn too, so that two instruments in one frame
need not be told apart from their labels alone (``tooltipnet instruments --instances``).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterator, Mapping

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.masks import PART_PRIORITY, merge_part_masks
from tooltipnet.io.yamlfile import read_json_file
from tooltipnet.labels import INSTRUMENT_PART_NAMES, INSTRUMENT_PARTS, Part

#: Words that name a part in category names, as other datasets spell them. EndoVis 2017's part labels are
#: "Shaft", "Wrist" and "Claspers"; others say "jaws". A category names a part when one of its words (split at
#: anything but letters and digits, any case, plural or not) is one of these, and it names no other part.
PART_WORDS: dict[Part, tuple[str, ...]] = {
    Part.SHAFT: ("shaft",),
    Part.WRIST: ("wrist",),
    Part.GRIPPER: ("gripper", "clasper", "jaw"),
}

#: Detections below this score are left out, as a network's own visualisation leaves them out.
DEFAULT_MIN_SCORE = 0.5


def part_of_category_name(name: str) -> Part | None:
    """The part that a category name names (:data:`PART_WORDS`), or None where it names none or several."""
    words = {w[:-1] if w.endswith("s") else w for w in re.split(r"[^a-z0-9]+", name.lower()) if w}
    named = {part for part, spellings in PART_WORDS.items() if words & set(spellings)}
    return named.pop() if len(named) == 1 else None


@dataclass(frozen=True)
class CocoImage:
    """One image of the file: its id, its ``file_name`` and its size in pixels."""

    image_id: int
    file_name: str
    width: int
    height: int


@dataclass(frozen=True)
class CocoPartMask:
    """The part labels of one image (``labels``, (H, W) uint8), the pixels that two parts claimed
    (``overlap_px``), the parts with no pixel, and the instance map where the file says whose each part is."""

    image: CocoImage
    labels: np.ndarray
    overlap_px: int
    missing: tuple[Part, ...]
    instance_map: np.ndarray | None = None


def _images(doc: dict, path: Path) -> list[CocoImage]:
    images, seen = [], {}
    for entry in doc.get("images", []):
        try:
            image = CocoImage(int(entry["id"]), str(entry["file_name"]), int(entry["width"]), int(entry["height"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: image entry {entry!r:.80} lacks a valid {exc}") from None
        if image.width < 1 or image.height < 1:
            raise InputError(f"{path}: image {image.file_name} has size {image.width}x{image.height}")
        if image.image_id in seen:
            raise InputError(f"{path}: images {seen[image.image_id]} and {image.file_name} share id {image.image_id}")
        seen[image.image_id] = image.file_name
        images.append(image)
    if not images:
        raise InputError(f"{path}: lists no images")
    return images


def _categories(doc: dict, path: Path, given: Mapping[str, str | int] | None) -> tuple[dict[int, Part], dict[int, str]]:
    """Category id -> part, and every category's name by id."""
    names: dict[int, str] = {}
    for entry in doc.get("categories", []):
        try:
            names[int(entry["id"])] = str(entry.get("name", entry["id"]))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: category entry {entry!r:.80} has no valid id") from None
    if given:
        parts: dict[int, Part] = {}
        for part_name, category in given.items():
            part = INSTRUMENT_PART_NAMES.get(str(part_name).strip().lower())
            if part is None:
                raise InputError(f"category {part_name}={category}: the parts are shaft, wrist and gripper")
            ids = [i for i, n in names.items() if n == str(category) or str(i) == str(category)]
            if not ids:
                raise InputError(f"{path}: no category named {category!r} (for the {part_name}); the file has "
                                 + ", ".join(f"{n!r} (id {i})" for i, n in names.items()))
            parts.update({i: part for i in ids})
    else:
        parts = {i: part for i, n in names.items() if (part := part_of_category_name(n)) is not None}
    if Part.GRIPPER not in parts.values():
        raise InputError(f"{path}: no category names the gripper (categories: "
                         + (", ".join(repr(n) for n in names.values()) or "none")
                         + "); say which is, e.g. --category gripper=NAME")
    return parts, names


def _instance_value(ann: dict, key: str) -> Any:
    if key in ann:
        return ann[key]
    attributes = ann.get("attributes")
    if isinstance(attributes, dict) and key in attributes:
        return attributes[key]
    return None


class CocoPartMasks:
    """A COCO segmentation file, read and checked: its images, which category is which part, and per image the
    annotations kept. Nothing is decoded until iterated (one :class:`CocoPartMask` per image, in the file's order
    of images), so that the masks of a long video are held one frame at a time.

    ``categories`` maps parts to category names or ids (``{"gripper": "Claspers"}``); without it the names say
    (:func:`part_of_category_name`). ``images_from`` is the dataset that a results list was predicted on.
    Detections with a ``score`` below ``min_score`` are left out. ``instance_key`` names the annotation field
    (or ``attributes`` entry) that says which instrument a part belongs to; instance ids are then 1, 2, ... in the
    sorted order of its values over the whole file, the same in every frame.
    """

    def __init__(self, path: str | Path, images_from: str | Path | None = None,
                 categories: Mapping[str, str | int] | None = None, min_score: float = DEFAULT_MIN_SCORE,
                 instance_key: str | None = None) -> None:
        self.path = Path(path)
        doc = read_json_file(self.path)
        if isinstance(doc, list):
            if images_from is None:
                raise InputError(f"{self.path}: a results list names no images; give the dataset it was predicted "
                                 "on (--images DATASET.json)")
            meta_path, annotations = Path(images_from), doc
            meta = read_json_file(meta_path)
        elif isinstance(doc, dict) and "annotations" in doc:
            meta_path, meta, annotations = Path(images_from or self.path), doc, doc["annotations"]
            if images_from is not None:
                meta = read_json_file(meta_path)
        else:
            raise InputError(f"{self.path}: not a COCO segmentation file (neither a dict with 'annotations' nor a "
                             "results list)")
        if not isinstance(annotations, list):
            raise InputError(f"{self.path}: 'annotations' is not a list")
        if not isinstance(meta, dict) or "images" not in meta:
            raise InputError(f"{meta_path}: not a COCO dataset (no 'images' list)")
        self.images = _images(meta, meta_path)
        self.part_of_category, self.category_names = _categories(meta, meta_path, categories)
        self.ignored_categories = {i: n for i, n in self.category_names.items() if i not in self.part_of_category}
        self.min_score = float(min_score)
        self.instance_key = instance_key
        by_id = {image.image_id: image for image in self.images}
        self._kept: dict[int, list[tuple[Part, Any, Any]]] = {image.image_id: [] for image in self.images}
        self.below_score = 0
        self.other_categories = 0
        keys = set()
        for k, ann in enumerate(annotations):
            where = f"{self.path}: annotation {ann.get('id', k) if isinstance(ann, dict) else k}"
            if not isinstance(ann, dict) or "segmentation" not in ann:
                raise InputError(f"{where} has no segmentation")
            if ann.get("image_id") not in by_id:
                raise InputError(f"{where} refers to image {ann.get('image_id')!r}, which {meta_path} does not list")
            part = self.part_of_category.get(ann.get("category_id"))
            if part is None:
                self.other_categories += 1
                continue
            score = ann.get("score")
            if score is not None and not isinstance(score, (int, float)):
                raise InputError(f"{where} has a score {score!r} that is not a number")
            if score is not None and score < self.min_score:
                self.below_score += 1
                continue
            instance = None
            if instance_key is not None:
                instance = _instance_value(ann, instance_key)
                if instance is None:
                    raise InputError(f"{where} has no {instance_key!r} to say which instrument it belongs to")
                if not isinstance(instance, (str, int, float)):
                    raise InputError(f"{where}: its {instance_key!r} {instance!r:.40} is not a number or a name")
                keys.add(instance)
            self._check_size(ann["segmentation"], by_id[ann["image_id"]], where)
            self._kept[ann["image_id"]].append((part, ann["segmentation"], instance))
        try:
            self.instance_ids = {key: n + 1 for n, key in enumerate(sorted(keys))}
        except TypeError:  # numbers beside strings
            self.instance_ids = {key: n + 1 for n, key in enumerate(sorted(keys, key=str))}
        self.kept_annotations = sum(len(v) for v in self._kept.values())

    @staticmethod
    def _check_size(segmentation: Any, image: CocoImage, where: str) -> None:
        if isinstance(segmentation, dict):
            size = segmentation.get("size")
            if not isinstance(size, (list, tuple)) or len(size) != 2 or "counts" not in segmentation:
                raise InputError(f"{where}: an RLE segmentation needs 'size' [height, width] and 'counts'")
            if [int(s) for s in size] != [image.height, image.width]:
                raise InputError(f"{where}: its RLE is {size[1]}x{size[0]} px, but image {image.file_name} is "
                                 f"{image.width}x{image.height}")
        elif not isinstance(segmentation, list):
            raise InputError(f"{where}: segmentation is neither a polygon list nor an RLE")

    def __len__(self) -> int:
        return len(self.images)

    def __iter__(self) -> Iterator[CocoPartMask]:
        for image in self.images:
            yield self.part_mask(image)

    def part_mask(self, image: CocoImage) -> CocoPartMask:
        """Decode and merge the kept annotations of one image."""
        source = f"{self.path}: image {image.file_name}"
        decoded = [(part, _decode(segm, image, source), instance) for part, segm, instance in self._kept[image.image_id]]
        union = {}
        for part, mask, _ in decoded:
            union[part] = mask if part not in union else union[part] | mask
        if union:
            merged = merge_part_masks(union, source=source)
            labels, overlap, missing = merged.labels, merged.overlap_px, merged.missing
        else:  # no instrument in view: a mask of background, whose every answer is "no tip"
            labels, overlap, missing = np.zeros((image.height, image.width), np.uint8), 0, INSTRUMENT_PARTS
        instance_map = None
        if self.instance_key is not None:
            instance_map = np.zeros(labels.shape, np.int32)
            for part in reversed(PART_PRIORITY):  # the owner of the part that won the pixel keeps it
                for own, mask, instance in decoded:
                    if own == part:
                        instance_map[mask & (labels == part)] = self.instance_ids[instance]
        return CocoPartMask(image, labels, overlap, missing, instance_map)


def _decode(segmentation: Any, image: CocoImage, source: str) -> np.ndarray:
    """One segmentation as an (H, W) bool mask of the image's size."""
    from pycocotools import mask as coco_mask

    h, w = image.height, image.width
    try:
        if isinstance(segmentation, list):
            polygons = [p for p in segmentation if len(p) >= 6]  # fewer than three points cover no pixel
            if not polygons:
                return np.zeros((h, w), bool)
            rle = coco_mask.merge(coco_mask.frPyObjects([[float(v) for v in p] for p in polygons], h, w))
        elif isinstance(segmentation["counts"], list):
            rle = coco_mask.frPyObjects(segmentation, h, w)
        else:
            counts = segmentation["counts"]
            rle = {"size": [h, w], "counts": counts.encode() if isinstance(counts, str) else counts}
        with warnings.catch_warnings():  # pycocotools 2.0.11 under NumPy 2 warns of its own array protocol
            warnings.simplefilter("ignore", DeprecationWarning)
            mask = coco_mask.decode(rle)
    except (TypeError, ValueError, KeyError) as exc:
        raise InputError(f"{source}: a segmentation pycocotools cannot decode ({exc})") from None
    if mask.ndim == 3:
        mask = mask.max(axis=2)
    if mask.shape != (h, w):
        raise InputError(f"{source}: a segmentation decodes to {mask.shape[1]}x{mask.shape[0]} px, not {w}x{h}")
    return mask.astype(bool)


def mask_path_for(file_name: str, out: Path) -> Path:
    """Where the mask of an image is written: its ``file_name`` below ``out``, with the suffix ``.png``; the
    folders of the name are kept (a video per folder stays one), but none may lead out of ``out``."""
    parts = [p for p in PurePosixPath(file_name.replace("\\", "/")).parts if p not in ("/", "")]
    if not parts or any(p == ".." for p in parts) or re.match(r"^[A-Za-z]:$", parts[0]):
        raise InputError(f"image file name {file_name!r} would be written outside --out")
    return out.joinpath(*parts).with_suffix(".png")


@dataclass
class CocoConversion:
    """What :func:`write_coco_part_masks` wrote."""

    written: list[Path] = field(default_factory=list)
    instance_maps: list[Path] = field(default_factory=list)
    overlap_px: int = 0
    without_gripper: int = 0


def write_coco_part_masks(source: CocoPartMasks, out: str | Path, encoding: str = "indexed",
                          overwrite: bool = False, progress: bool = False) -> CocoConversion:
    """Write one part-label mask per image of ``source`` below ``out`` (:func:`mask_path_for`), and the instance
    maps below ``out/instances`` where ``source`` has them. Every target is checked before the first write: two
    images may not share one, and a file already there is replaced only with ``overwrite``."""
    from tqdm import tqdm

    from tooltipnet.io.masks import check_output_folder, write_instance_map, write_mask

    out = check_output_folder(out, [], "")  # the masks come from a JSON file: no folder of them to clash with
    targets: dict[Path, str] = {}
    for image in source.images:
        target = mask_path_for(image.file_name, out)
        if target in targets:
            raise InputError(f"images {targets[target]} and {image.file_name} would both be written as {target}")
        targets[target] = image.file_name
    instance_dir = out / "instances"
    map_targets = {}
    if source.instance_key is not None:
        if any(t.parent == instance_dir for t in targets):
            raise InputError(f"an image would be written into {instance_dir}, where the instance maps go")
        map_targets = {t: instance_dir / t.relative_to(out) for t in targets}
    if not overwrite:
        there = [t for t in [*targets, *map_targets.values()] if t.exists()]
        if there:
            raise InputError(f"{there[0]} is already there ({len(there)} of the files to write are); "
                             "give --overwrite to replace them, or another --out")
    result = CocoConversion()
    for part_mask, target in tqdm(zip(source, targets), total=len(targets), desc="masks", unit="image",
                                  disable=not progress):
        target.parent.mkdir(parents=True, exist_ok=True)
        write_mask(target, part_mask.labels, encoding)
        result.written.append(target)
        result.overlap_px += part_mask.overlap_px
        result.without_gripper += Part.GRIPPER in part_mask.missing
        if part_mask.instance_map is not None:
            map_path = map_targets[target]
            map_path.parent.mkdir(parents=True, exist_ok=True)
            write_instance_map(map_path, part_mask.instance_map)
            result.instance_maps.append(map_path)
    return result


__all__ = ("PART_WORDS", "DEFAULT_MIN_SCORE", "part_of_category_name", "CocoImage", "CocoPartMask", "CocoPartMasks",
           "mask_path_for", "CocoConversion", "write_coco_part_masks")
