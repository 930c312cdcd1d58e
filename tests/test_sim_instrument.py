"""The built-in LND, its URDF + YAML form, and user instruments from URDF files (and their bad input)."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from tooltipnet.errors import InputError
from tooltipnet.labels import Jaw, Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import (builtin_lnd, builtin_lnd_path, load_instrument, procedural_lnd,
                                       write_lnd_assets)
from tooltipnet.sim.render import PlacedInstrument, Renderer, Scene

CAM = PinholeCamera(400.0, 400.0, 79.5, 63.5, 160, 128)
POSE = kin.transform(kin.rotation_about(np.array([0.3, 1.0, 0.1]), 1.4), (0.0, 0.0, 0.05)) @ \
    kin.transform(translation=(0, 0, -0.012))
Q = [0.4, 0.5, -0.3, 0.5]


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


def render_labels(renderer, instrument, q=Q):
    return renderer.render(Scene(CAM, [PlacedInstrument(instrument, q, POSE)]))


def test_procedural_parts_and_jaws_are_tagged():
    lnd = procedural_lnd()
    tags = {(v.link, v.part, v.jaw) for v in lnd.visuals}
    assert tags == {("shaft", Part.SHAFT, Jaw.NONE), ("wrist", Part.WRIST, Jaw.NONE),
                    ("jaw1", Part.GRIPPER, Jaw.JAW1), ("jaw2", Part.GRIPPER, Jaw.JAW2)}
    # the tip is the point of each jaw farthest from the yaw pin, on the blade's centre line
    for tip, jaw in zip(lnd.tips, ("jaw1", "jaw2")):
        mesh = next(v.mesh for v in lnd.visuals if v.link == jaw)
        assert tip.point[2] == pytest.approx(np.asarray(mesh.vertices)[:, 2].max())
        assert tip.point[:2] == pytest.approx([0.0, 0.0])
    # sizes of the reference: shaft diameter 8.36 mm, a visible shaft of 150-200+ mm
    assert lnd.shaft_radius >= 8.36e-3 / 2 - 1e-9
    assert lnd.shaft_proximal_distance > 0.15


def test_builtin_urdf_is_the_procedural_model(renderer):
    a, b = procedural_lnd(), builtin_lnd()
    for q in np.random.default_rng(3).uniform(kin.LND_LIMITS.lower, kin.LND_LIMITS.upper, (20, 4)):
        np.testing.assert_allclose(b.tip_positions(q), a.tip_positions(q), atol=1e-12)
        np.testing.assert_allclose(b.tip_positions(q), kin.lnd_tips_closed_form(q), atol=1e-6)
    ra, rb = render_labels(renderer, a), render_labels(renderer, b)
    assert (ra.labels > 0).sum() > 1000
    assert (ra.labels == rb.labels).mean() >= 0.9995 and (ra.jaws == rb.jaws).mean() >= 0.9995


def test_packaged_assets_are_up_to_date(tmp_path):
    write_lnd_assets(tmp_path)
    packaged = builtin_lnd_path().parent
    for p in sorted(tmp_path.iterdir()):
        assert (packaged / p.name).read_bytes() == p.read_bytes(), f"{p.name}: rerun write_lnd_assets"


URDF_MIMIC = """<?xml version="1.0"?>
<robot name="cad_lnd">
  <link name="root"/>
  <link name="tube"><visual><geometry><mesh filename="package://cad_lnd/meshes/shaft.stl"/></geometry></visual></link>
  <link name="pitch_link"><visual><geometry><mesh filename="meshes/wrist.dae"/></geometry></visual></link>
  <link name="yaw_link"/>
  <link name="left"><visual><geometry><mesh filename="meshes/jaw1.obj" scale="0.001 0.001 0.001"/></geometry></visual></link>
  <link name="right"><visual><geometry><mesh filename="meshes/jaw2.obj" scale="0.001 0.001 0.001"/></geometry></visual></link>
  <joint name="j_roll" type="continuous"><parent link="root"/><child link="tube"/><axis xyz="0 0 1"/></joint>
  <joint name="j_pitch" type="revolute"><parent link="tube"/><child link="pitch_link"/><axis xyz="0 1 0"/>
    <limit lower="-1.4" upper="1.4" effort="1" velocity="1"/></joint>
  <joint name="j_yaw" type="revolute"><parent link="pitch_link"/><child link="yaw_link"/>
    <origin xyz="0 0 0.0091"/><axis xyz="1 0 0"/><limit lower="-1.4" upper="1.4" effort="1" velocity="1"/></joint>
  <joint name="j_left" type="revolute"><parent link="yaw_link"/><child link="left"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j_right" type="revolute"><parent link="yaw_link"/><child link="right"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/><mimic joint="j_left" multiplier="-1"/></joint>
</robot>
"""

YAML_MIMIC = """
name: cad_lnd
urdf: cad.urdf
joints: {roll: j_roll, pitch: j_pitch, yaw: j_yaw, opening: {j_left: 0.5}}
parts: {tube: shaft, pitch_link: wrist, left: gripper, right: gripper}
jaws: {left: 1, right: 2}
tips:
  - {link: left, point: [0, 0, 0.0102]}
  - {link: right, point: [0, 0, 0.0102]}
