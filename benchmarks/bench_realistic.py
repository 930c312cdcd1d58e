"""Realistic masks: how the detectors fare on masks with real-mask flaws, with two instruments in a frame, and how
well their confidence is calibrated.

    .venv/bin/python benchmarks/bench_realistic.py --out /tmp/bench_realistic

1. Writes clean and realistic (``simulate --realistic``) datasets of 96 and 1,000 masks with the same seeds, so
   each realistic mask is its clean twin plus flaws, and measures the SVD baseline (and ToolTipNet when a
   checkpoint is given or found under runs/) on all four; per flaw, the accuracy of the masks that have it.
2. Gives the SVD baseline a raw confidence (consistency under mild flaws), fits the calibration on one half of
   the 1,000 realistic masks and measures ECE on the other half; writes the reliability plot.
3. Renders frames with two instruments (independent poses, so some cross and some do not) and the same
   instruments alone, and compares per-instrument accuracy (split + detect each) with the one-instrument figure,
   and with the instruments told apart by an instance map instead of the splitter (``instruments --instances``).

Prints the figures and writes them to OUT/bench_realistic.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tooltipnet.baseline.svd import detect_tips_svd
from tooltipnet.eval.calibration import fit_tip_calibration, frame_hits, measure_calibration, plot_reliability
from tooltipnet.eval.metrics import frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.instances import detect_instances, match_instances
from tooltipnet.labels import Part
from tooltipnet.sim.flaws import FLAW_NAMES, draw_flaws, make_realistic


def _datasets(out: Path, sizes: dict[str, int], workers: int) -> dict[str, Path]:
    from tooltipnet.sim.dataset import DatasetSpec, generate_dataset

    folders = {}
    for name, num in sizes.items():
        for realistic in (False, True):
            folder = out / f"{name}-{'realistic' if realistic else 'clean'}"
            generate_dataset(folder, DatasetSpec(num=num, seed=num, realistic=realistic), workers=workers,
                             overwrite=True, show_progress=False)
            folders[f"{name}-{'realistic' if realistic else 'clean'}"] = folder
    return folders


def _run_detector(detector, folder: Path, desc: str, with_consistency: int = 0, limit: int | None = None):
    from tooltipnet.eval.calibration import consistency_confidence

    truth = load_dataset_dir(folder, split="all", limit=limit)
    preds, trues, confs, ids = [], [], [], []
    for frame in tqdm(truth.frames, desc=desc, unit="mask", leave=False):
        labels, _ = truth.read_labels(frame)
        p = detector(labels)
        if with_consistency and p.answered:
            p = consistency_confidence(detector, labels, p, n_perturbations=with_consistency,
                                       seed=int(Path(frame.name).stem))
        preds.append(p.tips)
        confs.append(p.confidence)
        trues.append(frame.tips)
        ids.append(int(Path(frame.name).stem))
    return np.array(preds), np.array(trues), np.array(confs), np.array(ids)


def _summary(pred, true) -> dict:
    return summarize(frame_rmse(pred, true)).to_dict()


def _per_flaw(pred, true, ids, seed: int) -> dict:
    """Accuracy of the masks that have each flaw; the plan is redrawn from the simulator's flaw seed."""
    hits = frame_hits(pred, true)
    plans = [set(draw_flaws(np.random.default_rng([seed, int(i), 1])).names()) for i in ids]
    out = {}
    for name in FLAW_NAMES:
        has = np.array([name in p for p in plans])
        if has.any():
            out[name] = {"n": int(has.sum()), "accuracy_with": float(hits[has].mean()),
                         "accuracy_without": float(hits[~has].mean()) if (~has).any() else float("nan")}
    return out


def _through_splitter(detector):
    """A one-instrument detector run through the splitter: the answer of the largest instrument found (specks
    and stray pieces dropped), or the splitter's "no tip" when it found nothing to answer for."""
    from tooltipnet.prediction import TipPrediction

    def detect(labels: np.ndarray):
        _, results = detect_instances(labels, detector)
        if not results:
            return TipPrediction.no_answer("no_instrument")
        largest = max(results, key=lambda r: r.instance.area)
        return largest.prediction

    return detect


