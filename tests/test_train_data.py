"""Training data: coordinates survive resize and augmentation exactly; sim, real and mixed folders; the flaw hook."""

import dataclasses
import json

import albumentations as A
import cv2
import numpy as np
import pytest

from tooltipnet.coords import flip_points_horizontal, resize_points
from tooltipnet.errors import InputError
from tooltipnet.io.keypoints import keypoints_from_mapping, write_keypoints
from tooltipnet.labels import Jaw, Part
from tooltipnet.training.config import DataConfig, load_config
from tooltipnet.training.data import (TipDataModule, TipDataset, load_samples, to_frame)
from tooltipnet.training.synthetic import write_synthetic_dataset


def _blob(size, centre, sigma=3.0):
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    return np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    return np.array([(img * xx).sum() / img.sum(), (img * yy).sum() / img.sum()])


def test_resize_to_frame_moves_tips_with_the_pixels():
    labels = np.zeros((64, 80), np.uint8)
    labels[17, 33] = Part.GRIPPER
    tips = np.array([[33.0, 17.0], [33.0, 17.0]])
    big, big_tips = to_frame(labels, tips, (160, 128))  # 2x, nearest: the pixel becomes a 2x2 block
    ys, xs = np.nonzero(big == Part.GRIPPER)
    assert np.allclose(big_tips[0], [xs.mean(), ys.mean()], atol=1e-12)
    assert np.allclose(big_tips, resize_points(tips, (80, 64), (160, 128)))


def test_flip_moves_tips_exactly_with_the_pixels():
    labels = np.zeros((50, 70), np.uint8)
    labels[12, 9] = Part.GRIPPER
    t = A.Compose([A.HorizontalFlip(p=1.0)], keypoint_params=A.KeypointParams(format="xy", remove_invisible=False))
    out = t(image=labels, keypoints=np.array([[9.0, 12.0], [9.25, 12.5]], np.float32))
    ys, xs = np.nonzero(out["image"] == Part.GRIPPER)
    assert (xs[0], ys[0]) == (70 - 1 - 9, 12)
    assert np.allclose(out["keypoints"], flip_points_horizontal(np.array([[9.0, 12.0], [9.25, 12.5]]), 70))


@pytest.mark.parametrize("scale,shift", [(1.3, (0.0, 0.0)), (0.8, (0.05, -0.04)), (1.17, (-0.03, 0.02))])
def test_scale_and_shift_move_tips_exactly_with_the_pixels(scale, shift):
    size, centre = (96, 80), (37.3, 45.8)
    t = A.Compose([A.Affine(scale=scale, translate_percent={"x": shift[0], "y": shift[1]}, p=1.0,
                            interpolation=cv2.INTER_LINEAR, border_mode=cv2.BORDER_CONSTANT)],
                  keypoint_params=A.KeypointParams(format="xy", remove_invisible=False))
    out = t(image=_blob(size, centre), keypoints=np.array([centre], np.float32))
    assert np.abs(_centroid(out["image"]) - out["keypoints"][0]).max() < 0.01


def test_albumentations_resize_is_not_in_the_project_convention():
    """Why the pipeline resizes with coords.resize_points instead: albumentations scales keypoints as x * s."""
    t = A.Compose([A.Resize(64, 80)], keypoint_params=A.KeypointParams(format="xy"))
    out = t(image=np.zeros((32, 40), np.uint8), keypoints=np.array([[0.0, 0.0]], np.float32))
    assert np.allclose(out["keypoints"][0], [0.0, 0.0])
    assert np.allclose(resize_points(np.array([0.0, 0.0]), (40, 32), (80, 64)), [0.5, 0.5])


