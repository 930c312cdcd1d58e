"""What a mask leaves open (tooltipnet.eval.ambiguity): the jaw sweep, its region, and the best-answer bound."""

from __future__ import annotations

import numpy as np
import pytest

from tooltipnet.eval.ambiguity import (DEFAULT_RADII_PX, JawPosterior, best_hit_probability, jaw_posterior,
                                       jaw_region, mean_error_floor)
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import builtin_lnd
from tooltipnet.sim.render import PlacedInstrument, Renderer, Scene

CAM = PinholeCamera(300.0, 300.0, 79.5, 63.5, 160, 128)


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


def behind_the_shaft(q4: float = 0.3) -> PlacedInstrument:
    """Seen from behind, the shaft tilted 0.25 rad off the line of sight: the shaft hides the jaws' first half."""
    pose = kin.transform(kin.rotation_about(np.array([1.0, 0, 0]), 0.25), (0.0, 0.0, 0.06))
    return PlacedInstrument(builtin_lnd(), [0.3, 0.0, 0.1, q4], pose)


def side_view() -> PlacedInstrument:
    """Open jaws seen along the normal of their plane: both blades and tips in plain view."""
    pose = kin.transform(kin.rotation_about(np.array([0, 1.0, 0]), np.pi / 2), (0.0, 0.0, 0.08)) @ \
        kin.transform(translation=(0, 0, -0.012))
    return PlacedInstrument(builtin_lnd(), [0, 0, 0, 1.0], pose)


def test_render_labels_of_a_region_is_that_crop_of_the_full_render(renderer):
    scene = Scene(CAM, [behind_the_shaft()])
    full = renderer.render(scene).labels
    np.testing.assert_array_equal(renderer.render_labels(scene), full)
    np.testing.assert_array_equal(renderer.render_labels(scene, (30, 10, 120, 90)), full[10:90, 30:120])
    with pytest.raises(Exception, match="render region"):
        renderer.render_labels(scene, (0, 0, 200, 50))


def test_the_jaw_region_holds_every_pixel_the_jaws_change(renderer):
    rng = np.random.default_rng(0)
    for placed in (behind_the_shaft(), side_view()):
        x0, y0, x1, y1 = jaw_region(placed, CAM)
        base = renderer.render(Scene(CAM, [placed])).labels
        changed = np.zeros_like(base, bool)
        for _ in range(12):
            q = placed.joints.copy()
            q[2], q[3] = rng.uniform(-1.3, 1.3), rng.uniform(0, 1.39)
            changed |= renderer.render(Scene(CAM, [PlacedInstrument(placed.instrument, q, placed.cam_T_instrument)])
                                       ).labels != base
        rows, cols = np.nonzero(changed)
        assert len(rows) > 20
        assert rows.min() >= y0 and rows.max() < y1 and cols.min() >= x0 and cols.max() < x1


