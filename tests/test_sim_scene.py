"""The pose sampler covers what the issue asks for, at the rates its config says."""

import numpy as np
import pytest

from tooltipnet.errors import InputError
from tooltipnet.labels import Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import CameraRange
from tooltipnet.sim.instrument import builtin_lnd
from tooltipnet.sim.render import Renderer
from tooltipnet.sim.scene import SceneConfig, render_sample, sample_joints, sample_scene

SMALL = CameraRange(width=160, height=128, focal=(100.0, 300.0))


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


def test_joints_within_limits_and_jaws_closed_often():
    cfg = SceneConfig()
    rng = np.random.default_rng(0)
    q = np.array([sample_joints(rng, kin.LND_LIMITS, cfg) for _ in range(4000)])
    assert all(kin.LND_LIMITS.contains(v) for v in q)
    closed = np.mean(q[:, 3] == 0.0)
    nearly = np.mean((q[:, 3] > 0.0) & (q[:, 3] <= cfg.nearly_closed_max))
    assert closed == pytest.approx(cfg.closed_rate, abs=0.03)
    assert nearly >= cfg.nearly_closed_rate - 0.03  # plus the open draws that happen to be small
    # every joint explores its whole range
    for j in range(3):
        lo, hi = kin.LND_LIMITS.lower[j], kin.LND_LIMITS.upper[j]
        assert q[:, j].min() < lo + 0.05 * (hi - lo) and q[:, j].max() > hi - 0.05 * (hi - lo)


def scenes(n, cfg, seed=1):
    return [sample_scene(np.random.default_rng([seed, i]), cfg) for i in range(n)]


def test_distance_views_and_border_rate():
    cfg = SceneConfig(camera=SMALL)
    got = scenes(400, cfg)
    dist, along, near_border = [], [], []
    for s in got:
        p = s.instruments[0]
        tips = p.tips_in_camera()
        mid = tips.mean(axis=0)
        dist.append(np.linalg.norm(mid))
        shaft = p.cam_T_instrument[:3, 2]
        along.append(np.degrees(np.arccos(np.clip(shaft @ mid / np.linalg.norm(mid), -1, 1))))
        px = s.camera.project(mid[None])[0]
        w, h = s.camera.size
        near_border.append(min(px[0] + 0.5, w - 0.5 - px[0], px[1] + 0.5, h - 0.5 - px[1]) < 0.07 * min(w, h))
    dist, along = np.array(dist), np.array(along)
    assert dist.min() >= 0.030 - 1e-9 and dist.max() <= 0.150 + 1e-9
    assert np.mean(dist < 0.05) > 0.15 and np.mean(dist > 0.1) > 0.15
    assert np.mean(along < 30) >= 0.08  # views nearly along the shaft
    assert np.mean(along > 60) >= 0.3  # and side views
    assert np.mean(near_border) == pytest.approx(cfg.border_rate, abs=0.06)
    many = scenes(100, SceneConfig(camera=SMALL, border_rate=0.9), seed=2)
    near = [min(abs(v) for v in (*(s.camera.project(s.instruments[0].tips_in_camera().mean(0)[None])[0] + 0.5),
                                 *(np.array(s.camera.size) - 0.5 - s.camera.project(
                                     s.instruments[0].tips_in_camera().mean(0)[None])[0])))
            for s in many]
    assert np.mean(np.array(near) < 0.07 * 128) > 0.75


def test_shaft_enters_from_the_border(renderer):
    cfg = SceneConfig(camera=SMALL)
    touching, with_shaft = 0, 0
    for i in range(60):
        s = render_sample(np.random.default_rng([3, i]), cfg, renderer=renderer)
        shaft = s.labels == Part.SHAFT
        if shaft.sum() < 20:
            continue
        with_shaft += 1
        touching += bool(shaft[0].any() or shaft[-1].any() or shaft[:, 0].any() or shaft[:, -1].any())
    assert with_shaft > 40 and touching / with_shaft >= 0.95


def test_samples_show_the_gripper_and_are_reproducible(renderer):
    cfg = SceneConfig(camera=SMALL, min_gripper_pixels=10)
    a = render_sample(np.random.default_rng([4, 1]), cfg, renderer=renderer)
    b = render_sample(np.random.default_rng([4, 1]), cfg, renderer=renderer)
    assert (a.labels == Part.GRIPPER).sum() >= 10
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.tips, b.tips)
    assert a.tips.shape == (2, 2) and a.tips_3d.shape == (2, 3) and a.tips_inside.shape == (2,)
    np.testing.assert_allclose(a.scene.camera.project(a.tips_3d), a.tips)
    assert set(a.meta) >= {"camera", "joints", "cam_T_instrument", "tips_3d", "tips_inside", "tips_occluded"}
    assert np.isin(np.unique(a.labels), [0, 1, 2, 3]).all()


def test_gripper_pixels_agree_with_jaw_ids(renderer):
    s = render_sample(np.random.default_rng([5, 0]), SceneConfig(camera=SMALL), renderer=renderer)
    assert np.array_equal(s.labels == Part.GRIPPER, s.jaws > 0)
    assert builtin_lnd().name == s.meta["instrument"]


@pytest.mark.parametrize("kwargs", [dict(closed_rate=1.2), dict(closed_rate=0.7, nearly_closed_rate=0.6),
                                    dict(tip_distance=(0.2, 0.1)), dict(max_tries=0)])
def test_bad_config_is_refused(kwargs):
    with pytest.raises(InputError):
        SceneConfig(**kwargs)


def test_config_round_trips_through_a_dict():
    cfg = SceneConfig(camera=SMALL, border_rate=0.3)
    assert SceneConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("values, words", [({"clossed_rate": 0.1}, "unknown field"), ({"closed_rate": "x"}, "closed_rate"),
                                           ({"camera": {"focal": [900, 400]}}, "focal"),
                                           ({"tip_distance": 0.1}, "tip_distance"), ({"max_tries": 2.5}, "max_tries")])
def test_config_from_a_mapping_names_the_bad_field(values, words):
    with pytest.raises(InputError) as err:
        SceneConfig.from_dict(values, "sim.yaml")
    assert str(err.value).startswith("sim.yaml: ") and words in str(err.value)


def test_config_from_a_file(tmp_path):
    (tmp_path / "c.yaml").write_text("border_rate: 0.5\ncamera: {focal: [500, 800]}\n")
    cfg = SceneConfig.from_file(tmp_path / "c.yaml")
    assert cfg.border_rate == 0.5 and cfg.camera.focal == (500.0, 800.0) and cfg.closed_rate == SceneConfig().closed_rate
    (tmp_path / "bad.yaml").write_text("border_rate: [0.5\n")
    with pytest.raises(InputError, match="malformed YAML"):
        SceneConfig.from_file(tmp_path / "bad.yaml")