def test_augmented_samples_keep_the_tip_on_its_pixels(tmp_path):
    """End to end through TipDataset (flip + scale + shift, nearest): a gripper square stays centred on its tip."""
    (tmp_path / "masks").mkdir()
    labels = np.zeros((128, 128), np.uint8)
    labels[58:67, 38:47] = Part.GRIPPER  # centre (42, 62)
    labels[60:65, 47:80] = Part.WRIST
    cv2.imwrite(str(tmp_path / "masks" / "0.png"), labels)
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco

    write_coco(tmp_path / "annotations.json",
               [AnnotatedImage("masks/0.png", 128, 128, [TipInstance(np.array([[42.0, 62.0], [42.0, 62.0]]))])])
    samples = load_samples(tmp_path)
    ds = TipDataset(samples * 30, (128, 128), DataConfig(flip_p=0.5, scale_p=1.0), augment=True, seed=3)
    for i in range(30):
        item = ds[i]
        ys, xs = np.nonzero(item["labels"].numpy() == Part.GRIPPER)
        assert np.abs(np.array([xs.mean(), ys.mean()]) - item["tips"][0].numpy()).max() < 0.6


def test_flaw_hook(tmp_path, monkeypatch):
    folder = write_synthetic_dataset(tmp_path / "d", 4, size=(128, 128))
    samples = load_samples(folder)
    plain = TipDataset(samples, (128, 128), DataConfig(flaw_p=0.0), augment=True)
    labels = cv2.imread(str(samples[0].path), cv2.IMREAD_UNCHANGED)
    assert plain.augment_flaws(labels) is labels
    calls = []
    import tooltipnet.sim.flaws as flaws

    def fake(lab, rng, strength=1.0):
        calls.append(strength)
        return np.zeros_like(lab)

    monkeypatch.setattr(flaws, "make_realistic", fake)
    flawed = TipDataset(samples, (128, 128), DataConfig(flaw_p=1.0, flaw_strength=0.5), augment=True)
    assert not flawed.augment_flaws(labels).any() and calls == [0.5]


def test_drop_wrist_relabels_the_wrist_as_shaft_or_background(tmp_path):
    """SAM 2 prompted for the shaft and the gripper alone gives masks without a wrist; data.drop_wrist_p teaches
    the model those, half with the wrist read as shaft and half as background, and touches no other label."""
    folder = write_synthetic_dataset(tmp_path / "d", 4, size=(128, 128))
    samples = load_samples(folder)
    ds = TipDataset(samples, (128, 128), DataConfig(drop_wrist_p=1.0), augment=True, seed=1)
    labels = cv2.imread(str(samples[0].path), cv2.IMREAD_UNCHANGED)
    assert (labels == Part.WRIST).any()
    outcomes = set()
    for _ in range(20):
        out = ds.augment_wrist(labels)
        assert not (out == Part.WRIST).any()
        np.testing.assert_array_equal(out[labels != Part.WRIST], labels[labels != Part.WRIST])
        outcomes.add(int(out[labels == Part.WRIST][0]))
    assert outcomes == {Part.SHAFT, Part.BACKGROUND}
    kept = TipDataset(samples, (128, 128), DataConfig(drop_wrist_p=0.0), augment=True, seed=1)
    assert kept.augment_wrist(labels) is labels
    assert not (ds[0]["labels"].numpy() == Part.WRIST).any()  # through __getitem__ as training reads it


def test_real_folder_and_mixture(tmp_path):
    sim = write_synthetic_dataset(tmp_path / "sim", 20, size=(128, 128))
    real = tmp_path / "real"
    (real / "masks").mkdir(parents=True)
    tips = {}
    rng = np.random.default_rng(5)
    from tooltipnet.training.synthetic import synthetic_instrument

    for i in range(6):
        labels, t = synthetic_instrument(rng, (256, 200))  # another size: resized to the frame
        cv2.imwrite(str(real / "masks" / f"{i:04d}.png"), labels)
        tips[f"{i:04d}.png"] = t
    write_keypoints(real / "keypoints.csv", keypoints_from_mapping(tips))
    real_samples = load_samples(real)
    assert len(real_samples) == 6 and {s.source for s in real_samples} == {"real"}
    cfg = load_config("configs/tiny.yaml", ["data.real_repeat=2", "data.val_fraction=0.0"])
    dm = TipDataModule(cfg, [sim, real])
    dm.setup("fit")
    assert len(dm.train_set) == 16 + 12  # sim train split (80 %) + real twice
    item = dm.train_set[20]
    assert item["labels"].shape == (128, 128)


