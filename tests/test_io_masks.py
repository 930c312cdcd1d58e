"""Mask readers: every encoding on a small real file written here, auto-detection, lossy snapping, bad input."""

import logging

import numpy as np
import pytest
from PIL import Image

from tooltipnet.errors import InputError
from tooltipnet.io.masks import (
    encode_mask,
    parse_palette,
    read_instance_map,
    read_mask,
    read_mask_detailed,
    write_mask,
)
from tooltipnet.labels import Part


@pytest.fixture
def labels():
    """A 24 x 32 mask with every part, and an edge between gripper and wrist (where JPEG blends colours)."""
    lab = np.zeros((24, 32), np.uint8)
    lab[4:20, 2:14] = Part.SHAFT
    lab[6:18, 14:20] = Part.WRIST
    lab[8:16, 20:30] = Part.GRIPPER
    return lab


@pytest.mark.parametrize("encoding", ["indexed", "endovis", "colour"])
def test_round_trip_each_builtin_encoding_auto_detected(tmp_path, labels, encoding):
    path = tmp_path / f"m_{encoding}.png"
    write_mask(path, labels, encoding)
    raw = np.array(Image.open(path))
    if encoding == "endovis":
        assert set(np.unique(raw)) == {0, 10, 20, 30}
    if encoding == "colour":
        assert raw.shape == (24, 32, 3)
        assert tuple(raw[10, 25]) == (255, 0, 0)  # gripper is red in RGB order, not BGR
    result = read_mask_detailed(path)
    assert result.encoding == encoding and result.snapped_pixels == 0
    np.testing.assert_array_equal(result.labels, labels)
    assert result.labels.dtype == np.uint8


def test_numpy_file_and_in_memory_array(tmp_path, labels):
    write_mask(tmp_path / "m.npy", labels)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.npy"), labels)
    np.testing.assert_array_equal(read_mask(labels.astype(np.int64) * 10), labels)  # EndoVis values in memory
    np.testing.assert_array_equal(read_mask(encode_mask(labels, "colour")), labels)
    np.testing.assert_array_equal(read_mask(labels.astype(np.float32)), labels)


def test_palette_mode_png_keeps_its_indices(tmp_path, labels):
    img = Image.fromarray(labels, mode="L").convert("P")
    img.putpalette([0, 0, 0, 200, 200, 200, 90, 90, 90, 30, 30, 30] + [0] * 756)
    img.save(tmp_path / "p.png")
    assert Image.open(tmp_path / "p.png").mode == "P"
    np.testing.assert_array_equal(read_mask(tmp_path / "p.png"), labels)


def test_user_palette_from_yaml_and_command_line(tmp_path, labels):
    colours = {"shaft": [10, 20, 30], "wrist": [200, 200, 0], "gripper": [0, 200, 200]}
    pal = parse_palette(colours)
    write_mask(tmp_path / "u.png", labels, pal)
    with pytest.raises(InputError, match="unexpected colours"):
        read_mask(tmp_path / "u.png")  # red/green/blue expected; the message names the colours it found
    (tmp_path / "pal.yaml").write_text("shaft: [10, 20, 30]\nwrist: [200, 200, 0]\ngripper: [0, 200, 200]\n")
    np.testing.assert_array_equal(read_mask(tmp_path / "u.png", palette=tmp_path / "pal.yaml"), labels)
    cli = "shaft=10,20,30;wrist=200,200,0;gripper=0,200,200"
    np.testing.assert_array_equal(read_mask(tmp_path / "u.png", palette=cli), labels)
    # Grey user values, several per part (EndoVis' 40 "other" folded into the shaft, say).
    grey = labels.astype(np.uint8) * 50
    grey[0, 0] = 7
    out = read_mask(grey, palette="shaft=50|7;wrist=100;gripper=150")
    assert out[0, 0] == Part.SHAFT and out[10, 25] == Part.GRIPPER


def test_unknown_grey_values_name_them_and_how_to_declare(labels):
    with pytest.raises(InputError) as info:
        read_mask(labels.astype(np.uint8) * 85)  # 0/85/170/255: neither indexed nor EndoVis
    msg = str(info.value)
    assert "85" in msg and "170" in msg and "--mask-encoding" in msg and "--palette" in msg


