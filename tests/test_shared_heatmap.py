"""The shared tip heatmap (``model.tip_heatmaps: shared``): one map marks both tips, decoded into its two modes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from tooltipnet.errors import InputError
from tooltipnet.models.codec import HeatmapCodec
from tooltipnet.models.network import ModelConfig, ToolTipNet
from tooltipnet.training.module import shared_coarse_loss

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(backbone="resnet10t", frame_size=(128, 128), coarse_downsample=2, neck_channels=16, head_channels=16,
            refine_crop=32, refine_channels=(8, 16, 32), hint_sigma_px=2.0, sigma=1.0, tip_heatmaps="shared")


def _pair(rng, separation):
    centre = rng.uniform(30, 100, 2)
    angle = rng.uniform(0, np.pi)
    half = 0.5 * separation * np.array([np.cos(angle), np.sin(angle)])
    return np.stack([centre - half, centre + half])


def _target_logits(codec, tips):
    gaussians, _ = codec.encode(tips[None])
    return torch.log(torch.from_numpy(gaussians.sum(1, keepdims=True) / 2).clamp_min(1e-9))


def _pair_error(found, tips):
    return min(np.linalg.norm(found - tips, axis=-1).max(), np.linalg.norm(found[::-1] - tips, axis=-1).max())


@pytest.mark.parametrize("separation", [0.0, 4.0, 8.0, 12.0, 16.0, 24.0, 40.0])
def test_two_tips_are_found_at_every_separation(separation):
    """Far apart they are two modes; closer than the Gaussians' width they are one blob, split along its axis."""
    codec = HeatmapCodec((160, 128), 4, 1.0)
    rng = np.random.default_rng(int(separation))
    errors = []
    for _ in range(20):
        tips = _pair(rng, separation)
        found, heat, conf = codec.two_tips(_target_logits(codec, tips))
        errors.append(_pair_error(found[0].numpy(), tips))
        assert heat.shape == (1, 1, 32, 40)
        assert np.all(conf.numpy() > 0.8)  # a clean map is sure of both tips
    # Input pixels (a cell is 4): the blob split is a fraction of a cell off, the two modes far less.
    assert max(errors) < (0.15 if separation in (0.0, 24.0, 40.0) else 1.25)


def test_a_map_that_found_one_tip_is_unsure_of_the_other():
    codec = HeatmapCodec((160, 128), 4, 1.0)
    tips = np.array([[60.0, 50.0], [110.0, 80.0]])
    gaussians, _ = codec.encode(tips[None])
    p = gaussians[0, 0] / gaussians[0, 0].sum()
    half_lost = 0.5 * p + 0.5 / p.size  # half the mass on one tip, the rest spread over the map
    _, _, lost = codec.two_tips(torch.log(torch.from_numpy(half_lost))[None, None])
    _, _, clean = codec.two_tips(_target_logits(codec, tips))
    assert lost.max() < 0.6 and clean.min() > 0.9


def test_the_shared_loss_ignores_the_order_of_the_true_tips_and_prefers_the_true_map():
    torch.manual_seed(0)
    net = ToolTipNet(ModelConfig(**TINY))
    parts = torch.zeros(2, 3, 128, 128)
    parts[:, 2, 40:80, 50:70] = 1.0
    tips = torch.tensor([[[50.0, 40.0], [70.0, 44.0]], [[60.0, 60.0], [61.0, 62.0]]])
    valid = torch.ones(2, 2, dtype=torch.bool)
    out = net(parts)
    assert out["heatmaps"].shape == (2, 1, 16, 16) and out["coarse"].shape == (2, 2, 2)
    a = shared_coarse_loss(out, tips, valid, net, 0.1, 100.0)
    b = shared_coarse_loss(out, tips.flip(1), valid, net, 0.1, 100.0)
    assert torch.allclose(a, b)
    # The map of the true tips, decoded as the network decodes, costs less than a map of tips moved 10 px.
    def decoded(points):
        cells = (points + 0.5) / 2 - 0.5  # frame -> backbone input (coarse_downsample 2)
        logits = _target_logits(net.codec, cells[0].numpy())
        coarse, heat, _ = net.codec.two_tips(logits)
        return {"heatmaps": heat, "coarse": (coarse + 0.5) * 2 - 0.5}

    right = shared_coarse_loss(decoded(tips[:1]), tips[:1], valid[:1], net, 0.1, 100.0)
    wrong = shared_coarse_loss(decoded(tips[:1] + 10.0), tips[:1], valid[:1], net, 0.1, 100.0)
    assert right.item() < 0.5 * wrong.item()
    # It trains: the gradient reaches the head.
    a.mean().backward()
    assert net.head[1].weight.grad is not None and torch.isfinite(net.head[1].weight.grad).all()


def test_bad_shared_configs_are_one_line_errors():
    with pytest.raises(InputError, match="tip_heatmaps"):
        ModelConfig(**{**TINY, "tip_heatmaps": "both"})
    with pytest.raises(InputError, match="decode_radius"):
        ModelConfig(**{**TINY, "decode_radius": 0.0})


def test_a_per_tip_model_starts_a_shared_one_and_the_export_agrees(tmp_path):
    """``train.init_from`` a per-tip model (its two tip maps averaged into the one), a short run, then the ONNX
    pipeline of the result against PyTorch."""
    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.export import OnnxTipModel, export_onnx, export_weights
    from tooltipnet.training.run import init_from_model, train
    from tooltipnet.training.synthetic import synthetic_instrument, write_synthetic_dataset

    per_tip = ToolTipNet(ModelConfig(**{**TINY, "tip_heatmaps": "per_tip"}))
    checkpoint = tmp_path / "per_tip"
    export_weights(TipDetector(per_tip, fuse=False), checkpoint)
    shared = ToolTipNet(ModelConfig(**TINY))
    init_from_model(shared, str(checkpoint))
    assert torch.allclose(shared.head[1].weight, per_tip.head[1].weight.mean(0, keepdim=True))
    assert torch.equal(shared.backbone.state_dict()["conv1.0.weight"], per_tip.backbone.state_dict()["conv1.0.weight"])

    data = write_synthetic_dataset(tmp_path / "data", 16, seed=5, size=(128, 128))
    best = train(str(ROOT / "configs" / "tiny.yaml"), [str(data)], tmp_path / "run",
                 ["train.epochs=1", "model.tip_heatmaps=shared", f"train.init_from={checkpoint}"], progress=False)
    detector = TipDetector.from_checkpoint(best)
    assert detector.net.cfg.tip_heatmaps == "shared"
    rng = np.random.default_rng(3)
    masks = [synthetic_instrument(rng, (128, 128))[0] for _ in range(4)]
    parts = torch.stack([detector.parts_tensor(m) for m in masks])
    ours = detector.run(parts)
    theirs = OnnxTipModel(export_onnx(detector, tmp_path / "onnx" / "model.onnx"))(parts.numpy())
    assert np.abs(theirs["tips"] - ours["tips"]).max() < 1e-3
    assert np.abs(theirs["confidence"] - ours["confidence"]).max() < 1e-4
