"""Downstream figures on simulated data: tracking (does smoothing lower the RMSE, are there jaw swaps) and stereo
(3D error in mm against the 2D tip noise), plus registration error against the 3D noise of the touch points.

    .venv/bin/python benchmarks/bench_downstream.py --sequences 4 --frames 90 --pairs 40 \
        --figures docs/figures [--checkpoint runs/cpu/best.ckpt]

Tracking: each sequence is rendered by ``tooltipnet.sim.sequences`` (640x512, f = 800 px, 30 fps). Detectors: a
noisy oracle (truth + N(0, sigma) px per coordinate, the two tips handed back in random order half the time, 5 %
of frames without answer), the SVD baseline on the rendered masks, and ToolTipNet where a checkpoint is given.
Frames count where both true tips are on the image. RMSE "best" pairs the tips per frame (the metric of the
paper); "identity" fixes one pairing for the whole sequence, so a jaw swap costs what it should.
Two instruments in one video (``--pair-sequences``; ToolTipNet is the bundled model unless ``--checkpoint`` says):
each instrument's following track, told apart by instance maps or by the splitter, against the same instrument
tracked alone (``bench_pair_tracking``).
Stereo: pairs from ``tooltipnet.sim.stereo`` (4.5 mm baseline unless told), true tips plus N(0, sigma) px in each
view, triangulated by ``tooltipnet.downstream.stereo``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tooltipnet.downstream.registration import RigidTransform, register_points
from tooltipnet.downstream.stereo import triangulate_points, triangulate_tips
from tooltipnet.downstream.tracking import count_swaps, plot_trajectories, track_detections
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.prediction import TipPrediction
from tooltipnet.sim.sequences import SequenceConfig, default_camera, render_sequence
from tooltipnet.sim.stereo import endoscope_rig, sample_stereo

MODES = ("none", "online", "offline")


def _identity_rmse(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-frame RMSE with one pairing for the whole sequence (the better of the two)."""
    a = frame_rmse(pred, true, "identity")
    b = frame_rmse(pred[:, ::-1], true, "identity")
    return a if np.nanmean(a) <= np.nanmean(b) else b