def test_mixed_indexed_and_endovis_values_are_refused(labels):
    bad = labels.copy()
    bad[0, 0] = 20
    with pytest.raises(InputError, match="20 x1"):
        read_mask(bad)


def test_declared_encoding_is_checked(labels):
    with pytest.raises(InputError, match="unexpected values"):
        read_mask(labels * 10, encoding="indexed")


def test_jpeg_colour_mask_snaps_and_reports(tmp_path, labels, caplog):
    big = np.kron(labels, np.ones((4, 4), np.uint8))  # JPEG blocks need some room
    path = tmp_path / "m.jpg"
    write_mask(path, big, "colour")
    raw = np.array(Image.open(path))
    assert len(np.unique(raw.reshape(-1, 3), axis=0)) > 4  # JPEG really blended the colours
    result = read_mask_detailed(path)
    assert result.snapped_pixels > 0
    # Away from part edges every pixel comes back exactly; on the edges at most a thin band may flip.
    wrong = result.labels != big
    assert wrong.mean() < 0.02
    with caplog.at_level(logging.WARNING, logger="tooltipnet.io.masks"):
        read_mask(path)
    assert "snapped" in caplog.text and str(result.snapped_pixels) in caplog.text


def test_colour_png_with_blended_pixels_is_refused_without_tolerance(labels):
    rgb = encode_mask(labels, "colour")
    rgb[10, 20] = (200, 30, 10)
    with pytest.raises(InputError, match=r"\(200, 30, 10\) x1"):
        read_mask(rgb)
    assert read_mask_detailed(rgb, tolerance=80).snapped_pixels == 1
    white = rgb.copy()
    white[0, 0] = (255, 255, 255)
    with pytest.raises(InputError, match="none within"):
        read_mask(white, tolerance=190)


def test_unreadable_files_give_one_clear_error(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="broken.png: not a readable image"):
        read_mask(tmp_path / "broken.png")
    with pytest.raises(InputError, match="missing.png: no such file"):
        read_mask(tmp_path / "missing.png")
    with pytest.raises(InputError, match="unknown part"):
        parse_palette("tail=1;shaft=2;wrist=3;gripper=4")
    with pytest.raises(InputError, match="no value for gripper"):
        parse_palette({"shaft": 1, "wrist": 2})
    with pytest.raises(InputError, match="both"):
        parse_palette({"shaft": 1, "wrist": 1, "gripper": 2})
    with pytest.raises(InputError, match="boolean"):
        read_mask(np.zeros((3, 3), bool))


def test_instance_maps_read_as_ids_from_grey_16_bit_rgb_and_npy(tmp_path):
    ids = np.zeros((24, 32), np.uint16)
    ids[2:10, 3:12], ids[12:20, 5:30], ids[0, 31] = 3, 1000, 7
    Image.fromarray(ids).save(tmp_path / "ids16.png")
    assert np.array_equal(read_instance_map(tmp_path / "ids16.png"), ids)
    Image.fromarray(np.minimum(ids, 255).astype(np.uint8)).save(tmp_path / "ids8.png")
    assert np.array_equal(read_instance_map(tmp_path / "ids8.png"), np.minimum(ids, 255))
    np.save(tmp_path / "ids.npy", ids.astype(np.int64))
    assert np.array_equal(read_instance_map(tmp_path / "ids.npy"), ids)
    # Colours are numbered by their packed value, black is none; a grey image saved as RGB keeps its ids.
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[ids == 3], rgb[ids == 1000], rgb[ids == 7] = (0, 0, 200), (255, 0, 0), (0, 128, 0)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    expected = np.select([ids == 3, ids == 7, ids == 1000], [1, 2, 3], 0)
    assert np.array_equal(read_instance_map(tmp_path / "rgb.png"), expected)
    grey = np.repeat(np.minimum(ids, 255).astype(np.uint8)[..., None], 3, axis=2)
    Image.fromarray(grey).save(tmp_path / "grey_rgb.png")
    assert np.array_equal(read_instance_map(tmp_path / "grey_rgb.png"), np.minimum(ids, 255))


