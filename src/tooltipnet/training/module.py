"""The LightningModule: loss, optimiser, schedule and validation metrics around the plain :class:`ToolTipNet`.

Loss (shapes: ``B`` images, ``K = 2`` tips). One gripper label cannot tell the jaws apart, so a pairing of
predicted to true tips fixed by jaw teaches the network the tips' average. Two ways out (``train.tip_order``):

* ``best``: the loss of both pairings, the smaller per image kept. Each map may then stand for either tip, and on
  open jaws both maps may peak on the same, more salient one (with the first CPU model, two thirds of the sim
  test frames over 10 px had both predictions on one tip; many of them are masks that do not show the other).
* ``axis`` (default): a rule the mask itself decides. Map 0 is the tip lying further right of the axis from the
  wrist's centroid to the gripper's, as seen in the image (x right, y down), map 1 the other, so each map has
  one answer. Where the two tips are within ``order_margin_px`` of each other across the axis (closed jaws, jaws
  seen edge-on) the rule would flip at random, and the better pairing is kept instead.

A third way is not a loss but a head (``model.tip_heatmaps: shared``): one heatmap marks both tips, its target the
mean of their Gaussians, decoded into its two modes; the L1 term then takes the better pairing
(:func:`shared_coarse_loss`), and ``tip_order`` does not apply.

Terms:

* coarse: ``coord_weight * L1(coarse tips, true)`` (frame pixels) ``+ heatmap_weight * MSE(heatmaps, Gaussians)``;
* refiner: the same with its own weights, on crops centred on jittered true tips; the crops are built around
  true tip k, so the pairing is fixed by construction;
* jaws (``model.jaw_head``, simulated masks only): ``jaw_weight * BCE(jaw logits, each jaw's coverage of a
  heatmap cell)`` over the cells at the gripper, the better of the two jaw orders per image. The simulator
  knows which gripper pixel is which jaw; a mask does not. Most failures of the second CPU model were open jaws
  whose second tip lies inside the gripper silhouette (a jaw foreshortened towards the camera), which the
  heatmap loss alone never taught the network to find.
"""

from __future__ import annotations

import math
import time

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from tooltipnet.errors import TooltipnetError
from tooltipnet.eval.metrics import frame_rmse, summarize
from tooltipnet.labels import INSTRUMENT_PARTS, Jaw, Part
from tooltipnet.models.codec import heatmap_mse
from tooltipnet.models.network import FUSION_STRIDE, GRIPPER_CHANNEL, ToolTipNet
from tooltipnet.training.config import Config, config_from_dict
from tooltipnet.training.data import labels_to_parts


def axis_order(parts: torch.Tensor, tips: torch.Tensor, margin_px: float, along: bool = False,
               lone_up: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``axis`` tip order of :mod:`this module <tooltipnet.training.module>`: ``parts (B, 3, H, W)``, ``tips
    (B, 2, 2)`` frame pixels -> ``swap (B,)`` (True: tip 1 is the right one) and ``decided (B,)`` (False: the
    rule does not apply, no gripper, or the tips within ``margin_px`` across the axis).

    Where neither wrist nor shaft shows, the axis runs from the frame's top-left corner to the gripper (what
    every model until session 8 trained with), or with ``lone_up`` points up: in a gripper frame built with
    ``model.lone_gripper_axis: border`` that is away from the image border the gripper enters from.

    ``along`` (``train.tip_order: axis_along``): where the tips lie within the margin across the axis but not
    along it, map 0 is the tip further along it (the distal one). Those are mostly a jaw pointing towards or away
    from the camera, whose tip projects inside the other jaw's silhouette; left to the better pairing, both maps
    settle on the far, salient tip."""
    b, _, h, w = parts.shape
    p = parts.float()
    ys = torch.arange(h, dtype=p.dtype, device=p.device)
    xs = torch.arange(w, dtype=p.dtype, device=p.device)

    def centroid(channel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # (B, H, W) -> (B, 2), (B,)
        mass = channel.sum((1, 2))
        cx = (channel.sum(1) * xs).sum(-1) / mass.clamp_min(1e-6)
        cy = (channel.sum(2) * ys).sum(-1) / mass.clamp_min(1e-6)
        return torch.stack([cx, cy], -1), mass

    gripper, g_mass = centroid(p[:, GRIPPER_CHANNEL])
    wrist, w_mass = centroid(p[:, INSTRUMENT_PARTS.index(Part.WRIST)])
    shaft, s_mass = centroid(p[:, INSTRUMENT_PARTS.index(Part.SHAFT)])
    base = torch.where((w_mass > 0)[:, None], wrist, shaft)
    axis = gripper - base
    lone = (w_mass == 0) & (s_mass == 0) & lone_up
    up = torch.tensor([0.0, -1.0], dtype=p.dtype, device=p.device).expand_as(axis)
    axis = torch.where(lone[:, None], up, axis)
    length = axis.norm(dim=-1)
    unit = axis / length.clamp_min(1e-6)[:, None]
    rel = tips.float() - gripper[:, None, :]
    # z of axis x (tip - gripper centroid): with y pointing down, positive is to the right of the axis on screen.
    right = unit[:, None, 0] * rel[..., 1] - unit[:, None, 1] * rel[..., 0]  # (B, 2)
    swap = right[:, 1] > right[:, 0]
    has_axis = (g_mass > 0) & ((length > 1.0) | lone)
    decided = has_axis & ((right[:, 0] - right[:, 1]).abs() >= margin_px)
    if along:
        ahead = (unit[:, None, :] * rel).sum(-1)  # (B, 2) distance along the axis from the gripper centroid
        by_along = has_axis & ~decided & ((ahead[:, 0] - ahead[:, 1]).abs() >= margin_px)
        swap = torch.where(by_along, ahead[:, 1] > ahead[:, 0], swap)
        decided = decided | by_along
    return swap, decided


def masked_l1(pred: torch.Tensor, true: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Per-image L1 ``(B,)`` of tips ``(B, K, 2)``, each tip weighted by ``weight (B, K)``; the mean over the
    ``K * 2`` coordinates."""
    return ((pred - true).abs().sum(-1) * weight).sum(-1) / (2 * true.shape[1])


