"""Touches found in a stereo video, and the camera-to-ultrasound registration built on them.

    python benchmarks/bench_touches.py [--sequences 12] [--frames 540] [--touches 8] [--seed 6]
        [--radius auto|MM ...] [--min-frames 15 ...] [--save DET.npz | --load DET.npz]

Each sequence is ``simulate-sequence --touches``'s motion (30 fps; the instrument stops and holds 0.6-1.2 s, eight
times, with a 0.05 mm tremor) seen by a simulated stereo endoscope (``tooltipnet.sim.stereo.endoscope_rig``, 4.5 mm
baseline, f = 800 px). Both views go through a detector, each frame's tips are triangulated
(``triangulate_tips``), and :func:`tooltipnet.downstream.touches.find_touches` looks for the holds in the 3D
trajectory, as ``tooltipnet triangulate`` then ``tooltipnet touches`` do. Three detectors: the true tips with
1 px of noise in each view and frame, the bundled ToolTipNet, and the same with each view's hidden jaws put back
(``fill_hidden_tips``, as ``triangulate --fill-hidden``).

A found touch meets the true hold it overlaps most, if it covers half of it or more (each hold met once). Printed
per detector: the share of true holds found, the touches found that meet none, the share of sequences whose touches
pair one to one with the holds in order (what ``--targets`` needs), the 3D error of each found touch against the
true grasp point's median over its hold, and the registration: each sequence's touches are registered to
"ultrasound" points (the true positions moved by a random rigid transform, plus 0.5 mm of isotropic noise), and the
true TRE is taken 10 mm beside the touches' centroid, as in ``bench_downstream.py``'s chain, with ``tooltipnet
register``'s default MAD outlier flags. Beside it, on the same sequences and ultrasound draws, the registration
from one frame in the middle of each true hold (a person picking the frames by hand), and from the true positions
(the floor the ultrasound noise sets).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from tooltipnet.downstream.hidden_tips import fill_hidden_tips
from tooltipnet.downstream.motion import grasp_point
from tooltipnet.downstream.registration import RigidTransform, register_points
from tooltipnet.downstream.stereo import triangulate_tips
from tooltipnet.downstream.touches import DEFAULT_MAX_MISSING, DEFAULT_MIN_FRAMES, auto_radius, find_touches
from tooltipnet.sim.sequences import SequenceConfig, default_camera, plan_sequence
from tooltipnet.sim.stereo import endoscope_rig, render_stereo

US_SIGMA_MM = 0.5
DETECTORS = ("true tips + 1 px", "ToolTipNet", "ToolTipNet, hidden tips filled", "ToolTipNet, filled at the frames' pace")


def simulate(args) -> dict:
    """Render and detect every sequence: per sequence the true 3D tips (F, 2, 3) mm, the true holds (T, 2), and
    the triangulated tips (F, 2, 3) of each detector."""
    from tooltipnet.models.detector import TipDetector

    rng = np.random.default_rng(args.seed)
    rig = endoscope_rig(0.0045, camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    config = SequenceConfig(n_frames=args.frames, touches=args.touches)
    detector = TipDetector.pretrained()
    out = {"true": [], "holds": [], **{d: [] for d in DETECTORS}}
    start = time.perf_counter()
    for s in range(args.sequences):
        plan = plan_sequence(rng, config, rig.left)
        views = {"left": [], "right": []}
        true2d = {"left": [], "right": []}
        true3d = []
        for k in range(args.frames):
            left, right = render_stereo(rig, plan.placed(k))
            for side, view in (("left", left), ("right", right)):
                views[side].append(view.labels)
                true2d[side].append(view.tips[0])
            true3d.append(left.tips_3d[0] * 1000.0)
        frames = np.arange(args.frames)
        detected = {side: np.array([p.tips for p in detector.predict_batch(masks, batch_size=16)])
                    for side, masks in views.items()}
        tips2d = {
            DETECTORS[0]: {side: np.array(t) + rng.normal(0, 1.0, np.shape(t)) for side, t in true2d.items()},
            DETECTORS[1]: detected,
            DETECTORS[2]: {side: fill_hidden_tips(frames, t).tips for side, t in detected.items()},
            DETECTORS[3]: {side: fill_hidden_tips(frames, t, pace="frames").tips for side, t in detected.items()},
        }
        for name, sides in tips2d.items():
            out[name].append(np.array([triangulate_tips(calib, lt, rt).points
                                       for lt, rt in zip(sides["left"], sides["right"])]))
        out["true"].append(np.array(true3d))
        out["holds"].append(plan.touches)
        print(f"sequence {s}: {len(plan.touches)} holds, {time.perf_counter() - start:.0f} s", flush=True)
    return out


def match(found, holds: np.ndarray) -> list[int | None]:
    """For each true hold, the index of the found touch that meets it (module docstring), or None."""
    pairs = []
    for t, touch in enumerate(found):
        for h, (first, last) in enumerate(holds):
            overlap = min(touch.last, last) - max(touch.first, first) + 1
            if overlap >= 0.5 * (last - first + 1):
                pairs.append((overlap, h, t))
    met: list[int | None] = [None] * len(holds)
    used = set()
    for overlap, h, t in sorted(pairs, reverse=True):
        if met[h] is None and t not in used:
            met[h] = t
            used.add(t)
    return met


def registration_tre(rng: np.random.Generator, camera_points: np.ndarray, true_points: np.ndarray) -> float:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    truth = RigidTransform(q * np.sign(np.linalg.det(q)), rng.uniform(-100, 100, 3))
    us = truth.apply(true_points) + rng.normal(0, US_SIGMA_MM, true_points.shape)
    result = register_points(camera_points, us)  # as `tooltipnet register` runs by default: MAD outlier flags
    probe = true_points.mean(axis=0) + np.array([10.0, 0.0, 0.0])
    return float(np.linalg.norm(result.transform.apply(probe) - truth.apply(probe)))


def score(data: dict, radius: str, min_frames: int, seed: int) -> None:
    n = len(data["true"])
    rows = []
    floor = []
    for name in DETECTORS:
        found_share, extra, errors, radii = [], 0, [], []
        tres, by_hand = [], []  # over the sequences paired one to one
        for s in range(n):
            true, holds, points = data["true"][s], data["holds"][s], data[name][s]
            frames = np.arange(len(true))
            r = auto_radius(points, "mm") if radius == "auto" else float(radius)
            radii.append(r)
            touches = find_touches(frames, points, r, min_frames, DEFAULT_MAX_MISSING)
            met = match(touches, holds)
            found_share.append(np.mean([m is not None for m in met]))
            extra += len(touches) - sum(m is not None for m in met)
            true_pos = np.array([np.median(grasp_point(true[a:b + 1]), axis=0) for a, b in holds])
            errors += [np.linalg.norm(touches[m].position - true_pos[h]) for h, m in enumerate(met) if m is not None]
            if name == DETECTORS[0]:
                floor.append(registration_tre(np.random.default_rng(seed + 100 + s), true_pos, true_pos))
            if len(touches) == len(holds) and met == list(range(len(holds))):
                # The same ultrasound draw for every detector and for the frames picked by hand.
                tres.append(registration_tre(np.random.default_rng(seed + 100 + s),
                                             np.array([t.position for t in touches]), true_pos))
                middle = grasp_point(points[[(a + b) // 2 for a, b in holds]])
                ok = np.isfinite(middle).all(axis=1)
                by_hand.append(registration_tre(np.random.default_rng(seed + 100 + s), middle[ok], true_pos[ok]))
        errors = np.array(errors)
        rms = (lambda v: float(np.sqrt(np.mean(np.square(v)))) if v else float("nan"))  # noqa: E731
        label = f"{name} (radius {np.min(radii):.2f}-{np.max(radii):.2f} mm)" if radius == "auto" else name
        rows.append((label, np.mean(found_share), extra / n, len(tres) / n, np.median(errors), np.mean(errors),
                     np.mean(errors < 2.0), rms(tres), rms(by_hand)))
    print(f"\n{n} sequences, {sum(len(h) for h in data['holds'])} holds; radius {radius}, at least {min_frames} "
          f"frames; ultrasound noise {US_SIGMA_MM} mm; registration with `register`'s MAD outlier flags\n")
    print("| detector | holds found | other touches per sequence | sequences paired one to one | touch 3D error "
          "median mm | mean | within 2 mm | TRE mm (RMS), the touches found | the middle frame of each true hold "
          "(by hand) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, found, extra, paired, med, mean, within, tre, hand in rows:
        print(f"| {label} | {found:.3f} | {extra:.2f} | {paired:.3f} | {med:.2f} | {mean:.2f} | {within:.3f} | "
              f"{tre:.2f} | {hand:.2f} |")
    print(f"\nTRE from the true positions (the ultrasound noise alone), every sequence: {rms(floor):.2f} mm. The TRE "
          f"columns are over each detector's sequences paired one to one.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=12)
    parser.add_argument("--frames", type=int, default=540)
    parser.add_argument("--touches", type=int, default=8)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--radius", nargs="+", default=["auto"], help="mm, or auto (touches' default)")
    parser.add_argument("--min-frames", type=int, nargs="+", default=[DEFAULT_MIN_FRAMES])
    parser.add_argument("--save", default=None, help="keep the detections here (.npz) to score them again")
    parser.add_argument("--load", default=None, help="score the detections of an earlier --save")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    if args.load:
        with np.load(args.load, allow_pickle=False) as z:
            n = int(z["n"])
            data = {key: [z[f"{key}_{s}"] for s in range(n)] for key in ("true", "holds", *DETECTORS)}
    else:
        data = simulate(args)
        if args.save:
            np.savez_compressed(args.save, n=len(data["true"]), **{f"{key}_{s}": v for key in data
                                                                  for s, v in enumerate(data[key])})
    for min_frames in args.min_frames:
        for radius in args.radius:
            score(data, radius, min_frames, args.seed)


if __name__ == "__main__":
    main()