def _find_checkpoint(explicit: str | None) -> Path | None:
    """The given checkpoint, else the newest exported model or .ckpt under runs/."""
    if explicit:
        return Path(explicit)
    found = []
    for root in (Path("runs/cpu"), Path("runs")):
        if root.is_dir():
            found += list(root.glob("**/model.safetensors")) + list(root.glob("**/*.ckpt"))
        if found:
            break
    if not found:
        return None
    newest = max(found, key=lambda p: p.stat().st_mtime)
    return newest.parent if newest.name == "model.safetensors" else newest


def _tooltipnet_detector(checkpoint: Path):
    from tooltipnet.models.detector import TipDetector

    try:
        # One thread: on a shared 2-core machine two threads beside a training run made it ~50x slower.
        model = TipDetector.from_checkpoint(checkpoint, threads=1, calibrated=False)  # it fits its own map
    except Exception as exc:  # noqa: BLE001 - a benchmark reports what it could not run
        print(f"ToolTipNet skipped: cannot load {checkpoint}: {exc}")
        return None
    return model


def _pairs(n_pairs: int, seed: int, detector, realistic: bool, desc: str, independent: bool = False) -> dict:
    """Two instruments per frame vs the same instruments alone (same camera, same poses). The second pose is
    drawn again until the two bodies keep 2 mm apart (``sim.multi.instruments_clear``): independent random poses
    pass one instrument through the other, which no real view shows (``independent=True`` keeps them)."""
    from tooltipnet.sim.multi import carry_instance_ids, clear_pair_frames

    frames = clear_pair_frames(np.random.default_rng(seed), independent=independent)
    alone_hits, alone_pipeline_hits, pair_hits, cases, statuses, visible_flags = [], [], [], {}, {}, []
    given_hits = []
    done = redrawn = 0
    bar = tqdm(total=n_pairs, desc=desc, unit="frame", leave=False)
    while done < n_pairs:
        frame = next(frames)
        pair, alone, redrawn = frame.pair, frame.alone, frame.redrawn
        flaw_rng = np.random.default_rng([seed, done, 1])
        pair_labels = make_realistic(pair.labels, flaw_rng) if realistic else pair.labels
        true = pair.tips  # (2, 2, 2)
        for k, a in enumerate(alone):
            labels = make_realistic(a.labels, np.random.default_rng([seed, done, 2 + k])) if realistic else a.labels
            p = detector(labels)
            alone_hits.append(bool(frame_hits(p.tips[None], true[k][None])[0]))
            # The same per-instrument pipeline on the one-instrument frame, so that only the second instrument
            # differs between the two figures.
            _, alone_results = detect_instances(labels, detector)
            best = match_instances(alone_results, true[k][None])
            pipeline_tips = alone_results[best[0][0]].prediction.tips if best else np.full((2, 2), np.nan)
            alone_pipeline_hits.append(bool(frame_hits(pipeline_tips[None], true[k][None])[0]))
        split, results = detect_instances(pair_labels, detector)
        cases[split.case] = cases.get(split.case, 0) + 1
        matched = dict((j, i) for i, j in match_instances(results, true))
        # The same frame with the instruments told apart by an instance map, as SAM 2 prompted once per
        # instrument gives them: the renderer's, and on flawed masks each labelled pixel given the id of the
        # nearest instrument pixel (the flaws move the outline, and a per-object mask follows it).
        given_map = carry_instance_ids(pair.instances, pair_labels)
        _, given_results = detect_instances(pair_labels, detector, instance_map=given_map)
        given = {r.instance_id - 1: r for r in given_results}
        for k in range(2):
            res = given.get(k)
            given_hits.append(res is not None and res.prediction.answered
                              and bool(frame_hits(res.prediction.tips[None], true[k][None])[0]))
        for k in range(2):
            # "Visible": the other instrument hides neither tip and at most a tenth of this one's gripper.
            own_gripper = (pair.instances == k + 1) & (pair.labels == Part.GRIPPER)
            shown = own_gripper.sum() / max(1, (alone[k].labels == Part.GRIPPER).sum())
            visible_flags.append(bool(not pair.tips_occluded[k].any() and shown >= 0.9))
            if k in matched:
                res = results[matched[k]]
                statuses[res.status] = statuses.get(res.status, 0) + 1
                pair_hits.append(bool(frame_hits(res.prediction.tips[None], true[k][None])[0]))
            else:
                statuses["not_found"] = statuses.get("not_found", 0) + 1
                pair_hits.append(False)
        done += 1
        bar.update(1)
    bar.close()
    alone_hits, pair_hits, vis = np.array(alone_hits), np.array(pair_hits), np.array(visible_flags)
    alone_pipe = np.array(alone_pipeline_hits)
    return {
        "n_frames": n_pairs, "n_instruments": int(pair_hits.size),
        "accuracy_alone": float(alone_hits.mean()), "accuracy_alone_pipeline": float(alone_pipe.mean()),
        "accuracy_in_pair": float(pair_hits.mean()),
        "accuracy_in_pair_given_instances": float(np.mean(given_hits)),
        "accuracy_alone_pipeline_visible": float(alone_pipe[vis].mean()) if vis.any() else float("nan"),
        "n_visible": int(vis.sum()),
        "accuracy_alone_visible": float(alone_hits[vis].mean()) if vis.any() else float("nan"),
        "accuracy_in_pair_visible": float(pair_hits[vis].mean()) if vis.any() else float("nan"),
        "accuracy_in_pair_given_instances_visible": float(np.array(given_hits)[vis].mean()) if vis.any()
        else float("nan"),
        "frame_cases": cases, "instrument_statuses": statuses,
        "poses": "independent" if independent else "clear of each other (2 mm)", "second_pose_redrawn": redrawn,
    }


