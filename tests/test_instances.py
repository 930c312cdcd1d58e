"""Splitting a frame into instruments and detecting each one's tips; bad input answers per instrument."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.instances import (
    DETECTOR_FAILED,
    FRAME_EMPTY,
    FRAME_INSEPARABLE,
    FRAME_OVERLAPPING,
    FRAME_SEPARATE,
    FRAME_SINGLE,
    SplitConfig,
    detect_instances,
    looks_like_several_instruments,
    match_instances,
    split_by_instance_map,
    split_instruments,
)
from tooltipnet.labels import Part
from tooltipnet.prediction import INSEPARABLE, NO_GRIPPER, NO_WRIST, OK, SHAFT_ONLY, TIPS_OUTSIDE, TipPrediction
from tooltipnet.sim.flaws import find_jaws, make_realistic
from tooltipnet.sim.multi import InstrumentSpec, compose_instruments, drawn_instrument, render_instruments

SIZE = (320, 256)


def far_end_detector(labels: np.ndarray) -> TipPrediction:
    """A small geometric detector for the tests: the centre of each jaw's far end from the pivot."""
    jaws = find_jaws(labels)
    if jaws is None:
        return TipPrediction.no_answer(NO_GRIPPER)
    tips = np.array(jaws.tips if len(jaws.tips) == 2 else jaws.tips * 2)
    return TipPrediction(tips, np.ones(2))


def _rmse(pred: TipPrediction, true: np.ndarray) -> float:
    return float(frame_rmse(pred.tips[None], np.asarray(true)[None])[0])


def test_empty_frame_has_no_instance():
    split, results = detect_instances(np.zeros((32, 32), np.uint8), far_end_detector)
    assert split.case == FRAME_EMPTY and results == []


def test_one_instrument_is_one_instance_with_its_tips():
    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_angle=0.4, shaft_width=36)
    split, results = detect_instances(inst.labels, far_end_detector)
    assert split.case == FRAME_SINGLE
    assert [r.instance_id for r in results] == [1]
    assert results[0].case == OK and results[0].status == OK
    assert _rmse(results[0].prediction, inst.tips) < 2.5


def test_specks_are_dropped_not_counted_as_instruments():
    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_angle=0.4, shaft_width=36)
    labels = inst.labels.copy()
    labels[20:24, 280:284] = Part.GRIPPER
    labels[230:233, 40:43] = Part.WRIST
    split = split_instruments(labels)
    assert len(split.instances) == 1 and split.dropped_px == 16 + 9
    # A speck of wrist and gripper together, alone in the tissue, is a speck too (a far instrument's end is told
    # apart only where it lies against another instrument).
    labels[200:206, 250:256] = Part.WRIST
    labels[200:206, 256:262] = Part.GRIPPER
    split = split_instruments(labels)
    assert len(split.instances) == 1 and split.dropped_px == 16 + 9 + 72


def test_salt_noise_makes_no_instrument_and_costs_no_time():
    """Scattered single labelled pixels (a segmentation network's noise) are dropped before the pieces are
    paired. Each one was a piece of its own in the pairwise shaft search (1 % of salt on this frame took 6-8 s
    against 0.01 s now, on the 2-core AMD EPYC of session 20), and a lone gripper pixel passed for an instrument
    (two and six extra instruments at 0.2 % and 1 %)."""
    import time

    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_angle=0.4, shaft_width=36)
    clean = split_instruments(inst.labels)
    rng = np.random.default_rng(3)
    for share in (0.002, 0.01):
        noisy = inst.labels.copy()
        salt = rng.random(noisy.shape) < share
        noisy[salt] = rng.integers(0, len(Part), int(salt.sum()))
        start = time.perf_counter()
        split = split_instruments(noisy)
        assert time.perf_counter() - start < 2.0
        assert [i.case for i in split.instances] == [OK] and split.case == FRAME_SINGLE
        overlap = (split.instances[0].mask & clean.instances[0].mask).sum() / clean.instances[0].mask.sum()
        assert overlap > 0.98 and split.dropped_px > 0
    # Two pixels touching nothing are noise. A detached blob of three is left to the rules that follow: in clean
    # renders a detached wrist of 3 px can be all the wrist that shows.
    labels = inst.labels.copy()
    labels[20, 280:282] = Part.GRIPPER
    assert len(split_instruments(labels).instances) == 1 and split_instruments(labels).dropped_px == 2


