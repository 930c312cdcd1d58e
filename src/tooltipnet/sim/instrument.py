"""Instruments to render: meshes tagged with their part and jaw, on a joint chain, with two tip points.

Two sources, one object:

- :func:`procedural_lnd` builds the Large Needle Driver from the numbers of the geometry reference with trimesh
  (shaft tube, distal clevis, wrist/pitch link, two jaws each a hinge disc plus a tapered blade);
- :func:`load_instrument` reads a URDF (yourdfpy) with OBJ/STL/DAE meshes plus a small YAML file that maps links to
  parts, names the four instrument joints and gives the two tip points.

The built-in LND ships as such a URDF + YAML in ``tooltipnet/assets/instruments/lnd/`` (written by
:func:`write_lnd_assets` from the procedural model), and :func:`builtin_lnd` loads it through
:func:`load_instrument`, so the built-in and a user's CAD go down the same code path.

YAML format (paths relative to the YAML file)::

    name: large_needle_driver
    urdf: lnd.urdf
    joints:                      # instrument joint -> URDF joint, or {URDF joint: coefficient}
      roll: roll
      pitch: pitch
      yaw: {jaw1: 1.0, jaw2: 1.0}
      opening: {jaw1: 0.5, jaw2: -0.5}
    limits: {roll: [-4.538, 4.538], pitch: [-1.396, 1.396], yaw: [-1.396, 1.396], opening: [0.0, 1.396]}
    parts: {shaft: shaft, wrist: wrist, jaw1: gripper, jaw2: gripper}   # link -> part; other links are not drawn
    jaws: {jaw1: 1, jaw2: 2}     # link -> jaw id
    tips:                        # jaw 1 tip, jaw 2 tip: a point (m) in a link's frame
      - {link: jaw1, point: [0, 0, 0.0102]}
      - {link: jaw2, point: [0, 0, 0.0102]}
    shaft_axis: [0, 0, 1]        # optional: the shaft's direction in the root frame, towards the tip

URDF joints that mimic a coupled joint follow it (``multiplier``; an ``offset`` is not supported).
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.yamlfile import read_yaml_file
from tooltipnet.labels import Jaw, Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.kinematics import JOINT_NAMES, Joint, JointChain, JointLimits

MM = 1e-3

#: The LND's measures used by the procedural model (m), from the geometry reference.
SHAFT_RADIUS = 8.36 / 2 * MM
SHAFT_VISIBLE_LENGTH = 200 * MM  # far longer than the tip distances the sampler uses; the real tube is ~430 mm


@dataclass
class Visual:
    """One mesh of a link: vertices in the link frame (metres), its part label and jaw id."""

    link: str
    mesh: "object"  # trimesh.Trimesh
    part: Part
    jaw: Jaw = Jaw.NONE


@dataclass
class TipPoint:
    link: str
    point: np.ndarray  # (3,) metres, in the link's frame


@dataclass
class Instrument:
    """An articulated instrument: a joint chain, tagged meshes and the two tip points (jaw 1, jaw 2)."""

    name: str
    chain: JointChain
    visuals: list[Visual]
    tips: tuple[TipPoint, TipPoint]
    shaft_axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    source: str = ""  # where it came from, for a dataset's identity

    @property
    def limits(self) -> JointLimits:
        return self.chain.limits

    def link_poses(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        """Pose (4, 4) of every link in the instrument frame."""
        return self.chain.forward(q)

    def tip_positions(self, q: Sequence[float]) -> np.ndarray:
        """Both tips in the instrument frame, (2, 3) metres: jaw 1, jaw 2."""
        poses = self.link_poses(q)
        return np.stack([kin.apply(poses[t.link], t.point) for t in self.tips])

    @functools.cached_property
    def shaft_proximal_distance(self) -> float:
        """How far the shaft meshes reach back along the shaft axis from the root origin (m, positive)."""
        axis = self.shaft_axis / np.linalg.norm(self.shaft_axis)
        reach = [float(-(np.asarray(v.mesh.vertices) @ axis).min()) for v in self.visuals if v.part == Part.SHAFT]
        return max(reach) if reach else 0.0

    @functools.cached_property
    def shaft_radius(self) -> float:
        """The largest distance of a shaft vertex from the shaft axis through the root origin (m)."""
        axis = self.shaft_axis / np.linalg.norm(self.shaft_axis)
        radii = []
        for v in self.visuals:
            if v.part == Part.SHAFT:
                p = np.asarray(v.mesh.vertices, np.float64)
                radii.append(float(np.linalg.norm(p - np.outer(p @ axis, axis), axis=1).max()))
        return max(radii) if radii else 0.0

    @functools.cached_property
    def fingerprint(self) -> str:
        """A hash of the geometry, chain and tips: two instruments that render alike share it."""
        h = hashlib.sha256(self.name.encode())
        for v in self.visuals:
            h.update(f"{v.link}:{int(v.part)}:{int(v.jaw)}".encode())
            h.update(np.ascontiguousarray(np.asarray(v.mesh.vertices, np.float32)).tobytes())
            h.update(np.ascontiguousarray(np.asarray(v.mesh.faces, np.int64)).tobytes())
        for j in self.chain.joints:
            h.update(f"{j.name}{j.parent}{j.child}{j.kind}{j.axis}".encode())
            h.update(np.round(j.origin, 9).tobytes())
        h.update(repr(sorted(self.chain.coupling.items())).encode())
        h.update(repr((self.chain.limits.lower, self.chain.limits.upper)).encode())
        for t in self.tips:
            h.update(t.link.encode() + np.round(t.point, 9).tobytes())
        return h.hexdigest()[:16]


# --------------------------------------------------------------------------------------------------------------
# The procedural LND


def _lnd_meshes() -> dict[str, list[tuple["object", Part, Jaw]]]:
    """Meshes of the LND per link, in each link's frame (metres)."""
    import trimesh
    from trimesh.creation import box, cylinder

    def at(x=0.0, y=0.0, z=0.0, rot_axis=None, angle=0.0):
        T = kin.transform(kin.rotation_about(np.asarray(rot_axis), angle) if rot_axis is not None else None, (x, y, z))
        return T

    along_y = dict(rot_axis=(1.0, 0.0, 0.0), angle=np.pi / 2)
    along_x = dict(rot_axis=(0.0, 1.0, 0.0), angle=np.pi / 2)

    # Shaft link (frame R, origin on the pitch axis): the tube, a solid collar, the clevis lugs either side of the
    # 4.0 mm slot, and the pitch pin along y.
    tube_end, collar_end = -9.0 * MM, -5.5 * MM
    shaft = [
        cylinder(SHAFT_RADIUS, SHAFT_VISIBLE_LENGTH, sections=48,
                 transform=at(z=tube_end - SHAFT_VISIBLE_LENGTH / 2)),
        cylinder(SHAFT_RADIUS, collar_end - tube_end + 0.2 * MM, sections=48, transform=at(z=(tube_end + collar_end) / 2)),
    ]
    # Each lug is the tube's wall beyond |y| = 2.0 mm (a circular segment), ending in a half disc round the pitch
    # pin: a convex solid, so the hull of its sampled boundary is exact.
    lug_y0, lug_r = 2.0 * MM, 3.3 * MM
    angles = np.linspace(0.0, np.pi, 25)
    profile = [(x, collar_end - 0.1 * MM) for x in np.linspace(-lug_r, lug_r, 9)]
    profile += [(lug_r * np.cos(a), lug_r * np.sin(a)) for a in angles]  # the rounded distal end in x-z
    for sign in (1.0, -1.0):
        pts = [(x, sign * y, z) for x, z in profile for y in (lug_y0, np.sqrt(SHAFT_RADIUS ** 2 - x ** 2))]
        shaft.append(trimesh.convex.convex_hull(np.array(pts)))
    shaft.append(cylinder(0.65 * MM, 8.0 * MM, sections=16, transform=at(**along_y)))

    # Wrist (pitch link, origin on the pitch axis): a rounded tongue inside the clevis slot, a 6 x 6 body, and the
    # fork that holds the yaw pin (along x, 9.1 mm distal) either side of the two 2 mm jaw tangs.
    d = kin.LND_PITCH_TO_YAW
    wrist = [
        cylinder(2.6 * MM, 3.8 * MM, sections=32, transform=at(**along_y)),
        box((5.2 * MM, 3.8 * MM, 3.0 * MM), transform=at(z=1.5 * MM)),
        box((6.0 * MM, 6.0 * MM, 3.6 * MM), transform=at(z=4.6 * MM)),
    ]
    for sign in (1.0, -1.0):
        x = sign * 2.5 * MM
        wrist.append(box((1.0 * MM, 5.0 * MM, d - 6.4 * MM), transform=at(x=x, z=(6.4 * MM + d) / 2)))
        wrist.append(cylinder(2.5 * MM, 1.0 * MM, sections=32, transform=at(x=x, z=d, **along_x)))
    wrist.append(cylinder(0.6 * MM, 5.0 * MM, sections=16, transform=at(z=d, **along_x)))

    # Jaws (origin on the yaw pin, +z towards the tip): a hinge disc on the pin (the tangs side by side along x),
    # then a blade tapering from 2.0 x 1.4 mm to 1.5 x 1.1 mm at the tip, centred on the jaw's centre line.
    def jaw(side: float):
        disc = cylinder(2.5 * MM, 2.0 * MM, sections=32, transform=at(x=side * 1.0 * MM, **along_x))
        z0, z1 = 1.6 * MM, kin.LND_TIP_LENGTH
        corners = [(sx * w / 2, sy * t / 2, z) for z, w, t in ((z0, 2.0 * MM, 1.4 * MM), (z1, 1.5 * MM, 1.1 * MM))
                   for sx in (-1, 1) for sy in (-1, 1)]
        blade = trimesh.convex.convex_hull(np.array(corners))
        return [disc, blade]

    meshes: dict[str, list[tuple[object, Part, Jaw]]] = {
        "shaft": [(trimesh.util.concatenate(shaft), Part.SHAFT, Jaw.NONE)],
        "wrist": [(trimesh.util.concatenate(wrist), Part.WRIST, Jaw.NONE)],
        "jaw1": [(trimesh.util.concatenate(jaw(1.0)), Part.GRIPPER, Jaw.JAW1)],
        "jaw2": [(trimesh.util.concatenate(jaw(-1.0)), Part.GRIPPER, Jaw.JAW2)],
    }
    return meshes


