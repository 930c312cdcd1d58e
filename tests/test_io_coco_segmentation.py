"""COCO segmentations (RLE, polygons, results lists) -> part-label masks: coco-masks and its Python API."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pycocotools import mask as coco_mask
from typer.testing import CliRunner

from tooltipnet.cli import app
from tooltipnet.demo import SAMPLES_DIR
from tooltipnet.errors import InputError
from tooltipnet.io.coco_segmentation import CocoPartMasks, part_of_category_name
from tooltipnet.io.masks import read_instance_map, read_mask
from tooltipnet.labels import Part

runner = CliRunner()
ENDOVIS_CATEGORIES = [{"id": 1, "name": "Shaft"}, {"id": 2, "name": "Wrist"}, {"id": 3, "name": "Claspers"},
                      {"id": 7, "name": "Needle"}]


def _compressed_rle(mask: np.ndarray) -> dict:
    rle = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": rle["size"], "counts": rle["counts"].decode()}


def _uncompressed_rle(mask: np.ndarray) -> dict:
    """COCO's plain RLE, as CVAT writes it: run lengths down the columns, starting with background."""
    flat = mask.astype(np.uint8).ravel(order="F")
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    if flat[0]:
        runs = [0] + runs
    return {"size": list(mask.shape), "counts": runs}


def _sample_labels(n: int) -> list[tuple[str, np.ndarray]]:
    files = sorted((SAMPLES_DIR / "clean" / "masks").glob("*.png"))[:n]
    return [(f.stem, read_mask(f)) for f in files]


def _dataset(samples, tmp_path, name="annotations.json"):
    """A COCO dataset of the samples, each part in another encoding, plus an empty image and a needle."""
    images, annotations = [], []
    for k, (stem, labels) in enumerate(samples):
        h, w = labels.shape
        images.append({"id": 100 + k, "file_name": f"frames/{stem}.jpg", "width": w, "height": h})
        for part, encode in ((Part.SHAFT, _compressed_rle), (Part.WRIST, _uncompressed_rle),
                             (Part.GRIPPER, _compressed_rle)):
            if (labels == part).any():
                annotations.append({"id": len(annotations) + 1, "image_id": 100 + k, "category_id": int(part),
                                    "segmentation": encode(labels == part), "iscrowd": 0})
    annotations.append({"id": len(annotations) + 1, "image_id": 100, "category_id": 7, "iscrowd": 0,
                        "segmentation": [[1, 1, 5, 1, 5, 5]]})
    images.append({"id": 900, "file_name": "frames/empty.jpg", "width": 40, "height": 30})
    path = tmp_path / name
    path.write_text(json.dumps({"images": images, "categories": ENDOVIS_CATEGORIES, "annotations": annotations}))
    return path, images, annotations