def test_written_instance_maps_read_back_exactly_in_8_and_16_bits(tmp_path):
    from tooltipnet.io.masks import write_instance_map

    ids = np.zeros((24, 32), np.int64)
    ids[2:10, 3:12], ids[12:20, 5:30] = 2, 1
    write_instance_map(tmp_path / "ids8.png", ids)
    assert Image.open(tmp_path / "ids8.png").mode == "L"
    assert np.array_equal(read_instance_map(tmp_path / "ids8.png"), ids)
    ids[0, 31] = 1000
    write_instance_map(tmp_path / "ids16.png", ids)
    assert np.array_equal(read_instance_map(tmp_path / "ids16.png"), ids)
    with pytest.raises(InputError, match="0..65535"):
        write_instance_map(tmp_path / "big.png", np.full((4, 4), 70000))
    with pytest.raises(InputError, match="integer ids"):
        write_instance_map(tmp_path / "float.png", np.zeros((4, 4)))
    assert not (tmp_path / "big.png").exists() and not (tmp_path / "float.png").exists()


def test_bad_instance_maps_give_one_clear_error(tmp_path):
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "ids.jpg")
    with pytest.raises(InputError, match="ids.jpg: a lossy image blends"):
        read_instance_map(tmp_path / "ids.jpg")
    with pytest.raises(InputError, match="missing.png: no such file"):
        read_instance_map(tmp_path / "missing.png")
    with pytest.raises(InputError, match="whole numbers"):
        read_instance_map(np.full((4, 4), 1.5))
    with pytest.raises(InputError, match="0.."):
        read_instance_map(np.full((4, 4), -1))
    with pytest.raises(InputError, match="shape"):
        read_instance_map(np.zeros((4, 4, 2), np.uint8))


