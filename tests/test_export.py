"""Inference and export: checkpoint -> safetensors + JSON -> TipDetector; ONNX agrees with PyTorch; bad input."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tooltipnet.coords import resize_points
from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.models.detector import ASSET_DIR, TipDetector
from tooltipnet.models.export import OnnxTipModel, export_onnx, export_onnx_int8, export_weights
from tooltipnet.prediction import NO_GRIPPER, OK, SHAFT_ONLY
from tooltipnet.training.synthetic import synthetic_instrument, write_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained for a few steps through the real training entry point (a Lightning .ckpt); with the
    training-only jaw head (``model.jaw_head``), so export and inference are shown to ignore it."""
    from tooltipnet.training.run import train

    base = tmp_path_factory.mktemp("export")
    data = write_synthetic_dataset(base / "data", 24, seed=4, size=(128, 128))
    best = train(str(ROOT / "configs" / "tiny.yaml"), [str(data)], base / "run",
                 ["train.epochs=1", "model.jaw_head=true"], progress=False)
    return base, data, best


@pytest.fixture(scope="module")
def masks():
    rng = np.random.default_rng(11)
    return [synthetic_instrument(rng, (128, 128))[0] for _ in range(6)]


def test_checkpoint_and_exported_weights_predict_the_same(trained, masks):
    base, _, ckpt = trained
    from_ckpt = TipDetector.from_checkpoint(ckpt)
    weights = export_weights(from_ckpt, base / "exported")
    assert weights.suffix == ".safetensors" and (base / "exported" / "model.json").is_file()
    doc = json.loads((base / "exported" / "model.json").read_text())
    assert doc["model"]["backbone"] == "resnet10t"
    from_st = TipDetector.from_checkpoint(base / "exported")
    a = from_ckpt.predict_batch(masks)
    b = from_st.predict_batch(masks)
    for p, q in zip(a, b):
        assert p.status == OK and np.allclose(p.tips, q.tips) and np.allclose(p.confidence, q.confidence)
        assert np.all((p.confidence >= 0) & (p.confidence <= 1))
    # BatchNorm folded into the convolutions (the default for inference) changes nothing but speed.
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in from_ckpt.net.modules())
    unfused = TipDetector.from_checkpoint(ckpt, fuse=False)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in unfused.net.modules())
    for p, q in zip(a, unfused.predict_batch(masks)):
        assert np.abs(p.tips - q.tips).max() < 1e-3


def test_predict_maps_back_to_the_pixels_of_any_input_size(trained, masks):
    detector = TipDetector.from_checkpoint(trained[2])
    small = detector.predict(masks[0])
    # A 3x nearest upscale averages back (by area) to the same frame: the same network answer, mapped out.
    big = cv2.resize(masks[0], (384, 384), interpolation=cv2.INTER_NEAREST)
    large = detector.predict(big)
    assert np.allclose(large.tips, resize_points(small.tips, (128, 128), (384, 384)), atol=1e-3)
    batch = detector.predict_batch([masks[0], big, masks[1]], batch_size=2)
    assert np.allclose(batch[1].tips, large.tips, atol=1e-4) and np.allclose(batch[0].tips, small.tips, atol=1e-4)


def test_onnx_pipeline_agrees_with_pytorch(trained, masks):
    base, _, ckpt = trained
    detector = TipDetector.from_checkpoint(ckpt)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = export_onnx(detector, base / "onnx" / "model.onnx")
    # The tracer's warning that a shape test becomes a constant is true and harmless (H and W are fixed in the file).
    # A user should not be told that the export might be wrong.
    assert not [w for w in caught if issubclass(w.category, torch.jit.TracerWarning)]
    onnx_model = OnnxTipModel(path)
    parts = torch.stack([detector.parts_tensor(m) for m in masks])
    ours = detector.run(parts)
    theirs = onnx_model(parts.numpy())
    assert np.abs(theirs["tips"] - ours["tips"]).max() < 1e-3
    assert np.abs(theirs["coarse"] - ours["coarse"]).max() < 1e-3
    assert np.abs(theirs["confidence"] - ours["confidence"]).max() < 1e-4
    one = onnx_model(parts[:1].numpy())  # dynamic batch axis
    assert np.abs(one["tips"] - ours["tips"][:1]).max() < 1e-3


