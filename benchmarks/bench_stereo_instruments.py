"""Two instruments in a stereo pair: which left instrument is which right one, and their tips in millimetres.

    python benchmarks/bench_stereo_instruments.py [--frames 150] [--seed 0] [--checkpoint DIR_OR_CKPT]
        [--baseline-mm 4.5]

Each frame is a simulated stereo endoscope (:func:`tooltipnet.sim.stereo.endoscope_rig`, parallel cameras) seeing
two Large Needle Drivers whose bodies keep 2 mm apart, every tip in both views
(:func:`tooltipnet.sim.stereo.sample_stereo_instruments`). Each view's instruments come from the rendered instance
maps (``instances``: as a palette that names each instrument's parts gives them) or from the splitter alone
(``splitter``), their tips from the bundled model. :func:`tooltipnet.downstream.stereo.pair_instruments` pairs
them across the views by the reprojection error of the tips and of the gripper's and wrist's centres, the
centres weighed by each of ``--centre-weights`` (0: the tips alone) and cut off at each of ``--max-errors``.
Printed per way: the share of true instruments paired with their own partner, of frames with both
paired rightly, and the 3D tip error (mean over tips, best jaw pairing) of the rightly paired instruments, beside
the same instruments rendered alone and triangulated with ``triangulate_tips`` (the one-instrument figure).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from tooltipnet.downstream.stereo import (CENTRE_WEIGHT, MAX_PAIRING_ERROR_PX, pair_instruments, part_centres,
                                         triangulate_tips)
from tooltipnet.instances import detect_instances
from tooltipnet.models.detector import TipDetector
from tooltipnet.models.predict import draw_instances_overlay
from tooltipnet.sim.render import default_renderer
from tooltipnet.sim.stereo import endoscope_rig, render_stereo, sample_stereo_instruments
from tooltipnet.sim.sequences import default_camera


def tip_error_3d(points: np.ndarray, true: np.ndarray) -> float:
    """Mean 3D distance (mm) of two tips (2, 3) from the true ones, under the better of the two jaw pairings."""
    direct = np.linalg.norm(points - true, axis=1).mean()
    swapped = np.linalg.norm(points - true[::-1], axis=1).mean()
    return float(min(direct, swapped))


def true_id(mask: np.ndarray, instances: np.ndarray) -> int:
    """The rendered instrument that most of ``mask``'s pixels belong to (0: none)."""
    ids = instances[mask]
    ids = ids[ids > 0]
    return int(np.bincount(ids).argmax()) if ids.size else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--baseline-mm", type=float, default=4.5)
    parser.add_argument("--centre-weights", type=float, nargs="+", default=[0.0, CENTRE_WEIGHT],
                        help="pair_instruments's centre_weight values to compare (0: the tips alone)")
    parser.add_argument("--max-errors", type=float, nargs="+", default=[MAX_PAIRING_ERROR_PX],
                        help="pair_instruments's max_error_px values to compare")
    parser.add_argument("--figure", type=Path, default=None,
                        help="PNG of a frame whose two instruments the splitter answers in both views and the "
                             "default pairs rightly: the first the tips alone pair wrongly (with --centre-weights 0), "
                             "else the first")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)

    rng = np.random.default_rng(args.seed)
    rig = endoscope_rig(baseline=args.baseline_mm / 1000.0, camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    renderer = default_renderer()
    detector = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    ways = [(source, weight, limit) for source in ("instances", "splitter") for weight in args.centre_weights
            for limit in args.max_errors]
    right_instruments = {w: 0 for w in ways}
    wrong_pairs = {w: 0 for w in ways}
    unpaired = {w: 0 for w in ways}
    lone_paired = {w: 0 for w in ways}  # the right view's instrument 2 taken out: left instrument 2 paired all the same
    right_frames = {w: 0 for w in ways}
    errors: dict[tuple, list[float]] = {w: [] for w in ways}
    alone_errors: list[float] = []
    found = {"instances": [], "splitter": []}  # instruments found per view
    shown: dict[str, tuple] = {}  # the first frame of each kind: (frame, views, pairs by the tips alone, by default)
    start = time.perf_counter()
    for f in range(args.frames):
        sample = sample_stereo_instruments(rng, rig, renderer=renderer)
        true_3d = sample.tips_3d_mm
        for k, placed in enumerate(sample.placed):
            left, right = render_stereo(rig, placed, renderer)
            tri = triangulate_tips(calib, detector(left.labels).tips, detector(right.labels).tips)
            alone_errors.append(tip_error_3d(tri.points, true_3d[k]))
        for source in ("instances", "splitter"):
            views = []
            for render in (sample.left, sample.right):
                if source == "instances":
                    _, results = detect_instances(render.labels, detector, instance_map=render.instances)
                else:
                    _, results = detect_instances(render.labels, detector)
                views.append(([r.prediction.tips for r in results], [part_centres(r.instance.labels) for r in results],
                              [true_id(r.instance.mask, render.instances) for r in results], results, render.labels))
                found[source].append(len(results))
            (lt, lc, lid, _, _), (rt, rc, rid, _, _) = views
            rightly = {}  # centre weight -> both instruments paired rightly (for the figure)
            keep = [j for j, k in enumerate(rid) if k != 2]
            for way in (w for w in ways if w[0] == source):
                _, weight, limit = way
                pairs = pair_instruments(calib, lt, rt, lc, rc, centre_weight=weight, max_error_px=limit)
                good = 0
                for p in pairs:
                    if p.left_index is None or p.right_index is None:
                        unpaired[way] += 1
                        continue
                    k = lid[p.left_index]
                    if k and k == rid[p.right_index]:
                        good += 1
                        errors[way].append(tip_error_3d(p.tips.points, true_3d[k - 1]))
                    else:
                        wrong_pairs[way] += 1
                good = min(good, 2)
                right_instruments[way] += good
                right_frames[way] += good == 2
                rightly[weight] = (good == 2, pairs)
                alone = pair_instruments(calib, lt, [rt[j] for j in keep], lc, [rc[j] for j in keep],
                                         centre_weight=weight, max_error_px=limit)
                lone_paired[way] += any(p.left_index is not None and p.right_index is not None
                                        and lid[p.left_index] == 2 for p in alone)
            answered = all(len(v[3]) == 2 and all(r.prediction.answered for r in v[3]) for v in views)
            if source == "splitter" and answered and rightly.get(CENTRE_WEIGHT, (False,))[0]:
                candidate = (f, views, rightly.get(0.0, (True, []))[1], rightly[CENTRE_WEIGHT][1])
                shown.setdefault("paired rightly", candidate)
                if not rightly.get(0.0, (True,))[0]:
                    shown.setdefault("not by the tips alone", candidate)
        if (f + 1) % 25 == 0:
            print(f"{f + 1} frames, {time.perf_counter() - start:.0f} s", flush=True)

    n = args.frames
    print(f"\n{n} stereo frames of two instruments, seed {args.seed}, baseline {args.baseline_mm} mm, "
          f"{time.perf_counter() - start:.0f} s")
    for source, counts in found.items():
        counts = np.array(counts)
        print(f"{source}: views with two instruments found {np.mean(counts == 2):.3f}, "
              f"one {np.mean(counts == 1):.3f}, three or more {np.mean(counts >= 3):.3f}")
    alone = np.array(alone_errors)
    print(f"\none instrument alone in the pair: 3D tip error mean {np.nanmean(alone):.2f} mm, median "
          f"{np.nanmedian(alone):.2f} mm, {len(alone)} instruments ({int(np.isnan(alone).sum())} without 3D tips)\n")
    print("| instruments from | part centres' weight | max error px | instruments paired rightly | frames with both | "
          "wrong pairs | left without a partner | 3D tip error of the right pairs, mean / median mm (without 3D "
          "tips) | instrument 2 out of the right view: paired all the same |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for w in ways:
        e = np.array(errors[w])
        cell = f"{np.nanmean(e):.2f} / {np.nanmedian(e):.2f} ({int(np.isnan(e).sum())})" if e.size else "-"
        print(f"| {w[0]} | {w[1]:g} | {w[2]:g} | {right_instruments[w] / (2 * n):.3f} | {right_frames[w] / n:.3f} | "
              f"{wrong_pairs[w]} | {unpaired[w]} | {cell} | {lone_paired[w] / n:.3f} |")

    if args.figure is not None:
        kind = next((k for k in ("not by the tips alone", "paired rightly") if k in shown), None)
        if kind is None:
            print("\nno frame for the figure: the splitter never answered two instruments in both views")
        else:
            _plot_pairs(args.figure, *shown[kind])
            print(f"\nwrote {args.figure} (frame {shown[kind][0]}: {kind})")


def _plot_pairs(path: Path, frame: int, views: list, by_tips: list, by_default: list) -> None:
    """Left and right views side by side, each instrument outlined with its id, a line from each left instrument's
    gripper centre to its partner's: dashed for the tips alone, solid for the default pairing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (_, left_centres, _, left_results, left_labels), (_, right_centres, _, right_results, right_labels) = views
    width = left_labels.shape[1]
    canvas = np.concatenate([draw_instances_overlay(left_labels, left_results),
                             np.full((left_labels.shape[0], 8, 3), 255, np.uint8),
                             draw_instances_overlay(right_labels, right_results)], axis=1)
    fig, ax = plt.subplots(figsize=(12, 4.4), dpi=110)
    ax.imshow(canvas)
    for pairs, style, label in ((by_default, "-", "tips + part centres (default)"), (by_tips, "--", "tips alone")):
        first = True
        for p in pairs:
            if p.left_index is None or p.right_index is None:
                continue
            a, b = left_centres[p.left_index][0], right_centres[p.right_index][0]
            if not (np.isfinite(a).all() and np.isfinite(b).all()):
                continue
            ax.plot([a[0], b[0] + width + 8], [a[1], b[1]], style, lw=1.6, color="white" if style == "-" else "yellow",
                    label=label if first else None)
            if style == "-" and np.isfinite(p.tips.points).all():
                ax.text(a[0] + 12, a[1] - 8, f"tips {p.tips.points[:, 2].mean():.0f} mm away", color="white",
                        fontsize=8)
            first = False
    ax.set_axis_off()
    ax.set_title(f"simulated stereo frame {frame}: left and right views, the splitter's instruments paired across")
    ax.legend(loc="lower center", fontsize=8, facecolor="0.3", labelcolor="white")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
