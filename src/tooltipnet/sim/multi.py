"""Masks that hold one or several instruments, for the flaw model, the instance splitter, their tests and benchmark.

Two sources:

* :func:`drawn_instrument` draws a flat cartoon of the Large Needle Driver with OpenCV polygons (a shaft rectangle,
  a wrist block, a hinge disc and two jaw wedges) in proportions taken from ``lnd-geometry.md``. It needs no
  renderer, so the tests of the flaw model and of the splitter run in milliseconds, and its tips are known exactly.
* :func:`compose_instruments` lays several single-instrument label maps into one frame with a depth order, the way
  a renderer's depth test would: the nearer instrument hides the farther one where they overlap.

Shapes: label maps ``(H, W)`` uint8 in :class:`tooltipnet.labels.Part`; tips ``(2, 2)`` as ``(x, y)`` in the
project's pixel convention (origin at the centre of the top-left pixel).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from tooltipnet.coords import ray_exit_distance
from tooltipnet.labels import Part

if TYPE_CHECKING:  # the renderer is imported only where a function needs it
    from tooltipnet.sim.camera import PinholeCamera
    from tooltipnet.sim.render import PlacedInstrument, RenderResult

# Part proportions relative to the shaft diameter (8.36 mm), from the LND reference sheet.
_WRIST_LENGTH = 13.0 / 8.36
_WRIST_WIDTH = 6.0 / 8.36
_HINGE_RADIUS = 2.5 / 8.36
_JAW_LENGTH = 10.0 / 8.36
_JAW_BASE_WIDTH = 2.2 / 8.36
_JAW_TIP_WIDTH = 1.5 / 8.36

# cv2.fillPoly works on integer vertices; a fixed-point shift keeps sub-pixel vertex positions.
_SHIFT = 4
_SCALE = 1 << _SHIFT


@dataclass
class DrawnInstrument:
    """A drawn instrument: its label map ``(H, W)``, its two jaw tips ``(2, 2)`` and the shaft's entry point on
    the image border ``(2,)``."""

    labels: np.ndarray
    tips: np.ndarray
    entry: np.ndarray


def _fill(canvas: np.ndarray, polygon: np.ndarray, value: int) -> None:
    # Pixel centres sit on integer coordinates in the project convention and in cv2's drawing, so no offset.
    pts = np.round(np.asarray(polygon, dtype=np.float64) * _SCALE).astype(np.int32)
    cv2.fillPoly(canvas, [pts.reshape(-1, 1, 2)], int(value), lineType=cv2.LINE_8, shift=_SHIFT)


def _quad(start: np.ndarray, end: np.ndarray, width_start: float, width_end: float) -> np.ndarray:
    axis = end - start
    axis = axis / max(np.linalg.norm(axis), 1e-9)
    normal = np.array([-axis[1], axis[0]])
    return np.array(
        [
            start + normal * width_start / 2,
            end + normal * width_end / 2,
            end - normal * width_end / 2,
            start - normal * width_start / 2,
        ]
    )


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def drawn_instrument(
    size: tuple[int, int] = (320, 256),
    pivot: tuple[float, float] | None = None,
    shaft_angle: float = 0.0,
    shaft_width: float = 40.0,
    yaw: float = 0.0,
    opening: float = 0.6,
    draw_wrist: bool = True,
    draw_gripper: bool = True,
) -> DrawnInstrument:
    """Draw one instrument on an image of ``size = (W, H)``.

    ``pivot`` is the wrist pitch axis, where the shaft ends (default: the image centre); the shaft comes in from
    the direction ``shaft_angle + pi`` (radians, image axes: 0 points right, pi/2 down) and runs far past the
    border; the wrist and jaws point along ``shaft_angle``. ``yaw`` turns both jaws about the yaw pin and
    ``opening`` is the angle between them. The returned tips are the centres of the jaws' distal ends.
    """
    width, height = size
    labels = np.zeros((height, width), np.uint8)
    pitch = np.array(pivot if pivot is not None else (width / 2, height / 2), dtype=np.float64)
    axis = _unit(shaft_angle)
    w = float(shaft_width)
    far = pitch - axis * 4.0 * (width + height)  # the shaft starts well outside the image
    _fill(labels, _quad(far, pitch, w, w), Part.SHAFT)
    yaw_pin = pitch + axis * _WRIST_LENGTH * w * 0.8
    if draw_wrist:
        _fill(labels, _quad(pitch - axis * 0.1 * w, yaw_pin, _WRIST_WIDTH * w, _WRIST_WIDTH * w * 0.85), Part.WRIST)
    tips = np.full((2, 2), np.nan)
    if draw_gripper:
        hinge = np.round(yaw_pin * _SCALE).astype(np.int32)
        cv2.circle(labels, tuple(int(v) for v in hinge), int(round(_HINGE_RADIUS * w * _SCALE)), int(Part.GRIPPER),
                   thickness=-1, lineType=cv2.LINE_8, shift=_SHIFT)
        for k, sign in enumerate((+1.0, -1.0)):
            direction = _unit(shaft_angle + yaw + sign * opening / 2)
            tip = yaw_pin + direction * _JAW_LENGTH * w
            _fill(labels, _quad(yaw_pin, tip, _JAW_BASE_WIDTH * w, _JAW_TIP_WIDTH * w), Part.GRIPPER)
            tips[k] = tip
    entry = _border_entry(pitch, -axis, size)
    return DrawnInstrument(labels, tips, entry)


def _border_entry(start: np.ndarray, direction: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Where the ray from ``start`` along ``direction`` leaves the image ``[-0.5, W-0.5] x [-0.5, H-0.5]``."""
    t = ray_exit_distance(start, direction, size)
    return start.copy() if not np.isfinite(t) else start + direction * t


