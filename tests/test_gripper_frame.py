"""The gripper frame (``model.frame: gripper``): where it puts the gripper, how tips go in and out, and a model
trained in it answering in the pixels of the original mask, in PyTorch and in onnxruntime."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tooltipnet.errors import InputError
from tooltipnet.labels import Part
from tooltipnet.models.gripper_frame import AHEAD, gripper_frame, image_fit_frame, shaft_width
from tooltipnet.models.network import ModelConfig
from tooltipnet.training.config import load_config
from tooltipnet.training.data import TipDataset, load_samples, read_labels
from tooltipnet.training.synthetic import synthetic_instrument, write_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
GRIPPER_OVERRIDES = ["model.frame=gripper", "model.frame_size=[128,128]"]


def _pointing_right(radius: float = 20.0) -> np.ndarray:
    """A wrist block left of a round gripper centred at (200, 150): the instrument points along +x."""
    labels = np.zeros((300, 400), np.uint8)
    cv2.rectangle(labels, (120, 135), (175, 165), int(Part.WRIST), -1)
    cv2.circle(labels, (200, 150), int(radius), int(Part.GRIPPER), -1)
    return labels


def test_points_go_in_and_out_exactly_and_the_warp_moves_pixels_as_the_points():
    rng = np.random.default_rng(0)
    labels, tips = synthetic_instrument(rng, (640, 512))
    frame = gripper_frame(labels, 256)
    points = rng.uniform(0, 500, (20, 2))
    assert np.abs(frame.to_image(frame.to_frame(points)) - points).max() < 1e-9
    # One marked pixel lands, in the warped labels, round the frame position of its centre (pixel convention).
    marked = labels.copy()
    q = np.round(tips[0]).astype(int)
    marked[q[1], q[0]] = int(Part.SHAFT)
    warped = frame.warp(marked)
    expected = frame.to_frame(q.astype(float))
    diff = (warped == int(Part.SHAFT)) & (frame.warp(labels) != int(Part.SHAFT))
    ys, xs = np.nonzero(diff)
    assert len(xs) > 0
    assert np.hypot(xs.mean() - expected[0], ys.mean() - expected[1]) < 0.75


def test_the_axis_points_up_left_and_right_stay_and_the_scale_follows_the_gripper():
    labels = _pointing_right(radius=20)
    frame = gripper_frame(labels, 128, margin=1.5)
    centre = np.array([200.0, 150.0])
    ahead, right = frame.to_frame([centre + [10, 0], centre + [0, 10]]) - frame.to_frame(centre)
    assert ahead[1] < -9.0 * frame.scale and abs(ahead[0]) < 1e-6  # along the axis -> up
    assert right[0] > 9.0 * frame.scale and abs(right[1]) < 1e-6  # right of the axis stays right (y down)
    # The frame spans 2 * margin radii (98th percentile of a disc's distances: 0.99 r).
    assert frame.scale == pytest.approx(128 / (2 * 1.5 * 20 * 0.99), rel=0.03)
    # The centroid sits AHEAD radii below the frame's centre.
    c = frame.to_frame(centre)
    assert c[0] == pytest.approx(63.5, abs=0.2) and c[1] == pytest.approx(63.5 + AHEAD * 20 * 0.99 * frame.scale,
                                                                           abs=0.5)
    # ``ahead`` moves the centre along the axis only: at 0 the centroid is the frame's middle, below 0 it is above.
    assert frame_centroid(labels, 0.0) == pytest.approx([63.5, 63.5], abs=0.2)
    behind = frame_centroid(labels, -0.5)
    assert behind[0] == pytest.approx(63.5, abs=0.2) and behind[1] < 63.5 - 0.45 * 20 * frame.scale


def test_a_point_behind_the_wrist_lies_outside_the_frame_by_its_distance_past_the_edge():
    labels = _pointing_right(radius=20)
    frame = gripper_frame(labels, 128, margin=1.5)
    assert frame.outside_px(np.array([[200.0, 150.0], [215.0, 145.0]])) == 0.0  # on the gripper: inside
    corners = frame.to_image(np.array([[0.0, 0.0], [127.0, 127.0]]))
    assert frame.outside_px(corners) == pytest.approx(0.0, abs=1e-9)  # the square's own corner pixels
    # The frame's bottom edge runs across the axis behind the gripper; 10 frame pixels further back is 10 outside.
    edge = frame.to_image(np.array([63.5, 127.0]))
    back = frame.to_image(np.array([63.5, 137.0]))
    assert back[0] < edge[0]  # behind the gripper, towards the wrist
    assert frame.outside_px(np.stack([np.array([200.0, 150.0]), back])) == pytest.approx(10.0, abs=1e-9)


def _small_gripper_on_a_shaft() -> np.ndarray:
    """A shaft 40 px wide entering from the left border, a short wrist, and a gripper of radius 6: a jaw turned
    to the camera leaves this little of the gripper, while the instrument's width shows its scale."""
    labels = np.zeros((300, 400), np.uint8)
    labels[130:170, 0:150] = int(Part.SHAFT)
    labels[136:164, 150:180] = int(Part.WRIST)
    cv2.circle(labels, (186, 150), 6, int(Part.GRIPPER), -1)
    return labels