def procedural_lnd() -> Instrument:
    """The LND built in memory from the geometry reference (the same object :func:`builtin_lnd` loads)."""
    visuals = [Visual(link, mesh, part, jaw) for link, items in _lnd_meshes().items() for mesh, part, jaw in items]
    tip = np.array([0.0, 0.0, kin.LND_TIP_LENGTH])
    return Instrument("large_needle_driver", kin.lnd_chain(), visuals,
                      (TipPoint("jaw1", tip.copy()), TipPoint("jaw2", tip.copy())), source="procedural")


LND_YAML = """\
# The built-in da Vinci Large Needle Driver, written by tooltipnet.sim.instrument.write_lnd_assets.
name: large_needle_driver
urdf: lnd.urdf
joints:
  roll: roll
  pitch: pitch
  yaw: {jaw1: 1.0, jaw2: 1.0}
  opening: {jaw1: 0.5, jaw2: -0.5}
limits:
  roll: [-4.538, 4.538]
  pitch: [-1.396, 1.396]
  yaw: [-1.396, 1.396]
  opening: [0.0, 1.396]
parts: {shaft: shaft, wrist: wrist, jaw1: gripper, jaw2: gripper}
jaws: {jaw1: 1, jaw2: 2}
tips:
  - {link: jaw1, point: [0.0, 0.0, %(tip)r]}
  - {link: jaw2, point: [0.0, 0.0, %(tip)r]}
shaft_axis: [0.0, 0.0, 1.0]
"""


