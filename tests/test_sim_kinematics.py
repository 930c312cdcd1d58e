import numpy as np
import pytest

from tooltipnet.errors import InputError
from tooltipnet.sim.kinematics import (LND_LIMITS, LND_TIP_LENGTH, JointLimits, apply, lnd_chain,
                                       lnd_tips_closed_form, parse_coupling)


def random_joints(rng, n):
    return rng.uniform(LND_LIMITS.lower, LND_LIMITS.upper, size=(n, 4))


def test_chain_matches_closed_form_over_random_joints():
    chain = lnd_chain()
    rng = np.random.default_rng(1)
    tip = np.array([0.0, 0.0, LND_TIP_LENGTH])
    for q in random_joints(rng, 500):
        poses = chain.forward(q)
        fk = np.stack([apply(poses["jaw1"], tip), apply(poses["jaw2"], tip)])
        np.testing.assert_allclose(fk, lnd_tips_closed_form(q), atol=1e-6, rtol=0)


def test_closed_form_at_zero_is_19mm_distal_and_jaws_split_by_opening():
    tips = lnd_tips_closed_form([0, 0, 0, 0])
    np.testing.assert_allclose(tips, [[0, 0, 0.0193]] * 2, atol=1e-12)
    tips = lnd_tips_closed_form([0, 0, 0, 1.0])
    # opening turns the jaws apart symmetrically about the pin, in the y direction (the pitch axis)
    assert tips[0, 1] == pytest.approx(-tips[1, 1]) and abs(tips[0, 1]) > 0.004
    assert np.linalg.norm(tips[0] - [0, 0, 0.0091]) == pytest.approx(LND_TIP_LENGTH)


def test_roll_turns_tips_about_the_shaft():
    q = np.array([0.0, 0.5, 0.3, 0.4])
    a, b = lnd_tips_closed_form(q), lnd_tips_closed_form(q + [np.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-12)
    np.testing.assert_allclose(b[:, 0], -a[:, 1], atol=1e-12)


def test_reversed_limits_are_refused():
    with pytest.raises(InputError, match="reversed"):
        JointLimits(lower=(0, 0, 0, 1.0), upper=(1, 1, 1, 0.5))


def test_coupling_requires_all_four_joints():
    with pytest.raises(InputError, match="opening"):
        parse_coupling({"roll": "a", "pitch": "b", "yaw": "c"}, "t.yaml")
