"""Tracking: jaw identity kept against a detector that swaps, smoothing lowers the error, gaps stay NaN, order checked."""

import csv
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.downstream.tracking import (
    check_frame_order,
    count_swaps,
    iter_mask_frames,
    list_mask_frames,
    track_detections,
    track_masks,
)
from tooltipnet.errors import InputError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.labels import Part, colourize
from tooltipnet.prediction import TipPrediction


def _truth(n=120):
    """Two jaw tips circling each other while the instrument sweeps across the image, (n, 2, 2) px."""
    t = np.arange(n, dtype=float)
    centre = np.stack([320 + 150 * np.sin(t / 40), 256 + 100 * np.sin(t / 27 + 1)], axis=1)
    offset = np.stack([12 * np.cos(t / 30), 12 * np.sin(t / 30)], axis=1)
    return t.astype(int), np.stack([centre + offset, centre - offset], axis=1)


def _noisy_swapping(true, sigma=3.0, swap_rate=0.5, miss_rate=0.0, seed=0):
    rng = np.random.default_rng(seed)
    det = true + rng.normal(0, sigma, true.shape)
    swap = rng.random(len(true)) < swap_rate
    det[swap] = det[swap][:, ::-1]
    det[rng.random(len(true)) < miss_rate] = np.nan
    return det


def test_no_swaps_when_the_detector_swaps_at_random():
    frames, true = _truth()
    det = _noisy_swapping(true)
    assert count_swaps(det, true) > 20  # the raw detections flip identity all the time
    for mode in ("none", "online", "offline"):
        tr = track_detections(frames, det, mode=mode)
        assert count_swaps(tr.tips, true) == 0, mode
        assert tr.reordered.sum() > 20


def test_smoothing_lowers_rmse():
    frames, true = _truth()
    det = _noisy_swapping(true, sigma=3.0, seed=1)
    raw = np.nanmean(frame_rmse(det, true))
    online = np.nanmean(frame_rmse(track_detections(frames, det, mode="online").tips, true))
    offline = track_detections(frames, det, mode="offline")
    smoothed = np.nanmean(frame_rmse(offline.tips, true))
    assert online < 0.85 * raw
    assert smoothed < 0.6 * raw and smoothed < online
    assert offline.measurement_std == pytest.approx(3.0, rel=0.25)  # estimated from the data


def test_gaps_stay_nan_and_are_bridged():
    frames, true = _truth(100)
    det = _noisy_swapping(true, sigma=1.0, swap_rate=0.0, seed=2)
    det[30:36] = np.nan  # the instrument leaves the view
    det[60, 1] = np.nan  # one jaw tip hidden
    tr = track_detections(frames, det)
    assert np.isnan(tr.tips[30:36]).all()
    assert np.isnan(tr.tips[60, 1]).all() and np.isfinite(tr.tips[60, 0]).all()
    assert np.isnan(tr.velocity[30:36]).all()
    seen = np.isfinite(tr.tips).all(axis=(1, 2))
    assert seen.sum() == 100 - 7
    assert np.nanmax(frame_rmse(tr.tips[seen], true[seen], pairing="identity")) < 3.0


def test_frames_out_of_order_is_an_error():
    with pytest.raises(InputError, match="frames out of order: frame 3 comes after frame 5"):
        check_frame_order([1, 2, 5, 3])
    with pytest.raises(InputError, match="frame 2 repeats frame 2"):
        track_detections([0, 1, 2, 2], np.zeros((4, 2, 2)))
    # Frame numbers may jump: the filter predicts over the jump.
    assert track_detections([0, 1, 5, 6], np.zeros((4, 2, 2)) + 10).tips.shape == (4, 2, 2)