def test_several_instruments_are_told_from_one_whose_gripper_falls_apart(rendered_pair):
    left = drawn_instrument(SIZE, pivot=(110, 150), shaft_angle=-0.3, shaft_width=30, opening=0.5)
    right = drawn_instrument(SIZE, pivot=(220, 110), shaft_angle=np.pi + 0.4, shaft_width=30, opening=0.8)
    assert looks_like_several_instruments(compose_instruments([left.labels, right.labels]))
    assert looks_like_several_instruments(rendered_pair.labels)
    assert not looks_like_several_instruments(left.labels)
    # One instrument whose open jaws a flaw cuts into two gripper pieces is still one instrument.
    cut = left.labels.copy()
    jaws = np.argwhere(cut == Part.GRIPPER)
    centre = jaws.mean(axis=0)
    axis = np.linalg.svd(jaws - centre, full_matrices=False)[2][0]
    across = np.abs((jaws - centre) @ np.array([-axis[1], axis[0]])) < 2.5
    cut[tuple(jaws[across].T)] = 0
    assert cv2.connectedComponents((cut == Part.GRIPPER).astype(np.uint8))[0] - 1 >= 2
    assert not looks_like_several_instruments(cut)
    assert not looks_like_several_instruments(np.zeros((40, 40), np.uint8))


def test_two_separate_drawn_instruments_get_their_own_tips_and_stable_ids():
    left = drawn_instrument(SIZE, pivot=(110, 150), shaft_angle=-0.3, shaft_width=30, opening=0.5)
    right = drawn_instrument(SIZE, pivot=(220, 110), shaft_angle=np.pi + 0.4, shaft_width=30, opening=0.8)
    frame = compose_instruments([left.labels, right.labels])
    split, results = detect_instances(frame, far_end_detector)
    assert split.case == FRAME_SEPARATE and len(results) == 2
    # Ids follow the entry point clockwise from the top-left corner: the right edge comes before the left one.
    assert results[0].instance.entry[0] > results[1].instance.entry[0]
    for result, truth in zip(results, (right, left)):
        assert result.status == OK
        assert _rmse(result.prediction, truth.tips) < 2.5
    # The same frame, mirrored in the order it was composed, gives the same ids.
    again = split_instruments(compose_instruments([right.labels, left.labels]))
    assert [i.entry.tolist() for i in again.instances] == [i.instance.entry.tolist() for i in results]


def _kept_image(name: str, kind: str = "labels") -> np.ndarray:
    """An image kept in `tests/data/` as `NAME.KIND.png`, as stored (part labels, or a renderer's instance ids)."""
    return cv2.imread(str(Path(__file__).parent / "data" / f"{name}.{kind}.png"), cv2.IMREAD_UNCHANGED)


def _rendered_frame(name: str) -> tuple[np.ndarray, np.ndarray]:
    """A rendered frame kept in `tests/data/`: its part labels and the renderer's instance ids."""
    return _kept_image(name, "labels"), _kept_image(name, "instances")


def _rendered_gripper_id(inst, truth: np.ndarray) -> int:
    """The one rendered instrument whose gripper an instance holds (asserted: a gripper of two is a wrong split)."""
    ids = np.unique(truth[inst.labels == Part.GRIPPER])
    assert len(ids) == 1, "each instance holds one rendered instrument's gripper"
    return int(ids[0])


def _assert_split_into(frame, truths, case):
    split, results = detect_instances(frame, far_end_detector)
    assert split.case == case and len(results) == len(truths)
    pairs = match_instances(results, np.stack([t.tips for t in truths]))
    assert sorted(j for _, j in pairs) == list(range(len(truths)))
    for i, j in pairs:
        assert results[i].status == OK
        assert _rmse(results[i].prediction, truths[j].tips) < 2.5
    return results


def test_a_shaft_cut_in_two_by_another_instruments_wrist_stays_one_instrument():
    under = drawn_instrument(SIZE, pivot=(230, 150), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=(140, 190), shaft_angle=-np.pi / 2, shaft_width=30, opening=0.6)
    frame = compose_instruments([under.labels, over.labels])
    under_pieces = cv2.connectedComponents(((frame == Part.SHAFT) & (under.labels == Part.SHAFT)
                                            ).astype(np.uint8), connectivity=8)[0] - 1
    assert under_pieces >= 2
    _assert_split_into(frame, [under, over], FRAME_OVERLAPPING)


