"""The real-mask commands: flaws-sheet, instruments, calibrate-confidence (thin wrappers; the library is tested
in test_flaws, test_instances and test_calibration)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.sim.multi import compose_instruments, drawn_instrument

runner = CliRunner()
SIZE = (320, 256)
ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "src" / "tooltipnet" / "assets" / "model"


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
    table = tmp_path / "answers.csv"
    result = runner.invoke(app, ["instruments", "--method", "svd", str(mask), str(empty), "--json", str(out),
                                 "--csv", str(table)])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if ": instrument " in line]
    assert len(lines) == 2 and "instrument 1" in lines[0] and "instrument 2" in lines[1]
    assert "no instrument" in result.output
    data = json.loads(out.read_text())
    assert data["detector"] == "svd" and [r["instance_id"] for r in data["instruments"]] == [1, 2]
    assert all(r["status"] == "ok" and None not in sum(r["tips"], []) for r in data["instruments"])
    rows = list(csv.DictReader(table.open()))
    assert [(r["instance_id"], r["tip"]) for r in rows] == [("1", "1"), ("1", "2"), ("2", "1"), ("2", "2"), ("", "")]
    for r, (instrument, tip) in zip(rows, [(0, 0), (0, 1), (1, 0), (1, 1)]):
        assert r["mask"] == str(mask) and r["status"] == "ok"
        assert np.allclose([float(r["x"]), float(r["y"])], data["instruments"][instrument]["tips"][tip], atol=1e-3)
    assert rows[-1]["mask"] == str(empty) and rows[-1]["case"] == "empty" and rows[-1]["x"] == ""


def test_instruments_takes_instance_maps_that_separate_what_the_splitter_cannot(tmp_path):
    under = drawn_instrument(SIZE, pivot=(150, 128), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=(185, 120), shaft_angle=-2.2, shaft_width=30, opening=0.6)
    (tmp_path / "masks").mkdir()
    (tmp_path / "ids").mkdir()
    cv2.imwrite(str(tmp_path / "masks" / "000001.png"), compose_instruments([under.labels, over.labels]))
    ids = np.where(over.labels > 0, 2, np.where(under.labels > 0, 5, 0)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "ids" / "000001.png"), ids)
    out = tmp_path / "answers.json"
    mask = str(tmp_path / "masks" / "000001.png")
    alone = runner.invoke(app, ["instruments", "--method", "svd", mask])
    assert alone.exit_code == 0 and alone.output.count(": instrument ") == 1  # the splitter sees one blob
    result = runner.invoke(app, ["instruments", "--method", "svd", mask, "--instances", str(tmp_path / "ids"), "--json", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert [(r["instance_id"], r["status"]) for r in data["instruments"]] == [(2, "ok"), (5, "ok")]
    assert all(r["instances"].endswith("000001.png") for r in data["instruments"])
    for record, truth in zip(data["instruments"], (over, under)):
        tips = np.array(record["tips"])
        err = min(np.linalg.norm(t - truth.tips, axis=1).max() for t in (tips, tips[::-1]))
        assert err < 10.0
    # The picture: each instrument outlined, its tips marked in the predicted-tip colours.
    shown = runner.invoke(app, ["instruments", "--method", "svd", mask, "--instances", str(tmp_path / "ids"), "--overlay",
                                str(tmp_path / "over")])
    assert shown.exit_code == 0, shown.output
    picture = cv2.imread(str(tmp_path / "over" / "000001.png"))[:, :, ::-1]
    assert picture.shape == (SIZE[1], SIZE[0], 3)
    white = (picture == 255).all(axis=2)
    assert white[ids == 2].sum() > 50 and white[ids == 5].sum() > 50 and white[ids == 0].sum() < 0.1 * white.sum()
    from tooltipnet.labels import TIP_COLOURS_PRED

    for colour in TIP_COLOURS_PRED:
        assert (picture == colour).all(axis=2).sum() >= 2  # one mark per instrument
    # A map missing for a mask, or one file for two masks: one line, before any mask is read.
    missing = runner.invoke(app, ["instruments", "--method", "svd", mask, "--instances", str(tmp_path / "masks" / "..")])
    assert missing.exit_code == 2 and "no instance map for 000001.png" in missing.output
    two = runner.invoke(app, ["instruments", "--method", "svd", mask, mask, "--instances", str(tmp_path / "ids" / "000001.png")])
    assert two.exit_code == 2 and "pass a folder" in two.output and "Traceback" not in two.output


def test_instruments_scores_every_true_instrument_against_surgpose_truth(tmp_path):
    import yaml

    (tmp_path / "masks").mkdir()
    (tmp_path / "ids").mkdir()
    apart = _two_instrument_png(tmp_path / "masks" / "000000.png")
    under = drawn_instrument(SIZE, pivot=(150, 128), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=(185, 120), shaft_angle=-2.2, shaft_width=30, opening=0.6)
    cv2.imwrite(str(tmp_path / "masks" / "000001.png"), compose_instruments([under.labels, over.labels]))
    cv2.imwrite(str(tmp_path / "masks" / "000002.png"), np.zeros(SIZE[::-1], np.uint8))  # no truth for it
    cv2.imwrite(str(tmp_path / "ids" / "000000.png"),
                np.where(apart[1].labels > 0, 2, np.where(apart[0].labels > 0, 1, 0)).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "ids" / "000001.png"),
                np.where(over.labels > 0, 2, np.where(under.labels > 0, 1, 0)).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "ids" / "000002.png"), np.zeros(SIZE[::-1], np.uint8))
    frames = {"000000": (apart[0], apart[1]), "000001": (under, over)}
    doc = {name: {4: a.tips[0].tolist(), 5: a.tips[1].tolist(), 11: b.tips[0].tolist(), 12: b.tips[1].tolist()}
           for name, (a, b) in frames.items()}
    truth = tmp_path / "keypoints.yaml"
    truth.write_text(yaml.safe_dump(doc))
    scores = {}
    for label, extra in (("splitter", []), ("maps", ["--instances", str(tmp_path / "ids")])):
        out = tmp_path / f"{label}.json"
        result = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "masks"), "--truth", str(truth), "--json",
                                     str(out), *extra])
        assert result.exit_code == 0, result.output
        assert "4 true instruments in 2 masks" in result.output and "1 masks have no ground truth" in result.output
        scores[label] = json.loads(out.read_text())["evaluation"]
    # Masks named otherwise than the truth's frames (frame_000001 against 000001) meet them by their numbers.
    (tmp_path / "renamed").mkdir()
    for f in (tmp_path / "masks").iterdir():
        (tmp_path / "renamed" / f"frame_{f.name}").write_bytes(f.read_bytes())
    result = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "renamed"), "--truth", str(truth)])
    assert result.exit_code == 0 and "4 true instruments in 2 masks" in result.output, result.output
    # Names that meet neither way: one error before anything is detected.
    (tmp_path / "lettered").mkdir()
    for f, letter in zip(sorted((tmp_path / "masks").iterdir()), "abc"):
        (tmp_path / "lettered" / f"take_{letter}.png").write_bytes(f.read_bytes())
    result = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "lettered"), "--truth", str(truth)])
    assert result.exit_code == 2 and "none of its 2 frames matches one of the 3 masks" in result.output
    assert "instrument 1" not in result.output
    # The splitter runs the interlocked pair together: one of its true instruments has nothing matched to it.
    assert scores["splitter"]["true_instruments"] == 4 and scores["splitter"]["accuracy"] <= 0.75
    assert scores["maps"]["accuracy"] == 1.0 and scores["maps"]["statuses"] == {"ok": 4}
    assert scores["maps"]["masks_without_truth"] == ["000002.png"]
    data = json.loads((tmp_path / "maps.json").read_text())
    assert all(r["rmse"] < 10 for r in data["instruments"])
    # A bar over the masks unless --no-progress; the line per instrument prints either way.
    for extra, bar in (([], True), (["--no-progress"], False)):
        result = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "masks"), *extra])
        assert result.exit_code == 0 and ("%|" in result.output) == bar, result.output
        assert result.output.count(": instrument ") >= 3, result.output


def test_instruments_bad_input_is_one_line(tmp_path):
    result = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "missing.png")])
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


def test_instruments_runs_the_bundled_model_by_default(tmp_path):
    from tooltipnet.demo import SAMPLES_DIR

    mask = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[0]
    out = tmp_path / "a.json"
    result = runner.invoke(app, ["instruments", str(mask), "--json", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["detector"] == "tooltipnet:bundled" and data["instruments"][0]["status"] == "ok"
    bad = runner.invoke(app, ["instruments", str(mask), "--method", "svd", "--checkpoint", str(tmp_path)])
    assert bad.exit_code == 2 and "goes with --method model" in bad.output


def test_predict_warns_in_one_line_when_masks_hold_several_instruments(tmp_path):
    from tooltipnet.demo import SAMPLES_DIR

    (tmp_path / "m").mkdir()
    _two_instrument_png(tmp_path / "m" / "pair.png")
    singles = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:2]
    for mask in singles:
        (tmp_path / "m" / mask.name).write_bytes(mask.read_bytes())
    result = runner.invoke(app, ["predict", str(tmp_path / "m"), "--out", str(tmp_path / "o"), "--no-progress"])
    assert result.exit_code == 0, result.output
    warned = [line for line in result.output.splitlines() if "several instruments" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: 1 of 3 masks") and "(pair.png)" in warned[0]
    assert "tooltipnet instruments" in warned[0] and "3 of 3 masks answered" in result.output
    alone = runner.invoke(app, ["predict", *map(str, singles), "--out", str(tmp_path / "o2"), "--no-progress"])
    assert alone.exit_code == 0 and "several instruments" not in alone.output


def test_predict_and_instruments_skip_the_masks_they_cannot_read_and_answer_the_rest(tmp_path):
    from tooltipnet.demo import SAMPLES_DIR

    (tmp_path / "m").mkdir()
    good = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:2]
    for mask in good:
        (tmp_path / "m" / mask.name).write_bytes(mask.read_bytes())
    (tmp_path / "m" / "broken.png").write_bytes(good[0].read_bytes()[:300])  # cut off mid-file
    whole = np.zeros((64, 80), np.uint8)
    whole[20:40, 10:70] = 255  # one binary mask of the whole instrument: no parts to read
    cv2.imwrite(str(tmp_path / "m" / "binary.png"), whole)
    result = runner.invoke(app, ["predict", str(tmp_path / "m"), "--out", str(tmp_path / "o"), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "2 of 4 masks answered (2 skipped: could not be read)" in result.output
    skipped = [line for line in result.output.splitlines() if line.startswith("skipped ")]
    assert len(skipped) == 2 and "broken.png: not a readable image" in skipped[1]
    assert "binary.png" in skipped[0] and "merge-parts" in skipped[0]
    rows = (tmp_path / "o" / "predictions.csv").read_text().strip().splitlines()[1:]
    assert sorted({row.split(",")[0] for row in rows}) == [str(tmp_path / "m" / m.name) for m in good]
    strict = runner.invoke(app, ["predict", str(tmp_path / "m"), "--out", str(tmp_path / "o2"), "--no-progress",
                                 "--strict"])
    assert strict.exit_code == 2 and not (tmp_path / "o2" / "predictions.csv").exists()
    errors = [line for line in strict.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "binary.png" in errors[0]
    none = runner.invoke(app, ["predict", str(tmp_path / "m" / "broken.png"), str(tmp_path / "m" / "binary.png"),
                               "--out", str(tmp_path / "o3"), "--no-progress"])
    assert none.exit_code == 2 and "error: none of the 2 masks could be read" in none.output
    found = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "m"), "--no-progress", "--json",
                                str(tmp_path / "i.json")])
    assert found.exit_code == 0, found.output
    assert "2 masks could not be read and were skipped" in found.output
    data = json.loads((tmp_path / "i.json").read_text())
    assert data["skipped_unreadable"] == ["binary.png", "broken.png"]
    assert sorted({Path(r["mask"]).name for r in data["instruments"]}) == [m.name for m in good]
    strict = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "m"), "--no-progress", "--strict"])
    errors = [line for line in strict.output.splitlines() if line.startswith("error: ")]
    assert strict.exit_code == 2 and len(errors) == 1 and "binary.png" in errors[0]


def test_predict_interrupted_keeps_the_answers_it_has(tmp_path, monkeypatch):
    from tooltipnet.demo import SAMPLES_DIR
    from tooltipnet.io.keypoints import read_keypoints
    from tooltipnet.models.detector import TipDetector

    masks = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:3]
    answer = TipDetector.predict_batch
    calls = []

    def interrupted_on_the_second_batch(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as Ctrl-C would, in the middle of the run
        return answer(self, *args, **kwargs)

    monkeypatch.setattr(TipDetector, "predict_batch", interrupted_on_the_second_batch)
    result = runner.invoke(app, ["predict", *map(str, masks), "--out", str(tmp_path / "o"), "--no-progress",
                                 "--batch-size", "1"])
    assert result.exit_code == 130
    assert "interrupted after 1 of 3 masks" in result.output
    kept = read_keypoints(tmp_path / "o" / "predictions.json")
    assert list(kept.frames) == [str(masks[0])] and np.isfinite(kept.tips).all()


def test_instruments_interrupted_writes_what_it_has(tmp_path, monkeypatch):
    import tooltipnet.instances

    masks = []
    for k in range(3):
        masks.append(tmp_path / f"pair{k}.png")
        _two_instrument_png(masks[-1])
    detect = tooltipnet.instances.detect_instances
    calls = []

    def interrupted_on_the_second_mask(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return detect(*args, **kwargs)

    monkeypatch.setattr(tooltipnet.instances, "detect_instances", interrupted_on_the_second_mask)
    result = runner.invoke(app, ["instruments", "--method", "svd", *map(str, masks), "--no-progress", "--json",
                                 str(tmp_path / "a.json"), "--csv", str(tmp_path / "a.csv")])
    assert result.exit_code == 130 and "interrupted after 1 of 3 masks: their answers are in" in result.output
    data = json.loads((tmp_path / "a.json").read_text())
    assert {r["mask"] for r in data["instruments"]} == {str(masks[0])} and len(data["instruments"]) == 2
    assert len((tmp_path / "a.csv").read_text().strip().splitlines()) == 1 + 4


def test_the_python_api_warns_where_a_mask_holds_several_instruments(tmp_path):
    import warnings

    from tooltipnet.demo import SAMPLES_DIR
    from tooltipnet.io.masks import read_mask
    from tooltipnet.models.detector import TipDetector

    _two_instrument_png(tmp_path / "pair.png")
    pair = read_mask(tmp_path / "pair.png")
    single = read_mask(sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[0])
    detector = TipDetector.pretrained()
    with pytest.warns(UserWarning, match=r"1 of 1 masks look as if they hold several instruments \(pair\)"):
        warned_answer = detector.predict(pair, where="pair")
    with pytest.warns(UserWarning, match=r"1 of 2 masks .*\(pair\).*detect_instances"):
        detector.predict_batch([single, pair], wheres=["single", "pair"], check_several=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning where it is not asked for or not due
        unchecked = detector.predict(pair, where="pair", check_several=False)
        detector.predict(single)
        detector.predict_batch([single, pair])
    np.testing.assert_array_equal(warned_answer.tips, unchecked.tips)  # the check warns; it changes no answer


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_commands_that_run_the_model_refuse_a_device_the_machine_lacks_in_one_line(tmp_path):
    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.sim.sequences import default_camera
    from tooltipnet.sim.stereo import endoscope_rig

    mask = tmp_path / "two.png"
    _two_instrument_png(mask)
    sample = ROOT / "src" / "tooltipnet" / "assets" / "samples" / "clean"
    stereo = tmp_path / "StereoCalibrationDVRK.ini"
    write_stereo_calibration(stereo, endoscope_rig(camera=default_camera(*SIZE, 400)).calibration())
    for args in (["instruments", str(mask), "--device", "cuda"],
                 ["track", str(mask), "--out-dir", str(tmp_path / "track"), "--device", "cuda"],
                 ["evaluate", "-d", str(sample), "--split", "all", "--checkpoint", str(BUNDLED), "--out",
                  str(tmp_path / "eval"), "--device", "cuda"],
                 ["calibrate-confidence", "--dataset", str(sample), "--split", "all", "--checkpoint", str(BUNDLED),
                  "--out", str(tmp_path / "calib.json"), "--device", "cuda"],
                 ["triangulate", str(stereo), "--left", str(mask), "--right", str(mask), "--out",
                  str(tmp_path / "tips3d.csv"), "--device", "cuda"]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args[0], result.output)
        lines = result.output.strip().splitlines()
        assert lines[-1].startswith("error:") and "'cuda'" in lines[-1] and "no CUDA GPU" in lines[-1], args[0]
        assert "Traceback" not in result.output
    result = runner.invoke(app, ["instruments", str(mask), "--method", "svd", "--device", "cuda"])
    assert result.exit_code == 2 and "only --method model" in result.output
    result = runner.invoke(app, ["calibrate-confidence", "--dataset", str(sample), "--split", "all", "--out",
                                 str(tmp_path / "calib.json"), "--device", "cuda"])
    assert result.exit_code == 2 and "the SVD baseline is calibrated, and it runs on the CPU" in result.output
    assert not (tmp_path / "track").exists() and not (tmp_path / "eval").exists()
    assert not (tmp_path / "calib.json").exists() and not (tmp_path / "tips3d.csv").exists()


def test_a_palette_that_names_instruments_tells_them_apart_in_one_sam2_mask(tmp_path):
    """SAM 2 prompted once per part of each instrument writes six object ids into one mask. A palette that names
    each instrument's ids gives instruments, and convert-masks, the instance map the splitter cannot guess."""
    from PIL import Image

    from tooltipnet.labels import Part

    under = drawn_instrument(SIZE, pivot=(150, 128), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(SIZE, pivot=(185, 120), shaft_angle=-2.2, shaft_width=30, opening=0.6)
    ids = np.zeros(SIZE[::-1], np.uint8)
    for first, drawn in ((4, under), (1, over)):  # the one over the other last
        for part, offset in ((Part.GRIPPER, 0), (Part.WRIST, 1), (Part.SHAFT, 2)):
            ids[drawn.labels == part] = first + offset
    (tmp_path / "sam2").mkdir()
    Image.fromarray(ids).save(tmp_path / "sam2" / "000001.png")
    palette = "psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=4;psm3.wrist=5;psm3.shaft=6"
    out = tmp_path / "answers.json"
    r = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "sam2"), "--palette", palette, "--json",
                            str(out)])
    assert r.exit_code == 0, r.output
    assert "instrument 1 (psm1)" in r.output and "instrument 2 (psm3)" in r.output
    data = json.loads(out.read_text())["instruments"]
    assert [(d["instance_id"], d["instrument"], d["instances"], d["status"]) for d in data] == [
        (1, "psm1", "palette", "ok"), (2, "psm3", "palette", "ok")]
    for record, truth in zip(data, (over, under)):
        tips = np.array(record["tips"])
        assert min(np.linalg.norm(t - truth.tips, axis=1).max() for t in (tips, tips[::-1])) < 10.0
    # convert-masks writes the part labels and the instance map, which --instances reads to the same answers.
    r = runner.invoke(app, ["convert-masks", str(tmp_path / "sam2"), "--out", str(tmp_path / "masks"), "--palette",
                            palette, "--no-progress"])
    assert r.exit_code == 0 and "1 is psm1, 2 is psm3" in r.output, r.output
    written = np.asarray(Image.open(tmp_path / "masks" / "instances" / "000001.png"))
    np.testing.assert_array_equal(written, np.where(ids == 0, 0, np.where(ids <= 3, 1, 2)))
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "masks" / "000001.png")),
                                  compose_instruments([under.labels, over.labels]))
    again = tmp_path / "again.json"
    r = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "masks" / "000001.png"), "--instances",
                            str(tmp_path / "masks" / "instances"), "--json", str(again)])
    assert r.exit_code == 0, r.output
    assert [d["tips"] for d in json.loads(again.read_text())["instruments"]] == [d["tips"] for d in data]
    # One way to tell the instruments apart; and predict, which answers for one, says where to go.
    r = runner.invoke(app, ["instruments", "--method", "svd", str(tmp_path / "sam2"), "--palette", palette,
                            "--instances", str(tmp_path / "masks" / "instances")])
    assert r.exit_code == 2 and "--instances and a --palette that names instruments (psm1, psm3)" in r.output
    r = runner.invoke(app, ["predict", str(tmp_path / "sam2"), "--out", str(tmp_path / "pred"), "--palette", palette])
    assert r.exit_code == 2 and "predict answers for one instrument per mask: run 'tooltipnet instruments'" in r.output
    assert not (tmp_path / "pred").exists()


def test_the_package_names_the_detector_and_the_detector_reads_mask_files(tmp_path):
    import subprocess
    import sys

    import tooltipnet
    from tooltipnet.demo import SAMPLES_DIR

    # The names load on first use: importing the package pulls in neither torch nor the detector.
    loaded = subprocess.run([sys.executable, "-c", "import sys, tooltipnet; print('torch' in sys.modules)"],
                            capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "False"
    masks = sorted((SAMPLES_DIR / "flawed" / "masks").glob("*.png"))[:3]
    detector = tooltipnet.TipDetector.pretrained()
    from_files = detector.predict_batch([str(masks[0]), masks[1], tooltipnet.read_mask(masks[2])])
    from_labels = detector.predict_batch([tooltipnet.read_mask(m) for m in masks])
    for a, b in zip(from_files, from_labels):
        np.testing.assert_array_equal(a.tips, b.tips)
        assert a.status == b.status
    np.testing.assert_array_equal(detector.predict(masks[0]).tips, from_labels[0].tips)
    with pytest.raises(tooltipnet.errors.InputError, match="missing.png: no such file"):
        detector.predict(tmp_path / "missing.png")
    with pytest.raises(AttributeError):
        tooltipnet.no_such_name