def test_rle_polygons_and_results_lists_give_back_the_part_labels_every_command_reads(tmp_path):
    samples = _sample_labels(3)
    path, images, annotations = _dataset(samples, tmp_path)
    r = runner.invoke(app, ["coco-masks", str(path), "--out", str(tmp_path / "out"), "--sheet",
                            str(tmp_path / "sheet.png"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "wrote 4 masks" in r.output and "'Claspers' -> gripper" in r.output
    assert "left out 1 annotations of other categories: 'Needle'" in r.output
    assert "1 images without a gripper" in r.output  # the empty one
    for stem, labels in samples:
        np.testing.assert_array_equal(read_mask(tmp_path / "out" / "frames" / f"{stem}.png"), labels)
    empty = read_mask(tmp_path / "out" / "frames" / "empty.png")
    assert empty.shape == (30, 40) and not empty.any()
    assert (tmp_path / "sheet.png").stat().st_size > 1000
    pred = runner.invoke(app, ["predict", str(tmp_path / "out" / "frames"), "--out", str(tmp_path / "pred"),
                               "--no-progress"])
    assert pred.exit_code == 0 and (tmp_path / "pred" / "predictions.csv").is_file(), pred.output

    # A network's results list: detections with scores, images and categories from the dataset. One gripper
    # detection below the score bar would paint a square; it is left out.
    results = [{"image_id": a["image_id"], "category_id": a["category_id"], "segmentation": a["segmentation"],
                "score": 0.9} for a in annotations if a["category_id"] != 7]
    square = np.zeros_like(samples[0][1], bool)
    square[:8, :8] = True
    results.append({"image_id": 100, "category_id": 3, "segmentation": _compressed_rle(square), "score": 0.2})
    (tmp_path / "results.json").write_text(json.dumps(results))
    r = runner.invoke(app, ["coco-masks", str(tmp_path / "results.json"), "--images", str(path), "--out",
                            str(tmp_path / "det"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "left out 1 detections scored below 0.5" in r.output
    for stem, labels in samples:
        np.testing.assert_array_equal(read_mask(tmp_path / "det" / "frames" / f"{stem}.png"), labels)
    lower = CocoPartMasks(tmp_path / "results.json", images_from=path, min_score=0.1)
    assert next(iter(lower)).labels[:8, :8].min() == Part.GRIPPER  # the square is in when the bar is lower

    # Polygons in COCO's corner convention fill exactly the pixels they enclose; two parts that overlap leave
    # the pixels they share to the gripper.
    polygons = {"images": [{"id": 1, "file_name": "p.png", "width": 20, "height": 10}],
                "categories": [{"id": 1, "name": "instrument-shaft"}, {"id": 2, "name": "left jaw"}],
                "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": [[0, 2, 12, 2, 12, 7, 0, 7]]},
                                {"id": 2, "image_id": 1, "category_id": 2, "segmentation": [[10, 3, 16, 3, 16, 6, 10, 6]]}]}
    (tmp_path / "poly.json").write_text(json.dumps(polygons))
    (only,) = list(CocoPartMasks(tmp_path / "poly.json"))
    expect = np.zeros((10, 20), np.uint8)
    expect[2:7, 0:12] = Part.SHAFT
    expect[3:6, 10:16] = Part.GRIPPER
    np.testing.assert_array_equal(only.labels, expect)
    assert only.overlap_px == 6 and only.missing == (Part.WRIST,)


def test_category_names_of_other_datasets_name_their_parts():
    assert part_of_category_name("Claspers") == Part.GRIPPER
    assert part_of_category_name("right_jaw") == Part.GRIPPER
    assert part_of_category_name("Instrument Shaft") == Part.SHAFT
    assert part_of_category_name("wrists") == Part.WRIST
    assert part_of_category_name("Large Needle Driver") is None
    assert part_of_category_name("shaft_and_wrist") is None  # names two parts: not guessed


def test_an_instance_key_draws_the_instance_maps_that_separate_what_the_splitter_cannot(tmp_path):
    """Two instruments, one lying across the other, as a labelling tool exports them: one annotation per part and
    instrument, with CVAT's track_id. The splitter sees one blob; the instance maps drawn from the track ids
    give instruments its two."""
    from tooltipnet.sim.multi import compose_instruments, drawn_instrument

    size = (320, 256)
    under = drawn_instrument(size, pivot=(150, 128), shaft_angle=0.0, shaft_width=30, opening=0.5)
    over = drawn_instrument(size, pivot=(185, 120), shaft_angle=-2.2, shaft_width=30, opening=0.6)
    labels = compose_instruments([under.labels, over.labels])
    owner = np.where(over.labels > 0, 31, np.where(under.labels > 0, 12, 0))
    annotations = []
    for track in (12, 31):
        for part in (Part.SHAFT, Part.WRIST, Part.GRIPPER):
            seen = (labels == part) & (owner == track)
            if seen.any():
                annotations.append({"id": len(annotations) + 1, "image_id": 1, "category_id": int(part),
                                    "segmentation": _compressed_rle(seen), "attributes": {"track_id": track}})
    doc = {"images": [{"id": 1, "file_name": "000001.png", "width": size[0], "height": size[1]}],
           "categories": [{"id": 1, "name": "shaft"}, {"id": 2, "name": "wrist"}, {"id": 3, "name": "gripper"}],
           "annotations": annotations}
    (tmp_path / "tracks.json").write_text(json.dumps(doc))
    r = runner.invoke(app, ["coco-masks", str(tmp_path / "tracks.json"), "--out", str(tmp_path / "out"),
                            "--instance-key", "track_id", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "wrote 1 instance maps" in r.output and "2 instruments by track_id" in r.output
    np.testing.assert_array_equal(read_mask(tmp_path / "out" / "000001.png"), labels)
    ids = read_instance_map(tmp_path / "out" / "instances" / "000001.png")
    np.testing.assert_array_equal(ids, np.where(owner == 12, 1, np.where(owner == 31, 2, 0)))
    mask = str(tmp_path / "out" / "000001.png")
    alone = runner.invoke(app, ["instruments", "--method", "svd", mask])
    assert alone.exit_code == 0 and alone.output.count(": instrument ") == 1, alone.output
    both = runner.invoke(app, ["instruments", "--method", "svd", mask, "--instances", str(tmp_path / "out" / "instances"),
                               "--json", str(tmp_path / "answers.json")])
    assert both.exit_code == 0, both.output
    answers = json.loads((tmp_path / "answers.json").read_text())["instruments"]
    assert [(a["instance_id"], a["status"]) for a in answers] == [(1, "ok"), (2, "ok")]
    for answer, truth in zip(answers, (under, over)):
        tips = np.array(answer["tips"])
        assert min(np.linalg.norm(t - truth.tips, axis=1).max() for t in (tips, tips[::-1])) < 10.0
    untracked = [{k: v for k, v in a.items() if k != "attributes"} for a in annotations]
    (tmp_path / "untracked.json").write_text(json.dumps({**doc, "annotations": untracked}))
    with pytest.raises(InputError, match="annotation 1 has no 'track_id'"):
        CocoPartMasks(tmp_path / "untracked.json", instance_key="track_id")


def test_bad_coco_files_give_one_line_and_write_nothing(tmp_path):
    samples = _sample_labels(1)
    path, images, annotations = _dataset(samples, tmp_path)

    def run(*args):
        result = runner.invoke(app, ["coco-masks", *map(str, args), "--no-progress"])
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
        assert "Traceback" not in result.output
        return result.output

    def doc_with(**changes):
        doc = json.loads(path.read_text())
        doc.update(changes)
        bad = tmp_path / f"bad{len(list(tmp_path.glob('bad*.json')))}.json"
        bad.write_text(json.dumps(doc))
        return bad

    out = tmp_path / "out"
    no_gripper = doc_with(categories=[{"id": 1, "name": "Shaft"}, {"id": 3, "name": "tool"}])
    assert "no category names the gripper" in run(no_gripper, "--out", out) and "'tool'" in run(no_gripper, "--out", out)
    shrunk = [dict(a, segmentation=_compressed_rle(np.zeros((5, 5), bool))) if a["id"] == 1 else a for a in annotations]
    assert "its RLE is 5x5 px, but image frames/" in run(doc_with(annotations=shrunk), "--out", out)
    results = tmp_path / "results.json"
    results.write_text(json.dumps([{"image_id": 100, "category_id": 3, "segmentation": annotations[0]["segmentation"],
                                    "score": 0.9}]))
    assert "a results list names no images; give the dataset" in run(results, "--out", out)
    assert "no category named 'Jaws'" in run(path, "--out", out, "--category", "gripper=Jaws")
    assert "write PART=NAME" in run(path, "--out", out, "--category", "Claspers")
    assert "the parts are shaft, wrist and gripper" in run(path, "--out", out, "--category", "tip=Claspers")
    escaping = doc_with(images=[dict(images[0], file_name="../../elsewhere.png")] + images[1:])
    assert "would be written outside --out" in run(escaping, "--out", out)
    unknown_image = doc_with(annotations=annotations + [dict(annotations[0], id=99, image_id=5)])
    assert "annotation 99 refers to image 5" in run(unknown_image, "--out", out)
    (tmp_path / "broken.json").write_text("{\"images\": [")
    assert "not a readable JSON file" in run(tmp_path / "broken.json", "--out", out)
    assert "no such file" in run(tmp_path / "absent.json", "--out", out)
    assert not out.exists()  # none of the above wrote a thing
    # Masks already in --out are not replaced unless asked.
    first = runner.invoke(app, ["coco-masks", str(path), "--out", str(out), "--no-progress"])
    assert first.exit_code == 0, first.output
    assert "is already there (2 of the files to write are); give --overwrite" in run(path, "--out", out)
    again = runner.invoke(app, ["coco-masks", str(path), "--out", str(out), "--overwrite", "--no-progress"])
    assert again.exit_code == 0, again.output