def test_one_tip_seen_keeps_its_jaw():
    frames, true = _truth(80)
    det = _noisy_swapping(true, sigma=0.5, swap_rate=0.0, seed=3)
    det[40:45, 0] = det[40:45, 1]  # the detector reports only jaw 2's tip, in slot 0
    det[40:45, 1] = np.nan
    tr = track_detections(frames, det)
    assert np.isnan(tr.tips[40:45, 0]).all()
    np.testing.assert_allclose(tr.tips[40:45, 1], true[40:45, 1], atol=2.0)


def _mask_with_jaws(tips, size=(160, 128)):
    """A schematic mask: shaft and wrist on the left, two gripper blades ending at the given tips (2, 2)."""
    w, h = size
    labels = np.zeros((h, w), np.uint8)
    base = tips.mean(axis=0) - np.array([18.0, 0.0])
    cv2.line(labels, (0, int(base[1])), (int(base[0]) - 8, int(base[1])), int(Part.SHAFT), 9)
    cv2.line(labels, (int(base[0]) - 8, int(base[1])), (int(base[0]), int(base[1])), int(Part.WRIST), 7)
    for tip in tips:
        cv2.line(labels, (int(base[0]), int(base[1])), (int(round(tip[0])), int(round(tip[1]))), int(Part.GRIPPER), 3)
    return labels


def _oracle(truth_by_mask_id, sigma, seed):
    """A detector that knows the truth: adds noise and randomly swaps the two tips."""
    rng = np.random.default_rng(seed)

    def detect(labels):
        tips = truth_by_mask_id[int(labels[0, 0])] + rng.normal(0, sigma, (2, 2))
        return TipPrediction(tips[::-1] if rng.random() < 0.5 else tips, np.array([0.9, 0.8]))

    return detect


def test_track_masks_with_a_callable_detector():
    frames, true = _truth(40)
    true = true / 4  # 160x128 masks
    masks = []
    for k in range(40):
        m = _mask_with_jaws(true[k])
        m[0, 0] = k  # lets the oracle find the frame's truth
        masks.append((int(frames[k]), m))
    trajectories, first = track_masks(masks, _oracle(dict(enumerate(true)), 1.0, 4))
    assert len(trajectories) == 1 and first is masks[0][1]
    tr = trajectories[0]
    assert count_swaps(tr.tips, true) == 0
    assert np.nanmean(frame_rmse(tr.tips, true)) < 1.0
    np.testing.assert_allclose(tr.confidence[np.isfinite(tr.confidence)].max(), 0.9)