def _held_out_calibration(label: str, raw: np.ndarray, pred: np.ndarray, true: np.ndarray, fit: np.ndarray,
                          held: np.ndarray, answered: np.ndarray, thresholds: list[float], key_format: str,
                          source: dict):
    """Fit a calibration of ``raw`` confidences ``(N, 2)`` on the ``fit`` frames, measure it on the ``held`` ones
    (``answered``: which held frames count) and print the row. Returns the calibration, the row, and the curves
    of its reliability plot."""
    calib = fit_tip_calibration(raw[fit], pred[fit], true[fit], source=source)
    measured = measure_calibration(calib, raw[held], pred[held], true[held], answered, np.array(thresholds))
    curve = measured.selective
    row = {
        **measured.metrics(),
        "selective": {f"{t:{key_format}}": {"coverage": float(c), "accuracy_answered": float(a)}
                      for t, c, a in zip(curve.threshold, curve.coverage, curve.accuracy_answered)},
    }
    print(f"{label} confidence (held-out {int(answered.sum())} answered frames): AUROC tip "
          f"{row['tip_auroc']:.3f} frame {row['frame_auroc']:.3f}; tip ECE raw {row['tip_ece_raw']:.3f} -> "
          f"calibrated {row['tip_ece_calibrated']:.3f}; frame ECE raw {row['frame_ece_raw']:.3f} -> "
          f"{row['frame_ece_calibrated']:.3f}")
    for t, sel in row["selective"].items():
        print(f"  answer if calibrated frame conf >= {t}: coverage {sel['coverage']:.3f} "
              f"accuracy(answered) {sel['accuracy_answered']:.3f}")
    curves = {"raw (tip)": (measured.tip_raw, measured.tip_hit),
              "calibrated (tip)": (measured.tip_calibrated, measured.tip_hit),
              "calibrated (frame)": (measured.frame_calibrated, measured.frame_hit)}
    return calib, row, curves


