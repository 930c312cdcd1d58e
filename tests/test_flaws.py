"""The real-mask flaw model: each flaw does what its parameter says, by the amount it says, and seeds repeat."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from tooltipnet.errors import InputError
from tooltipnet.labels import Part
from tooltipnet.sim.flaws import (
    FLAW_NAMES,
    FlawConfig,
    apply_flaw,
    draw_flaws,
    find_jaws,
    flaw_contact_sheet,
    flaw_sequence,
    instrument_width_px,
    make_realistic,
)
from tooltipnet.sim.multi import drawn_instrument

SIZE = (320, 256)
SHAFT_W = 40.0


@pytest.fixture(scope="module")
def clean():
    return drawn_instrument(SIZE, pivot=(150, 130), shaft_angle=0.3, shaft_width=SHAFT_W, yaw=0.2, opening=0.7)


def _spread(a: np.ndarray, b: np.ndarray) -> float:
    """How far the set ``b`` reaches outside ``a`` and ``a`` outside ``b`` (a one-pixel-grid Hausdorff distance)."""
    grown = b & ~a
    shrunk = a & ~b
    d_grow = ndimage.distance_transform_edt(~a)[grown].max() if grown.any() else 0.0
    d_shrink = ndimage.distance_transform_edt(~b)[shrunk].max() if shrunk.any() else 0.0
    return float(max(d_grow, d_shrink))


def test_width_is_the_shaft_diameter(clean):
    assert instrument_width_px(clean.labels) == pytest.approx(SHAFT_W, abs=2.0)
    assert instrument_width_px(np.zeros((10, 10), np.uint8)) == 0.0


def test_same_seed_same_mask_and_other_seed_differs(clean):
    a = make_realistic(clean.labels, np.random.default_rng(7), strength=2.0)
    b = make_realistic(clean.labels, np.random.default_rng(7), strength=2.0)
    c = make_realistic(clean.labels, np.random.default_rng(8), strength=2.0)
    assert a.dtype == np.uint8 and a.shape == clean.labels.shape
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_a_video_shares_one_plan_and_flickers_only_when_asked(clean):
    frames = np.stack([clean.labels] * 4)
    flawed, plan = flaw_sequence(frames, np.random.default_rng(3), strength=3.0)
    again, same_plan = flaw_sequence(frames, np.random.default_rng(3), strength=3.0)
    assert flawed.shape == frames.shape and flawed.dtype == np.uint8 and np.array_equal(flawed, again)
    assert plan.names() == same_plan.names() and len(plan.names()) >= 3
    # the same clean frame four times: the same flaws, in the same places ...
    assert not np.array_equal(flawed[0], clean.labels)
    assert all(np.array_equal(f, flawed[0]) for f in flawed[1:])
    # ... unless they flicker: the same kinds of flaw, falling afresh in each frame
    flickering, flicker_plan = flaw_sequence(frames, np.random.default_rng(3), strength=3.0, flicker=True)
    assert flicker_plan.names() == plan.names()
    assert all(not np.array_equal(f, clean.labels) for f in flickering)
    assert not np.array_equal(flickering[0], flickering[1])
    clean_video, empty = flaw_sequence(frames, np.random.default_rng(3), strength=0.0)
    assert np.array_equal(clean_video, frames) and not empty.flaws


def test_strength_zero_is_clean_and_strength_scales_the_change(clean):
    assert np.array_equal(make_realistic(clean.labels, np.random.default_rng(0), strength=0.0), clean.labels)
    changed = {s: np.mean([np.mean(make_realistic(clean.labels, np.random.default_rng(i), s) != clean.labels)
                           for i in range(6)]) for s in (0.5, 2.0)}
    assert changed[2.0] > changed[0.5] > 0


@pytest.mark.parametrize("amount", [0.03, 0.1])
def test_edge_wander_moves_the_silhouette_by_at_most_its_amplitude(clean, amount):
    fg = clean.labels > 0
    out = apply_flaw(clean.labels, "edge_wander", amount, np.random.default_rng(1))
    spread = _spread(fg, out > 0)
    assert 0.4 * amount * SHAFT_W <= spread <= amount * SHAFT_W + 1.5
    # Edges stay smooth: no new components, the instrument stays one piece.
    assert ndimage.label(out > 0)[1] == 1


def test_holes_are_enclosed_background_of_the_drawn_radius(clean):
    amount = 0.1
    r = amount * SHAFT_W
    out = apply_flaw(clean.labels, "holes", amount, np.random.default_rng(2), FlawConfig(holes_count=(2, 2)))
    removed = (clean.labels > 0) & (out == 0)
    assert not ((clean.labels == 0) & (out > 0)).any()
    n_holes = ndimage.label(removed)[1]
    assert n_holes == 2
    # Every hole is enclosed: background components grow by the number of holes.
    assert ndimage.label(out == 0)[1] == ndimage.label(clean.labels == 0)[1] + 2
    # Each hole is an ellipse of axes r and 0.6-1 r whose edge wanders by up to r / 4.
    assert 2 * 0.6 * np.pi * (0.75 * r) ** 2 <= removed.sum() <= 2 * np.pi * (1.25 * r) ** 2


def test_specks_are_separate_blobs_near_the_instrument(clean):
    amount = 0.15
    r = amount * SHAFT_W
    config = FlawConfig(specks_count=(3, 3))
    out = apply_flaw(clean.labels, "specks", amount, np.random.default_rng(3), config)
    added = (clean.labels == 0) & (out > 0)
    assert not ((clean.labels > 0) & (out != clean.labels)).any()
    blobs, n = ndimage.label(added)
    assert n == 3
    assert ndimage.label(out > 0)[1] == 4  # the instrument and three specks that touch neither it nor each other
    gap = ndimage.distance_transform_edt(clean.labels == 0)
    for k in range(1, n + 1):
        area = (blobs == k).sum()
        assert 0.6 * np.pi * (0.75 * r) ** 2 <= area <= np.pi * (1.25 * r) ** 2
        assert gap[blobs == k].max() <= 2.6 * r + 2 + config.specks_reach * SHAFT_W


def _reaches(labels):
    jaws = find_jaws(labels)
    ys, xs = np.nonzero(labels == Part.GRIPPER)
    radius = np.hypot(xs - jaws.pivot[0], ys - jaws.pivot[1])
    return jaws, [radius[p[ys, xs]].max() for p in jaws.pixels]


def test_tip_clip_shortens_a_jaw_by_its_amount(clean):
    amount = 0.2
    jaws, before = _reaches(clean.labels)
    for seed in range(3):
        out = apply_flaw(clean.labels, "tip_clip", amount, np.random.default_rng(seed))
        changed = out != clean.labels
        assert changed.any()
        assert np.all(clean.labels[changed] == Part.GRIPPER) and np.all(out[changed] == Part.BACKGROUND)
        ys, xs = np.nonzero(out == Part.GRIPPER)
        radius = np.hypot(xs - jaws.pivot[0], ys - jaws.pivot[1])
        after = [radius[p[ys, xs]].max() for p in jaws.pixels]
        shortening = np.subtract(before, after)
        assert shortening.max() == pytest.approx(amount * SHAFT_W, abs=1.5)


def test_tip_bleed_grows_a_jaw_by_its_amount(clean):
    amount = 0.25
    jaws, before = _reaches(clean.labels)
    out = apply_flaw(clean.labels, "tip_bleed", amount, np.random.default_rng(4))
    changed = out != clean.labels
    assert np.all(clean.labels[changed] == Part.BACKGROUND) and np.all(out[changed] == Part.GRIPPER)
    ys, xs = np.nonzero(out == Part.GRIPPER)
    radius = np.hypot(xs - jaws.pivot[0], ys - jaws.pivot[1])
    assert radius.max() - max(before) == pytest.approx(amount * SHAFT_W, abs=2.5)


def test_part_swap_moves_a_part_border_by_up_to_its_depth(clean):
    amount = 0.25
    depth = amount * SHAFT_W
    pairs = {frozenset(p) for p in FlawConfig().part_swap_pairs}
    for seed in range(4):
        out = apply_flaw(clean.labels, "part_swap", amount, np.random.default_rng(seed))
        changed = out != clean.labels
        assert changed.any()
        pair = {int(v) for v in np.unique(clean.labels[changed])} | {int(v) for v in np.unique(out[changed])}
        assert frozenset(pair) in pairs
        winner = int(np.unique(out[changed])[0])
        distance = ndimage.distance_transform_edt(clean.labels != winner)[changed]
        assert distance.max() <= depth + 1.0
        assert distance.max() >= 0.5 * depth - 1.0
        assert np.array_equal(out > 0, clean.labels > 0)  # labels change, the silhouette does not


def test_blocky_makes_blocks_of_the_factor(clean):
    out = apply_flaw(clean.labels, "blocky", 4, np.random.default_rng(0))
    blocks = out.reshape(SIZE[1] // 4, 4, SIZE[0] // 4, 4)
    assert (blocks == blocks[:, :1, :, :1]).all()
    assert _spread(clean.labels > 0, out > 0) <= 4 * np.sqrt(2) + 0.5
    assert not np.array_equal(out, clean.labels)


@pytest.mark.parametrize("amount", [0.5, 1.0])
def test_missing_part_loses_its_share(clean, amount):
    config = FlawConfig(missing_part_choices=(int(Part.WRIST),), missing_part_weights=(1.0,))
    before = (clean.labels == Part.WRIST).sum()
    for seed in range(2):
        out = apply_flaw(clean.labels, "missing_part", amount, np.random.default_rng(seed), config)
        lost = 1.0 - (out == Part.WRIST).sum() / before
        assert lost == pytest.approx(amount, abs=0.05)


def test_flaws_without_the_part_they_need_leave_the_mask_alone():
    no_gripper = drawn_instrument(SIZE, shaft_width=SHAFT_W, draw_gripper=False).labels
    for name in ("tip_clip", "tip_bleed"):
        assert np.array_equal(apply_flaw(no_gripper, name, 0.3, np.random.default_rng(0)), no_gripper)
    empty = np.zeros((32, 32), np.uint8)
    for name in FLAW_NAMES:
        assert not apply_flaw(empty, name, 0.2, np.random.default_rng(0)).any()
    assert not make_realistic(empty, np.random.default_rng(0), 3.0).any()


def test_bad_input_is_a_clear_error(clean):
    with pytest.raises(InputError, match="2-D"):
        make_realistic(np.zeros((4, 4, 3), np.uint8), np.random.default_rng(0))
    with pytest.raises(InputError, match="Part"):
        make_realistic(np.full((4, 4), 9, np.uint8), np.random.default_rng(0))
    with pytest.raises(InputError, match="unknown flaw"):
        apply_flaw(clean.labels, "sparkles", 1.0, np.random.default_rng(0))


def test_draw_flaws_follows_the_chances():
    rng = np.random.default_rng(0)
    plans = [draw_flaws(rng, 1.0) for _ in range(400)]
    share = np.mean(["edge_wander" in p.names() for p in plans])
    assert share == pytest.approx(FlawConfig().edge_wander_chance, abs=0.05)
    for plan in plans:
        for flaw in plan.flaws:
            lo, hi = getattr(FlawConfig(), flaw.name)
            assert lo <= flaw.amount <= hi


def test_contact_sheet_shape(clean):
    sheet = flaw_contact_sheet([clean.labels] * 3, seed=0, columns=2, tile_width=160)
    assert sheet.ndim == 3 and sheet.shape[2] == 3 and sheet.dtype == np.uint8
    assert sheet.shape[1] == 2 * (2 * 160 + 2 + 6)