def _urdf_text(instrument: Instrument) -> str:
    lines = ['<?xml version="1.0"?>', f'<robot name="{instrument.name}">']
    for link in instrument.chain.links:
        meshes = [v for v in instrument.visuals if v.link == link]
        lines.append(f'  <link name="{link}">')
        for i, _ in enumerate(meshes):
            lines.append(f'    <visual><geometry><mesh filename="{link}{"_%d" % i if i else ""}.obj"/></geometry></visual>')
        lines.append('  </link>')
    for j in instrument.chain.joints:
        xyz = " ".join(f"{v:.9g}" for v in j.origin[:3, 3])
        if not np.allclose(j.origin[:3, :3], np.eye(3)):
            raise ValueError("write_lnd_assets writes translation-only joint origins")
        lines.append(f'  <joint name="{j.name}" type="{j.kind}">')
        lines.append(f'    <parent link="{j.parent}"/><child link="{j.child}"/>')
        lines.append(f'    <origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="{" ".join(f"{a:g}" for a in j.axis)}"/>')
        lo, hi = j.limits if j.limits is not None else (-np.pi, np.pi)
        lines.append(f'    <limit lower="{lo:g}" upper="{hi:g}" effort="1" velocity="1"/>')
        lines.append('  </joint>')
    lines.append('</robot>')
    return "\n".join(lines) + "\n"


