"""How well any method could do from the mask alone: the best accuracy the masks of a simulated split allow,
against the bundled model's.

    python benchmarks/bench_mask_bound.py [--dataset data/sim9915] [--split test] [--all-tips]
        [--out runs/mask_bound] [--limit N] [--no-model] [--sheet docs/figures/mask-bound-sim.png]
        [--tolerance 0.01]

For each frame the simulator's annotation gives the camera, the pose and the joints (of the instrument the dataset
was simulated with: the built-in LND or a user's instrument file); :mod:`tooltipnet.eval.ambiguity`
sweeps the two jaw angles, keeps every setting that renders the frame's clean mask pixel for pixel, weights them by
the simulator's prior and finds the largest share of them that one answer puts within r px. Its mean over the
split bounds the accuracy of every method that sees the mask (and more than bounds one that sees a flawed mask);
the integral of its complement bounds the mean frame RMSE from below. Prints Markdown tables by depth class
(:mod:`tooltipnet.eval.depth`, on the dataset's own masks) with the bundled model's figures beside the bound's.

``--tolerance F`` keeps, beside the exact renders, every setting whose label map differs from the frame's in at most
F times the gripper pixels of the frame's clean mask: the bound for a method that cannot tell apart masks so close
(scaled by the gripper, as the model's crop is; ``jaw_posterior``'s ``tolerance``). 0 is the exact bound.

Per-frame results go to ``OUT/<dataset>_<split>.jsonl`` as they are made; a rerun skips the frames it holds.
A first look in seconds, on the 24 clean masks that ship with the package:
``python benchmarks/bench_mask_bound.py --dataset src/tooltipnet/assets/samples/clean --split all --out /tmp/bound``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tooltipnet.eval.ambiguity import DEFAULT_RADII_PX, best_hit_probability, jaw_posterior, mean_error_floor
from tooltipnet.eval.depth import DEPTH_LABELS, depth_class, frame_depth, tip_depths
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import builtin_lnd, load_instrument
from tooltipnet.sim.render import PlacedInstrument
from tooltipnet.sim.scene import SceneConfig

THRESHOLD_INDEX = int(np.argmin(np.abs(DEFAULT_RADII_PX - DEFAULT_THRESHOLD_PX)))  # a hit is RMSE < r, as the metric
assert abs(DEFAULT_RADII_PX[THRESHOLD_INDEX] - DEFAULT_THRESHOLD_PX) < 1e-9


def placed_from_record(meta: dict, instrument) -> tuple[PlacedInstrument, PinholeCamera]:
    q = np.array([meta["joints"][f"q{i}"] for i in range(1, 5)])
    placed = PlacedInstrument(instrument, q, np.array(meta["cam_T_instrument"]), 1)
    return placed, PinholeCamera.from_dict(meta["camera"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--all-tips", action="store_true",
                        help="keep frames with a tip past the image border (Table 1 drops them on sim only)")
    parser.add_argument("--out", type=Path, default=Path("runs/mask_bound"))
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--px-step", type=float, default=0.5, help="lattice step, as a tip's motion in pixels")
    parser.add_argument("--no-model", action="store_true", help="skip the bundled model's figures")
    parser.add_argument("--sheet", type=Path, default=None,
                        help="write a contact sheet of the frames the mask leaves most open")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tolerance", type=float, default=0.0,
                        help="also keep jaw settings whose mask differs in at most this share of the frame's "
                             "gripper pixels (0: pixel for pixel)")
    parser.add_argument("--pairs", type=int, default=0,
                        help="instead: the first N two-instrument frames of bench_realistic.py (seed 7), each "
                             "instrument's bound in the frame and alone")
    args = parser.parse_args()
    if not 0.0 <= args.tolerance < 1.0:
        raise SystemExit(f"--tolerance {args.tolerance}: give a share of the gripper's pixels in [0, 1)")
    if args.tolerance and args.pairs:
        raise SystemExit("--tolerance applies to one-instrument datasets, not to --pairs")
    if args.pairs:
        pair_bounds(args)
        return

    if not (args.dataset / "dataset.json").is_file():
        raise SystemExit(f"{args.dataset}: not a dataset of tooltipnet's simulator (no dataset.json); the bound "
                         f"needs the camera, pose and joints its annotations hold")
    spec = json.loads((args.dataset / "dataset.json").read_text())
    if spec.get("instruments", 1) > 1:
        raise SystemExit(f"{args.dataset}: two instruments per frame; this bound sweeps one (--pairs gives the "
                         f"two-instrument bound on the benchmark's frames)")
    config = SceneConfig.from_dict(spec["scene_config"])
    made_with = spec.get("instrument")
    instrument = builtin_lnd() if made_with in (None, "builtin:lnd") else load_instrument(made_with)
    if spec.get("instrument_fingerprint") not in (None, instrument.fingerprint):
        raise SystemExit(f"{args.dataset}: its instrument {made_with!r} has changed since the masks were made "
                         f"(fingerprint {spec['instrument_fingerprint']} -> {instrument.fingerprint}); simulate again")
    truth = load_dataset_dir(args.dataset, split=args.split, tips_inside=not args.all_tips, limit=args.limit)
    images = json.loads((args.dataset / "annotations.json").read_text())["images"]
    meta_of = {im["file_name"]: im.get("tooltipnet") for im in images}
    lacking = [f.name for f in truth.frames if not (meta_of.get(f.name) or {}).get("joints")]
    if lacking:
        raise SystemExit(f"{args.dataset}: {len(lacking)} frames (first {lacking[0]}) carry no simulator pose in "
                         f"annotations.json; the bound needs the camera, pose and joints")
    args.out.mkdir(parents=True, exist_ok=True)
    tolerance = f"_tol{args.tolerance:g}" if args.tolerance else ""
    log = args.out / f"{args.dataset.name}_{args.split}{'_all' if args.all_tips else ''}{tolerance}.jsonl"
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            row = json.loads(line)
            done[row["name"]] = row
    with log.open("a") as sink:
        for f in tqdm(truth.frames, unit="mask", desc="jaw sweeps", leave=False):
            if f.name in done:
                continue
            placed, camera = placed_from_record(meta_of[f.name], instrument)
            post = jaw_posterior(placed, camera, config, px_step=args.px_step, tips_inside=not args.all_tips,
                                 tolerance=args.tolerance)
            hit = best_hit_probability(post)
            hit_guaranteed = best_hit_probability(post, guaranteed=True)
            labels = truth.read_labels(f)[0]
            row = {"name": f.name, "class": depth_class(frame_depth(tip_depths(labels, f.tips))),
                   "tolerance_px": post.tolerance_px,
                   "settings": len(post.tips), "renders": post.renders, "determined": post.determined,
                   "spread_px": round(post.spread_px, 2), "hit": [round(float(v), 5) for v in hit],
                   "floor_px": round(float(mean_error_floor(hit)), 4),
                   "hit_guaranteed": [round(float(v), 5) for v in hit_guaranteed],
                   "floor_guaranteed_px": round(float(mean_error_floor(hit_guaranteed)), 4),
                   "far_tips": post.farthest.round(3).tolist()}
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            done[f.name] = row
    rows = [done[f.name] for f in truth.frames]
    bound = np.array([r["hit"][THRESHOLD_INDEX] for r in rows])
    floor = np.array([r["floor_px"] for r in rows])
    bound_sure = np.array([r["hit_guaranteed"][THRESHOLD_INDEX] for r in rows])
    floor_sure = np.array([r["floor_guaranteed_px"] for r in rows])
    classes = np.array([r["class"] for r in rows])

    model_rmse = None
    if not args.no_model:
        from tooltipnet.models.detector import TipDetector

        detector = TipDetector.pretrained(args.threads)
        masks = [truth.read_labels(f)[0] for f in truth.frames]
        preds = detector.predict_batch(masks, batch_size=32)
        model_rmse = frame_rmse(np.stack([p.tips for p in preds]), np.stack([f.tips for f in truth.frames]))
        outside_crop = np.zeros(len(rows), bool)
        if detector.config.frame == "gripper":  # tips the model's crop cannot reach (bench_frame_coverage.py)
            for k, (lab, f) in enumerate(zip(masks, truth.frames)):
                crop = detector.config.gripper_frame(lab)
                outside_crop[k] = crop is not None and crop.outside_px(f.tips) > 0

    print(f"## {truth.name} ({args.split}, {len(rows)} frames{', all tips' if args.all_tips else ', tips inside'}),"
          f" lattice step {args.px_step} px"
          + (f", masks within {args.tolerance:g} of the gripper's pixels count as the same" if args.tolerance else "")
          + "\n")
    print("| frames | n | left open by the mask | best accuracy | (guaranteed) | mean RMSE floor px | (guaranteed) |"
          + (" bundled model: accuracy | RMSE px |" if model_rmse is not None else ""))
    print("|---|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if model_rmse is not None else ""))
    groups = [("all", np.ones(len(rows), bool))] + [(c, classes == c) for c in DEPTH_LABELS if (classes == c).any()]
    for name, keep in groups:
        line = (f"| {name} | {keep.sum()} | {sum(1 for r, k in zip(rows, keep) if k and r['spread_px'] > 1.0)} | "
                f"{bound[keep].mean():.3f} | {bound_sure[keep].mean():.3f} | {floor[keep].mean():.2f} | "
                f"{floor_sure[keep].mean():.2f} |")
        if model_rmse is not None:
            s = summarize(model_rmse[keep])
            line += f" {s.accuracy:.3f} | {s.rmse_mean:.2f} |"
        print(line)
    print(f"\n'Left open': frames where some jaw setting that renders the same mask moves a tip by more than 1 px. "
          f"'Guaranteed': the bound that the search for the best answer cannot undercut (the share within 2r of "
          f"the best posterior pair, tooltipnet.eval.ambiguity.best_hit_probability). "
          f"Renders: {sum(r['renders'] for r in rows)}.")
    if model_rmse is not None:
        miss = ~(model_rmse < DEFAULT_THRESHOLD_PX)  # no answer (NaN) is a miss
        determined = bound >= 0.999

        def share(values: np.ndarray) -> str:
            return f"{values.mean():.3f}" if values.size else "-"

        print(f"Model misses: {miss.sum()}; on frames whose bound is below 0.5: {(miss & (bound < 0.5)).sum()} "
              f"of {(bound < 0.5).sum()}; misses on frames the mask determines (bound 1): "
              f"{(miss & determined).sum()} of {determined.sum()} (model accuracy there "
              f"{share(~miss[determined])}; on the rest {share(~miss[~determined])}, "
              f"bound {share(bound[~determined])}).")
        if outside_crop.any():
            print(f"Frames with a true tip outside the model's crop: {outside_crop.sum()}, best accuracy there "
                  f"{bound[outside_crop].mean():.3f} (model {1 - miss[outside_crop].mean():.3f}); of them determined "
                  f"by the mask: {(bound[outside_crop] >= 0.999).sum()}.")

    if args.sheet is not None:
        from tooltipnet.eval.figures import contact_sheet, overlay_tile

        worst = np.argsort(bound, kind="stable")[:12]
        tiles = []
        for i in worst:
            f, r = truth.frames[i], rows[i]
            tiles.append(overlay_tile(truth.read_labels(f)[0], f.tips, np.array(r["far_tips"]),
                                      [f"{f.name} bound {bound[i]:.2f}", f"spread {r['spread_px']:.0f} px"]))
        same = (f"a mask within {args.tolerance:g} of the gripper's pixels" if args.tolerance else "the same mask")
        contact_sheet(tiles, args.sheet, f"{truth.name}: masks that many jaw settings render (bound = best chance "
                      f"of a hit)", legend=f"rings: true tips   crosses: another jaw setting that renders {same}")
        print(f"\nwrote {args.sheet}")


def pair_bounds(args) -> None:
    """Each instrument of a two-instrument frame: the bound with the other instrument in the frame (it hides what
    it covers) and alone, on the frames ``bench_realistic.py`` scores (clean masks, the same seed)."""
    from tooltipnet.sim.multi import clear_pair_frames, instruments_clear

    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / f"pairs_seed7_{args.pairs}.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    frames = clear_pair_frames(np.random.default_rng(7))
    with log.open("a") as sink:
        for index in tqdm(range(args.pairs), unit="frame", desc="pair sweeps", leave=False):
            frame = next(frames)
            if index < len(done):
                continue
            row = {"index": index}
            for k in range(2):
                other = frame.placed[1 - k]

                def clear(candidate, other=other):
                    return instruments_clear(candidate, other)

                for where, others in (("pair", [other]), ("alone", [])):
                    post = jaw_posterior(frame.placed[k], frame.camera, SceneConfig(), px_step=args.px_step,
                                         tips_inside=True, others=others, allowed=clear)
                    row[f"{where}{k}"] = float(best_hit_probability(post)[THRESHOLD_INDEX])
                    row[f"{where}{k}_spread_px"] = round(post.spread_px, 2)
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            done.append(row)
    rows = done[:args.pairs]
    pair = np.array([[r["pair0"], r["pair1"]] for r in rows]).ravel()
    alone = np.array([[r["alone0"], r["alone1"]] for r in rows]).ravel()
    print(f"## Two-instrument frames (bench_realistic.py's, seed 7, clean masks): {len(rows)} frames, "
          f"{pair.size} instruments, lattice step {args.px_step} px\n")
    print("| | best accuracy | instruments left open (bound < 1) |")
    print("|---|---:|---:|")
    print(f"| alone | {alone.mean():.3f} | {(alone < 0.999).sum()} |")
    print(f"| with the other instrument in the frame | {pair.mean():.3f} | {(pair < 0.999).sum()} |")
    print(f"\nThe other instrument alone costs the best answer {alone.mean() - pair.mean():.3f} of accuracy.")


if __name__ == "__main__":
    main()