def test_folder_order_is_numeric_and_duplicates_are_named(tmp_path):
    for name in ("f_10.png", "f_2.png", "f_1.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((8, 8), np.uint8))
    assert [p.name for p in list_mask_frames(tmp_path)] == ["f_1.png", "f_2.png", "f_10.png"]
    cv2.imwrite(str(tmp_path / "g_002.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(InputError, match="both claim frame 2"):
        list_mask_frames(tmp_path)


def _write_sequence(folder, n=24, video=None):
    frames, true = _truth(n * 3)
    true = true[::3] / 4
    folder.mkdir(parents=True, exist_ok=True)
    writer = None
    for k in range(n):
        labels = _mask_with_jaws(true[k])
        cv2.imwrite(str(folder / f"frame_{k:04d}.png"), labels)
        if video is not None:
            if writer is None:
                writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, labels.shape[::-1])
            writer.write(cv2.cvtColor(colourize(labels), cv2.COLOR_RGB2BGR))
    if writer is not None:
        writer.release()
    return true


def test_video_of_colour_masks_reads_as_labels(tmp_path):
    _write_sequence(tmp_path / "m", n=5, video=tmp_path / "seq.avi")
    from_folder = [labels for _, labels in iter_mask_frames(tmp_path / "m")]
    from_video = [labels for _, labels in iter_mask_frames(tmp_path / "seq.avi")]
    assert len(from_video) == 5
    for a, b in zip(from_folder, from_video):
        assert np.mean(a == b) > 0.97  # MJPG blurs edges; snapping recovers the labels elsewhere


def test_a_folder_its_listed_files_and_a_single_listed_file_read_alike(tmp_path):
    _write_sequence(tmp_path / "m", n=3)
    files = sorted((tmp_path / "m").iterdir())
    from_folder = list(iter_mask_frames(tmp_path / "m"))
    from_files = list(iter_mask_frames(files))
    assert [n for n, _ in from_folder] == [n for n, _ in from_files] == [0, 1, 2]
    for (_, a), (_, b) in zip(from_folder, from_files):
        np.testing.assert_array_equal(a, b)
    (number, labels), = iter_mask_frames(files[2:])  # a folder of one mask is listed as one file
    assert number == 2
    np.testing.assert_array_equal(labels, from_folder[2][1])


def test_cli_track_end_to_end(tmp_path):
    _write_sequence(tmp_path / "masks", n=24)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir", str(out),
                                 "--overlay", "overlay.avi", "--fps", "10"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert len(rows) == 48 and {r["tip"] for r in rows} == {"1", "2"}
    assert all(r["speed_px_per_s"] != "" for r in rows if r["x"] != "")
    assert (out / "trajectories.png").stat().st_size > 10_000
    cap = cv2.VideoCapture(str(out / "overlay.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 24
    cap.release()


def test_a_mask_file_that_cannot_be_read_is_a_gap_in_the_track_not_its_end(tmp_path):
    _write_sequence(tmp_path / "masks", n=12)
    files = sorted((tmp_path / "masks").iterdir())
    for broken in (files[0], files[5]):  # the first frame too: its blank takes the size of the next readable one
        broken.write_bytes(broken.read_bytes()[:200])
    seen = []
    frames = list(iter_mask_frames(tmp_path / "masks", on_unreadable=lambda n, path, exc: seen.append((n, path))))
    assert [n for n, _ in seen] == [0, 5] and [n for n, _ in frames] == list(range(12))
    assert not frames[0][1].any() and not frames[5][1].any() and frames[0][1].shape == frames[1][1].shape
    with pytest.raises(InputError, match="not a readable image"):
        list(iter_mask_frames(tmp_path / "masks"))
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out", str(out),
                                 "--overlay", "overlay.avi", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert sum("tracked as a frame without tips" in line for line in r.output.splitlines()) == 2
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert len(rows) == 24
    gaps = {int(row["frame"]) for row in rows if row["status"] == "unreadable"}
    assert gaps == {0, 5} and all(row["x"] == "" for row in rows if int(row["frame"]) in gaps)
    assert sum(row["x"] != "" for row in rows) >= 18  # the other frames are tracked as before
    cap = cv2.VideoCapture(str(out / "overlay.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    cap.release()
    strict = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out",
                                      str(tmp_path / "o2"), "--no-progress", "--strict"])
    assert strict.exit_code == 2 and "not a readable image" in strict.output
    for f in files:
        f.write_bytes(b"")
    none = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out",
                                    str(tmp_path / "o3"), "--no-progress"])
    assert none.exit_code == 2 and "error:" in none.output


def test_cli_track_bad_source_is_one_line_error(tmp_path):
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(app, ["track", str(tmp_path / "empty"), "--method", "svd"])
    assert r.exit_code == 2 and "error:" in r.output and "no mask files" in r.output


def test_two_instruments_are_tracked_apart():
    frames, true = _truth(30)
    other = true[:, ::-1] + np.array([-150.0, 90.0])

    def detector(labels, k=iter(range(30))):
        i = next(k)
        return [TipPrediction(true[i], instance_id=1), TipPrediction(other[i][::-1], instance_id=2)]

    trajectories, _ = track_masks(((f, np.zeros((4, 4), np.uint8)) for f in frames), detector)
    assert [t.instance_id for t in trajectories] == [1, 2]
    np.testing.assert_allclose(trajectories[0].tips, true, atol=0.5)
    assert np.nanmean(frame_rmse(trajectories[1].tips, other)) < 0.5


def test_cli_track_files_out_of_order(tmp_path):
    _write_sequence(tmp_path / "m", n=12)
    files = sorted((tmp_path / "m").glob("*.png"))
    r = CliRunner().invoke(app, ["track", str(files[0]), str(files[2]), str(files[1]), "--method", "svd",
                                 "--out-dir", str(tmp_path / "out")])
    assert r.exit_code == 2
    assert "error: frames out of order: frame_0001.png (frame 1) comes after frame_0002.png (frame 2)" in r.output
    assert not (tmp_path / "out").exists()
    r = CliRunner().invoke(app, ["track", *map(str, files), "--method", "svd", "--out-dir", str(tmp_path / "out"),
                                 "--overlay", "none"])
    assert r.exit_code == 0, r.output
    assert len((tmp_path / "out" / "trajectory.csv").read_text().splitlines()) == 1 + 2 * 12


def test_cli_track_follows_the_instruments_of_instance_maps(tmp_path):
    from tooltipnet.sim.multi import compose_instruments, drawn_instrument

    (tmp_path / "masks").mkdir()
    (tmp_path / "ids").mkdir()
    truths = {2: [], 5: []}
    for k in range(8):
        under = drawn_instrument((320, 256), pivot=(150 + 2 * k, 128 + k), shaft_angle=0.0, shaft_width=30,
                                 opening=0.5)
        over = drawn_instrument((320, 256), pivot=(185 + 2 * k, 120 + k), shaft_angle=-2.2, shaft_width=30,
                                opening=0.6)
        cv2.imwrite(str(tmp_path / "masks" / f"frame_{k:04d}.png"), compose_instruments([under.labels, over.labels]))
        ids = np.where(over.labels > 0, 2, np.where(under.labels > 0, 5, 0)).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "ids" / f"frame_{k:04d}.png"), ids)
        truths[2].append(over.tips)
        truths[5].append(under.tips)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir", str(out),
                                 "--overlay", "none", "--instances", str(tmp_path / "ids")])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert {row["instrument"] for row in rows} == {"2", "5"}  # the map's ids are the tracks
    for instance_id, true in truths.items():
        tips = np.full((8, 2, 2), np.nan)
        for row in rows:
            if row["instrument"] == str(instance_id) and row["x"] != "":
                tips[int(row["frame"]), int(row["tip"]) - 1] = float(row["x"]), float(row["y"])
        assert np.nanmedian(frame_rmse(tips, np.array(true))) < 5.0
    # Without the maps the splitter is not asked: the mask goes to the detector as one instrument.
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir",
                                 str(tmp_path / "out1"), "--overlay", "none"])
    assert r.exit_code == 0 and {row["instrument"] for row in csv.DictReader((tmp_path / "out1" /
                                                                              "trajectory.csv").open())} == {"0"}
    # A map missing for one frame stops the run before any detection, in one line.
    (tmp_path / "ids" / "frame_0003.png").unlink()
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir",
                                 str(tmp_path / "out2"), "--instances", str(tmp_path / "ids")])
    assert r.exit_code == 2 and "no instance map for frame_0003.png" in r.output
    assert not (tmp_path / "out2").exists()