def _calibration(args, folders: dict, results: dict) -> None:
    """Raw confidences for the SVD baseline (jaw shape; consistency under mild flaws), each calibrated on the even
    ids of the 1,000 realistic masks and measured on the odd ids; the shape confidence is stored and plotted."""
    from tooltipnet.eval.calibration import consistency_confidence, svd_shape_confidence

    truth = load_dataset_dir(folders["large-realistic"], split="all")
    preds, trues, ids, raws = [], [], [], {"shape": [], "consistency": []}
    for frame in tqdm(truth.frames, desc="svd confidence", unit="mask", leave=False):
        labels, _ = truth.read_labels(frame)
        index = int(Path(frame.name).stem)
        p = detect_tips_svd(labels)
        raws["shape"].append(svd_shape_confidence(labels, p).confidence)
        raws["consistency"].append(consistency_confidence(detect_tips_svd, labels, p, args.perturbations,
                                                          seed=index).confidence)
        preds.append(p.tips)
        trues.append(frame.tips)
        ids.append(index)
    pred, true, ids = np.array(preds), np.array(trues), np.array(ids)
    fit, held = ids % 2 == 0, ids % 2 == 1
    answered = np.isfinite(pred[held]).all(axis=(1, 2))
    results["calibration_svd"] = {"n_fit_frames": int(fit.sum()), "n_held_frames": int(held.sum()),
                                  "held_answered": int(answered.sum())}
    for name, raw in raws.items():
        calib, row, curves = _held_out_calibration(
            f"svd {name}", np.array(raw), pred, true, fit, held, answered, [0.0, 0.2, 0.3, 0.4, 0.5, 0.6], ".1f",
            {"detector": f"svd+{name}", "dataset": str(folders["large-realistic"]), "fitted_on": "even ids"})
        results["calibration_svd"][name] = row
        if name == "shape":
            calib.save(args.out / "svd.calibration.json")
            plot_reliability(args.out / "reliability_svd.png", curves,
                             title="SVD jaw-shape confidence, realistic masks (held-out half)")


