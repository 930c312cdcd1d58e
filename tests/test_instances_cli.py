"""The real-mask commands: flaws-sheet, instruments, calibrate-confidence (thin wrappers; the library is tested
in test_flaws, test_instances and test_calibration)."""

from __future__ import annotations

import json

import cv2
import numpy as np
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.sim.multi import compose_instruments, drawn_instrument

runner = CliRunner()
SIZE = (320, 256)


def _two_instrument_png(path):
    left = drawn_instrument(SIZE, pivot=(110, 150), shaft_angle=-0.3, shaft_width=30, opening=0.5)
    right = drawn_instrument(SIZE, pivot=(220, 110), shaft_angle=np.pi + 0.4, shaft_width=30, opening=0.8)
    cv2.imwrite(str(path), compose_instruments([left.labels, right.labels]))
    return left, right


def test_instruments_prints_one_line_per_instrument_and_writes_json(tmp_path):
    mask = tmp_path / "pair.png"
    _two_instrument_png(mask)
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((64, 64), np.uint8))
    out = tmp_path / "answers.json"
    result = runner.invoke(app, ["instruments", str(mask), str(empty), "--json", str(out)])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if ": instrument " in line]
    assert len(lines) == 2 and "instrument 1" in lines[0] and "instrument 2" in lines[1]
    assert "no instrument" in result.output
    data = json.loads(out.read_text())
    assert data["detector"] == "svd" and [r["instance_id"] for r in data["instruments"]] == [1, 2]
    assert all(r["status"] == "ok" and None not in sum(r["tips"], []) for r in data["instruments"])


def test_instruments_bad_input_is_one_line(tmp_path):
    result = runner.invoke(app, ["instruments", str(tmp_path / "missing.png")])
    assert result.exit_code == 2
    assert result.output.strip().startswith("error:") and "missing.png" in result.output
    assert "Traceback" not in result.output


def test_flaws_sheet_from_a_dataset_folder(tmp_path):
    masks = tmp_path / "ds" / "masks"
    masks.mkdir(parents=True)
    for k in range(3):
        inst = drawn_instrument(SIZE, pivot=(150 + 10 * k, 130), shaft_angle=0.5 * k, shaft_width=36)
        cv2.imwrite(str(masks / f"{k:06d}.png"), inst.labels)
    out = tmp_path / "sheet.png"
    result = runner.invoke(app, ["flaws-sheet", "--out", str(out), "--dataset", str(tmp_path / "ds"), "--n", "3",
                                 "--columns", "2"])
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[1] == 2 * (2 * 320 + 2 + 6)
    bad = runner.invoke(app, ["flaws-sheet", "--out", str(out), "--dataset", str(tmp_path)])
    assert bad.exit_code == 2 and "no masks" in bad.output


def test_calibrate_confidence_on_a_folder_of_masks_with_their_truth(tmp_path):
    from tooltipnet.eval.calibration import TipCalibration
    from tooltipnet.training.synthetic import write_synthetic_dataset

    data = write_synthetic_dataset(tmp_path / "d", 12, seed=5, size=(128, 128))
    out = tmp_path / "svd.calibration.json"
    r = runner.invoke(app, ["calibrate-confidence", "--masks", str(data / "masks"), "--truth",
                            str(data / "annotations.json"), "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "calibrate:" not in r.output  # no progress bar in logs
    calib = TipCalibration.load(out)
    assert calib.tip.n > 0 and (tmp_path / "svd.calibration.png").is_file()
    p = calib.tip(np.linspace(0, 1, 11))
    assert np.all(np.diff(p) >= -1e-12) and np.all((p >= 0) & (p <= 1))  # a probability, monotone in the raw score
    both = runner.invoke(app, ["calibrate-confidence", "--masks", str(data / "masks"), "--dataset", str(data)])
    assert both.exit_code == 2 and "give --dataset DIR, or --masks DIR with --truth FILE" in both.output