def test_int8_pipeline_quantises_all_but_the_stem_and_runs_in_the_detector(trained, masks, tmp_path):
    import onnx

    detector = TipDetector.from_checkpoint(trained[2])
    rng = np.random.default_rng(12)
    calibration = [synthetic_instrument(rng, (128, 128))[0] for _ in range(12)]
    path = export_onnx_int8(detector, tmp_path / "model.int8.onnx", calibration)
    graph = onnx.load(str(path)).graph
    dequantised = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    int8 = [c for c in convs if c.input[1] in dequantised]  # weights that come out of an int8 tensor
    stem = next(c for c in convs if "/backbone/" in c.name)
    assert stem not in int8 and len(int8) == len(convs) - 1
    detector.use_onnx(path, "onnx-int8")
    assert detector.runtime == "onnx-int8"
    theirs = detector.predict_batch(masks)
    # Whether int8 keeps the answers is asked of a trained model below: this one's heatmaps are flat, and int8 moved
    # 2 of these 6 peaks on a CPU with VNNI and 3-4 on one without.
    assert all(q.status == OK and np.isfinite(q.tips).all() for q in theirs)
    with pytest.raises(InputError, match="at least 8"):
        export_onnx_int8(detector, tmp_path / "few.onnx", calibration[:3])


def test_int8_export_of_a_trained_model_keeps_its_answers(tmp_path):
    """The int8 export as it stands (7-bit weights) of the bundled weights, calibrated on a third of the samples,
    answers the other masks within half a pixel of float32 (median, the better pairing), on any x86 CPU."""
    samples = sorted((ASSET_DIR.parent / "samples").glob("*/masks/*.png"))
    masks = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in samples]
    detector = TipDetector.pretrained(calibrated=False)
    ours = np.stack([p.tips for p in detector.predict_batch(masks[1::3])])
    path = export_onnx_int8(detector, tmp_path / "model.int8.onnx", masks[::3])
    detector.use_onnx(path, "onnx-int8")
    theirs = np.stack([p.tips for p in detector.predict_batch(masks[1::3])])
    shift = frame_rmse(theirs, ours)
    assert np.isfinite(shift).all() and np.median(shift) < 0.5, shift


def test_an_onnx_file_of_other_weights_is_refused(trained, masks, tmp_path):
    detector = TipDetector.from_checkpoint(trained[2])
    path = export_onnx(detector, tmp_path / "model.onnx")
    other = TipDetector.from_checkpoint(trained[2])
    with torch.no_grad():
        next(other.original_net.parameters()).add_(1e-3)
    with pytest.raises(InputError, match="exported from other weights"):
        other.use_onnx(path)
    assert other.runtime == "torch" and detector.use_onnx(path).runtime == "onnx"
    with pytest.raises(InputError, match="choose one of torch, onnx, onnx-int8"):
        TipDetector.from_checkpoint(trained[2], runtime="tensorrt")
    with pytest.raises(InputError, match="tooltipnet export --checkpoint .* --onnx --int8"):
        TipDetector.from_checkpoint(trained[2], runtime="onnx-int8")  # no int8 file beside the .ckpt


def test_masks_of_the_wrong_kind(trained):
    detector = TipDetector.from_checkpoint(trained[2])
    photo = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    with pytest.raises(InputError, match="colour image, not a part label map"):
        detector.predict(photo, "photo.jpg")
    with pytest.raises(InputError, match="not part labels"):
        detector.predict(np.full((128, 128), 7, np.uint8))
    assert detector.predict(np.zeros((128, 128), np.uint8)).status == NO_GRIPPER
    shaft = np.zeros((128, 128), np.uint8)
    shaft[:, 40:60] = 1
    only = detector.predict(shaft)
    assert only.status == SHAFT_ONLY and not only.answered


