"""One training run: a run folder with its config, checkpoints and logs, resumable after a kill.

Layout of ``RUN/``::

    config.yaml            the full config of the run (a resume reads it back)
    checkpoints/last.ckpt  the latest state (every epoch and every ``checkpoint_every_steps`` steps)
    checkpoints/best-*.ckpt  the best by validation RMSE
    logs/csv/...           Lightning CSV logs (metrics.csv)
    logs/tensorboard/...   TensorBoard events
    train.log              what the run said (incl. "training from scratch" when no pretrained file was given)
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Sequence

import yaml

from tooltipnet.errors import InputError
from tooltipnet.training.config import Config, load_config

log = logging.getLogger("tooltipnet.train")

CHECKPOINT_EVERY_STEPS = 100


def main_process() -> bool:
    """Whether this process is rank 0 of a training run. With ``--devices`` or ``--num-nodes`` above 1, Lightning
    runs the command again once per further device (``LOCAL_RANK``), ``torchrun`` and SLURM set ``RANK`` and
    ``SLURM_PROCID``, and each node has its ``NODE_RANK``; those copies train, but only rank 0 writes the run's
    config and log and says what it does."""
    return all(int(os.environ.get(name) or 0) == 0 for name in ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID"))


def _last_checkpoint_callback():
    import lightning as L

    class LastCheckpoint(L.Callback):
        """``last.ckpt`` at the end of every epoch and every ``every_n_steps`` steps, written to a temporary name
        and renamed, so a kill never leaves a truncated ``last.ckpt`` behind."""

        def __init__(self, path: Path, every_n_steps: int):
            self.path = Path(path)
            self.every_n_steps = every_n_steps

        def _save(self, trainer) -> None:
            tmp = self.path.with_name(self.path.name + ".tmp")
            # The whole state (optimizer, loops, callbacks), which --resume needs; said outright, since Lightning
            # logs a line at every save that leaves it unsaid.
            trainer.save_checkpoint(str(tmp), weights_only=False)
            if trainer.is_global_zero:
                os.replace(tmp, self.path)

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            if self.every_n_steps and trainer.global_step % self.every_n_steps == 0:
                self._save(trainer)

        def on_train_epoch_end(self, trainer, pl_module) -> None:
            self._save(trainer)

    return LastCheckpoint


def _contention_callback():
    import lightning as L

    from tooltipnet import hardware

    class CpuContention(L.Callback):
        """Warns in the run's log when other processes take the cores a CPU run trains on: a run beside another
        torch job can slow down many times over and say nothing (``hardware.ContentionWatch``)."""

        def __init__(self, threads: int, every_s: float | None = None, repeat_s: float | None = None):
            self.threads, self.every_s, self.repeat_s = threads, every_s, repeat_s
            self.watch = None

        def on_train_start(self, trainer, pl_module) -> None:
            if pl_module.device.type == "cpu" and trainer.is_global_zero:
                self.watch = hardware.ContentionWatch("training", self.threads, self.every_s, self.repeat_s)

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            message = self.watch.check() if self.watch is not None else None
            if message:
                log.warning("%s (step %d; this run used %.1f cores since the last look)", message,
                            trainer.global_step, self.watch.own_cores)

    return CpuContention


class _NoCloudLoggerTip(logging.Filter):
    """Drops the tip Lightning prints at every start to install its cloud logger (litlogger): a run here logs to CSV
    and TensorBoard, often on a machine that reaches no network, and the tip said nothing about the run."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in record.getMessage()


def _quiet_lightning() -> None:
    """Keeps out of a run's log what its user can do nothing about: Lightning's cloud-logger tip, and the
    FutureWarning that torch 2.14 raises each time Lightning's own pytree helper builds a ``LeafSpec`` (a
    change for Lightning to make; the filter names its module, so it goes quiet once Lightning moves on)."""
    lightning_info = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not any(isinstance(f, _NoCloudLoggerTip) for f in lightning_info.filters):
        lightning_info.addFilter(_NoCloudLoggerTip())
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                            category=FutureWarning, module=r"lightning\.pytorch\.utilities\._pytree")


def _setup_logging(out: Path) -> None:
    handler = logging.FileHandler(out / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler) for h in log.handlers):
        log.addHandler(logging.StreamHandler())


def init_from_model(net, source: str) -> str:
    """Copy a trained tooltipnet model's weights into ``net`` (same shape, but for the one heatmap of a shared
    head, which starts as the mean of a per-tip model's two); ``"bundled"`` (``BUNDLED``) names the package's own.
    Returns where they came from; :class:`InputError` when they do not fit."""
    from tooltipnet.models.detector import TipDetector, checkpoint_path
    from tooltipnet.models.network import NUM_TIPS

    path = checkpoint_path(source)
    trained = TipDetector.from_checkpoint(path, threads=None, fuse=False).original_net
    theirs, ours = trained.state_dict(), net.state_dict()
    for key in ("head.1.weight", "head.1.bias"):
        # A per-tip model starts a shared-heatmap one: the mean of its two tip maps' logits peaks at both tips.
        if key in theirs and key in ours and theirs[key].shape[0] == NUM_TIPS and ours[key].shape[0] == 1 \
                and theirs[key].shape[1:] == ours[key].shape[1:]:
            theirs[key] = theirs[key].mean(0, keepdim=True)
    wrong = sorted(k for k in ours if k not in theirs or theirs[k].shape != ours[k].shape)
    if wrong:
        raise InputError(f"train.init_from {source}: its {trained.cfg.backbone} network does not fit this model's "
                         f"({len(wrong)} tensors differ, e.g. {wrong[0]}); use the same model section")
    net.load_state_dict(theirs)
    return str(path)


