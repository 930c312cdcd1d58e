"""The simulated dataset on disk (layout in ``docs/architecture.md``): writing it, resuming it, looking at it.

Sample ``i`` draws from ``numpy.random.default_rng([seed, i])`` (and its flaws, with ``--realistic``, from
``[seed, i, 1]``), so the bytes do not depend on how many processes share the work or in which order they finish.
Each sample is written as its two PNGs and then a small record ``records/000123.json``, all atomically; a sample
with a record is complete and a rerun skips it. ``annotations.json`` and ``split.json`` are assembled from the
records at the end, so their presence means the run finished.

With ``instruments=2`` every frame holds two instruments (:func:`tooltipnet.sim.multi.clear_pair_frames`: poses
that keep 2 mm apart, each showing its gripper and both tips when alone), ``instances/000123.png`` is their instance
map (ids 1 and 2, carried onto the flawed outline with ``--realistic``) and each image has one COCO annotation per
instrument, ``track_id`` its id. Such frames are for ``tooltipnet instruments --truth``; training leaves them out.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.io.atomic import write_bytes_atomic, write_text_atomic
from tooltipnet.io.masks import encode_png
from tooltipnet.labels import Part
from tooltipnet.sim.scene import SceneConfig

GENERATOR = "tooltipnet.sim/1"
#: The paper's split: 8,092 training and 1,823 test masks out of 9,915.
PAPER_TRAIN, PAPER_TOTAL = 8092, 9915
#: Entries this module owns inside a dataset folder (the only ones ``--overwrite`` removes).
OWNED_ENTRIES = ("dataset.json", "annotations.json", "split.json", "masks", "jaws", "records", "instances")
#: How many instruments a simulated frame may hold.
INSTRUMENT_COUNTS = (1, 2)


@dataclass(frozen=True)
class DatasetSpec:
    """Everything that decides the dataset's bytes (the number of processes does not)."""

    num: int
    seed: int = 0
    realistic: bool = False
    instrument: str | None = None  # YAML path of a URDF instrument; None = the built-in LND
    config: SceneConfig = field(default_factory=SceneConfig)
    instruments: int = 1  # per frame (INSTRUMENT_COUNTS)

    def __post_init__(self) -> None:
        if isinstance(self.num, bool) or not isinstance(self.num, (int, np.integer)) or self.num < 1:
            raise InputError(f"--num must be a positive whole number, got {self.num}")
        if self.seed < 0:
            raise InputError(f"--seed must be >= 0, got {self.seed}")
        if self.instruments not in INSTRUMENT_COUNTS:
            raise InputError(f"--instruments must be one of {', '.join(map(str, INSTRUMENT_COUNTS))}, "
                             f"got {self.instruments}")

    def identity(self, instrument_fingerprint: str) -> dict:
        """What ``dataset.json`` records, as JSON reads it back (tuples become lists)."""
        identity = {
            "generator": GENERATOR,
            "num": int(self.num),
            "seed": int(self.seed),
            "realistic": bool(self.realistic),
            "instrument": self.instrument or "builtin:lnd",
            "instrument_fingerprint": instrument_fingerprint,
            "scene_config": self.config.to_dict(),
        }
        if self.instruments != 1:  # one-instrument datasets written before the option keep their identity
            identity["instruments"] = int(self.instruments)
        return json.loads(json.dumps(identity))

    @property
    def folders(self) -> tuple[str, ...]:
        return ("masks", "jaws", "records") + (("instances",) if self.instruments > 1 else ())


def split_sizes(num: int) -> tuple[int, int]:
    """(train, test) counts: the paper's 8,092 / 1,823 for 9,915, proportionally otherwise."""
    n_train = int(round(num * PAPER_TRAIN / PAPER_TOTAL))
    if num >= 2:
        n_train = min(max(n_train, 1), num - 1)
    return n_train, num - n_train


def make_split(num: int, seed: int) -> dict[str, list[int]]:
    """A deterministic shuffle of the image ids 0..num-1 into train and test (each list sorted)."""
    order = np.random.default_rng([seed, 0x5EED]).permutation(num)
    n_train, _ = split_sizes(num)
    return {"train": sorted(int(i) for i in order[:n_train]), "test": sorted(int(i) for i in order[n_train:])}


def _name(index: int) -> str:
    return f"{index:06d}"


# --------------------------------------------------------------------------------------------------------------
# One sample (runs in the worker processes)

_WORKER: dict = {}