def test_bad_checkpoints(trained, tmp_path):
    _, data, ckpt = trained
    export_weights(TipDetector.from_checkpoint(ckpt), tmp_path / "good")
    # truncated weights
    raw = (tmp_path / "good" / "model.safetensors").read_bytes()
    (tmp_path / "trunc").mkdir()
    (tmp_path / "trunc" / "model.safetensors").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "trunc" / "model.json").write_text((tmp_path / "good" / "model.json").read_text())
    with pytest.raises(InputError, match="truncated or corrupt"):
        TipDetector.from_checkpoint(tmp_path / "trunc")
    # a truncated Lightning checkpoint
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(Path(ckpt).read_bytes()[:5000])
    with pytest.raises(InputError, match="truncated or corrupt"):
        TipDetector.from_checkpoint(cut)
    # weights of another shape than the config says
    doc = json.loads((tmp_path / "good" / "model.json").read_text())
    doc["model"]["neck_channels"] = 24
    (tmp_path / "good" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="do not fit"):
        TipDetector.from_checkpoint(tmp_path / "good")
    doc["model"]["nek_channels"] = 24
    (tmp_path / "good" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="unknown model config key"):
        TipDetector.from_checkpoint(tmp_path / "good")
    # no such checkpoint, and a folder without weights: one check, met the same way by the API and the commands
    missing, empty = tmp_path / "missing.ckpt", tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="missing.ckpt: no such checkpoint"):
        TipDetector.from_checkpoint(missing)
    with pytest.raises(InputError, match="empty: a folder without model.safetensors"):
        TipDetector.from_checkpoint(empty)
    from typer.testing import CliRunner

    from tooltipnet.cli import app

    mask = sorted((data / "masks").iterdir())[0]
    for args in (["evaluate", "-d", str(data), "--split", "all", "--checkpoint", str(missing), "--out",
                  str(tmp_path / "eval")],
                 ["track", str(mask), "--checkpoint", str(missing), "--out-dir", str(tmp_path / "track")],
                 ["predict", str(mask), "--checkpoint", str(empty), "--out", str(tmp_path / "pred")]):
        bad = CliRunner().invoke(app, args)
        assert bad.exit_code == 2 and bad.output.strip().splitlines()[-1].startswith("error: "), args[0]
        assert ("no such checkpoint" if args[0] != "predict" else "a folder without") in bad.output, args[0]
    assert not any((tmp_path / name).exists() for name in ("eval", "track", "pred"))


def test_pretrained_says_when_no_weights_are_bundled():
    if (ASSET_DIR / "model.safetensors").is_file():  # the bundle is the CPU preset's network
        from tooltipnet.training.config import load_config

        assert TipDetector.pretrained().config == load_config(str(ROOT / "configs" / "cpu.yaml")).model
    else:
        with pytest.raises(TooltipnetError, match="no bundled model weights"):
            TipDetector.pretrained()


