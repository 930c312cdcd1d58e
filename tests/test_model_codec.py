"""The heatmap codec: geometry in the project pixel convention, sub-pixel decoding, masked soft-argmax."""

import numpy as np
import pytest
import torch

from tooltipnet.coords import resize_points
from tooltipnet.models.codec import HeatmapCodec


@pytest.fixture
def codec():
    return HeatmapCodec(input_size=(160, 128), stride=4, sigma=1.5)


def test_cell_centres_follow_project_convention(codec):
    xs, ys = codec.cell_centres()
    # Cell j covers input pixels [4j - 0.5, 4j + 3.5]; its centre is 4j + 1.5.
    assert xs[0].item() == pytest.approx(1.5)
    assert xs[-1].item() == pytest.approx(159 - 1.5)
    assert ys[-1].item() == pytest.approx(127 - 1.5)
    # Same answer as the one pixel-convention function of the project.
    pts = np.array([[0.0, 0.0], [39.0, 31.0]])
    assert np.allclose(codec.from_heatmap(pts), resize_points(pts, (40, 32), (160, 128)))
    # linspace(-1, 1, w) * W/2 (the trap) would put the first centre on the image edge instead.
    trap = (np.linspace(-1, 1, 40) + 1) * 160 / 2
    assert abs(trap[0] - xs[0].item()) > 1.0


@pytest.mark.parametrize("point", [(37.3, 61.85), (80.0, 64.0), (12.61, 100.07), (150.2, 9.9)])
def test_single_peak_decodes_within_a_hundredth_of_a_pixel(codec, point):
    heatmap, weight = codec.encode(np.array([[point, point]]))
    assert weight.tolist() == [[1.0, 1.0]]
    decoded, conf = codec.decode(heatmap)
    assert np.abs(decoded - np.array(point)).max() < 0.01
    assert np.all(conf > 0.9)
    # The differentiable soft-argmax of the matching logits lands there too, and gives the heatmap back, where the
    # Gaussian is not cut by the map's edge (3 sigma = 4.5 cells = 18 input pixels).
    if not (20 < point[0] < 140 and 20 < point[1] < 108):
        return
    with np.errstate(divide="ignore"):  # cells the truncated Gaussian leaves at 0 are -inf logits: weight 0
        logits = np.log(heatmap)
    soft, heat = codec.soft_argmax(torch.from_numpy(logits))
    assert np.abs(soft.numpy() - np.array(point)).max() < 0.01
    assert np.abs(heat.numpy() - heatmap).max() < 0.02


def test_torch_and_numpy_targets_agree(codec):
    pts = np.array([[[33.3, 70.2], [101.7, 12.4]]])
    a, _ = codec.encode(pts)
    b = codec.encode_torch(torch.tensor(pts, dtype=torch.float64)).numpy()
    assert np.allclose(a, b, atol=1e-6)


def test_mask_uses_minus_infinity_not_zero_logits(codec):
    """Cells outside the mask must weigh nothing. Multiplying logits by a 0/1 mask would leave exp(0) = 1 on every
    masked cell and pull the expectation towards their centre."""
    point = (40.4, 50.6)
    heatmap, _ = codec.encode(np.array([[point, point]]))
    logits = torch.from_numpy(np.log(heatmap + 1e-3))  # a floor everywhere: the background matters
    valid = torch.zeros_like(logits, dtype=torch.bool)
    valid[..., 5:22, 2:19] = True  # a window of cells around the peak
    masked, _ = codec.soft_argmax(logits, valid)
    assert np.abs(masked.numpy() - np.array(point)).max() < 0.1  # only the floor inside the window pulls
    unmasked, _ = codec.soft_argmax(logits)
    assert np.abs(unmasked.numpy() - np.array(point)).max() > 1.0  # the floor does pull when not masked
    wrong, _ = codec.soft_argmax(logits * valid)  # the trap, for contrast
    assert np.abs(wrong.numpy() - np.array(point)).max() > 5.0


def test_a_map_without_valid_cells_does_not_give_nan(codec):
    hm = torch.rand(1, 2, 32, 40)
    out, heat = codec.soft_argmax(hm, torch.zeros_like(hm, dtype=torch.bool))
    assert torch.isfinite(out).all() and torch.isfinite(heat).all()


def test_off_image_and_missing_keypoints_have_zero_weight(codec):
    _, w = codec.encode(np.array([[[np.nan, np.nan], [10.0, 10.0]]]), visible=np.array([[True, False]]))
    assert w.tolist() == [[0.0, 0.0]]


def test_input_size_must_divide_by_stride():
    with pytest.raises(ValueError):
        HeatmapCodec((161, 128), 4)


def test_local_soft_argmax_keeps_the_stronger_of_two_modes(codec):
    """Two peaks (both jaw tips in one map): the global expectation lands between them, the window on one."""
    a, b = (30.3, 40.2), (120.6, 90.1)
    ha, _ = codec.encode(np.array([[a, a]]))
    hb, _ = codec.encode(np.array([[b, b]]))
    logits = torch.from_numpy(np.log(0.6 * ha + 0.4 * hb + 1e-8))
    between, _ = codec.soft_argmax(logits)
    assert np.abs(between.numpy()[0, 0] - a).max() > 20
    local, heat = codec.local_soft_argmax(logits, radius=4)
    assert np.abs(local.numpy()[0, 0] - np.array(a)).max() < 0.05
    assert torch.allclose(heat, codec.soft_argmax(logits)[1])  # the confidence map stays the global one
