"""The pose sampler: what a laparoscope sees of an instrument, drawn at random, and one rendered sample.

A sample is drawn in this order: camera intrinsics; the four joints over their limits (jaws closed or nearly
closed often, the paper's hard case); where the tips' midpoint lands in the image (sometimes near or past the
border) and how far it is from the camera; the shaft's direction (any direction, some nearly along the line of
sight); then the pose that puts it all there. Draws that the camera could not see that way are thrown away: the
lens inside the shaft, a shaft whose far end shows inside the image instead of entering from the border, or a
gripper with too few pixels. Every knob is a field of :class:`SceneConfig`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.labels import Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import CameraRange, PinholeCamera, sample_camera
from tooltipnet.sim.instrument import Instrument, builtin_lnd
from tooltipnet.sim.render import NEAR, PlacedInstrument, Renderer, RenderResult, Scene, default_renderer


@dataclass(frozen=True)
class SceneConfig:
    """The sampler's knobs. Angles in radians, lengths in metres, rates in [0, 1]."""

    camera: CameraRange = field(default_factory=CameraRange)
    #: Distance from the camera centre to the tips' midpoint, drawn log-uniform (or uniform).
    tip_distance: tuple[float, float] = (0.030, 0.150)
    tip_distance_log: bool = True
    #: Jaw opening mixture: closed (q4 at its lower limit, clipped to >= 0), nearly closed, else uniform.
    closed_rate: float = 0.30
    nearly_closed_rate: float = 0.25
    nearly_closed_max: float = 0.20
    #: Fraction of views whose shaft lies within ``along_shaft_angle`` of the line of sight (seen from behind).
    along_shaft_rate: float = 0.15
    along_shaft_angle: tuple[float, float] = (math.radians(8.0), math.radians(30.0))
    #: Fraction of samples whose tips' midpoint lands in a band about the image border; the band runs from
    #: ``border_band[0]`` (negative: outside) to ``border_band[1]`` (inside), as fractions of the image size.
    border_rate: float = 0.12
    border_band: tuple[float, float] = (-0.04, 0.06)
    #: Otherwise the midpoint lands at least this fraction of the image size inside the border.
    inner_margin: float = 0.08
    #: The camera centre must stay this far (m) outside the shaft's surface.
    lens_clearance: float = 0.004
    #: The shaft's far end must project at least this fraction of the image size outside the image.
    shaft_end_margin: float = 0.02
    #: A sample needs at least this many gripper pixels.
    min_gripper_pixels: int = 25
    max_tries: int = 200

    def __post_init__(self) -> None:
        rates = {"closed_rate": self.closed_rate, "nearly_closed_rate": self.nearly_closed_rate,
                 "along_shaft_rate": self.along_shaft_rate, "border_rate": self.border_rate}
        for name, value in rates.items():
            if not 0.0 <= value <= 1.0:
                raise InputError(f"scene config: {name} must lie in [0, 1], got {value}")
        if self.closed_rate + self.nearly_closed_rate > 1.0:
            raise InputError("scene config: closed_rate + nearly_closed_rate exceeds 1")
        lo, hi = self.tip_distance
        if not 0 < lo <= hi:
            raise InputError(f"scene config: tip_distance {self.tip_distance} must be positive and increasing")
        if self.max_tries < 1 or self.min_gripper_pixels < 0:
            raise InputError("scene config: max_tries must be >= 1 and min_gripper_pixels >= 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "scene config") -> "SceneConfig":
        """Build from a (partial) mapping of field values; unknown or mistyped fields raise :class:`InputError`."""
        import dataclasses

        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping of SceneConfig fields")

        def coerce(value, default, name: str):
            """The value in the type of the field's default (bool, int, float or a tuple of floats)."""
            try:
                if isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise ValueError
                    return value
                if isinstance(default, int):
                    if isinstance(value, bool) or float(value) != int(value):
                        raise ValueError
                    return int(value)
                if isinstance(default, float):
                    return float(value)
                if isinstance(default, tuple):
                    out = tuple(float(v) for v in value)
                    if len(out) != len(default):
                        raise ValueError
                    return out
            except (TypeError, ValueError):
                raise InputError(f"{where}: {name} = {value!r} is not like its default {default!r}") from None
            return value

        def build(kind, values, prefix: str) -> dict:
            if not isinstance(values, dict):
                raise InputError(f"{where}: '{prefix.rstrip('.')}' must be a mapping")
            defaults = {f.name: getattr(kind(), f.name) for f in dataclasses.fields(kind)}
            unknown = sorted(set(values) - set(defaults))
            if unknown:
                raise InputError(f"{where}: unknown field(s) {', '.join(prefix + u for u in unknown)} "
                                 f"(known: {', '.join(sorted(defaults))})")
            return {k: coerce(v, defaults[k], prefix + k) for k, v in values.items() if k != "camera"}

        d = dict(d)
        camera_values = d.pop("camera", {}) or {}
        kwargs = build(cls, d, "")
        try:
            return cls(camera=CameraRange(**build(CameraRange, camera_values, "camera.")), **kwargs)
        except InputError as exc:
            if str(exc).startswith(where):
                raise
            raise InputError(f"{where}: {exc}") from None

    @classmethod
    def from_file(cls, path) -> "SceneConfig":
        """Read a YAML or JSON file of SceneConfig fields (any subset; the rest keep their defaults)."""
        from pathlib import Path

        from tooltipnet.io.yamlfile import read_yaml_file

        path = Path(path)
        values = read_yaml_file(path) or {}
        return cls.from_dict(values, str(path))


def sample_joints(rng: np.random.Generator, limits: kin.JointLimits, config: SceneConfig) -> np.ndarray:
    """Four joints (4,) within ``limits``; the opening follows the closed / nearly closed / open mixture."""
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    q = rng.uniform(lo, hi)
    open_lo = max(lo[3], 0.0)
    u = rng.uniform()
    if u < config.closed_rate:
        q[3] = open_lo
    elif u < config.closed_rate + config.nearly_closed_rate:
        q[3] = rng.uniform(open_lo, min(hi[3], open_lo + config.nearly_closed_max))
    else:
        q[3] = rng.uniform(open_lo, hi[3]) if hi[3] > open_lo else open_lo
    return limits.clip(q)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    return _unit(rng.normal(size=3))


def _frame_with_z(z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A rotation (3, 3) whose third column is ``z``, turned at random about it."""
    x = np.cross(z, _random_unit(rng))
    x = _unit(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _anchor_pixel(rng: np.random.Generator, camera: PinholeCamera, config: SceneConfig) -> np.ndarray:
    w, h = camera.size
    if rng.uniform() < config.border_rate:
        edge = int(rng.integers(4))
        depth = rng.uniform(*config.border_band)  # >0 inside the image
        along = rng.uniform(0.0, 1.0)
        x, y = {0: (depth * w, along * h), 1: ((1 - depth) * w, along * h),
                2: (along * w, depth * h), 3: (along * w, (1 - depth) * h)}[edge]
        return np.array([x - 0.5, y - 0.5])
    m = config.inner_margin
    return np.array([rng.uniform(m, 1 - m) * w - 0.5, rng.uniform(m, 1 - m) * h - 0.5])


def sample_anchor(rng: np.random.Generator, camera: PinholeCamera, config: SceneConfig) -> np.ndarray:
    """Where the tips' midpoint goes, (3,) camera frame metres: a pixel, then a distance along its ray."""
    ray = _unit(camera.ray(_anchor_pixel(rng, camera, config))[0])
    lo, hi = config.tip_distance
    dist = np.exp(rng.uniform(np.log(lo), np.log(hi))) if config.tip_distance_log else rng.uniform(lo, hi)
    return ray * float(dist)


def sample_shaft_direction(rng: np.random.Generator, ray: np.ndarray, config: SceneConfig) -> np.ndarray:
    """The shaft's unit direction (3,): any direction, or, at ``along_shaft_rate``, close to ``ray``."""
    if rng.uniform() < config.along_shaft_rate:
        # the shaft comes from behind the camera's shoulder: its direction is close to the line of sight
        angle = rng.uniform(*config.along_shaft_angle)
        side = _unit(np.cross(ray, _random_unit(rng)))
        return np.cos(angle) * ray + np.sin(angle) * side
    return _random_unit(rng)


# The sampler's densities, for reasoning about what a mask leaves open (tooltipnet.eval.ambiguity): each mirrors
# one draw above, and tests/test_scene_density.py checks each against the draws themselves.

def pixel_density(pixels: np.ndarray, camera: PinholeCamera, config: SceneConfig) -> np.ndarray:
    """Density (per square pixel) of :func:`_anchor_pixel`'s draw at ``pixels`` (N, 2)."""
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    w, h = camera.size
    x, y = px[:, 0] + 0.5, px[:, 1] + 0.5  # as fractions of the size below, like the draw's
    m = config.inner_margin
    inner = ((x >= m * w) & (x <= (1 - m) * w) & (y >= m * h) & (y <= (1 - m) * h)) / ((1 - 2 * m) ** 2 * w * h)
    b0, b1 = config.border_band
    band = b1 - b0

    def strip(depth_frac, along_frac, size_depth, size_along):
        ok = (depth_frac >= b0) & (depth_frac <= b1) & (along_frac >= 0) & (along_frac <= 1)
        return ok / (band * size_depth * size_along)

    edges = (strip(x / w, y / h, w, h) + strip(1 - x / w, y / h, w, h)
             + strip(y / h, x / w, h, w) + strip(1 - y / h, x / w, h, w))
    return (1 - config.border_rate) * inner + config.border_rate / 4 * edges


def anchor_density(points: np.ndarray, camera: PinholeCamera, config: SceneConfig) -> np.ndarray:
    """Density (per cubic metre) of :func:`sample_anchor`'s draw at camera-frame ``points`` (N, 3).

    A pixel drawn with :func:`pixel_density`, then a distance r along its ray: a volume element is
    r^2 dr dOmega, and a pixel covers dOmega = cos^3(theta) / (fx fy) of solid angle.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    r = np.linalg.norm(p, axis=1)
    out = np.zeros(len(p))
    front = p[:, 2] > 0
    if not front.any():
        return out
    pf, rf = p[front], r[front]
    pixels = camera.project(pf)
    cos_theta = pf[:, 2] / rf
    lo, hi = config.tip_distance
    inside = (rf >= lo) & (rf <= hi)
    p_r = inside / (rf * np.log(hi / lo)) if config.tip_distance_log else inside / (hi - lo)
    per_pixel = camera.fx * camera.fy / cos_theta ** 3
    out[front] = pixel_density(pixels, camera, config) * p_r * per_pixel / rf ** 2
    return out


def shaft_direction_density(directions: np.ndarray, rays: np.ndarray, config: SceneConfig) -> np.ndarray:
    """Density (per steradian) of :func:`sample_shaft_direction`'s draw of unit ``directions`` (N, 3) given unit
    ``rays`` (N, 3): uniform on the sphere, mixed with a cone whose half-angle is drawn uniform."""
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    ray = np.asarray(rays, np.float64).reshape(-1, 3)
    angle = np.arccos(np.clip(np.sum(d * ray, axis=1), -1.0, 1.0))
    a0, a1 = config.along_shaft_angle
    cone = np.zeros(len(d))
    if a1 > a0:
        ok = (angle >= a0) & (angle <= a1) & (angle > 0)
        cone[ok] = 1.0 / ((a1 - a0) * 2 * np.pi * np.sin(angle[ok]))
    return (1 - config.along_shaft_rate) / (4 * np.pi) + config.along_shaft_rate * cone


def yaw_density(q3: np.ndarray, limits: kin.JointLimits) -> np.ndarray:
    """Density (per rad) of :func:`sample_joints`' yaw q3, uniform over its limits (0 where they leave no range)."""
    lo, hi = limits.lower[2], limits.upper[2]
    q3 = np.asarray(q3, np.float64)
    return ((q3 >= lo) & (q3 <= hi)) / (hi - lo) if hi > lo else np.zeros_like(q3)


def yaw_opening_prior(q3: np.ndarray, q4: np.ndarray, limits: kin.JointLimits,
                      config: SceneConfig) -> tuple[np.ndarray, float]:
    """:func:`sample_joints`' draw of (yaw q3, opening q4): the density (per rad^2) of its continuous part at the
    given angles, and the probability of the closed jaws (q4 exactly at its lowest, >= 0)."""
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    q3, q4 = np.asarray(q3, np.float64), np.asarray(q4, np.float64)
    yaw = yaw_density(q3, limits)
    open_lo = max(lo[3], 0.0)
    if not hi[3] > open_lo:
        return np.zeros_like(q3 + q4), 1.0
    near_hi = min(hi[3], open_lo + config.nearly_closed_max)
    nearly = config.nearly_closed_rate * ((q4 >= open_lo) & (q4 <= near_hi)) / max(near_hi - open_lo, 1e-12)
    wide = (1 - config.closed_rate - config.nearly_closed_rate) * ((q4 >= open_lo) & (q4 <= hi[3])) / (hi[3] - open_lo)
    return yaw * (nearly + wide), config.closed_rate


def _segment_distance_to_origin(a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(-(a @ ab) / (ab @ ab), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab))


def sample_placement(rng: np.random.Generator, camera: PinholeCamera, config: SceneConfig = SceneConfig(),
                     instrument: Instrument | None = None, instance_id: int = 1) -> PlacedInstrument:
    """Pose one instrument in front of ``camera`` (geometric checks only; see :func:`render_sample`)."""
    instrument = instrument if instrument is not None else builtin_lnd()
    w, h = camera.size
    for _ in range(config.max_tries):
        q = sample_joints(rng, instrument.limits, config)
        anchor_inst = instrument.tip_positions(q).mean(axis=0)
        anchor_cam = sample_anchor(rng, camera, config)
        shaft_dir = sample_shaft_direction(rng, _unit(anchor_cam), config)
        R = _frame_with_z(shaft_dir, rng) @ _frame_rotation(instrument.shaft_axis)
        t = anchor_cam - R @ anchor_inst
        origin = t
        far_end = t - shaft_dir * instrument.shaft_proximal_distance
        if _segment_distance_to_origin(origin, far_end) < instrument.shaft_radius + config.lens_clearance:
            continue  # the lens would sit inside the shaft
        if far_end[2] > NEAR:
            end_px = camera.project(far_end[None])[0]
            mx, my = config.shaft_end_margin * w, config.shaft_end_margin * h
            if -0.5 - mx < end_px[0] < w - 0.5 + mx and -0.5 - my < end_px[1] < h - 0.5 + my:
                continue  # the shaft would end inside the picture instead of entering from the border
        return PlacedInstrument(instrument, q, kin.transform(R, t), instance_id)
    raise TooltipnetError(f"pose sampler: no admissible pose in {config.max_tries} tries; loosen the scene config")


def _frame_rotation(shaft_axis: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) taking the instrument's shaft axis onto +z (identity for the LND)."""
    a = _unit(np.asarray(shaft_axis, np.float64))
    z = np.array([0.0, 0.0, 1.0])
    c = float(a @ z)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return kin.rotation_about(np.array([1.0, 0.0, 0.0]), np.pi)
    return kin.rotation_about(np.cross(a, z), np.arccos(c))


def sample_scene(rng: np.random.Generator, config: SceneConfig = SceneConfig(),
                 instrument: Instrument | None = None) -> Scene:
    """A camera and one posed instrument (instance id 1)."""
    camera = sample_camera(rng, config.camera)
    return Scene(camera, [sample_placement(rng, camera, config, instrument)])


@dataclass
class Sample:
    """One rendered sample: maps (H, W) uint8, tips (2, 2) px, tips_3d (2, 3) m, flags (2,), and metadata."""

    labels: np.ndarray
    jaws: np.ndarray
    instances: np.ndarray
    tips: np.ndarray
    tips_3d: np.ndarray
    tips_inside: np.ndarray
    tips_occluded: np.ndarray
    scene: Scene
    meta: dict


def sample_metadata(scene: Scene, result: RenderResult, index: int = 0) -> dict:
    placed = scene.instruments[index]
    return {
        "camera": scene.camera.to_dict(),
        "joints": {f"q{i + 1}": float(v) for i, v in enumerate(placed.joints)},
        "cam_T_instrument": np.round(placed.cam_T_instrument, 9).tolist(),
        "tips_3d": np.round(result.tips_3d[index], 9).tolist(),
        "tips_inside": [bool(v) for v in result.tips_inside[index]],
        "tips_occluded": [bool(v) for v in result.tips_occluded[index]],
        "jaw_ids": [1, 2],
        "instrument": placed.instrument.name,
    }


def render_sample(rng: np.random.Generator, config: SceneConfig = SceneConfig(), instrument: Instrument | None = None,
                  renderer: Renderer | None = None) -> Sample:
    """Draw scenes until one shows enough gripper, render it and return it with its ground truth."""
    renderer = renderer if renderer is not None else default_renderer()
    for attempt in range(config.max_tries):
        scene = sample_scene(rng, config, instrument)
        result = renderer.render(scene)
        if int(np.count_nonzero(result.labels == Part.GRIPPER)) >= config.min_gripper_pixels:
            meta = sample_metadata(scene, result)
            meta["draws"] = attempt + 1
            return Sample(result.labels, result.jaws, result.instances, result.tips[0], result.tips_3d[0],
                          result.tips_inside[0], result.tips_occluded[0], scene, meta)
    raise TooltipnetError(f"pose sampler: no sample with {config.min_gripper_pixels} gripper pixels in "
                          f"{config.max_tries} draws; loosen the scene config")