def write_lnd_assets(out_dir: str | Path) -> Path:
    """Write the procedural LND as OBJ meshes + URDF + YAML into ``out_dir``; returns the YAML's path."""
    from tooltipnet.io.atomic import write_text_atomic

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lnd = procedural_lnd()
    counts: dict[str, int] = {}
    for v in lnd.visuals:
        i = counts.get(v.link, 0)
        counts[v.link] = i + 1
        write_text_atomic(out_dir / f"{v.link}{'_%d' % i if i else ''}.obj",
                          v.mesh.export(file_type="obj", digits=9, include_normals=False, include_texture=False))
    write_text_atomic(out_dir / "lnd.urdf", _urdf_text(lnd))
    write_text_atomic(out_dir / "lnd.yaml", LND_YAML % {"tip": kin.LND_TIP_LENGTH})
    return out_dir / "lnd.yaml"


def builtin_lnd_path() -> Path:
    return Path(str(resources.files("tooltipnet") / "assets" / "instruments" / "lnd" / "lnd.yaml"))


@functools.lru_cache(maxsize=1)
def builtin_lnd() -> Instrument:
    """The built-in LND, loaded from the package's URDF + YAML like any user instrument."""
    inst = load_instrument(builtin_lnd_path())
    inst.source = "builtin:lnd"
    return inst


# --------------------------------------------------------------------------------------------------------------
# URDF + YAML loading


