"""``tooltipnet evaluate`` (the report) and ``tooltipnet baseline`` (the SVD method on masks)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from tooltipnet.cli import calibration_option, device_option, mask_encoding_option, palette_option, progress_option


def _ground_truth(dataset, masks, truth, split, strict, mask_encoding, palette, instrument, identity, limit,
                  tips_inside=False):
    from tooltipnet.errors import InputError
    from tooltipnet.eval.report import parse_named
    from tooltipnet.eval.truth import load_dataset_dir, load_mask_folder

    truths = {}
    for name, path in parse_named(dataset, "--dataset").items():
        truths[name] = load_dataset_dir(path, split, name, strict, limit, tips_inside)
    mask_dirs, truth_files = parse_named(masks, "--masks"), parse_named(truth, "--truth")
    if len(mask_dirs) == 1 and len(truth_files) == 1 and set(mask_dirs) != set(truth_files):
        truth_files = {next(iter(mask_dirs)): next(iter(truth_files.values()))}  # one pair needs no names
    for name in set(mask_dirs) ^ set(truth_files):
        which = "--truth" if name in mask_dirs else "--masks"
        raise InputError(f"{which}: nothing named {name!r} to pair with; name both as NAME=PATH")
    for name, folder in mask_dirs.items():
        if name in truths:
            raise InputError(f"--masks: the dataset name {name!r} is already taken")
        truths[name] = load_mask_folder(folder, truth_files[name], name, strict, mask_encoding, palette, instrument,
                                        identity, limit)
    return truths


def _methods(method, checkpoint, predictions, dataset_names, device="cpu", calibration=None):
    from tooltipnet.errors import InputError
    from tooltipnet.eval.report import builtin_methods, parse_named, tooltipnet_method

    methods: dict = {}
    known = builtin_methods()
    if calibration is not None and not checkpoint:
        raise InputError(f"--calibration {calibration}: it calibrates a --checkpoint's confidence; give one")
    for m in method:
        if m not in known:
            raise InputError(f"--method {m!r}: unknown; choose one of {', '.join(known)} (or --checkpoint PATH)")
        methods[m] = m
    for name, path in parse_named(checkpoint, "--checkpoint").items():
        if name in methods:
            raise InputError(f"--checkpoint: the method name {name!r} is already taken")
        methods[name] = tooltipnet_method(path, device, calibration)
    for spec in predictions:
        target, sep, path = spec.rpartition("=")
        if not sep:
            target, path = Path(spec).stem, spec
        name, _, dataset = target.partition("@")
        if dataset and dataset not in dataset_names:
            raise InputError(f"--predictions {spec!r}: no dataset named {dataset!r}")
        entry = methods.setdefault(name, {})
        if not isinstance(entry, dict):
            raise InputError(f"--predictions: the method name {name!r} is already taken")
        if (dataset or None) in entry:
            raise InputError(f"--predictions: {name!r} is given twice for {dataset or 'every dataset'}")
        entry[dataset or None] = path
    return methods


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""

    @app.command()
    def evaluate(
        out: Path = typer.Option(..., "--out", "-o", help="Folder for report.md, report.json, pck.png, worst_*.png."),
        dataset: List[str] = typer.Option([], "--dataset", "-d", help="[NAME=]DIR of a tooltipnet dataset "
                                          "(annotations.json + split.json). Repeat for several."),
        masks: List[str] = typer.Option([], "--masks", help="[NAME=]DIR of masks in any encoding (with --truth)."),
        truth: List[str] = typer.Option([], "--truth", help="[NAME=]FILE true tips for --masks "
                                        "(COCO .json, SurgPose .yaml or .csv)."),
        split: str = typer.Option("test", help="Split of a dataset folder: test, train or all."),
        tips_inside: bool = typer.Option(False, "--tips-inside", help="Keep only frames of a dataset folder whose "
                                         "two true tips lie inside the image (the paper's protocol)."),
        method: List[str] = typer.Option([], "--method", "-m", help="Method to run: svd."),
        checkpoint: List[str] = typer.Option([], "--checkpoint", help="[NAME=]PATH of a ToolTipNet checkpoint "
                                             "to run ('bundled': the package's own model)."),
        predictions: List[str] = typer.Option([], "--predictions", help="Predicted tips (any keypoint format): "
                                              "FILE, METHOD=FILE, or METHOD@DATASET=FILE for one dataset."),
        threshold: float = typer.Option(10.0, help="Accuracy threshold on the per-frame RMSE, px."),
        worst: int = typer.Option(8, help="Worst frames drawn per method and dataset (0: none)."),
        misses: int = typer.Option(0, help="Misses drawn at random per method and dataset, from those whose tips "
                                           "the annotation calls visible (0: none)."),
        strict: bool = typer.Option(False, "--strict", help="Stop at the first bad frame instead of skipping it."),
        mask_encoding: str = mask_encoding_option("--masks"),
        palette: Optional[str] = palette_option("--masks"),
        instrument: str = typer.Option("PSM1", help="SurgPose arm whose tips are read: PSM1 or PSM3."),
        identity: bool = typer.Option(True, help="Whether the true tips of --truth are ordered by jaw."),
        limit: Optional[int] = typer.Option(None, min=1, help="Evaluate only the first N frames of each dataset."),
        progress: bool = progress_option(),
        device: str = device_option("the network of each --checkpoint"),
        calibration: Optional[str] = calibration_option(),
    ) -> None:
        """Evaluate tip detectors against ground truth: Table-1 Markdown, JSON, PCK plot, worst-frame overlays, and
        how far each method's confidence holds (ECE, AUROC, a reliability plot)."""
        from tooltipnet.eval.report import evaluate as run_evaluation
        from tooltipnet.io.masks import optional_palette

        palette = optional_palette(palette, "evaluate")
        truths = _ground_truth(dataset, masks, truth, split, strict, mask_encoding, palette, instrument, identity,
                               limit, tips_inside)
        for name, t in truths.items():
            if t.excluded_tips_outside:
                typer.echo(f"{name}: left out {t.excluded_tips_outside} frame(s) with a true tip outside the image",
                           err=True)
        methods = _methods(method, checkpoint, predictions, set(truths), device, calibration)
        report, truths = run_evaluation(methods, truths, threshold_px=threshold, strict=strict, progress=progress,
                                        instrument=instrument)
        paths = report.write(out, truths, worst, misses)
        typer.echo("\n".join(report.table()))
        n_skipped = sum(len(v) for v in report.skipped.values())
        n_issues = sum(len(c.issues) for c in report.cells.values())
        if n_skipped or n_issues:
            typer.echo(f"{n_skipped} frame(s) skipped, {n_issues} counted as no answer: see {paths['Markdown']}",
                       err=True)
        typer.echo(f"wrote {', '.join(str(p) for p in paths.values())}")

    @app.command()
    def baseline(
        inputs: List[Path] = typer.Argument(..., help="Mask files, folders of masks, or tooltipnet dataset folders."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the tips here (.csv, .json or .yaml); "
                                           "without it they are printed."),
        split: str = typer.Option("all", help="Split of a dataset folder: test, train or all."),
        mask_encoding: str = mask_encoding_option(),
        palette: Optional[str] = palette_option(),
        strict: bool = typer.Option(False, "--strict", help="Stop at the first unreadable mask."),
        progress: bool = progress_option(),
    ) -> None:
        """Find the jaw tips with the SVD baseline of Yang et al. 2025 (no answer without gripper or wrist)."""
        import numpy as np

        from tooltipnet.baseline.run import run_baseline_on_paths
        from tooltipnet.io.masks import optional_palette

        palette = optional_palette(palette, "baseline")
        kps, problems, snapped = run_baseline_on_paths(inputs, split, mask_encoding, palette, strict, progress)
        for problem in problems:
            typer.echo(f"skipped {problem}", err=True)
        if snapped:
            typer.echo(f"{snapped} pixels snapped to the nearest palette colour (lossy masks)", err=True)
        if out is not None:
            from tooltipnet.io.keypoints import write_keypoints

            write_keypoints(out, kps)
            answered = int(np.isfinite(kps.tips).all(axis=(1, 2)).sum())
            typer.echo(f"{answered}/{len(kps)} masks answered; wrote {out}")
        else:
            for name, tips, status in zip(kps.frames, kps.tips, kps.status):
                typer.echo(f"{name}\t{tips[0, 0]:.2f}\t{tips[0, 1]:.2f}\t{tips[1, 0]:.2f}\t{tips[1, 1]:.2f}\t{status}")