def test_cli_track_follows_the_instruments_a_palette_names_as_their_instance_maps_would(tmp_path):
    """SAM 2 masks of two instruments, six object ids in each frame: a palette naming each instrument's ids tracks
    them as the instance maps of those ids do, reading every frame once."""
    from tooltipnet.labels import Part
    from tooltipnet.sim.multi import drawn_instrument

    for folder in ("sam2", "ids"):
        (tmp_path / folder).mkdir()
    for k in range(8):
        under = drawn_instrument((320, 256), pivot=(150 + 2 * k, 128 + k), shaft_angle=0.0, shaft_width=30,
                                 opening=0.5)
        over = drawn_instrument((320, 256), pivot=(185 + 2 * k, 120 + k), shaft_angle=-2.2, shaft_width=30,
                                opening=0.6)
        ids = np.zeros((256, 320), np.uint8)
        for first, drawn in ((4, under), (1, over)):
            for part, offset in ((Part.GRIPPER, 0), (Part.WRIST, 1), (Part.SHAFT, 2)):
                ids[drawn.labels == part] = first + offset
        cv2.imwrite(str(tmp_path / "sam2" / f"frame_{k:04d}.png"), ids)
        cv2.imwrite(str(tmp_path / "ids" / f"frame_{k:04d}.png"), np.where(ids == 0, 0, np.where(ids <= 3, 1, 2))
                    .astype(np.uint8))
    palette = "psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=4;psm3.wrist=5;psm3.shaft=6"
    base = ["track", str(tmp_path / "sam2"), "--method", "svd", "--overlay", "none"]
    r = CliRunner().invoke(app, [*base, "--out-dir", str(tmp_path / "named"), "--palette", palette])
    assert r.exit_code == 0, r.output
    assert "instrument 1 (psm1): 8 frames" in r.output and "instrument 2 (psm3): 8 frames" in r.output
    parts_only = "gripper=1|4;wrist=2|5;shaft=3|6"
    r = CliRunner().invoke(app, [*base, "--out-dir", str(tmp_path / "maps"), "--palette", parts_only,
                                 "--instances", str(tmp_path / "ids")])
    assert r.exit_code == 0, r.output
    named = (tmp_path / "named" / "trajectory.csv").read_text()
    assert named == (tmp_path / "maps" / "trajectory.csv").read_text()
    assert {row["instrument"] for row in csv.DictReader(named.splitlines())} == {"1", "2"}
    r = CliRunner().invoke(app, [*base, "--out-dir", str(tmp_path / "both"), "--palette", palette, "--split"])
    assert r.exit_code == 2 and "--split and a --palette that names instruments (psm1, psm3)" in r.output