def _load_instrument(spec_instrument: str | None):
    from tooltipnet.sim.instrument import builtin_lnd, load_instrument

    return builtin_lnd() if spec_instrument is None else load_instrument(spec_instrument)


def _init_worker(out: str, spec: DatasetSpec, single_thread_gl: bool = False) -> None:
    if single_thread_gl:
        # Mesa's llvmpipe otherwise starts a render thread per core in every worker; with one worker per core
        # rendering in the calling thread avoids the contention (and is no slower for these small scenes).
        os.environ.setdefault("LP_NUM_THREADS", "0")
    from tooltipnet.sim.render import Renderer

    _WORKER.clear()
    _WORKER.update(out=Path(out), spec=spec, instrument=_load_instrument(spec.instrument), renderer=Renderer())


def instrument_bbox(labels: np.ndarray) -> tuple[list[float], int]:
    """COCO ``[x, y, w, h]`` of the instrument's pixels in the project convention (pixel edges), and its area."""
    rows = np.flatnonzero(labels.any(axis=1))
    cols = np.flatnonzero(labels.any(axis=0))
    if rows.size == 0:
        return [0.0, 0.0, 0.0, 0.0], 0
    return ([float(cols[0]) - 0.5, float(rows[0]) - 0.5, float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)],
            int(np.count_nonzero(labels)))


def _visibility(tips_inside, tips_occluded) -> list[int]:
    from tooltipnet.io.coco import V_HIDDEN, V_VISIBLE

    return [V_VISIBLE if inside and not hidden else V_HIDDEN for inside, hidden in zip(tips_inside, tips_occluded)]


def _tips_json(tips: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 6) for v in tip] for tip in tips]


def _write_maps(index: int, labels: np.ndarray, jaws: np.ndarray) -> tuple[np.ndarray, dict]:
    """Write sample ``index``'s label and jaw maps as PNGs, with the flaws of ``--realistic`` (the jaw map stays
    clean, cut to the flawed mask). Returns the labels as written and the record's fields naming the files."""
    out: Path = _WORKER["out"]
    spec: DatasetSpec = _WORKER["spec"]
    if spec.realistic:
        from tooltipnet.sim.flaws import make_realistic  # written by another area; only needed here

        labels = np.ascontiguousarray(make_realistic(labels, np.random.default_rng([spec.seed, index, 1])),
                                      dtype=np.uint8)
        jaws = np.where(labels == Part.GRIPPER, jaws, 0).astype(np.uint8)
    name = _name(index)
    write_bytes_atomic(out / "masks" / f"{name}.png", encode_png(labels))
    write_bytes_atomic(out / "jaws" / f"{name}.png", encode_png(jaws))
    return labels, {"id": index, "file_name": f"masks/{name}.png", "jaws_file": f"jaws/{name}.png",
                    "width": int(labels.shape[1]), "height": int(labels.shape[0])}


def _write_pair_sample(index: int) -> int:
    from tooltipnet.sim.multi import carry_instance_ids, clear_pair_frames
    from tooltipnet.sim.render import Scene
    from tooltipnet.sim.scene import sample_metadata

    out: Path = _WORKER["out"]
    spec: DatasetSpec = _WORKER["spec"]
    frame = next(clear_pair_frames(np.random.default_rng([spec.seed, index]), spec.config, _WORKER["renderer"],
                                   instrument=_WORKER["instrument"]))
    pair = frame.pair
    labels, record = _write_maps(index, pair.labels, pair.jaws)
    ids = carry_instance_ids(pair.instances, labels) if spec.realistic else pair.instances
    name = _name(index)
    write_bytes_atomic(out / "instances" / f"{name}.png", encode_png(np.ascontiguousarray(ids, dtype=np.uint8)))
    scene = Scene(frame.camera, frame.placed)
    instances, instrument_meta = [], []
    for k in range(len(frame.placed)):
        bbox, area = instrument_bbox(np.where(ids == k + 1, labels, 0))
        instances.append({"tips": _tips_json(pair.tips[k]), "track_id": k + 1, "bbox": bbox, "area": area,
                          "visibility": _visibility(pair.tips_inside[k], pair.tips_occluded[k])})
        meta = sample_metadata(scene, pair, k)
        del meta["camera"]  # one camera for the frame
        instrument_meta.append(meta)
    record.update(instances_file=f"instances/{name}.png", instances=instances,
                  meta={"camera": frame.camera.to_dict(), "instruments": instrument_meta,
                        "second_pose_redrawn": int(frame.redrawn)})
    write_text_atomic(out / "records" / f"{name}.json", json.dumps(record, sort_keys=True))
    return index