def test_one_binary_mask_per_part_merges_into_the_part_labels_every_command_reads(tmp_path):
    """SAM 2 prompted once per part writes one 0/255 PNG per object and frame; the objects overlap at the part
    borders. merge-parts gives each frame its part labels back: the pixels no two parts claim as they were, those
    two claim to the gripper first; a frame without a shaft file has no shaft; then the labels feed predict."""
    import cv2
    from typer.testing import CliRunner

    from tooltipnet.cli import app
    from tooltipnet.demo import SAMPLES_DIR
    from tooltipnet.io.masks import merge_part_masks

    originals = [read_mask(p) for p in sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:3]]
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    for part in ("shaft", "wrist", "gripper"):
        (tmp_path / part).mkdir()
    for k, lab in enumerate(originals):
        for part in (Part.SHAFT, Part.WRIST, Part.GRIPPER):
            if part == Part.SHAFT and k == 2:
                continue  # no shaft file for this frame
            own = (lab == part).astype(np.uint8)
            if part == Part.WRIST:
                own = cv2.dilate(own, grow)  # the wrist's mask spills 2 px over its neighbours
            Image.fromarray(own * 255).save(tmp_path / part.name.lower() / f"frame_{k:05d}.png")
    r = CliRunner().invoke(app, ["merge-parts", "--shaft", str(tmp_path / "shaft"), "--wrist", str(tmp_path / "wrist"),
                                 "--gripper", str(tmp_path / "gripper"), "--out", str(tmp_path / "merged"),
                                 "--sheet", str(tmp_path / "sheet.png"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "wrote 3 masks" in r.output and "shaft in 1" in r.output
    picture = cv2.imread(str(tmp_path / "sheet.png"))  # the merged masks, to look at
    assert picture is not None and picture.shape[0] > 256 and (picture[..., 2] > 200).any()  # red gripper shows
    for k, lab in enumerate(originals):
        merged = read_mask(tmp_path / "merged" / f"frame_{k:05d}.png")
        spill = cv2.dilate((lab == Part.WRIST).astype(np.uint8), grow).astype(bool) & (lab != Part.WRIST)
        expect = lab.copy()
        if k == 2:
            expect[expect == Part.SHAFT] = Part.BACKGROUND
        expect[spill & (lab != Part.GRIPPER)] = Part.WRIST  # the wrist keeps what it spilled onto shaft/background
        np.testing.assert_array_equal(merged, expect)
        assert (merged[lab == Part.GRIPPER] == Part.GRIPPER).all()  # the gripper lost nothing to the wrist
    # Files named after their part in each folder meet by the number in their names.
    import shutil

    for part in ("wrist", "gripper"):
        (tmp_path / f"{part}_named").mkdir()
        for k in range(3):
            shutil.copy(tmp_path / part / f"frame_{k:05d}.png", tmp_path / f"{part}_named" / f"{k:04d}_{part}.png")
    r = CliRunner().invoke(app, ["merge-parts", "--wrist", str(tmp_path / "wrist_named"), "--gripper",
                                 str(tmp_path / "gripper_named"), "--out", str(tmp_path / "by_number"),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "by_number").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    np.testing.assert_array_equal(read_mask(tmp_path / "by_number" / "000001.png") == Part.GRIPPER,
                                  originals[1] == Part.GRIPPER)
    same = merge_part_masks({"gripper": originals[0] == Part.GRIPPER, "wrist": originals[0] == Part.WRIST})
    assert same.overlap_px == 0 and same.missing == (Part.SHAFT,)
    pred = CliRunner().invoke(app, ["predict", str(tmp_path / "merged"), "--out", str(tmp_path / "pred"),
                                    "--no-progress"])
    assert pred.exit_code == 0 and (tmp_path / "pred" / "predictions.csv").is_file(), pred.output
    # A frame whose part files differ in size stops the run before any mask is written, in one line.
    Image.fromarray(np.zeros((10, 12), np.uint8)).save(tmp_path / "gripper" / "frame_00001.png")
    bad = CliRunner().invoke(app, ["merge-parts", "--wrist", str(tmp_path / "wrist"), "--gripper",
                                   str(tmp_path / "gripper"), "--out", str(tmp_path / "none"), "--no-progress"])
    assert bad.exit_code == 2 and "frame frame_00001: the part masks differ in size" in bad.output
    assert len(bad.output.strip().splitlines()) == 1 and not (tmp_path / "none").exists()
    onto = CliRunner().invoke(app, ["merge-parts", "--wrist", str(tmp_path / "wrist"), "--gripper",
                                    str(tmp_path / "gripper_named"), "--out", str(tmp_path / "wrist")])
    assert onto.exit_code == 2 and "holds part masks" in onto.output  # never over the user's part masks
    no_gripper = CliRunner().invoke(app, ["merge-parts", "--wrist", str(tmp_path / "wrist"), "--out",
                                          str(tmp_path / "none")])
    assert no_gripper.exit_code == 2 and "give --gripper" in no_gripper.output
    with pytest.raises(InputError, match="unknown part 'jaw'"):
        merge_part_masks({"jaw": originals[0] > 0})
    # A JPEG of a 0/255 mask rings round its edges: read at half range, not as "any non-zero pixel".
    from tooltipnet.io.masks import read_binary_mask

    gripper = originals[0] == Part.GRIPPER
    Image.fromarray(gripper.astype(np.uint8) * 255).save(tmp_path / "g.jpg", quality=75)
    ringing = np.asarray(Image.open(tmp_path / "g.jpg")) != 0
    assert (ringing != gripper).sum() > 10 * (read_binary_mask(tmp_path / "g.jpg") != gripper).sum()


def test_sam2_object_ids_read_through_a_palette_by_every_command_and_converted_once(tmp_path):
    """SAM 2's video demo saves one palette-mode PNG per frame whose indices are the object ids, in the order the
    objects were prompted. Prompted gripper first, those ids read as indexed labels would swap gripper and
    shaft, so every command that reads masks takes --palette, and convert-masks rewrites them as indexed labels."""
    import csv

    from typer.testing import CliRunner

    from tooltipnet.cli import app
    from tooltipnet.demo import SAMPLES_DIR

    sources = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:2]
    originals = [read_mask(p) for p in sources]
    ids = {Part.GRIPPER: 1, Part.WRIST: 2, Part.SHAFT: 3}
    (tmp_path / "sam2").mkdir()
    davis = [0, 0, 0, 128, 0, 0, 0, 128, 0, 128, 128, 0] + [0] * (768 - 12)  # DAVIS colours of ids 0-3
    for src, lab in zip(sources, originals):
        obj = np.zeros_like(lab)
        for part, i in ids.items():
            obj[lab == part] = i
        img = Image.fromarray(obj, mode="P")
        img.putpalette(davis)
        img.save(tmp_path / "sam2" / src.name)
    palette = "gripper=1;wrist=2;shaft=3"
    runner = CliRunner()

    said = {}

    def tips(folder, *extra):
        out = tmp_path / f"pred_{folder.name}_{len(extra)}"
        r = runner.invoke(app, ["predict", str(folder), "--out", str(out), "--no-progress", *extra])
        assert r.exit_code == 0, r.output
        said[(folder.name, extra)] = r.output
        return [(row["frame"], row["tip"], row["x"], row["y"]) for row in csv.DictReader((out / "predictions.csv")
                                                                                            .open())]

    reference = tips(sources[0].parent)[:4]  # the two masks as the project writes them
    assert [t[2:] for t in tips(tmp_path / "sam2", "--palette", palette)] == [t[2:] for t in reference]
    assert [t[2:] for t in tips(tmp_path / "sam2")] != [t[2:] for t in reference]  # read as indexed: swapped
    # ... which predict notices: the "gripper" reaches the border and the "shaft" does not.
    # (the second mask shows no shaft, so it cannot tell)
    assert "1 of 1 masks look as if their shaft and gripper labels were swapped" in said[("sam2", ())]
    assert "swapped" not in said[("sam2", ("--palette", palette))]
    r = runner.invoke(app, ["convert-masks", str(tmp_path / "sam2"), "--out", str(tmp_path / "indexed"),
                            "--palette", palette, "--no-progress"])
    assert r.exit_code == 0 and "wrote 2 indexed masks" in r.output, r.output
    for src, lab in zip(sources, originals):
        np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "indexed" / src.name)), lab)
    for args in (["instruments", str(tmp_path / "sam2"), "--method", "svd", "--palette", palette],
                 ["track", str(tmp_path / "sam2"), "--method", "svd", "--out-dir", str(tmp_path / "track"),
                  "--overlay", "none", "--palette", palette]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, (args[0], r.output)
        assert "look as if their shaft" not in r.output
    for args in (["track", str(tmp_path / "sam2"), "--method", "svd", "--out-dir", str(tmp_path / "t2"),
                  "--overlay", "none"], ["instruments", str(tmp_path / "sam2"), "--method", "svd"]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0 and "warning: 1 of 1 masks look as if their shaft and gripper" in r.output, r.output
    bad = runner.invoke(app, ["predict", str(tmp_path / "sam2"), "--out", str(tmp_path / "bad"), "--palette",
                              "gripper=1;wrist=1;shaft=3"])
    assert bad.exit_code == 2 and "value 1 is given for both gripper and wrist" in bad.output
    assert not (tmp_path / "bad").exists()
    same = runner.invoke(app, ["convert-masks", str(tmp_path / "sam2"), "--out", str(tmp_path / "sam2")])
    assert same.exit_code == 2 and "is where the masks are" in same.output


def test_the_swapped_parts_rule_fires_on_swapped_masks_and_not_on_masks_as_they_are(tmp_path, caplog):
    from tooltipnet.demo import SAMPLES_DIR
    from tooltipnet.io.keypoints import keypoints_from_mapping, write_keypoints
    from tooltipnet.io.masks import SwappedPartsCheck, looks_like_swapped_parts
    from tooltipnet.training.data import load_samples

    masks = [read_mask(p) for p in sorted(SAMPLES_DIR.glob("*/masks/*.png"))]
    swapped = []
    for lab in masks:
        other = lab.copy()
        other[lab == Part.GRIPPER], other[lab == Part.SHAFT] = Part.SHAFT, Part.GRIPPER
        swapped.append(other)
    as_is = [looks_like_swapped_parts(m) for m in masks]
    turned = [looks_like_swapped_parts(m) for m in swapped]
    checked = sum(v is not None for v in as_is)
    assert checked >= 30 and not any(as_is)
    assert sum(bool(v) for v in turned) >= 0.5 * checked
    check = SwappedPartsCheck()
    for k, m in enumerate(masks):
        check.add(str(k), m)
    assert check.checked == checked and check.warning() is None
    for k, m in enumerate(swapped[:10]):  # a few swapped masks among many that are not: no warning yet
        check.add(f"s{k}", m)
    assert check.warning() is None
    for k, m in enumerate(swapped):
        check.add(f"t{k}", m)
    assert "look as if their shaft and gripper labels were swapped" in check.warning()
    # A training folder of swapped masks says so in the training log.
    (tmp_path / "real" / "masks").mkdir(parents=True)
    for k, lab in enumerate(swapped):
        write_mask(tmp_path / "real" / "masks" / f"{k:04d}.png", lab)
    write_keypoints(tmp_path / "real" / "keypoints.csv",
                    keypoints_from_mapping({f"{k:04d}": np.array([[10.0, 10.0], [12.0, 12.0]])
                                            for k in range(len(swapped))}))
    with caplog.at_level("WARNING", logger="tooltipnet.train"):
        load_samples(tmp_path / "real")
    assert "look as if their shaft and gripper labels were swapped" in caplog.text


def test_a_palette_that_names_instruments_reads_parts_and_whose_they_are(tmp_path, labels):
    """SAM 2 prompted once per part of each instrument gives six object ids for two instruments: the palette names
    each instrument's parts, and the mask reads into part labels and an instance map in one pass."""
    from tooltipnet.io.masks import read_mask_instances

    other = np.fliplr(labels)
    ids = np.zeros((24, 64), np.uint8)
    for offset, lab, cols in ((0, labels, slice(0, 32)), (3, other, slice(32, 64))):
        for part, i in ((Part.GRIPPER, 1), (Part.WRIST, 2), (Part.SHAFT, 3)):
            ids[:, cols][lab == part] = i + offset
    Image.fromarray(ids).save(tmp_path / "sam2.png")
    text = "psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=4;psm3.wrist=5;psm3.shaft=6"
    (tmp_path / "palette.yaml").write_text("psm1: {gripper: 1, wrist: 2, shaft: 3}\n"
                                           "psm3: {gripper: 4, wrist: 5, shaft: 6}\nbackground: 0\n")
    for spec in (text, tmp_path / "palette.yaml"):
        palette = parse_palette(spec)
        assert palette.instruments == ("psm1", "psm3")
        parts, instances = read_mask_instances(tmp_path / "sam2.png", palette=palette)
        np.testing.assert_array_equal(parts, np.hstack([labels, other]))
        expected = np.hstack([np.where(labels > 0, 1, 0), np.where(other > 0, 2, 0)])
        np.testing.assert_array_equal(instances, expected)
        np.testing.assert_array_equal(read_mask(tmp_path / "sam2.png", palette=palette), parts)
    # A palette of parts alone gives no instance map.
    assert read_mask_instances(tmp_path / "sam2.png", palette="gripper=1|4;wrist=2|5;shaft=3|6")[1] is None
    for bad, message in (
            ("psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;gripper=4", "'gripper' must belong to an instrument"),
            ("psm1.gripper=1;psm1.wrist=2", "psm1: no value for shaft"),
            ("psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=3;psm3.wrist=5;psm3.shaft=6",
             "value 3 is given for both psm1 and psm3"),
            (".gripper=1", "name the instrument before the dot"),
            ("gripper.shaft=1", "'gripper' is a part, not an instrument"),
            ("psm1.background=0;psm1.gripper=1;psm1.wrist=2;psm1.shaft=3", "background belongs to no instrument")):
        with pytest.raises(InputError, match=message):
            parse_palette(bad)
    from tooltipnet.io.masks import optional_palette

    with pytest.raises(InputError, match="names 2 instruments .psm1, psm3.; predict answers for one instrument"):
        optional_palette(text, "predict")
    assert optional_palette("one.gripper=1;one.wrist=2;one.shaft=3", "predict").instruments == ("one",)


def test_counting_the_values_of_a_mask_agrees_with_sorting_them():
    """The counted path of the mask reader (OpenCV histogram and LUT for 8 bits, bincount for 16, a search among
    the distinct colours) gives what np.unique's sort gives, for every dtype it takes."""
    from tooltipnet.io.masks import _unique

    rng = np.random.default_rng(3)
    grey = rng.choice([0, 3, 7, 200, 255], size=(97 * 13, 1))  # sizes off the 1024-pixel rows, and on them
    cases = [grey.astype(np.uint8), rng.integers(0, 4, (2048, 1)).astype(np.uint8), grey.astype(np.uint16) * 250,
             grey.astype(np.int64) - 1, rng.integers(0, 3, (1000, 3)).astype(np.uint8) * 120]
    for pixels in cases:
        values, counts, per_pixel = _unique(pixels)
        expected, inverse, expected_counts = np.unique(pixels, axis=0, return_inverse=True, return_counts=True)
        np.testing.assert_array_equal(values, expected)
        np.testing.assert_array_equal(counts, expected_counts)
        table = np.arange(len(values), dtype=np.uint8) * 3 + 1
        np.testing.assert_array_equal(per_pixel(table), table[inverse.ravel()])