def training_precision(precision: str, accelerator: str) -> str:
    """The Lightning precision a run trains in: ``auto`` resolved by the machine
    (:func:`tooltipnet.hardware.auto_precision`), logged; a bf16 precision on a CPU without bf16 units is kept, with
    a warning that it is slower than float32 there."""
    from tooltipnet.hardware import AUTO_PRECISION, BF16_PRECISIONS, auto_precision, slow_bf16_warning

    if precision == AUTO_PRECISION:
        chosen = auto_precision(accelerator)
        log.info("train.precision auto: %s on this machine", chosen)
        return chosen
    if precision in BF16_PRECISIONS and accelerator == "cpu":
        warning = slow_bf16_warning(f"train.precision {precision}")
        if warning:
            log.warning(warning)
    return precision


def resolve_config(out: Path, config_path: str | None, overrides: Sequence[str], resume: bool) -> Config:
    """The run's config: read back from ``RUN/config.yaml`` on ``--resume``, else from the file and overrides."""
    stored = out / "config.yaml"
    if resume:
        if not stored.is_file():
            raise InputError(f"{out}: nothing to resume (no config.yaml); start the run without --resume")
        return load_config(stored, list(overrides))
    return load_config(config_path, list(overrides))


def train(config_path: str | None, data: Sequence[str], out: str | Path, overrides: Sequence[str] = (),
          resume: bool = False, devices: int | None = None, num_nodes: int | None = None,
          progress: bool = True) -> Path:
    """Train ToolTipNet; returns the path of the best checkpoint."""
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from tooltipnet.training.data import TipDataModule
    from tooltipnet.training.module import TipNetModule

    LastCheckpoint = _last_checkpoint_callback()
    CpuContention = _contention_callback()

    out = Path(out)
    last = out / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise InputError(f"{out}: nothing to resume (no checkpoints/last.ckpt)")
    if not resume and last.is_file():
        raise InputError(f"{out}: holds a run already; add --resume to continue it or pick another --out")
    config = resolve_config(out, config_path, overrides, resume)
    if devices is not None:
        config.train.devices = devices
    if num_nodes is not None:
        config.train.num_nodes = num_nodes
    out.mkdir(parents=True, exist_ok=True)
    _quiet_lightning()
    if main_process():
        (out / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
        _setup_logging(out)
    else:
        log.setLevel(logging.WARNING)
    t = config.train
    torch.set_num_threads(max(int(t.threads), 1))
    os.environ.setdefault("OMP_NUM_THREADS", str(t.threads))
    L.seed_everything(config.seed, workers=True, verbose=False)

    datamodule = TipDataModule(config, data)
    datamodule.setup("fit")
    log.info("data: %d training masks, %d validation masks from %s", len(datamodule.train_set),
             len(datamodule.val_set), ", ".join(str(d) for d in data))
    module = TipNetModule(config.to_dict())
    if t.pretrained and not resume:
        missing = module.net.load_backbone_weights(t.pretrained)
        log.info("backbone weights from %s (%d backbone tensors left at their initialisation)", t.pretrained,
                 len(missing))
    if t.init_from and not resume:
        source = init_from_model(module.net, t.init_from)
        log.info("fine-tuning: every network weight starts from %s", source)
    elif not t.pretrained and not resume:
        log.info("training from scratch: no pretrained backbone file given (train.pretrained)")
    log.info("model %s, frame %s, backbone input %s, refiner %s; %d parameters", config.model.backbone,
             config.model.frame_size, config.model.input_size, config.model.refine,
             sum(p.numel() for p in module.net.parameters()))

    best = ModelCheckpoint(dirpath=out / "checkpoints", filename="best-{epoch:03d}", monitor="val/rmse", mode="min",
                           save_top_k=1, auto_insert_metric_name=False, every_n_epochs=1)
    callbacks = [best, LastCheckpoint(last, CHECKPOINT_EVERY_STEPS), LearningRateMonitor(logging_interval="step"),
                 CpuContention(int(t.threads))]
    if progress:
        callbacks.append(TQDMProgressBar(refresh_rate=10))
    precision = training_precision(t.precision, t.accelerator)
    multi = t.devices * t.num_nodes > 1
    trainer = L.Trainer(
        default_root_dir=out,
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy="ddp" if multi else "auto",
        precision=precision,
        max_epochs=t.epochs,
        max_steps=t.max_steps,
        check_val_every_n_epoch=t.val_every,
        # None when whole: an explicit 1.0 makes Lightning log that it will use 100 % of the batches.
        limit_val_batches=None if t.limit_val_batches == 1.0 else t.limit_val_batches,
        gradient_clip_val=t.grad_clip or None,
        log_every_n_steps=t.log_every,
        num_sanity_val_steps=0,
        logger=[CSVLogger(out / "logs", name="csv", version=0, flush_logs_every_n_steps=max(t.log_every, 1) * 5),
                TensorBoardLogger(out / "logs", name="tensorboard", version=0)],
        callbacks=callbacks,
        enable_progress_bar=progress,
        enable_model_summary=False,
    )
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    best_path = best.best_model_path or str(last)
    log.info("finished: best checkpoint %s (val RMSE %s)", best_path, best.best_model_score)
    return Path(best_path)