def test_crossing_shafts_are_cut_into_two_straight_shafts():
    under = drawn_instrument(SIZE, pivot=(230, 150), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=(140, 110), shaft_angle=-np.pi / 2, shaft_width=30, opening=0.6)
    frame = compose_instruments([under.labels, over.labels])
    assert cv2.connectedComponents((frame == Part.SHAFT).astype(np.uint8), connectivity=8)[0] - 1 == 1
    results = _assert_split_into(frame, [under, over], FRAME_OVERLAPPING)
    for result in results:
        own = under if result.instance.mask[150, 300] or result.instance.mask[150, 5] else over
        shaft = (own.labels == Part.SHAFT)
        # Each instance holds its own shaft and little of the other's.
        assert (result.instance.mask & shaft).sum() >= 0.95 * shaft.sum()
        assert (result.instance.mask & ~(own.labels > 0)).sum() <= 0.1 * shaft.sum()


def test_shafts_side_by_side_are_split_by_their_wrists():
    a = drawn_instrument(SIZE, pivot=(170, 110), shaft_angle=0.0, shaft_width=36)
    b = drawn_instrument(SIZE, pivot=(170, 146), shaft_angle=0.0, shaft_width=36)
    _assert_split_into(compose_instruments([a.labels, b.labels]), [a, b], FRAME_OVERLAPPING)


@pytest.fixture(scope="module")
def rendered_pair():
    specs = [InstrumentSpec((380, 300), 0.10, 0.0, (0.3, 0.2, 0.3, 0.7), tilt=0.2),
             InstrumentSpec((250, 200), 0.08, 1.2, (0.0, -0.3, 0.1, 0.5))]
    try:
        return render_instruments(specs)
    except TooltipnetError as exc:  # no EGL on this machine
        pytest.skip(str(exc))


