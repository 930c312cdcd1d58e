"""Training data: the simulator's dataset folders, real folders (masks + a keypoint file) and their mixture.

A **simulated folder** has ``annotations.json`` (COCO, :func:`tooltipnet.io.coco.read_coco`), ``split.json`` and
``masks/*.png`` (``docs/architecture.md``). A **real folder** has mask files (in ``masks/`` or at its top) and one
keypoint file (``keypoints.{json,csv,yaml}`` or the only such file there) read by
:func:`tooltipnet.io.keypoints.read_keypoints`; without ``split.json`` all its frames are for training. Masks in
another encoding than the project's labels (SAM 2's object ids) are read through the folder's ``palette.yaml``
(:func:`tooltipnet.io.masks.parse_palette`'s YAML, e.g. ``{gripper: 1, wrist: 2, shaft: 3}``).

Every mask is brought to the model's frame size (nearest-neighbour for labels, :func:`tooltipnet.coords.
resize_points` for the tips), or warped into its gripper frame (``model.frame: gripper``), then augmented:
random horizontal flip and random scale/shift about the frame centre (albumentations), and, with probability
``data.flaw_p``, the real-mask flaws of :mod:`tooltipnet.sim.flaws`.

Albumentations' ``HorizontalFlip`` and ``Affine`` move keypoints exactly as they move pixel centres, which is the
project convention; its ``Resize`` scales keypoints as ``x * s`` (pixel-edge convention) and is therefore not used
(the test in ``tests/test_train_data.py`` checks both facts).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, WeightedRandomSampler

from tooltipnet.coords import resize_points
from tooltipnet.errors import InputError
from tooltipnet.io.masks import MASK_SUFFIXES
from tooltipnet.labels import INSTRUMENT_PARTS, NUM_LABELS, Part
from tooltipnet.models.gripper_frame import GripperFrame, image_fit_frame
from tooltipnet.models.network import ModelConfig
from tooltipnet.training.config import Config, DataConfig

KEYPOINT_SUFFIXES = (".json", ".csv", ".yaml", ".yml")


@dataclass(frozen=True)
class Sample:
    """One training mask: its file, the two tips ``(2, 2)`` in the file's pixels and its size ``(W, H)``;
    ``jaws``: the simulator's jaw map (0 none, 1 jaw 1, 2 jaw 2 per pixel) where the folder has one."""

    path: Path
    tips: np.ndarray
    size: tuple[int, int] | None
    source: str  # "sim" or "real"
    jaws: Path | None = None
    palette: object | None = None  # tooltipnet.io.masks.Palette of a real folder's palette.yaml


def _read_split(folder: Path) -> dict[str, list[int]] | None:
    path = folder / "split.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return {k: [int(i) for i in v] for k, v in doc.items()}
    except (json.JSONDecodeError, TypeError, ValueError, AttributeError):
        raise InputError(f"{path}: not a split file ({{'train': [ids], 'test': [ids]}})") from None


def _sim_samples(folder: Path, split: str) -> list[Sample]:
    from tooltipnet.io.coco import read_coco

    images = read_coco(folder / "annotations.json")
    ids = _read_split(folder) if split != "all" else None
    if ids is not None:
        if split not in ids:
            raise InputError(f"{folder / 'split.json'}: has no {split!r} split")
        wanted = set(ids[split])
        images = [im for im in images if im.image_id in wanted]
    elif split not in ("train", "all"):
        images = []
    jaw_dir = folder / "jaws"
    has_jaws = jaw_dir.is_dir()
    out = []
    several = 0
    for im in images:
        if not im.instances:
            continue
        if len(im.instances) > 1:
            several += 1  # the model takes one instrument per mask: its tips would be another's
            continue
        jaws = jaw_dir / Path(im.file_name).name if has_jaws else None
        out.append(Sample(folder / im.file_name, im.tips.copy(), (im.width, im.height), "sim", jaws))
    if several:
        logging.getLogger("tooltipnet.train").warning(
            "%s: %d images hold several instruments and are left out (training takes one instrument per mask)",
            folder, several)
        if not out:
            raise InputError(f"{folder}: every image holds several instruments; training takes masks of one")
    return out


#: A real folder's masks in another encoding (SAM 2 object ids) say which value is which part in this file.
PALETTE_FILES = ("palette.yaml", "palette.yml")


def _folder_palette(folder: Path):
    from tooltipnet.io.masks import optional_palette

    found = [folder / name for name in PALETTE_FILES if (folder / name).is_file()]
    return optional_palette(found[0], "training") if found else None