def test_instrument_association_keeps_ids_when_the_splitters_order_swaps():
    from tooltipnet.downstream.tracking import InstrumentAssociation

    def box(x0, y0):
        m = np.zeros((60, 80), bool)
        m[y0:y0 + 10, x0:x0 + 10] = True
        return m

    assoc = InstrumentAssociation(max_gap=2)
    assert assoc.assign(0, [box(5, 5), box(50, 30)]) == [1, 2]
    assert assoc.assign(1, [box(52, 31), box(7, 6)]) == [2, 1]  # listed the other way round: ids follow the masks
    assert assoc.assign(2, [box(30, 45), box(8, 7)]) == [3, 1]  # a newcomer gets a new id; 2 is unseen
    assert assoc.assign(5, [box(54, 32)]) == [4]  # 2 was last seen 4 frames ago, beyond max_gap: a new track


def test_instrument_association_keeps_both_ids_through_a_crossing():
    """Two instruments enter from opposite borders; while they cross the splitter gives their union, and the
    bodies move so far that no mask overlaps an earlier one: where each enters the image tells them apart."""
    from tooltipnet.downstream.tracking import InstrumentAssociation

    def instrument(side, x0, y0):
        m = np.zeros((80, 160), bool)
        if side == "left":
            m[35:45, 0:12] = True  # the shaft's entry, within the 12-px border band
        else:
            m[35:45, 148:160] = True
        m[y0:y0 + 30, x0:x0 + 30] = True  # the rest, away from the border
        return m

    def tips_at(x0, y0):
        return np.array([[x0 + 5.0, y0 + 5.0], [x0 + 25.0, y0 + 5.0]])

    for answered, expected in (("left", 1), ("right", 2)):
        assoc = InstrumentAssociation()
        a0, b0 = instrument("left", 20, 20), instrument("right", 110, 25)
        assert assoc.assign(0, [a0, b0], [tips_at(20, 20), tips_at(110, 25)]) == [1, 2]
        merged = instrument("left", 50, 15) | instrument("right", 80, 35)
        near = tips_at(52, 15) if answered == "left" else tips_at(82, 35)
        assert assoc.assign(1, [merged], [near]) == [expected]  # the answer goes to the instrument it is near
        owners = assoc.partition(0, merged)  # each pixel of the union to the instrument last seen nearest it
        np.testing.assert_array_equal(np.unique(owners), [0, 1, 2])
        assert (owners[35:45, 0:12] == 1).all() and (owners[35:45, 148:160] == 2).all()
        assert (owners[15:45, 50:65] == 1).all() and (owners[35:65, 96:110] == 2).all()
        assert ((owners > 0) == merged).all()
        for k in range(2, 20):  # a crossing longer than max_gap (15) keeps the hidden track alive
            assoc.assign(k, [merged], [near])
        a2, b2 = instrument("right", 20, 40), instrument("left", 115, 20)  # parted, listed right first
        ids = assoc.assign(20, [a2, b2], [tips_at(20, 40), tips_at(115, 20)])
        assert ids == [2, 1]
        assert assoc.next_id == 3  # no third track was started