def test_the_several_instrument_check_looks_at_a_high_definition_mask_no_finer_than_640_px(rendered_pair):
    """The check only warns: a 1920x1536 mask (the rendered pair and a single instrument enlarged 3x) gets the
    answer of its 640x512 original, and the splitter it may run works on that size (sub-sampled, not resized),
    so that the check costs about what the original's does instead of nine times it."""
    import time

    single = drawn_instrument((640, 512), pivot=(220, 300), shaft_angle=-0.3, shaft_width=60, opening=0.5).labels
    for labels, several in ((rendered_pair.labels, True), (single, False)):
        large = cv2.resize(labels, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
        assert looks_like_several_instruments(labels) is several
        assert looks_like_several_instruments(large) is several
    large = cv2.resize(rendered_pair.labels, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    times = {}
    for name, labels in (("original", rendered_pair.labels), ("large", large)):
        t0 = time.perf_counter()
        for _ in range(3):
            looks_like_several_instruments(labels)
        times[name] = time.perf_counter() - t0
    assert times["large"] < 3 * times["original"], times  # nine times the pixels; before, about 7x the time


def test_two_rendered_instruments_one_over_the_other_are_split_with_their_own_tips(rendered_pair):
    r = rendered_pair
    assert (r.instances == 1).any() and (r.instances == 2).any()
    split, results = detect_instances(r.labels, far_end_detector)
    assert len(results) == 2 and split.case == FRAME_OVERLAPPING
    pairs = dict(match_instances(results, r.tips))
    assert sorted(pairs.values()) == [0, 1]
    for i, j in pairs.items():
        inst = results[i].instance
        # The instance holds (nearly) the rendered instrument's own pixels and not the other's.
        own = r.instances == j + 1
        assert (inst.mask & own).sum() >= 0.97 * own.sum()
        assert (inst.mask & (r.instances == 2 - j)).sum() <= 0.03 * own.sum()
        assert results[i].status == OK
        assert _rmse(results[i].prediction, r.tips[j]) < 6.0
        other = r.tips[1 - j]
        assert _rmse(results[i].prediction, other) > 30.0


def test_split_survives_realistic_flaws(rendered_pair):
    for seed in range(3):
        flawed = make_realistic(rendered_pair.labels, np.random.default_rng(seed), strength=1.0)
        split, results = detect_instances(flawed, far_end_detector)
        assert len(results) == 2


def test_no_gripper_returns_no_tip():
    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_width=36, draw_gripper=False)
    _, results = detect_instances(inst.labels, far_end_detector)
    assert len(results) == 1
    assert results[0].status == NO_GRIPPER and not results[0].prediction.answered


def test_shaft_only_at_the_border_returns_shaft_only():
    inst = drawn_instrument(SIZE, pivot=(400, 100), shaft_angle=0.0, shaft_width=36)  # wrist and jaws off image
    assert set(np.unique(inst.labels)) == {0, int(Part.SHAFT)}
    _, results = detect_instances(inst.labels, far_end_detector)
    assert [r.status for r in results] == [SHAFT_ONLY]
    assert np.isnan(results[0].prediction.tips).all()


def test_gripper_without_wrist_says_so_and_still_answers():
    inst = drawn_instrument(SIZE, pivot=(150, 128), shaft_width=36, draw_wrist=False)
    _, results = detect_instances(inst.labels, far_end_detector)
    gripper = [r for r in results if Part.GRIPPER in r.instance.parts]
    assert len(gripper) == 1 and gripper[0].case == NO_WRIST
    assert gripper[0].prediction.answered


def test_instruments_whose_grippers_interlock_are_inseparable():
    a = drawn_instrument(SIZE, pivot=(100, 128), shaft_angle=0.0, shaft_width=36)
    b = drawn_instrument(SIZE, pivot=(220, 128), shaft_angle=np.pi, shaft_width=36)
    split, results = detect_instances(compose_instruments([a.labels, b.labels]), far_end_detector)
    assert split.case == FRAME_INSEPARABLE and len(results) == 2
    assert all(r.status == INSEPARABLE and not r.prediction.answered for r in results)
    assert all("gripper" in r.note for r in results)


def test_tips_cut_by_the_border_are_tips_outside():
    inst = drawn_instrument(SIZE, pivot=(285, 128), shaft_angle=0.0, shaft_width=36)  # jaws leave the image
    _, results = detect_instances(inst.labels, far_end_detector)
    assert [r.status for r in results] == [TIPS_OUTSIDE]


def test_a_failing_detector_and_garbage_masks_never_crash():
    def broken(labels):
        raise RuntimeError("boom")

    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_width=36)
    _, results = detect_instances(inst.labels, broken)
    assert results[0].status == DETECTOR_FAILED and "boom" in results[0].note
    rng = np.random.default_rng(0)
    for _ in range(5):
        noise = rng.integers(0, 4, size=(64, 80)).astype(np.uint8)
        split, results = detect_instances(noise, far_end_detector)
        assert all(isinstance(r.status, str) for r in results)
    _, results = detect_instances(np.full((40, 40), Part.GRIPPER, np.uint8), far_end_detector)
    assert all(isinstance(r.status, str) for r in results)


def test_what_is_not_a_label_map_is_a_clear_error():
    with pytest.raises(InputError, match="2-D"):
        split_instruments(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="Part"):
        split_instruments(np.full((4, 4), 7, np.uint8))


def test_segment_distance_and_instrument_clearance():
    """The exact segment distance (crossing, parallel, end to end), and the clearance test on two posed LNDs:
    side by side an inch apart they are clear, pushed into one another they are not."""
    from tooltipnet.sim import kinematics as kin
    from tooltipnet.sim.instrument import builtin_lnd
    from tooltipnet.sim.multi import _segment_distance, body_segments, instruments_clear
    from tooltipnet.sim.render import PlacedInstrument

    o, x, y, z = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    assert _segment_distance(-x, x, -y + 0.3 * z, y + 0.3 * z) == pytest.approx(0.3)  # crossing, 0.3 apart
    assert _segment_distance(o, x, 0.5 * y, x + 0.5 * y) == pytest.approx(0.5)  # parallel
    assert _segment_distance(o, x, 2 * x, 3 * x) == pytest.approx(1.0)  # collinear, end to end
    assert _segment_distance(o, x, 2 * x + y, 2 * x + 2 * y) == pytest.approx(np.sqrt(2.0))  # beyond both ends
    lnd = builtin_lnd()
    q = np.array([0.0, 0.0, 0.0, 0.5])

    def placed(offset):
        return PlacedInstrument(lnd, q, kin.transform(np.eye(3), np.array([offset, 0.0, 0.08])))

    a = placed(0.0)
    shaft = body_segments(a)[0]
    assert np.linalg.norm(shaft[1] - shaft[0]) == pytest.approx(lnd.shaft_proximal_distance)
    assert instruments_clear(a, placed(0.025)) and not instruments_clear(a, placed(0.006))
    assert not instruments_clear(a, placed(0.0))


