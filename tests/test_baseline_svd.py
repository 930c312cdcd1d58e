"""The SVD baseline on drawn masks whose tips are known: open, touching at the hinge, closed; no-answer cases."""

import cv2
import numpy as np
import pytest

from tooltipnet.baseline.svd import detect_tips_svd, split_jaws
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.labels import Part
from tooltipnet.prediction import NO_GRIPPER, NO_WRIST, OK

SHIFT = 4  # cv2 sub-pixel drawing: coordinates in 1/16 px


def _fill(labels, corners, part):
    cv2.fillPoly(labels, [np.round(np.asarray(corners) * (1 << SHIFT)).astype(np.int32)], int(part),
                 lineType=cv2.LINE_8, shift=SHIFT)


def _bar(start, direction, length, width):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    n = np.array([-d[1], d[0]]) * width / 2
    s = np.asarray(start, float)
    return [s - n, s + n, s + d * length + n, s + d * length - n]


def draw_instrument(angle_deg=20.0, opening_deg=40.0, jaw_gap=0.0, jaw_len=60.0, jaw_width=9.0, size=(256, 224)):
    """An instrument pointing along ``angle_deg`` with two jaws opening by ``opening_deg`` about a hinge.

    ``jaw_gap`` moves the jaws' roots apart sideways (a gap > 0 leaves two separate components). Returns the label
    map (H, W) and the true tips (2, 2): the centre of each jaw's distal edge.
    """
    w, h = size
    labels = np.zeros((h, w), np.uint8)
    a = np.deg2rad(angle_deg)
    axis = np.array([np.cos(a), np.sin(a)])
    normal = np.array([-axis[1], axis[0]])
    hinge = np.array([w * 0.42, h * 0.45]) + axis * 10
    _fill(labels, _bar(hinge - axis * 200, axis, 170, 30), Part.SHAFT)
    _fill(labels, _bar(hinge - axis * 32, axis, 32, 20), Part.WRIST)
    tips = []
    for sign in (1, -1):
        half = np.deg2rad(opening_deg / 2) * sign
        d = axis * np.cos(half) + normal * np.sin(half)
        root = hinge + normal * sign * (jaw_width / 2 + jaw_gap / 2)
        _fill(labels, _bar(root, d, jaw_len, jaw_width), Part.GRIPPER)
        tips.append(root + d * jaw_len)
    return labels, np.array(tips)


@pytest.mark.parametrize("angle", [0.0, 33.0, 90.0, 145.0, 250.0])
def test_open_separate_jaws_found_within_two_pixels(angle):
    labels, true = draw_instrument(angle, opening_deg=50, jaw_gap=6)
    assert split_jaws(labels == Part.GRIPPER).method == "components"
    pred = detect_tips_svd(labels)
    assert pred.status == OK and pred.answered and np.isnan(pred.confidence).all()
    assert frame_rmse(pred.tips, true)[0] < 2.0


@pytest.mark.parametrize("angle", [10.0, 120.0])
def test_jaws_touching_at_the_hinge_are_separated(angle):
    labels, true = draw_instrument(angle, opening_deg=45, jaw_gap=-4)  # roots overlap: one component
    n_components = cv2.connectedComponents((labels == Part.GRIPPER).astype(np.uint8), connectivity=8)[0] - 1
    assert n_components == 1
    split = split_jaws(labels == Part.GRIPPER)
    assert split.method in ("erosion", "axis")
    assert frame_rmse(detect_tips_svd(labels).tips, true)[0] < 3.0


def test_erosion_separates_jaws_joined_by_a_thin_bridge():
    labels, true = draw_instrument(0.0, opening_deg=40, jaw_gap=8)
    # A one-pixel bridge between the jaws half-way along: erosion must cut it and give the pixels back.
    mid = true.mean(axis=0) * 0.5 + np.array([0.42 * 256 + 10, 0.45 * 224]) * 0.5
    cv2.line(labels, tuple(int(v) for v in mid - [0, 20]), tuple(int(v) for v in mid + [0, 20]), int(Part.GRIPPER))
    split = split_jaws(labels == Part.GRIPPER)
    assert split.method == "erosion" and split.erosions >= 1
    assert sum(len(j) for j in split.jaws) == int((labels == Part.GRIPPER).sum())  # every pixel given back
    assert frame_rmse(detect_tips_svd(labels).tips, true)[0] < 2.0


def test_closed_jaws_split_along_the_axis():
    labels, true = draw_instrument(30.0, opening_deg=0, jaw_gap=0, jaw_width=7)
    split = split_jaws(labels == Part.GRIPPER)
    assert split.method == "axis"
    pred = detect_tips_svd(labels)
    # Closed, the two tips are one jaw width apart; the method puts one on each side of the axis.
    assert frame_rmse(pred.tips, true)[0] < 3.0
    assert np.linalg.norm(pred.tips[0] - pred.tips[1]) > 2.0


def test_pairing_is_arbitrary_but_best_pairing_recovers_it():
    labels, true = draw_instrument(200.0, opening_deg=60, jaw_gap=6)
    pred = detect_tips_svd(labels)
    assert frame_rmse(pred.tips, true)[0] <= frame_rmse(pred.tips, true, pairing="identity")[0]


def test_no_gripper_and_no_wrist_give_no_answer_not_a_guess():
    labels, _ = draw_instrument()
    no_gripper = np.where(labels == Part.GRIPPER, Part.BACKGROUND, labels).astype(np.uint8)
    pred = detect_tips_svd(no_gripper)
    assert pred.status == NO_GRIPPER and not pred.answered and np.isnan(pred.tips).all()
    no_wrist = np.where(labels == Part.WRIST, Part.SHAFT, labels).astype(np.uint8)
    pred = detect_tips_svd(no_wrist)
    assert pred.status == NO_WRIST and np.isnan(pred.tips).all()
    assert detect_tips_svd(np.zeros((8, 8), np.uint8)).status == NO_GRIPPER


def test_tips_follow_the_wrist_side_not_the_axis_sign():
    # Mirror the drawing: the tips must still be the ends away from the wrist.
    labels, true = draw_instrument(0.0, opening_deg=50, jaw_gap=6)
    flipped = labels[:, ::-1].copy()
    true_flipped = true.copy()
    true_flipped[:, 0] = labels.shape[1] - 1 - true[:, 0]
    assert frame_rmse(detect_tips_svd(flipped).tips, true_flipped)[0] < 2.0