def _cli(*args):
    return subprocess.run([sys.executable, "-c", "from tooltipnet.cli import main; main()", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_predict_and_export_commands(trained, tmp_path):
    base, data, ckpt = trained
    out = tmp_path / "pred"
    masks = sorted((data / "masks").glob("*.png"))[:5]
    (tmp_path / "m").mkdir()
    for m in masks:
        (tmp_path / "m" / m.name).write_bytes(m.read_bytes())
    cv2.imwrite(str(tmp_path / "m" / "zz_empty.png"), np.zeros((128, 128), np.uint8))
    r = _cli("predict", str(tmp_path / "m"), "--checkpoint", str(ckpt), "--out", str(out), "--overlay",
             "--no-progress", "--batch-size", "2")
    assert r.returncode == 0, r.stderr[-800:]
    assert "no_gripper" in r.stderr and "5 of 6 masks answered" in r.stdout
    rows = (out / "predictions.csv").read_text().strip().splitlines()
    assert rows[0].startswith("frame,tip,x,y,confidence") and len(rows) == 1 + 2 * 6
    from tooltipnet.io.keypoints import read_keypoints

    kp = read_keypoints(out / "predictions.json")
    assert len(kp) == 6 and np.isfinite(kp.tips[:5]).all() and np.isnan(kp.tips[5]).all()
    img = cv2.imread(str(out / "overlays" / f"{masks[0].stem}.png"))
    assert img is not None and img.shape == (128, 128, 3)
    # export, then predict from the exported folder
    e = _cli("export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "exp"), "--onnx", "--int8")
    assert e.returncode == 0, e.stderr[-800:]
    assert (tmp_path / "exp" / "model.onnx").is_file() and "calibrated on 48 masks" in e.stdout
    for runtime in ("onnx", "onnx-int8"):
        r = _cli("predict", str(masks[0]), "--checkpoint", str(tmp_path / "exp"), "--out", str(tmp_path / runtime),
                 "--no-progress", "--runtime", runtime)
        assert r.returncode == 0 and "1 of 1 masks answered" in r.stdout, r.stderr[-800:]
    bad = _cli("export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "exp2"), "--int8")
    assert bad.returncode == 2 and "add --onnx" in bad.stderr
    # bad input: a truncated checkpoint and a colour photo, each a one-line error with exit code 2
    (tmp_path / "bad.ckpt").write_bytes(b"\x80\x02garbage")
    bad = _cli("predict", str(masks[0]), "--checkpoint", str(tmp_path / "bad.ckpt"), "--out", str(tmp_path / "o2"),
               "--no-progress")
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    bad = _cli("predict", str(photo), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o3"), "--no-progress")
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "photo.png" in bad.stderr


def test_a_calibration_beside_the_weights_is_applied_and_travels_with_export(trained, masks, tmp_path):
    from tooltipnet.eval.calibration import Calibrator, TipCalibration, calibration_path
    from tooltipnet.prediction import LOW_CONFIDENCE

    base, data, ckpt = trained
    export_weights(TipDetector.from_checkpoint(ckpt), tmp_path / "m")
    raw = TipDetector.from_checkpoint(tmp_path / "m").predict_batch(masks)
    assert (tmp_path / "m" / "model.calibration.json").is_file() is False
    # A map that squares the raw confidence (monotone, easy to check); frame map: a constant 0.2.
    knots = np.linspace(0, 1, 21)
    calib = TipCalibration(Calibrator("isotonic", knots.tolist(), (knots**2).tolist()),
                           Calibrator("isotonic", [0.0, 1.0], [0.2, 0.2]))
    calib.save(calibration_path(tmp_path / "m"))
    detector = TipDetector.from_checkpoint(tmp_path / "m")
    assert detector.calibration is not None
    for p, q in zip(raw, detector.predict_batch(masks)):
        assert np.allclose(q.tips, p.tips) and np.allclose(q.confidence, p.confidence**2, atol=2e-3)
    uncal = TipDetector.from_checkpoint(tmp_path / "m", calibrated=False)
    assert np.allclose(uncal.predict(masks[0]).confidence, raw[0].confidence)
    # Exported again, the calibration goes along.
    export_weights(detector, tmp_path / "again")
    again = (tmp_path / "again" / "model.calibration.json").read_text()
    assert again == (tmp_path / "m" / "model.calibration.json").read_text()
    # A frame threshold above the calibrated frame confidence turns every answer into "no tip".
    detector.min_frame_confidence = 0.5
    assert all(p.status == LOW_CONFIDENCE and not p.answered for p in detector.predict_batch(masks))
    # The command line refuses a threshold without a calibration, in one line.
    one = sorted((data / "masks").glob("*.png"))[0]
    bad = _cli("predict", str(one), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o"), "--no-progress",
               "--min-confidence", "0.5")
    assert bad.returncode == 2 and "needs a calibrated model" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_predict_in_bf16_and_int8_agrees_with_float32(trained, tmp_path):
    """On the bundled (trained) model, with its shipped int8 pipeline: a barely trained one has flat heatmaps
    whose near-equal peaks bf16 or int8 may swap, which says nothing about those paths."""
    from tooltipnet.io.keypoints import read_keypoints

    base, data, ckpt = trained
    one = sorted((ASSET_DIR.parent / "samples" / "clean" / "masks").glob("*.png"))[:8]
    rows = {}
    for name, flags in {"32": [], "bf16": ["--precision", "bf16"], "int8": ["--runtime", "onnx-int8"]}.items():
        r = _cli("predict", *map(str, one), "--out", str(tmp_path / name), "--no-progress", *flags)
        assert r.returncode == 0, r.stderr[-800:]
        rows[name] = read_keypoints(tmp_path / name / "predictions.csv").tips
    for name in ("bf16", "int8"):
        shift = np.linalg.norm(rows[name] - rows["32"], axis=-1)
        assert np.isfinite(rows[name]).all() and np.median(shift) < 0.5, (name, shift)
    bad = _cli("predict", str(one[0]), "--out", str(tmp_path / "y"), "--no-progress", "--runtime", "onnx-int8",
               "--precision", "bf16")
    assert bad.returncode == 2 and "applies to the torch runtime" in bad.stderr
    bad = _cli("predict", str(one[0]), "--checkpoint", str(ckpt), "--out", str(tmp_path / "x"), "--no-progress",
               "--precision", "fp8")
    assert bad.returncode == 2 and "--precision 'fp8'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    detector = TipDetector.from_checkpoint(ckpt)
    with pytest.raises(InputError, match="precision 'fp8': choose one of 32, bf16"):
        detector.precision = "fp8"  # checked on assignment too, not only in the constructor
    assert detector.precision == "32"


def test_bf16_on_a_cpu_without_bf16_units_warns_in_the_python_api(monkeypatch):
    """Where bf16 autocast is emulated (6x slower than float32 at inference on an AVX2 CPU), asking for it warns;
    where the CPU has bf16 units it does not."""
    import warnings

    from tooltipnet import hardware

    detector = TipDetector.pretrained(calibrated=False)
    monkeypatch.setattr(hardware, "cpu_has_fast_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match="no bf16 units"):
        detector.precision = "bf16"
    monkeypatch.setattr(hardware, "cpu_has_fast_bf16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        detector.precision = "bf16"
        detector.precision = "32"
    assert detector.precision == "32"


def test_a_device_the_machine_lacks_is_a_one_line_error_and_the_detector_stays_where_it_was(trained, masks):
    detector = TipDetector.from_checkpoint(trained[2])
    before = detector.predict(masks[0]).tips
    assert detector.to("cpu") is detector and detector.device == torch.device("cpu")
    lacking = ["tpu", "cuda:99"] + ([] if torch.cuda.is_available() else ["cuda"])
    for device in lacking:
        with pytest.raises(InputError, match=f"device '{device}'"):
            detector.to(device)
        assert detector.device == torch.device("cpu")
        assert np.array_equal(detector.predict(masks[0]).tips, before)
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA GPU"):
            TipDetector.from_checkpoint(trained[2], device="cuda")
        bad = _cli("predict", str(sorted((trained[1] / "masks").glob("*.png"))[0]), "--checkpoint", str(trained[2]),
                   "--out", str(trained[0] / "gpu"), "--no-progress", "--device", "cuda")
        assert bad.returncode == 2 and "--device 'cuda'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
        assert not (trained[0] / "gpu").exists()  # refused before anything was written


def test_the_onnx_runtimes_refuse_a_gpu(monkeypatch):
    """onnxruntime runs the exported files on the CPU (the package asks for its CPU provider only). The rule is
    checked here as a machine with a GPU would meet it: the device check made to report one."""
    from tooltipnet import hardware
    from tooltipnet.models.detector import check_runtime_device

    assert check_runtime_device("onnx-int8", "cpu") == torch.device("cpu")
    monkeypatch.setattr(hardware, "check_device", lambda device, name="device": torch.device("cuda", 0))
    assert check_runtime_device("torch", "cuda") == torch.device("cuda", 0)
    with pytest.raises(InputError, match="--device 'cuda': --runtime onnx runs its ONNX file on the CPU"):
        check_runtime_device("onnx", "cuda", "--runtime", "--device")
    with pytest.raises(InputError, match="runtime onnx-int8 runs its ONNX file on the CPU"):
        TipDetector.pretrained(runtime="onnx-int8", device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_bundled_model_on_a_gpu_agrees_with_the_cpu():
    from tooltipnet.io.masks import read_mask

    files = sorted((ASSET_DIR.parent / "samples" / "flawed" / "masks").glob("*.png"))[:8]
    labels = [read_mask(f) for f in files]
    cpu = TipDetector.pretrained().predict_batch(labels, batch_size=4)
    gpu = TipDetector.pretrained(device="cuda").predict_batch(labels, batch_size=4)
    assert [a.status for a in cpu] == [b.status for b in gpu]
    # cuDNN convolves in TF32 by default, so the two differ by more than rounding, but not by a tip's width
    shift = np.linalg.norm(np.array([a.tips for a in cpu]) - np.array([b.tips for b in gpu]), axis=-1)
    assert np.median(shift) < 0.05 and shift.max() < 0.5, shift


def test_a_calibration_for_clean_masks_is_chosen_by_name_or_file_and_both_travel_with_export(trained, masks,
                                                                                             tmp_path):
    from tooltipnet.eval.calibration import Calibrator, TipCalibration, calibration_path

    _, data, ckpt = trained
    export_weights(TipDetector.from_checkpoint(ckpt), tmp_path / "m")
    raw = TipDetector.from_checkpoint(tmp_path / "m").predict_batch(masks)
    knots = np.linspace(0, 1, 21)
    frame = Calibrator("isotonic", [0.0, 1.0], [0.5, 0.5])
    halved = TipCalibration(Calibrator("isotonic", knots.tolist(), (0.5 * knots).tolist()), frame)
    raised = TipCalibration(Calibrator("isotonic", knots.tolist(), (0.5 + 0.5 * knots).tolist()), frame)
    # Asked for by name before it exists: one line that says how to make it.
    with pytest.raises(InputError, match="calibrate-confidence"):
        TipDetector.from_checkpoint(tmp_path / "m", calibration="clean")
    halved.save(calibration_path(tmp_path / "m"))
    raised.save(calibration_path(tmp_path / "m", "clean"))
    assert calibration_path(tmp_path / "m", "clean").name == "model.calibration-clean.json"
    default = TipDetector.from_checkpoint(tmp_path / "m")
    clean = TipDetector.from_checkpoint(tmp_path / "m", calibration="clean")
    own = TipDetector.from_checkpoint(tmp_path / "m", calibration=calibration_path(tmp_path / "m", "clean"))
    for p, d, c, o in zip(raw, default.predict_batch(masks), clean.predict_batch(masks), own.predict_batch(masks)):
        assert np.allclose(d.confidence, 0.5 * p.confidence, atol=1e-6)
        assert np.allclose(c.confidence, 0.5 + 0.5 * p.confidence, atol=1e-6)
        assert np.allclose(o.confidence, c.confidence)
    # Exported from either, both calibrations go along under their own names.
    for name, detector in (("from_default", default), ("from_clean", clean)):
        export_weights(detector, tmp_path / name)
        for kind in ("flawed", "clean"):
            assert (calibration_path(tmp_path / name, kind).read_text()
                    == calibration_path(tmp_path / "m", kind).read_text())
    # A file of one's own becomes the export's default calibration.
    (tmp_path / "mine.json").write_text(calibration_path(tmp_path / "m", "clean").read_text())
    export_weights(TipDetector.from_checkpoint(tmp_path / "m", calibration=tmp_path / "mine.json"), tmp_path / "e")
    assert calibration_path(tmp_path / "e").read_text() == (tmp_path / "mine.json").read_text()
    for bad, words in (("cleaner", "choose flawed or clean"), (str(tmp_path / "none.json"), "no such file")):
        with pytest.raises(InputError, match=words):
            TipDetector.from_checkpoint(tmp_path / "m", calibration=bad)
    one = sorted((data / "masks").glob("*.png"))[0]
    for kind in ("clean", "flawed"):
        ok = _cli("predict", str(one), "--checkpoint", str(tmp_path / "m"), "--out", str(tmp_path / f"o_{kind}"),
                  "--no-progress", "--calibration", kind)
        assert ok.returncode == 0, ok.stderr
    bad = _cli("predict", str(one), "--checkpoint", str(tmp_path / "m"), "--out", str(tmp_path / "o_bad"),
               "--no-progress", "--calibration", "cleaner")
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o_bad").exists()