def test_the_shaft_width_is_its_silhouette_width_and_the_image_border_does_not_cut_it():
    labels = _small_gripper_on_a_shaft()
    assert shaft_width(labels) == pytest.approx(40.0)
    # Moved to the top border, cut lengthwise by it: the silhouette goes on past the border, so the width holds.
    top = np.zeros_like(labels)
    top[0:20, 0:150] = int(Part.SHAFT)
    top[0:14, 150:180] = int(Part.WRIST)
    top[0:6, 180:192] = int(Part.GRIPPER)
    assert shaft_width(top) == pytest.approx(40.0)
    no_shaft = labels.copy()
    no_shaft[no_shaft == int(Part.SHAFT)] = 0
    assert shaft_width(no_shaft) is None


def test_the_shaft_floor_widens_a_small_gripper_s_frame_only_and_never_below_the_image_s_resolution():
    labels = _small_gripper_on_a_shaft()
    tip_behind = np.array([[170.0, 157.0]])  # a hidden jaw's tip on the wrist, 16 px behind the gripper's centre
    plain = gripper_frame(labels, 128, margin=1.4)
    floored = gripper_frame(labels, 128, margin=1.4, shaft_floor=0.5)
    assert plain.outside_px(tip_behind) > 0 and floored.outside_px(tip_behind) == 0.0
    assert floored.scale == pytest.approx(128 / (2 * 1.4 * 0.5 * 40.0))  # the radius is half the shaft's width
    # The floor widens the crop round the centre the gripper gives; it does not move it.
    middle = np.array([[63.5, 63.5]])
    assert np.allclose(floored.to_image(middle), plain.to_image(middle))
    # A gripper wider than the floor keeps its own frame.
    big = _pointing_right(radius=40)
    big[135:165, 0:120] = int(Part.SHAFT)
    assert np.allclose(gripper_frame(big, 128, shaft_floor=0.5).affine, gripper_frame(big, 128).affine)
    # However wide the shaft, the floor stops at one frame pixel per image pixel.
    assert gripper_frame(labels, 128, margin=1.4, shaft_floor=20.0).scale == pytest.approx(1.0)
    with pytest.raises(InputError, match="shaft_floor"):
        ModelConfig(frame="gripper", frame_size=(128, 128), shaft_floor=-0.5)
    # A mask without a shaft is sized by its gripper.
    no_shaft = labels.copy()
    no_shaft[no_shaft == int(Part.SHAFT)] = 0
    assert np.allclose(gripper_frame(no_shaft, 128, shaft_floor=0.5).affine, gripper_frame(no_shaft, 128).affine)


def frame_centroid(labels: np.ndarray, ahead: float) -> np.ndarray:
    return gripper_frame(labels, 128, margin=1.5, ahead=ahead).to_frame(np.array([200.0, 150.0]))


def test_specks_and_missing_grippers():
    labels = _pointing_right()
    with_speck = labels.copy()
    with_speck[10:12, 380:382] = int(Part.GRIPPER)
    a, b = gripper_frame(labels, 128), gripper_frame(with_speck, 128)
    assert np.allclose(a.affine, b.affine)
    no_gripper = labels.copy()
    no_gripper[no_gripper == int(Part.GRIPPER)] = 0
    assert gripper_frame(no_gripper, 128) is None
    fit = image_fit_frame((300, 400), 128)  # the whole image, centred
    assert np.allclose(fit.to_frame([[-0.5, -0.5], [399.5, 299.5]]), [[-0.5, 15.5], [127.5, 111.5]])


