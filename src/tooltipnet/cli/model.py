"""Commands of the model area: ``train``, ``predict``, ``export``. Thin: parse, call the library, print."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from tooltipnet.cli import (
    calibration_option, device_option, mask_encoding_option, palette_option, progress_option, runtime_option,
)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""

    @app.command()
    def train(
        data: List[Path] = typer.Option(..., "--data", help="Dataset folder (simulated or real); repeat to mix."),
        out: Path = typer.Option(..., "--out", "-o", help="Run folder: config, checkpoints, logs."),
        config: Optional[Path] = typer.Option(None, "--config", help="YAML config, e.g. configs/cpu.yaml."),
        set_: List[str] = typer.Option([], "--set", help="Override a config key: --set train.lr=1e-4 (repeatable)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
        devices: Optional[int] = typer.Option(None, "--devices", help="Devices per node (DDP when > 1)."),
        num_nodes: Optional[int] = typer.Option(None, "--num-nodes", help="Machines (DDP when > 1)."),
        no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar (logs only)."),
    ) -> None:
        """Train ToolTipNet on simulated and/or real masks."""
        from tooltipnet.training.run import main_process, train as run_training

        best = run_training(str(config) if config else None, [str(d) for d in data], out, set_, resume, devices,
                            num_nodes, progress=not no_progress)
        if main_process():
            typer.echo(f"best checkpoint: {best}")

    @app.command()
    def predict(
        masks: List[Path] = typer.Argument(..., help="Mask files or folders of masks (any encoding read_mask knows)."),
        out: Path = typer.Option(..., "--out", "-o", help="Folder for predictions.csv, predictions.json, overlays/."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Exported folder, .safetensors or "
                                                  ".ckpt; default: the bundled model."),
        overlay: bool = typer.Option(False, "--overlay", help="Also draw each mask with its predicted tips."),
        batch_size: int = typer.Option(16, "--batch-size", min=1, help="Masks per forward pass."),
        mask_encoding: str = mask_encoding_option(),
        palette: Optional[str] = palette_option(),
        strict: bool = typer.Option(False, "--strict", help="Stop at the first mask that cannot be read "
                                    "or holds no gripper, instead of skipping it or writing a no-answer row."),
        threads: int = typer.Option(2, "--threads", min=1, help="CPU threads."),
        progress: bool = progress_option(),
        min_confidence: Optional[float] = typer.Option(None, "--min-confidence", min=0.0, max=1.0,
                                                       help="Answer 'no tip' where the calibrated chance of both "
                                                       "tips within 10 px is lower (e.g. 0.5)."),
        precision: str = typer.Option("32", "--precision", help="32, or bf16 (autocast; faster on CPUs with bf16 "
                                      "units, tips move by ~0.02 px median)."),
        runtime: str = runtime_option(),
        confidence_calibration: Optional[str] = calibration_option(),
        device: str = device_option("the torch runtime's network"),
    ) -> None:
        """Find the two jaw tips in each mask: CSV and COCO JSON, in the pixels of each original mask, with a
        calibrated confidence per tip when the model carries a calibration (the bundled one does)."""
        from tooltipnet.models.predict import predict_files

        summary = predict_files(masks, out, checkpoint, overlay, batch_size, mask_encoding, strict, threads,
                                progress, min_confidence, precision, runtime, device, palette,
                                confidence_calibration)
        typer.echo(summary)

    @app.command()
    def export(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="Training checkpoint (.ckpt) or exported folder."),
        out: Path = typer.Option(..., "--out", "-o", help="Folder for model.safetensors + model.json (+ model.onnx)."),
        onnx: bool = typer.Option(False, "--onnx", help="Also write the whole pipeline as ONNX (model.onnx)."),
        int8: bool = typer.Option(False, "--int8", help="With --onnx: also an int8 pipeline (model.int8.onnx; "
                                  "about 2x faster on CPUs with VNNI/AMX; predict --runtime onnx-int8)."),
        calibration_masks: List[Path] = typer.Option([], "--calibration-masks", help="Masks or folders that set "
                                                     "the int8 ranges; default: the bundled clean and flawed "
                                                     "samples."),
    ) -> None:
        """Export weights as safetensors + JSON config (no pickle), optionally ONNX (float32, int8)."""
        from tooltipnet.errors import InputError
        from tooltipnet.models.detector import TipDetector
        from tooltipnet.models.export import INT8_ONNX_NAME, ONNX_NAME, export_onnx, export_onnx_int8, export_weights

        if int8 and not onnx:
            raise InputError("--int8 is an ONNX export: add --onnx")
        detector = TipDetector.from_checkpoint(checkpoint)
        weights = export_weights(detector, out)
        typer.echo(f"wrote {weights} and {weights.with_suffix('.json')}")
        if onnx:
            typer.echo(f"wrote {export_onnx(detector, out / ONNX_NAME)}")
        if int8:
            from tooltipnet.demo import SAMPLES_DIR
            from tooltipnet.io.masks import collect_mask_files, read_mask

            sources = calibration_masks or [SAMPLES_DIR / "clean" / "masks", SAMPLES_DIR / "flawed" / "masks"]
            masks = [read_mask(f) for f in collect_mask_files(sources)]
            typer.echo(f"wrote {export_onnx_int8(detector, out / INT8_ONNX_NAME, masks)} "
                       f"(int8, calibrated on {len(masks)} masks)")
