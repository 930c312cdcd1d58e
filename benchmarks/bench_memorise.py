"""Can the network fit the frames it misses? Fine-tunes a model on a few hundred of its own training frames, half
of them with a tip deep inside the silhouette, without augmentation, and scores it on exactly those frames.

    python benchmarks/bench_memorise.py [--dataset data/sim9915] [--deep 256] [--other 256] [--minutes 20]
        [--run runs/memorise] [--config configs/cpu.yaml] [--set KEY=VALUE ...] [--score-only]

A model that fits its training split no better than its test split (the bundled one: 0.906 against 0.903) either
cannot represent the answer or has not learnt it. Trained on a few hundred frames for many epochs it should fit
whatever it can represent; the frames it still misses show what it cannot. The table splits them by depth class
(:mod:`tooltipnet.eval.depth`), by whether a true tip lies outside the crop of the starting model (which its
heatmaps cannot reach, :mod:`tooltipnet.models.gripper_frame`; both rows count the same frames), and by whether
its two answers fall on one point. ``--set`` passes model or training overrides to the fine-tune, such as
``model.shaft_floor=0.5``; the fitted model is scored in its own crop.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tooltipnet.downstream.hidden_tips import collapsed
from tooltipnet.eval.depth import DEPTH_CLASSES, depth_class, frame_depth, tip_depths
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.models.detector import TipDetector

#: The deepest depth class: a tip deep inside the silhouette.
DEEP = DEPTH_CLASSES[-1][0]


def write_subset(source: Path, out: Path, n_deep: int, n_other: int, seed: int) -> Path:
    """A dataset folder whose train and test splits are the same ``n_deep`` frames with a tip deep inside the
    silhouette and ``n_other`` others, drawn from ``source``'s training split with both tips inside."""
    truth = load_dataset_dir(source, split="train", tips_inside=True)
    order = np.random.default_rng(seed).permutation(len(truth.frames))
    deep, other = [], []
    with tqdm(total=n_deep + n_other, desc="choosing frames", unit="frame") as bar:
        for i in order:
            if len(deep) >= n_deep and len(other) >= n_other:
                break
            frame = truth.frames[i]
            labels = truth.read_labels(frame)[0]
            is_deep = depth_class(frame_depth(tip_depths(labels, frame.tips))) == DEEP
            pile, wanted = (deep, n_deep) if is_deep else (other, n_other)
            if len(pile) < wanted:
                pile.append(frame.name)
                bar.update()
    annotations = json.loads((source / "annotations.json").read_text())
    chosen = set(deep) | set(other)
    images = [im for im in annotations["images"] if im["file_name"] in chosen]
    ids = {im["id"] for im in images}
    out.mkdir(parents=True, exist_ok=True)
    for folder in ("masks", "jaws", "records"):
        if (source / folder).exists() and not (out / folder).exists():
            os.symlink((source / folder).resolve(), out / folder)
    subset = dict(annotations, images=images, annotations=[a for a in annotations["annotations"]
                                                           if a["image_id"] in ids])
    (out / "annotations.json").write_text(json.dumps(subset))
    (out / "split.json").write_text(json.dumps({"train": sorted(ids), "test": sorted(ids)}))
    return out


def score(detector: TipDetector, folder: Path, crop: TipDetector) -> dict[str, np.ndarray]:
    """Per frame of ``folder``'s test split: RMSE, deep or not, a tip outside ``crop``'s frame, answers on one
    point. Both rows are split by the starting model's crop, so that they count the same frames."""
    truth = load_dataset_dir(folder, split="test", tips_inside=True)
    labels = [truth.read_labels(f)[0] for f in truth.frames]
    true = np.stack([f.tips for f in truth.frames])
    preds = np.stack([p.tips for p in detector.predict_batch(labels, batch_size=32)])
    outside = []
    for lab, tips in zip(labels, true):
        frame = crop.config.gripper_frame(lab)
        outside.append(frame is not None and frame.outside_px(tips) > 0)
    classes = np.array([depth_class(frame_depth(tip_depths(lab, t))) for lab, t in zip(labels, true)])
    return {"rmse": frame_rmse(preds, true), "deep": classes == DEEP,
            "outside": np.array(outside), "collapsed": collapsed(preds)}


def print_table(rows: dict[str, dict[str, np.ndarray]]) -> None:
    print("| model | all: RMSE px / acc | other frames | deep frames | deep, both tips in the crop | deep, a tip "
          "outside the crop | deep misses with both answers on one point |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        miss = r["rmse"] >= DEFAULT_THRESHOLD_PX

        def cell(keep: np.ndarray) -> str:
            if not keep.any():
                return "0"
            s = summarize(r["rmse"][keep])
            return f"{keep.sum()}: {s.rmse_mean:.2f} / {s.accuracy:.3f}"

        deep, out = r["deep"], r["outside"]
        print(f"| {name} | {cell(np.ones_like(deep))} | {cell(~deep)} | {cell(deep)} | {cell(deep & ~out)} | "
              f"{cell(deep & out)} | {(deep & miss & r['collapsed']).sum()} of {(deep & miss).sum()} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--deep", type=int, default=256, help="frames with a tip deep inside the silhouette")
    parser.add_argument("--other", type=int, default=256, help="other frames")
    parser.add_argument("--minutes", type=float, default=20.0, help="the fine-tune's wall-time budget")
    parser.add_argument("--run", type=Path, default=Path("runs/memorise"))
    parser.add_argument("--config", default="configs/cpu.yaml")
    parser.add_argument("--init", default="bundled", help="train.init_from: the model to start from")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE, repeatable")
    parser.add_argument("--seed", type=int, default=25)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--score-only", action="store_true", help="score the run's last checkpoint again")
    args = parser.parse_args()

    subset = args.run / "frames"
    if not (subset / "split.json").exists():
        write_subset(args.dataset, subset, args.deep, args.other, args.seed)
    checkpoint = args.run / "train" / "checkpoints" / "last.ckpt"
    if not args.score_only:
        from tooltipnet.training.run import train

        # No augmentation and a long schedule on few frames: the question is what it can fit, not what generalises.
        overrides = [f"train.init_from={args.init}", "train.lr=3e-4", "train.warmup_epochs=0.5",
                     f"train.time_budget_min={args.minutes}", "train.epochs=1000", "data.flip_p=0",
                     "data.scale_p=0", "data.translate_frac=0", "data.rotate_deg=0", "data.val_fraction=0.01",
                     f"train.threads={args.threads}", *args.overrides]
        train(args.config, [str(subset)], args.run / "train", overrides, progress=False)
    start = (TipDetector.pretrained(args.threads, calibrated=False) if args.init == "bundled"
             else TipDetector.from_checkpoint(args.init, args.threads))
    fitted = TipDetector.from_checkpoint(checkpoint, args.threads)
    print(f"## {args.deep} deep and {args.other} other training frames of {args.dataset}, fitted for "
          f"{args.minutes:g} minutes\n")
    print_table({f"start ({args.init})": score(start, subset, start), "fitted": score(fitted, subset, start)})


if __name__ == "__main__":
    main()