@pytest.mark.parametrize("name", ["far_wrist_beside_near_shaft", "small_far_instrument_on_near_shaft"])
def test_a_far_instrument_against_a_near_shaft_is_an_instrument_of_its_own(name):
    """Rendered pairs from the two-instrument benchmark (`tests/data/NAME.*.png`: part labels and the renderer's
    instance ids) in which the near instrument hides the far one's shaft. In the first, the far wrist lies against
    the near shaft's side, far from the free end where the near wrist sits: not a second wrist of the near one.
    In the second the far wrist and gripper are small beside a 170-px shaft: not slivers of it, and not a speck
    (measured against their own wrist's width). Each made the frame one instrument before."""
    frame, truth = _rendered_frame(name)
    split = split_instruments(frame)
    assert split.case == FRAME_OVERLAPPING and len(split.instances) == 2
    for inst in split.instances:
        gripper = inst.labels == Part.GRIPPER
        ids, counts = np.unique(truth[gripper], return_counts=True)
        assert len(ids) == 1, "each instance holds one rendered instrument's gripper"
        assert counts[0] == ((truth == ids[0]) & (frame == Part.GRIPPER)).sum()
    far = [inst for inst in split.instances if "no shaft in view" in inst.note]
    assert len(far) == 1 and not (far[0].labels == Part.SHAFT).any()


@pytest.mark.parametrize("name", ["shaft_in_two_pieces_at_border", "wrist_end_on_at_border"])
def test_one_instrument_whose_wrist_cuts_its_shaft_in_two_at_the_border(name):
    """Rendered one-instrument frames (`tests/data/NAME.labels.png`): the wrist, nearer the camera, covers the
    shaft where it enters, so the shaft shows as two pieces that both meet the wrist. In the first the wrist carries
    one gripper piece (it was split into an `ok` and a `no_gripper` instrument), in the second, seen end-on, its two
    jaws are separate pieces but the wrist reaches the border itself (it was split into two `ok` ones)."""
    frame = _kept_image(name)
    split = split_instruments(frame)
    assert split.case == FRAME_SINGLE and len(split.instances) == 1 and split.instances[0].case == OK
    assert (split.instances[0].labels > 0).sum() >= (frame > 0).sum() - split.dropped_px
    assert (split.instances[0].labels == Part.SHAFT).sum() == (frame == Part.SHAFT).sum()


def test_a_wrist_cut_in_two_by_its_own_shaft_is_not_a_second_instrument():
    """A rendered pair-video frame (`tests/data/own_shaft_over_its_wrist.*.png`, pair sequence 7, frame 2 of
    bench_downstream): the near instrument is seen from behind its wrist, so its own shaft covers the wrist's
    middle and leaves a wrist piece on either side, one of them with no gripper; its shaft and the far
    instrument's touch at the border. The gripperless piece had fitted a shaft line of its own and cut the near
    shaft into a third, `no_gripper` instrument."""
    frame, truth = _rendered_frame("own_shaft_over_its_wrist")
    near_wrist = (frame == Part.WRIST) & (truth == 1)
    assert cv2.connectedComponents(near_wrist.astype(np.uint8), connectivity=8)[0] - 1 == 2
    split = split_instruments(frame)
    assert len(split.instances) == 2 and all(inst.case == OK for inst in split.instances)
    for inst in split.instances:
        if _rendered_gripper_id(inst, truth) == 1:
            assert inst.mask[near_wrist].all(), "both pieces of the near wrist stay with its gripper"


