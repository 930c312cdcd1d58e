"""The evaluation report end to end: files written, figures right, bad frames skipped or counted, several
datasets x several methods, the Python API and the command line."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.errors import InputError
from tooltipnet.eval.report import evaluate, evaluate_method
from tooltipnet.eval.truth import ground_truth_from_arrays, load_dataset_dir
from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco
from tooltipnet.io.keypoints import Keypoints, write_keypoints
from tooltipnet.io.masks import write_mask
from tooltipnet.labels import Part
from tooltipnet.prediction import NO_WRIST, TipPrediction

W, H = 96, 64


def instrument(shift=0, wrist=True, gripper=True):
    """Shaft from the left, wrist, two horizontal jaws 6 px apart; true tips at the jaws' right ends."""
    lab = np.zeros((H, W), np.uint8)
    lab[24:40, 0:30 + shift] = Part.SHAFT
    if wrist:
        lab[26:38, 30 + shift:42 + shift] = Part.WRIST
    if gripper:
        lab[24:29, 42 + shift:70 + shift] = Part.GRIPPER
        lab[35:40, 42 + shift:66 + shift] = Part.GRIPPER
    tips = np.array([[69.0 + shift, 26.0], [65.0 + shift, 37.0]])
    return lab, tips


def make_dataset(root, bad=True):
    """A tooltipnet dataset folder: 5 good test frames, 1 train frame, and (``bad``) broken test frames."""
    images, test = [], []
    for i in range(6):
        lab, tips = instrument(shift=i * 2, wrist=(i != 4))  # frame 4 has no wrist: the baseline cannot answer
        write_mask(root / "masks" / f"{i:06d}.png", lab)
        images.append(AnnotatedImage(f"masks/{i:06d}.png", W, H, [TipInstance(tips)], image_id=i))
        if i != 5:
            test.append(i)
    if bad:
        lab, tips = instrument(gripper=False)
        write_mask(root / "masks" / "000006.png", lab)  # no gripper
        write_mask(root / "masks" / "000007.png", np.zeros((H + 2, W), np.uint8) + lab[0, 0])  # wrong size
        (root / "masks" / "000008.png").write_bytes(b"\x89PNG broken")  # unreadable
        for i in (6, 7, 8):
            images.append(AnnotatedImage(f"masks/{i:06d}.png", W, H, [TipInstance(tips)], image_id=i))
            test.append(i)
    write_coco(root / "annotations.json", images)
    (root / "split.json").write_text(json.dumps({"train": [5], "test": test}))
    return root


def truth_oracle(dataset_dir):
    """A method that knows the answers (by the mask's shaft length), to check the figures exactly."""
    def oracle(labels):
        shift = (int((labels[30] == Part.SHAFT).sum()) - 30)
        if not (labels == Part.WRIST).any():
            return TipPrediction.no_answer(NO_WRIST)
        return TipPrediction(instrument(shift)[1][::-1])  # swapped order: best pairing must undo it
    return oracle