def test_a_real_folder_reads_sam2_object_ids_through_its_palette_yaml(tmp_path, caplog):
    """SAM 2 prompted gripper, wrist, shaft writes ids 1, 2, 3, which read as the project's labels swap gripper and
    shaft. A palette.yaml in the folder says which is which, and training reads the parts as they are."""
    from tooltipnet.training.synthetic import synthetic_instrument

    real = tmp_path / "real"
    (real / "masks").mkdir(parents=True)
    rng = np.random.default_rng(8)
    tips, originals = {}, {}
    sam2_ids = {Part.GRIPPER: 1, Part.WRIST: 2, Part.SHAFT: 3}
    for i in range(4):
        labels, t = synthetic_instrument(rng, (200, 160))
        ids = np.zeros_like(labels)
        for part, value in sam2_ids.items():
            ids[labels == part] = value
        cv2.imwrite(str(real / "masks" / f"{i:04d}.png"), ids)
        tips[f"{i:04d}.png"], originals[f"{i:04d}.png"] = t, labels
    write_keypoints(real / "keypoints.csv", keypoints_from_mapping(tips))
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        as_labels = load_samples(real)
    assert "palette.yaml" in caplog.text  # read as labels, they look swapped, and the warning says what to do
    from tooltipnet.training.data import read_labels

    first = as_labels[0]
    np.testing.assert_array_equal(read_labels(first.path) == Part.GRIPPER, originals[first.path.name] == Part.SHAFT)
    (real / "palette.yaml").write_text("gripper: 1\nwrist: 2\nshaft: 3\n")
    caplog.clear()
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        samples = load_samples(real)
    assert "swapped" not in caplog.text and len(samples) == 4  # palette.yaml is not taken for a keypoint file
    for s in samples:
        np.testing.assert_array_equal(read_labels(s.path, s.palette), originals[s.path.name])
    (real / "palette.yaml").write_text("a: {gripper: 1, wrist: 2, shaft: 3}\nb: {gripper: 4, wrist: 5, shaft: 6}\n")
    with pytest.raises(InputError, match="training answers for one instrument per mask"):
        load_samples(real)


def test_a_real_folder_keeps_the_frames_of_one_instrument_read_from_one_keypoint_file(tmp_path, caplog):
    """SurgPose labels PSM1 and PSM3 in one view: a frame with both arms shows both in its mask and is left out;
    a frame with either arm alone is one instrument, whichever arm it is; one with a tip not labelled is not used."""
    real = tmp_path / "real"
    (real / "masks").mkdir(parents=True)
    from tooltipnet.training.synthetic import synthetic_instrument

    rng = np.random.default_rng(2)
    arms = {}
    for i in range(4):
        labels, tips = synthetic_instrument(rng, (160, 128))
        cv2.imwrite(str(real / "masks" / f"{i:06d}.png"), labels)
        arms[i] = tips
    lines = ["0: {4: %s, 5: %s, 11: [1, 2], 12: [3, 4]}" % tuple(arms[0].tolist()),
             "1: {11: %s, 12: %s}" % tuple(arms[1].tolist()),
             "2: {4: %s, 5: %s}" % tuple(arms[2].tolist()),
             "3: {4: %s, 5: null}" % (arms[3][0].tolist(),)]
    (real / "keypoints.yaml").write_text("\n".join(lines) + "\n")
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        samples = load_samples(real)
    assert [s.path.name for s in samples] == ["000001.png", "000002.png"]
    np.testing.assert_allclose(samples[0].tips, arms[1])  # PSM3 alone
    np.testing.assert_allclose(samples[1].tips, arms[2])
    assert "1 images hold several instruments" in caplog.text
    (real / "keypoints.yaml").write_text("0: {4: [1, 2], 5: [x, 4]}\n")  # bad content stops training, named
    with pytest.raises(InputError, match="keypoints.yaml: frame 0"):
        load_samples(real)


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match="no such dataset folder"):
        load_samples(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="keypoint file"):
        load_samples(tmp_path / "empty")
    folder = write_synthetic_dataset(tmp_path / "d", 3, size=(64, 64))
    (folder / "split.json").write_text(json.dumps({"train": [0]}))
    with pytest.raises(InputError, match="no 'test' split"):
        load_samples(folder, "test")