def test_offline_split_goes_back_through_a_start_where_the_instruments_are_merged(monkeypatch):
    """Frames 0-5 show the two instruments as one union (as the splitter does where they cross), 6-8 apart. Offline,
    the tracker goes back from frame 6 and answers for each in 0-5 too; online it cannot (it would change answers
    already given), and those frames keep the union's one answer."""
    import tooltipnet.instances as instances_module
    from tooltipnet.downstream.tracking import run_detector
    from tooltipnet.instances import Instance, InstanceResult

    def body(side, x0):
        m = np.zeros((80, 160), np.uint8)
        if side == "left":
            m[35:45, 0:12] = Part.SHAFT  # the shaft's entry, within the border band
        else:
            m[35:45, 148:160] = Part.SHAFT
        m[25:55, x0:x0 + 20] = Part.GRIPPER
        return m

    def centre_detector(labels):
        rows, cols = np.nonzero(labels == Part.GRIPPER)
        tip = [cols.mean(), rows.mean()]
        return TipPrediction(np.array([tip, tip]), np.ones(2))

    def result(labels, instance_id):
        mask = labels > 0
        return InstanceResult(Instance(instance_id, mask, labels, np.full(2, np.nan), "ok"),
                              TipPrediction(centre_detector(labels).tips, np.ones(2), "ok", instance_id))

    frames = []
    for k in range(9):
        left, right = body("left", 40 + 2 * k), body("right", 100 - 2 * k)
        frames.append((k, np.maximum(left, right), left, right))

    def fake_split(labels, detector, config=None, instance_map=None):
        k = next(i for i, f in enumerate(frames) if np.array_equal(f[1], labels))
        if k < 6:
            return None, [result(labels, 1)]
        return None, [result(frames[k][2], 1), result(frames[k][3], 2)]

    monkeypatch.setattr(instances_module, "detect_instances", fake_split)
    video = [(k, labels) for k, labels, _, _ in frames]
    _, offline, _ = run_detector(video, centre_detector, split=True, rewind=True)
    _, online, _ = run_detector(video, centre_detector, split=True, rewind=False)
    assert sorted(offline) == sorted(online) == [1, 2]
    for k in range(9):
        for track, side in ((1, 2), (2, 3)):
            expected = centre_detector(frames[k][side]).tips[0]
            np.testing.assert_allclose(offline[track]["tips"][k][0], expected, atol=1.0)
    assert all(np.isnan(online[2]["tips"][k]).all() for k in range(6))  # online: one answer while merged
    assert all(np.isfinite(online[2]["tips"][k]).all() for k in range(6, 9))