def _vector(value, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {n} numbers, got {value!r:.60}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: expected {n} finite numbers, got {value!r:.60}")
    return arr


def _load_mesh(path: Path, where: str):
    import trimesh

    if not path.is_file():
        raise InputError(f"{where}: mesh file {path} not found")
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise InputError(f"{where}: mesh {path} does not load ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{where}: mesh {path} holds no triangles")
    return mesh


def _resolve_mesh_path(filename: str, urdf_dir: Path) -> Path:
    for prefix in ("package://", "file://"):
        if filename.startswith(prefix):
            filename = filename[len(prefix):]
            if prefix == "package://":
                # package://<pkg>/<rest>: look for <rest> beside the URDF, then the whole path
                rest = filename.split("/", 1)[1] if "/" in filename else filename
                for cand in (urdf_dir / rest, urdf_dir / filename, urdf_dir.parent / filename):
                    if cand.is_file():
                        return cand
                return urdf_dir / rest
    p = Path(filename)
    return p if p.is_absolute() else urdf_dir / p


def _origin(value) -> np.ndarray:
    return np.eye(4) if value is None else np.asarray(value, dtype=np.float64)


def load_instrument(yaml_path: str | Path) -> Instrument:
    """Load an instrument from its YAML description and the URDF it names. Raises :class:`InputError`."""
    import trimesh

    yaml_path = Path(yaml_path)
    where = str(yaml_path)
    spec = read_yaml_file(yaml_path)
    if not isinstance(spec, dict):
        raise InputError(f"{where}: expected a mapping with urdf, joints, parts, jaws, tips")
    for key in ("urdf", "joints", "parts", "tips"):
        if key not in spec:
            raise InputError(f"{where}: missing '{key}'")

    urdf_path = yaml_path.parent / str(spec["urdf"])
    robot = _read_urdf(urdf_path)
    uwhere = str(urdf_path)

    # Joints and the coupling of the four instrument joints onto them.
    coupling = kin.parse_coupling(spec["joints"], where)
    unknown = sorted(set(coupling) - set(robot.joint_map))
    if unknown:
        raise InputError(f"{where}: joints: {', '.join(unknown)} not in {urdf_path.name}")
    joints: list[Joint] = []
    for name, j in robot.joint_map.items():
        kind = str(j.type)
        if kind not in ("revolute", "continuous", "prismatic", "fixed"):
            raise InputError(f"{uwhere}: joint '{name}' has unsupported type '{kind}'")
        limits = None
        if j.limit is not None and kind in ("revolute", "prismatic") and j.limit.lower is not None \
                and j.limit.upper is not None:
            limits = (float(j.limit.lower), float(j.limit.upper))
            if limits[0] > limits[1]:
                raise InputError(f"{uwhere}: joint '{name}': limits reversed (lower {limits[0]} > upper {limits[1]})")
        axis = tuple(float(a) for a in (j.axis if j.axis is not None else (1.0, 0.0, 0.0)))
        if kind != "fixed" and not np.linalg.norm(axis) > 0:
            raise InputError(f"{uwhere}: joint '{name}' has a zero axis")
        joints.append(Joint(name, j.parent, j.child, kind, _origin(j.origin), axis, limits))
        if j.mimic is not None and name not in coupling:
            if j.mimic.offset:
                raise InputError(f"{uwhere}: joint '{name}': a mimic offset is not supported")
            base = coupling.get(j.mimic.joint)
            if base is None:
                raise InputError(f"{uwhere}: joint '{name}' mimics '{j.mimic.joint}', which no instrument joint drives")
            mult = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
            coupling[name] = {k: c * mult for k, c in base.items()}

    limits = _limits_from_spec(spec.get("limits"), where)
    child_links = {j.child for j in joints}
    roots = [name for name in robot.link_map if name not in child_links]
    if len(roots) != 1:
        raise InputError(f"{uwhere}: expected one root link, found {roots}")
    chain = JointChain(roots[0], joints, coupling, limits)

    # Links -> parts and jaws, meshes.
    parts_spec, jaws_spec = spec["parts"], spec.get("jaws", {}) or {}
    if not isinstance(parts_spec, dict) or not isinstance(jaws_spec, dict):
        raise InputError(f"{where}: 'parts' and 'jaws' must map link names to values")
    part_names = {p.name.lower(): p for p in Part if p != Part.BACKGROUND}
    visuals: list[Visual] = []
    for link_name, part_name in parts_spec.items():
        if link_name not in robot.link_map:
            raise InputError(f"{where}: parts: link '{link_name}' is not in {urdf_path.name}")
        part = part_names.get(str(part_name).lower())
        if part is None:
            raise InputError(f"{where}: parts.{link_name}: '{part_name}' is not one of {sorted(part_names)}")
        jaw_value = jaws_spec.get(link_name, 0)
        try:
            jaw = Jaw(int(jaw_value))
        except (TypeError, ValueError):
            raise InputError(f"{where}: jaws.{link_name}: {jaw_value!r} is not 0, 1 or 2") from None
        link = robot.link_map[link_name]
        if not link.visuals:
            raise InputError(f"{uwhere}: link '{link_name}' has no visual geometry")
        for k, vis in enumerate(link.visuals):
            lwhere = f"{uwhere}: link '{link_name}'"
            geom = vis.geometry
            if geom.mesh is not None:
                mesh = _load_mesh(_resolve_mesh_path(geom.mesh.filename, urdf_path.parent), lwhere).copy()
                if geom.mesh.scale is not None:
                    mesh.apply_scale(np.broadcast_to(np.asarray(geom.mesh.scale, np.float64), (3,)))
            elif geom.box is not None:
                mesh = trimesh.creation.box(np.asarray(geom.box.size, np.float64))
            elif geom.cylinder is not None:
                mesh = trimesh.creation.cylinder(float(geom.cylinder.radius), float(geom.cylinder.length), sections=32)
            elif geom.sphere is not None:
                mesh = trimesh.creation.icosphere(3, float(geom.sphere.radius))
            else:
                raise InputError(f"{lwhere}: visual {k} has no geometry")
            mesh.apply_transform(_origin(vis.origin))
            visuals.append(Visual(link_name, mesh, part, jaw))
    for link_name in jaws_spec:
        if link_name not in parts_spec:
            raise InputError(f"{where}: jaws: link '{link_name}' has no part in 'parts'")

    tips_spec = spec["tips"]
    if isinstance(tips_spec, dict):
        tips_spec = list(tips_spec.values())
    if not isinstance(tips_spec, list) or len(tips_spec) != 2:
        raise InputError(f"{where}: 'tips' must list two tips (jaw 1, jaw 2), each {{link, point}}")
    tips = []
    for i, t in enumerate(tips_spec):
        if not isinstance(t, dict) or "link" not in t or "point" not in t:
            raise InputError(f"{where}: tips[{i}] must be {{link: name, point: [x, y, z]}}")
        if t["link"] not in robot.link_map:
            raise InputError(f"{where}: tips[{i}]: link '{t['link']}' is not in {urdf_path.name}")
        tips.append(TipPoint(str(t["link"]), _vector(t["point"], 3, f"{where}: tips[{i}].point")))
    shaft_axis = _vector(spec.get("shaft_axis", [0.0, 0.0, 1.0]), 3, f"{where}: shaft_axis")
    if not np.linalg.norm(shaft_axis) > 0:
        raise InputError(f"{where}: shaft_axis is zero")
    return Instrument(str(spec.get("name", robot.robot.name or yaml_path.stem)), chain, visuals, (tips[0], tips[1]),
                      shaft_axis / np.linalg.norm(shaft_axis), source=str(yaml_path.resolve()))


def _limits_from_spec(value, where: str) -> JointLimits:
    if value is None:
        return kin.LND_LIMITS
    if not isinstance(value, dict):
        raise InputError(f"{where}: 'limits' must map joint names to [lower, upper]")
    lower, upper = list(kin.LND_LIMITS.lower), list(kin.LND_LIMITS.upper)
    for name, pair in value.items():
        if name not in JOINT_NAMES:
            raise InputError(f"{where}: limits: unknown joint '{name}' (use {', '.join(JOINT_NAMES)})")
        lo, hi = _vector(pair, 2, f"{where}: limits.{name}")
        i = JOINT_NAMES.index(name)
        lower[i], upper[i] = float(lo), float(hi)
    try:
        return JointLimits(tuple(lower), tuple(upper))
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def _read_urdf(urdf_path: Path):
    import yourdfpy

    if not urdf_path.is_file():
        raise InputError(f"{urdf_path}: URDF file not found")
    # yourdfpy recovers from broken XML; a file that is not well-formed is refused here instead of half-read.
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(urdf_path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"{urdf_path}: malformed URDF (XML: {exc})") from None
    except OSError as exc:
        raise InputError(f"{urdf_path}: cannot read ({exc.strerror})") from None
    if root.tag != "robot":
        raise InputError(f"{urdf_path}: malformed URDF (root element is <{root.tag}>, not <robot>)")
    try:
        return yourdfpy.URDF.load(str(urdf_path), load_meshes=False, build_scene_graph=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as exc:  # lxml / yourdfpy raise several kinds for a malformed file
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"{urdf_path}: malformed URDF ({msg})") from None