def test_a_training_mask_the_annotations_list_but_the_folder_lacks_stops_before_training(tmp_path):
    folder = write_synthetic_dataset(tmp_path / "d", 12, size=(64, 64))
    gone = sorted((folder / "masks").iterdir())[:4]
    for f in gone:
        f.unlink()
    listed = {s.path.name for s in load_samples(folder, "train")}
    lost = sorted(f.name for f in gone if f.name in listed)
    assert lost  # the first masks are in the train split
    with pytest.raises(InputError, match=rf"{len(lost)} of the {len(listed)} training masks .* are missing \({lost[0]}"):
        TipDataModule(load_config("configs/tiny.yaml"), [folder]).setup("fit")


def test_jaw_map_moves_with_the_labels(tmp_path):
    """With jaws=True the simulator's jaw map goes through the same resize, flip and scale as the labels, so the
    jaw pixels stay the gripper pixels; a folder without jaw maps yields zeros and has_jaws False."""
    (tmp_path / "masks").mkdir(), (tmp_path / "jaws").mkdir()
    labels = np.zeros((96, 128), np.uint8)
    labels[40:52, 20:60] = Part.WRIST
    labels[38:46, 60:90] = Part.GRIPPER
    labels[46:56, 60:84] = Part.GRIPPER
    jaws = np.where(labels == Part.GRIPPER, Jaw.JAW1, Jaw.NONE).astype(np.uint8)
    jaws[46:56, 60:84] = Jaw.JAW2
    cv2.imwrite(str(tmp_path / "masks" / "0.png"), labels)
    cv2.imwrite(str(tmp_path / "jaws" / "0.png"), jaws)
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco

    write_coco(tmp_path / "annotations.json",
               [AnnotatedImage("masks/0.png", 128, 96, [TipInstance(np.array([[89.0, 40.0], [83.0, 55.0]]))])])
    samples = load_samples(tmp_path)
    assert samples[0].jaws == tmp_path / "jaws" / "0.png"
    ds = TipDataset(samples * 12, (256, 192), DataConfig(flip_p=0.5, scale_p=1.0), augment=True, seed=5,
                    jaws=True)
    for i in range(12):
        item = ds[i]
        lab, jaw = item["labels"].numpy(), item["jaws"].numpy()
        assert item["has_jaws"] and np.array_equal(jaw > 0, lab == Part.GRIPPER)
        assert (jaw == Jaw.JAW1).sum() > 0 and (jaw == Jaw.JAW2).sum() > 0
    (tmp_path / "jaws" / "0.png").unlink()
    (tmp_path / "jaws").rmdir()
    item = TipDataset(load_samples(tmp_path), (128, 96), jaws=True)[0]
    assert not item["has_jaws"] and not item["jaws"].any()
    assert "jaws" not in TipDataset(load_samples(tmp_path), (128, 96))[0]


def test_masks_with_hard_tips_are_drawn_more_often(tmp_path):
    """data.hard_tip_weight: masks whose true tip lies inside the silhouette get that sampling weight, the loader
    draws them by it, and a weight of 1 keeps the plain shuffle."""
    from torch.utils.data import WeightedRandomSampler

    from tooltipnet.eval.depth import frame_depth, tip_depths
    from tooltipnet.training.data import hard_tip_weights, read_labels

    folder = write_synthetic_dataset(tmp_path / "sim", 20, size=(128, 128))
    samples = load_samples(folder)
    # Move tip 2 of every other mask to the deepest pixel of the instrument's silhouette.
    moved = []
    for i, s in enumerate(samples):
        tips = s.tips.copy()
        if i % 2:
            inside = cv2.distanceTransform((read_labels(s.path) > 0).astype(np.uint8), cv2.DIST_L2, 5)
            row, col = np.unravel_index(np.argmax(inside), inside.shape)
            tips[1] = [col, row]
        moved.append(dataclasses.replace(s, tips=tips))
    depths = np.array([abs(frame_depth(tip_depths(read_labels(s.path), s.tips))) for s in moved])
    weights = hard_tip_weights(moved, 4.0, 0.1)
    np.testing.assert_array_equal(weights, np.where(depths >= 0.1, 4.0, 1.0))
    assert (weights[1::2] == 4.0).all()

    cfg = load_config("configs/tiny.yaml", ["data.hard_tip_weight=3.0", "data.val_fraction=0.0"])
    dm = TipDataModule(cfg, [folder])
    dm.setup("fit")
    assert dm.sample_weights is not None and len(dm.sample_weights) == len(dm.train_set)
    assert isinstance(dm.train_dataloader().sampler, WeightedRandomSampler)
    plain = TipDataModule(load_config("configs/tiny.yaml", ["data.val_fraction=0.0"]), [folder])
    plain.setup("fit")
    assert plain.sample_weights is None and not isinstance(plain.train_dataloader().sampler, WeightedRandomSampler)
    with pytest.raises(InputError, match="hard_tip_weight"):
        load_config("configs/tiny.yaml", ["data.hard_tip_weight=0"])