def test_cli_track_split_follows_two_instruments_without_maps(tmp_path):
    from tooltipnet.sim.multi import compose_instruments, drawn_instrument

    (tmp_path / "masks").mkdir()
    truths = []
    for k in range(8):
        left = drawn_instrument((320, 256), pivot=(110 + 2 * k, 150 - k), shaft_angle=-0.3, shaft_width=30,
                                opening=0.5)
        right = drawn_instrument((320, 256), pivot=(220 - k, 110 + k), shaft_angle=np.pi + 0.4, shaft_width=30,
                                 opening=0.8)
        cv2.imwrite(str(tmp_path / "masks" / f"frame_{k:04d}.png"), compose_instruments([left.labels, right.labels]))
        truths.append((left.tips, right.tips))
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir", str(out),
                                 "--overlay", "none", "--split"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert {row["instrument"] for row in rows} == {"1", "2"}
    for track in ("1", "2"):
        tips = np.full((8, 2, 2), np.nan)
        for row in rows:
            if row["instrument"] == track and row["x"] != "":
                tips[int(row["frame"]), int(row["tip"]) - 1] = float(row["x"]), float(row["y"])
        errors = [np.nanmedian(frame_rmse(tips, np.array([t[j] for t in truths]))) for j in (0, 1)]
        assert min(errors) < 5.0  # each track stays on one instrument for the whole sequence
    assert "several instruments" not in r.output
    # Without --split one track follows whichever instrument the detector answers for, and a warning says so.
    one = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--out-dir",
                                   str(tmp_path / "o1"), "--overlay", "none"])
    assert one.exit_code == 0, one.output
    assert "warning: 8 of 8 frames look as if they hold several instruments" in one.output and "--split" in one.output
    # The bundled model as the detector: still one line for the run, not one more per frame from the model's API.
    model = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--out-dir", str(tmp_path / "o2"),
                                     "--overlay", "none"])
    assert model.exit_code == 0, model.output
    assert sum("several instruments" in line for line in model.output.splitlines()) == 1
    both = CliRunner().invoke(app, ["track", str(tmp_path / "masks"), "--method", "svd", "--split", "--instances",
                                    str(tmp_path / "masks"), "--out-dir", str(tmp_path / "o2")])
    assert both.exit_code == 2 and "one way to tell the instruments apart" in both.output