def _real_samples(folder: Path, split: str) -> list[Sample]:
    from tooltipnet.io.keypoints import frame_key, frame_matcher, read_labelled

    palette = _folder_palette(folder)  # before the keypoints: a bad palette is the first thing to hear of
    candidates = [p for p in folder.iterdir() if p.suffix.lower() in KEYPOINT_SUFFIXES
                  and p.name not in ("split.json", *PALETTE_FILES)]
    named = [p for p in candidates if p.stem in ("keypoints", "tips", "annotations")]
    if len(named) == 1:
        kp_path = named[0]
    elif len(candidates) == 1:
        kp_path = candidates[0]
    else:
        raise InputError(f"{folder}: expected one keypoint file (keypoints.json/.csv/.yaml), found "
                         f"{len(candidates)}")
    labelled = read_labelled(kp_path, lenient=False)
    mask_dir = folder / "masks" if (folder / "masks").is_dir() else folder
    mask_files = [p for p in sorted(mask_dir.iterdir()) if p.suffix.lower() in MASK_SUFFIXES]
    match = frame_matcher([p.name for p in mask_files], labelled.frames, str(mask_dir), str(kp_path),
                          labelled.issues)
    masks = {key: p for p in mask_files if (key := match(p.name)) is not None}
    ids = _read_split(folder)
    size_of = {frame_key(f): size for f, size in zip(labelled.frames, labelled.sizes)}
    out, several = [], 0
    for key, instruments in labelled.by_frame().items():
        # A frame that labels several instruments (COCO, or SurgPose's PSM1 and PSM3 in one view) shows them all
        # in its mask, so it cannot teach one; an instrument with one tip labelled counts, as it is in view.
        shown = [inst for inst in instruments if np.isfinite(inst.tips).any()]
        if len(shown) > 1:
            several += key in masks
            continue
        if key not in masks or not shown or not np.isfinite(shown[0].tips).all():
            continue
        if ids is not None and split in ids and key.isdigit() and int(key) not in set(ids[split]):
            continue
        out.append(Sample(masks[key], shown[0].tips.copy(), size_of[key], "real", palette=palette))
    if several:
        logging.getLogger("tooltipnet.train").warning(
            "%s: %d images hold several instruments and are left out (training takes one instrument per mask)",
            kp_path, several)
    if ids is None and split != "train":
        return []
    if not out:
        raise InputError(f"{folder}: no mask file matches a frame of {kp_path.name}")
    _warn_if_parts_look_swapped(folder, out)
    return out