def test_images_of_several_instruments_are_left_out_of_training_with_a_warning(tmp_path, caplog):
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco

    (tmp_path / "masks").mkdir()
    for k in range(2):
        cv2.imwrite(str(tmp_path / "masks" / f"{k}.png"), np.zeros((32, 32), np.uint8))
    one, other = TipInstance(np.array([[5.0, 6.0], [7.0, 8.0]])), TipInstance(np.array([[20.0, 21.0], [22.0, 23.0]]))
    write_coco(tmp_path / "annotations.json", [AnnotatedImage("masks/0.png", 32, 32, [one], 0),
                                               AnnotatedImage("masks/1.png", 32, 32, [one, other], 1)])
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        samples = load_samples(tmp_path, "all")
    assert [s.path.name for s in samples] == ["0.png"]
    assert "1 images hold several instruments" in caplog.text
    write_coco(tmp_path / "annotations.json", [AnnotatedImage("masks/1.png", 32, 32, [one, other], 1)])
    with pytest.raises(InputError, match="every image holds several instruments"):
        load_samples(tmp_path, "all")


def test_surgpose_frames_labelling_two_arms_are_left_out_of_training(tmp_path, caplog):
    from tooltipnet.io.keypoints import Keypoints, write_surgpose_arms

    (tmp_path / "masks").mkdir()
    for k in range(4):
        cv2.imwrite(str(tmp_path / "masks" / f"{k:06d}.png"), np.zeros((32, 32), np.uint8))
    frames = [f"{k:06d}" for k in range(4)]
    psm1 = Keypoints(frames, np.tile([[5.0, 6.0], [7.0, 8.0]], (4, 1, 1)), np.full((4, 2), np.nan), [""] * 4, "psm1")
    psm3_tips = np.full((4, 2, 2), np.nan)
    psm3_tips[1] = [[20.0, 21.0], [22.0, 23.0]]  # frame 1 shows the second arm too
    psm3_tips[3, 0] = [20.0, 21.0]  # and frame 3, with one of its tips labelled
    psm3 = Keypoints(frames, psm3_tips, np.full((4, 2), np.nan), [""] * 4, "psm3")
    write_surgpose_arms(tmp_path / "keypoints.yaml", {"PSM1": psm1, "PSM3": psm3})
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        samples = load_samples(tmp_path, "train")
    assert [s.path.name for s in samples] == ["000000.png", "000002.png"]
    np.testing.assert_allclose(samples[0].tips, [[5.0, 6.0], [7.0, 8.0]])
    assert "2 images hold several instruments" in caplog.text


def test_real_masks_meet_their_keypoints_by_the_number_in_their_names(tmp_path):
    from tooltipnet.io.keypoints import Keypoints

    (tmp_path / "masks").mkdir()
    for k in range(3):
        cv2.imwrite(str(tmp_path / "masks" / f"frame_{k:04d}.png"), np.zeros((32, 32), np.uint8))
    tips = np.stack([[[5.0 + k, 6.0], [7.0, 8.0]] for k in range(3)])
    write_keypoints(tmp_path / "keypoints.csv", Keypoints(["0", "1", "2"], tips))
    samples = load_samples(tmp_path, "train")
    assert [s.path.name for s in samples] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    np.testing.assert_allclose(samples[2].tips, tips[2])
    for k in range(3):
        (tmp_path / "masks" / f"frame_{k:04d}.png").rename(tmp_path / "masks" / f"take_{'abc'[k]}.png")
    with pytest.raises(InputError, match="none of its 3 frames matches one of the 3 masks"):
        load_samples(tmp_path, "train")
