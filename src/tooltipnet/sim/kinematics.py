"""Kinematics of an articulated instrument: a general joint chain, and the LND's closed form to check it against.

The instrument frame is the frame R of the geometry reference (``shared/reference/lnd-geometry.md``): origin on
the wrist-pitch axis, +z along the shaft towards the tip, +y the pitch axis. Every instrument is posed by the same
four *instrument joints* ``q = (q1 roll, q2 pitch, q3 yaw, q4 opening)``; a :class:`JointChain` maps them onto its
own (URDF) joints through a linear :attr:`JointChain.coupling`, so an LND with one joint per jaw and a URDF with
mimic joints are posed the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from tooltipnet.errors import InputError

#: The four instrument joints, in order.
JOINT_NAMES: tuple[str, str, str, str] = ("roll", "pitch", "yaw", "opening")

#: Distance from the pitch axis to the yaw pin (m).
LND_PITCH_TO_YAW = 0.0091
#: Distance from the yaw pin to each jaw tip (m), the dVRK "tool tip" control frame.
LND_TIP_LENGTH = 0.0102


@dataclass(frozen=True)
class JointLimits:
    """Lower/upper limit (rad) of each instrument joint, shape (4,) each. ``opening`` is the angle between the jaws."""

    lower: tuple[float, float, float, float] = (-4.538, -1.396, -1.396, 0.0)
    upper: tuple[float, float, float, float] = (4.538, 1.396, 1.396, 1.396)

    def __post_init__(self) -> None:
        if len(self.lower) != 4 or len(self.upper) != 4:
            raise InputError(f"joint limits need 4 values each ({', '.join(JOINT_NAMES)})")
        for name, lo, hi in zip(JOINT_NAMES, self.lower, self.upper):
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise InputError(f"joint '{name}': limits must be finite numbers, got [{lo}, {hi}]")
            if lo > hi:
                raise InputError(f"joint '{name}': limits reversed (lower {lo} > upper {hi})")

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(q, dtype=np.float64), self.lower, self.upper)

    def contains(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= np.asarray(self.lower) - tol) and np.all(q <= np.asarray(self.upper) + tol))


LND_LIMITS = JointLimits()


def lnd_tips_closed_form(q: Sequence[float], tip_length: float = LND_TIP_LENGTH,
                         pitch_to_yaw: float = LND_PITCH_TO_YAW) -> np.ndarray:
    """The reference's closed form: both jaw tips of the LND in the instrument frame, shape (2, 3), metres.

    ``p_i = ((d + L cos phi_i) sin q2, -L sin phi_i, (d + L cos phi_i) cos q2)`` before roll, with
    ``phi_1 = q3 + q4/2`` and ``phi_2 = q3 - q4/2``; the roll q1 then turns the points about z.
    """
    q1, q2, q3, q4 = (float(v) for v in q)
    phis = np.array([q3 + q4 / 2.0, q3 - q4 / 2.0])
    reach = pitch_to_yaw + tip_length * np.cos(phis)
    pts = np.stack([reach * np.sin(q2), -tip_length * np.sin(phis), reach * np.cos(q2)], axis=1)
    return pts @ rotation_about(np.array([0.0, 0.0, 1.0]), q1).T


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) turning by ``angle`` (rad) about the unit vector ``axis`` (right-hand rule)."""
    x, y, z = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def transform(rotation: np.ndarray | None = None, translation: Sequence[float] | None = None) -> np.ndarray:
    """Homogeneous transform (4, 4) from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = translation
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (..., 3) moved by the transform (4, 4)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Joint:
    """One joint of the chain, URDF style: ``parent_T_child = origin @ motion(axis, value)``."""

    name: str
    parent: str
    child: str
    kind: str = "revolute"  # revolute | continuous | prismatic | fixed
    origin: np.ndarray = field(default_factory=lambda: np.eye(4))
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    limits: tuple[float, float] | None = None  # the joint's own limits, checked when given

    def motion(self, value: float) -> np.ndarray:
        if self.kind in ("revolute", "continuous"):
            return transform(rotation_about(np.asarray(self.axis), value))
        if self.kind == "prismatic":
            return transform(translation=np.asarray(self.axis, dtype=np.float64) / np.linalg.norm(self.axis) * value)
        return np.eye(4)


@dataclass
class JointChain:
    """A tree of links joined by joints, posed by the four instrument joints.

    ``coupling[j]`` maps chain joint name -> coefficient: chain joint value = sum_j coupling coefficient * q_j, so
    the LND's jaws are ``{"jaw1": {"yaw": 1, "opening": 0.5}, "jaw2": {"yaw": 1, "opening": -0.5}}``.
    """

    root: str
    joints: list[Joint]
    coupling: dict[str, dict[str, float]]
    limits: JointLimits = field(default_factory=JointLimits)

    def __post_init__(self) -> None:
        names = {j.name for j in self.joints}
        children = [j.child for j in self.joints]
        if len(set(children)) != len(children):
            raise InputError("joint chain: a link is the child of more than one joint")
        for joint_name, coeffs in self.coupling.items():
            if joint_name not in names:
                raise InputError(f"joint chain: coupled joint '{joint_name}' is not in the chain")
            bad = set(coeffs) - set(JOINT_NAMES)
            if bad:
                raise InputError(f"joint chain: joint '{joint_name}' coupled to unknown instrument joint(s) {sorted(bad)}")
        for j in self.joints:
            if j.limits is not None and j.limits[0] > j.limits[1]:
                raise InputError(f"joint '{j.name}': limits reversed (lower {j.limits[0]} > upper {j.limits[1]})")
        # Order the joints parent-first once, so forward kinematics is a single pass.
        by_parent: dict[str, list[Joint]] = {}
        for j in self.joints:
            by_parent.setdefault(j.parent, []).append(j)
        ordered, frontier, seen = [], [self.root], {self.root}
        while frontier:
            link = frontier.pop(0)
            for j in by_parent.get(link, []):
                if j.child in seen:
                    raise InputError(f"joint chain: link '{j.child}' closes a loop")
                seen.add(j.child)
                ordered.append(j)
                frontier.append(j.child)
        if len(ordered) != len(self.joints):
            missing = sorted({j.name for j in self.joints} - {j.name for j in ordered})
            raise InputError(f"joint chain: joint(s) {missing} not connected to the root link '{self.root}'")
        self._ordered = ordered

    @property
    def links(self) -> list[str]:
        return [self.root] + [j.child for j in self._ordered]

    def joint_values(self, q: Sequence[float]) -> dict[str, float]:
        """The chain's own joint values for the instrument joints ``q`` (4,)."""
        q = np.asarray(q, dtype=np.float64).reshape(4)
        named = dict(zip(JOINT_NAMES, q))
        return {name: float(sum(c * named[k] for k, c in coeffs.items())) for name, coeffs in self.coupling.items()}

    def forward(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        """Pose (4, 4) of every link in the root (instrument) frame for the instrument joints ``q`` (4,)."""
        values = self.joint_values(q)
        poses = {self.root: np.eye(4)}
        for j in self._ordered:
            poses[j.child] = poses[j.parent] @ j.origin @ j.motion(values.get(j.name, 0.0))
        return poses


def lnd_chain(pitch_to_yaw: float = LND_PITCH_TO_YAW, limits: JointLimits = LND_LIMITS) -> JointChain:
    """The LND's chain: base -roll(z)-> shaft -pitch(y)-> wrist -jaw1/jaw2(x, at the yaw pin)-> jaw1, jaw2.

    The yaw pin is perpendicular to the shaft and the pitch pin at q2 = 0, i.e. along x of the wrist link; a
    turn about +x by phi sends the tip (0, 0, L) to (0, -L sin phi, L cos phi), as the closed form has it.
    """
    yaw_origin = transform(translation=(0.0, 0.0, pitch_to_yaw))
    joints = [
        Joint("roll", "base", "shaft", "revolute", np.eye(4), (0.0, 0.0, 1.0), (limits.lower[0], limits.upper[0])),
        Joint("pitch", "shaft", "wrist", "revolute", np.eye(4), (0.0, 1.0, 0.0), (limits.lower[1], limits.upper[1])),
        Joint("jaw1", "wrist", "jaw1", "revolute", yaw_origin, (1.0, 0.0, 0.0)),
        Joint("jaw2", "wrist", "jaw2", "revolute", yaw_origin, (1.0, 0.0, 0.0)),
    ]
    coupling = {
        "roll": {"roll": 1.0},
        "pitch": {"pitch": 1.0},
        "jaw1": {"yaw": 1.0, "opening": 0.5},
        "jaw2": {"yaw": 1.0, "opening": -0.5},
    }
    return JointChain("base", joints, coupling, limits)


def parse_coupling(spec: Mapping[str, object], where: str) -> dict[str, dict[str, float]]:
    """YAML ``joints:`` block -> coupling. Each instrument joint names a chain joint or ``{chain joint: coeff}``.

    >>> parse_coupling({"roll": "r", "pitch": "p", "yaw": "y", "opening": {"j1": 0.5, "j2": -0.5}}, "x.yaml")
    {'r': {'roll': 1.0}, 'p': {'pitch': 1.0}, 'y': {'yaw': 1.0}, 'j1': {'opening': 0.5}, 'j2': {'opening': -0.5}}
    """
    if not isinstance(spec, Mapping):
        raise InputError(f"{where}: 'joints' must map {', '.join(JOINT_NAMES)} to joint names")
    missing = [n for n in JOINT_NAMES if n not in spec]
    if missing:
        raise InputError(f"{where}: 'joints' lacks {', '.join(missing)} (needs {', '.join(JOINT_NAMES)})")
    coupling: dict[str, dict[str, float]] = {}
    for inst_joint in JOINT_NAMES:
        entry = spec[inst_joint]
        pairs = {entry: 1.0} if isinstance(entry, str) else entry
        if not isinstance(pairs, Mapping) or not pairs:
            raise InputError(f"{where}: joints.{inst_joint} must be a joint name or {{joint name: coefficient}}")
        for chain_joint, coeff in pairs.items():
            try:
                coeff = float(coeff)
            except (TypeError, ValueError):
                raise InputError(f"{where}: joints.{inst_joint}.{chain_joint}: coefficient {coeff!r} is not a number") from None
            coupling.setdefault(str(chain_joint), {})[inst_joint] = coeff
    return coupling
