"""Commands for real masks: ``flaws-sheet`` (clean vs flawed contact sheet), ``instruments`` (split masks into
instruments and find each one's tips), ``calibrate`` (fit a confidence calibration on held-out masks), and the
readers of masks as other tools write them (``merge-parts``, ``convert-masks``, ``coco-masks``)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from tooltipnet.cli import (
    calibration_option, device_option, mask_encoding_option, palette_option, progress_option, runtime_option,
)


def flaws_sheet(
    out: Path = typer.Option(..., "--out", "-o", help="PNG to write."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="A clean dataset folder to take masks from "
                                           "(default: render fresh samples)."),
    n: int = typer.Option(16, "--n", help="Number of masks on the sheet."),
    seed: int = typer.Option(0, "--seed", help="Seed of the flaws (and of the samples when rendering)."),
    strength: float = typer.Option(1.0, "--strength", help="Flaw strength (0 = clean, 1 = the default mix)."),
    columns: int = typer.Option(4, "--columns", help="Clean/flawed pairs per row."),
) -> None:
    """Draw clean masks beside their flawed copies (tooltipnet.sim.flaws), each captioned with its flaws."""
    import cv2
    import numpy as np

    from tooltipnet.errors import InputError
    from tooltipnet.io.atomic import atomic_path
    from tooltipnet.sim.flaws import flaw_contact_sheet

    if n < 1:
        raise InputError(f"--n must be >= 1, got {n}")
    if strength < 0:
        raise InputError(f"--strength must be >= 0, got {strength}")
    if columns < 1:
        raise InputError(f"--columns must be >= 1, got {columns}")
    masks = []
    if dataset is not None:
        from tooltipnet.io.masks import read_mask

        files = sorted((dataset / "masks").glob("*.png")) if (dataset / "masks").is_dir() else []
        if not files:
            raise InputError(f"--dataset {dataset}: no masks/*.png (a folder written by `tooltipnet simulate`)")
        masks = [read_mask(f) for f in files[:n]]
    else:
        from tooltipnet.sim.scene import render_sample

        rng = np.random.default_rng(seed)
        masks = [render_sample(rng).labels for _ in range(n)]
    sheet = flaw_contact_sheet(masks, seed=seed, strength=strength, columns=columns)
    with atomic_path(out) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(sheet[:, :, ::-1])):
            raise InputError(f"--out {out}: could not write a PNG there")
    typer.echo(f"wrote {out} ({len(masks)} masks, strength {strength})")


INSTRUMENT_COLUMNS = ("mask", "instance_id", "instrument", "case", "status", "tip", "x", "y", "confidence")


def instrument_rows(records: list[dict], empty: list[dict]) -> list[dict]:
    """The CSV rows of ``tooltipnet instruments``: two per instrument (one per tip, empty x and y where it has no
    answer), and one per mask without an instrument, in the order of the masks."""
    order = {}
    for item in [*records, *empty]:
        order.setdefault(item["mask"], len(order))
    rows = []
    for r in records:
        for k, (xy, c) in enumerate(zip(r["tips"], r["confidence"])):
            x, y = xy
            rows.append({"mask": r["mask"], "instance_id": r["instance_id"], "instrument": r.get("instrument", ""),
                         "case": r["case"], "status": r["status"], "tip": k + 1,
                         "x": "" if x is None else f"{x:.3f}", "y": "" if y is None else f"{y:.3f}",
                         "confidence": "" if c is None or x is None else f"{c:.4f}"})
    rows += [{"mask": e["mask"], "instance_id": "", "instrument": "", "case": e["case"], "status": e["case"],
              "tip": "", "x": "", "y": "", "confidence": ""} for e in empty]
    return sorted(rows, key=lambda row: order[row["mask"]])  # stable: instruments and tips keep their order


def instruments(
    masks: List[Path] = typer.Argument(..., help="Mask files or folders of masks (any encoding tooltipnet reads)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="ToolTipNet checkpoint: a .ckpt or an "
                                              "exported folder (default: the bundled model)."),
    method: str = typer.Option("model", "--method", help="model (ToolTipNet) or svd (the baseline)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the answers as JSON here."),
    csv_out: Optional[Path] = typer.Option(None, "--csv", help="Also write the answers as CSV here: a row per "
                                           "instrument and tip (mask, instance_id, instrument, case, status, tip, "
                                           "x, y, confidence), and one with no instance_id per mask without any."),
    instances: Optional[Path] = typer.Option(None, "--instances", help="Instance maps that say which pixels are "
                                             "whose (e.g. SAM 2 prompted once per instrument): a folder holding "
                                             "one per mask under the mask's name (any suffix), or one file for "
                                             "one mask. Grey ids, 0 = none. Replaces the splitter's guess."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="True tips of every instrument (COCO .json with "
                                         "one annotation per instrument, SurgPose .yaml with PSM1 and PSM3, or "
                                         ".csv): score each true instrument against the one matched to it."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Folder for one picture per mask: each "
                                           "instrument outlined with its id, its tips marked."),
    mask_encoding: str = mask_encoding_option(),
    palette: Optional[str] = palette_option(),
    runtime: str = runtime_option(),
    confidence_calibration: Optional[str] = calibration_option(),
    device: str = device_option(),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first mask that cannot be read instead of "
                                "skipping it."),
    progress: bool = progress_option("the lines per instrument print above it"),
) -> None:
    """Split each mask into instruments and find each one's tips; one line per instrument with its case."""
    import json
    import sys

    import numpy as np
    from tqdm import tqdm

    from tooltipnet.errors import InputError
    from tooltipnet.eval.instruments import InstrumentEvaluation
    from tooltipnet.instances import detect_instances
    from tooltipnet.io.atomic import write_csv_atomic, write_text_atomic
    from tooltipnet.io.keypoints import frame_matcher, read_instrument_tips
    from tooltipnet.io.masks import (
        SwappedPartsCheck, collect_mask_files, instance_map_path, optional_palette, read_instance_map,
        read_mask_instances,
    )

    palette = optional_palette(palette)
    named = palette.instruments if palette is not None else ()  # the palette says whose part each value is
    if named and instances is not None:
        raise InputError(f"--instances and a --palette that names instruments ({', '.join(named)}): give one way "
                         f"to tell the instruments apart")
    if method not in ("model", "svd"):
        raise InputError(f"--method {method!r}: choose model or svd")
    if method == "svd" and checkpoint is not None:
        raise InputError("--checkpoint goes with --method model; the SVD baseline has no weights")
    masks = collect_mask_files(masks)
    if instances is not None and instances.is_file() and len(masks) != 1:
        raise InputError(f"--instances {instances} is one file but {len(masks)} masks were given: pass a folder")
    maps = {path: instance_map_path(instances, path) for path in masks} if instances is not None else {}
    true_tips, truth_issues = read_instrument_tips(truth) if truth is not None else ({}, [])
    # Before any detection: masks that meet none of the truth's frames would all go unscored.
    match = frame_matcher([p.name for p in masks], true_tips, str(masks[0].parent) if masks else "", str(truth),
                          truth_issues) if truth is not None else None
    evaluation = InstrumentEvaluation() if truth is not None else None
    unscored = []
    if overlay is not None:
        import cv2

        from tooltipnet.io.atomic import atomic_path
        from tooltipnet.models.predict import draw_instances_overlay

        if overlay.exists() and not overlay.is_dir():
            raise InputError(f"--overlay {overlay}: exists and is not a folder")
        overlay.mkdir(parents=True, exist_ok=True)
    from tooltipnet.downstream.tracking import load_detector

    # the bundled weights where no checkpoint is given
    detector = load_detector(method, checkpoint, device=device, runtime=runtime,
                             calibration=confidence_calibration)
    name = "svd" if method == "svd" else f"tooltipnet:{checkpoint.name if checkpoint is not None else 'bundled'}"
    records = []
    swapped = SwappedPartsCheck()
    skipped = []  # as predict, baseline and evaluate skip them
    empty = []  # masks in which no instrument was found, for the CSV
    interrupted = False  # Ctrl-C: what was answered is still written below
    try:
        for path in tqdm(masks, desc="detect", unit="mask", disable=not progress or len(masks) < 2):
            try:
                labels, palette_map = read_mask_instances(path, mask_encoding, palette)
                instance_map = read_instance_map(maps[path]) if path in maps else palette_map
            except InputError as exc:
                if strict or len(masks) == 1:
                    raise
                skipped.append(path.name)
                tqdm.write(f"skipped {exc}", file=sys.stderr)
                continue
            swapped.add(path.name, labels)
            split, results = detect_instances(labels, detector, instance_map=instance_map)
            if path in maps and split.dropped_px:
                tqdm.write(f"{path}: {split.dropped_px} labelled pixels lie in no instrument of {maps[path].name}")
            if not results:
                tqdm.write(f"{path}: no instrument ({split.case})")
                empty.append({"mask": str(path), "case": split.case})
            if overlay is not None:
                with atomic_path(overlay / f"{path.stem}.png") as tmp:
                    cv2.imwrite(str(tmp), np.ascontiguousarray(draw_instances_overlay(labels, results)[:, :, ::-1]))
            matched: dict[int, object] = {}
            if evaluation is not None:
                truth_key = match(path.name)
                if truth_key in true_tips:
                    for m in evaluation.add_frame(path.name, results, true_tips[truth_key]):
                        if m.instance_id is not None:
                            matched[m.instance_id] = m
                else:
                    unscored.append(path.name)
            for r in results:
                tips = "  ".join(f"({x:.1f}, {y:.1f})" for x, y in r.prediction.tips) if r.prediction.answered \
                    else "no tip"
                conf = " ".join(f"{c:.2f}" for c in r.prediction.confidence) if r.prediction.answered else ""
                note = f"  [{r.note}]" if r.note else ""
                called = f" ({named[r.instance_id - 1]})" if named else ""
                tqdm.write(f"{path}: instrument {r.instance_id}{called} case={r.case} status={r.status} {tips} "
                           f"{conf}{note}")
                records.append({"mask": str(path),
                                "instances": str(maps[path]) if path in maps else "palette" if named else "splitter",
                                "frame_case": split.case, "instance_id": r.instance_id,
                                **({"instrument": named[r.instance_id - 1]} if named else {}),
                                "case": r.case, "status": r.status,
                                "tips": np.where(np.isfinite(r.prediction.tips), r.prediction.tips, None).tolist(),
                                "confidence": [None if not np.isfinite(c) else float(c)
                                               for c in r.prediction.confidence],
                                "entry": [None if not np.isfinite(v) else float(v) for v in r.instance.entry],
                                "note": r.note})
                if r.instance_id in matched:
                    m = matched[r.instance_id]
                    records[-1].update(true_index=m.true_index, rmse=None if not np.isfinite(m.rmse) else m.rmse)
    except KeyboardInterrupt:
        interrupted = True
    swap = swapped.warning()
    if swap:
        typer.echo(f"warning: {swap}", err=True)
    if interrupted and not records and not empty:
        raise KeyboardInterrupt
    if skipped and len(skipped) == len(masks):
        raise InputError(f"none of the {len(masks)} masks could be read (each is named above)")
    result = {"detector": name, "instruments": records, **({"skipped_unreadable": skipped} if skipped else {})}
    if evaluation is not None:
        scores = evaluation.to_dict()
        result["evaluation"] = {**scores, "masks_without_truth": unscored,
                                "truth_issues": [str(i) for i in truth_issues]}
        scored = len(masks) - len(unscored) - len(skipped)
        typer.echo(f"{scores['true_instruments']} true instruments in {scored} masks: accuracy "
                   f"{scores['accuracy']:.3f} (< {scores['threshold_px']:g} px), coverage {scores['coverage']:.3f}, "
                   f"RMSE mean {scores['rmse_mean']:.2f} / median {scores['rmse_median']:.2f} px; "
                   f"{scores['extra_answers']} answers matched to no true instrument; "
                   + ", ".join(f"{k} {v}" for k, v in sorted(scores["statuses"].items())))
        if unscored:
            typer.echo(f"{len(unscored)} masks have no ground truth in {truth.name} (not scored): "
                       + ", ".join(unscored[:5]) + (" ..." if len(unscored) > 5 else ""))
    if skipped:
        were = "1 mask could not be read and was" if len(skipped) == 1 else f"{len(skipped)} masks could not be " \
            "read and were"
        typer.echo(f"{were} skipped" + (" (not scored)" if truth else ""), err=True)
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(result, indent=1) + "\n")
        typer.echo(f"wrote {json_out}")
    if csv_out is not None:
        write_csv_atomic(csv_out, INSTRUMENT_COLUMNS, instrument_rows(records, empty))
        typer.echo(f"wrote {csv_out}")
    if interrupted:
        done = len({r["mask"] for r in records} | {e["mask"] for e in empty}) + len(skipped)
        typer.echo(f"interrupted after {done} of {len(masks)} masks" + (
            ": their answers are in " + " and ".join(str(f) for f in (json_out, csv_out) if f is not None)
            if json_out is not None or csv_out is not None else ""), err=True)
        raise KeyboardInterrupt


