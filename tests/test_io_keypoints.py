"""Keypoint readers and writers: COCO, SurgPose YAML, CSV round trips, frame matching, bad input."""

import numpy as np
import pytest

from tooltipnet.errors import InputError
from tooltipnet.io.keypoints import (
    Keypoints,
    frame_key,
    frame_matcher,
    frame_number,
    read_keypoints,
    read_surgpose,
    write_keypoints,
)


@pytest.fixture
def kps():
    tips = np.array([[[10.25, 20.5], [30.0, 40.0]],
                     [[-3.5, 600.125], [700.0, 12.0]],
                     [[np.nan, np.nan], [np.nan, np.nan]]])
    conf = np.array([[0.9, 0.8], [0.5, np.nan], [0.0, 0.0]])
    return Keypoints(["000000", "000001", "000002"], tips, conf, ["ok", "ok", "no_wrist"])


@pytest.mark.parametrize("suffix", [".csv", ".json", ".yaml"])
def test_round_trip_every_format(tmp_path, kps, suffix):
    path = tmp_path / f"k{suffix}"
    write_keypoints(path, kps, image_size=(640, 512))
    back = read_keypoints(path)
    assert [frame_key(f) for f in back.frames] == ["0", "1", "2"]
    np.testing.assert_allclose(back.tips, kps.tips, atol=1e-4)  # NaN where NaN
    if suffix != ".yaml":  # SurgPose holds positions only
        np.testing.assert_allclose(back.confidence[:2], kps.confidence[:2])
        assert back.status == kps.status
    if suffix == ".json":
        assert back.sizes[0] == (640, 512)


def test_surgpose_ids_per_arm(tmp_path):
    path = tmp_path / "kp.yaml"
    path.write_text("0:\n  1: [5, 5]\n  4: [100.5, 200]\n  5: [110, 210]\n  11: [300, 310]\n  12: null\n"
                    "1:\n  4: [101, 201]\n  5: null\n  11: [301, 311]\n  12: [320, 330]\n")
    psm1 = read_surgpose(path)
    np.testing.assert_allclose(psm1.tips[0], [[100.5, 200], [110, 210]])
    assert np.isnan(psm1.tips[1, 1]).all() and np.isfinite(psm1.tips[1, 0]).all()
    psm3 = read_keypoints(path, instrument="PSM3")
    np.testing.assert_allclose(psm3.tips[1], [[301, 311], [320, 330]])
    assert np.isnan(psm3.tips[0, 1]).all()


def test_frame_keys_meet_across_names():
    assert frame_key("masks/000012.png") == frame_key("000012") == frame_key(12) == "12"
    assert frame_key("clip3/frame_a.png") == "frame_a"
    k = Keypoints(["masks/000007.png"], np.zeros((1, 2, 2)))
    assert k.find("7") == 0 and k.find("000007.png") == 0 and k.find("8") is None


def test_masks_meet_frames_by_key_else_by_the_number_in_their_names():
    by_key = frame_matcher(["000012.png", "frame_5.png"], ["12", "5"], "masks", "truth.csv")
    assert by_key("000012.png") == "12" and by_key("frame_5.png") is None  # one meets by key: the rule for all
    by_number = frame_matcher(["frame_0012.png", "frame_0013.png"], ["img_12", "13", "14"], "masks", "truth.csv")
    assert by_number("frame_0012.png") == "img_12" and by_number("frame_0013.png") == "13"
    assert by_number("frame_0099.png") is None and frame_number("masks/cam1_frame_0012.png") == 12
    # Two names with one number (two cameras' frame 12) leave no rule to meet by: a one-line error naming both sides.
    with pytest.raises(InputError, match=r"truth.csv: none of its 1 frames matches one of the 2 masks in masks"
                                         r".*mask 'left_12', frame '12'"):
        frame_matcher(["left_12.png", "right_12.png"], ["12"], "masks", "truth.csv")
    with pytest.raises(InputError, match="none of its"):
        frame_matcher(["a.png"], ["b"], "masks", "truth.csv")


