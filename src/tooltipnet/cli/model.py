"""Commands of the model area: ``train``, ``predict``, ``export``. Thin: parse, call the library, print."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""

    @app.command()
    def train(
        data: List[Path] = typer.Option(..., "--data", help="Dataset folder (simulated or real); repeat to mix."),
        out: Path = typer.Option(..., "--out", help="Run folder: config, checkpoints, logs."),
        config: Optional[Path] = typer.Option(None, "--config", help="YAML config, e.g. configs/cpu.yaml."),
        set_: List[str] = typer.Option([], "--set", help="Override a config key: --set train.lr=1e-4 (repeatable)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
        devices: Optional[int] = typer.Option(None, "--devices", help="Devices per node (DDP when > 1)."),
        num_nodes: Optional[int] = typer.Option(None, "--num-nodes", help="Machines (DDP when > 1)."),
        no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar (logs only)."),
    ) -> None:
        """Train ToolTipNet on simulated and/or real masks."""
        from tooltipnet.training.run import train as run_training

        best = run_training(str(config) if config else None, [str(d) for d in data], out, set_, resume, devices,
                            num_nodes, progress=not no_progress)
        typer.echo(f"best checkpoint: {best}")

    @app.command()
    def predict(
        masks: List[Path] = typer.Argument(..., help="Mask files or folders of masks (any encoding read_mask knows)."),
        out: Path = typer.Option(..., "--out", help="Folder for predictions.csv, predictions.json, overlays/."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Exported folder, .safetensors or "
                                                  ".ckpt; default: the bundled model."),
        overlay: bool = typer.Option(False, "--overlay", help="Also draw each mask with its predicted tips."),
        batch_size: int = typer.Option(16, "--batch-size", min=1, help="Masks per forward pass."),
        mask_encoding: str = typer.Option("auto", "--mask-encoding", help="auto, indexed, endovis or colour."),
        strict: bool = typer.Option(False, "--strict", help="Stop at a mask without a gripper instead of "
                                    "writing a no-answer row."),
        threads: int = typer.Option(2, "--threads", min=1, help="CPU threads."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
        min_confidence: Optional[float] = typer.Option(None, "--min-confidence", min=0.0, max=1.0,
                                                       help="Answer 'no tip' where the calibrated chance of both "
                                                       "tips within 10 px is lower (e.g. 0.5)."),
        precision: str = typer.Option("32", "--precision", help="32, or bf16 (autocast; faster on CPUs with bf16 "
                                      "units, tips move by ~0.02 px median)."),
    ) -> None:
        """Find the two jaw tips in each mask: CSV and COCO JSON, in the pixels of each original mask, with a
        calibrated confidence per tip when the model carries a calibration (the bundled one does)."""
        from tooltipnet.models.predict import predict_files

        summary = predict_files(masks, out, checkpoint, overlay, batch_size, mask_encoding, strict, threads,
                                progress, min_confidence, precision)
        typer.echo(summary)

    @app.command()
    def export(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="Training checkpoint (.ckpt) or exported folder."),
        out: Path = typer.Option(..., "--out", help="Folder for model.safetensors + model.json (+ model.onnx)."),
        onnx: bool = typer.Option(False, "--onnx", help="Also write the whole pipeline as ONNX (model.onnx)."),
    ) -> None:
        """Export weights as safetensors + JSON config (no pickle), optionally ONNX."""
        from tooltipnet.models.detector import TipDetector
        from tooltipnet.models.export import ONNX_NAME, export_onnx, export_weights

        detector = TipDetector.from_checkpoint(checkpoint)
        weights = export_weights(detector, out)
        typer.echo(f"wrote {weights} and {weights.with_suffix('.json')}")
        if onnx:
            typer.echo(f"wrote {export_onnx(detector, out / ONNX_NAME)}")