def coarse_loss(out: dict, tips: torch.Tensor, valid: torch.Tensor, net: ToolTipNet, coord_weight: float,
                heatmap_weight: float, order: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image coarse loss ``(B,)`` and the pairing used ``(B,)`` (True: swapped): the better of the two, or
    ``order = (swap, decided)`` from :func:`axis_order` where it decided."""
    tips_in = net.to_input(tips)
    losses = []
    for pairing in ((0, 1), (1, 0)):
        l1 = masked_l1(out["coarse"], tips[:, pairing], valid[:, pairing].float())
        target = net.codec.encode_torch(tips_in[:, pairing])
        mse = (heatmap_mse(out["heatmaps"], target) * valid[:, pairing].float()).mean(-1)
        losses.append(coord_weight * l1 + heatmap_weight * mse)
    stacked = torch.stack(losses, 0)
    _, which = stacked.min(0)
    which = which.bool()
    if order is not None:
        swap, decided = order
        which = torch.where(decided, swap, which)
    chosen = torch.where(which, stacked[1], stacked[0])
    return chosen, which


def shared_coarse_loss(out: dict, tips: torch.Tensor, valid: torch.Tensor, net: ToolTipNet, coord_weight: float,
                       heatmap_weight: float) -> torch.Tensor:
    """Per-image coarse loss ``(B,)`` of a ``tip_heatmaps: shared`` network: its one heatmap against the mean of
    the true tips' Gaussians (a distribution, as the softmax map is), and the L1 of the better pairing of the two
    decoded tips to the true ones (the decoded tips have no order)."""
    v = valid.float()
    gaussians = net.codec.encode_torch(net.to_input(tips)) * v[..., None, None]
    target = gaussians.sum(1, keepdim=True) / v.sum(1).clamp_min(1.0)[:, None, None, None]
    mse = heatmap_mse(out["heatmaps"], target)[:, 0]
    l1 = torch.stack([masked_l1(out["coarse"], tips[:, pairing], v[:, pairing])
                      for pairing in ((0, 1), (1, 0))]).amin(0)
    return coord_weight * l1 + heatmap_weight * mse


def refine_loss(out: dict, tips: torch.Tensor, valid: torch.Tensor, centres: torch.Tensor, net: ToolTipNet,
                coord_weight: float, heatmap_weight: float) -> torch.Tensor:
    """Per-image refiner loss ``(B,)``; crop k was centred near true tip k."""
    refiner = net.refiner
    # A tip so far past the frame that a crop centred at the frame edge cannot hold it teaches nothing.
    w, h = net.cfg.frame_size
    reach = refiner.crop / 2 - 4
    x, y = tips[..., 0], tips[..., 1]
    within = (x > -0.5 - reach) & (x < w - 0.5 + reach) & (y > -0.5 - reach) & (y < h - 0.5 + reach)
    v = (valid & within).float()
    l1 = masked_l1(out["tips"], tips, v)
    local = tips - refiner.crop_origin(centres)  # true tips in crop pixels
    target = refiner.codec.encode_torch(local)
    mse = (heatmap_mse(out["refine_heatmaps"], target) * valid.float()).mean(-1)
    return coord_weight * l1 + heatmap_weight * mse


def jaw_loss(logits: torch.Tensor, jaws: torch.Tensor, has_jaws: torch.Tensor, cell: int) -> torch.Tensor:
    """Per-image jaw loss ``(B,)``: ``logits (B, 2, h, w)``, ``jaws (B, H, W)`` uint8 jaw ids at frame size with
    ``H = h * cell``; zero where ``has_jaws`` is False. Invariant to which jaw is called 1 (no mask can tell).

    The mean binary cross-entropy over the cells the gripper touches and their neighbours: the rest of the frame
    says nothing about the jaws, and averaged in it would drown the few gripper cells."""
    one_hot = torch.stack([(jaws == int(Jaw.JAW1)), (jaws == int(Jaw.JAW2))], 1).float()
    target = F.avg_pool2d(one_hot, cell)  # coverage in [0, 1]: keeps each jaw's edge to a fraction of a cell
    if target.shape[-2:] != logits.shape[-2:]:
        raise TooltipnetError(f"jaw map {tuple(jaws.shape[-2:])} does not fit the jaw logits "
                              f"{tuple(logits.shape[-2:])} at {cell} px a cell")
    near = F.max_pool2d((target.sum(1, keepdim=True) > 0).float(), 3, stride=1, padding=1)  # (B, 1, h, w)
    cells = near.sum((1, 2, 3)).clamp_min(1.0) * 2

    def bce(t: torch.Tensor) -> torch.Tensor:
        return (F.binary_cross_entropy_with_logits(logits, t, reduction="none") * near).sum((1, 2, 3)) / cells

    return torch.minimum(bce(target), bce(target.flip(1))) * has_jaws.float()


class TipNetModule(L.LightningModule):
    def __init__(self, config: dict):
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.config: Config = config_from_dict(config, "checkpoint config")
        self.net = ToolTipNet(self.config.model)
        if self.config.train.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self._val_pred: list[np.ndarray] = []
        self._val_coarse: list[np.ndarray] = []
        self._val_true: list[np.ndarray] = []
        self._val_scale: list[np.ndarray] = []  # image pixels per frame pixel, so validation reads in image pixels
        self._val_index: list[np.ndarray] = []
        self._epoch_start = time.time()
        self.train_seconds = 0.0  # wall time spent in training (kept across resumes)
        self._last_tick: float | None = None

    def _distributed(self) -> bool:
        """Whether this run trains on several devices (DDP); False outside a trainer, as in a plain loop."""
        return self._trainer is not None and self.trainer.world_size > 1

    def _parts(self, labels: torch.Tensor) -> torch.Tensor:
        parts = labels_to_parts(labels)
        return parts.contiguous(memory_format=torch.channels_last) if self.config.train.channels_last else parts

    def _jittered(self, tips: torch.Tensor) -> torch.Tensor:
        t = self.config.train
        noise = torch.randn_like(tips) * t.refine_jitter_px
        return tips + noise.clamp(-t.refine_jitter_max_px, t.refine_jitter_max_px)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        t = self.config.train
        parts = self._parts(batch["labels"])
        tips, valid = batch["tips"], batch["valid"]
        centres = others = None
        if self.net.refiner is not None:
            centres = self._jittered(tips)
            others = self._jittered(tips).flip(1)
        out = self.net(parts, centres, others)
        if self.net.cfg.tip_heatmaps == "shared":
            order = None
            loss_c = shared_coarse_loss(out, tips, valid, self.net, t.coord_weight, t.heatmap_weight)
        else:
            lone_up = self.net.cfg.frame == "gripper" and self.net.cfg.lone_gripper_axis == "border"
            order = (axis_order(parts, tips, t.order_margin_px, along=t.tip_order == "axis_along", lone_up=lone_up)
                     if t.tip_order in ("axis", "axis_along") else None)
            loss_c, _ = coarse_loss(out, tips, valid, self.net, t.coord_weight, t.heatmap_weight, order)
        loss = loss_c.mean()
        logs = {"train/loss_coarse": loss_c.mean()}
        if order is not None:
            logs["train/axis_order_share"] = order[1].float().mean()
        if self.net.refiner is not None:
            loss_r = refine_loss(out, tips, valid, centres, self.net, t.refine_coord_weight, t.refine_heatmap_weight)
            loss = loss + loss_r.mean()
            logs["train/loss_refine"] = loss_r.mean()
        if "jaw_logits" in out and "jaws" in batch:
            cell = self.net.cfg.coarse_downsample * FUSION_STRIDE
            loss_j = jaw_loss(out["jaw_logits"], batch["jaws"], batch["has_jaws"], cell)
            loss = loss + t.jaw_weight * loss_j.mean()
            logs["train/loss_jaws"] = loss_j.mean()
        if not torch.isfinite(loss):
            raise TooltipnetError(f"training stopped: the loss became {loss.item()} at step {self.global_step} "
                                  f"(epoch {self.current_epoch}); lower train.lr or check the data")
        logs["train/loss"] = loss
        self.log_dict(logs, prog_bar=False, on_step=True, on_epoch=True, batch_size=len(tips),
                      sync_dist=self._distributed())
        self.log("loss", loss, prog_bar=True, on_step=True, on_epoch=False, logger=False)
        return loss

    def on_train_epoch_start(self) -> None:
        self._epoch_start = time.time()

    def on_train_epoch_end(self) -> None:
        self.log("train/epoch_seconds", time.time() - self._epoch_start, sync_dist=self._distributed())

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        out = self.net(self._parts(batch["labels"]))
        self._val_pred.append(out["tips"].float().cpu().numpy())
        self._val_coarse.append(out["coarse"].float().cpu().numpy())
        self._val_true.append(batch["tips"].float().cpu().numpy())
        self._val_scale.append(batch["px_scale"].float().cpu().numpy())
        self._val_index.append(batch["index"].cpu().numpy())

    def _validation_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Per validation frame, in image pixels: the error of the answer and of the coarse stage, and the frame's
        index; on several devices gathered from every one, each frame once (a shard repeats frames to even out
        the shards), so that every rank scores, and picks the best checkpoint by, the whole validation set."""
        if not self._val_true:
            local = (np.zeros(0), np.zeros(0), np.zeros(0, np.int64))
        else:
            true, scale = np.concatenate(self._val_true), np.concatenate(self._val_scale)
            local = (frame_rmse(np.concatenate(self._val_pred), true) * scale,
                     frame_rmse(np.concatenate(self._val_coarse), true) * scale, np.concatenate(self._val_index))
        for kept in (self._val_pred, self._val_coarse, self._val_true, self._val_scale, self._val_index):
            kept.clear()
        if self._distributed():
            import torch.distributed as dist

            shards: list = [None] * dist.get_world_size()
            dist.all_gather_object(shards, local)
            local = tuple(np.concatenate([shard[k] for shard in shards]) for k in range(3))
            _, first = np.unique(local[2], return_index=True)
            local = tuple(a[first] for a in local)
        return local if len(local[2]) else None

    def on_validation_epoch_end(self) -> None:
        frames = self._validation_frames()
        if frames is None:
            return
        rmse, coarse, _ = frames
        s = summarize(rmse)
        # Every rank holds the same figures; sync_dist only tells Lightning so.
        sync = self._distributed()
        self.log_dict({"val/rmse": s.rmse_mean, "val/accuracy": s.accuracy, "val/rmse_median": s.rmse_median,
                       "val/rmse_coarse": float(np.nanmean(coarse))}, prog_bar=False, sync_dist=sync)
        self.log("val_rmse", s.rmse_mean, prog_bar=True, logger=False, sync_dist=sync)

    # -- schedule: cosine over steps, or over wall time on a machine whose speed is not known in advance --------
    def progress(self) -> float:
        """Share of the run done, in [0, 1]: steps over the planned steps, or time over ``time_budget_min``,
        whichever is further (a shared machine may be slower than planned; the schedule still ends annealed)."""
        t = self.config.train
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        done = self.global_step / total
        if t.time_budget_min > 0:
            done = max(done, self.train_seconds / (60.0 * t.time_budget_min))
        return min(done, 1.0)

    def on_train_batch_start(self, batch, batch_idx: int) -> None:
        now = time.time()
        if self._last_tick is not None and now - self._last_tick < 600:  # a gap that long is a kill and resume
            self.train_seconds += now - self._last_tick
        self._last_tick = now
        if self.config.train.time_budget_min > 0 and self._distributed():
            # Rank 0's clock for every rank: the learning rate follows it, and the ranks must stop at one step.
            self.train_seconds = float(self.trainer.strategy.broadcast(self.train_seconds, src=0))

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        budget = self.config.train.time_budget_min
        if budget > 0 and self.train_seconds >= 60.0 * budget and not self.trainer.should_stop:
            self.print(f"time budget of {budget:g} min reached at step {self.global_step}: stopping")
            self.trainer.should_stop = True  # Lightning validates once more, so the best checkpoint sees this

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["train_seconds"] = self.train_seconds

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.train_seconds = float(checkpoint.get("train_seconds", 0.0))

    def configure_optimizers(self):
        t = self.config.train
        opt = torch.optim.Adam(self.net.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        epochs = max(self.trainer.max_epochs or 1, 1)
        warmup = int(round(t.warmup_epochs * total / epochs)) if t.max_steps < 0 else 0
        floor = t.min_lr / t.lr

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            if self._trainer is None:
                return 1.0
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * self.progress()))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
