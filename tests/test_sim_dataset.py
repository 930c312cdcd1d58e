"""The dataset on disk: format, determinism across processes, resume after a kill, refusals, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from tooltipnet.errors import InputError
from tooltipnet.io.coco import read_coco
from tooltipnet.labels import Part
from tooltipnet.sim.dataset import DatasetSpec, contact_sheet, generate_dataset, make_split, split_sizes

CLI = [sys.executable, "-c", "import sys; from tooltipnet.cli import main; sys.argv[0] = 'tooltipnet'; main()"]


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def run_cli(*args, **kw):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=120, **kw)


def test_split_is_the_papers_and_proportional():
    assert split_sizes(9915) == (8092, 1823)
    assert split_sizes(100) == (82, 18)
    assert split_sizes(1) == (1, 0)
    s = make_split(50, 3)
    assert sorted(s["train"] + s["test"]) == list(range(50)) and len(s["train"]) == 41
    assert make_split(50, 3) == s and make_split(50, 4) != s


def test_format_matches_the_architecture(tmp_path):
    out = tmp_path / "ds"
    generate_dataset(out, DatasetSpec(num=6, seed=2), workers=1, show_progress=False)
    assert {p.name for p in out.iterdir()} == {"dataset.json", "annotations.json", "split.json", "masks", "jaws",
                                               "records"}
    doc = json.loads((out / "annotations.json").read_text())
    assert doc["categories"][0]["keypoints"] == ["jaw1_tip", "jaw2_tip"]
    images = read_coco(out / "annotations.json")
    assert [im.image_id for im in images] == list(range(6))
    for im in images:
        labels = cv2.imread(str(out / im.file_name), cv2.IMREAD_UNCHANGED)
        jaws = cv2.imread(str(out / im.meta["jaws_file"]), cv2.IMREAD_UNCHANGED)
        assert labels.dtype == np.uint8 and labels.shape == (512, 640) and jaws.shape == (512, 640)
        assert np.array_equal(labels == Part.GRIPPER, jaws > 0)
        inst = im.instances[0]
        assert inst.area == np.count_nonzero(labels)
        x, y, w, h = inst.bbox
        rows, cols = np.nonzero(labels)
        assert (x, y, w, h) == (cols.min() - 0.5, rows.min() - 0.5, cols.max() - cols.min() + 1,
                                rows.max() - rows.min() + 1)
        meta = im.meta
        assert set(meta) >= {"camera", "joints", "cam_T_instrument", "tips_3d", "tips_inside", "tips_occluded"}
        cam = meta["camera"]
        tips_3d = np.array(meta["tips_3d"])
        proj = np.stack([cam["fx"] * tips_3d[:, 0] / tips_3d[:, 2] + cam["cx"],
                         cam["fy"] * tips_3d[:, 1] / tips_3d[:, 2] + cam["cy"]], 1)
        np.testing.assert_allclose(inst.tips, proj, atol=1e-3)
        expected_v = [2 if a and not b else 1 for a, b in zip(meta["tips_inside"], meta["tips_occluded"])]
        assert list(inst.visibility) == expected_v


def test_same_bytes_whatever_the_number_of_processes(tmp_path):
    generate_dataset(tmp_path / "one", DatasetSpec(num=10, seed=5), workers=1, show_progress=False)
    generate_dataset(tmp_path / "two", DatasetSpec(num=10, seed=5), workers=2, show_progress=False)
    a, b = tree(tmp_path / "one"), tree(tmp_path / "two")
    assert len(a) == 3 + 3 * 10 and a == b  # 3 JSON files, 2 PNGs + 1 record per sample
    generate_dataset(tmp_path / "other", DatasetSpec(num=10, seed=6), workers=1, show_progress=False)
    assert tree(tmp_path / "other")["masks/000000.png"] != a["masks/000000.png"]


def test_resume_after_a_kill_gives_the_same_dataset(tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(CLI + ["simulate", "--out", str(out), "--num", "150", "--workers", "1", "--seed", "9",
                                   "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None and len(list(out.glob("records/*.json"))) < 25:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((out / "records").glob("*.json")))
    assert 25 <= done < 150 and not (out / "annotations.json").exists()
    # Nothing half-written under a final name. pathlib's glob also lists the hidden temporary files of writes the
    # kill cut short (".NAME.XXXX.partial.png", empty): they are not final names, and the resume removes them.
    finals = [png for png in (out / "masks").glob("*.png") if not png.name.startswith(".")]
    assert len(finals) >= 25
    for png in finals:
        assert cv2.imread(str(png), cv2.IMREAD_UNCHANGED) is not None
    # finish it with another number of processes but the same arguments (a smaller run would be refused)
    r = run_cli("simulate", "--out", out, "--num", 150, "--workers", 2, "--seed", 9, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert not list(out.rglob(".*partial*"))
    records = sorted((out / "records").glob("*.json"))
    assert len(records) == 150
    # the samples written before the kill are the ones a fresh run writes
    fresh = tmp_path / "fresh"
    generate_dataset(fresh, DatasetSpec(num=30, seed=9), workers=1, show_progress=False)
    for i in range(30):
        assert (out / "masks" / f"{i:06d}.png").read_bytes() == (fresh / "masks" / f"{i:06d}.png").read_bytes()
        assert (out / "records" / f"{i:06d}.json").read_bytes() == (fresh / "records" / f"{i:06d}.json").read_bytes()


def test_a_different_dataset_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "ds"
    generate_dataset(out, DatasetSpec(num=4, seed=1), workers=1, show_progress=False)
    before = tree(out)
    r = run_cli("simulate", "--out", out, "--num", 5, "--seed", 1, "--no-progress")
    assert r.returncode != 0 and r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1
    assert "different dataset" in r.stderr and "--overwrite" in r.stderr
    assert tree(out) == before
    r = run_cli("simulate", "--out", out, "--num", 5, "--seed", 1, "--no-progress", "--overwrite", "--workers", 1)
    assert r.returncode == 0, r.stderr
    assert len(list((out / "masks").glob("*.png"))) == 5
    # the same arguments again: nothing to do, nothing changes
    after = tree(out)
    assert run_cli("simulate", "--out", out, "--num", 5, "--seed", 1, "--no-progress").returncode == 0
    assert tree(out) == after
    stranger = tmp_path / "holiday_photos"
    stranger.mkdir()
    (stranger / "beach.jpg").write_bytes(b"x")
    r = run_cli("simulate", "--out", stranger, "--num", 2, "--no-progress")
    assert r.returncode != 0 and "not empty" in r.stderr and [p.name for p in stranger.iterdir()] == ["beach.jpg"]


def write_bad_instrument(folder: Path, kind: str) -> Path:
    from tooltipnet.sim.instrument import write_lnd_assets

    yaml_path = write_lnd_assets(folder)
    if kind == "urdf":
        (folder / "lnd.urdf").write_text((folder / "lnd.urdf").read_text()[:-40])
    elif kind == "yaml":
        yaml_path.write_text("joints: [roll\n")
    elif kind == "limits":
        yaml_path.write_text(yaml_path.read_text().replace("pitch: [-1.396, 1.396]", "pitch: [1.396, -1.396]"))
    elif kind == "mesh":
        (folder / "wrist.obj").write_bytes(b"\x00\x01garbage" * 10)
    return yaml_path


@pytest.mark.parametrize("case", ["negative", "zero", "workers", "unwritable", "urdf", "yaml", "limits", "mesh",
                                  "config"])
def test_bad_input_one_line_nonzero_nothing_written(tmp_path, case):
    out = tmp_path / "out"
    args = ["simulate", "--out", out, "--num", 3, "--no-progress"]
    expect = {"negative": "--num", "zero": "--num", "workers": "--workers", "unwritable": "cannot write",
              "urdf": "lnd.urdf", "yaml": "lnd.yaml", "limits": "reversed", "mesh": "wrist.obj",
              "config": "clossed_rate"}[case]
    if case == "negative":
        args[4] = -5
    elif case == "zero":
        args[4] = 0
    elif case == "workers":
        args += ["--workers", 0]
    elif case == "unwritable":
        blocker = tmp_path / "a_file"
        blocker.write_text("")
        out = blocker / "out"
        args[2] = out
    elif case == "config":
        (tmp_path / "sim.yaml").write_text("clossed_rate: 0.5\n")
        args += ["--scene-config", tmp_path / "sim.yaml"]
    else:
        args += ["--instrument", write_bad_instrument(tmp_path / "inst", case)]
    r = run_cli(*args)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_realistic_masks_go_through_flaws_and_tips_stay_clean(tmp_path, monkeypatch):
    calls = []

    def make_realistic(labels, rng):
        calls.append(labels.shape)
        eroded = cv2.erode(labels, np.ones((5, 5), np.uint8))
        return np.where(rng.uniform(size=labels.shape) < 0.01, 0, eroded).astype(np.uint8)

    fake = types.ModuleType("tooltipnet.sim.flaws")
    fake.make_realistic = make_realistic
    monkeypatch.setitem(sys.modules, "tooltipnet.sim.flaws", fake)
    generate_dataset(tmp_path / "clean", DatasetSpec(num=3, seed=1), workers=1, show_progress=False)
    generate_dataset(tmp_path / "real", DatasetSpec(num=3, seed=1, realistic=True), workers=1, show_progress=False)
    assert len(calls) == 3
    clean, real = read_coco(tmp_path / "clean" / "annotations.json"), read_coco(tmp_path / "real" / "annotations.json")
    for a, b in zip(clean, real):
        np.testing.assert_array_equal(a.tips, b.tips)
        la = cv2.imread(str(tmp_path / "clean" / a.file_name), cv2.IMREAD_UNCHANGED)
        lb = cv2.imread(str(tmp_path / "real" / b.file_name), cv2.IMREAD_UNCHANGED)
        assert np.count_nonzero(lb) < np.count_nonzero(la)
        jb = cv2.imread(str(tmp_path / "real" / b.meta["jaws_file"]), cv2.IMREAD_UNCHANGED)
        assert not np.any(jb[lb != Part.GRIPPER])
    assert json.loads((tmp_path / "real" / "dataset.json").read_text())["realistic"] is True


def test_show_draws_a_contact_sheet(tmp_path):
    out = tmp_path / "ds"
    generate_dataset(out, DatasetSpec(num=5, seed=3), workers=1, show_progress=False)
    sheet = contact_sheet(out, n=4, columns=2)
    assert sheet.ndim == 3 and sheet.shape[1] == 2 * 320 and sheet.shape[0] == 2 * 256
    assert (sheet[..., 2] == 255).any() and (sheet[..., 0] == 255).any()  # shaft blue, gripper red drawn
    r = run_cli("show", out, "--out", tmp_path / "sheet.png", "--n", 5)
    assert r.returncode == 0, r.stderr
    assert cv2.imread(str(tmp_path / "sheet.png")).shape == (2 * 256, 3 * 320, 3)
    r = run_cli("show", tmp_path / "nothing_here")
    assert r.returncode != 0 and r.stderr.startswith("error: ") and "annotations.json" in r.stderr
    with pytest.raises(InputError):
        contact_sheet(out, n=0)


def test_scene_config_file_changes_the_dataset_and_its_identity(tmp_path):
    (tmp_path / "sim.yaml").write_text("closed_rate: 1.0\nnearly_closed_rate: 0.0\ncamera: {width: 160, height: 128}\n")
    out = tmp_path / "ds"
    r = run_cli("simulate", "--out", out, "--num", 6, "--workers", 1, "--no-progress", "--scene-config",
                tmp_path / "sim.yaml")
    assert r.returncode == 0, r.stderr
    images = read_coco(out / "annotations.json")
    assert all(im.meta["joints"]["q4"] == 0.0 and (im.width, im.height) == (160, 128) for im in images)
    assert json.loads((out / "dataset.json").read_text())["scene_config"]["closed_rate"] == 1.0
    r = run_cli("simulate", "--out", out, "--num", 6, "--no-progress")  # default config: a different dataset
    assert r.returncode != 0 and "scene_config" in r.stderr


@pytest.mark.parametrize("workers", [1, 2])
def test_no_gl_context_is_one_error_before_anything_is_written(tmp_path, monkeypatch, workers):
    import moderngl

    import tooltipnet.sim.render as render

    def fail(*args, **kwargs):
        raise Exception("cannot open EGL display")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    monkeypatch.setattr(render, "_RENDERER", None)
    with pytest.raises(Exception) as err:
        generate_dataset(tmp_path / "ds", DatasetSpec(num=3), workers=workers, show_progress=False)
    assert "apt-get install libegl1" in str(err.value)
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("realistic", [False, True])
def test_two_instrument_frames_carry_an_instance_map_and_one_annotation_each(tmp_path, realistic):
    from tooltipnet.io.keypoints import read_instrument_tips
    from tooltipnet.training.data import load_samples

    out = tmp_path / "pairs"
    spec = DatasetSpec(num=3, seed=4, realistic=realistic, instruments=2)
    generate_dataset(out, spec, workers=1, show_progress=False)
    images = read_coco(out / "annotations.json")
    assert [[inst.track_id for inst in img.instances] for img in images] == [[1, 2]] * 3
    for img in images:
        labels = cv2.imread(str(out / img.file_name), cv2.IMREAD_UNCHANGED)
        ids = cv2.imread(str(out / img.meta["instances_file"]), cv2.IMREAD_UNCHANGED)
        assert set(np.unique(ids)) <= {0, 1, 2} and not ((ids > 0) & (labels == 0)).any()
        assert np.array_equal(ids > 0, labels > 0)  # every labelled pixel is someone's, the flawed ones too
        assert len(img.meta["instruments"]) == 2 and "camera" in img.meta
        for inst in img.instances:  # each annotation's box is its own instrument's pixels
            rows, cols = np.nonzero(ids == inst.track_id)
            assert inst.bbox[0] == cols.min() - 0.5 and inst.area == rows.size
    tips, _ = read_instrument_tips(out / "annotations.json")
    assert all(t.shape == (2, 2, 2) for t in tips.values())
    # The same spec resumes; one instrument per frame is another dataset; training refuses frames of two.
    generate_dataset(out, spec, workers=1, show_progress=False)
    with pytest.raises(InputError, match="instruments"):
        generate_dataset(out, DatasetSpec(num=3, seed=4, realistic=realistic), workers=1, show_progress=False)
    with pytest.raises(InputError, match="every image holds several instruments"):
        load_samples(out, "all")


def test_one_instrument_identity_has_no_instruments_key():
    assert "instruments" not in DatasetSpec(num=3).identity("x")
    assert DatasetSpec(num=3, instruments=2).identity("x")["instruments"] == 2
    with pytest.raises(InputError, match="--instruments must be one of 1, 2"):
        DatasetSpec(num=3, instruments=3)
