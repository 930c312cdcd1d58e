"""Training configuration: YAML files in ``configs/`` plus ``--set section.key=value`` overrides.

Three sections, ``model`` (:class:`~tooltipnet.models.network.ModelConfig`, the network's shape), ``data``
(:class:`DataConfig`, what the loader and augmentation do) and ``train`` (:class:`TrainConfig`, optimiser,
schedule, loss weights, run), plus ``seed``. Unknown keys in a file or an override are an error naming the key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from tooltipnet.errors import InputError
from tooltipnet.models.network import ModelConfig


@dataclass
class DataConfig:
    val_fraction: float = 0.05  # of each training split held out for validation (the test split stays untouched)
    val_max: int = 400
    flip_p: float = 0.5
    scale_p: float = 0.7
    scale_range: tuple[float, float] = (0.8, 1.25)  # about the frame centre
    translate_frac: float = 0.05
    rotate_deg: float = 0.0  # with the scale/shift: a random turn up to this many degrees either way
    flaw_p: float = 0.0  # share of training masks passed through tooltipnet.sim.flaws.make_realistic
    flaw_strength: float = 1.0
    # Share of training masks whose wrist is relabelled as shaft or as background (half each), as SAM 2 prompted
    # for the shaft and the gripper alone gives them (docs/bench-realistic.md, "Masks without a wrist").
    drop_wrist_p: float = 0.0
    real_repeat: int = 1  # times each real mask appears per epoch in a sim+real mixture
    num_workers: int = 1
    limit_train: int = 0  # 0: all; else the first N training masks (tests, pilots)
    # Sampling weight of training masks whose less plainly shown tip lies hard_tip_depth gripper radii or more from
    # the silhouette's outline (inside it, or off a flawed mask: eval/depth.py); 1: a plain shuffle.
    hard_tip_weight: float = 1.0
    hard_tip_depth: float = 0.1


TIP_ORDERS = ("axis", "axis_along", "best")
#: ``train.precision``: "auto" (tooltipnet.hardware.auto_precision) or one of Lightning's.
PRECISIONS = ("auto", "32", "32-true", "bf16-mixed", "bf16-true", "16-mixed", "16-true", "64", "64-true")


@dataclass
class TrainConfig:
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    min_lr: float = 1e-6
    weight_decay: float = 0.0
    warmup_epochs: float = 0.5
    # Lightning's precision, or "auto": bf16-mixed where the CPU (or GPU) has bf16 units, else 32 (hardware.py)
    precision: str = "auto"
    channels_last: bool = True
    threads: int = 2
    coord_weight: float = 0.1  # paper: 0.1 * L1(coordinates in frame pixels)
    heatmap_weight: float = 100.0  # paper: 100 * MSE(heatmaps)
    refine_coord_weight: float = 0.1
    refine_heatmap_weight: float = 100.0
    refine_jitter_px: float = 6.0  # std of the crop-centre offset from the true tip during training
    refine_jitter_max_px: float = 24.0
    pretrained: str = ""  # local backbone weights file; empty: training from scratch
    init_from: str = ""  # fine-tune: a whole trained model (export folder, .safetensors, .ckpt or "bundled")
    tip_order: str = "axis"  # "axis": channel 0 is the tip right of the wrist->gripper axis; "best": either pairing
    order_margin_px: float = 4.0  # "axis": tips closer than this across the axis fall back to the better pairing
    jaw_weight: float = 1.0  # model.jaw_head: weight of the jaw-coverage loss (training/module.py)
    grad_clip: float = 5.0
    val_every: int = 1
    log_every: int = 20
    max_steps: int = -1  # tests: stop after this many steps (-1: by epochs)
    time_budget_min: float = 0.0  # > 0: the cosine schedule runs on wall time and training stops at the budget
    limit_val_batches: float = 1.0  # share of the validation batches scored each epoch, in (0, 1]
    accelerator: str = "cpu"
    devices: int = 1
    num_nodes: int = 1


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    seed: int = 0

    def to_dict(self) -> dict:
        return {"model": self.model.to_dict(), "data": _plain(dataclasses.asdict(self.data)),
                "train": dataclasses.asdict(self.train), "seed": self.seed}


def _plain(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


SECTIONS = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig}


def _coerce(cls, name: str, value: Any, where: str) -> Any:
    default = {f.name: f for f in fields(cls)}[name]
    sample = getattr(cls(), name)
    try:
        if isinstance(sample, bool):
            if isinstance(value, str):
                low = value.lower()
                if low not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(value)
                return low in ("true", "1", "yes")
            return bool(value)
        if isinstance(sample, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(sample, float):
            return float(value)
        if isinstance(sample, tuple):
            if isinstance(value, str):
                value = yaml.safe_load(value if value.startswith("[") else f"[{value}]")
            return tuple(type(sample[0])(v) for v in value)
        return str(value) if value is not None else ""
    except (TypeError, ValueError):
        raise InputError(f"{where}: {default.name} must be a {type(sample).__name__}, not {value!r}") from None


def config_from_dict(raw: dict, where: str = "config") -> Config:
    if not isinstance(raw, dict):
        raise InputError(f"{where}: not a mapping of sections")
    unknown = sorted(set(raw) - set(SECTIONS) - {"seed"})
    if unknown:
        raise InputError(f"{where}: unknown config key(s) {', '.join(unknown)} "
                         f"(sections: {', '.join(SECTIONS)}, seed)")
    parts = {}
    for section, cls in SECTIONS.items():
        values = raw.get(section) or {}
        if not isinstance(values, dict):
            raise InputError(f"{where}: section {section} is not a mapping")
        names = {f.name for f in fields(cls)}
        bad = sorted(set(values) - names)
        if bad:
            raise InputError(f"{where}: unknown config key {section}.{bad[0]}"
                             f" (known: {', '.join(sorted(names))})")
        parts[section] = cls(**{k: _coerce(cls, k, v, f"{where}: {section}.{k}") for k, v in values.items()})
    seed = raw.get("seed", 0)
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise InputError(f"{where}: seed must be an integer, not {seed!r}") from None
    if parts["train"].tip_order not in TIP_ORDERS:
        raise InputError(f"{where}: train.tip_order {parts['train'].tip_order!r}: choose one of "
                         f"{', '.join(TIP_ORDERS)}")
    if parts["train"].precision not in PRECISIONS:
        raise InputError(f"{where}: train.precision {parts['train'].precision!r}: choose one of "
                         f"{', '.join(PRECISIONS)}")
    if not parts["data"].hard_tip_weight > 0:
        raise InputError(f"{where}: data.hard_tip_weight must be a positive sampling weight, not "
                         f"{parts['data'].hard_tip_weight!r}")
    return Config(parts["model"], parts["data"], parts["train"], seed)


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """``["train.lr=1e-4", "model.refine=false", "seed=3"]`` onto a raw config dict (values parsed as YAML)."""
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for item in overrides:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected key=value, e.g. train.lr=1e-4")
        key, value = item.split("=", 1)
        key = key.strip()
        parsed = yaml.safe_load(value) if value.strip() else ""
        if key == "seed":
            raw["seed"] = parsed
            continue
        section, _, name = key.partition(".")
        if section not in SECTIONS or not name:
            raise InputError(f"--set {item!r}: unknown config key {key!r} (use section.key with a section of "
                             f"{', '.join(SECTIONS)}, or seed)")
        if name not in {f.name for f in fields(SECTIONS[section])}:
            raise InputError(f"--set {item!r}: unknown config key {key!r}")
        raw.setdefault(section, {})
        raw[section] = dict(raw[section] or {})
        raw[section][name] = parsed
    return raw


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> Config:
    """Read a YAML config (``None``: the defaults) and apply ``--set`` overrides."""
    raw: dict = {}
    where = "config"
    if path is not None:
        path = Path(path)
        where = str(path)
        if not path.is_file():
            raise InputError(f"{path}: no such config file")
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    raw = apply_overrides(raw, overrides or [])
    return config_from_dict(raw, where)
