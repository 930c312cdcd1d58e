"""Which true tips a gripper-frame model cannot reach: the tips that fall outside the square crop the model sees
(``model.frame: gripper``, :mod:`tooltipnet.models.gripper_frame`), how its accuracy splits on them, and how many
a wider or shifted crop would take in.

    python benchmarks/bench_frame_coverage.py [--checkpoint DIR_OR_CKPT] [--dataset data/sim9915] [--split test]
        [--frames 1.4:0.4 1.75:0.0 2.0:0.0 1.4:0.4:0.5]

A tip outside the crop cannot be placed by the heatmaps, whose soft-argmax lives on the crop; training pulls it to
the crop's edge. Such tips are mostly a jaw hidden behind the wrist or shaft: the mask then shows one jaw, the
crop is sized to that jaw, and the other tip projects onto the wrist or shaft beyond it. Prints Markdown tables:
the split of the model's accuracy by whether a true tip lies outside its crop, by depth class
(:mod:`tooltipnet.eval.depth`), and, for each ``MARGIN:AHEAD[:FLOOR]`` (``model.gripper_margin``,
``model.gripper_ahead``, ``model.shaft_floor``), the frames whose tips would still lie outside, the crop's size
relative to the model's own (a wider crop has fewer frame pixels per image pixel), and with a floor the share of
frames it widens and by how much.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tooltipnet.eval.depth import DEPTH_LABELS, depth_class, frame_depth, tip_depths
from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, frame_rmse, summarize
from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.models.detector import TipDetector
from tooltipnet.models.gripper_frame import gripper_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="model folder or checkpoint (default: the bundled model)")
    parser.add_argument("--dataset", type=Path, default=Path("data/sim9915"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--frames", nargs="*",
                        default=["1.4:0.4", "1.4:0.0", "1.75:0.0", "2.0:0.0", "2.5:-0.5", "1.4:0.4:0.4", "1.4:0.4:0.5"],
                        help="MARGIN:AHEAD[:SHAFT_FLOOR] crops whose coverage to report")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    detector = (TipDetector.pretrained(args.threads, calibrated=False) if args.checkpoint is None
                else TipDetector.from_checkpoint(args.checkpoint, args.threads))
    cfg = detector.config
    if cfg.frame != "gripper":
        raise SystemExit(f"{args.checkpoint}: model.frame is {cfg.frame!r}; this benchmark is about the gripper frame")
    truth = load_dataset_dir(args.dataset, split=args.split, tips_inside=True, limit=args.limit)
    candidates = [tuple(float(v) for v in (spec + ":0").split(":")[:3]) for spec in args.frames]
    labels, true, classes, outside = [], [], [], []
    still_outside = np.zeros((len(candidates), len(truth.frames)), bool)
    widened = np.ones((len(candidates), len(truth.frames)))  # the floor's growth of the crop's side
    for i, f in enumerate(tqdm(truth.frames, unit="mask", leave=False, desc="frames")):
        lab = truth.read_labels(f)[0]
        labels.append(lab)
        true.append(f.tips)
        classes.append(depth_class(frame_depth(tip_depths(lab, f.tips))))
        own = cfg.gripper_frame(lab)
        outside.append(own is not None and own.outside_px(f.tips) > 0)
        for j, (margin, ahead, floor) in enumerate(candidates):
            frame = gripper_frame(lab, cfg.frame_size[0], margin, ahead, lone_axis=cfg.lone_gripper_axis,
                                  shaft_floor=floor)
            still_outside[j, i] = frame is not None and frame.outside_px(f.tips) > 0
            if floor > 0 and frame is not None:
                plain = gripper_frame(lab, cfg.frame_size[0], margin, ahead, lone_axis=cfg.lone_gripper_axis)
                widened[j, i] = plain.scale / frame.scale
    preds = detector.predict_batch(labels, batch_size=32)
    rmse = frame_rmse(np.stack([p.tips for p in preds]), np.stack(true))
    outside, classes = np.array(outside), np.array(classes)
    hit = rmse < DEFAULT_THRESHOLD_PX

    print(f"## {truth.name} ({args.split}, both tips inside the image), model frame margin {cfg.gripper_margin}, "
          f"ahead {cfg.gripper_ahead}\n")
    print("| frames | n | RMSE px (mean) | accuracy | misses |")
    print("|---|---:|---:|---:|---:|")
    for name, keep in (("all", np.ones_like(outside)), ("a true tip outside the model's crop", outside),
                       ("both true tips inside the crop", ~outside)):
        s = summarize(rmse[keep])
        print(f"| {name} | {keep.sum()} | {s.rmse_mean:.2f} | {s.accuracy:.3f} | {(~hit & keep).sum()} |")
    print(f"\nIf every frame with a tip outside the crop were a hit: accuracy {np.mean(hit | outside):.3f}.\n")
    print("| depth class | n | a tip outside the crop | of them misses | misses in the class |")
    print("|---|---:|---:|---:|---:|")
    for label in DEPTH_LABELS:
        k = classes == label
        if k.any():
            cell = label.replace("|", "\\|")  # the class names hold |d|
            print(f"| {cell} | {k.sum()} | {(k & outside).sum()} | {(k & outside & ~hit).sum()} | {(k & ~hit).sum()} |")
    print("\n| crop (margin : ahead : shaft floor) | frames with a tip outside | crop side / the model's | frames the "
          "floor widens | their mean widening |")
    print("|---|---:|---:|---:|---:|")
    for (margin, ahead, floor), out, grow in zip(candidates, still_outside, widened):
        grown = grow > 1.0 + 1e-9
        mean = f"{grow[grown].mean():.2f}" if grown.any() else ""
        print(f"| {margin} : {ahead} : {floor} | {out.sum()} | {margin / cfg.gripper_margin:.2f} | "
              f"{grown.mean():.3f} | {mean} |")


if __name__ == "__main__":
    main()