def _warn_if_parts_look_swapped(folder: Path, samples: list[Sample], looked_at: int = 64) -> None:
    """Real masks whose shaft and gripper look swapped (SAM 2 object ids read as labels) would teach the model
    the wrong part: a warning in the training log, from up to ``looked_at`` masks spread over the folder."""
    from tooltipnet.io.masks import SwappedPartsCheck

    check = SwappedPartsCheck()
    for s in samples[::max(len(samples) // looked_at, 1)][:looked_at]:
        check.add(s.path.name, read_labels(s.path, s.palette))
    warning = check.warning()
    if warning:
        logging.getLogger("tooltipnet.train").warning(
            "%s: %s (say which value is which part in %s/palette.yaml, or convert them once with "
            "'tooltipnet convert-masks')", folder, warning, folder)


def load_samples(folder: str | Path, split: str = "train") -> list[Sample]:
    """The samples of one dataset folder (simulated if it has ``annotations.json``, else real); ``split`` is a key
    of its ``split.json`` or ``"all"``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such dataset folder")
    if (folder / "annotations.json").is_file():
        return _sim_samples(folder, split)
    return _real_samples(folder, split)


def read_labels(path: Path, palette=None) -> np.ndarray:
    """A mask file -> part labels ``(H, W) uint8``. Plain indexed PNGs (the simulator's) take the fast OpenCV path;
    anything else, and any mask with a ``palette``, goes through :func:`tooltipnet.io.masks.read_mask`, which knows
    every encoding."""
    if palette is not None:
        from tooltipnet.io.masks import read_mask

        return read_mask(path, palette=palette)
    if path.suffix.lower() == ".png":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is not None and img.ndim == 2 and img.dtype == np.uint8 and int(img.max()) < NUM_LABELS:
            return img
    try:
        from tooltipnet.io.masks import read_mask
    except ImportError:  # pragma: no cover - the reader ships with the package
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{path}: not a readable mask image") from None
        return img
    return read_mask(path)


def to_frame(labels: np.ndarray, tips: np.ndarray, frame_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize labels ``(H, W)`` (nearest) and tips ``(2, 2)`` to ``frame_size = (W', H')``."""
    h, w = labels.shape
    if (w, h) == tuple(frame_size):
        return labels, tips
    resized = cv2.resize(labels, tuple(frame_size), interpolation=cv2.INTER_NEAREST)
    return resized, resize_points(tips, (w, h), frame_size)


def build_augmentation(cfg: DataConfig, seed: int | None = None):
    """Albumentations pipeline on ``image = labels (H, W) uint8`` with ``keypoints (2, 2)``; nearest-neighbour so
    labels stay labels; keypoints past the border are kept (a tip may leave the frame)."""
    import albumentations as A

    transforms = []
    if cfg.flip_p > 0:
        transforms.append(A.HorizontalFlip(p=cfg.flip_p))
    if cfg.scale_p > 0:
        transforms.append(A.Affine(scale=tuple(cfg.scale_range), rotate=(-cfg.rotate_deg, cfg.rotate_deg),
                                   translate_percent={"x": (-cfg.translate_frac, cfg.translate_frac),
                                                      "y": (-cfg.translate_frac, cfg.translate_frac)},
                                   interpolation=cv2.INTER_NEAREST, mask_interpolation=cv2.INTER_NEAREST,
                                   border_mode=cv2.BORDER_CONSTANT, fill=0, p=cfg.scale_p))
    return A.Compose(transforms, keypoint_params=A.KeypointParams(format="xy", remove_invisible=False),
                     seed=seed)


class TipDataset(Dataset):
    """Samples -> ``{"labels": (H, W) uint8, "tips": (2, 2) float32, "valid": (2,) bool}`` at the frame size,
    plus ``"jaws": (H, W) uint8`` and ``"has_jaws": bool`` when built with ``jaws=True`` (the jaw map moves with
    the labels through resize and augmentation; zeros and ``has_jaws`` False where a sample has none).

    With ``gripper_frame`` (``model.frame: gripper``: the model's :meth:`ModelConfig.gripper_frame`, so that
    training and inference find one frame) each mask is warped into its gripper frame
    (:mod:`tooltipnet.models.gripper_frame`, side ``frame_size[0]``) instead of resized, the tips with it, and
    ``"px_scale"`` gives image pixels per frame pixel (1 otherwise) so that validation reads in image pixels.

    ``valid`` marks labelled tips. A tip past the frame edge stays valid: the coarse soft-argmax is pulled to the
    nearest edge, and the refiner's crop reaches past the edge (zero padding) to place it.
    """

    def __init__(self, samples: Sequence[Sample], frame_size: tuple[int, int], cfg: DataConfig | None = None,
                 augment: bool = False, seed: int = 0, jaws: bool = False,
                 gripper_frame: Callable[[np.ndarray], GripperFrame | None] | None = None):
        self.samples = list(samples)
        self.jaws = jaws
        self.gripper_frame = gripper_frame
        self.frame_size = tuple(frame_size)
        self.cfg = cfg or DataConfig()
        self.augment = augment
        self.seed = seed
        self.transform = build_augmentation(self.cfg, seed) if augment else None
        self._rng: np.random.Generator | None = None

    @classmethod
    def for_model(cls, samples: Sequence[Sample], model: ModelConfig, cfg: DataConfig, augment: bool = False,
                  seed: int = 0) -> "TipDataset":
        """The dataset a model of config ``model`` trains on: its frame (gripper or image) and size, and jaw maps
        where it has the jaw head."""
        frame = model.gripper_frame if model.frame == "gripper" else None
        return cls(samples, model.frame_size, cfg, augment=augment, seed=seed, jaws=model.jaw_head,
                   gripper_frame=frame)

    def __len__(self) -> int:
        return len(self.samples)

    def reseed(self, seed: int) -> None:
        """Give this copy of the dataset (one per loader worker) its own random streams."""
        self._rng = np.random.default_rng(seed)
        if self.transform is not None:
            self.transform.set_random_seed(seed)

    @property
    def rng(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        return self._rng

    def augment_flaws(self, labels: np.ndarray) -> np.ndarray:
        """With probability ``data.flaw_p``, turn a clean simulated mask into a realistic one
        (:func:`tooltipnet.sim.flaws.make_realistic`); ``flaw_p = 0`` never imports the flaw model."""
        if self.cfg.flaw_p <= 0 or self.rng.random() >= self.cfg.flaw_p:
            return labels
        from tooltipnet.sim.flaws import make_realistic

        return make_realistic(labels, self.rng, strength=self.cfg.flaw_strength)

    def _augment_labels(self, labels: np.ndarray, source: str) -> np.ndarray:
        """The label-level augmentations of a training mask: flaws (simulated masks only), then a dropped wrist."""
        if not self.augment:
            return labels
        if source == "sim":
            labels = self.augment_flaws(labels)
        return self.augment_wrist(labels)

    def augment_wrist(self, labels: np.ndarray) -> np.ndarray:
        """With probability ``data.drop_wrist_p``, the wrist relabelled as shaft or as background (half each)."""
        if self.cfg.drop_wrist_p <= 0 or self.rng.random() >= self.cfg.drop_wrist_p:
            return labels
        into = Part.SHAFT if self.rng.random() < 0.5 else Part.BACKGROUND
        return np.where(labels == Part.WRIST, np.uint8(into), labels).astype(labels.dtype)

    def __getitem__(self, index: int) -> dict:
        s = self.samples[index]
        labels = read_labels(s.path, s.palette)
        if s.size is not None and (labels.shape[1], labels.shape[0]) != tuple(s.size):
            raise InputError(f"{s.path}: mask is {labels.shape[1]}x{labels.shape[0]}, annotations say "
                             f"{s.size[0]}x{s.size[1]}")
        jaws = self._read_jaws(s, labels.shape) if self.jaws else None
        has_jaws = jaws is not None
        px_scale = 1.0
        has_tips = True
        if self.gripper_frame is None:
            labels, tips = to_frame(labels, s.tips, self.frame_size)
            if has_jaws:
                jaws, _ = to_frame(jaws, s.tips, self.frame_size)
            labels = self._augment_labels(labels, s.source)
        else:
            # Flaws first, in the image, so that the gripper frame is found on the flawed mask as at inference.
            labels = self._augment_labels(labels, s.source)
            frame = self.gripper_frame(labels)
            if frame is None:  # a flaw took the gripper: the whole image, no tip to learn
                frame = image_fit_frame(labels.shape, self.frame_size[0])
                tips = np.zeros((2, 2))
                has_tips = False
            else:
                tips = frame.to_frame(s.tips)
            labels = frame.warp(labels)
            if has_jaws:
                jaws = frame.warp(jaws)
            px_scale = 1.0 / frame.scale
        if self.augment:
            extra = {"mask": jaws} if has_jaws else {}
            out = self.transform(image=labels, keypoints=np.asarray(tips, np.float32), **extra)
            labels = out["image"]
            tips = np.asarray(out["keypoints"], np.float64).reshape(2, 2)
            if has_jaws:
                jaws = out["mask"]
        valid = np.isfinite(tips).all(-1) & has_tips
        item = {"labels": torch.from_numpy(np.ascontiguousarray(labels)),
                "tips": torch.from_numpy(np.asarray(tips, np.float32)),
                "valid": torch.from_numpy(valid),
                "px_scale": torch.tensor(px_scale, dtype=torch.float32),
                "index": torch.tensor(index)}  # validation on several devices drops the frames a shard repeats
        if self.jaws:
            if jaws is None:
                jaws = np.zeros_like(labels)
            item["jaws"] = torch.from_numpy(np.ascontiguousarray(jaws))
            item["has_jaws"] = torch.tensor(has_jaws)
        return item

    @staticmethod
    def _read_jaws(sample: Sample, shape: tuple[int, int]) -> np.ndarray | None:
        if sample.jaws is None:
            return None
        jaws = cv2.imread(str(sample.jaws), cv2.IMREAD_UNCHANGED)
        if jaws is None or jaws.shape != shape:
            raise InputError(f"{sample.jaws}: not a jaw map of the mask's size {shape[1]}x{shape[0]}")
        return jaws


def _worker_init(worker_id: int) -> None:
    info = torch.utils.data.get_worker_info()
    seed = int(info.seed % (2**31))
    ds = info.dataset
    for d in (ds.datasets if isinstance(ds, ConcatDataset) else [ds]):
        if isinstance(d, TipDataset):
            d.reseed(seed)


def labels_to_parts(labels: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(B, H, W)`` uint8 labels -> ``(B, 3, H, W)`` one-hot parts (shaft, wrist, gripper), the network input.
    The torch twin of :func:`tooltipnet.labels.one_hot`."""
    return torch.stack([(labels == int(p)) for p in INSTRUMENT_PARTS], dim=1).to(dtype)


def split_train_val(samples: list[Sample], cfg: DataConfig, seed: int) -> tuple[list[Sample], list[Sample]]:
    """Hold out a seeded ``val_fraction`` (at most ``val_max``) of the simulated training masks for validation."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(samples))
    n_val = min(cfg.val_max, int(math.ceil(len(samples) * cfg.val_fraction))) if cfg.val_fraction > 0 else 0
    n_val = min(n_val, max(len(samples) - 1, 0))
    val_idx = set(order[:n_val].tolist())
    train = [s for i, s in enumerate(samples) if i not in val_idx]
    val = [s for i, s in enumerate(samples) if i in val_idx]
    return train, val


def hard_tip_weights(samples: Sequence[Sample], weight: float, min_depth: float) -> np.ndarray:
    """Per sample, ``weight`` where its less plainly shown tip lies ``min_depth`` gripper radii or more from the
    silhouette's outline (:mod:`tooltipnet.eval.depth`: inside it, or off a flawed mask), else 1. Every mask is read
    once (about 5 ms each)."""
    from tqdm import tqdm

    from tooltipnet.eval.depth import frame_depth, tip_depths

    weights = np.ones(len(samples))
    hard = 0
    for i, sample in enumerate(tqdm(samples, desc="tip depth of the training masks", unit="mask", leave=False,
                                    disable=None)):
        # NaN (a tip past the border) compares False: such masks keep weight 1.
        if abs(frame_depth(tip_depths(read_labels(sample.path, sample.palette), sample.tips))) >= min_depth:
            weights[i] = weight
            hard += 1
    logging.getLogger("tooltipnet.train").info("hard tips: %d of %d training masks sampled at weight %g", hard,
                                               len(samples), weight)
    return weights


def _check_files_exist(folder: Path, samples: Sequence[Sample]) -> None:
    """Stop before training where a listed mask is missing: a stat per file (about 95 ms for the 16,000 of the stage-2 mixture), where the
    loader would have stopped at it mid-epoch. A file that is there but corrupt still stops the loader, with its
    name; ``--resume`` goes on from the last epoch's checkpoint once it is fixed."""
    missing = [s.path for s in samples if not s.path.is_file()]
    if missing:
        shown = ", ".join(p.name for p in missing[:3]) + (", ..." if len(missing) > 3 else "")
        raise InputError(f"{folder}: {len(missing)} of the {len(samples)} training masks its annotations list are "
                         f"missing ({shown})")


class TipDataModule(L.LightningDataModule):
    """Training and validation loaders for ``folders`` (sim, real, or both, mixed by concatenation)."""

    def __init__(self, config: Config, folders: Sequence[str | Path]):
        super().__init__()
        self.config = config
        self.folders = [Path(f) for f in folders]
        if not self.folders:
            raise InputError("no dataset folder given (--data DIR)")
        self.train_set: Dataset | None = None
        self.val_set: Dataset | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        cfg = self.config
        train_parts, val_samples = [], []
        for folder in self.folders:
            samples = load_samples(folder, "train")
            if not samples:
                raise InputError(f"{folder}: no training masks")
            _check_files_exist(folder, samples)
            tr, va = split_train_val(samples, cfg.data, cfg.seed)
            if cfg.data.limit_train:
                tr = tr[: cfg.data.limit_train]
            repeat = cfg.data.real_repeat if samples[0].source == "real" else 1
            train_parts.append(TipDataset.for_model(tr * max(repeat, 1), cfg.model, cfg.data, augment=True,
                                                    seed=cfg.seed))
            val_samples += va
        self.train_set = train_parts[0] if len(train_parts) == 1 else ConcatDataset(train_parts)
        self.sample_weights = None
        if cfg.data.hard_tip_weight != 1.0:
            samples = [s for part in train_parts for s in part.samples]
            self.sample_weights = hard_tip_weights(samples, cfg.data.hard_tip_weight, cfg.data.hard_tip_depth)
        # Validation reads no jaw maps: the jaw head's loss is for training only.
        self.val_set = TipDataset.for_model(val_samples, dataclasses.replace(cfg.model, jaw_head=False), cfg.data)

    def _loader(self, ds, shuffle: bool, weights: np.ndarray | None = None) -> DataLoader:
        workers = self.config.data.num_workers
        sampler = None
        if shuffle and weights is not None:
            generator = torch.Generator().manual_seed(self.config.seed)
            sampler = WeightedRandomSampler(torch.as_tensor(weights, dtype=torch.double), len(ds), replacement=True,
                                            generator=generator)
        return DataLoader(ds, batch_size=self.config.train.batch_size, shuffle=shuffle and sampler is None,
                          sampler=sampler, num_workers=workers, persistent_workers=workers > 0,
                          worker_init_fn=_worker_init if workers else None,
                          drop_last=shuffle and len(ds) > self.config.train.batch_size)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True, self.sample_weights)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, False)