def _crossed_pair(over_pivot, over_angle):
    under = drawn_instrument(SIZE, pivot=(150, 128), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=over_pivot, shaft_angle=over_angle, shaft_width=30, opening=0.6)
    frame = compose_instruments([under.labels, over.labels])
    ids = np.where(over.labels > 0, 9, np.where(under.labels > 0, 4, 0)).astype(np.uint16)
    return under, over, frame, ids


@pytest.mark.parametrize("over_pivot, over_angle, splitter_says", [
    ((185, 120), -2.2, FRAME_SINGLE),  # the near gripper lies across the far one's: one blob to the splitter
    ((180, 140), -np.pi / 2, FRAME_INSEPARABLE),  # one gripper piece meets both wrists
])
def test_an_instance_map_separates_what_the_labels_run_together(over_pivot, over_angle, splitter_says):
    under, over, frame, ids = _crossed_pair(over_pivot, over_angle)
    assert split_instruments(frame).case == splitter_says  # what the map is for
    split, results = detect_instances(frame, far_end_detector, instance_map=ids)
    assert split.case == FRAME_OVERLAPPING and split.dropped_px == 0
    assert [r.instance_id for r in results] == [4, 9]  # the map's own ids, which a video tracker keeps
    for result, truth in zip(results, (under, over)):
        assert result.case == OK and result.status == OK
        assert _rmse(result.prediction, truth.tips) < 2.5
        assert np.array_equal(result.instance.mask, (ids == result.instance_id) & (frame > 0))
        assert np.array_equal(result.instance.labels, np.where(ids == result.instance_id, frame, 0))
    assert not (results[0].instance.mask & results[1].instance.mask).any()


def test_an_instance_map_reads_each_instruments_case_from_its_parts():
    inst = drawn_instrument(SIZE, pivot=(170, 120), shaft_angle=0.4, shaft_width=36)
    ids = np.zeros(inst.labels.shape, np.int32)
    shaft, wrist, gripper = (inst.labels == p for p in (Part.SHAFT, Part.WRIST, Part.GRIPPER))
    for instance_id, where in ((1, shaft), (2, wrist), (3, gripper)):
        ids[where] = instance_id
    split = split_by_instance_map(inst.labels, ids)
    assert [(i.instance_id, i.case) for i in split.instances] == [(1, SHAFT_ONLY), (2, NO_GRIPPER), (3, NO_WRIST)]
    _, results = detect_instances(inst.labels, far_end_detector, instance_map=ids)
    assert [r.prediction.answered for r in results] == [False, False, True]
    # Labelled pixels of no id are dropped and counted; an id with no labelled pixel makes no instrument.
    ids[shaft] = 0
    ids[0, 0] = 7
    split = split_by_instance_map(inst.labels, ids)
    assert [i.instance_id for i in split.instances] == [2, 3] and split.dropped_px == int(shaft.sum())


def test_a_bad_instance_map_is_a_one_line_error():
    _, _, frame, ids = _crossed_pair((185, 120), -2.2)
    with pytest.raises(InputError, match="must match"):
        split_by_instance_map(frame, ids[:-1])
    with pytest.raises(InputError, match=">= 0"):
        split_by_instance_map(frame, ids.astype(np.int32) - 5)
    with pytest.raises(InputError, match="integers"):
        split_by_instance_map(frame, ids.astype(np.float32))


def test_instrument_evaluation_scores_each_true_instrument_once():
    from tooltipnet.eval.instruments import NOT_FOUND, InstrumentEvaluation

    left = drawn_instrument(SIZE, pivot=(110, 150), shaft_angle=-0.3, shaft_width=30, opening=0.5)
    right = drawn_instrument(SIZE, pivot=(220, 110), shaft_angle=np.pi + 0.4, shaft_width=30, opening=0.8)
    frame = compose_instruments([left.labels, right.labels])
    _, results = detect_instances(frame, far_end_detector)
    evaluation = InstrumentEvaluation()
    # A third true instrument nobody found, and the two found ones.
    nowhere = np.array([[5.0, 5.0], [8.0, 5.0]])
    matches = evaluation.add_frame("f", results, np.stack([right.tips, nowhere, left.tips]))
    assert [m.true_index for m in matches] == [0, 1, 2]
    assert matches[1].status == NOT_FOUND and np.isnan(matches[1].rmse)
    assert matches[0].rmse < 2.5 and matches[2].rmse < 2.5 and matches[0].instance_id != matches[2].instance_id
    summary = evaluation.summary
    assert summary.n_frames == 3 and summary.accuracy == pytest.approx(2 / 3) and evaluation.extra == 0
    # Answers with no true instrument to match are counted apart, not as misses.
    evaluation.add_frame("g", results, right.tips[None])
    assert evaluation.extra == 1 and evaluation.summary.n_frames == 4


