"""ToolTipNet's structure: a neck built from timm's feature_info, exact refiner crops, the best-pairing loss."""

import numpy as np
import pytest
import torch

from tooltipnet.errors import InputError
from tooltipnet.labels import Jaw
from tooltipnet.models.network import FUSED_STRIDES, ModelConfig, ToolTipNet
from tooltipnet.training.config import load_config
from tooltipnet.training.module import axis_order, coarse_loss, jaw_loss

TINY = dict(backbone="resnet10t", frame_size=(128, 128), coarse_downsample=2, neck_channels=16, head_channels=16,
            refine_crop=32, refine_channels=(8, 16, 32), hint_sigma_px=2.0)


def _parts(b=2, size=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 4, (b, size // 8, size // 8), generator=g).repeat_interleave(8, 1).repeat_interleave(8, 2)
    return torch.stack([(labels == p) for p in (1, 2, 3)], 1).float()


@pytest.mark.parametrize("backbone", ["resnet10t", "mobilenetv3_small_050"])
def test_neck_is_built_from_feature_info(backbone):
    torch.manual_seed(0)
    net = ToolTipNet(ModelConfig(**{**TINY, "backbone": backbone})).eval()
    info = net.backbone.feature_info
    assert info.reduction() == list(FUSED_STRIDES)
    for branch, channels in zip(net.neck.branches, info.channels()):
        assert branch[0].in_channels == channels
    with torch.no_grad():
        out = net(_parts())
    assert out["heatmaps"].shape == (2, 2, 16, 16)  # 128 / 2 (area) / 4 (fused stride)
    assert out["tips"].shape == (2, 2, 2) and out["coarse"].shape == (2, 2, 2)
    assert out["refine_heatmaps"].shape == (2, 2, 16, 16)  # 32-pixel crop at stride 2
    assert torch.isfinite(out["tips"]).all()
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1)).all()


