"""Commands that take tips to what users do with them: ``register``, ``triangulate``, ``track``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def register_cmd(
    pairs: Path = typer.Argument(..., help="CSV (source_x..z, target_x..z[, id]) or JSON of corresponding points."),
    scale: bool = typer.Option(False, "--scale/--no-scale", help="Also fit an isotropic scale (Umeyama)."),
    outliers: str = typer.Option("mad", help="Outlier flagging: mad, ransac or none."),
    k: float = typer.Option(4.0, help="mad: flag residuals above k robust sigmas (1.4826 MAD of the components)."),
    min_outlier_distance: float = typer.Option(0.0, help="mad: residuals below this distance are never outliers."),
    ransac_threshold: Optional[float] = typer.Option(None, help="ransac: inlier distance, in the data's units."),
    exclude_outliers: bool = typer.Option(True, "--exclude-outliers/--keep-outliers",
                                          help="Fit on the inliers only (default) or on every pair."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the transform and errors as JSON here."),
    units: str = typer.Option("mm", help="Units of the coordinates, for the printout."),
) -> None:
    """Rigid (or similarity) transform target = s R source + t from point pairs, with FRE, leave-one-out TRE
    and outlier flags."""
    from rich.console import Console
    from rich.table import Table

    from tooltipnet.downstream.registration import read_pairs, register_points
    from tooltipnet.io.atomic import write_text_atomic

    source, target, ids = read_pairs(pairs)
    result = register_points(
        source, target, with_scale=scale, outlier_method=outliers, k=k, ransac_threshold=ransac_threshold,
        exclude_outliers=exclude_outliers, min_outlier_distance=min_outlier_distance, ids=ids,
    )
    console = Console()
    m = result.transform.matrix
    console.print("[bold]target_T_source[/bold] (target = s R source + t):")
    for row in m:
        console.print("  " + "  ".join(f"{v:12.6f}" for v in row))
    console.print(f"scale {result.transform.scale:.6f}, rotation {result.transform.rotation_angle_deg:.3f} deg")
    table = Table("id", f"residual ({units})", f"leave-one-out ({units})", "outlier")
    for p in result.to_dict()["pairs"]:
        loo = "-" if p["loo_error"] is None else f"{p['loo_error']:.3f}"
        table.add_row(p["id"], f"{p['residual']:.3f}", loo, "OUTLIER" if p["outlier"] else "")
    console.print(table)
    console.print(
        f"FRE (RMS over {int(result.used.sum())} pairs used) {result.fre:.3f} {units}; "
        f"leave-one-out TRE (RMS) {result.tre_loo:.3f} {units}; outliers {int(result.outliers.sum())}"
    )
    if out is not None:
        write_text_atomic(out, json.dumps(result.to_dict(), indent=2) + "\n")
        console.print(f"wrote {out}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""
    app.command("register")(register_cmd)