def test_cli_track_scores_each_true_instrument_of_a_simulated_two_instrument_video(tmp_path):
    seq_dir = tmp_path / "pair"
    r = CliRunner().invoke(app, ["simulate-sequence", str(seq_dir), "--frames", "8", "--size", "320x256",
                                 "--focal", "400", "--instruments", "2", "--seed", "3"])
    assert r.exit_code == 0, r.output
    for how in (["--instances", str(seq_dir / "instances")], ["--split"]):
        out = tmp_path / how[0].strip("-")
        r = CliRunner().invoke(app, ["track", str(seq_dir / "masks"), *how, "--truth", str(seq_dir / "keypoints.yaml"),
                                     "--out-dir", str(out), "--overlay", "none"])
        assert r.exit_code == 0, r.output
        scores = json.loads((out / "track_scores.json").read_text())["instruments"]
        assert [s["instrument"] for s in scores] == ["PSM1", "PSM3"]
        assert all(s["frames"] == 8 and s["followed"] == 1.0 and s["track_changes"] == 0 for s in scores)
        assert "truth PSM3: followed by track" in r.output
        if how[0] == "--instances":  # the map's ids are the tracks: PSM1 is instrument 1
            assert [s["track"] for s in scores] == [1, 2]
        # The accuracy is the share of frames where the following track's tips, as trajectory.csv has them, lie
        # within 10 px of that instrument's truth.
        from tooltipnet.io.keypoints import read_surgpose

        rows = list(csv.DictReader((out / "trajectory.csv").open()))
        for s, arm in zip(scores, ("PSM1", "PSM3")):
            tips = np.full((8, 2, 2), np.nan)
            for row in rows:
                if row["instrument"] == str(s["track"]) and row["x"] != "":
                    tips[int(row["frame"]), int(row["tip"]) - 1] = float(row["x"]), float(row["y"])
            true = read_surgpose(seq_dir / "keypoints.yaml", arm).tips
            assert s["accuracy"] == pytest.approx(np.mean(frame_rmse(tips, true) < 10.0), abs=1e-9)
    bad = CliRunner().invoke(app, ["track", str(seq_dir / "masks"), "--truth", str(tmp_path / "none.yaml"),
                                   "--out-dir", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "none.yaml" in bad.output and not (tmp_path / "bad").exists()


def test_cli_track_truth_meets_masks_by_the_number_in_their_names(tmp_path):
    seq = tmp_path / "seq"
    r = CliRunner().invoke(app, ["simulate-sequence", str(seq), "--frames", "5", "--size", "320x256", "--focal", "400"])
    assert r.exit_code == 0, r.output
    named = tmp_path / "named"
    named.mkdir()
    for f in (seq / "masks").iterdir():
        (named / f"frame_{f.name}").write_bytes(f.read_bytes())
    rows = list(csv.reader((seq / "ground_truth.csv").open()))
    with (tmp_path / "truth.csv").open("w", newline="") as fh:  # frames named as their mask files are
        csv.writer(fh).writerows([rows[0]] + [[f"frame_{int(r[0]):06d}.png", *r[1:]] for r in rows[1:]])
    scores = []
    for masks, truth in ((seq / "masks", seq / "ground_truth.csv"), (named, tmp_path / "truth.csv")):
        out = tmp_path / f"out_{masks.name}"
        r = CliRunner().invoke(app, ["track", str(masks), "--method", "svd", "--truth", str(truth), "--out-dir",
                                     str(out), "--overlay", "none"])
        assert r.exit_code == 0, r.output
        scores.append(json.loads((out / "track_scores.json").read_text())["instruments"])
    assert scores[0] == scores[1] and scores[0][0]["frames"] == 5
    with (tmp_path / "twice.csv").open("w", newline="") as fh:  # two names, one frame number
        csv.writer(fh).writerows([rows[0]] + [[name, *r[1:]] for name in ("a_1", "b_1") for r in rows[1:3]])
    r = CliRunner().invoke(app, ["track", str(named), "--method", "svd", "--truth", str(tmp_path / "twice.csv"),
                                 "--out-dir", str(tmp_path / "bad"), "--overlay", "none"])
    assert r.exit_code == 2 and "both have the frame number 1" in r.output


def test_cli_track_runs_the_bundled_models_int8_pipeline(tmp_path):
    from tooltipnet.models.detector import ASSET_DIR

    frames = tmp_path / "frames"
    frames.mkdir()
    for k, path in enumerate(sorted((ASSET_DIR.parent / "samples" / "clean" / "masks").glob("*.png"))[:6]):
        (frames / f"frame_{k:03d}.png").write_bytes(path.read_bytes())
    raw = {}
    for runtime in ("torch", "onnx-int8"):
        out = tmp_path / runtime
        r = CliRunner().invoke(app, ["track", str(frames), "--out-dir", str(out), "--overlay", "none",
                                     "--smoothing", "none", "--runtime", runtime])
        assert r.exit_code == 0, r.output
        rows = list(csv.DictReader((out / "trajectory.csv").open()))
        raw[runtime] = np.array([[float(row["raw_x"]), float(row["raw_y"])] for row in rows]).reshape(-1, 2, 2)
    assert raw["torch"].shape == (6, 2, 2)
    assert np.median(frame_rmse(raw["onnx-int8"], raw["torch"])) < 0.5
    r = CliRunner().invoke(app, ["track", str(frames), "--method", "svd", "--runtime", "onnx"])
    assert r.exit_code == 2 and "only --method model" in r.output