def test_csv_non_numeric_names_file_and_frame(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("frame,tip,x,y,confidence\n0,1,1,2,0.5\n0,2,3,4,0.5\n"
                    "1,1,abc,2,0.5\n1,2,3,4,\n2,1,5,6,\n")
    with pytest.raises(InputError, match=r"bad.csv: frame 1: line 4: x is 'abc'"):
        read_keypoints(path)
    lenient = read_keypoints(path, lenient=True)
    assert lenient.frames == ["0"]
    assert [(i.frame, "x is" in i.message or "missing" in i.message) for i in lenient.issues] == [
        ("1", True), ("2", True)]
    assert "tip 2 is missing" in lenient.issues[1].message


def test_surgpose_missing_tip_and_non_numeric(tmp_path):
    path = tmp_path / "kp.yaml"
    path.write_text("0:\n  4: [1, 2]\n  5: [3, 4]\n3:\n  4: [1, 2]\n7:\n  4: [x, 2]\n  5: [3, 4]\n")
    with pytest.raises(InputError, match=r"kp.yaml: frame 3: keypoint 5 .* is missing"):
        read_keypoints(path)
    lenient = read_keypoints(path, lenient=True)
    assert lenient.frames == ["0"] and [i.frame for i in lenient.issues] == ["3", "7"]
    assert "not a number" in lenient.issues[1].message


def test_coco_and_format_errors(tmp_path):
    with pytest.raises(InputError, match="cannot tell the keypoint format"):
        read_keypoints(tmp_path / "k.txt")
    with pytest.raises(InputError, match="no such file"):
        read_keypoints(tmp_path / "k.csv")
    (tmp_path / "k.yaml").write_text("[1, 2")
    with pytest.raises(InputError, match="k.yaml: not a readable YAML"):
        read_keypoints(tmp_path / "k.yaml")
    dup = Keypoints(["000003", "3.png"], np.zeros((2, 2, 2)), source="d.csv")
    with pytest.raises(InputError, match="same frame"):
        dup.index()


def test_instrument_tips_of_every_instrument_from_coco_and_surgpose(tmp_path):
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco
    from tooltipnet.io.keypoints import read_instrument_tips

    a, b = np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([[100.0, 120.0], [130.0, 140.0]])
    write_coco(tmp_path / "t.json", [AnnotatedImage("000003.png", 64, 64, [TipInstance(a), TipInstance(b)], 3),
                                     AnnotatedImage("000004.png", 64, 64, [], 4)])
    tips, issues = read_instrument_tips(tmp_path / "t.json")
    assert set(tips) == {"3", "4"} and tips["4"].shape == (0, 2, 2) and not issues
    np.testing.assert_allclose(tips["3"], np.stack([a, b]))
    # SurgPose: both arms of a frame; an arm with one tip not labelled is left out and named; an arm whose ids are
    # absent is not in view.
    (tmp_path / "k.yaml").write_text("0: {4: [10, 20], 5: [30, 40], 11: [100, 120], 12: [130, 140]}\n"
                                     "1: {4: [10, 20], 5: null, 11: [100, 120], 12: [130, 140]}\n"
                                     "2: {4: [10, 20], 5: [30, 40]}\n")
    tips, issues = read_instrument_tips(tmp_path / "k.yaml")
    np.testing.assert_allclose(tips["0"], np.stack([a, b]))
    np.testing.assert_allclose(tips["1"], b[None])
    np.testing.assert_allclose(tips["2"], a[None])
    assert [(i.frame, "PSM1" in i.message) for i in issues] == [("1", True)]


def test_instrument_tracks_are_read_by_who_each_instrument_is(tmp_path):
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco
    from tooltipnet.io.keypoints import Keypoints, read_instrument_tracks, write_surgpose_arms

    a, b = np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([[110.0, 120.0], [130.0, 140.0]])
    # COCO: the track_id says who is who, whatever the order of the annotations in each image.
    first = [TipInstance(a, track_id=7), TipInstance(b, track_id=2)]
    second = [TipInstance(b + 1, track_id=2), TipInstance(a + 1, track_id=7)]
    images = [AnnotatedImage("masks/000001.png", 64, 64, first, image_id=1),
              AnnotatedImage("masks/000002.png", 64, 64, second, image_id=2)]
    write_coco(tmp_path / "t.json", images)
    tracks = read_instrument_tracks(tmp_path / "t.json")
    assert list(tracks) == ["track 2", "track 7"]
    np.testing.assert_allclose(tracks["track 7"]["2"], a + 1)
    np.testing.assert_allclose(tracks["track 2"]["1"], b)
    # SurgPose: one entry per arm; a frame where an arm's tip is not labelled holds NaN.
    write_surgpose_arms(tmp_path / "k.yaml", {"PSM1": Keypoints(["0", "1"], np.stack([a, np.full((2, 2), np.nan)])),
                                              "PSM3": Keypoints(["0", "1"], np.stack([b, b]))})
    tracks = read_instrument_tracks(tmp_path / "k.yaml")
    assert list(tracks) == ["PSM1", "PSM3"] and np.isnan(tracks["PSM1"]["1"]).all()
    np.testing.assert_allclose(tracks["PSM3"]["1"], b)
    # Several annotations per image and no track_id: who is who cannot be known, a one-line error.
    write_coco(tmp_path / "u.json", [AnnotatedImage("000001.png", 64, 64, [TipInstance(a), TipInstance(b)])])
    with pytest.raises(InputError, match="no track_id"):
        read_instrument_tracks(tmp_path / "u.json")
    # Two images under one id would hand one image the other's annotations: refused on writing.
    images[1].image_id = 1
    with pytest.raises(InputError, match="2 images have id 1"):
        write_coco(tmp_path / "v.json", images)
    import json

    doc = json.loads((tmp_path / "t.json").read_text())
    doc["images"][1]["id"] = doc["images"][0]["id"]
    (tmp_path / "w.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="share id"):
        read_instrument_tracks(tmp_path / "w.json")