def test_a_jaw_behind_the_shaft_leaves_its_tip_open(renderer):
    placed = behind_the_shaft()
    post = jaw_posterior(placed, CAM, renderer=renderer)
    assert not post.determined and post.spread_px > 20
    assert post.weights.sum() == pytest.approx(1.0) and np.all(post.weights > 0)
    truth = renderer.render(Scene(CAM, [placed]))
    # every setting it keeps renders the very same mask, the farthest one included
    far = int(np.argmax(np.linalg.norm(post.tips - truth.tips[0], axis=-1).max(-1)))
    for k in {0, far, len(post.tips) // 2, len(post.tips) - 1}:
        other = PlacedInstrument(placed.instrument, post.joints[k], placed.cam_T_instrument)
        np.testing.assert_array_equal(renderer.render(Scene(CAM, [other])).labels, truth.labels)
    np.testing.assert_allclose(post.tips[post.true_index], truth.tips[0], atol=1e-9)  # the truth is one of them
    assert post.spread_px == pytest.approx(np.linalg.norm(post.tips - truth.tips[0], axis=-1).max())
    np.testing.assert_allclose(post.farthest, post.tips[far])
    hit = best_hit_probability(post)
    assert np.all(np.diff(hit) >= 0) and hit.max() <= 1.0
    at10 = hit[np.argmin(np.abs(DEFAULT_RADII_PX - 10.0))]
    assert 0.2 < at10 < 0.95
    assert mean_error_floor(hit) > 1.0


def test_a_plain_side_view_pins_both_jaws_and_an_instrument_without_jaws_is_refused(renderer):
    from tooltipnet.errors import TooltipnetError

    post = jaw_posterior(side_view(), CAM, renderer=renderer)
    assert post.determined and len(post.tips) == 1
    hit = best_hit_probability(post)
    assert np.all(hit == 1.0) and mean_error_floor(hit) == 0.0
    import copy

    rigid = copy.deepcopy(builtin_lnd())  # the built-in instrument is shared: change a copy
    rigid.chain.coupling = {"roll": {"roll": 1.0}, "pitch": {"pitch": 1.0}, "jaw1": {}, "jaw2": {}}
    with pytest.raises(TooltipnetError, match="no jaws to sweep"):
        jaw_posterior(PlacedInstrument(rigid, side_view().joints, side_view().cam_T_instrument), CAM, renderer=renderer)


def test_a_tolerance_keeps_the_settings_within_that_share_of_the_gripper_and_opens_a_pinned_view(renderer):
    from tooltipnet.errors import TooltipnetError
    from tooltipnet.labels import Part

    placed = side_view()
    truth = renderer.render(Scene(CAM, [placed])).labels
    gripper = int(np.count_nonzero(truth == Part.GRIPPER))
    share = 36.4 / gripper  # one lattice step of this view changes a dozen or more pixels
    post = jaw_posterior(placed, CAM, renderer=renderer, tolerance=share)
    assert post.tolerance_px == 36
    # the exact sweep pins both jaws of this view; the slack lets each jaw turn a little
    assert not post.determined and len(post.tips) > 4 and post.spread_px > 0.5
    np.testing.assert_allclose(post.tips[post.true_index], jaw_posterior(placed, CAM, renderer=renderer).tips[0],
                               atol=1e-9)
    differing = []
    for k in range(len(post.tips)):
        other = PlacedInstrument(placed.instrument, post.joints[k], placed.cam_T_instrument)
        differing.append(int(np.count_nonzero(renderer.render(Scene(CAM, [other])).labels != truth)))
    assert 0 < max(differing) <= post.tolerance_px
    wider = jaw_posterior(placed, CAM, renderer=renderer, tolerance=3 * share)
    assert wider.spread_px > post.spread_px and len(wider.tips) > len(post.tips)
    for bad in (-0.01, 1.0):
        with pytest.raises(TooltipnetError, match="tolerance"):
            jaw_posterior(placed, CAM, renderer=renderer, tolerance=bad)


def test_the_best_answer_on_two_clusters_and_no_answer_beats_it():
    rng = np.random.default_rng(3)
    base = np.array([[100.0, 100.0], [120.0, 90.0]])
    near = base + rng.normal(0, 0.5, (70, 2, 2))
    far = base + np.array([50.0, 0.0]) + rng.normal(0, 0.5, (30, 2, 2))
    tips = np.concatenate([near, far])
    post = JawPosterior(np.zeros((100, 4)), tips, np.full(100, 0.01), 0.01, 0, False)
    radii = np.arange(0.5, 60.01, 0.5)
    hit = best_hit_probability(post, radii)
    assert hit[radii == 10.0][0] == pytest.approx(0.7)
    assert hit[radii == 30.0][0] == pytest.approx(1.0)  # halfway between the clusters holds both
    # the floor: 0.3 of the mass stays a miss out to about half the 50 px gap
    assert mean_error_floor(hit, radii) == pytest.approx(0.3 * 25, abs=1.0)
    guaranteed = best_hit_probability(post, radii, guaranteed=True)
    assert np.all(guaranteed >= hit - 1e-12)
    assert guaranteed[radii == 10.0][0] == pytest.approx(0.7) and guaranteed[radii == 25.5][0] == pytest.approx(1.0)
    answers = np.concatenate([tips[rng.integers(0, 100, 300)] + rng.normal(0, 8, (300, 2, 2)),
                              base + rng.uniform(0, 50, (100, 1, 1)) * np.array([1.0, 0.0])])
    for answer in answers:
        for r in (10.0, 20.0, 26.0):
            share = np.mean(frame_rmse(np.broadcast_to(answer, tips.shape), tips) < r)
            assert share <= hit[radii == r][0] + 1e-9 <= guaranteed[radii == r][0] + 2e-9


def test_a_split_of_tips_inside_keeps_only_settings_with_both_tips_on_the_image(renderer):
    from tooltipnet.coords import inside_image

    low = PinholeCamera(300.0, 300.0, 79.5, 115.0, 160, 128)  # the open jaw can swing past the bottom border
    every = jaw_posterior(behind_the_shaft(), low, renderer=renderer)
    inside = jaw_posterior(behind_the_shaft(), low, renderer=renderer, tips_inside=True)
    assert inside_image(inside.tips, low.size).all()
    assert 0 < len(inside.tips) < len(every.tips)
    assert not inside_image(every.tips, low.size).all()
    assert inside.weights.sum() == pytest.approx(1.0)
    # the same settings, fewer of them: every kept pair is one of the unrestricted posterior's
    gap = np.linalg.norm(inside.tips[:, None] - every.tips[None], axis=-1).max(-1).min(-1)
    assert gap.max() < 1e-9


def test_another_instrument_in_front_of_the_jaws_leaves_them_open_and_a_selection_closes_them(renderer):
    import trimesh

    from tooltipnet.labels import Part
    from tooltipnet.sim.instrument import Instrument, TipPoint, Visual

    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.004)
    sphere = Instrument("sphere", kin.lnd_chain(), [Visual("shaft", ball, Part.SHAFT)],
                        (TipPoint("shaft", np.zeros(3)), TipPoint("shaft", np.zeros(3))))
    plain = side_view()
    # halfway to the camera, a 4 mm ball covers the jaws of the plain side view
    blocker = PlacedInstrument(sphere, np.zeros(4), kin.transform(translation=plain.tips_in_camera().mean(0) / 2), 2)
    hidden = jaw_posterior(plain, CAM, renderer=renderer, others=[blocker], px_step=1.5)
    assert not hidden.determined and hidden.spread_px > 20
    truth = renderer.render(Scene(CAM, [plain, blocker])).labels
    far = int(np.argmax(np.linalg.norm(hidden.tips - hidden.tips[0], axis=-1).max(-1)))
    moved = PlacedInstrument(plain.instrument, hidden.joints[far], plain.cam_T_instrument)
    np.testing.assert_array_equal(renderer.render(Scene(CAM, [moved, blocker])).labels, truth)
    # a frame selection that admits only closed-ish jaws keeps only those
    narrow = jaw_posterior(plain, CAM, renderer=renderer, others=[blocker], px_step=1.5,
                           allowed=lambda p: p.joints[3] < 0.5)
    assert 0 < len(narrow.tips) < len(hidden.tips)
    assert np.sum(narrow.joints[:, 3] >= 0.5) == 1  # the true setting (opening 1.0), whose frame it is