def _write_sample(index: int) -> int:
    from tooltipnet.sim.scene import render_sample

    out: Path = _WORKER["out"]
    spec: DatasetSpec = _WORKER["spec"]
    if spec.instruments > 1:
        return _write_pair_sample(index)
    sample = render_sample(np.random.default_rng([spec.seed, index]), spec.config, _WORKER["instrument"],
                           _WORKER["renderer"])
    labels, record = _write_maps(index, sample.labels, sample.jaws)
    bbox, area = instrument_bbox(labels)
    record.update(tips=_tips_json(sample.tips), visibility=_visibility(sample.tips_inside, sample.tips_occluded),
                  bbox=bbox, area=area, meta=sample.meta)
    write_text_atomic(out / "records" / f"{_name(index)}.json", json.dumps(record, sort_keys=True))
    return index


# --------------------------------------------------------------------------------------------------------------
# The run


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{out}: cannot write there ({exc.strerror or exc})") from None


def _prepare_folder(out: Path, identity: dict, overwrite: bool, folders: tuple[str, ...]) -> None:
    """Refuse a folder holding something else (unless ``overwrite``); afterwards ``out/dataset.json`` is ours."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    ident_path = out / "dataset.json"
    if out.is_dir() and not overwrite:
        if ident_path.exists():
            try:
                existing = json.loads(ident_path.read_text())
            except (OSError, json.JSONDecodeError):
                existing = None
            if existing != identity:
                diff = "unreadable" if not isinstance(existing, dict) else ", ".join(
                    k for k in sorted(set(identity) | set(existing)) if identity.get(k) != existing.get(k))
                raise InputError(f"--out {out}: holds a different dataset ({diff}); pass --overwrite to replace it")
        elif any(out.iterdir()):
            raise InputError(f"--out {out}: folder is not empty and holds no tooltipnet dataset; "
                             "pass --overwrite to write into it")
    _check_writable(out)
    if overwrite:
        for entry in OWNED_ENTRIES:
            p = out / entry
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    for sub in folders:
        (out / sub).mkdir(exist_ok=True)
        for leftover in (out / sub).glob(".*.partial*"):  # a killed run's unfinished temporary files
            leftover.unlink(missing_ok=True)
    if not ident_path.exists():
        write_text_atomic(ident_path, json.dumps(identity, indent=1, sort_keys=True))


def _pending(out: Path, num: int) -> list[int]:
    done = {p.stem for p in (out / "records").glob("*.json")}
    return [i for i in range(num) if _name(i) not in done]


def _run(out: Path, spec: DatasetSpec, todo: list[int], workers: int, progress: Callable[[int], None]) -> None:
    if workers == 1 or len(todo) <= 1:
        _init_worker(str(out), spec)
        for i in todo:
            progress(_write_sample(i))
        return
    import multiprocessing as mp

    # spawn, not fork: each worker makes its own GL context, which does not survive a fork.
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(str(out), spec, True)) as pool:
        chunk = max(1, min(32, len(todo) // (workers * 8)))
        for i in pool.imap_unordered(_write_sample, todo, chunksize=chunk):
            progress(i)


def _assemble(out: Path, spec: DatasetSpec) -> None:
    from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco

    split = make_split(spec.num, spec.seed)
    test_ids = set(split["test"])
    images = []
    for i in range(spec.num):
        rec = json.loads((out / "records" / f"{_name(i)}.json").read_text())
        meta = dict(rec["meta"], jaws_file=rec["jaws_file"], split="test" if i in test_ids else "train")
        if "instances" in rec:
            meta["instances_file"] = rec["instances_file"]
            insts = [TipInstance(np.array(r["tips"]), np.array(r["visibility"]), bbox=r["bbox"], area=r["area"],
                                 track_id=r["track_id"]) for r in rec["instances"]]
        else:
            insts = [TipInstance(np.array(rec["tips"]), np.array(rec["visibility"]), bbox=rec["bbox"],
                                 area=rec["area"])]
        images.append(AnnotatedImage(rec["file_name"], rec["width"], rec["height"], insts, image_id=i, meta=meta))
    write_text_atomic(out / "split.json", json.dumps(split))
    write_coco(out / "annotations.json", images)


def generate_dataset(out: str | Path, spec: DatasetSpec, workers: int = 2, overwrite: bool = False,
                     show_progress: bool = True) -> Path:
    """Write (or finish) the dataset ``spec`` into ``out``. Returns the path of ``annotations.json``."""
    if isinstance(workers, bool) or workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    # Everything that can be refused is checked before the first file is written.
    instrument = _load_instrument(spec.instrument)
    if spec.realistic:
        try:
            from tooltipnet.sim.flaws import make_realistic  # noqa: F401
        except ImportError as exc:
            raise TooltipnetError(f"--realistic needs tooltipnet.sim.flaws.make_realistic ({exc})") from None
    from tooltipnet.sim.render import create_context, default_renderer

    # Fail early, in one line, where no GL context can be made (a worker that failed in its initializer would be
    # restarted by the pool forever).
    if workers == 1:
        default_renderer()
    else:
        create_context().release()
    identity = spec.identity(instrument.fingerprint)
    _prepare_folder(out, identity, overwrite, spec.folders)

    todo = _pending(out, spec.num)
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.num, initial=spec.num - len(todo), desc="simulate", unit="mask", dynamic_ncols=True)
    try:
        _run(out, spec, todo, min(workers, max(1, len(todo))), (lambda _i: bar.update(1)) if bar else (lambda _i: None))
    finally:
        if bar is not None:
            bar.close()
    _assemble(out, spec)
    return out / "annotations.json"


# --------------------------------------------------------------------------------------------------------------
# Looking at it


def contact_sheet(folder: str | Path, n: int = 16, columns: int | None = None, tile_width: int = 320) -> np.ndarray:
    """An RGB picture (H, W, 3) of ``n`` samples spread over the dataset: part colours, tips marked.

    Tip 1 white, tip 2 yellow (:data:`tooltipnet.labels.TIP_COLOURS_TRUE`); a circle when visible, a cross when
    hidden or outside; the caption gives the image id and the jaw opening.
    """
    import cv2

    from tooltipnet.coords import resize_points
    from tooltipnet.io.coco import V_VISIBLE, read_coco
    from tooltipnet.labels import TIP_COLOURS_TRUE, colourize

    folder = Path(folder)
    if n < 1:
        raise InputError(f"--n must be >= 1, got {n}")
    ann = folder / "annotations.json"
    if not ann.exists():
        raise InputError(f"{folder}: no annotations.json (not a finished tooltipnet dataset)")
    images = read_coco(ann)
    if not images:
        raise InputError(f"{ann}: holds no images")
    picks = np.unique(np.linspace(0, len(images) - 1, min(n, len(images))).round().astype(int))
    columns = columns or int(np.ceil(np.sqrt(len(picks) * 1.25)))
    tiles = []
    for k in picks:
        img = images[k]
        path = folder / img.file_name
        labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if labels is None or labels.ndim != 2:
            raise InputError(f"{path}: not a readable label PNG")
        h, w = labels.shape
        tile_h = int(round(tile_width * h / w))
        tile = cv2.resize(colourize(labels), (tile_width, tile_h), interpolation=cv2.INTER_NEAREST)
        for inst in img.instances:
            pts = resize_points(inst.tips, (w, h), (tile_width, tile_h))
            for t, ((x, y), v) in enumerate(zip(pts, inst.visibility)):
                if not (np.isfinite(x) and np.isfinite(y)):
                    continue
                c = (int(round(x)), int(round(y)))
                colour = TIP_COLOURS_TRUE[t]
                if int(v) == V_VISIBLE:
                    cv2.circle(tile, c, 5, colour, 1, cv2.LINE_AA)
                else:
                    cv2.drawMarker(tile, c, colour, cv2.MARKER_TILTED_CROSS, 9, 1, cv2.LINE_AA)
        q4 = img.meta.get("joints", {}).get("q4")
        caption = f"#{img.image_id}" + (f"  open {np.rad2deg(q4):.0f} deg" if q4 is not None else "")
        cv2.putText(tile, caption, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (200, 200, 200), 1, cv2.LINE_AA)
        cv2.rectangle(tile, (0, 0), (tile_width - 1, tile_h - 1), (70, 70, 70), 1)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return np.vstack(rows)


def write_contact_sheet(folder: str | Path, out: str | Path, n: int = 16) -> Path:
    import cv2

    from tooltipnet.io.atomic import atomic_path

    sheet = contact_sheet(folder, n)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out {out}: the contact sheet is written as PNG; give a .png name")
    try:
        with atomic_path(out) as tmp:
            if not cv2.imwrite(str(tmp), sheet[..., ::-1]):
                raise InputError(f"--out {out}: could not write the PNG")
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    return out