def test_evaluate_end_to_end_files_and_figures(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["evaluate", "--dataset", f"sim={ds}", "--method", "svd", "--out", str(out),
                                      "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "| svd |" in result.stdout
    doc = json.loads((out / "report.json").read_text())
    s = doc["results"]["sim"]["svd"]["summary"]
    # 5 usable test frames (train frame 5 excluded; 6, 7, 8 skipped); frame 4 has no wrist -> miss.
    assert s["n_frames"] == 5 and s["n_no_answer"] == 1 and s["coverage"] == pytest.approx(0.8)
    assert s["accuracy"] == pytest.approx(0.8) and s["rmse_mean"] < 1.5
    assert doc["results"]["sim"]["svd"]["no_answer"] == {NO_WRIST: 1}
    skipped = {d["frame"]: d["message"] for d in doc["datasets"]["sim"]["skipped"]}
    assert set(skipped) == {"masks/000006.png", "masks/000007.png", "masks/000008.png"}
    assert "no gripper" in skipped["masks/000006.png"]
    assert "96x66" in skipped["masks/000007.png"] and "96x64" in skipped["masks/000007.png"]
    assert "not a readable image" in skipped["masks/000008.png"]
    md = (out / "report.md").read_text()
    assert "| Method | sim RMSE (px) ↓ | sim Accuracy ↑ | sim Coverage |" in md
    assert "| svd | " in md and "masks/000007.png" in md and "Identity-aware" in md
    assert "3 frame(s) skipped" in md
    for png in ("pck.png", "worst_sim_svd.png"):
        with Image.open(out / png) as img:
            img.verify()
        with Image.open(out / png) as img:
            assert img.format == "PNG" and img.size[0] > 200 and img.size[1] > 150
            assert len(np.unique(np.asarray(img.convert("RGB")).reshape(-1, 3), axis=0)) > 5  # drawn, not blank


def test_strict_stops_at_the_first_bad_frame_naming_it(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    result = CliRunner().invoke(app, ["evaluate", "-d", str(ds), "-m", "svd", "-o", str(tmp_path / "o"), "--strict",
                                      "--no-progress"])
    assert result.exit_code == 2
    assert "error:" in result.output and "000006.png" in result.output and "no gripper" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "o" / "report.json").exists()


def test_oracle_scores_zero_and_identity_sees_the_swap(tmp_path):
    ds = make_dataset(tmp_path / "ds", bad=False)
    report = evaluate_method(truth_oracle(ds), ds, name="oracle", progress=False, out_dir=tmp_path / "o")
    cell = report.cell("ds", "oracle")
    s = cell.summary
    assert s.rmse_mean == pytest.approx(0.0) and s.accuracy == pytest.approx(0.8) and s.n_no_answer == 1
    si = cell.summary_identity
    assert si.rmse_mean > 5 and si.accuracy == 0.0  # the oracle swaps the jaws on purpose
    assert cell.pck()[-1] == pytest.approx(0.8)  # no-answer frames never reach the curve
    assert (tmp_path / "o" / "worst_ds_oracle.png").is_file()


def test_predictions_file_missing_and_non_numeric_frames_count_as_no_answer(tmp_path):
    ds = make_dataset(tmp_path / "ds", bad=False)
    truth = load_dataset_dir(ds)
    frames = [f.name for f in truth.frames]
    kps = Keypoints(frames[:3], np.array([f.tips for f in truth.frames[:3]]))
    write_keypoints(tmp_path / "pred.csv", kps)
    with open(tmp_path / "pred.csv", "a") as fh:
        fh.write(f"{frames[3]},1,oops,2,\n{frames[3]},2,3,4,\n")  # frame 3 non-numeric; frame 4 absent
    report, _ = evaluate({"file": tmp_path / "pred.csv"}, {"ds": ds}, progress=False)
    cell = report.cell("ds", "file")
    assert cell.summary.n_frames == 5 and cell.summary.n_answered == 3 and cell.summary.rmse_mean == 0.0
    messages = [str(i) for i in cell.issues]
    assert any("000003.png" in m and "not a number" in m for m in messages)
    assert any("000004.png" in m and "no prediction" in m for m in messages)
    with pytest.raises(InputError, match="frame masks/000003.png: line 8: x is 'oops'"):
        evaluate({"file": tmp_path / "pred.csv"}, {"ds": ds}, progress=False, strict=True)


def test_several_datasets_and_methods_in_one_table(tmp_path):
    ds = make_dataset(tmp_path / "ds", bad=False)
    # A second dataset as a folder of EndoVis masks with a SurgPose truth file.
    (tmp_path / "ev").mkdir()
    truth_tips = {}
    for i in range(3):
        lab, tips = instrument(shift=3 * i)
        write_mask(tmp_path / "ev" / f"frame{i}.png", lab, "endovis")
        truth_tips[f"frame{i}"] = tips
    truth_tips["frame9"] = truth_tips["frame0"]  # no mask for it: reported
    write_mask(tmp_path / "ev" / "frame5.png", instrument()[0], "endovis")  # no truth for it: reported
    write_keypoints(tmp_path / "ev.yaml", Keypoints(list(truth_tips), np.array(list(truth_tips.values()))))
    preds = tmp_path / "preds.csv"
    pred_tips = np.array([instrument(2 * i)[1] for i in range(5)])
    write_keypoints(preds, Keypoints([f"{i:06d}" for i in range(5)], pred_tips))
    out = tmp_path / "out"
    result = CliRunner().invoke(app, [
        "evaluate", "-d", f"sim={ds}", "--masks", f"endovis={tmp_path / 'ev'}", "--truth",
        f"endovis={tmp_path / 'ev.yaml'}", "-m", "svd", "--predictions", f"mine@sim={preds}", "-o", str(out),
        "--no-progress"])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "report.json").read_text())
    assert doc["methods"] == ["svd", "mine"]
    assert doc["results"]["endovis"]["svd"]["summary"]["n_frames"] == 3
    assert "mine" not in doc["results"]["endovis"]  # its predictions were for sim only: a dash in the table
    assert doc["results"]["sim"]["mine"]["summary"]["rmse_mean"] == 0.0
    skipped = {d["frame"]: d["message"] for d in doc["datasets"]["endovis"]["skipped"]}
    assert skipped == {"frame5.png": "no ground truth for this mask", "frame9": "no mask file for this frame"}
    md = (out / "report.md").read_text()
    assert "| Method | sim RMSE (px) ↓ | sim Accuracy ↑ | sim Coverage | endovis RMSE (px) ↓ |" in md
    row = next(line for line in md.splitlines() if line.startswith("| mine |"))
    assert row.count("—") == 3
    with Image.open(out / "pck.png") as img:
        assert img.size[0] > 600  # two panels