def compose_instruments(label_maps: list[np.ndarray], depth_order: list[int] | None = None) -> np.ndarray:
    """Lay single-instrument label maps ``(H, W)`` into one frame. ``depth_order`` lists the maps from the
    farthest to the nearest (default: as given), so a later one hides an earlier one where both have pixels."""
    if not label_maps:
        raise ValueError("compose_instruments needs at least one label map")
    order = list(range(len(label_maps))) if depth_order is None else list(depth_order)
    frame = np.zeros_like(np.asarray(label_maps[0], dtype=np.uint8))
    for index in order:
        layer = np.asarray(label_maps[index], dtype=np.uint8)
        frame = np.where(layer > 0, layer, frame)
    return frame


# ---------------------------------------------------------------------------------------------------------------
# Rendered scenes with several instruments (the simulator's renderer; needs an EGL context)


def pose_towards(pivot_px: tuple[float, float], depth_m: float, image_angle: float, tilt: float, roll: float,
                 camera) -> np.ndarray:
    """``cam_T_instrument`` (4, 4) that puts the wrist pitch axis on pixel ``pivot_px`` at depth ``depth_m`` with
    the shaft pointing (towards the tip) along ``image_angle`` in the image (radians, 0 = right, pi/2 = down),
    tipped by ``tilt`` radians away from the camera (0 = parallel to the image plane), rolled by ``roll``."""
    from tooltipnet.sim import kinematics as kin

    origin = camera.ray(np.array([pivot_px], np.float64))[0] * depth_m
    z_axis = np.array([np.cos(image_angle) * np.cos(tilt), np.sin(image_angle) * np.cos(tilt), np.sin(tilt)])
    helper = np.array([0.0, 0.0, 1.0]) if abs(z_axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x_axis = np.cross(helper, z_axis)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    rotation = np.stack([x_axis, y_axis, z_axis], axis=1) @ kin.rotation_about(np.array([0.0, 0.0, 1.0]), roll)
    return kin.transform(rotation, origin)


@dataclass
class InstrumentSpec:
    """Where one instrument goes in a rendered frame (see :func:`pose_towards`) and its joints ``(4,)``
    (roll, pitch, yaw, opening in radians)."""

    pivot_px: tuple[float, float]
    depth_m: float
    image_angle: float
    joints: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.6)
    tilt: float = 0.2
    roll: float = 0.0


def render_instruments(specs: list[InstrumentSpec], camera=None, renderer=None):
    """Render several instruments in one frame with the simulator's renderer (the depth test decides which one
    hides the other). Returns its :class:`tooltipnet.sim.render.RenderResult`: ``labels`` (H, W), ``instances``
    (H, W) with ids 1..K in the order of ``specs``, ``tips`` (K, 2, 2), ``tips_inside``, ``tips_occluded``."""
    from tooltipnet.sim.camera import PinholeCamera
    from tooltipnet.sim.instrument import builtin_lnd
    from tooltipnet.sim.render import PlacedInstrument, Scene, default_renderer

    camera = camera or PinholeCamera(600.0, 600.0, 319.5, 255.5, 640, 512)
    lnd = builtin_lnd()
    placed = [PlacedInstrument(lnd, np.asarray(s.joints, np.float64),
                               pose_towards(s.pivot_px, s.depth_m, s.image_angle, s.tilt, s.roll, camera),
                               instance_id=k + 1)
              for k, s in enumerate(specs)]
    return (renderer or default_renderer()).render(Scene(camera, placed))


