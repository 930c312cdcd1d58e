"""Commands of the simulator: ``tooltipnet simulate`` writes a dataset, ``tooltipnet show`` draws a contact sheet."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tooltipnet.cli import progress_option


def simulate(
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write the dataset into (created)."),
    num: int = typer.Option(9915, "--num", help="Number of masks (the paper: 9,915)."),
    seed: int = typer.Option(0, "--seed", help="Seed; sample i draws from (seed, i)."),
    workers: int = typer.Option(2, "--workers", help="Processes; the bytes do not depend on it."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a different dataset in --out."),
    realistic: bool = typer.Option(False, "--realistic", help="Add segmentation-like flaws to the masks "
                                   "(tooltipnet.sim.flaws); the tips stay the clean ground truth."),
    instrument: Optional[Path] = typer.Option(None, "--instrument", help="YAML of a URDF instrument "
                                              "(default: the built-in Large Needle Driver)."),
    scene_config: Optional[Path] = typer.Option(None, "--scene-config", help="YAML/JSON of pose-sampler knobs "
                                                "(tooltipnet.sim.scene.SceneConfig fields; the rest keep defaults)."),
    instruments: int = typer.Option(1, "--instruments", help="Instruments per frame: 1, or 2 (poses kept 2 mm "
                                    "apart; also writes instances/ maps and one annotation per instrument)."),
    progress: bool = progress_option(),
) -> None:
    """Simulate part-level masks of the instrument with their true jaw tips (resumes an interrupted run)."""
    from tooltipnet.sim.dataset import DatasetSpec, generate_dataset, split_sizes
    from tooltipnet.sim.scene import SceneConfig

    config = SceneConfig.from_file(scene_config) if scene_config is not None else SceneConfig()
    spec = DatasetSpec(num=num, seed=seed, realistic=realistic, config=config,
                       instrument=str(instrument) if instrument is not None else None, instruments=instruments)
    path = generate_dataset(out, spec, workers=workers, overwrite=overwrite, show_progress=progress)
    n_train, n_test = split_sizes(num)
    typer.echo(f"wrote {num} masks ({n_train} train / {n_test} test) to {out}; annotations: {path}"
               + (f"; instance maps: {out / 'instances'}" if instruments > 1 else ""))


def show(
    folder: Path = typer.Argument(..., help="A dataset folder written by `tooltipnet simulate`."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="PNG to write (default: FOLDER/contact_sheet.png)."),
    n: int = typer.Option(16, "--n", help="Number of samples on the sheet."),
) -> None:
    """Draw a contact sheet of a simulated dataset: part colours, tips marked (circle visible, cross hidden)."""
    from tooltipnet.sim.dataset import write_contact_sheet

    path = write_contact_sheet(folder, out if out is not None else folder / "contact_sheet.png", n)
    typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""
    app.command()(simulate)
    app.command()(show)
