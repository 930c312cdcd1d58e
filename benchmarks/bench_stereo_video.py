"""Two instruments through a stereo video: each one followed in 3D, by name or through the splitter.

    python benchmarks/bench_stereo_video.py [--sequences 8] [--frames 90] [--seed 0] [--checkpoint DIR_OR_CKPT]

Each sequence plans two smooth 30 fps motions in front of the left camera of a simulated stereo endoscope (4.5 mm
baseline, parallel cameras, 640x512, f = 800 px), the second drawn again until the bodies keep 2 mm apart in
every frame, as ``tooltipnet simulate-sequence --instruments 2`` plans them, and renders both views. The bundled
model finds the tips in each view of each instrument, and ``tooltipnet triangulate`` follows them
(:func:`tooltipnet.downstream.stereo.triangulate_instruments`):

* ``named``: each view's instruments from the rendered instance maps, as a palette that names each instrument's
  parts gives them; the ids are the instruments';
* ``splitter``: each view split into instruments, paired across the views and followed from frame to frame
  (:func:`tooltipnet.downstream.stereo.link_instrument_pairs`, ``triangulate --split``);

each with and without ``--fill-hidden``. Each output track belongs to the true instrument its grasp point (the
tips' midpoint) lies nearer in more frames; an instrument's *following track* is the one of its tracks nearest it
in the most frames. Printed per way: the share of each true
instrument's frames (both tips in both views) in which its following track's grasp point lies within 3 mm, the
tracks per true instrument, and the median 3D grasp-point error of those frames.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from tooltipnet.downstream.stereo import link_instrument_pairs, triangulate_instruments, views_by_id
from tooltipnet.instances import detect_instances
from tooltipnet.models.detector import TipDetector
from tooltipnet.sim.multi import instruments_clear
from tooltipnet.sim.render import default_renderer
from tooltipnet.sim.sequences import SequenceConfig, default_camera, plan_sequence
from tooltipnet.sim.stereo import endoscope_rig, render_stereo

WITHIN_MM = 3.0


def grasp_points(track, n_frames: int) -> np.ndarray:
    """(F, 3) a track's grasp point per frame, NaN where it has none."""
    out = np.full((n_frames, 3), np.nan)
    for f, tri in zip(track.frames, track.tips):
        out[f] = tri.points.mean(axis=0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=8)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)

    rng = np.random.default_rng(args.seed)
    rig = endoscope_rig(camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    renderer = default_renderer()
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    ways = [(source, fill) for source in ("named", "splitter") for fill in (False, True)]
    followed = {w: [] for w in ways}  # per true instrument: share of its frames followed within WITHIN_MM
    errors = {w: [] for w in ways}
    tracks_per_instrument = {w: [] for w in ways}
    start = time.perf_counter()
    config = SequenceConfig(n_frames=args.frames)
    for s in range(args.sequences):
        first = plan_sequence(rng, config, rig.left)
        for _ in range(200):
            second = plan_sequence(rng, config, rig.left)
            if all(instruments_clear(first.placed(k), second.placed(k, 2)) for k in range(args.frames)):
                break
        renders = [render_stereo(rig, [first.placed(k), second.placed(k, 2)], renderer) for k in range(args.frames)]
        true = np.array([left.tips_3d for left, _ in renders]) * 1000.0  # (F, 2 instruments, 2, 3) mm
        true_grasp = true.mean(axis=2)  # (F, 2, 3)
        seen = np.array([left.tips_inside.all(axis=1) & right.tips_inside.all(axis=1) for left, right in renders])
        numbers = np.arange(args.frames)
        results = {"named": [], "splitter": []}
        for left, right in renders:
            for source in results:
                maps = (left.instances, right.instances) if source == "named" else (None, None)
                results[source].append([detect_instances(r.labels, detector, instance_map=m)[1]
                                        for r, m in zip((left, right), maps)])
        for source, fill in ways:
            if source == "named":
                views = [views_by_id(*([(r.instance_id, r.prediction.tips) for r in view] for view in (lr, rr)))
                         for lr, rr in results[source]]
            else:
                views, _ = link_instrument_pairs(calib, [v[0] for v in results[source]],
                                                 [v[1] for v in results[source]])
            tracks = triangulate_instruments(calib, numbers, views, fill_hidden=fill)
            points = {k: grasp_points(t, args.frames) for k, t in tracks.items()}
            dist = {k: np.nan_to_num(np.linalg.norm(p[:, None] - true_grasp, axis=2), nan=np.inf)
                    for k, p in points.items()}  # track -> (F, 2) mm to each true instrument
            # each track belongs to the instrument it lies nearer in more frames
            votes = {k: [int(np.sum(d[:, i] < d[:, 1 - i])) for i in range(2)] for k, d in dist.items()}
            owner = {k: int(np.argmax(v)) for k, v in votes.items() if max(v) > 0}
            for i in range(2):
                mine = [k for k, o in owner.items() if o == i]
                tracks_per_instrument[source, fill].append(len(mine))
                frames = seen[:, i]
                if not mine or not frames.any():
                    followed[source, fill].append(0.0)
                    continue
                best = max(mine, key=lambda k: votes[k][i])  # its following track
                d = dist[best][frames, i]
                followed[source, fill].append(float(np.mean(d < WITHIN_MM)))  # d: inf where no answer
                errors[source, fill] += list(d[np.isfinite(d)])
        print(f"sequence {s}: {time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n{args.sequences} stereo sequences of {args.frames} frames with two instruments, seed {args.seed}, "
          f"{time.perf_counter() - start:.0f} s\n")
    print(f"| instruments from | --fill-hidden | frames followed within {WITHIN_MM:g} mm | tracks per instrument | "
          "grasp-point error of the following track, median mm |")
    print("|---|---|---:|---:|---:|")
    for source, fill in ways:
        w = (source, fill)
        print(f"| {source} | {'yes' if fill else 'no'} | {np.mean(followed[w]):.3f} | "
              f"{np.mean(tracks_per_instrument[w]):.2f} | {np.median(errors[w]):.2f} |")


if __name__ == "__main__":
    main()
