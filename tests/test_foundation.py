"""The shared contracts: pixel convention, metrics, COCO round trip, atomic writes, CLI errors."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tooltipnet.coords import distance_to_zero, flip_points_horizontal, inside_image, resize_points
from tooltipnet.eval.metrics import frame_rmse, pck, summarize
from tooltipnet.io.atomic import atomic_path
from tooltipnet.io.coco import AnnotatedImage, TipInstance, read_coco, write_coco
from tooltipnet.errors import InputError


def test_resize_maps_pixel_edges_and_centres():
    # The left edge of the image (-0.5) and the right edge (W - 0.5) must map onto the new edges.
    pts = np.array([[-0.5, -0.5], [639.5, 511.5], [0.0, 0.0]])
    out = resize_points(pts, (640, 512), (160, 128))
    np.testing.assert_allclose(out[0], [-0.5, -0.5])
    np.testing.assert_allclose(out[1], [159.5, 127.5])
    # The centre of the first 4x4 block of source pixels is source (1.5, 1.5) -> destination pixel 0.
    np.testing.assert_allclose(resize_points([[1.5, 1.5]], (640, 512), (160, 128)), [[0.0, 0.0]])
    back = resize_points(out, (160, 128), (640, 512))
    np.testing.assert_allclose(back, pts, atol=1e-12)


def test_flip_matches_array_flip():
    img = np.zeros((4, 7))
    img[1, 2] = 1
    flipped = img[:, ::-1]
    (y, x), = np.argwhere(flipped == 1)
    np.testing.assert_allclose(flip_points_horizontal([[2.0, 1.0]], 7), [[x, y]])


def test_inside_image_counts_edges():
    assert inside_image(np.array([[-0.5, 0], [9.5, 4.5], [9.51, 0]]), (10, 5)).tolist() == [True, True, False]


def test_distance_to_zero_is_exact_and_the_same_on_every_call():
    """Against SciPy's exact transform in float64, to the float32 rounding of the root of a whole number; and
    byte for byte the same from copies of the mask at other places in memory."""
    from scipy import ndimage

    rng = np.random.default_rng(5)
    for _ in range(4):
        mask = ndimage.binary_opening(rng.random((97, 131)) < 0.8, iterations=2)
        exact = ndimage.distance_transform_edt(mask).astype(np.float32)
        ours = distance_to_zero(mask)
        assert ours.dtype == np.float32 and np.array_equal(ours, exact)
        shifted = [distance_to_zero(np.ascontiguousarray(np.pad(mask, ((0, 0), (k, 0)))[:, k:])) for k in range(1, 9)]
        assert all(np.array_equal(ours, other) for other in shifted)


def test_rmse_best_pairing_and_identity():
    true = np.array([[[0.0, 0.0], [10.0, 0.0]]])
    swapped = true[:, ::-1]
    assert frame_rmse(swapped, true)[0] == 0.0
    assert frame_rmse(swapped, true, pairing="identity")[0] == pytest.approx(10.0)
    # d1 = 3, d2 = 4 -> sqrt((9 + 16) / 2)
    pred = np.array([[[3.0, 0.0], [10.0, 4.0]]])
    assert frame_rmse(pred, true)[0] == pytest.approx(np.sqrt(12.5))


def test_no_answer_counts_as_miss():
    true = np.zeros((4, 2, 2))
    pred = np.zeros((4, 2, 2))
    pred[1] += 20.0  # a miss
    pred[2] = np.nan  # no answer
    pred[3] += 3.0
    rmse = frame_rmse(pred, true)
    assert np.isnan(rmse[2])
    s = summarize(rmse)
    assert s.n_no_answer == 1 and s.n_answered == 3
    assert s.accuracy == pytest.approx(0.5)  # frames 0 and 3 of 4
    assert s.coverage == pytest.approx(0.75)
    assert s.rmse_mean == pytest.approx((0 + np.sqrt(800) + np.sqrt(18)) / 3)
    curve = pck(rmse, np.array([0.0, 5.0, 30.0]))  # 28.3 px is under 30
    np.testing.assert_allclose(curve, [0.0, 0.5, 0.75])


def test_coco_round_trip(tmp_path):
    images = [
        AnnotatedImage("masks/000000.png", 640, 512, [TipInstance([[1.25, 2.5], [700.0, -3.0]], [2, 1],
                                                                   bbox=[0, 0, 10, 10], area=50)],
                       image_id=0, meta={"joints": [0.1, 0.2, 0.3, 0.0]}),
        AnnotatedImage("masks/000001.png", 640, 512, [], image_id=1),
    ]
    path = tmp_path / "ann.json"
    write_coco(path, images)
    doc = json.loads(path.read_text())
    assert doc["categories"][0]["keypoints"] == ["jaw1_tip", "jaw2_tip"]
    back = read_coco(path)
    np.testing.assert_allclose(back[0].tips, images[0].tips)
    assert back[0].instances[0].visibility.tolist() == [2, 1]
    assert back[0].meta == {"joints": [0.1, 0.2, 0.3, 0.0]}
    assert back[1].instances == [] and np.isnan(back[1].tips).all()


def test_coco_bad_keypoints_name_the_image(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"images": [{"id": 3, "file_name": "a.png", "width": 4, "height": 4}],
                                "annotations": [{"id": 1, "image_id": 3, "keypoints": ["a", 1, 2, 3, 4, 5]}]}))
    with pytest.raises(InputError, match="image 3"):
        read_coco(path)


def test_atomic_path_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "x.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []


def test_cli_version():
    from tooltipnet.cli import app

    result = CliRunner().invoke(app, ["version"])
    assert result.exit_code == 0 and result.stdout.strip()


def test_cli_turns_library_errors_into_one_line():
    import typer

    from tooltipnet.cli import _Group

    local = typer.Typer(cls=_Group)

    @local.command()
    def boom() -> None:
        raise InputError("masks/000001.png: no gripper\nsecond line")

    @local.command()
    def missing() -> None:
        open("/nonexistent/file.png")

    runner = CliRunner()
    r = runner.invoke(local, ["boom"])
    assert r.exit_code == 2 and r.output == "error: masks/000001.png: no gripper\n"
    r = runner.invoke(local, ["missing"])
    assert r.exit_code == 2 and "No such file or directory: /nonexistent/file.png" in r.output


def test_atomic_write_has_ordinary_permissions(tmp_path):
    import os

    from tooltipnet.io.atomic import atomic_path, write_text_atomic

    umask = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        with atomic_path(tmp_path / "b.bin") as tmp:  # a writer that replaces the file, as safetensors does
            tmp.unlink()
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600)
            os.close(fd)
    finally:
        os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "b.bin").stat().st_mode & 0o777 == 0o644


def test_ray_exit_distance_reaches_the_pixel_edges():
    from tooltipnet.coords import ray_exit_distance

    assert ray_exit_distance(np.array([5.0, 2.0]), np.array([1.0, 0.0]), (10, 5)) == pytest.approx(4.5)
    assert ray_exit_distance(np.array([5.0, 2.0]), np.array([0.0, -1.0]), (10, 5)) == pytest.approx(2.5)
    assert ray_exit_distance(np.array([5.0, 2.0]), np.array([0.0, 0.0]), (10, 5)) == np.inf