def _oracle_detections(true: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    det = true + rng.normal(0, sigma, true.shape)
    swap = rng.random(len(true)) < 0.5
    det[swap] = det[swap][:, ::-1]
    det[rng.random(len(true)) < 0.05] = np.nan
    return det


def _detect_all(detector, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tips, conf = [], []
    for m in labels:
        p: TipPrediction = detector(m)
        tips.append(p.tips)
        conf.append(p.confidence)
    return np.array(tips), np.array(conf)


def bench_tracking(args, figures: Path | None) -> None:
    rng = np.random.default_rng(args.seed)
    camera = default_camera(640, 512, 800.0)
    config = SequenceConfig(n_frames=args.frames)
    detectors: dict[str, object] = {}
    from tooltipnet.baseline.svd import detect_tips_svd

    detectors["svd"] = detect_tips_svd
    if args.checkpoint:
        from tooltipnet.models.detector import TipDetector

        detectors["tooltipnet"] = TipDetector.from_checkpoint(args.checkpoint)
    stats: dict[tuple[str, str], dict[str, list]] = {}
    t_render = t_track = 0.0
    n_track = 0
    for s in range(args.sequences):
        t0 = time.perf_counter()
        seq = render_sequence(rng, config, camera=camera)
        t_render += time.perf_counter() - t0
        true = seq.tips
        valid = seq.tips_inside.all(axis=1)
        sources = []
        for sg in args.oracle_sigma:
            for _ in range(args.noise_seeds):
                sources.append((f"oracle sigma={sg:g}", (_oracle_detections(true, sg, rng), None)))
        for name, det in detectors.items():
            sources.append((name, _detect_all(det, seq.labels)))
        for name, (tips, conf) in sources:
            for mode in MODES:
                t0 = time.perf_counter()
                tr = track_detections(np.arange(len(seq)), tips, conf, mode=mode)
                t_track += time.perf_counter() - t0
                n_track += 1
                out = tr.tips if mode != "none" else tips  # "none" = the detector's own answers, its own order
                entry = stats.setdefault((name, mode), {"best": [], "identity": [], "swaps": [], "flips": [],
                                                        "coverage": []})
                entry["best"].append(frame_rmse(out[valid], true[valid]))
                entry["identity"].append(_identity_rmse(out[valid], true[valid]))
                entry["swaps"].append(count_swaps(out[valid], true[valid]))
                entry["flips"].append(count_swaps(out[valid], true[valid], min_separation=4.0))
                entry["coverage"].append(np.isfinite(out[valid]).all(axis=(1, 2)).mean())
                if mode == "offline" and s == 0 and figures is not None and len(entry["swaps"]) == 1:
                    slug = name.replace(" sigma=", "-sigma")
                    # name the tracks as the truth does (one pairing for the whole sequence) so the colours agree
                    if np.nanmean(frame_rmse(tr.tips, true, "identity")) > np.nanmean(
                            frame_rmse(tr.tips[:, ::-1], true, "identity")):
                        tr.tips, tr.associated = tr.tips[:, ::-1], tr.associated[:, ::-1]
                    plot_trajectories(figures / f"bench-downstream-track-{slug}.png", [tr], seq.labels[0],
                                      title=f"simulated sequence 0, detector {name}, offline smoothing "
                                            "(dashed: truth)", truth=true)
        print(f"sequence {s}: {len(seq)} frames, both tips on the image in {int(valid.sum())}", flush=True)
    print(f"\nrender {t_render / args.sequences:.1f} s per sequence; track_detections "
          f"{1000 * t_track / n_track / args.frames:.2f} ms per frame (noise estimate + likelihood grid included)")
    print("\n| detector | smoothing | RMSE best pairing (px) | RMSE identity (px) | jaw swaps (tips >= 10 px apart) "
          "| flips (tips >= 4 px apart) | tracks | coverage |")
    print("|---|---|---|---|---|---|---|---|")
    for (name, mode), e in stats.items():
        best = np.concatenate(e["best"])
        ident = np.concatenate(e["identity"])
        label = {"none": "none (raw detections)", "online": "online (causal Kalman)",
                 "offline": "offline (Kalman + RTS)"}[mode]
        print(f"| {name} | {label} | {np.nanmean(best):.2f} | {np.nanmean(ident):.2f} | {int(np.sum(e['swaps']))} "
              f"| {int(np.sum(e['flips']))} | {len(e['swaps'])} | {np.mean(e['coverage']):.3f} |")


def bench_pair_tracking(args, figures: Path | None) -> None:
    """Two instruments in one video (``tooltipnet.sim.sequences.render_pair_sequence``): each tracked through the
    instance maps (``track --instances``), through the splitter linked by mask overlap (``track --split``), and
    alone in its own rendering of the same motion (the one-instrument figure the pair is held to). Scored by
    ``tooltipnet.downstream.tracking.score_instrument_tracks``: the track that follows each instrument most,
    its accuracy over the frames with both of that instrument's tips on the image (a frame another track holds
    is a miss), and how often the following track changes."""
    from tooltipnet.baseline.svd import detect_tips_svd
    from tooltipnet.downstream.tracking import score_instrument_tracks, track_masks
    from tooltipnet.models.detector import TipDetector
    from tooltipnet.sim.sequences import render_pair_sequence

    rng = np.random.default_rng(args.seed + 7)
    camera = default_camera(640, 512, 800.0)
    config = SequenceConfig(n_frames=args.frames)
    model = TipDetector.pretrained() if args.checkpoint is None else TipDetector.from_checkpoint(args.checkpoint)
    detectors = {"tooltipnet": model, "svd": detect_tips_svd}
    rows: dict[tuple[str, str], list] = {}
    t0 = time.perf_counter()
    for s in range(args.pair_sequences):
        seq = render_pair_sequence(rng, config, camera=camera)
        valid = seq.tips_inside.all(axis=2)
        for name, det in detectors.items():
            for how in ("instance maps", "splitter"):
                tracks, _ = track_masks(seq.frames(), det, "offline", split=how == "splitter",
                                        instance_maps=seq.instances if how == "instance maps" else None,
                                        fill_hidden=args.fill_hidden)
                rows.setdefault((name, how), []).append((score_instrument_tracks(tracks, seq.tips, valid),
                                                         len(tracks)))
                if figures is not None and s == 0 and name == "tooltipnet":
                    slug = "maps" if how == "instance maps" else "split"
                    plot_trajectories(figures / f"bench-downstream-pair-{slug}.png", tracks, seq.labels[0],
                                      title=f"two instruments, pair sequence 0, the bundled model, told apart "
                                            f"by the {how} (a colour per track; jaw 2 dotted)")
            for i, alone in enumerate(seq.alone):
                tracks, _ = track_masks(alone.frames(), det, "offline", fill_hidden=args.fill_hidden)
                rows.setdefault((name, "alone"), []).append(
                    (score_instrument_tracks(tracks, alone.tips[:, None], valid[:, i:i + 1]), len(tracks)))
        overlap = int(((seq.alone[0].labels > 0) & (seq.alone[1].labels > 0)).any(axis=(1, 2)).sum())
        print(f"pair sequence {s}: {len(seq)} frames, the instruments overlap in {overlap}; both tips on the "
              f"image: instrument 1 in "
              f"{int(valid[:, 0].sum())}, instrument 2 in {int(valid[:, 1].sum())} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{args.pair_sequences} two-instrument sequences of {args.frames} frames, offline smoothing"
          + (", hidden tips filled" if args.fill_hidden else ""))
    print("| detector | instruments told apart by | instrument-frames | accuracy of the following track | "
          "frames it follows | track changes | tracks per sequence |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for (name, how), entries in rows.items():
        scores = [sc for per_seq, _ in entries for sc in per_seq]
        frames = sum(sc.frames for sc in scores)
        acc = sum(sc.accuracy * sc.frames for sc in scores) / max(frames, 1)
        followed = sum(sc.followed * sc.frames for sc in scores) / max(frames, 1)
        changes = sum(sc.track_changes for sc in scores)
        n_tracks = np.mean([n for _, n in entries]) * (2 if how == "alone" else 1)
        print(f"| {name} | {how} | {frames} | {acc:.3f} | {followed:.3f} | {changes} | {n_tracks:.1f} |")


def bench_stereo(args, figures: Path | None) -> None:
    rng = np.random.default_rng(args.seed + 1)
    camera = default_camera(640, 512, 800.0)
    rows = []
    for baseline_mm in args.baselines:
        rig = endoscope_rig(baseline=baseline_mm / 1000.0, camera=camera)
        calib = rig.calibration()
        samples = [sample_stereo(rng, rig) for _ in range(args.pairs)]
        z = np.concatenate([s.tips_3d_mm[:, 2] for s in samples])
        for sigma in args.pixel_sigma:
            err, depth_err, reproj = [], [], []
            for s in samples:
                for _ in range(args.repeats):
                    lt = s.left_tips + rng.normal(0, sigma, (2, 2))
                    rt = s.right_tips + rng.normal(0, sigma, (2, 2))
                    res = triangulate_tips(rig.calibration(), lt, rt)
                    d = res.points - s.tips_3d_mm
                    err.append(np.linalg.norm(d, axis=1))
                    depth_err.append(np.abs(d[:, 2]))
                    reproj.append(res.reprojection_error)
            err, depth_err, reproj = (np.concatenate(v) for v in (err, depth_err, reproj))
            predicted = np.median(z**2 * sigma * np.sqrt(2) / (camera.fx * baseline_mm))
            rows.append((baseline_mm, sigma, np.nanmedian(err), np.nanmean(err), np.nanpercentile(err, 95),
                         np.nanmedian(depth_err), predicted, np.nanmedian(reproj), np.isnan(err).mean()))
        print(f"baseline {baseline_mm} mm: {len(samples)} pairs, tip depth {z.min():.0f}..{z.max():.0f} mm "
              f"(median {np.median(z):.0f})", flush=True)
        _ = calib
    print("\n| baseline (mm) | pixel noise sigma (px) | 3D error median (mm) | mean (mm) | p95 (mm) | "
          "depth error median (mm) | Z^2 sigma sqrt2 / (f b) (mm) | reprojection median (px) | lost |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]:g} | {r[1]:g} | {r[2]:.3f} | {r[3]:.3f} | {r[4]:.3f} | {r[5]:.3f} | {r[6]:.3f} | "
              f"{r[7]:.3f} | {r[8]:.3f} |")
    if figures is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
        for b in args.baselines:
            sel = [r for r in rows if r[0] == b]
            ax.plot([r[1] for r in sel], [r[2] for r in sel], "o-", label=f"baseline {b:g} mm, median")
            ax.plot([r[1] for r in sel], [r[4] for r in sel], "x:", label=f"baseline {b:g} mm, p95")
        ax.set_xlabel("2D tip noise sigma per coordinate (px), both views")
        ax.set_ylabel("3D tip error (mm)")
        ax.set_title("stereo triangulation on simulated pairs (640x512, f = 800 px)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(figures / "bench-downstream-stereo.png")
        plt.close(fig)


def bench_stereo_detectors(args) -> None:
    """3D error when the tips come from a detector run on each rendered view."""
    from tooltipnet.baseline.svd import detect_tips_svd

    rng = np.random.default_rng(args.seed + 2)
    rig = endoscope_rig(baseline=0.0045, camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    detectors = {"svd": detect_tips_svd}
    if args.checkpoint:
        from tooltipnet.models.detector import TipDetector

        detectors["tooltipnet"] = TipDetector.from_checkpoint(args.checkpoint)
    samples = [sample_stereo(rng, rig) for _ in range(args.pairs)]
    print("\n| detector (both views) | 3D error median (mm) | mean (mm) | p95 (mm) | 2D RMSE left (px) | "
          "reprojection median (px) | answered |")
    print("|---|---|---|---|---|---|---|")
    for name, det in detectors.items():
        err, rmse2d, reproj, answered = [], [], [], 0
        for s in samples:
            pl, pr = det(s.left_labels), det(s.right_labels)
            rmse2d.append(frame_rmse(pl.tips, s.left_tips)[0])
            res = triangulate_tips(calib, pl.tips, pr.tips)
            # tips are unordered: compare with the better pairing to the true 3D tips
            d0 = np.linalg.norm(res.points - s.tips_3d_mm, axis=1)
            d1 = np.linalg.norm(res.points[::-1] - s.tips_3d_mm, axis=1)
            d = d0 if np.nansum(d0) <= np.nansum(d1) else d1
            if np.isfinite(d).all():
                answered += 1
                err.append(d)
                reproj.append(res.reprojection_error)
        err = np.concatenate(err) if err else np.array([np.nan])
        reproj = np.concatenate(reproj) if reproj else np.array([np.nan])
        print(f"| {name} | {np.median(err):.2f} | {np.mean(err):.2f} | {np.percentile(err, 95):.2f} | "
              f"{np.nanmean(rmse2d):.2f} | {np.median(reproj):.2f} | {answered}/{len(samples)} |")


def bench_registration(args) -> None:
    rng = np.random.default_rng(args.seed + 3)
    print("\n| touch points | 3D noise sigma (mm) | FRE (mm) | leave-one-out TRE (mm) | true TRE at a new point (mm) "
          "| outlier flagged (one 10 mm blunder) |")
    print("|---|---|---|---|---|---|")
    for n in (6, 12):
        for sigma in (0.5, 1.0, 2.0):
            fre, loo, tre, flagged = [], [], [], 0
            for _ in range(200):
                q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
                truth = RigidTransform(q * np.sign(np.linalg.det(q)), rng.uniform(-50, 50, 3))
                src = rng.uniform(-30, 30, (n + 1, 3))
                tgt = truth.apply(src) + rng.normal(0, sigma, src.shape)
                res = register_points(src[:n], tgt[:n], outlier_method="none")
                fre.append(res.fre)
                loo.append(res.tre_loo)
                tre.append(np.linalg.norm(res.transform.apply(src[n]) - truth.apply(src[n])))
                bad = tgt[:n].copy()
                bad[0] += rng.normal(size=3) / np.sqrt(3) * 10.0
                flagged += int(register_points(src[:n], bad).outliers[0])
            print(f"| {n} | {sigma:g} | {np.mean(fre):.2f} | {np.mean(loo):.2f} | {np.sqrt(np.mean(np.square(tre))):.2f} "
                  f"| {flagged / 200:.2f} |")


def bench_pipeline(args) -> None:
    """Camera-to-ultrasound registration from stereo-triangulated tips: each touch's camera-frame point is jaw 1's tip
    triangulated from noisy 2D tips in both views; the 'ultrasound' point is the true tip moved by a known rigid
    transform plus 0.5 mm of isotropic noise."""
    rng = np.random.default_rng(args.seed + 4)
    rig = endoscope_rig(baseline=0.0045, camera=default_camera(640, 512, 800.0))
    calib = rig.calibration()
    samples = [sample_stereo(rng, rig) for _ in range(args.pairs)]
    us_sigma = 0.5
    print(f"\nultrasound-side noise {us_sigma} mm; 100 registrations per row")
    print("| 2D tip noise sigma (px) | touches | camera-frame 3D error median (mm) | FRE (mm) | "
          "true TRE 10 mm beside the touches' centroid (mm) |")
    print("|---|---|---|---|---|")
    for sigma in (0.5, 1.0, 2.0):
        for n in (8, 16):
            err3d, fre, tre = [], [], []
            for _ in range(100):
                pick = rng.choice(len(samples), size=n, replace=False)
                true = np.array([samples[i].tips_3d_mm[0] for i in pick])
                cam = []
                for i in pick:
                    s = samples[i]
                    lt = s.left_tips[:1] + rng.normal(0, sigma, (1, 2))
                    rt = s.right_tips[:1] + rng.normal(0, sigma, (1, 2))
                    cam.append(triangulate_points(calib, lt, rt).points[0])
                cam = np.array(cam)
                ok = np.isfinite(cam).all(axis=1)
                q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
                truth = RigidTransform(q * np.sign(np.linalg.det(q)), rng.uniform(-100, 100, 3))
                us = truth.apply(true) + rng.normal(0, us_sigma, true.shape)
                res = register_points(cam[ok], us[ok], outlier_method="none")
                probe = true.mean(axis=0) + np.array([10.0, 0.0, 0.0])
                err3d.append(np.linalg.norm(cam[ok] - true[ok], axis=1))
                fre.append(res.fre)
                tre.append(np.linalg.norm(res.transform.apply(probe) - truth.apply(probe)))
            print(f"| {sigma:g} | {n} | {np.median(np.concatenate(err3d)):.2f} | {np.mean(fre):.2f} | "
                  f"{np.sqrt(np.mean(np.square(tre))):.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--oracle-sigma", type=float, nargs="+", default=[2.0, 5.0])
    parser.add_argument("--noise-seeds", type=int, default=5, help="oracle noise draws per sequence")
    parser.add_argument("--pair-sequences", type=int, default=4, help="two-instrument sequences")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=20, help="noise draws per stereo pair")
    parser.add_argument("--pixel-sigma", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0, 2.0, 4.0])
    parser.add_argument("--baselines", type=float, nargs="+", default=[4.5], help="mm")
    parser.add_argument("--checkpoint", default=None, help="ToolTipNet checkpoint to add as a detector")
    parser.add_argument("--figures", type=Path, default=None, help="folder for the PNG figures")
    parser.add_argument("--fill-hidden", action="store_true", help="track with fill_hidden (track --fill-hidden)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip", nargs="*", default=[], choices=["tracking", "pair-tracking", "stereo", "stereo-noise", "registration", "pipeline"])
    args = parser.parse_args()
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if "tracking" not in args.skip:
        bench_tracking(args, args.figures)
    if "pair-tracking" not in args.skip:
        bench_pair_tracking(args, args.figures)
    if "stereo" not in args.skip:
        if "stereo-noise" not in args.skip:
            bench_stereo(args, args.figures)
        bench_stereo_detectors(args)
    if "registration" not in args.skip:
        bench_registration(args)
    if "pipeline" not in args.skip:
        bench_pipeline(args)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