def test_two_shafts_run_together_in_a_v_are_cut_where_they_enter_the_image():
    """A rendered pair-video frame (`tests/data/two_shafts_in_a_v.*.png`, pair sequence 0, frame 70 of
    bench_downstream): the far instrument's shaft enters at the top and runs behind the near one's, which enters at
    the right, so the two shafts form one piece that meets the border twice; the far instrument's jaws show below
    the near shaft, touching nothing but it. The splitter had answered one instrument holding both grippers."""
    frame, truth = _rendered_frame("two_shafts_in_a_v")
    assert cv2.connectedComponents((frame == Part.SHAFT).astype(np.uint8), connectivity=8)[0] - 1 == 1
    split = split_instruments(frame)
    assert len(split.instances) == 2 and all(inst.case == OK for inst in split.instances)
    for inst in split.instances:
        own = _rendered_gripper_id(inst, truth)
        own_shaft = (frame == Part.SHAFT) & (truth == own)
        assert inst.mask[own_shaft].mean() > 0.9, "each instance holds its own instrument's shaft"
        entry = tuple(np.round(inst.entry).astype(int))
        assert truth[entry[1], entry[0]] == own, "each shaft enters where its instrument does"
    # Tracking keeps such a merge whole and shares it out by the instruments it already follows.
    assert len(split_instruments(frame, SplitConfig(cut_v_shafts=False)).instances) == 1


def test_a_wrist_cut_in_two_by_its_own_gripper_on_a_shared_shaft_takes_one_shaft_line():
    """A rendered pair-video frame (`tests/data/wrist_cut_by_its_gripper_on_a_shared_shaft.*.png`, pair sequence
    7, frame 52 of bench_downstream): the far instrument's shaft runs into the near one's, and the far instrument's
    gripper lies across its own wrist, cutting it into two pieces. Each piece had fitted a shaft line of its own,
    so the shared shaft was cut into three strips and the frame answered three instruments."""
    frame, truth = _rendered_frame("wrist_cut_by_its_gripper_on_a_shared_shaft")
    assert cv2.connectedComponents((frame == Part.SHAFT).astype(np.uint8), connectivity=8)[0] - 1 == 1
    far_wrist = ((frame == Part.WRIST) & (truth == 2)).astype(np.uint8)
    assert cv2.connectedComponents(far_wrist, connectivity=8)[0] - 1 >= 2
    split = split_instruments(frame)
    assert len(split.instances) == 2 and all(inst.case == OK for inst in split.instances)
    for inst in split.instances:
        own = _rendered_gripper_id(inst, truth)
        assert inst.mask[(frame == Part.WRIST) & (truth == own)].all(), "and all of that instrument's wrist"


def test_a_clevis_glimpsed_past_its_wrist_is_not_a_shaft_of_its_own():
    """A rendered pair-video frame (`tests/data/clevis_glimpsed_past_its_wrist.*.png`, pair sequence 7, frame 73):
    a thin sliver of shaft label shows past the far instrument's wrist, inside the picture, touching only a piece of
    that wrist. It had been taken for a shaft with the wrist piece at its end, so the far instrument's gripper met
    two instruments' wrists and the frame answered three instruments, two of them inseparable."""
    frame, truth = _rendered_frame("clevis_glimpsed_past_its_wrist")
    n_shaft, shaft_pieces, stats, _ = cv2.connectedComponentsWithStats((frame == Part.SHAFT).astype(np.uint8),
                                                                       connectivity=8)
    assert n_shaft - 1 == 2 and stats[1:, cv2.CC_STAT_AREA].min() < 100, "a big shaft piece and a sliver"
    split = split_instruments(frame)
    assert len(split.instances) == 2 and all(inst.case == OK for inst in split.instances)
    sliver = shaft_pieces == 1 + int(np.argmin(stats[1:, cv2.CC_STAT_AREA]))
    far = int(np.bincount(truth[sliver]).argmax())
    holder = {}
    for inst in split.instances:
        holder[_rendered_gripper_id(inst, truth)] = inst
    assert set(holder) == {1, 2}
    assert holder[far].mask[(frame == Part.WRIST) & (truth == far)].all(), "the far instrument's wrist is whole"
    assert holder[far].mask[sliver].all(), "and the sliver goes with it"