def test_refiner_crop_copies_frame_pixels_exactly():
    net = ToolTipNet(ModelConfig(**TINY)).eval()
    parts = _parts(b=1)
    centres = torch.tensor([[[40.3, 70.6], [3.2, 120.9]]])  # the second crop hangs past the frame
    crops = net.refiner.extract(parts, centres, centres.flip(1))
    c = net.refiner.crop
    padded = torch.nn.functional.pad(parts, (c, c, c, c))
    for k in range(2):
        x0, y0 = (torch.round(centres[0, k]) - c // 2).long().tolist()
        expect = padded[0, :, y0 + c:y0 + 2 * c, x0 + c:x0 + 2 * c]
        assert torch.equal(crops[k, :3], expect)
    # The hint channel peaks at the other tip, in crop pixels.
    hint = crops[0, 3]
    iy, ix = np.unravel_index(int(hint.argmax()), hint.shape)
    origin = torch.round(centres[0, 0]) - c // 2
    assert abs(ix - (3.2 - origin[0].item())) <= 0.5 or not (0 <= 3.2 - origin[0].item() < c)


def test_loss_does_not_depend_on_the_order_of_the_true_tips():
    torch.manual_seed(1)
    net = ToolTipNet(ModelConfig(**TINY))
    out = net(_parts())
    tips = torch.tensor([[[30.0, 40.5], [90.2, 60.0]], [[64.0, 64.0], [70.0, 20.0]]])
    valid = torch.ones(2, 2, dtype=torch.bool)
    a, _ = coarse_loss(out, tips, valid, net, 0.1, 100.0)
    b, swapped = coarse_loss(out, tips.flip(1), valid, net, 0.1, 100.0)
    assert torch.allclose(a, b)
    # ... and it is a real choice: a fixed pairing would differ for at least one order.
    t = tips.flip(1)
    fixed = 0.1 * (out["coarse"] - t).abs().mean((1, 2))
    assert not torch.allclose(fixed, 0.1 * (out["coarse"] - tips).abs().mean((1, 2)))


def _instrument(size=128, mirror=False):
    """One parts image ``(1, 3, S, S)``: shaft from the left edge, wrist, then an open gripper whose two jaws end
    at known tips, upper jaw at (100, 40), lower jaw at (100, 88) (y points down)."""
    import cv2

    labels = np.zeros((size, size), np.uint8)
    labels[58:70, 0:50] = 1
    labels[58:70, 50:64] = 2
    cv2.fillConvexPoly(labels, np.array([[64, 58], [64, 64], [100, 40], [100, 36]], np.int32), 3)
    cv2.fillConvexPoly(labels, np.array([[64, 64], [64, 70], [100, 92], [100, 88]], np.int32), 3)
    tips = np.array([[100.0, 40.0], [100.0, 88.0]])
    if mirror:  # a vertical mirror turns left of the axis into right of it
        labels = labels[::-1].copy()
        tips[:, 1] = size - 1 - tips[:, 1]
    parts = torch.stack([torch.from_numpy(labels == p) for p in (1, 2, 3)])[None].float()
    return parts, torch.from_numpy(tips)[None].float()


def test_axis_order_names_the_tip_left_of_the_instrument_axis():
    parts, tips = _instrument()
    # The axis points +x (wrist to gripper); with y down, right of it on screen is down: the lower jaw's tip
    # (index 1), so the rule swaps.
    swap, decided = axis_order(parts, tips, margin_px=4.0)
    assert decided.item() and swap.item()
    swap_r, decided_r = axis_order(parts, tips.flip(1), margin_px=4.0)
    assert decided_r.item() and not swap_r.item()  # the same tip is chosen whatever the order of the truth
    m_parts, m_tips = _instrument(mirror=True)
    swap_m, _ = axis_order(m_parts, m_tips, margin_px=4.0)
    assert not swap_m.item()  # mirrored, tip 0 lies below the axis, on its right: no swap
    # Closed jaws (both tips within the margin across the axis) and a frame without a gripper decide nothing.
    closed = torch.tensor([[[100.0, 63.0], [101.0, 65.0]]])
    assert not axis_order(parts, closed, margin_px=4.0)[1].item()
    no_gripper = parts.clone()
    no_gripper[:, 2] = 0
    assert not axis_order(no_gripper, tips, margin_px=4.0)[1].item()


def test_axis_along_orders_a_foreshortened_jaw_by_distance_along_the_axis():
    parts, _ = _instrument()
    # Both tips on the axis line (within the margin across it), 30 px apart along it (+x): the distal one is map 0.
    tips = torch.tensor([[[70.0, 64.0], [100.0, 65.0]]])
    assert not axis_order(parts, tips, margin_px=4.0)[1].item()  # plain "axis" leaves it to the better pairing
    swap, decided = axis_order(parts, tips, margin_px=4.0, along=True)
    assert decided.item() and swap.item()
    swap_r, _ = axis_order(parts, tips.flip(1), margin_px=4.0, along=True)
    assert not swap_r.item()
    # Tips apart across the axis keep the across rule; tips together both ways still decide nothing.
    across = torch.tensor([[[100.0, 50.0], [100.0, 80.0]]])
    (s_along, d_along), (s_plain, d_plain) = axis_order(parts, across, 4.0, along=True), axis_order(parts, across, 4.0)
    assert d_along.item() and d_plain.item() and s_along.item() == s_plain.item()
    closed = torch.tensor([[[100.0, 63.0], [101.0, 65.0]]])
    assert not axis_order(parts, closed, margin_px=4.0, along=True)[1].item()


def test_axis_order_fixes_the_pairing_the_loss_uses():
    torch.manual_seed(2)
    net = ToolTipNet(ModelConfig(**TINY))
    parts, tips = _instrument()
    out = net(parts)
    valid = torch.ones(1, 2, dtype=torch.bool)
    order = axis_order(parts, tips, 4.0)
    fixed, which = coarse_loss(out, tips, valid, net, 0.1, 100.0, order)
    flipped, which_f = coarse_loss(out, tips.flip(1), valid, net, 0.1, 100.0, axis_order(parts, tips.flip(1), 4.0))
    assert torch.allclose(fixed, flipped) and which.item() and not which_f.item()
    best, _ = coarse_loss(out, tips, valid, net, 0.1, 100.0)
    assert (fixed >= best - 1e-6).all()  # the rule may choose the worse pairing; "best" never does


def test_jaw_head_and_its_loss():
    """The jaw head answers in training only; its loss ignores which jaw is called 1, falls as the logits match
    the jaws, and is zero for a mask without a jaw map."""
    torch.manual_seed(3)
    net = ToolTipNet(ModelConfig(**TINY, jaw_head=True))
    parts = _parts()
    out = net.train()(parts)
    cell = TINY["coarse_downsample"] * 4
    assert out["jaw_logits"].shape == (2, 2, 128 // cell, 128 // cell)
    assert "jaw_logits" not in net.eval()(parts)
    jaws = torch.zeros(2, 128, 128, dtype=torch.uint8)
    jaws[:, 40:56, 64:96] = Jaw.JAW1
    jaws[:, 56:64, 64:100] = Jaw.JAW2
    has = torch.tensor([True, False])
    swapped = torch.where(jaws > 0, Jaw.JAW1 + Jaw.JAW2 - jaws, jaws)
    a, b = jaw_loss(out["jaw_logits"], jaws, has, cell), jaw_loss(out["jaw_logits"], swapped, has, cell)
    assert torch.allclose(a, b) and a[1] == 0 and a[0] > 0
    coverage = torch.nn.functional.avg_pool2d(torch.stack([(jaws == Jaw.JAW1), (jaws == Jaw.JAW2)], 1).float(), cell)
    good = torch.logit(coverage.clamp(0.01, 0.99))
    assert (jaw_loss(good, jaws, has, cell)[0] < jaw_loss(torch.zeros_like(good), jaws, has, cell)[0])
    assert torch.allclose(jaw_loss(good.flip(1), jaws, has, cell), jaw_loss(good, jaws, has, cell))


def test_configs_build(tmp_path):
    expected = {"tiny": ("image", (128, 128)), "cpu": ("gripper", (256, 256)), "cpu_image": ("image", (640, 512)),
                "paper": ("image", (640, 512))}
    for name, (frame, size) in expected.items():
        cfg = load_config(f"configs/{name}.yaml")
        assert (cfg.model.frame, cfg.model.frame_size) == (frame, size)


def test_bad_model_configs_are_one_line_errors():
    with pytest.raises(InputError, match="model.backbone 'no_such_net'"):
        ToolTipNet(ModelConfig(**{**TINY, "backbone": "no_such_net"}))
    with pytest.raises(InputError, match="frame_size"):
        ModelConfig(**{**TINY, "frame_size": (130, 128)})
    with pytest.raises(InputError, match="unknown model config key"):
        ModelConfig.from_dict({"backbone": "resnet18", "widht": 3})
    with pytest.raises(InputError, match="model.frame 'crop'"):
        ModelConfig(**{**TINY, "frame": "crop"})
    with pytest.raises(InputError, match="the gripper frame is square"):
        ModelConfig(**{**TINY, "frame": "gripper", "frame_size": (256, 128)})


def test_axis_order_of_a_lone_gripper_uses_the_frames_up_with_lone_up():
    """No wrist or shaft in the frame: with ``lone_up`` the axis points up, so the tip right of it on screen (the
    larger x) is map 0; the two orders of the truth give the same choice."""
    parts, _ = _instrument()
    lone = parts.clone()
    lone[:, :2] = 0
    tips = torch.tensor([[[40.0, 30.0], [80.0, 30.0]]])  # tip 1 lies right of the up axis
    swap, decided = axis_order(lone, tips, margin_px=4.0, lone_up=True)
    assert decided.item() and swap.item()
    swap_r, decided_r = axis_order(lone, tips.flip(1), margin_px=4.0, lone_up=True)
    assert decided_r.item() and not swap_r.item()
    # With a wrist in view, lone_up changes nothing.
    _, full_tips = _instrument()
    assert [t.item() for t in axis_order(parts, full_tips, 4.0, lone_up=True)] == \
        [t.item() for t in axis_order(parts, full_tips, 4.0)]
