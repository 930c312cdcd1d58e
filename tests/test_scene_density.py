"""The pose sampler's densities (tooltipnet.sim.scene) against the sampler's own draws."""

from __future__ import annotations

import numpy as np
import pytest

from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.scene import (SceneConfig, anchor_density, sample_anchor, sample_joints, sample_shaft_direction,
                                  shaft_direction_density, yaw_opening_prior)

CAMERA = PinholeCamera(600.0, 612.0, 318.0, 250.0, 640, 512)


def _box_mass(density, lo, hi, rng, n=200_000):
    """Monte Carlo integral of ``density`` over the box [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = lo + (hi - lo) * rng.uniform(size=(n, len(lo)))
    return float(np.prod(hi - lo) * density(pts).mean())


@pytest.mark.parametrize("box", [
    ((-0.010, -0.010, 0.05), (0.010, 0.010, 0.08)),   # the image's middle
    ((-0.060, -0.020, 0.06), (-0.020, 0.020, 0.10)),  # across the left border band and the inner margin
    ((-0.010, 0.012, 0.03), (0.010, 0.020, 0.045)),  # across the bottom border, near the camera
])
def test_anchor_density_matches_the_sampler(box):
    rng = np.random.default_rng(0)
    config = SceneConfig()
    draws = np.stack([sample_anchor(rng, CAMERA, config) for _ in range(60_000)])
    lo, hi = np.array(box[0]), np.array(box[1])
    share = np.mean(np.all((draws >= lo) & (draws <= hi), axis=1))
    mass = _box_mass(lambda p: anchor_density(p, CAMERA, config), lo, hi, rng)
    assert share > 0.01
    assert mass == pytest.approx(share, rel=0.08)


def test_anchor_density_is_zero_off_the_drawn_distances_and_behind_the_camera():
    config = SceneConfig()
    pts = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.02], [0.0, 0.0, -0.05]])
    assert np.all(anchor_density(pts, CAMERA, config) == 0)


def test_shaft_direction_density_matches_the_sampler_and_integrates_to_one():
    rng = np.random.default_rng(1)
    config = SceneConfig()
    ray = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    draws = np.stack([sample_shaft_direction(rng, ray, config) for _ in range(40_000)])
    angle = np.arccos(np.clip(draws @ ray, -1, 1))
    # by the angle from the ray: the density is uniform about the ray, so integrate over bands of angle
    grid = np.linspace(0, np.pi, 20_001)[1:]
    d_psi = np.pi / 20_000
    other = np.cross(ray, [1.0, 0.0, 0.0])
    other /= np.linalg.norm(other)
    dirs = np.cos(grid)[:, None] * ray + np.sin(grid)[:, None] * other
    density = shaft_direction_density(dirs, np.broadcast_to(ray, dirs.shape), config)
    band_mass = density * 2 * np.pi * np.sin(grid) * d_psi
    assert band_mass.sum() == pytest.approx(1.0, abs=2e-3)
    for a, b in [(0.0, 0.14), (0.14, 0.30), (0.30, 0.53), (0.53, np.pi)]:
        share = np.mean((angle >= a) & (angle < b))
        assert band_mass[(grid >= a) & (grid < b)].sum() == pytest.approx(share, abs=0.01)


def test_yaw_opening_prior_matches_the_joint_draws():
    rng = np.random.default_rng(2)
    config, limits = SceneConfig(), kin.LND_LIMITS
    q = np.stack([sample_joints(rng, limits, config) for _ in range(100_000)])
    density, closed = yaw_opening_prior(np.zeros(1), np.zeros(1), limits, config)
    assert closed == pytest.approx(np.mean(q[:, 3] == 0.0), abs=0.01)
    for (y0, y1), (o0, o1) in [((-0.5, 0.5), (0.01, 0.15)), ((0.2, 1.3), (0.3, 1.2))]:
        share = np.mean((q[:, 2] >= y0) & (q[:, 2] < y1) & (q[:, 3] >= o0) & (q[:, 3] < o1))
        mass = _box_mass(lambda p: yaw_opening_prior(p[:, 0], p[:, 1], limits, config)[0], (y0, o0), (y1, o1), rng)
        assert mass == pytest.approx(share, rel=0.05)