def test_a_gripper_across_its_own_wrist_is_not_shared_out_as_two_instruments_jaws():
    """A simulated one-instrument mask (`tests/data/gripper_across_its_own_wrist.labels.png`, sim9915 mask 959): the
    gripper lies across its own wrist and cuts it in two, and each wrist piece goes with a shaft piece of its own. To
    the labels this is two instruments whose jaws touch, so the splitter must not share the gripper out between two
    answered instruments: that would put two wrong answers where it now admits it cannot tell (sharing it out along
    each jaw was tried and dropped, `docs/bench-downstream.md`, session 19)."""
    frame = _kept_image("gripper_across_its_own_wrist")
    split = split_instruments(frame)
    assert sum(inst.case == OK and (inst.labels == Part.GRIPPER).any() for inst in split.instances) <= 1


def _box_bound_test_masks() -> list[np.ndarray]:
    """Bundled sample masks, and two of them moved so that the instrument runs off the image's edges and corner:
    where a bounding box meets the border, cropping to it is easiest to get wrong."""
    from tooltipnet.demo import SAMPLES_DIR

    masks = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
             for name in ("clean", "flawed") for f in sorted((SAMPLES_DIR / name / "masks").glob("*.png"))[:6]]
    for m in masks[:2]:
        rows, cols = np.nonzero(m)
        masks.append(np.roll(m, (-int(rows.min()) - 5, -int(cols.min()) - 5), axis=(0, 1)))
    return masks


def test_the_splitter_s_measures_in_a_bounding_box_equal_their_whole_frame_definitions():
    """The splitter measures within the instruments' bounding box for speed; each measure must equal its definition
    over the whole frame, written out here independently: the instrument's width (the image border counts as
    background), the pixels where two pieces meet (8-neighbours), a band's ridge half-width, and where a shaft meets
    the border."""
    from tooltipnet.instances import _contacts, _entry_point, _pieces, _ridge_half_width
    from tooltipnet.sim.flaws import instrument_width_px

    for labels in _box_bound_test_masks():
        whole = cv2.distanceTransform(np.pad((labels > 0).astype(np.uint8), 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        assert instrument_width_px(labels) == pytest.approx(max(1.0, 2.0 * float(whole.max()) - 1.0), abs=1e-5)

        pieces, piece_map, box = _pieces(labels)
        h, w = piece_map.shape
        padded = np.pad(piece_map, 1)
        expected: dict[tuple[int, int], set[tuple[int, int]]] = {}
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                other = padded[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
                for r, c in zip(*np.nonzero((piece_map > 0) & (other > 0) & (other != piece_map))):
                    key = (int(piece_map[r, c]) - 1, int(other[r, c]) - 1)
                    expected.setdefault(key, set()).add((int(r), int(c)))
        got = {k: {tuple(map(int, px)) for px in v} for k, v in _contacts(piece_map, box).items()}
        assert got == expected

        for p in pieces[:4]:
            region = np.zeros(labels.shape, np.uint8)
            region[p.rows, p.cols] = 1
            dist = cv2.distanceTransform(np.pad(region, 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
            ridge = (dist > 1.0) & (dist >= cv2.dilate(dist, np.ones((3, 3), np.uint8)))
            want = float(np.median(dist[ridge])) if ridge.any() else float(dist.max())
            assert _ridge_half_width(labels.shape, [p]) == pytest.approx(want, abs=1e-4)

        shaft = labels == Part.SHAFT
        edge = np.zeros(labels.shape, bool)
        edge[[0, -1], :] = edge[:, [0, -1]] = True
        rows, cols = np.nonzero(edge & (shaft if (edge & shaft).any() else labels > 0))
        want = [np.median(cols), np.median(rows)] if rows.size else [np.nan, np.nan]
        np.testing.assert_array_equal(_entry_point(np.where(shaft, labels, 0), labels > 0), want)