def test_a_crashing_method_is_a_miss_not_the_end(tmp_path):
    labels = {f"f{i}": instrument(i)[0] for i in range(4)}
    tips = {f"f{i}": instrument(i)[1] for i in range(4)}

    def flaky(lab):
        if (lab[30] == Part.SHAFT).sum() == 32:
            raise RuntimeError("boom")
        return TipPrediction(instrument(int((lab[30] == Part.SHAFT).sum()) - 30)[1])

    report, _ = evaluate({"flaky": flaky}, {"mem": ground_truth_from_arrays("mem", labels, tips)}, progress=False)
    cell = report.cell("mem", "flaky")
    assert cell.summary.n_no_answer == 1 and cell.summary.accuracy == pytest.approx(0.75)
    assert "boom" in str(cell.issues[0]) and cell.status[2] == "method_failed"
    assert cell.ms_per_frame is not None and cell.ms_per_frame >= 0


@pytest.mark.skipif(not Path("/proc/stat").is_file(), reason="reads Linux's /proc")
def test_evaluate_warns_once_when_other_processes_take_its_cores(monkeypatch, capsys, spin_core):
    from tooltipnet import hardware

    monkeypatch.setattr(hardware, "CONTENTION_CHECK_S", 0.5)
    monkeypatch.setattr(hardware, "machine_cores", lambda: 1)  # one busy core then leaves the job too few
    labels = {f"f{i}": instrument(i)[0] for i in range(6)}
    tips = {f"f{i}": instrument(i)[1] for i in range(6)}

    def slow(lab):
        time.sleep(0.3)
        return TipPrediction(instrument(int((lab[30] == Part.SHAFT).sum()) - 30)[1])

    spin_core(3.0, outside=True)
    report, _ = evaluate({"slow": slow}, {"mem": ground_truth_from_arrays("mem", labels, tips)}, progress=False)
    assert report.cell("mem", "slow").summary.accuracy == 1.0  # the warning changes no answer
    warned = [line for line in capsys.readouterr().err.splitlines() if "other processes are using" in line]
    assert len(warned) == 1, warned  # looked at three times or more, said once (CONTENTION_REPEAT_S)
    assert warned[0].startswith("warning: evaluate: other processes are using ")