def calibrate(
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Held-out dataset folder (tooltipnet simulate)."),
    masks: Optional[Path] = typer.Option(None, "--masks", help="Or: a folder of your own held-out masks (any "
                                         "encoding), with --truth."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="True tips of --masks (COCO .json, SurgPose .yaml "
                                         "or .csv)."),
    split: str = typer.Option("test", "--split", help="test, train or all."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="ToolTipNet checkpoint to calibrate "
                                              "(default: the SVD baseline with its consistency confidence)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Calibration JSON (default: beside the checkpoint, "
                                       "or ./svd.calibration.json: never inside the data). Fitted on clean "
                                       "masks, write it beside the checkpoint as <stem>.calibration-clean.json: "
                                       "--calibration clean reads it there."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Reliability plot PNG (default: beside --out)."),
    method: str = typer.Option("isotonic", "--method", help="isotonic or platt."),
    confidence: str = typer.Option("shape", "--confidence", help="Raw confidence of the SVD baseline: shape "
                                   "(its jaws' elongation and balance) or consistency (stability under mild "
                                   "flaws, slower). A checkpoint brings its own."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Use the first N frames only."),
    progress: bool = progress_option(),
    mask_encoding: str = mask_encoding_option("--masks"),
    palette: Optional[str] = palette_option("--masks"),
    device: str = device_option("the network of --checkpoint"),
) -> None:
    """Fit the confidence calibration (P(tip within 10 px)) on held-out masks; write it and its reliability plot."""
    # Imports of heavy modules stay inside the command so `tooltipnet --help` is fast.
    import numpy as np
    from tqdm import tqdm

    from tooltipnet.errors import InputError
    from tooltipnet.eval.calibration import (
        calibration_path,
        consistency_confidence,
        expected_calibration_error,
        fit_tip_calibration,
        plot_reliability,
        svd_shape_confidence,
        tip_hits,
    )
    from tooltipnet.eval.truth import load_dataset_dir, load_mask_folder

    if confidence not in ("shape", "consistency"):
        raise InputError(f"--confidence {confidence!r}: choose shape or consistency")
    from tooltipnet.downstream.tracking import load_detector

    # The SVD baseline where no checkpoint is given; the map is fitted to the model's raw confidence.
    if checkpoint is None and device != "cpu":
        raise InputError(f"--device {device}: without --checkpoint the SVD baseline is calibrated, and it runs on "
                         "the CPU")
    detector = load_detector("svd" if checkpoint is None else "model", checkpoint, calibrated=False, device=device)
    name = f"svd+{confidence}" if checkpoint is None else f"tooltipnet:{checkpoint.name}"
    if (dataset is None) == (masks is None) or (masks is None) != (truth is None):
        raise InputError("give --dataset DIR, or --masks DIR with --truth FILE")
    if dataset is not None:
        held_out = load_dataset_dir(dataset, split, limit=limit)
        where = f"--dataset {dataset}: no frames in split {split!r}"
    else:
        held_out = load_mask_folder(masks, truth, mask_encoding=mask_encoding, palette=palette, limit=limit)
        where = f"--masks {masks}: no mask with true tips in {truth}"
        dataset = masks
    if not held_out.frames:
        raise InputError(where)
    preds, trues, confs = [], [], []
    for k, frame in enumerate(tqdm(held_out.frames, desc="calibrate", unit="mask", disable=not progress)):
        labels, _ = held_out.read_labels(frame)
        p = detector(labels)
        if checkpoint is None and p.answered:
            p = svd_shape_confidence(labels, p) if confidence == "shape" else \
                consistency_confidence(detector, labels, p, seed=k)
        preds.append(p.tips)
        trues.append(frame.tips)
        confs.append(p.confidence)
    pred, true, conf = np.array(preds), np.array(trues), np.array(confs)
    calib = fit_tip_calibration(conf, pred, true, method=method,
                                source={"detector": name, "dataset": str(dataset), "split": split})
    if out is None:
        out = calibration_path(checkpoint) if checkpoint is not None else Path("svd.calibration.json")
    calib.save(out)
    answered = np.isfinite(pred).all(axis=(1, 2)) & np.isfinite(conf).all(axis=1)
    raw, hit = conf[answered].ravel(), tip_hits(pred, true)[answered].ravel()
    plot_path = plot if plot is not None else out.with_name(out.name.replace(".json", "") + ".png")
    plot_reliability(plot_path, {"raw": (raw, hit), "calibrated": (calib.tip(raw), hit)},
                     title=f"{name} on {dataset.name} ({split}, fitted here)")
    typer.echo(f"wrote {out} and {plot_path}: {int(answered.sum())} answered frames, tip ECE "
               f"{expected_calibration_error(raw, hit):.3f} raw -> {calib.metrics['fit_tip_ece']:.3f} calibrated "
               f"(on the fitting frames; measure on other frames for an honest figure)")


#: Encodings that merge-parts and convert-masks write.
WRITTEN_ENCODINGS = ("indexed", "endovis", "colour")


def _written_encoding_option(flag: str):
    return typer.Option("indexed", flag, help="Encoding of the masks written: indexed (what training and the "
                        "simulator use), endovis or colour.")


def _sheet_option(what: str):
    return typer.Option(None, "--sheet", help=f"Also draw the first 16 {what} masks in part colours into this PNG, "
                        "to check them at a glance.")


def _check_written_encoding(value: str, flag: str) -> None:
    from tooltipnet.errors import InputError

    if value not in WRITTEN_ENCODINGS:
        raise InputError(f"{flag} {value!r}: choose {', '.join(WRITTEN_ENCODINGS[:-1])} or {WRITTEN_ENCODINGS[-1]}")


def merge_parts(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the merged masks (one PNG per frame)."),
    shaft: Optional[Path] = typer.Option(None, "--shaft", help="Folder (or file) of binary shaft masks."),
    wrist: Optional[Path] = typer.Option(None, "--wrist", help="Folder (or file) of binary wrist masks."),
    gripper: Optional[Path] = typer.Option(None, "--gripper", help="Folder (or file) of binary gripper masks."),
    encoding: str = _written_encoding_option("--encoding"),
    sheet: Optional[Path] = _sheet_option("merged"),
    progress: bool = progress_option(),
) -> None:
    """Merge one binary mask per part (SAM 2 prompted once for the shaft, the wrist and the gripper) into one
    part-label mask per frame, which every other command reads. Frames meet by file name; a pixel two parts claim
    goes to the gripper, then the wrist."""
    from tooltipnet.errors import InputError
    from tooltipnet.io.masks import merge_part_folders

    _check_written_encoding(encoding, "--encoding")
    parts = {name: where for name, where in (("shaft", shaft), ("wrist", wrist), ("gripper", gripper))
             if where is not None}
    if "gripper" not in parts:
        raise InputError("give --gripper (and --wrist, --shaft where you have them): the tips are found from it")
    summary = merge_part_folders(parts, out, encoding, progress)
    typer.echo(f"wrote {len(summary.written)} masks to {out}; {summary.overlap_px} pixels claimed by two parts "
               f"went to the gripper, then the wrist; {summary.without_gripper} frames without a gripper")
    lacking = [f"{part} in {n}" for part, n in summary.without_file.items() if n]
    if lacking:
        typer.echo("frames without a file (that part taken as not in view): " + ", ".join(lacking))
    if sheet is not None:
        _mask_sheet(summary.written, sheet, f"merge-parts -> {out}")


def convert_masks(
    masks: List[Path] = typer.Argument(..., help="Mask files or folders of masks."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the converted masks (one PNG per mask, same name)."),
    mask_encoding: str = mask_encoding_option(),
    palette: Optional[str] = palette_option(),
    to: str = _written_encoding_option("--to"),
    sheet: Optional[Path] = _sheet_option("converted"),
    progress: bool = progress_option(),
) -> None:
    """Rewrite masks in another encoding, e.g. SAM 2 object ids (--palette 'gripper=1;wrist=2;shaft=3') as the
    project's indexed labels, so that training folders and every tool read them without options. A palette that
    names instruments ('psm1.gripper=1;...;psm3.gripper=4;...') also writes their instance maps to OUT/instances.
    The masks are never overwritten: --out must be another folder."""
    from tqdm import tqdm

    from tooltipnet.errors import InputError
    from tooltipnet.io.masks import (
        check_output_folder, collect_mask_files, optional_palette, read_mask_instances, write_instance_map, write_mask,
    )

    _check_written_encoding(to, "--to")
    files = collect_mask_files(masks)
    stems = {}
    for f in files:
        if f.stem in stems:
            raise InputError(f"{stems[f.stem]} and {f} would both be written as {f.stem}.png")
        stems[f.stem] = f
    chosen = optional_palette(palette)
    out = check_output_folder(out, files, "is where the masks are; write the converted ones to another folder")
    out.mkdir(parents=True, exist_ok=True)
    named = chosen.instruments if chosen is not None else ()
    for f in tqdm(files, desc="convert", unit="mask", disable=not progress):
        labels, instance_map = read_mask_instances(f, mask_encoding, chosen)
        write_mask(out / f"{f.stem}.png", labels, to)
        if instance_map is not None:
            write_instance_map(out / "instances" / f"{f.stem}.png", instance_map)
    typer.echo(f"wrote {len(files)} {to} masks to {out}")
    if named:
        typer.echo(f"wrote their instance maps to {out / 'instances'}: "
                   + ", ".join(f"{k} is {name}" for k, name in enumerate(named, start=1)))
    if sheet is not None:
        _mask_sheet([out / f"{f.stem}.png" for f in files], sheet, f"convert-masks -> {out}")


def coco_masks(
    annotations: Path = typer.Argument(..., help="COCO JSON with segmentations: a dataset (images, categories, "
                                       "annotations) or a network's results list (then give --images)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the masks: one PNG per image, at its file_name."),
    images: Optional[Path] = typer.Option(None, "--images", help="The COCO dataset whose images and categories a "
                                          "results list refers to."),
    category: List[str] = typer.Option([], "--category", help="PART=NAME: the category (name or id) that is this "
                                       "part, e.g. --category gripper=Claspers; repeat per part. Without it, "
                                       "categories named shaft, wrist, gripper, clasper or jaw are taken."),
    min_score: Optional[float] = typer.Option(None, "--min-score", help="Leave out detections scored below this "
                                              "(default: tooltipnet.io.coco_segmentation.DEFAULT_MIN_SCORE, 0.5)."),
    instance_key: Optional[str] = typer.Option(None, "--instance-key", help="Annotation field (or attributes entry, "
                                               "e.g. track_id) that says which instrument a part belongs to: "
                                               "instance maps are written to OUT/instances as well."),
    encoding: str = _written_encoding_option("--encoding"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace masks already in --out."),
    sheet: Optional[Path] = _sheet_option("written"),
    progress: bool = progress_option(),
) -> None:
    """Write part-label masks from COCO segmentations (polygons or RLE) of the shaft, wrist and gripper, as a
    segmentation network (Detectron2, MMDetection) or a labelling tool (CVAT) exports them. A pixel two parts
    claim goes to the gripper, then the wrist; an image without annotations gets a mask of background."""
    from tooltipnet.errors import InputError
    from tooltipnet.io.coco_segmentation import DEFAULT_MIN_SCORE, CocoPartMasks, write_coco_part_masks

    _check_written_encoding(encoding, "--encoding")
    chosen = {}
    for item in category:
        part, sep, name = item.partition("=")
        if not sep or not part.strip() or not name.strip():
            raise InputError(f"--category {item!r}: write PART=NAME, e.g. gripper=Claspers")
        chosen[part.strip().lower()] = name.strip()
    source = CocoPartMasks(annotations, images_from=images, categories=chosen or None,
                           min_score=DEFAULT_MIN_SCORE if min_score is None else min_score, instance_key=instance_key)
    result = write_coco_part_masks(source, out, encoding, overwrite, progress)
    named = ", ".join(f"{source.category_names[i]!r} -> {part.name.lower()}"
                      for i, part in source.part_of_category.items())
    typer.echo(f"wrote {len(result.written)} masks to {out} from {source.kept_annotations} annotations ({named}); "
               f"{result.overlap_px} pixels claimed by two parts went to the gripper, then the wrist; "
               f"{result.without_gripper} images without a gripper")
    if source.below_score:
        typer.echo(f"left out {source.below_score} detections scored below {source.min_score:g}")
    if source.other_categories:
        typer.echo(f"left out {source.other_categories} annotations of other categories: "
                   + ", ".join(repr(n) for n in source.ignored_categories.values()))
    if result.instance_maps:
        typer.echo(f"wrote {len(result.instance_maps)} instance maps to {out / 'instances'} "
                   f"({len(source.instance_ids)} instruments by {instance_key})")
    if sheet is not None:
        _mask_sheet(result.written, sheet, f"coco-masks -> {out}")


def _mask_sheet(files: List[Path], sheet: Path, title: str, n: int = 16) -> None:
    """A contact sheet of the first ``n`` masks a command wrote, read back from disk as any command will."""
    from tooltipnet.eval.figures import PARTS_LEGEND, contact_sheet, mask_tile
    from tooltipnet.io.masks import read_mask

    shown = files[:n]
    contact_sheet([mask_tile(read_mask(f), [f.name]) for f in shown], sheet,
                  f"{title}: the first {len(shown)} of {len(files)}", legend=PARTS_LEGEND)
    typer.echo(f"wrote {sheet}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""
    app.command("merge-parts")(merge_parts)
    app.command("convert-masks")(convert_masks)
    app.command("coco-masks")(coco_masks)
    app.command("flaws-sheet")(flaws_sheet)
    app.command()(instruments)
    app.command("calibrate-confidence")(calibrate)