def _calibration_model(args, folders: dict, results: dict, detector) -> None:
    """ToolTipNet's own raw confidence (its heatmap), calibrated on even ids and measured on odd ids of the
    1,000 realistic masks; stored beside the checkpoint's benchmark copy and plotted."""
    pred, true, conf, ids = _run_detector(detector, folders["large-realistic"], "tooltipnet confidence",
                                          limit=args.model_frames)
    fit, held = ids % 2 == 0, ids % 2 == 1
    answered = np.isfinite(pred[held]).all(axis=(1, 2)) & np.isfinite(conf[held]).all(axis=1)
    calib, row, curves = _held_out_calibration(
        "tooltipnet", conf, pred, true, fit, held, answered, [0.0, 0.5, 0.7, 0.8, 0.9, 0.95], ".2f",
        {"detector": f"tooltipnet:{results.get('checkpoint')}", "dataset": str(folders["large-realistic"]),
         "fitted_on": "even ids"})
    calib.save(args.out / "tooltipnet.calibration.json")
    results["calibration_tooltipnet"] = {"n_held_answered": int(answered.sum()), **row}
    plot_reliability(args.out / "reliability_tooltipnet.png", curves,
                     title="ToolTipNet confidence, realistic masks (held-out half)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_realistic"))
    ap.add_argument("--num-small", type=int, default=96)
    ap.add_argument("--num-large", type=int, default=1000)
    ap.add_argument("--pairs", type=int, default=150)
    ap.add_argument("--perturbations", type=int, default=3, help="consistency-confidence perturbations per mask")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model-frames", type=int, default=None, help="ToolTipNet: only the first N masks of each set")
    ap.add_argument("--model-pairs", type=int, default=150, help="ToolTipNet: two-instrument frames")
    ap.add_argument("--no-split-rows", action="store_true", help="skip the '+split' rows")
    ap.add_argument("--independent-pairs", action="store_true",
                    help="two-instrument frames from independent poses (may pass through each other), as before")
    ap.add_argument("--checkpoint", default=None, help="ToolTipNet checkpoint (default: newest under runs/)")
    ap.add_argument("--only", choices=("all", "datasets", "calibration", "pairs"), default="all",
                    help="run one part (its figures replace that part in an existing bench_realistic.json)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.out / "bench_realistic.json"
    results: dict = json.loads(json_path.read_text()) if args.only != "all" and json_path.exists() else {}
    results["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t0 = time.time()

    # The model is loaded before anything renders (sim.render.create_context now loads triton ahead of EGL, which
    # is what crashed when torch came second; the order is kept, it costs nothing).
    detectors = {"svd": detect_tips_svd}
    checkpoint = _find_checkpoint(args.checkpoint)
    if checkpoint is not None:
        model = _tooltipnet_detector(checkpoint)
        if model is not None:
            detectors["tooltipnet"] = model
            results["checkpoint"] = str(checkpoint)

    folders = {}
    if args.only != "pairs":  # the two-instrument frames are rendered on the fly
        folders = _datasets(args.out, {"small": args.num_small, "large": args.num_large}, args.workers)
        results["datasets"] = {k: str(v) for k, v in folders.items()}
    if args.only in ("all", "datasets"):
        results["methods"] = {}
    with_split = dict(detectors)
    for method, det in ([] if args.no_split_rows else detectors.items()):
        with_split[f"{method}+split"] = _through_splitter(det)
    for method, det in (with_split.items() if args.only in ("all", "datasets") else []):
        table = {}
        for key, folder in folders.items():
            limit = args.model_frames if method.startswith("tooltipnet") else None
            pred, true, conf, ids = _run_detector(det, folder, f"{method} {key}", limit=limit)
            table[key] = _summary(pred, true)
            answered = np.isfinite(pred).all(axis=(1, 2)) & np.isfinite(conf).all(axis=1)
            if answered.any():
                table[key]["mean_raw_confidence"] = float(conf[answered].mean())
            if key.endswith("realistic"):
                table[key]["per_flaw"] = _per_flaw(pred, true, ids, args.num_large if key.startswith("large")
                                                   else args.num_small)
            s = table[key]
            print(f"{method:10s} {key:16s} n={s['n_frames']:5d} coverage={s['coverage']:.3f} "
                  f"rmse_mean={s['rmse_mean']:.2f} rmse_median={s['rmse_median']:.2f} accuracy={s['accuracy']:.3f}")
        results["methods"][method] = table

    if args.only in ("all", "calibration"):
        _calibration(args, folders, results)
        if "tooltipnet" in detectors:
            _calibration_model(args, folders, results, detectors["tooltipnet"])
    if args.only in ("all", "pairs"):
        results["two_instruments"] = {}
        for method, det in detectors.items():
            for realistic in (False, True):
                key = f"{method}-{'realistic' if realistic else 'clean'}"
                n_pairs = args.pairs if method == "svd" else min(args.pairs, args.model_pairs)
                r = _pairs(n_pairs, 7, det, realistic, f"pairs {key}", args.independent_pairs)
                results["two_instruments"][key] = r
                print(f"two instruments {key:18s} alone {r['accuracy_alone']:.3f} (through the splitter "
                      f"{r['accuracy_alone_pipeline']:.3f}) in pair {r['accuracy_in_pair']:.3f} (instances "
                      f"given {r['accuracy_in_pair_given_instances']:.3f}); visible, "
                      f"n={r['n_visible']}: alone {r['accuracy_alone_visible']:.3f} (splitter "
                      f"{r['accuracy_alone_pipeline_visible']:.3f}) in pair {r['accuracy_in_pair_visible']:.3f} "
                      f"(instances given {r['accuracy_in_pair_given_instances_visible']:.3f}); "
                      f"cases {r['frame_cases']} statuses {r['instrument_statuses']}")
    results["seconds"] = round(time.time() - t0, 1)
    (args.out / "bench_realistic.json").write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out / 'bench_realistic.json'} in {results['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
