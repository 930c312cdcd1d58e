from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from tooltipnet.cli import progress_option


def register(app: typer.Typer) -> None:
    """Add ``tooltipnet demo``."""

    @app.command()
    def demo(
        out: Path = typer.Option(Path("out/demo"), "--out", "-o", help="Folder for the report and overlays."),
        checkpoint: Optional[Path] = typer.Option(None, help="Use these weights instead of the bundled model."),
        progress: bool = progress_option(),
    ) -> None:
        """Detect the tips in the bundled sample masks, print a table against their ground truth, write overlays."""
        from rich.console import Console
        from rich.table import Table

        from tooltipnet.demo import BASELINE_NAME, MODEL_NAME, run_demo

        detector = None
        if checkpoint is not None:
            from tooltipnet.models.detector import TipDetector

            detector = TipDetector.from_checkpoint(checkpoint)
        result = run_demo(out, detector, progress=progress)
        table = Table(title="Tips on the bundled samples (pixels of 640x512 masks)")
        table.add_column("samples")
        table.add_column("method")
        for col in ("frames", "RMSE mean", "RMSE median", "acc < 10 px", "coverage", "ms/mask"):
            table.add_column(col, justify="right")
        for dataset in result.report.datasets:
            for method in (MODEL_NAME, BASELINE_NAME):
                cell = result.report.cell(dataset, method)
                s = cell.summary
                ms = f"{cell.ms_per_frame:.1f}" if cell.ms_per_frame is not None else "-"
                table.add_row(dataset, method, str(s.n_frames), f"{s.rmse_mean:.2f}", f"{s.rmse_median:.2f}",
                              f"{s.accuracy:.3f}", f"{s.coverage:.3f}", ms)
        # Piped output gets rich's 80 columns, which wraps every cell of this table; give it room instead.
        console = Console(width=None if sys.stdout.isatty() else 132)
        console.print(table)
        for what, path in result.files.items():
            console.print(f"{what}: {path}")
