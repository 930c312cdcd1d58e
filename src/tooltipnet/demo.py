"""The main job on the embedded default: detect the tips of the sample masks that ship with the package, compare
them with their ground truth and with the SVD baseline, and write the pictures and tables a person looks at.

The samples are two small tooltipnet datasets in ``tooltipnet/assets/samples/`` (clean simulated masks, and the
same kind of masks with real-mask flaws, see :mod:`tooltipnet.sim.flaws`); ``benchmarks/make_bundle.py``
regenerates them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.prediction import TipPrediction

SAMPLES_DIR = Path(__file__).resolve().parent / "assets" / "samples"
SAMPLE_SETS = ("clean", "flawed")
MODEL_NAME = "ToolTipNet (bundled)"
BASELINE_NAME = "SVD (Yang et al.)"


@dataclass
class DemoResult:
    report: "object"  # tooltipnet.eval.report.Report
    files: dict[str, Path]


def sample_datasets(samples_dir: Path = SAMPLES_DIR) -> dict[str, Path]:
    """The bundled sample sets ``{name: dataset folder}``."""
    sets = {name: samples_dir / name for name in SAMPLE_SETS if (samples_dir / name / "annotations.json").is_file()}
    if not sets:
        raise InputError(f"{samples_dir}: no sample masks found (regenerate them with benchmarks/make_bundle.py)")
    return sets


def write_all_overlays(report, truths, out_dir: Path, method: str) -> dict[str, Path]:
    """One overlay PNG per sample (mask, true and predicted tips) and a contact sheet per sample set."""
    import cv2

    from tooltipnet.eval.figures import contact_sheet, overlay_tile
    from tooltipnet.io.atomic import atomic_path

    files: dict[str, Path] = {}
    for dataset in report.datasets:
        cell = report.cell(dataset, method)
        truth = truths[dataset]
        by_name = {f.name: f for f in truth.frames}
        tiles = []
        for row, name in enumerate(cell.frames):
            labels, _ = truth.read_labels(by_name[name])
            rmse = cell.rmse[row]
            caption = [Path(name).stem, "no tip: " + cell.status[row] if not np.isfinite(rmse) else f"RMSE {rmse:.2f} px"]
            tile = overlay_tile(labels, cell.true[row], cell.pred[row], caption, bool(cell.swapped[row]))
            tiles.append(tile)
            path = out_dir / "overlays" / dataset / f"{Path(name).stem}.png"
            with atomic_path(path) as tmp:
                cv2.imwrite(str(tmp), cv2.cvtColor(tile, cv2.COLOR_RGB2BGR))
        sheet = out_dir / f"overlays_{dataset}.png"
        contact_sheet(tiles, sheet, f"{method} on the bundled {dataset} samples", columns=6)
        files[f"overlays {dataset}"] = sheet
    return files


def run_demo(out_dir: str | Path, detector: Callable[[np.ndarray], TipPrediction] | None = None,
             samples_dir: Path = SAMPLES_DIR, progress: bool = True) -> DemoResult:
    """Detect the tips of every bundled sample with ``detector`` (default: the bundled model) and the SVD baseline;
    write ``report.md``/``report.json``/``pck.png``, worst-frame sheets and an overlay of every sample to ``out_dir``."""
    from tooltipnet.eval.report import evaluate

    if detector is None:
        from tooltipnet.models.detector import TipDetector

        detector = TipDetector.pretrained()
    out_dir = Path(out_dir)
    report, truths = evaluate({MODEL_NAME: detector, BASELINE_NAME: "svd"}, sample_datasets(samples_dir),
                              split="all", progress=progress)
    files = dict(report.write(out_dir, truths, worst=6))
    files.update(write_all_overlays(report, truths, out_dir, MODEL_NAME))
    return DemoResult(report, files)
