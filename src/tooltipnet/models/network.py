"""ToolTipNet: part mask in, two jaw tips out.

Data flow (shapes for batch ``B``, ``K = 2`` tips, frame ``W x H``, coarse downsampling ``d``):

``parts (B, 3, H, W)`` one channel per instrument part (shaft, wrist, gripper; :func:`tooltipnet.labels.one_hot`)
  -> area downsampling by ``d`` (average pooling: edges keep their fractional coverage)
  -> timm backbone, ``features_only``, the maps at strides 2, 4, 8, 16
  -> :class:`FusionNeck`: each map projected, brought to stride 4, summed, convolved
  -> :class:`GripperAttention`: a map made from the gripper channel at stride 4 multiplies the fused features
  -> heatmap head ``(B, K, H/(4d), W/(4d))`` -> soft-argmax -> coarse tips ``(B, K, 2)`` in frame pixels
  -> optional :class:`TipRefiner`: a small CNN on a full-resolution crop around each coarse tip predicts a
     fine heatmap and its soft-argmax -> tips ``(B, K, 2)`` in frame pixels.

Why one-hot part channels rather than the colour-coded mask: the labels are categories, not intensities, so each
gets its own channel (no false ordering between "wrist" and "gripper"); three channels also match the ``in_chans``
of ImageNet weights, so a user's pretrained file loads without surgery; and area-resized one-hot channels carry
the sub-pixel position of every edge as a coverage fraction, which is what beats quantisation.

The module knows nothing of optimisers or logging (that is :mod:`tooltipnet.training`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from tooltipnet.errors import InputError
from tooltipnet.models.codec import HeatmapCodec
from tooltipnet.models.gripper_frame import AHEAD, LONE_AXES, GripperFrame, gripper_frame

NUM_TIPS = 2
IN_CHANNELS = 3  # shaft, wrist, gripper
GRIPPER_CHANNEL = 2
FUSION_STRIDE = 4
FUSED_STRIDES = (2, 4, 8, 16)
FRAMES = ("image", "gripper")
TIP_HEATMAPS = ("per_tip", "shared")


@dataclass
class ModelConfig:
    """Everything that fixes the network's shape. Saved as JSON beside exported weights."""

    backbone: str = "resnet18"
    frame_size: tuple[int, int] = (640, 512)  # (W, H) the network works in; other sizes are resized to it
    # "image": the whole mask resized to frame_size; "gripper": a square crop round the gripper, scaled to its size
    # and turned wrist->gripper up (models/gripper_frame.py), frame_size its side
    frame: str = "image"
    gripper_margin: float = 1.4  # "gripper": the crop spans 2 * margin gripper radii
    gripper_ahead: float = AHEAD  # "gripper": its centre lies this many radii ahead of the gripper's centroid
    # "gripper", a mask with no wrist or shaft: "image" keeps the image's orientation, "border" turns the frame
    # away from where the gripper touches the image border (gripper_frame.LONE_AXES)
    lone_gripper_axis: str = "image"
    # "gripper": the frame's radius is at least this many shaft widths (gripper_frame.shaft_width), down to one frame
    # pixel per image pixel; 0 sizes it by the gripper alone (every model until session 25)
    shaft_floor: float = 0.0
    coarse_downsample: int = 4  # frame -> backbone input by area averaging
    neck_channels: int = 64
    head_channels: int = 64
    attention: bool = True
    sigma: float = 1.5  # Gaussian target std, heatmap cells
    refine: bool = True
    refine_crop: int = 64  # full-resolution crop side, pixels (even)
    refine_channels: tuple[int, ...] = (24, 48, 96, 128)
    refine_stride: int = 2
    refine_sigma: float = 1.5  # cells of the refiner's heatmap
    hint_sigma_px: float = 4.0  # the other tip's coarse position, drawn into the crop as a Gaussian
    decode_radius: float = 3.0  # > 0: at inference the coarse soft-argmax looks only this many cells round the peak
    jaw_head: bool = False  # training only: a 1x1 conv on the fused features predicts each jaw's coverage
    # "per_tip": one heatmap per tip (their order taught by train.tip_order); "shared": one heatmap marks both
    # tips and decoding takes its two modes (HeatmapCodec.two_tips), so no order has to be learned.
    tip_heatmaps: str = "per_tip"
    mode_separation: int = 2  # "shared": cells (Chebyshev) between the two modes; closer tips are one blob, split
    second_mode_ratio: float = 0.2  # "shared": a second mode weaker than this share of the first is not a tip

    def __post_init__(self) -> None:
        if self.tip_heatmaps not in TIP_HEATMAPS:
            raise InputError(f"model.tip_heatmaps {self.tip_heatmaps!r}: choose one of {', '.join(TIP_HEATMAPS)}")
        if self.tip_heatmaps == "shared" and self.decode_radius < 1:
            raise InputError("model.decode_radius must be at least 1 cell with tip_heatmaps: shared")
        self.frame_size = tuple(int(v) for v in self.frame_size)
        if self.frame not in FRAMES:
            raise InputError(f"model.frame {self.frame!r}: choose one of {', '.join(FRAMES)}")
        if self.shaft_floor < 0:
            raise InputError(f"model.shaft_floor {self.shaft_floor}: must be 0 (no floor) or more shaft widths")
        if self.lone_gripper_axis not in LONE_AXES:
            raise InputError(f"model.lone_gripper_axis {self.lone_gripper_axis!r}: choose one of "
                             f"{', '.join(LONE_AXES)}")
        if self.frame == "gripper" and self.frame_size[0] != self.frame_size[1]:
            raise InputError(f"model.frame_size {self.frame_size}: the gripper frame is square, give [S, S]")
        self.refine_channels = tuple(int(v) for v in self.refine_channels)
        w, h = self.frame_size
        unit = self.coarse_downsample * FUSION_STRIDE * 8  # backbone needs room for stride 16 (and 32)
        if w % unit or h % unit:
            raise InputError(f"model.frame_size {self.frame_size} must be a multiple of {unit} "
                             f"(coarse_downsample {self.coarse_downsample} x 32)")
        if self.refine_crop % (2 ** (len(self.refine_channels) - 1)) or self.refine_crop % self.refine_stride:
            raise InputError(f"model.refine_crop {self.refine_crop} must be divisible by "
                             f"{2 ** (len(self.refine_channels) - 1)}")

    def gripper_frame(self, labels: np.ndarray) -> GripperFrame | None:
        """This model's gripper frame of a label map (:func:`tooltipnet.models.gripper_frame.gripper_frame`)."""
        return gripper_frame(labels, self.frame_size[0], self.gripper_margin, self.gripper_ahead,
                             lone_axis=self.lone_gripper_axis, shaft_floor=self.shaft_floor)

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` of the backbone's input."""
        return self.frame_size[0] // self.coarse_downsample, self.frame_size[1] // self.coarse_downsample

    def to_dict(self) -> dict:
        d = asdict(self)
        d["frame_size"] = list(self.frame_size)
        d["refine_channels"] = list(self.refine_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown model config key(s): {', '.join(unknown)}")
        return cls(**d)


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FusionNeck(nn.Module):
    """Fuse backbone maps at ``strides`` with ``channels`` (read from timm's ``feature_info``) into one map at
    stride 4: project each with a 1x1 conv, bring it to stride 4 (a strided conv from stride 2, bilinear
    upsampling from coarser ones), sum, then a 3x3 conv."""

    def __init__(self, channels: list[int], strides: list[int], out_channels: int):
        super().__init__()
        self.strides = list(strides)
        branches = []
        for c, s in zip(channels, strides):
            if s < FUSION_STRIDE:
                k = FUSION_STRIDE // s
                branches.append(conv_bn_relu(c, out_channels, k=k + 1 if k > 1 else 1, stride=k))
            else:
                branches.append(conv_bn_relu(c, out_channels, k=1))
        self.branches = nn.ModuleList(branches)
        self.fuse = conv_bn_relu(out_channels, out_channels, k=3)

    def forward(self, feats: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        """``feats`` list of ``(B, C_i, H/s_i, W/s_i)``; ``size = (h, w)`` at stride 4 -> ``(B, out, h, w)``."""
        total = None
        for f, s, branch in zip(feats, self.strides, self.branches):
            y = branch(f)
            if y.shape[-2:] != size:
                y = F.interpolate(y, size=size, mode="bilinear", align_corners=False)
            total = y if total is None else total + y
        return self.fuse(total)


class GripperAttention(nn.Module):
    """Attention in (0, 1) from the gripper coverage at the fused stride: ``(B, 1, h, w) -> (B, 1, h, w)``.

    A few convolutions let the map reach past the gripper's edge (tips are its corners, so the useful cells sit
    on and just around it) instead of being the raw mask itself."""

    def __init__(self, hidden: int = 16):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(1, hidden, 5, padding=2), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 1, 3, padding=1),
        )

    def forward(self, gripper: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(gripper))


class TipRefiner(nn.Module):
    """Second stage: for each tip, a crop ``(C, C)`` of the full-resolution parts centred on the (rounded) coarse
    tip, plus a channel with a Gaussian at the *other* tip's coarse position (so closed jaws, whose two tips share
    a crop, are told apart), goes through a small encoder-decoder CNN; its heatmap at ``refine_stride`` is decoded
    by soft-argmax into the tip inside the crop.

    A hand-written CNN rather than a timm backbone: timm models halve the resolution in their stem and carry
    ImageNet-sized widths, both wrong for a 64-pixel crop whose answer needs pixel precision.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.crop = cfg.refine_crop
        self.hint_sigma = cfg.hint_sigma_px
        chans = cfg.refine_channels
        self.codec = HeatmapCodec((self.crop, self.crop), cfg.refine_stride, cfg.refine_sigma)
        enc = []
        cin = IN_CHANNELS + 1
        for i, c in enumerate(chans):
            enc.append(nn.Sequential(conv_bn_relu(cin, c, stride=1 if i == 0 else 2), conv_bn_relu(c, c)))
            cin = c
        self.encoder = nn.ModuleList(enc)
        # Decoder: back up to the output stride, adding the encoder map of the same stride.
        self.out_level = {1: 0, 2: 1, 4: 2, 8: 3}[cfg.refine_stride]
        dec = []
        for level in range(len(chans) - 1, self.out_level, -1):
            dec.append(nn.ModuleDict({"lateral": nn.Conv2d(chans[level - 1], chans[level], 1),
                                      "conv": conv_bn_relu(chans[level], chans[level - 1])}))
        self.decoder = nn.ModuleList(dec)
        self.head = nn.Sequential(conv_bn_relu(chans[self.out_level], chans[self.out_level]),
                                  nn.Conv2d(chans[self.out_level], 1, 1))

    def crop_origin(self, centres: torch.Tensor) -> torch.Tensor:
        """Frame pixel of the crop's top-left pixel ``(B, K, 2)``; the crop is aligned to whole pixels so it holds
        the frame's pixels exactly (no resampling)."""
        return torch.round(centres.detach()) - self.crop // 2

    def extract(self, parts: torch.Tensor, centres: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
        """``parts (B, 3, H, W)``, ``centres``/``others (B, K, 2)`` frame pixels -> crops ``(B*K, 4, C, C)``.

        Nearest-neighbour ``grid_sample`` at exact pixel centres copies pixels (zeros past the frame); unlike
        Python slicing it runs batched and exports to ONNX."""
        b, _, h, w = parts.shape
        k = centres.shape[1]
        c = self.crop
        origin = self.crop_origin(centres)  # (B, K, 2)
        offs = torch.arange(c, device=parts.device, dtype=parts.dtype)
        px = origin[..., 0:1].to(parts.dtype) + offs  # (B, K, C) frame x of crop columns
        py = origin[..., 1:2].to(parts.dtype) + offs
        gx = (px + 0.5) * (2.0 / w) - 1.0  # align_corners=False normalisation of pixel centres
        gy = (py + 0.5) * (2.0 / h) - 1.0
        grid = torch.stack(torch.broadcast_tensors(gx[:, :, None, :], gy[:, :, :, None]), dim=-1)  # (B,K,C,C,2)
        grid = grid.reshape(b, k * c, c, 2)
        crops = F.grid_sample(parts, grid, mode="nearest", padding_mode="zeros", align_corners=False)
        crops = crops.reshape(b, parts.shape[1], k, c, c).permute(0, 2, 1, 3, 4).reshape(b * k, -1, c, c)
        # Hint: the other tip, in crop pixels.
        rel = (others.detach() - origin).to(parts.dtype).reshape(b * k, 1, 1, 2)
        d2 = (offs[None, None, :] - rel[..., 0]) ** 2  # (BK, 1, C) along x
        e2 = (offs[None, :, None] - rel[..., 1]) ** 2  # (BK, C, 1) along y
        hint = torch.exp(-(d2 + e2) / (2 * self.hint_sigma**2))[:, None]
        return torch.cat([crops, hint], dim=1)

    def forward(self, parts: torch.Tensor, centres: torch.Tensor, others: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> tips ``(B, K, 2)`` frame pixels, heatmaps ``(B, K, C/s, C/s)``."""
        b, k = centres.shape[:2]
        x = self.extract(parts, centres, others)
        feats = []
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        y = feats[-1]
        for i, block in enumerate(self.decoder):
            level = len(feats) - 2 - i
            lateral = block["lateral"](feats[level])
            y = F.interpolate(y, size=lateral.shape[-2:], mode="bilinear", align_corners=False) + lateral
            y = block["conv"](y)
        logits = self.head(y).float()  # (BK, 1, c, c)
        logits = logits.reshape(b, k, *logits.shape[-2:])
        local, heat = self.codec.soft_argmax(logits)  # crop pixels
        tips = local + self.crop_origin(centres).to(local.dtype)
        return tips, heat


class ToolTipNet(nn.Module):
    """Part mask ``(B, 3, H, W)`` at ``frame_size`` -> dict of

    * ``heatmaps`` ``(B, K, h, w)`` coarse heatmaps (``(B, 1, h, w)`` with ``tip_heatmaps: shared``),
      ``coarse`` ``(B, K, 2)`` the tips decoded from them in frame pixels,
    * ``jaw_logits`` ``(B, 2, h, w)`` (training with ``jaw_head`` only): logits of each jaw's coverage of a cell,
    * ``refine_heatmaps`` ``(B, K, c, c)`` and ``tips`` ``(B, K, 2)``: the refined tips (= ``coarse`` without a
      refiner), ``confidence`` ``(B, K)`` the coarse heatmap peak clipped to [0, 1] (a shared map: the mass
      round each tip, :meth:`HeatmapCodec.two_tips`).

    ``refine_centres``/``refine_others`` (``(B, K, 2)``) override where the refiner crops (training crops around
    jittered true tips so both stages learn at once from the first step).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        import timm  # heavy: imported where the network is built

        self.cfg = cfg
        try:
            # pretrained=False always: no hub is reachable; ImageNet weights come from a local file if the user has
            # one (see load_backbone_weights).
            probe = timm.create_model(cfg.backbone, pretrained=False, features_only=True, in_chans=IN_CHANNELS)
            reductions = probe.feature_info.reduction()
            missing = [s for s in FUSED_STRIDES if s not in reductions]
            if missing:
                raise InputError(f"model.backbone {cfg.backbone!r} has no feature maps at stride(s) {missing}")
            # Build again with only the levels the neck fuses, so the deepest stage (stride 32) is not computed.
            wanted = tuple(reductions.index(s) for s in FUSED_STRIDES)
            del probe
            self.backbone = timm.create_model(cfg.backbone, pretrained=False, features_only=True,
                                              in_chans=IN_CHANNELS, out_indices=wanted)
        except (RuntimeError, KeyError) as exc:
            raise InputError(f"model.backbone {cfg.backbone!r}: {exc}") from None
        info = self.backbone.feature_info
        if info.reduction() != list(FUSED_STRIDES):
            raise InputError(f"model.backbone {cfg.backbone!r} gives strides {info.reduction()}, not {FUSED_STRIDES}")
        channels = info.channels()
        self.neck = FusionNeck(channels, list(FUSED_STRIDES), cfg.neck_channels)
        self.attention = GripperAttention() if cfg.attention else None
        self.head = nn.Sequential(conv_bn_relu(cfg.neck_channels, cfg.head_channels),
                                  nn.Conv2d(cfg.head_channels, self.heatmap_channels, 1))
        self.codec = HeatmapCodec(cfg.input_size, FUSION_STRIDE, cfg.sigma)
        self.refiner = TipRefiner(cfg) if cfg.refine else None
        # Auxiliary target where the simulator knows which gripper pixel is which jaw: a jaw pointing at the camera
        # hides its tip inside the gripper silhouette, and the heatmaps alone never learned where (see
        # training/module.py, jaw_loss). Not computed at inference, so exports and latency are unchanged.
        self.jaw_head = nn.Conv2d(cfg.neck_channels, NUM_TIPS, 1) if cfg.jaw_head else None

    @property
    def heatmap_channels(self) -> int:
        return 1 if self.cfg.tip_heatmaps == "shared" else NUM_TIPS

    def load_backbone_weights(self, path: str) -> list[str]:
        """Load ImageNet (or other) backbone weights from a local ``.safetensors``/``.pth`` file; returns the keys
        that did not fit. Raises :class:`InputError` for an unreadable file."""
        from tooltipnet.models.weights import read_state_dict

        state = read_state_dict(path)
        own = self.backbone.state_dict()
        usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        if not usable:
            raise InputError(f"{path}: no tensor fits backbone {self.cfg.backbone}")
        self.backbone.load_state_dict(usable, strict=False)
        return sorted(set(own) - set(usable))

    def to_frame(self, points: torch.Tensor) -> torch.Tensor:
        """Backbone-input pixels -> frame pixels (``coords.resize_points`` for an integer factor)."""
        d = float(self.cfg.coarse_downsample)
        return (points + 0.5) * d - 0.5

    def to_input(self, points: torch.Tensor) -> torch.Tensor:
        """Frame pixels -> backbone-input pixels, the inverse of :meth:`to_frame`."""
        d = float(self.cfg.coarse_downsample)
        return (points + 0.5) / d - 0.5

    def forward(self, parts: torch.Tensor, refine_centres: torch.Tensor | None = None,
                refine_others: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        d = self.cfg.coarse_downsample
        x = F.avg_pool2d(parts, d) if d > 1 else parts
        feats = self.backbone(x)
        size = (x.shape[-2] // FUSION_STRIDE, x.shape[-1] // FUSION_STRIDE)
        fused = self.neck(feats, size)
        if self.attention is not None:
            gripper = F.avg_pool2d(x[:, GRIPPER_CHANNEL:GRIPPER_CHANNEL + 1], FUSION_STRIDE)
            fused = fused * self.attention(gripper)
        logits = self.head(fused).float()
        if self.cfg.tip_heatmaps == "shared":
            coarse_in, heatmaps, confidence = self.codec.two_tips(
                logits, int(self.cfg.decode_radius), self.cfg.mode_separation, self.cfg.second_mode_ratio)
        else:
            radius = 0.0 if self.training else self.cfg.decode_radius
            coarse_in, heatmaps = self.codec.local_soft_argmax(logits, radius)
            confidence = heatmaps.flatten(2).amax(-1).clamp(0.0, 1.0)
        coarse = self.to_frame(coarse_in)
        out = {"heatmaps": heatmaps, "coarse": coarse, "confidence": confidence}
        if self.jaw_head is not None and self.training:
            out["jaw_logits"] = self.jaw_head(fused).float()  # (B, 2, h, w) at the fused stride
        if self.refiner is None:
            out["tips"] = coarse
            return out
        centres = coarse if refine_centres is None else refine_centres
        others = centres.flip(1) if refine_others is None else refine_others
        tips, rheat = self.refiner(parts, centres, others)
        out["tips"] = tips
        out["refine_heatmaps"] = rheat
        return out


def build_model(cfg: ModelConfig) -> ToolTipNet:
    return ToolTipNet(cfg)


def fuse_batchnorm(module: nn.Module) -> int:
    """Fold every BatchNorm2d into the Conv2d that feeds it, in place, for inference (eval mode): within
    ``nn.Sequential`` (this file's blocks) and in timm ResNet blocks and stems (``conv{i}`` -> ``bn{i}``). Returns
    the number of pairs folded. Inference only: the folded model no longer trains its BN statistics."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = 0
    for parent in list(module.modules()):
        if isinstance(parent, nn.Sequential):
            items = list(parent._modules.items())
            for (name_a, a), (name_b, b) in zip(items, items[1:]):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    parent._modules[name_a] = fuse_conv_bn_eval(a, b)
                    parent._modules[name_b] = nn.Identity()
                    folded += 1
        kind = type(parent).__name__
        if kind in ("BasicBlock", "Bottleneck", "FeatureListNet", "ResNet"):
            for i in ("1", "2", "3"):
                conv, bn = parent._modules.get(f"conv{i}"), parent._modules.get(f"bn{i}")
                if not isinstance(bn, nn.BatchNorm2d):
                    continue
                if isinstance(conv, nn.Conv2d):
                    parent._modules[f"conv{i}"] = fuse_conv_bn_eval(conv, bn)
                elif isinstance(conv, nn.Sequential) and isinstance(conv[-1], nn.Conv2d):  # timm's deep stems
                    conv[-1] = fuse_conv_bn_eval(conv[-1], bn)
                else:
                    continue
                parent._modules[f"bn{i}"] = nn.Identity()
                folded += 1
    return folded
