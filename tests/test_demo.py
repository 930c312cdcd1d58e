"""The main job on the embedded default: the bundled weights load, beat the baseline on the bundled samples, and
`tooltipnet demo` writes valid pictures and tables."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.demo import BASELINE_NAME, MODEL_NAME, SAMPLE_SETS, SAMPLES_DIR


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_bundled_weights_are_small_safetensors():
    from tooltipnet.models.detector import ASSET_DIR, WEIGHTS_NAME, TipDetector

    weights = ASSET_DIR / WEIGHTS_NAME
    assert weights.is_file() and weights.stat().st_size <= 20e6
    with open(weights, "rb") as f:  # safetensors: an 8-byte header length, then a JSON header; no pickle
        n = int.from_bytes(f.read(8), "little")
        assert json.loads(f.read(n))
    detector = TipDetector.pretrained()
    assert detector.config.backbone
    int8 = ASSET_DIR / "model.int8.onnx"  # its fingerprint matches the weights, or this load raises
    assert int8.stat().st_size <= 8e6 and TipDetector.pretrained(runtime="onnx-int8").runtime == "onnx-int8"


def test_demo_writes_valid_files(demo_run):
    out, output = demo_run
    for name in SAMPLE_SETS:
        assert name in output
        sheet = cv2.imread(str(out / f"overlays_{name}.png"))
        assert sheet is not None and sheet.shape[0] > 200 and sheet.shape[1] > 200
        tiles = sorted((out / "overlays" / name).glob("*.png"))
        assert len(tiles) == len(list((SAMPLES_DIR / name / "masks").glob("*.png")))
        assert all(cv2.imread(str(t)) is not None for t in tiles[:3])
    assert cv2.imread(str(out / "pck.png")) is not None
    markdown = (out / "report.md").read_text()
    assert MODEL_NAME in markdown and BASELINE_NAME in markdown and "| Method |" in markdown


def test_bundled_model_beats_the_baseline_on_the_samples(demo_run):
    out, _ = demo_run
    report = json.loads((out / "report.json").read_text())
    cells = {(d, m): r["summary"] for d, by_method in report["results"].items() for m, r in by_method.items()}
    for name in SAMPLE_SETS:
        model, svd = cells[(name, MODEL_NAME)], cells[(name, BASELINE_NAME)]
        assert model["accuracy"] > svd["accuracy"]
        assert model["rmse_median"] < svd["rmse_median"]
        assert model["coverage"] >= svd["coverage"]
    # Floors a little under what the bundled weights measured on these samples (beside the constants below): a
    # regression in the weights, the decoder or the pixel convention falls below them.
    assert cells[("clean", MODEL_NAME)]["accuracy"] >= CLEAN_ACCURACY_FLOOR
    assert cells[("clean", MODEL_NAME)]["rmse_median"] <= CLEAN_MEDIAN_CEILING_PX
    assert np.isfinite(cells[("flawed", MODEL_NAME)]["rmse_mean"])


CLEAN_ACCURACY_FLOOR = 0.70  # measured 0.875 (21 of 24) with the session 29 bundle (9, 8, 7: 0.833; 6 and 4: 0.875)
CLEAN_MEDIAN_CEILING_PX = 4.0  # measured 2.16 px with the session 29 bundle (9: 1.31; 8: 1.36; 7: 1.63; 6: 1.94; 4: 2.68)


def test_the_bundled_calibration_for_clean_masks_is_the_nearer_one_on_the_clean_samples():
    # The default calibration was fitted on flawed masks, where a raw confidence means fewer hits than on clean
    # ones: on clean masks it runs low (held-out clean masks: tip ECE 0.089 against 0.009 for the clean one,
    # docs/benchmarks.md). Measured on the 24 clean samples: hit rate 0.896, mean confidence 0.775 by the default
    # and 0.866 by the clean calibration.
    from tooltipnet.eval.calibration import TipCalibration, calibration_path, tip_hits
    from tooltipnet.eval.truth import load_dataset_dir
    from tooltipnet.models.detector import ASSET_DIR, TipDetector

    fitted_on = TipCalibration.load(calibration_path(ASSET_DIR, "clean")).source["dataset"]
    assert "clean" in fitted_on  # a set without flaws (reproduce_table1.py: clean_calib1000)
    truth = load_dataset_dir(SAMPLES_DIR / "clean", split="all")
    labels = [truth.read_labels(f)[0] for f in truth.frames]
    true = np.stack([f.tips for f in truth.frames])
    default = TipDetector.pretrained().predict_batch(labels)
    clean = TipDetector.pretrained(calibration="clean").predict_batch(labels)
    hit_rate = tip_hits(np.stack([p.tips for p in default]), true).mean()
    gap_default = abs(np.mean([p.confidence for p in default]) - hit_rate)
    gap_clean = abs(np.mean([p.confidence for p in clean]) - hit_rate)
    assert gap_clean < 0.06 and gap_clean < gap_default - 0.05
    for p, q in zip(default, clean):
        assert np.array_equal(p.tips, q.tips)  # the calibration moves the confidence only
