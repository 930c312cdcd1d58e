"""Hidden jaws in a stereo video: 3D tips from ``tooltipnet triangulate`` with and without ``--fill-hidden``.

    python benchmarks/bench_stereo_hidden.py [--sequences 12] [--frames 90] [--seed 6] [--baseline-mm 4.5]

Each sequence is the motion of ``simulate-sequence`` (30 fps) seen by a simulated stereo endoscope
(``tooltipnet.sim.stereo.endoscope_rig``, f = 800 px, no distortion): every frame is rendered in both views and
every mask goes through the bundled model. Each view's answers are then filled (``fill_hidden_tips``, the jaw hidden
in some frames of that view put back from the frames around them) or left as they are, and each frame's two tips
are triangulated (``triangulate_tips``, which pairs the right tips with the left ones). Scored on the frames whose
tips lie on both images: each frame's 3D error is the mean distance of its two tips from the true ones (the better
pairing), in millimetres. Printed: how often each view collapses (both tips on one point) and whether the other
view does too, the median and mean 3D error, the share of frames within 2 mm and 5 mm, and the grasp point's
(midpoint of the tips) median error.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from tooltipnet.downstream.hidden_tips import collapsed, fill_hidden_tips
from tooltipnet.downstream.stereo import triangulate_tips
from tooltipnet.models.detector import TipDetector
from tooltipnet.sim.sequences import SequenceConfig, default_camera, plan_sequence
from tooltipnet.sim.stereo import endoscope_rig, render_stereo


def _error_3d(points: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(F,) mean distance of the two 3D tips (F, 2, 3) from the true ones, the better pairing; inf without both."""
    direct = np.linalg.norm(points - true, axis=-1).mean(axis=1)
    swapped = np.linalg.norm(points[:, ::-1] - true, axis=-1).mean(axis=1)
    return np.where(np.isfinite(direct), np.fmin(direct, swapped), np.inf)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=12)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--baseline-mm", type=float, default=4.5)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)

    rng = np.random.default_rng(args.seed)
    rig = endoscope_rig(args.baseline_mm / 1000.0, camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    config = SequenceConfig(n_frames=args.frames)
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    errors: dict[bool, list[np.ndarray]] = {False: [], True: []}
    grasp: dict[bool, list[np.ndarray]] = {False: [], True: []}
    views = {"left": 0, "right": 0, "both": 0, "frames": 0}
    start = time.perf_counter()
    for s in range(args.sequences):
        plan = plan_sequence(rng, config, rig.left)
        labels = {"left": [], "right": []}
        true, valid = [], []
        for k in range(args.frames):
            left, right = render_stereo(rig, plan.placed(k))
            labels["left"].append(left.labels)
            labels["right"].append(right.labels)
            true.append(left.tips_3d[0] * 1000.0)
            valid.append(bool(left.tips_inside[0].all() and right.tips_inside[0].all()))
        true, valid = np.array(true), np.array(valid)
        tips = {side: np.array([p.tips for p in detector.predict_batch(masks, batch_size=16)])
                for side, masks in labels.items()}
        frames = np.arange(args.frames)
        on_one = {side: collapsed(t) for side, t in tips.items()}
        views["left"] += int((on_one["left"] & valid).sum())
        views["right"] += int((on_one["right"] & valid).sum())
        views["both"] += int((on_one["left"] & on_one["right"] & valid).sum())
        views["frames"] += int(valid.sum())
        for fill in (False, True):
            left_tips, right_tips = (fill_hidden_tips(frames, tips[side]).tips if fill else tips[side]
                                     for side in ("left", "right"))
            points = np.array([triangulate_tips(calib, lt, rt).points for lt, rt in zip(left_tips, right_tips)])
            errors[fill].append(_error_3d(points[valid], true[valid]))
            g = np.linalg.norm(points.mean(axis=1) - true.mean(axis=1), axis=-1)[valid]
            grasp[fill].append(np.where(np.isfinite(g), g, np.inf))
        print(f"sequence {s}: {int(valid.sum())} of {args.frames} frames with the tips on both images, "
              f"{time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n{args.sequences} stereo sequences of {args.frames} frames, seed {args.seed}, baseline "
          f"{args.baseline_mm:g} mm; {views['frames']} frames scored. Both tips on one point: left view in "
          f"{views['left']}, right view in {views['right']}, both views in {views['both']}.\n")
    print("| each view | median 3D error mm | mean | within 2 mm | within 5 mm | grasp point median mm |")
    print("|---|---:|---:|---:|---:|---:|")
    for fill in (False, True):
        e, g = np.concatenate(errors[fill]), np.concatenate(grasp[fill])
        finite = e[np.isfinite(e)]
        print(f"| {'hidden tips filled' if fill else 'as detected'} | {np.median(e):.2f} | {finite.mean():.2f} | "
              f"{np.mean(e < 2.0):.3f} | {np.mean(e < 5.0):.3f} | {np.median(g):.2f} |")


if __name__ == "__main__":
    main()