"""


def write_cad_instrument(folder: Path) -> Path:
    """The LND as a user would bring it: STL, DAE and millimetre OBJ meshes, a yaw joint, a mimic jaw."""
    lnd = procedural_lnd()
    mesh = {v.link: v.mesh for v in lnd.visuals}
    (folder / "meshes").mkdir(parents=True)
    mesh["shaft"].export(folder / "meshes" / "shaft.stl")
    mesh["wrist"].export(folder / "meshes" / "wrist.dae")
    for jaw in ("jaw1", "jaw2"):
        mesh[jaw].copy().apply_scale(1000.0).export(folder / "meshes" / f"{jaw}.obj")
    (folder / "cad.urdf").write_text(URDF_MIMIC)
    (folder / "cad.yaml").write_text(YAML_MIMIC)
    return folder / "cad.yaml"


def test_user_urdf_with_stl_dae_obj_and_mimic_renders_like_the_builtin(tmp_path, renderer):
    cad = load_instrument(write_cad_instrument(tmp_path))
    lnd = builtin_lnd()
    for q in np.random.default_rng(5).uniform(kin.LND_LIMITS.lower, kin.LND_LIMITS.upper, (20, 4)):
        np.testing.assert_allclose(cad.tip_positions(q), lnd.tip_positions(q), atol=1e-9)
    ra, rb = render_labels(renderer, lnd), render_labels(renderer, cad)
    assert (ra.labels == rb.labels).mean() >= 0.9995 and (ra.jaws == rb.jaws).mean() >= 0.9995


def broken(tmp_path, edit_urdf=None, edit_yaml=None, setup=None):
    yaml_path = write_cad_instrument(tmp_path)
    urdf = tmp_path / "cad.urdf"
    if edit_urdf:
        urdf.write_text(edit_urdf(urdf.read_text()))
    if edit_yaml:
        yaml_path.write_text(edit_yaml(yaml_path.read_text()))
    if setup:
        setup(tmp_path)
    with pytest.raises(InputError) as err:
        load_instrument(yaml_path)
    return str(err.value)


def test_malformed_urdf_is_named(tmp_path):
    msg = broken(tmp_path, edit_urdf=lambda s: s.replace("</robot>", ""))
    assert "cad.urdf" in msg and "malformed URDF" in msg


def test_malformed_yaml_is_named(tmp_path):
    msg = broken(tmp_path, edit_yaml=lambda s: s + "\n  : [unbalanced\n")
    assert "cad.yaml" in msg and "malformed YAML" in msg


def test_reversed_limits_in_urdf_and_yaml(tmp_path):
    msg = broken(tmp_path, edit_urdf=lambda s: s.replace('lower="-1.4" upper="1.4"', 'lower="1.4" upper="-1.4"', 1))
    assert "j_pitch" in msg and "reversed" in msg
    shutil.rmtree(tmp_path)
    tmp_path.mkdir()
    msg = broken(tmp_path, edit_yaml=lambda s: s + "limits: {opening: [1.0, 0.2]}\n")
    assert "opening" in msg and "reversed" in msg


def test_mesh_that_does_not_load(tmp_path):
    msg = broken(tmp_path, setup=lambda d: (d / "meshes" / "wrist.dae").write_text("<collada>not really"))
    assert "wrist.dae" in msg and "does not load" in msg
    shutil.rmtree(tmp_path)
    tmp_path.mkdir()
    msg = broken(tmp_path, setup=lambda d: (d / "meshes" / "jaw1.obj").unlink())
    assert "jaw1.obj" in msg and "not found" in msg


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace("opening: {j_left: 0.5}", "opening: {j_nope: 0.5}"), "j_nope"),
    (lambda s: s.replace("pitch: j_pitch, ", ""), "pitch"),
    (lambda s: s.replace("left: gripper", "left: blade"), "blade"),
    (lambda s: s.replace("- {link: right, point: [0, 0, 0.0102]}", ""), "two tips"),
    (lambda s: s.replace("[0, 0, 0.0102]}\n  - {link: right", "[0, 0]}\n  - {link: right"), "3 finite numbers"),
])
def test_yaml_mistakes_are_named(tmp_path, edit, words):
    assert words in broken(tmp_path, edit_yaml=edit)


def test_rotated_joint_origins_and_visual_origins_are_honoured(tmp_path, renderer):
    """Jaw frames turned 90 deg about z (axis given in the turned frame), meshes turned back by their visual origin."""
    yaml_path = write_cad_instrument(tmp_path)
    urdf = (tmp_path / "cad.urdf").read_text()
    quarter = 1.5707963267948966
    for jaw, name in (("jaw1", "j_left"), ("jaw2", "j_right")):
        urdf = urdf.replace(f'<mesh filename="meshes/{jaw}.obj" scale="0.001 0.001 0.001"/></geometry>',
                            f'<mesh filename="meshes/{jaw}.obj" scale="0.001 0.001 0.001"/></geometry>'
                            f'<origin xyz="0 0 0" rpy="0 0 {-quarter!r}"/>')
        urdf = urdf.replace(f'<child link="{"left" if jaw == "jaw1" else "right"}"/><axis xyz="1 0 0"/>',
                            f'<child link="{"left" if jaw == "jaw1" else "right"}"/>'
                            f'<origin xyz="0 0 0" rpy="0 0 {quarter!r}"/><axis xyz="0 -1 0"/>')
    assert urdf.count('rpy="0 0 1.57') == 2 and urdf.count('rpy="0 0 -1.57') == 2
    (tmp_path / "cad.urdf").write_text(urdf)
    cad = load_instrument(yaml_path)
    for q in np.random.default_rng(6).uniform(kin.LND_LIMITS.lower, kin.LND_LIMITS.upper, (20, 4)):
        np.testing.assert_allclose(cad.tip_positions(q), kin.lnd_tips_closed_form(q), atol=1e-6)
    ra, rb = render_labels(renderer, builtin_lnd()), render_labels(renderer, cad)
    assert (ra.labels == rb.labels).mean() >= 0.9995