def _segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Shortest distance between the 3D segments ``p0-p1`` and ``q0-q1``: minimise over ``s`` for the best ``t``
    and the four end clamps (exact, and safe for parallel or degenerate segments)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = float(d1 @ d1), float(d2 @ d2)

    def closest_on_q(point: np.ndarray) -> float:
        t = 0.0 if e <= 1e-18 else float(np.clip((point - q0) @ d2 / e, 0.0, 1.0))
        return float(np.linalg.norm(point - (q0 + t * d2)))

    candidates = [closest_on_q(p0), closest_on_q(p1)]
    if a > 1e-18:
        for q in (q0, q1):
            s = float(np.clip((q - p0) @ d1 / a, 0.0, 1.0))
            candidates.append(float(np.linalg.norm(p0 + s * d1 - q)))
        b, c, f = float(d1 @ d2), float(d1 @ r), float(d2 @ r)
        denom = a * e - b * b
        if denom > 1e-18 * a * e:  # not parallel: the interior critical point, if it lies inside both
            s, t = (b * f - c * e) / denom, (a * f - b * c) / denom
            if 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0:
                candidates.append(float(np.linalg.norm(r + s * d1 - t * d2)))
    return min(candidates)


def body_segments(placed) -> list[tuple[np.ndarray, np.ndarray]]:
    """A posed instrument (:class:`tooltipnet.sim.render.PlacedInstrument`) as 3D segments in the camera frame,
    metres: its shaft (from the root origin back along the shaft axis as far as the shaft meshes reach) and one
    segment from the root origin to each jaw tip."""
    inst = placed.instrument
    T = placed.cam_T_instrument
    origin = T[:3, 3]
    axis = T[:3, :3] @ (inst.shaft_axis / np.linalg.norm(inst.shaft_axis))
    tips = inst.tip_positions(placed.joints) @ T[:3, :3].T + origin
    return [(origin, origin - axis * inst.shaft_proximal_distance)] + [(origin, tip) for tip in tips]


def instruments_clear(a, b, clearance_m: float = 0.002) -> bool:
    """True when two posed instruments keep at least ``clearance_m`` between their bodies, each body taken as
    capsules of its shaft radius around :func:`body_segments` (a jaw counts as thick as the shaft: plausible
    scenes, not tight contact). Independent random poses often pass one instrument through the other, which no
    real view shows."""
    reach = a.instrument.shaft_radius + b.instrument.shaft_radius + clearance_m
    segments_a, segments_b = body_segments(a), body_segments(b)
    return all(_segment_distance(p0, p1, q0, q1) >= reach for p0, p1 in segments_a for q0, q1 in segments_b)


@dataclass
class PairFrame:
    """One frame of two simulated instruments: the camera, both posed instruments (instance ids 1 and 2), the
    frame's render, each instrument's render alone, and how many second poses were drawn again so far."""

    camera: PinholeCamera
    placed: list[PlacedInstrument]
    pair: RenderResult
    alone: list[RenderResult]
    redrawn: int


def clear_pair_frames(rng: np.random.Generator, config=None, renderer=None, independent: bool = False,
                      instrument=None):
    """Yield two-instrument frames without end: a camera, two poses from the one-instrument sampler, the second
    drawn again (up to 100 times, else a new camera) until the bodies keep 2 mm apart (:func:`instruments_clear`;
    ``independent=True`` keeps any pair), and only frames where each instrument, alone, shows a gripper and both
    tips on the image. The two-instrument benchmark and the mask-bound benchmark draw the same frames from the
    same seed. ``instrument``: both are this one (default: the built-in LND)."""
    from tooltipnet.labels import Part
    from tooltipnet.sim.camera import sample_camera
    from tooltipnet.sim.render import Scene, default_renderer
    from tooltipnet.sim.scene import SceneConfig, sample_placement

    config = config if config is not None else SceneConfig()
    renderer = renderer if renderer is not None else default_renderer()
    redrawn = 0
    while True:
        camera = sample_camera(rng, config.camera)
        placed = [sample_placement(rng, camera, config, instrument, instance_id=k + 1) for k in range(2)]
        if not independent:
            for _ in range(100):
                if instruments_clear(placed[0], placed[1]):
                    break
                redrawn += 1
                placed[1] = sample_placement(rng, camera, config, instrument, instance_id=2)
            else:
                continue  # no clear second pose in this camera: draw another camera
        pair = renderer.render(Scene(camera, placed))
        alone = [renderer.render(Scene(camera, [p])) for p in placed]
        if all((a.labels == Part.GRIPPER).sum() >= config.min_gripper_pixels and a.tips_inside[0].all()
               for a in alone):
            yield PairFrame(camera, placed, pair, alone, redrawn)


def carry_instance_ids(instances: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """A rendered instance map ``(H, W)`` carried onto ``labels`` of the same frame after flaws: each labelled
    pixel takes the id of the nearest pixel the renderer gave an instrument (the flaws move the outline, and a
    per-object mask, as SAM 2 prompted once per instrument gives it, follows the flawed outline)."""
    from scipy import ndimage

    rendered = np.asarray(instances)
    if not rendered.any():
        return np.zeros(labels.shape, rendered.dtype)
    _, (rows, cols) = ndimage.distance_transform_edt(rendered == 0, return_indices=True)
    return np.where(np.asarray(labels) > 0, rendered[rows, cols], 0).astype(rendered.dtype)
