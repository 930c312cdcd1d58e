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