def test_training_samples_come_in_the_gripper_frame_with_their_pixel_scale(tmp_path):
    folder = write_synthetic_dataset(tmp_path / "d", 4, seed=3, size=(256, 256), test_fraction=0.0)
    samples = load_samples(folder)
    cfg = load_config(str(ROOT / "configs" / "tiny.yaml"), [*GRIPPER_OVERRIDES, "model.gripper_ahead=0.1"])
    ds = TipDataset.for_model(samples, cfg.model, cfg.data)
    for i, s in enumerate(samples):
        item = ds[i]
        frame = gripper_frame(read_labels(s.path), 128, cfg.model.gripper_margin, cfg.model.gripper_ahead)
        assert item["labels"].shape == (128, 128)
        assert np.allclose(item["tips"].numpy(), frame.to_frame(s.tips), atol=1e-4)
        assert item["px_scale"].item() == pytest.approx(1 / frame.scale, rel=1e-6)
        assert bool(item["valid"].all())


def test_a_gripper_frame_model_answers_in_image_pixels_in_torch_and_onnx(tmp_path):
    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.export import OnnxTipModel, export_onnx
    from tooltipnet.training.run import train

    data = write_synthetic_dataset(tmp_path / "data", 16, seed=5, size=(320, 256))
    best = train(str(ROOT / "configs" / "tiny.yaml"), [str(data)], tmp_path / "run",
                 ["train.epochs=1", *GRIPPER_OVERRIDES, "model.gripper_ahead=0.0"], progress=False)
    detector = TipDetector.from_checkpoint(best)
    assert detector.config.frame == "gripper"
    rng = np.random.default_rng(9)
    masks = [synthetic_instrument(rng, (320, 256))[0] for _ in range(3)]
    assert detector.config.gripper_ahead == 0.0  # the frame's geometry travels with the checkpoint
    frames = [gripper_frame(m, 128, detector.config.gripper_margin, detector.config.gripper_ahead) for m in masks]
    raw = detector.run(torch.stack([detector.frame_parts(m)[0] for m in masks]))
    preds = detector.predict_batch(masks)
    for p, f, t in zip(preds, frames, raw["tips"]):
        assert np.allclose(p.tips, f.to_image(t), atol=1e-4)
    parts = torch.stack([detector.frame_parts(m)[0] for m in masks])
    onnx_out = OnnxTipModel(export_onnx(detector, tmp_path / "model.onnx"))(parts.numpy())
    assert np.abs(onnx_out["tips"] - raw["tips"]).max() < 1e-3


def test_a_lone_gripper_turns_away_from_the_border_it_enters_from():
    """A close-up with neither wrist nor shaft: ``lone_axis="border"`` points the frame's up away from where the
    gripper touches the image border (the rest of the instrument lies past it); "image" keeps the image's
    orientation, as every earlier model was trained; a gripper that touches no border keeps it too."""
    labels = np.zeros((300, 400), np.uint8)
    cv2.rectangle(labels, (0, 130), (60, 170), int(Part.GRIPPER), -1)  # enters from the left border
    border_point = np.array([0.0, 150.0])
    turned = gripper_frame(labels, 128, lone_axis="border")
    kept = gripper_frame(labels, 128, lone_axis="image")
    centre = turned.to_frame(np.array([30.0, 150.0]))
    below = turned.to_frame(border_point) - centre
    assert below[1] > 20 and abs(below[0]) < 1e-6  # the border lies straight below: the instrument points up
    assert np.allclose(kept.affine[:, :2], kept.scale * np.eye(2))  # no turn
    floating = np.zeros((300, 400), np.uint8)
    cv2.circle(floating, (200, 150), 20, int(Part.GRIPPER), -1)
    assert np.allclose(gripper_frame(floating, 128, lone_axis="border").affine,
                       gripper_frame(floating, 128, lone_axis="image").affine)
    # A wrist in view decides the axis whatever the option says.
    with_wrist = _pointing_right()
    assert np.allclose(gripper_frame(with_wrist, 128, lone_axis="border").affine, gripper_frame(with_wrist, 128).affine)
    cfg = ModelConfig(frame="gripper", frame_size=(128, 128), lone_gripper_axis="border")
    assert np.allclose(cfg.gripper_frame(labels).affine, turned.affine)
    with pytest.raises(InputError, match="lone_gripper_axis"):
        ModelConfig(lone_gripper_axis="left")
