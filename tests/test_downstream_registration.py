"""Point-based registration: known transforms recovered under noise, FRE/TRE sane, outliers flagged, bad input."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream.registration import (
    RigidTransform,
    fit_transform,
    read_pairs,
    register_points,
)
from tooltipnet.errors import InputError


def _random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _pairs(n=12, scale=1.0, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    truth = RigidTransform(_random_rotation(rng), rng.uniform(-50, 50, 3), scale)
    source = rng.uniform(-40, 40, size=(n, 3))  # mm, a prostate-sized volume
    target = truth.apply(source) + rng.normal(0, noise, size=(n, 3))
    return truth, source, target


@pytest.mark.parametrize("with_scale,scale", [(False, 1.0), (True, 1.7)])
def test_recovers_known_transform_exactly(with_scale, scale):
    truth, src, tgt = _pairs(scale=scale)
    t = fit_transform(src, tgt, with_scale=with_scale)
    np.testing.assert_allclose(t.rotation, truth.rotation, atol=1e-10)
    np.testing.assert_allclose(t.translation, truth.translation, atol=1e-8)
    assert t.scale == pytest.approx(scale)
    assert np.linalg.det(t.rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("with_scale,scale", [(False, 1.0), (True, 0.8)])
def test_noisy_pairs_fre_and_tre_match_noise(with_scale, scale):
    sigma = 0.5
    truth, src, tgt = _pairs(n=40, scale=scale, noise=sigma, seed=3)
    res = register_points(src, tgt, with_scale=with_scale, outlier_method="none")
    # Points mapped by the fitted transform land close to where the true one puts them.
    err = np.linalg.norm(res.transform.apply(src) - truth.apply(src), axis=1)
    assert err.max() < 0.6
    assert res.transform.scale == pytest.approx(scale, rel=0.02)
    # 3D isotropic noise sigma: expected |residual| RMS about sigma * sqrt(3 (1 - dof/3N)); TRE above FRE.
    assert 0.7 * sigma * np.sqrt(3) < res.fre < 1.1 * sigma * np.sqrt(3)
    assert res.tre_loo > res.fre
    assert res.tre_loo < 1.3 * sigma * np.sqrt(3)


def test_reflection_is_not_returned():
    # Mirrored targets: the best orthogonal fit is a reflection; the answer must stay a rotation.
    _, src, tgt = _pairs(n=10)
    t = fit_transform(src, tgt * np.array([1, 1, -1]))
    assert np.linalg.det(t.rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("method", ["mad", "ransac"])
def test_gross_outlier_is_flagged_and_excluded(method):
    truth, src, tgt = _pairs(n=15, noise=0.3, seed=5)
    tgt[4] += np.array([12.0, -8.0, 5.0])  # a touch matched to the wrong ultrasound point
    res = register_points(src, tgt, outlier_method=method, ransac_threshold=2.0)
    assert res.outliers.tolist() == [i == 4 for i in range(15)]
    assert not res.used[4]
    np.testing.assert_allclose(res.transform.rotation, truth.rotation, atol=0.02)
    assert res.fre < 0.8
    # Fitting on every pair instead spreads the outlier over all residuals.
    kept = register_points(src, tgt, outlier_method="none")
    assert kept.fre > 2 * res.fre


def test_clean_pairs_have_no_outliers_even_noise_free():
    _, src, tgt = _pairs(n=10)
    assert not register_points(src, tgt).outliers.any()
    # With Gaussian noise and no outlier, k = 4 robust sigmas flags well under 1 % of good touches.
    flagged = [register_points(*_pairs(n=30, noise=0.2, seed=s)[1:]).outliers.mean() for s in range(40)]
    assert np.mean(flagged) < 0.01


def test_bad_input_names_the_problem():
    _, src, tgt = _pairs(n=6)
    with pytest.raises(InputError, match="unequal numbers of points: 6 source points but 5 target"):
        register_points(src, tgt[:5])
    with pytest.raises(InputError, match="at least 3 point pairs, got 2"):
        register_points(src[:2], tgt[:2])
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="source points are collinear"):
        register_points(line, tgt[:5])
    with pytest.raises(InputError, match="target points are collinear"):
        register_points(src[:5], line)
    bad = src.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="source point 2 is not finite"):
        register_points(bad, tgt)
    with pytest.raises(InputError, match="needs --ransac-threshold"):
        register_points(src, tgt, outlier_method="ransac")


def _write_csv(path, src, tgt, ids=None):
    lines = ["id,source_x,source_y,source_z,target_x,target_y,target_z"]
    for i, (s, t) in enumerate(zip(src, tgt)):
        lines.append(",".join([ids[i] if ids else f"p{i}", *(str(float(v)) for v in s), *(str(float(v)) for v in t)]))
    path.write_text("\n".join(lines) + "\n")


def test_read_pairs_csv_and_json(tmp_path):
    _, src, tgt = _pairs(n=5)
    _write_csv(tmp_path / "p.csv", src, tgt)
    s, t, ids = read_pairs(tmp_path / "p.csv")
    np.testing.assert_allclose(s, src)
    np.testing.assert_allclose(t, tgt)
    assert ids == [f"p{i}" for i in range(5)]
    (tmp_path / "p.json").write_text(json.dumps({"source": src.tolist(), "target": tgt[:4].tolist()}))
    s, t, _ = read_pairs(tmp_path / "p.json")
    assert s.shape == (5, 3) and t.shape == (4, 3)
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputError, match="missing column"):
        read_pairs(tmp_path / "bad.csv")


def test_cli_register_end_to_end(tmp_path):
    truth, src, tgt = _pairs(n=8, noise=0.1, seed=2)
    tgt[6] += 10.0
    _write_csv(tmp_path / "pairs.csv", src, tgt)
    out = tmp_path / "reg.json"
    r = CliRunner().invoke(app, ["register", str(tmp_path / "pairs.csv"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "FRE" in r.output and "OUTLIER" in r.output
    data = json.loads(out.read_text())
    np.testing.assert_allclose(np.array(data["target_T_source"])[:3, :3], truth.rotation, atol=0.02)
    assert [p["outlier"] for p in data["pairs"]] == [i == 6 for i in range(8)]
    np.testing.assert_allclose(np.array(data["source_T_target"]) @ np.array(data["target_T_source"]), np.eye(4),
                               atol=1e-9)


def test_cli_register_bad_input_is_one_line_error(tmp_path):
    _, src, tgt = _pairs(n=4)
    lines = ["source_x,source_y,source_z,target_x,target_y,target_z"]
    lines += [",".join(map(str, [*s, *t])) for s, t in zip(src, tgt)]
    lines.append(",".join(map(str, src[0])) + ",,,")  # a fifth touch with no target point
    (tmp_path / "pairs.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "reg.json"
    r = CliRunner().invoke(app, ["register", str(tmp_path / "pairs.csv"), "--out", str(out)])
    assert r.exit_code == 2
    assert "error: unequal numbers of points: 5 source points but 4 target points" in r.output
    assert "Traceback" not in r.output and not out.exists()