def test_bad_options_are_one_line_errors(tmp_path):
    ds = make_dataset(tmp_path / "ds", bad=False)
    runner = CliRunner()
    r = runner.invoke(app, ["evaluate", "-d", str(ds), "-m", "nope", "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "unknown" in r.output and "svd" in r.output
    r = runner.invoke(app, ["evaluate", "-d", str(tmp_path / "missing"), "-m", "svd", "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no such dataset folder" in r.output
    r = runner.invoke(app, ["evaluate", "-d", str(ds), "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no method" in r.output
    r = runner.invoke(app, ["evaluate", "-d", str(ds), "--checkpoint", str(tmp_path / "x.ckpt"), "-o",
                            str(tmp_path / "o")])
    assert r.exit_code == 2 and "x.ckpt" in r.output


def _evaluate_folder(masks, truth, out):
    return CliRunner().invoke(app, ["evaluate", "--masks", f"ev={masks}", "--truth", f"ev={truth}", "-m", "svd", "-o",
                                    str(out), "--no-progress"])


def test_masks_meet_the_truth_by_name_else_by_number_else_one_error_before_any_work(tmp_path):
    (tmp_path / "ev").mkdir()
    tips = {}
    for i in range(3):
        lab, tips[str(i)] = instrument(shift=2 * i)
        write_mask(tmp_path / "ev" / f"frame_{i:04d}.png", lab)  # named otherwise than the truth's frames 0, 1, 2
    truth = tmp_path / "truth.yaml"
    write_keypoints(truth, Keypoints(list(tips), np.array(list(tips.values()))))
    # No name meets a frame, but each holds a number of its own: frame_0002.png is frame 2.
    result = _evaluate_folder(tmp_path / "ev", truth, tmp_path / "by_number")
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "by_number" / "report.json").read_text())["results"]["ev"]["svd"]["summary"]
    assert summary["n_frames"] == 3 and summary["accuracy"] == 1.0
    # Names that meet neither way: one error, and nothing written.
    for i in range(3):
        (tmp_path / "ev" / f"frame_{i:04d}.png").rename(tmp_path / "ev" / f"frame_{i + 10:04d}.png")
    out = tmp_path / "out"
    result = _evaluate_folder(tmp_path / "ev", truth, out)
    assert result.exit_code == 2 and "none of its 3 frames matches one of the 3 masks" in result.output
    assert "'frame_0010'" in result.output and not out.exists()
    # One mask that meets a frame by name is enough: the others are reported, not refused (nor met by number).
    (tmp_path / "ev" / "frame_0010.png").rename(tmp_path / "ev" / "000000.png")
    result = _evaluate_folder(tmp_path / "ev", truth, out)
    assert result.exit_code == 0, result.output


def test_baseline_command_writes_predictions(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    out = tmp_path / "svd.csv"
    r = CliRunner().invoke(app, ["baseline", str(ds / "masks"), "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "skipped" in r.output and "000008.png" in r.output  # the unreadable one
    from tooltipnet.io.keypoints import read_keypoints

    kps = read_keypoints(out)
    assert len(kps) == 8
    row = kps.find("000000")
    np.testing.assert_allclose(np.sort(kps.tips[row], axis=0), np.sort(instrument(0)[1], axis=0), atol=1.5)
    assert kps.status[kps.find("000006")] == "no_gripper"
    r = CliRunner().invoke(app, ["baseline", str(ds / "masks" / "000001.png")])
    assert r.exit_code == 0 and r.stdout.startswith("000001.png\t")


def test_a_tooltipnet_checkpoint_plugs_in(tmp_path):
    """An untrained tiny ToolTipNet, exported and named with --checkpoint, runs through the same evaluation."""
    pytest.importorskip("torch")
    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.export import export_weights
    from tooltipnet.models.network import ModelConfig, ToolTipNet

    cfg = ModelConfig(backbone="resnet18", frame_size=(128, 128), neck_channels=16, head_channels=16, refine=False)
    export_weights(TipDetector(ToolTipNet(cfg)), tmp_path / "tiny")
    ds = make_dataset(tmp_path / "ds", bad=False)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["evaluate", "-d", f"sim={ds}", "--checkpoint", f"tiny={tmp_path / 'tiny'}",
                                 "-m", "svd", "-o", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "report.json").read_text())
    cell = doc["results"]["sim"]["tiny"]
    assert cell["summary"]["n_frames"] == 5 and cell["ms_per_frame"] > 0
    assert all(len(f["pred"]) == 2 for f in cell["frames"])
    assert "| tiny |" in (out / "report.md").read_text()


def test_frames_with_a_hidden_tip_are_reported_apart(tmp_path):
    """The annotation's COCO flags split the frames: a method that misses exactly the frames with a hidden tip
    scores 1.0 on the visible ones and 0.0 on the others; in-memory truth without flags has no such table."""
    root = tmp_path / "ds"
    images = []
    for i in range(5):
        lab, tips = instrument(shift=i * 2)
        write_mask(root / "masks" / f"{i:06d}.png", lab)
        hidden = i in (1, 3)  # tip 2 behind a part
        images.append(AnnotatedImage(f"masks/{i:06d}.png", W, H,
                                     [TipInstance(tips, visibility=[2, 1 if hidden else 2])], image_id=i))
    write_coco(root / "annotations.json", images)
    truth = load_dataset_dir(root, split="all")
    assert [bool(f.visible.all()) for f in truth.frames] == [True, False, True, False, True]
    by_mask = {f.name: f for f in truth.frames}

    def misses_hidden(labels):
        shift = (int((labels[30] == Part.SHAFT).sum()) - 30)
        frame = by_mask[f"masks/{shift // 2:06d}.png"]
        return TipPrediction(frame.tips + (0.0 if frame.visible.all() else 20.0))

    report, _ = evaluate({"m": misses_hidden}, {"ds": truth}, split="all", progress=False)
    visible, hidden = report.cell("ds", "m").summary_by_visibility()
    assert (visible.n_frames, visible.accuracy, hidden.n_frames, hidden.accuracy) == (3, 1.0, 2, 0.0)
    doc = report.to_dict()["results"]["ds"]["m"]
    assert doc["summary_tips_visible"]["accuracy"] == 1.0 and doc["summary_tip_hidden"]["n_frames"] == 2
    assert [f["tips_visible"] for f in doc["frames"]] == [True, False, True, False, True]
    assert "## By tip visibility" in report.markdown()
    # The sheet of misses draws only misses whose tips are visible: none for this method, three for one that
    # misses everything.
    paths = report.write(tmp_path / "out", {"ds": truth}, worst=0, misses=8)
    assert not any(k.startswith("misses") for k in paths)
    report_all, _ = evaluate({"m": lambda lab: TipPrediction(misses_hidden(lab).tips + 20.0)}, {"ds": truth},
                             split="all", progress=False)
    paths = report_all.write(tmp_path / "out_all", {"ds": truth}, worst=0, misses=8)
    with Image.open(paths["misses ds / m"]) as img:
        assert img.format == "PNG" and img.size[0] > 200
    # The same flags read from a COCO truth file beside a folder of masks (--masks DIR --truth FILE).
    from tooltipnet.eval.truth import load_mask_folder
    from_file = load_mask_folder(root / "masks", root / "annotations.json")
    assert sorted((f.name, bool(f.visible.all())) for f in from_file.frames) == \
        sorted((f.name.split("/")[-1], bool(f.visible.all())) for f in truth.frames)
    labels, tips = instrument()
    plain, _ = evaluate({"m": lambda lab: TipPrediction(tips)},
                        {"mem": ground_truth_from_arrays("mem", {"a": labels}, {"a": tips})}, progress=False)
    assert plain.cell("mem", "m").summary_by_visibility() is None
    assert "By tip visibility" not in plain.markdown()


def test_tip_depth_is_measured_from_the_outline_in_gripper_radii():
    """A 41x21 px gripper block: a tip on its outline pixel is 0.5 px in, its centre 10.5 px in, a pixel two
    beyond its edge 1.5 px out, all divided by the gripper's radius; the image border is no outline."""
    from tooltipnet.eval.depth import depth_class, frame_depth, tip_depths
    from tooltipnet.models.gripper_frame import gripper_extent

    lab = np.zeros((64, 96), np.uint8)
    lab[20:41, 0:30] = Part.WRIST
    lab[20:41, 30:71] = Part.GRIPPER
    _, radius = gripper_extent(lab)
    tips = np.array([[70.0, 30.0], [50.0, 30.0], [72.0, 30.0], [0.0, 30.0], [100.0, 30.0]])
    depths = tip_depths(lab, tips) * radius
    np.testing.assert_allclose(depths[:4], [0.5, 10.5, -1.5, 10.5], atol=1e-3)
    assert np.isnan(depths[4])  # past the border
    assert depth_class(frame_depth(tip_depths(lab, tips[[0, 0]]))) == "on the outline (|d| < 0.1 r)"
    assert depth_class(frame_depth(tip_depths(lab, tips[[0, 1]]))) == "deep inside (>= 0.2 r)"
    assert frame_depth(tip_depths(lab, tips[[1, 2]])) == pytest.approx(10.5 / radius, abs=1e-3)
    assert depth_class(frame_depth(tip_depths(lab, tips[[0, 4]]))) == "a tip past the border"
    assert np.isnan(tip_depths(np.zeros_like(lab), tips)).all()  # no gripper


def test_frames_are_reported_by_how_plainly_the_mask_shows_their_tips(tmp_path):
    """The jaws' true tips lie on the outline; a ground truth whose second tip sits in the middle of the wrist
    lands the frame in another class, and a method that misses exactly those frames scores 1.0 and 0.0."""
    labels, tips = instrument()
    deep = tips.copy()
    deep[1] = [36.0, 32.0]  # the middle of the wrist block
    frames = {f"f{i}": labels for i in range(4)}
    truth = ground_truth_from_arrays("mem", frames, {f"f{i}": deep if i % 2 else tips for i in range(4)})
    by_tips = {i: (deep if i % 2 else tips) for i in range(4)}
    calls = iter(range(4))

    def shown_only(lab):
        i = next(calls)
        return TipPrediction(by_tips[i] + (20.0 if i % 2 else 0.0))

    report, _ = evaluate({"m": shown_only}, {"mem": truth}, split="all", progress=False)
    rows = dict(report.cell("mem", "m").summary_by_depth())
    outline = rows["on the outline (|d| < 0.1 r)"]
    hidden = [s for k, s in rows.items() if k != "on the outline (|d| < 0.1 r)"]
    assert (outline.n_frames, outline.accuracy) == (2, 1.0)
    assert len(hidden) == 1 and (hidden[0].n_frames, hidden[0].accuracy) == (2, 0.0)
    doc = report.to_dict()["results"]["mem"]["m"]
    assert doc["summary_by_tip_depth"]["on the outline (|d| < 0.1 r)"]["n_frames"] == 2
    assert all(f["tip_depth"] is not None for f in doc["frames"])
    assert "## By how plainly the mask shows the tips" in report.markdown()


def test_the_report_says_how_far_each_methods_confidence_holds(tmp_path):
    """A method sure of its three right frames (0.9) and unsure of its two wrong ones (0.2) ranks every hit above
    every miss (AUROC 1) and is off by the ECE worked out by hand; the same answers read back from a keypoint
    file give the same check, a method sure of its misses ranks them backwards (AUROC 0), and the SVD baseline,
    which gives no confidence, has no row. The reliability plot is drawn."""
    ds = make_dataset(tmp_path / "ds", bad=False)

    def answers(sure_of_hits):
        def method(labels):
            shift = int((labels[30] == Part.SHAFT).sum()) - 30
            right = shift < 6  # frames of shift 0, 2, 4 right; 6 and 8 off by 30 px
            tips = instrument(shift)[1] + (0.0 if right else 30.0)
            conf = 0.9 if right == sure_of_hits else 0.2
            return TipPrediction(tips, np.full(2, conf))
        return method

    truth = load_dataset_dir(ds)
    sure = answers(True)
    labels = [truth.read_labels(f)[0] for f in truth.frames]
    kps = Keypoints([f.name for f in truth.frames], np.array([sure(lab).tips for lab in labels]),
                    confidence=np.array([sure(lab).confidence for lab in labels]))
    write_keypoints(tmp_path / "pred.json", kps)
    report, truths = evaluate({"sure": sure, "backwards": answers(False), "file": tmp_path / "pred.json",
                               "svd": "svd"}, {"sim": ds}, progress=False)
    check = report.cell("sim", "sure").confidence_check()
    assert check.n_tips == 10 and check.hit_rate == pytest.approx(0.6)
    assert check.mean_confidence == pytest.approx(0.62)
    assert check.ece == pytest.approx((6 * 0.1 + 4 * 0.2) / 10)
    assert check.brier == pytest.approx((6 * 0.01 + 4 * 0.04) / 10)
    assert check.tip_auroc == 1.0 and check.frame_auroc == 1.0
    assert report.cell("sim", "file").confidence_check().to_dict() == pytest.approx(check.to_dict())
    backwards = report.cell("sim", "backwards").confidence_check()
    assert backwards.tip_auroc == 0.0 and backwards.ece == pytest.approx((6 * 0.8 + 4 * 0.9) / 10)
    assert report.cell("sim", "svd").confidence_check() is None
    paths = report.write(tmp_path / "out", truths, worst=0)
    doc = json.loads(paths["JSON"].read_text())
    assert doc["results"]["sim"]["sure"]["confidence_check"]["ece"] == pytest.approx(0.14)
    assert doc["results"]["sim"]["svd"]["confidence_check"] is None
    assert doc["results"]["sim"]["sure"]["frames"][0]["confidence"] == [0.9, 0.9]
    md = paths["Markdown"].read_text()
    section = md.split("## Confidence", 1)[1].split("##", 1)[0]
    assert "| sim | sure | 10 | 0.620 | 0.600 | 0.140 |" in section and "| sim | svd |" not in section
    with Image.open(paths["reliability"]) as img:
        assert img.format == "PNG" and img.size[0] > 300
        assert len(np.unique(np.asarray(img.convert("RGB")).reshape(-1, 3), axis=0)) > 5


def test_a_calibration_without_a_checkpoint_is_a_one_line_error(tmp_path):
    ds = make_dataset(tmp_path / "ds", bad=False)
    r = CliRunner().invoke(app, ["evaluate", "-d", str(ds), "-m", "svd", "--calibration", "clean", "-o",
                                 str(tmp_path / "o")])
    assert r.exit_code == 2 and "--calibration clean" in r.output and "--checkpoint" in r.output
    assert not (tmp_path / "o").exists()


def test_the_bundled_model_is_named_bundled_and_its_two_calibrations_differ(tmp_path):
    """``--checkpoint bundled`` runs the package's weights; ``--calibration clean`` maps the same raw scores to
    other confidences (clean masks hit more often at a raw score), so the report's mean confidence moves while the
    tips stay the same."""
    pytest.importorskip("torch")
    ds = make_dataset(tmp_path / "ds", bad=False)
    docs = {}
    for kind in ("flawed", "clean"):
        out = tmp_path / kind
        r = CliRunner().invoke(app, ["evaluate", "-d", f"sim={ds}", "--checkpoint", "bundled", "--calibration", kind,
                                     "-o", str(out), "--no-progress", "--worst", "0"])
        assert r.exit_code == 0, r.output
        docs[kind] = json.loads((out / "report.json").read_text())["results"]["sim"]["bundled"]
        assert "## Confidence" in (out / "report.md").read_text() and (out / "reliability.png").is_file()
    flawed, clean = (docs[k]["confidence_check"] for k in ("flawed", "clean"))
    assert flawed["n_tips"] == clean["n_tips"] == 10 and flawed["hit_rate"] == clean["hit_rate"]
    assert [f["pred"] for f in docs["flawed"]["frames"]] == [f["pred"] for f in docs["clean"]["frames"]]
    assert clean["mean_confidence"] != flawed["mean_confidence"]


def test_the_json_figures_read_to_three_places_say_what_the_markdown_says():
    """A share whose fourth place is a 5 once came out of report.json one digit off the Markdown (rounded to four
    places, then to three by a script): 696 hits of 995 frames is 0.699 in both."""
    from tooltipnet.eval.report import Cell, Report

    n, hits = 995, 696
    true = np.zeros((n, 2, 2)) + 100.0
    pred = true.copy()
    pred[hits:] += 50.0  # the rest miss by 50 px
    cell = Cell("set", "m", [f"{i:06d}.png" for i in range(n)], true, pred, ["ok"] * n, 10.0, False)
    report = Report(["set"], ["m"], {("set", "m"): cell}, {}, {})
    assert f"{hits / n:.3f}" == "0.699"
    assert "| 0.699 |" in "\n".join(report.table())
    accuracy = json.loads(json.dumps(report.to_dict()))["results"]["set"]["m"]["summary"]["accuracy"]
    assert f"{accuracy:.3f}" == "0.699"
