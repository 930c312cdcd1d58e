"""Simulated stereo pairs: one posed instrument seen by a left and a right pinhole camera, with known 3D tips.

The rig follows OpenCV's convention (as :mod:`tooltipnet.downstream.calibration`): ``X_right = R X_left + T``. A
da Vinci endoscope has two parallel-ish cameras about 4-5 mm apart; :func:`endoscope_rig` builds one with the
right camera ``baseline`` to the right of the left one (``T = (-b, 0, 0)``) and an optional toe-in (the two optical
axes turned towards each other). The renderer has no lens distortion, so the simulated calibration has none.
Lengths: metres inside the simulator, millimetres in the :class:`StereoCalibration` it hands to the downstream code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tooltipnet.downstream.calibration import StereoCalibration
from tooltipnet.errors import InputError
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import Instrument, builtin_lnd
from tooltipnet.sim.render import PlacedInstrument, Renderer, RenderResult, Scene, default_renderer
from tooltipnet.sim.scene import SceneConfig, sample_placement
from tooltipnet.sim.sequences import default_camera


@dataclass(frozen=True)
class StereoRig:
    """Left and right cameras and the left-to-right pose (R (3, 3), T (3,) metres)."""

    left: PinholeCamera
    right: PinholeCamera
    R: np.ndarray
    T: np.ndarray

    @property
    def right_T_left(self) -> np.ndarray:
        return kin.transform(self.R, self.T)

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))

    def calibration(self) -> StereoCalibration:
        """The rig as a calibration in millimetres, no distortion."""
        return StereoCalibration(self.left.K, np.zeros(5), self.right.K, np.zeros(5), self.R, self.T * 1000.0,
                                 self.left.size, "simulated rig")


def endoscope_rig(baseline: float = 0.0045, toe_in_deg: float = 0.0, camera: PinholeCamera | None = None,
                  right_camera: PinholeCamera | None = None) -> StereoRig:
    """A stereo endoscope: ``baseline`` (m) between the optical centres along x; each camera turned by half the
    ``toe_in_deg`` about y towards the other. Both cameras use ``camera`` unless ``right_camera`` is given."""
    if not baseline > 0:
        raise InputError(f"stereo rig: baseline must be positive, got {baseline}")
    left = camera or default_camera()
    right = right_camera or left
    half = np.deg2rad(toe_in_deg) / 2
    # Left camera turned by +half about y (towards +x, the right camera), right camera by -half.
    world_R_left = kin.rotation_about(np.array([0.0, 1.0, 0.0]), half)
    world_R_right = kin.rotation_about(np.array([0.0, 1.0, 0.0]), -half)
    centre_right = np.array([baseline, 0.0, 0.0])
    r = world_R_right.T @ world_R_left
    t = -world_R_right.T @ centre_right
    return StereoRig(left, right, r, t)


@dataclass
class StereoSample:
    """One stereo pair: masks (H, W) per view, tips (2, 2) px per view, ``tips_3d`` (2, 3) mm in the left frame,
    flags (2,) per view."""

    left_labels: np.ndarray
    right_labels: np.ndarray
    left_tips: np.ndarray
    right_tips: np.ndarray
    tips_3d_mm: np.ndarray
    left_inside: np.ndarray
    right_inside: np.ndarray
    left_occluded: np.ndarray
    right_occluded: np.ndarray
    placed: PlacedInstrument


#: Where the stereo samplers pose instruments by default: tips 4-12 cm from the endoscope, away from the border, so
#: that both views see them.
STEREO_SCENE = SceneConfig(tip_distance=(0.04, 0.12), border_rate=0.0, inner_margin=0.15)


def render_stereo(rig: StereoRig, placed: PlacedInstrument | list[PlacedInstrument], renderer: Renderer | None = None
                  ) -> tuple[RenderResult, RenderResult]:
    """Render a placement, or several (poses in the left camera frame), in both views."""
    renderer = renderer or default_renderer()
    placed = [placed] if isinstance(placed, PlacedInstrument) else list(placed)
    left = renderer.render(Scene(rig.left, placed))
    right_placed = [PlacedInstrument(p.instrument, p.joints, rig.right_T_left @ p.cam_T_instrument, p.instance_id)
                    for p in placed]
    right = renderer.render(Scene(rig.right, right_placed))
    return left, right


def sample_stereo(rng: np.random.Generator, rig: StereoRig, config: SceneConfig | None = None,
                  instrument: Instrument | None = None, renderer: Renderer | None = None,
                  min_gripper_pixels: int = 40, max_tries: int = 100) -> StereoSample:
    """Draw a pose in front of the left camera whose tips both views see, and render the pair."""
    from tooltipnet.labels import Part

    config = config or STEREO_SCENE
    instrument = instrument or builtin_lnd()
    for _ in range(max_tries):
        placed = sample_placement(rng, rig.left, config, instrument)
        left, right = render_stereo(rig, placed, renderer)
        enough = all(int(np.count_nonzero(r.labels == Part.GRIPPER)) >= min_gripper_pixels for r in (left, right))
        if enough and left.tips_inside.all() and right.tips_inside.all():
            return StereoSample(left.labels, right.labels, left.tips[0], right.tips[0], left.tips_3d[0] * 1000.0,
                                left.tips_inside[0], right.tips_inside[0], left.tips_occluded[0],
                                right.tips_occluded[0], placed)
    raise InputError(f"stereo sampler: no pose with both tips in both views in {max_tries} tries")


@dataclass
class StereoInstruments:
    """Several instruments in one stereo pair: each view's render (``labels``, ``instances`` with ids 1..K in the
    order of ``placed``, ``tips`` (K, 2, 2) px), and ``tips_3d_mm`` (K, 2, 3) in the left camera frame."""

    left: RenderResult
    right: RenderResult
    tips_3d_mm: np.ndarray
    placed: list[PlacedInstrument]


def sample_stereo_instruments(rng: np.random.Generator, rig: StereoRig, count: int = 2,
                              config: SceneConfig | None = None, instrument: Instrument | None = None,
                              renderer: Renderer | None = None, min_gripper_pixels: int = 40,
                              max_tries: int = 200) -> StereoInstruments:
    """Draw ``count`` poses in front of the left camera whose bodies keep 2 mm apart
    (:func:`tooltipnet.sim.multi.instruments_clear`) and whose tips, and a gripper of at least
    ``min_gripper_pixels`` each, both views see; render the pair."""
    from tooltipnet.labels import Part
    from tooltipnet.sim.multi import instruments_clear

    config = config or STEREO_SCENE
    instrument = instrument or builtin_lnd()
    for _ in range(max_tries):
        placed = [sample_placement(rng, rig.left, config, instrument, instance_id=k + 1) for k in range(count)]
        if not all(instruments_clear(a, b) for i, a in enumerate(placed) for b in placed[i + 1:]):
            continue
        left, right = render_stereo(rig, placed, renderer)
        grippers = [int(np.count_nonzero((r.labels == Part.GRIPPER) & (r.instances == k + 1)))
                    for r in (left, right) for k in range(count)]
        if min(grippers) >= min_gripper_pixels and left.tips_inside.all() and right.tips_inside.all():
            return StereoInstruments(left, right, left.tips_3d * 1000.0, placed)
    raise InputError(f"stereo sampler: no {count} clear poses with every tip in both views in {max_tries} tries")
