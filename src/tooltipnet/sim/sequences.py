"""Smooth simulated sequences: the instrument moves and articulates over time, with ground-truth tips per frame.

Built on the simulator's public pieces (:func:`tooltipnet.sim.scene.sample_placement` for an admissible start pose,
:class:`tooltipnet.sim.render.Renderer` for the masks). Each of the four joints and six pose coordinates follows a
sum of a few sinusoids with random periods and phases (smooth, bounded, no jerk at the ends, like the periodic
articulation trajectories SurgPose drove its robot with). The pose wanders about the start pose: a rotation about
the tips' midpoint (so the tips stay in view) and a translation. Joints are clipped to the instrument's limits, the
jaw opening to ``[opening_min, opening_max]``.

With ``touches`` the motion also stops now and then and holds, as a tip pressed on tissue does
(:func:`touch_schedule`), for ``tooltipnet touches`` to find.

Shapes: F frames; ``tips`` (F, 2, 2) px (jaw 1, jaw 2), ``tips_3d`` (F, 2, 3) metres in the camera frame,
``labels``/``jaws`` (F, H, W) uint8.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import Instrument, builtin_lnd
from tooltipnet.sim.render import PlacedInstrument, Renderer, Scene, default_renderer
from tooltipnet.sim.scene import SceneConfig, sample_placement


@dataclass(frozen=True)
class SequenceConfig:
    """Motion knobs. Angles in radians, lengths in metres, periods in seconds."""

    n_frames: int = 90
    fps: float = 30.0
    #: Peak excursion of each joint about its start value: roll, pitch, yaw; the opening moves between bounds.
    joint_amplitude: tuple[float, float, float] = (0.6, 0.5, 0.5)
    opening_min: float = 0.05
    opening_max: float = 1.0
    #: Peak rotation of the whole instrument about the tips' midpoint, and peak translation.
    rotation_amplitude: float = 0.25
    translation_amplitude: float = 0.008
    #: Sinusoid periods are drawn from this range; each coordinate sums ``harmonics`` of them.
    period: tuple[float, float] = (1.5, 6.0)
    harmonics: int = 3
    #: Start pose: drawn by the scene sampler with these tip distances (m).
    tip_distance: tuple[float, float] = (0.05, 0.10)
    #: Touches, as when the tip is pressed on tissue to register an ultrasound: the motion slows to a stop, holds
    #: for a duration drawn from ``touch_seconds`` (only a tremor of ``touch_tremor`` metres moves the
    #: instrument) and sets off again, easing in and out over ``touch_ramp_seconds``. The touches are spread over
    #: the sequence with at least ``touch_gap_seconds`` of motion between them.
    touches: int = 0
    touch_seconds: tuple[float, float] = (0.6, 1.2)
    touch_gap_seconds: float = 0.8
    touch_ramp_seconds: float = 0.2
    touch_tremor: float = 0.00005

    def __post_init__(self) -> None:
        if self.n_frames < 1 or not self.fps > 0:
            raise InputError(f"sequence: n_frames must be >= 1 and fps > 0, got {self.n_frames}, {self.fps}")
        if not 0 < self.period[0] <= self.period[1]:
            raise InputError(f"sequence: period range {self.period} must be positive and increasing")
        if not 0 <= self.opening_min <= self.opening_max:
            raise InputError(f"sequence: opening range [{self.opening_min}, {self.opening_max}] is empty")
        if self.touches < 0 or not 0 < self.touch_seconds[0] <= self.touch_seconds[1]:
            raise InputError(f"sequence: touches must be >= 0 and touch_seconds a positive range, got "
                             f"{self.touches}, {self.touch_seconds}")
        needed = self.touches * self.touch_seconds[1] + (self.touches + 1) * self.touch_gap_seconds
        if self.touches and self.n_frames < needed * self.fps:
            raise InputError(f"sequence: {self.touches} touches of up to {self.touch_seconds[1]:g} s with "
                             f"{self.touch_gap_seconds:g} s of motion around each need {int(np.ceil(needed * self.fps))}"
                             f" frames at {self.fps:g} fps, not {self.n_frames}")

    def to_dict(self) -> dict:
        return asdict(self)


def default_camera(width: int = 640, height: int = 512, focal: float = 800.0) -> PinholeCamera:
    """A centred pinhole camera, focal length in pixels."""
    return PinholeCamera(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def smooth_signal(rng: np.random.Generator, times: np.ndarray, period: tuple[float, float], harmonics: int
                  ) -> np.ndarray:
    """A smooth random signal on ``times`` (F,) with peak magnitude at most 1: a sum of sinusoids with periods
    drawn log-uniform in ``period`` and random phases and weights, normalised by the sum of the weights."""
    periods = np.exp(rng.uniform(np.log(period[0]), np.log(period[1]), harmonics))
    phases = rng.uniform(0, 2 * np.pi, harmonics)
    weights = rng.uniform(0.3, 1.0, harmonics)
    signal = sum(w * np.sin(2 * np.pi * times / p + ph) for w, p, ph in zip(weights, periods, phases))
    return signal / weights.sum()


def touch_schedule(rng: np.random.Generator, config: SequenceConfig) -> tuple[np.ndarray, np.ndarray]:
    """The motion's own time at each frame ``(F,)`` seconds, which stands still through a touch, and the touches'
    frame spans ``(T, 2)`` int, ``[first, last]`` inclusive (:class:`SequenceConfig`)."""
    n, fps = config.n_frames, config.fps
    if config.touches == 0:
        return np.arange(n) / fps, np.zeros((0, 2), int)
    lengths = np.maximum(np.round(rng.uniform(*config.touch_seconds, config.touches) * fps).astype(int), 1)
    gap = int(np.ceil(config.touch_gap_seconds * fps))
    spare = n - lengths.sum() - (config.touches + 1) * gap
    gaps = gap + np.floor(rng.dirichlet(np.ones(config.touches + 1)) * spare).astype(int)
    starts = gaps[:-1].cumsum() + np.concatenate([[0], lengths[:-1].cumsum()])
    spans = np.stack([starts, starts + lengths - 1], axis=1)
    pace = np.ones(n)  # the motion's speed, a share of its own
    ramp = max(int(round(config.touch_ramp_seconds * fps)), 1)
    eased = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, ramp + 1) / (ramp + 1))  # from nearly 0 up to nearly 1
    for first, last in spans:
        pace[first:last + 1] = 0.0
        before = np.arange(first - ramp, first)
        after = np.arange(last + 1, last + 1 + ramp)
        pace[before[before >= 0]] = np.minimum(pace[before[before >= 0]], eased[::-1][before >= 0])
        pace[after[after < n]] = np.minimum(pace[after[after < n]], eased[after < n])
    times = np.concatenate([[0.0], np.cumsum(pace[1:])]) / fps
    return times, spans


@dataclass
class SequencePlan:
    """The motion, before rendering: joints (F, 4) and poses ``cam_T_instrument`` (F, 4, 4) metres; ``touches``
    (T, 2) the frame spans ``[first, last]`` through which the instrument holds still (:func:`touch_schedule`)."""

    camera: PinholeCamera
    instrument: Instrument
    joints: np.ndarray
    poses: np.ndarray
    fps: float
    touches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))

    def placed(self, k: int, instance_id: int = 1) -> PlacedInstrument:
        return PlacedInstrument(self.instrument, self.joints[k], self.poses[k], instance_id)


def _rotation_vector(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    return np.eye(3) if angle == 0 else kin.rotation_about(v / angle, angle)


def plan_sequence(rng: np.random.Generator, config: SequenceConfig = SequenceConfig(),
                  camera: PinholeCamera | None = None, instrument: Instrument | None = None) -> SequencePlan:
    """Draw a start pose and smooth joint and pose trajectories around it."""
    camera = camera or default_camera()
    instrument = instrument or builtin_lnd()
    scene_config = SceneConfig(tip_distance=config.tip_distance, border_rate=0.0, along_shaft_rate=0.0,
                               inner_margin=0.25)
    start = sample_placement(rng, camera, scene_config, instrument)
    times, touches = touch_schedule(rng, config)  # draws nothing without touches: the sequences of before
    sig = lambda: smooth_signal(rng, times, config.period, config.harmonics)  # noqa: E731
    limits = instrument.limits
    joints = np.empty((config.n_frames, 4))
    for j in range(3):
        joints[:, j] = start.joints[j] + config.joint_amplitude[j] * sig()
    mid, half = (config.opening_max + config.opening_min) / 2, (config.opening_max - config.opening_min) / 2
    joints[:, 3] = mid + half * sig()
    joints = np.clip(joints, limits.lower, limits.upper)
    pivot = start.tips_in_camera().mean(axis=0)
    rot = np.stack([config.rotation_amplitude * sig() for _ in range(3)], axis=1)
    trans = np.stack([config.translation_amplitude * sig() for _ in range(3)], axis=1)
    if len(touches):
        # A hand on the master console does not hold a tool perfectly still: a small tremor at about 9 Hz.
        still = np.zeros(config.n_frames, bool)
        for first, last in touches:
            still[first:last + 1] = True
        direction = rng.normal(size=3)
        wobble = np.sin(2 * np.pi * 9.0 * np.arange(config.n_frames) / config.fps + rng.uniform(0, 2 * np.pi))
        trans = trans + np.where(still, wobble, 0.0)[:, None] * (config.touch_tremor * direction
                                                                 / np.linalg.norm(direction))
    poses = np.empty((config.n_frames, 4, 4))
    for k in range(config.n_frames):
        r = _rotation_vector(rot[k])
        about_pivot = kin.transform(r, pivot - r @ pivot + trans[k])
        poses[k] = about_pivot @ start.cam_T_instrument
    return SequencePlan(camera, instrument, joints, poses, config.fps, touches)


@dataclass
class SimSequence:
    """A rendered sequence with its ground truth (see the module docstring for shapes)."""

    camera: PinholeCamera
    fps: float
    labels: np.ndarray
    jaws: np.ndarray
    tips: np.ndarray
    tips_3d: np.ndarray
    tips_inside: np.ndarray
    tips_occluded: np.ndarray
    joints: np.ndarray
    poses: np.ndarray
    meta: dict = field(default_factory=dict)
    touches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))

    def __len__(self) -> int:
        return len(self.labels)

    def frames(self):
        """``(frame number, labels)`` pairs, what :func:`tooltipnet.downstream.tracking.track_masks` takes."""
        return ((k, self.labels[k]) for k in range(len(self)))


def render_plan(plan: SequencePlan, renderer: Renderer | None = None, progress: bool = False) -> SimSequence:
    from tqdm import tqdm

    renderer = renderer or default_renderer()
    n = len(plan.joints)
    h, w = plan.camera.height, plan.camera.width
    labels, jaws = np.zeros((n, h, w), np.uint8), np.zeros((n, h, w), np.uint8)
    tips, tips_3d = np.zeros((n, 2, 2)), np.zeros((n, 2, 3))
    inside, occluded = np.zeros((n, 2), bool), np.zeros((n, 2), bool)
    for k in tqdm(range(n), desc="render", unit="frame", disable=not progress):
        res = renderer.render(Scene(plan.camera, [plan.placed(k)]))
        labels[k], jaws[k] = res.labels, res.jaws
        tips[k], tips_3d[k] = res.tips[0], res.tips_3d[0]
        inside[k], occluded[k] = res.tips_inside[0], res.tips_occluded[0]
    return SimSequence(plan.camera, plan.fps, labels, jaws, tips, tips_3d, inside, occluded, plan.joints,
                       plan.poses, {"camera": plan.camera.to_dict(), "instrument": plan.instrument.name},
                       plan.touches)


def render_sequence(rng: np.random.Generator, config: SequenceConfig = SequenceConfig(),
                    camera: PinholeCamera | None = None, instrument: Instrument | None = None,
                    renderer: Renderer | None = None, progress: bool = False) -> SimSequence:
    """Plan and render one smooth sequence."""
    seq = render_plan(plan_sequence(rng, config, camera, instrument), renderer, progress)
    seq.meta["config"] = config.to_dict()
    return seq


@dataclass
class PairSequence:
    """Two instruments moving in one view (SurgPose's PSM1 and PSM3): ``labels`` and ``instances`` (F, H, W) uint8,
    the instance map holding 1 and 2; ``tips`` (F, 2, 2, 2) px and ``tips_inside`` / ``tips_occluded`` (F, 2, 2),
    indexed frame, instrument, jaw; ``alone`` the two one-instrument sequences, each instrument rendered without
    the other (what its tracker would meet alone)."""

    camera: PinholeCamera
    fps: float
    labels: np.ndarray
    instances: np.ndarray
    tips: np.ndarray
    tips_inside: np.ndarray
    tips_occluded: np.ndarray
    alone: tuple[SimSequence, SimSequence]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.labels)

    def frames(self):
        """``(frame number, labels)`` pairs, what :func:`tooltipnet.downstream.tracking.track_masks` takes."""
        return ((k, self.labels[k]) for k in range(len(self)))


def render_pair_sequence(rng: np.random.Generator, config: SequenceConfig = SequenceConfig(),
                         camera: PinholeCamera | None = None, instrument: Instrument | None = None,
                         renderer: Renderer | None = None, progress: bool = False, tries: int = 200,
                         clearance_m: float = 0.002) -> PairSequence:
    """Plan two smooth sequences in one camera, the second drawn again (up to ``tries`` times) until the two bodies
    keep ``clearance_m`` apart in every frame (:func:`tooltipnet.sim.multi.instruments_clear`), and render them
    together and each alone. Both start poses come from the one-instrument sampler, so the two sets of tips wander
    about the middle of the image and the instruments cross and hide each other often."""
    from tqdm import tqdm

    from tooltipnet.sim.multi import instruments_clear

    camera = camera or default_camera()
    renderer = renderer or default_renderer()
    first = plan_sequence(rng, config, camera, instrument)
    for _ in range(tries):
        second = plan_sequence(rng, config, camera, instrument)
        if all(instruments_clear(first.placed(k), second.placed(k, 2), clearance_m) for k in range(len(first.joints))):
            break
    else:
        raise TooltipnetError(f"no second instrument kept {clearance_m * 1e3:g} mm from the first through all "
                              f"{config.n_frames} frames in {tries} tries")
    n, (w, h) = config.n_frames, camera.size
    labels, instances = np.zeros((n, h, w), np.uint8), np.zeros((n, h, w), np.uint8)
    tips = np.zeros((n, 2, 2, 2))
    inside, occluded = np.zeros((n, 2, 2), bool), np.zeros((n, 2, 2), bool)
    for k in tqdm(range(n), desc="render", unit="frame", disable=not progress):
        res = renderer.render(Scene(camera, [first.placed(k), second.placed(k, 2)]))
        labels[k], instances[k] = res.labels, res.instances
        tips[k], inside[k], occluded[k] = res.tips, res.tips_inside, res.tips_occluded
    alone = (render_plan(first, renderer), render_plan(second, renderer))
    meta = {"camera": camera.to_dict(), "instrument": first.instrument.name, "config": config.to_dict()}
    return PairSequence(camera, config.fps, labels, instances, tips, inside, occluded, alone, meta)


def write_sequence(out_dir: str | Path, seq: SimSequence) -> Path:
    """Write ``masks/NNNNNN.png`` (part labels), ``ground_truth.csv`` (frame, tip, x, y, X/Y/Z metres, inside,
    occluded) and ``sequence.json`` (camera, fps, joints, poses), each atomically."""
    import csv
    import io
    import json

    from tooltipnet.io.atomic import write_text_atomic
    from tooltipnet.io.masks import write_mask

    out = Path(out_dir)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for k in range(len(seq)):
        write_mask(out / "masks" / f"{k:06d}.png", seq.labels[k])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["frame", "tip", "x", "y", "X_m", "Y_m", "Z_m", "inside", "occluded"])
    for k in range(len(seq)):
        for t in range(2):
            writer.writerow([k, t + 1, f"{seq.tips[k, t, 0]:.4f}", f"{seq.tips[k, t, 1]:.4f}",
                             *(f"{v:.7f}" for v in seq.tips_3d[k, t]), int(seq.tips_inside[k, t]),
                             int(seq.tips_occluded[k, t])])
    write_text_atomic(out / "ground_truth.csv", buf.getvalue())
    meta = dict(seq.meta, fps=seq.fps, joints=np.round(seq.joints, 9).tolist(),
                cam_T_instrument=np.round(seq.poses, 9).tolist())
    if len(seq.touches):
        meta["touches"] = np.asarray(seq.touches).tolist()  # [first, last] frame of each
    write_text_atomic(out / "sequence.json", json.dumps(meta, indent=1) + "\n")
    return out


#: The SurgPose arm each instrument of a pair sequence is written as (``keypoints.yaml``).
PAIR_ARMS = ("PSM1", "PSM3")


def write_pair_sequence(out_dir: str | Path, seq: PairSequence) -> Path:
    """Write a two-instrument sequence: ``masks/NNNNNN.png`` (part labels), ``instances/NNNNNN.png`` (1 and 2, the
    instance map ``track --instances`` and ``instruments --instances`` take), ``keypoints.yaml`` (SurgPose, the
    first instrument as PSM1 and the second as PSM3; a tip off the image is not labelled, as an annotator could
    not), ``ground_truth.csv`` (frame, instrument, tip, x, y, inside, occluded; every tip) and ``sequence.json``
    (camera, fps, motion config), each atomically."""
    import csv
    import io
    import json

    from tooltipnet.io.atomic import write_text_atomic
    from tooltipnet.io.keypoints import Keypoints, write_surgpose_arms
    from tooltipnet.io.masks import write_instance_map, write_mask

    out = Path(out_dir)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    (out / "instances").mkdir(parents=True, exist_ok=True)
    names = [f"{k:06d}" for k in range(len(seq))]
    for k, name in enumerate(names):
        write_mask(out / "masks" / f"{name}.png", seq.labels[k])
        write_instance_map(out / "instances" / f"{name}.png", seq.instances[k])
    labelled = np.where(seq.tips_inside[..., None], seq.tips, np.nan)
    write_surgpose_arms(out / "keypoints.yaml", {arm: Keypoints(names, labelled[:, i])
                                                 for i, arm in enumerate(PAIR_ARMS)})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["frame", "instrument", "tip", "x", "y", "inside", "occluded"])
    for k in range(len(seq)):
        for i in range(2):
            for t in range(2):
                writer.writerow([k, i + 1, t + 1, f"{seq.tips[k, i, t, 0]:.4f}", f"{seq.tips[k, i, t, 1]:.4f}",
                                 int(seq.tips_inside[k, i, t]), int(seq.tips_occluded[k, i, t])])
    write_text_atomic(out / "ground_truth.csv", buf.getvalue())
    write_text_atomic(out / "sequence.json", json.dumps(dict(seq.meta, fps=seq.fps, arms=list(PAIR_ARMS)),
                                                        indent=1) + "\n")
    return out
