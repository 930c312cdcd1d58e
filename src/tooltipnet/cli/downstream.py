"""Commands that take tips to what users do with them: ``register``, ``triangulate``, ``track``, ``motion``."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Optional

import typer

from tooltipnet.cli import (
    calibration_option, device_option, mask_encoding_option, palette_option, progress_option, runtime_option,
)
from tooltipnet.io.atomic import write_csv_atomic


def register_cmd(
    pairs: Path = typer.Argument(..., help="CSV (source_x..z, target_x..z[, id]) or JSON of corresponding points."),
    scale: bool = typer.Option(False, "--scale/--no-scale", help="Also fit an isotropic scale (Umeyama)."),
    outliers: str = typer.Option("mad", help="Outlier flagging: mad, ransac or none."),
    k: float = typer.Option(4.0, help="mad: flag residuals above k robust sigmas (1.4826 MAD of the components)."),
    min_outlier_distance: float = typer.Option(0.0, help="mad: residuals below this distance are never outliers."),
    ransac_threshold: Optional[float] = typer.Option(None, help="ransac: inlier distance, in the data's units."),
    exclude_outliers: bool = typer.Option(True, "--exclude-outliers/--keep-outliers",
                                          help="Fit on the inliers only (default) or on every pair."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the transform and errors as JSON here."),
    units: str = typer.Option("mm", help="Units of the coordinates, for the printout."),
) -> None:
    """Rigid (or similarity) transform target = s R source + t from point pairs, with FRE, leave-one-out TRE
    and outlier flags."""
    from rich.console import Console
    from rich.table import Table

    from tooltipnet.downstream.registration import read_pairs, register_points
    from tooltipnet.io.atomic import write_text_atomic

    source, target, ids = read_pairs(pairs)
    result = register_points(
        source, target, with_scale=scale, outlier_method=outliers, k=k, ransac_threshold=ransac_threshold,
        exclude_outliers=exclude_outliers, min_outlier_distance=min_outlier_distance, ids=ids,
    )
    console = Console()
    m = result.transform.matrix
    console.print("[bold]target_T_source[/bold] (target = s R source + t):")
    for row in m:
        console.print("  " + "  ".join(f"{v:12.6f}" for v in row))
    console.print(f"scale {result.transform.scale:.6f}, rotation {result.transform.rotation_angle_deg:.3f} deg")
    table = Table("id", f"residual ({units})", f"leave-one-out ({units})", "outlier")
    for p in result.to_dict()["pairs"]:
        loo = "-" if p["loo_error"] is None else f"{p['loo_error']:.3f}"
        table.add_row(p["id"], f"{p['residual']:.3f}", loo, "OUTLIER" if p["outlier"] else "")
    console.print(table)
    console.print(
        f"FRE (RMS over {int(result.used.sum())} pairs used) {result.fre:.3f} {units}; "
        f"leave-one-out TRE (RMS) {result.tre_loo:.3f} {units}; outliers {int(result.outliers.sum())}"
    )
    if out is not None:
        write_text_atomic(out, json.dumps(result.to_dict(), indent=2) + "\n")
        console.print(f"wrote {out}")


def _mask_files(path: Path, what: str) -> list[Path]:
    from tooltipnet.downstream.tracking import list_mask_frames
    from tooltipnet.errors import InputError

    if path.is_dir():
        return list_mask_frames(path)
    if path.is_file():
        return [path]
    raise InputError(f"{what} {path}: no such mask file or folder")


def triangulate_cmd(
    calibration: Path = typer.Argument(..., help="StereoCalibrationDVRK.ini (SurgPose) or OpenCV .yaml/.xml/.json."),
    tips: Optional[Path] = typer.Option(None, help="CSV of 2D tips: frame, left_tip1_x .. right_tip2_y."),
    left: Optional[Path] = typer.Option(None, help="Left mask, or folder of left masks (paired by sorted order)."),
    right: Optional[Path] = typer.Option(None, help="Right mask, or folder of right masks."),
    method: str = typer.Option("model", help="Tip detector for masks: model (ToolTipNet) or svd (baseline)."),
    checkpoint: Optional[Path] = typer.Option(None, help="ToolTipNet checkpoint for --method model "
                                                         "(default: the bundled weights)."),
    runtime: str = runtime_option(),
    confidence_calibration: Optional[str] = calibration_option(),
    mask_encoding: str = mask_encoding_option("--left/--right"),
    palette: Optional[str] = palette_option("--left/--right"),
    transpose_rotation: bool = typer.Option(False, "--transpose-rotation",
                                            help="The file's R is transposed (MATLAB row-vector convention)."),
    rectified: bool = typer.Option(False, "--rectified/--raw",
                                   help="Tips/masks are on rectified images (default: raw, with distortion)."),
    image_size: Optional[str] = typer.Option(None, help="WxH of the images the --tips were measured on, when they "
                                                        "differ from the calibration's size."),
    out: Path = typer.Option(Path("tips_3d.csv"), "--out", "-o", help="Output CSV (instrument, frame, tip, x/y/z mm, "
                                                                       "errors)."),
    fill_hidden: bool = typer.Option(False, "--fill-hidden", help="The frames are a video: where a view's tips lie "
                                     "on one jaw while the frames around show both, put the hidden tip back in that "
                                     "view first (as track --fill-hidden); flagged in the CSV's inferred column."),
    split: bool = typer.Option(False, "--split", help="Several instruments in each view, their parts not named by "
                               "--palette: split each mask into instruments (as track --split) and pair the left "
                               "and right ones by how well their tips and part centres triangulate, followed from "
                               "frame to frame by their left masks (as track --split follows them). A palette that "
                               "names each instrument's parts pairs them by name instead, with no flag."),
    device: str = device_option("ToolTipNet's network on --left/--right masks"),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first pair with a mask that cannot be read, "
                                "instead of leaving that frame out."),
    progress: bool = progress_option(),
) -> None:
    """Triangulate the two jaw tips from left and right views into millimetres in the left camera frame, with the
    reprojection error of each tip; one instrument, or several (--split, or a palette that names them)."""
    import numpy as np
    from rich.console import Console
    from tqdm import tqdm

    from tooltipnet.downstream.calibration import read_stereo_calibration
    from tooltipnet.downstream.hidden_tips import frame_numbers
    from tooltipnet.downstream.stereo import (
        TRIANGULATION_COLUMNS, link_instrument_pairs, read_stereo_tips_csv, rectification, triangulate_instruments,
        triangulation_rows, views_by_id,
    )
    from tooltipnet.errors import InputError

    calib = read_stereo_calibration(calibration, transpose_rotation)
    if (tips is None) == (left is None and right is None):
        raise InputError("give either --tips CSV or both --left and --right masks")
    # per frame and view: the instruments seen, as (id, tips (2, 2)); with --split, each view's InstanceResults
    seen: list[tuple[list, list]] = []
    split_views: list[list] = []
    named: tuple = ()
    if tips is not None:
        if split:
            raise InputError("--split splits masks into instruments: it goes with --left/--right, not --tips")
        frames, left_tips, right_tips = read_stereo_tips_csv(tips)
        seen = [([(1, lt)], [(1, rt)]) for lt, rt in zip(left_tips, right_tips)]
        if image_size is not None:
            try:
                w, h = (int(v) for v in image_size.lower().split("x"))
            except ValueError:
                raise InputError(f"--image-size {image_size!r}: write it as WxH, e.g. 640x512") from None
            calib = calib.resized((w, h))
    else:
        if left is None or right is None:
            raise InputError("--left and --right must both be given")
        from tooltipnet.downstream.tracking import as_predictions, load_detector
        from tooltipnet.instances import detect_instances
        from tooltipnet.io.masks import optional_palette, read_mask_instances

        chosen = optional_palette(palette)
        named = chosen.instruments if chosen is not None else ()
        if split and named:
            raise InputError(f"--split and a --palette that names instruments ({', '.join(named)}): give one way to "
                             "tell the instruments apart")
        left_files, right_files = _mask_files(left, "--left"), _mask_files(right, "--right")
        if len(left_files) != len(right_files):
            raise InputError(f"{len(left_files)} left masks but {len(right_files)} right masks; they pair up in "
                             "sorted order, so the counts must match")
        detector = load_detector(method, checkpoint, device=device, runtime=runtime,
                                 calibration=confidence_calibration)
        frames, unread = [], []
        for lf, rf in tqdm(list(zip(left_files, right_files)), desc="detect", unit="pair",
                           disable=not progress or len(left_files) < 2):
            try:
                (lm, lmap), (rm, rmap) = (read_mask_instances(f, mask_encoding, chosen) for f in (lf, rf))
            except InputError as exc:
                if strict or len(left_files) == 1:
                    raise
                unread.append(f"{exc}; frame {lf.stem} left out")  # a gap in the frame numbers, as track has
                continue
            if lm.shape != rm.shape:
                raise InputError(f"{lf} is {lm.shape[1]}x{lm.shape[0]} but {rf} is {rm.shape[1]}x{rm.shape[0]}")
            size = (lm.shape[1], lm.shape[0])
            if calib.image_size is not None and calib.image_size != size:
                calib = calib.resized(size)
            frames.append(lf.stem)
            if split:
                split_views.append([detect_instances(labels, detector)[1] for labels in (lm, rm)])
            elif named:
                seen.append(tuple([(r.instance_id, r.prediction.tips)
                                   for r in detect_instances(labels, detector, instance_map=imap)[1]]
                                  for labels, imap in ((lm, lmap), (rm, rmap))))
            else:  # a detector of several instruments answers a list: the first instrument is triangulated
                seen.append(([(1, as_predictions(detector(lm))[0].tips)],
                             [(1, as_predictions(detector(rm))[0].tips)]))
        for line in unread:
            typer.echo(f"warning: {line}", err=True)
        if not frames:
            raise InputError(f"none of the {len(left_files)} pairs could be read (each is named above)")
    rect = rectification(calib) if rectified else None
    unpaired = 0
    if split:
        views, unpaired = link_instrument_pairs(calib, [v[0] for v in split_views], [v[1] for v in split_views],
                                                rectified=rectified, rect=rect)
    else:
        views = [views_by_id(left_seen, right_seen) for left_seen, right_seen in seen]
    tracks = triangulate_instruments(calib, frame_numbers(frames), views, fill_hidden, rectified, rect)
    rows, results = [], []
    for k, track in tracks.items():  # an instrument's rows for the frames that show it
        rows += triangulation_rows([frames[f] for f in track.frames], track.tips,
                                   track.inferred if fill_hidden else None, instrument=k)
        results += track.tips
    filled = sum(int(track.inferred.any(axis=1).sum()) for track in tracks.values())
    write_csv_atomic(out, TRIANGULATION_COLUMNS, rows)
    console = Console()
    pts = np.array([r.points for r in results]).reshape(-1, 3)
    err = np.array([r.reprojection_error for r in results]).ravel()
    found = np.isfinite(pts).all(axis=1)
    instruments = len({row["instrument"] for row in rows})
    console.print(f"{len(frames)} frame(s), {int(found.sum())} of {len(found)} tips triangulated"
                  + (f" ({instruments} instrument{'s' if instruments != 1 else ''}"
                     + (f": {', '.join(named)})" if named else ")") if instruments > 1 or named else "")
                  + f"; baseline {calib.baseline:.3f} mm"
                  + (f"; a hidden tip put back in {filled} frames" if fill_hidden else "")
                  + (f"; {unpaired} instrument(s) seen in one view only" if unpaired else ""))
    if found.any():
        console.print(f"reprojection error: median {np.median(err[found]):.3f} px, max {np.max(err[found]):.3f} px; "
                      f"depth z {np.min(pts[found, 2]):.1f} .. {np.max(pts[found, 2]):.1f} mm")
    console.print(f"wrote {out}")


def track_cmd(
    sources: list[Path] = typer.Argument(..., help="Folder of masks (read in frame-number order), a video of colour "
                                                   "masks, or mask files listed in frame order."),
    out_dir: Path = typer.Option(Path("track"), "--out", "--out-dir", "-o",
                                  help="Where the CSV, plot and overlay go (--out-dir: its earlier name)."),
    method: str = typer.Option("model", help="Detector: model (ToolTipNet), svd (baseline) or module:function."),
    checkpoint: Optional[Path] = typer.Option(None, help="ToolTipNet checkpoint for --method model "
                                                         "(default: the bundled weights)."),
    smoothing: str = typer.Option("offline", help="offline (Kalman + RTS smoother), online (causal Kalman) or none."),
    measurement_std: Optional[float] = typer.Option(None, help="Detection noise (px); default: estimated."),
    accel_std: Optional[float] = typer.Option(None, help="Motion's acceleration noise (px/frame^2); default: "
                                                          "maximum likelihood."),
    gate: bool = typer.Option(False, "--gate/--no-gate", help="Keep detections far off the prediction out of the "
                                                             "filter (default: feed every detection)."),
    fps: Optional[float] = typer.Option(None, help="Frame rate for speeds in px/s (default: the video's)."),
    overlay: str = typer.Option("overlay.mp4", help="Overlay video (.mp4/.avi) or folder name inside --out; "
                                                   "'none' for no overlay."),
    runtime: str = runtime_option(),
    confidence_calibration: Optional[str] = calibration_option(),
    mask_encoding: str = mask_encoding_option(),
    palette: Optional[str] = palette_option(),
    instances: Optional[Path] = typer.Option(None, "--instances", help="Folder of instance maps, one per mask "
                                             "under its name (grey ids, 0 = none; e.g. SAM 2's object ids): "
                                             "each id is tracked as one instrument."),
    split: bool = typer.Option(False, "--split", help="Several instruments without instance maps: split each "
                                                     "mask into instruments and link them from frame to frame by "
                                                     "the overlap of their masks."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="Keypoints of the true tips (SurgPose YAML with "
                                         "PSM1/PSM3, COCO with track_id, or CSV): score each true instrument's "
                                         "following track; writes track_scores.json. Its frames meet the masks by the "
                                         "last number in their names, as the masks are ordered."),
    fill_hidden: bool = typer.Option(False, "--fill-hidden", help="Where the detector puts both tips on one jaw "
                                     "(the other hidden) while the frames around show them apart, put the hidden "
                                     "tip back from those frames; flagged in the CSV's inferred column, with the "
                                     "frames to the nearest one showing both jaws in inferred_gap."),
    fill_within: Optional[int] = typer.Option(None, "--fill-within", min=1, help="With --fill-hidden: put back no "
                                              "tip farther than this many frames from one showing both jaws "
                                              "(default: no limit; each filled tip's confidence says how far it "
                                              "can be trusted)."),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first mask file that cannot be read, instead "
                                "of tracking it as a frame without tips."),
    device: str = device_option(),
    progress: bool = progress_option(),
) -> None:
    """Track the two jaw tips through a sequence: per-frame detections with confidence, jaw identity kept from
    frame to frame, Kalman smoothing, NaN gaps where no tip is seen; writes trajectory.csv, trajectories.png and an
    overlay."""
    import numpy as np
    from rich.console import Console

    from tooltipnet.downstream.tracking import (
        DEFAULT_GATE, TRAJECTORY_COLUMNS, SMOOTHING_MODES, VIDEO_SUFFIXES, iter_mask_frames, list_mask_frames,
        load_detector, plot_trajectories, track_masks, trajectory_rows, unzip_instance_maps, video_fps, write_overlay,
    )
    from tooltipnet.errors import InputError

    if smoothing not in SMOOTHING_MODES:
        raise InputError(f"--smoothing {smoothing!r}: choose one of {', '.join(SMOOTHING_MODES)}")
    from tooltipnet.downstream.tracking import check_file_order
    from tooltipnet.io.masks import optional_palette

    chosen = optional_palette(palette)

    if len(sources) > 1:
        check_file_order(sources)  # before any detector is loaded
    source = sources if len(sources) > 1 else sources[0]
    folder_files = list_mask_frames(source) if len(sources) == 1 and source.is_dir() else None
    # A folder is listed once: the frames detected, their instance maps and the overlay's frames are one list.
    frames = folder_files if folder_files is not None else source
    instance_maps = None
    named = chosen.instruments if chosen is not None else ()  # the palette says whose part each value is
    if (split or instances is not None) and named:
        raise InputError(f"{'--split' if split else '--instances'} and a --palette that names instruments "
                         f"({', '.join(named)}): give one way to tell the instruments apart")
    if split and instances is not None:
        raise InputError("--split and --instances: give one way to tell the instruments apart")
    if instances is not None:
        from tooltipnet.io.masks import instance_map_path, read_instance_map

        if len(sources) == 1 and source.is_file() and source.suffix.lower() in VIDEO_SUFFIXES:
            raise InputError(f"--instances: instance maps go with mask files, not a video ({source.name})")
        mask_files = folder_files if folder_files is not None else list(sources)
        map_files = [instance_map_path(instances, f) for f in mask_files]  # every map found before detecting
        instance_maps = (read_instance_map(f) for f in map_files)
    true_tracks = None
    if truth is not None:
        from tooltipnet.io.keypoints import read_instrument_tracks

        true_tracks = read_instrument_tracks(truth)  # before any detection: a bad file costs nothing
    detector = load_detector(method, checkpoint, device=device, runtime=runtime,
                             calibration=confidence_calibration)
    total = len(folder_files) if folder_files is not None else (len(sources) if len(sources) > 1 else None)
    fps = fps or (video_fps(source) if len(sources) == 1 else None)
    unreadable: dict[int, str] = {}  # frame number -> why

    def gap(number, path, exc) -> None:  # one line each, once the frames are tracked
        unreadable[number] = f"{exc}; tracked as a frame without tips"

    on_unreadable = None if strict else gap
    frames_read = iter_mask_frames(frames, mask_encoding, chosen, on_unreadable=on_unreadable)
    if named:
        frames_read, instance_maps = unzip_instance_maps(iter_mask_frames(frames, mask_encoding, chosen,
                                                                          with_instances=True,
                                                                          on_unreadable=on_unreadable))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        trajectories, first = track_masks(frames_read, detector, smoothing,
                                          measurement_std, accel_std, DEFAULT_GATE if gate else None, progress=progress,
                                          total=total, instance_maps=instance_maps, split=split,
                                          fill_hidden=fill_hidden,
                                          fill_options={"max_anchor_distance": fill_within} if fill_within else None)
    for w in caught:  # one line each, as the other commands print theirs
        typer.echo(f"warning: {str(w.message).splitlines()[0]}", err=True)
    for line in unreadable.values():
        typer.echo(f"warning: {line}", err=True)
    if unreadable:
        from tooltipnet.prediction import UNREADABLE

        for tr in trajectories:  # its status says why, not the background frame that stood in for it
            tr.status = [UNREADABLE if int(f) in unreadable else was for f, was in zip(tr.frames, tr.status)]
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(out_dir / "trajectory.csv", TRAJECTORY_COLUMNS, trajectory_rows(trajectories, fps))
    plot_trajectories(out_dir / "trajectories.png", trajectories, first,
                      title=f"{sources[0].name}{' ...' if len(sources) > 1 else ''}: {smoothing} smoothing, "
                            f"detector {method}")
    console = Console()
    for tr in trajectories:
        seen = np.isfinite(tr.tips).all(axis=-1)
        speed = tr.speed[seen]
        called = f" ({named[tr.instance_id - 1]})" if named else ""
        console.print(
            f"instrument {tr.instance_id}{called}: {len(tr.frames)} frames, tips seen {int(seen[:, 0].sum())} / "
            f"{int(seen[:, 1].sum())}, gaps {int((~seen).any(axis=1).sum())} frames, detector order swapped "
            f"in {int(tr.reordered.sum())}; noise {tr.measurement_std:.2f} px, accel {tr.accel_std:.2f} px/frame^2; "
            f"median speed {np.median(speed) if speed.size else float('nan'):.2f} px/frame"
            + (f"; a hidden tip put back in {int(tr.inferred.any(axis=1).sum())} frames" if fill_hidden else "")
        )
    if true_tracks is not None:
        _score_tracks(console, out_dir / "track_scores.json", trajectories, true_tracks, truth)
    console.print(f"wrote {out_dir / 'trajectory.csv'} and {out_dir / 'trajectories.png'}")
    if overlay.lower() != "none":
        path = write_overlay(out_dir / overlay, iter_mask_frames(frames, mask_encoding, chosen,
                                                                 on_unreadable=lambda *_: None), trajectories,
                             fps or 15.0, progress=progress, total=total)
        console.print(f"wrote {path}")


def _size(text: str, option: str) -> tuple[int, int]:
    from tooltipnet.errors import InputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{option} {text!r}: write it as WxH, e.g. 640x512") from None
    if w < 16 or h < 16:
        raise InputError(f"{option} {text!r}: images must be at least 16x16")
    return w, h


def _score_tracks(console, path: Path, trajectories, true_tracks: dict, truth: Path) -> None:
    """Print and write how well the tracks follow each true instrument (``score_instrument_tracks``)."""
    import numpy as np

    from tooltipnet.downstream.tracking import score_instrument_tracks
    from tooltipnet.errors import InputError
    from tooltipnet.io.atomic import write_text_atomic
    from tooltipnet.io.keypoints import frame_number

    if not trajectories:
        raise InputError(f"--truth {truth}: no instrument was found in any frame, so there is no track to score")
    # The tracked frames are numbered by the last number in each mask's name, so the truth's frames are too:
    # 'frame_0012.png' in a CSV meets the mask frame_0012.png, as '12' or 'masks/000012.png' do.
    by_number: list[dict[int, np.ndarray]] = []
    for per_frame in true_tracks.values():
        numbered: dict[int, tuple[str, np.ndarray]] = {}
        for key, tips in per_frame.items():
            number = frame_number(key, None)
            if number is None:
                continue
            if number in numbered:
                raise InputError(f"--truth {truth}: frames {numbered[number][0]!r} and {key!r} both have the frame "
                                 f"number {number}; cannot tell which tracked frame each is")
            numbered[number] = (key, tips)
        by_number.append({n: tips for n, (_, tips) in numbered.items()})
    frames = trajectories[0].frames
    nan = np.full((2, 2), np.nan)
    true = np.array([[per_frame.get(int(f), nan) for per_frame in by_number] for f in frames])
    if not np.isfinite(true).any():
        raise InputError(f"--truth {truth}: none of its frames is among the {len(frames)} tracked (matched by "
                         f"frame number)")
    scores = score_instrument_tracks(trajectories, true)
    records = []
    for name, sc in zip(true_tracks, scores):
        console.print(f"truth {name}: followed by track {sc.track_id} in {sc.followed:.3f} of its {sc.frames} "
                      f"frames, accuracy {sc.accuracy:.3f} (< 10 px), {sc.track_changes} track changes")
        records.append({"instrument": name, "track": sc.track_id, "frames": sc.frames, "followed": sc.followed,
                        "accuracy": sc.accuracy, "track_changes": sc.track_changes})
    write_text_atomic(path, json.dumps({"truth": str(truth), "instruments": records}, indent=1) + "\n")


def simulate_sequence_cmd(
    out: Path = typer.Argument(..., help="Folder to write masks/, ground_truth.csv and sequence.json into."),
    frames: int = typer.Option(90, help="Number of frames."),
    fps: float = typer.Option(30.0, help="Frame rate the motion is planned for."),
    size: str = typer.Option("640x512", help="Image size WxH."),
    focal: float = typer.Option(800.0, help="Focal length (px)."),
    seed: int = typer.Option(0, help="Seed of the start pose and the motion."),
    video: bool = typer.Option(False, "--video/--no-video", help="Also write sequence.avi of colour masks."),
    instruments: int = typer.Option(1, "--instruments", help="1, or 2: two instruments in one view, with "
                                    "instances/ maps and SurgPose keypoints.yaml (PSM1, PSM3)."),
    realistic: bool = typer.Option(False, "--realistic", help="Give the masks the flaws of real masks (simulate "
                                   "--realistic): one kind and amount of flaw for the whole video, making the "
                                   "same random choices in each frame; the ground truth stays the clean tips."),
    flaw_strength: float = typer.Option(1.0, "--flaw-strength", help="Scale of the flaws with --realistic."),
    flicker: bool = typer.Option(False, "--flicker", help="With --realistic: place the flaws afresh in each "
                                 "frame (a harsher test than a video segmenter gives)."),
    touches: int = typer.Option(0, "--touches", help="Stop and hold this many times (0.6-1.2 s each), as a tip "
                                "pressed on tissue does, for tooltipnet touches; their frames go to sequence.json."),
    progress: bool = progress_option(),
) -> None:
    """Render a smooth simulated sequence (joints and pose moving as sums of sinusoids) with ground-truth tips, to
    try `tooltipnet track` (and, with --touches, `tooltipnet touches`) on."""
    import numpy as np

    from tooltipnet.errors import InputError
    from tooltipnet.sim.sequences import (SequenceConfig, default_camera, render_pair_sequence, render_sequence,
                                          write_pair_sequence, write_sequence)

    if frames < 1:
        raise InputError(f"--frames {frames}: need at least one frame")
    if instruments not in (1, 2):
        raise InputError(f"--instruments {instruments}: sequences hold 1 or 2 instruments")
    if realistic and instruments != 1:
        raise InputError("--realistic: flawed sequences hold one instrument (the flaws would blur which pixel is "
                         "whose)")
    if not flaw_strength >= 0:
        raise InputError(f"--flaw-strength {flaw_strength}: must be 0 or more")
    if flicker and not realistic:
        raise InputError("--flicker places the flaws of --realistic; give --realistic too")
    if touches and instruments != 1:
        raise InputError("--touches: sequences with touches hold one instrument")
    w, h = _size(size, "--size")
    render, write = (render_sequence, write_sequence) if instruments == 1 else (render_pair_sequence,
                                                                             write_pair_sequence)
    rng = np.random.default_rng(seed)
    seq = render(rng, SequenceConfig(n_frames=frames, fps=fps, touches=touches), camera=default_camera(w, h, focal),
                 progress=progress)
    if realistic:
        from tooltipnet.sim.flaws import flaw_sequence

        seq.labels, plan = flaw_sequence(seq.labels, rng, flaw_strength, flicker=flicker)
        seq.meta["flaws"] = {"strength": flaw_strength, "flicker": flicker,
                             "plan": [[f.name, round(f.amount, 4)] for f in plan.flaws]}
    flaw_note = f"; flaws: {', '.join(plan.names()) or 'none drawn'}" if realistic else ""
    write(out, seq)
    if video:
        import cv2

        from tooltipnet.io.atomic import atomic_path
        from tooltipnet.labels import colourize

        with atomic_path(out / "sequence.avi") as tmp:
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
            for labels in seq.labels:
                writer.write(cv2.cvtColor(colourize(labels), cv2.COLOR_RGB2BGR))
            writer.release()
    typer.echo(f"wrote {len(seq)} frames to {out} (masks/, "
               + ("instances/, keypoints.yaml, " if instruments == 2 else "") + "ground_truth.csv, sequence.json"
               + (", sequence.avi)" if video else ")") + flaw_note)


def simulate_stereo_cmd(
    out: Path = typer.Argument(..., help="Folder for left/, right/, StereoCalibrationDVRK.ini, tips.csv, tips_3d.csv."),
    pairs: int = typer.Option(10, help="Number of stereo pairs."),
    baseline_mm: float = typer.Option(4.5, help="Distance between the two optical centres (mm)."),
    toe_in_deg: float = typer.Option(0.0, help="Angle between the two optical axes (degrees)."),
    size: str = typer.Option("640x512", help="Image size WxH."),
    focal: float = typer.Option(800.0, help="Focal length (px), both cameras."),
    seed: int = typer.Option(0, help="Seed of the poses."),
    touches: int = typer.Option(0, "--touches", help="Make the pairs a stereo video of simulate-sequence's motion "
                                "(30 fps) that stops and holds this many times, as a tip pressed on tissue does: "
                                "triangulate, then tooltipnet touches, then register. The holds' frames go to "
                                "sequence.json."),
    instruments: int = typer.Option(1, "--instruments", help="1, or 2: two instruments in each pair, written as "
                                    "SAM 2 object ids (three per instrument) with palette.yaml naming them psm1 and "
                                    "psm3, for triangulate --palette OUT/palette.yaml (or --split)."),
    progress: bool = progress_option(),
) -> None:
    """Render stereo pairs of the instrument with a known calibration and known 3D tips, to try
    `tooltipnet triangulate` on (and, with --touches, `tooltipnet touches`)."""
    import numpy as np
    from tqdm import tqdm

    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.downstream.stereo import STEREO_TIP_COLUMNS
    from tooltipnet.errors import InputError
    from tooltipnet.io.masks import write_mask
    from tooltipnet.sim.sequences import default_camera
    from tooltipnet.sim.stereo import endoscope_rig, sample_stereo

    if pairs < 1:
        raise InputError(f"--pairs {pairs}: need at least one pair")
    if instruments not in (1, 2):
        raise InputError(f"--instruments {instruments}: stereo pairs hold 1 or 2 instruments")
    if instruments == 2 and touches:
        raise InputError("--touches moves one instrument: give --instruments 1")
    w, h = _size(size, "--size")
    rig = endoscope_rig(baseline_mm / 1000.0, toe_in_deg, default_camera(w, h, focal))
    rng = np.random.default_rng(seed)
    plan = None
    if touches:
        from tooltipnet.sim.sequences import SequenceConfig, plan_sequence
        from tooltipnet.sim.stereo import render_stereo

        plan = plan_sequence(rng, SequenceConfig(n_frames=pairs, touches=touches), rig.left)
    if instruments == 2:
        return _simulate_stereo_instruments(out, pairs, rig, rng, progress)
    tips2d, tips3d = [], []
    for k in tqdm(range(pairs), desc="render", unit="pair", disable=not progress):
        if plan is None:
            sample = sample_stereo(rng, rig)
            views, left_tips, right_tips, tips_mm = ((sample.left_labels, sample.right_labels), sample.left_tips,
                                                     sample.right_tips, sample.tips_3d_mm)
        else:
            left, right = render_stereo(rig, plan.placed(k))
            views, left_tips, right_tips, tips_mm = ((left.labels, right.labels), left.tips[0], right.tips[0],
                                                     left.tips_3d[0] * 1000.0)
        write_mask(out / "left" / f"{k:06d}.png", views[0])
        write_mask(out / "right" / f"{k:06d}.png", views[1])
        tips2d.append({"frame": f"{k:06d}", **dict(zip(STEREO_TIP_COLUMNS, (
            f"{v:.4f}" for v in np.concatenate([left_tips.ravel(), right_tips.ravel()]))))})
        for t in range(2):
            tips3d.append({"frame": f"{k:06d}", "tip": t + 1,
                           **{c: f"{v:.4f}" for c, v in zip(("x_mm", "y_mm", "z_mm"), tips_mm[t])}})
    write_stereo_calibration(out / "StereoCalibrationDVRK.ini", rig.calibration())
    write_csv_atomic(out / "tips.csv", ("frame", *STEREO_TIP_COLUMNS), tips2d)
    write_csv_atomic(out / "tips_3d.csv", ("frame", "tip", "x_mm", "y_mm", "z_mm"), tips3d)
    if plan is not None:
        import json

        from tooltipnet.io.atomic import write_text_atomic

        write_text_atomic(out / "sequence.json", json.dumps({"fps": plan.fps, "touches": plan.touches.tolist()},
                                                            indent=1) + "\n")
    typer.echo(f"wrote {pairs} pairs to {out} (left/, right/, StereoCalibrationDVRK.ini, tips.csv, tips_3d.csv"
               + (", sequence.json)" if plan is not None else ")"))


#: simulate-stereo --instruments 2: each instrument's parts as SAM 2 object ids, as a user prompting per part gets
STEREO_PAIR_PALETTE = {"psm1": {"gripper": 1, "wrist": 2, "shaft": 3}, "psm3": {"gripper": 4, "wrist": 5, "shaft": 6}}


def _simulate_stereo_instruments(out: Path, pairs: int, rig, rng, progress: bool = True) -> None:
    """simulate-stereo --instruments 2: object-id masks, palette.yaml and tips_3d.csv with an instrument column."""
    import numpy as np
    import yaml
    from tqdm import tqdm

    from tooltipnet.downstream.calibration import write_stereo_calibration
    from tooltipnet.io.atomic import write_bytes_atomic, write_text_atomic
    from tooltipnet.io.masks import encode_png
    from tooltipnet.labels import Part
    from tooltipnet.sim.stereo import sample_stereo_instruments

    tips3d = []
    for k in tqdm(range(pairs), desc="render", unit="pair", disable=not progress):
        sample = sample_stereo_instruments(rng, rig)
        for side, render in (("left", sample.left), ("right", sample.right)):
            ids = np.zeros(render.labels.shape, np.uint8)
            for number, parts in enumerate(STEREO_PAIR_PALETTE.values(), start=1):
                for name, value in parts.items():
                    ids[(render.instances == number) & (render.labels == Part[name.upper()])] = value
            (out / side).mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(out / side / f"{k:06d}.png", encode_png(ids))
        for number in range(2):
            for t in range(2):
                tips3d.append({"instrument": number + 1, "frame": f"{k:06d}", "tip": t + 1,
                               **{c: f"{v:.4f}" for c, v in zip(("x_mm", "y_mm", "z_mm"),
                                                                 sample.tips_3d_mm[number, t])}})
    write_stereo_calibration(out / "StereoCalibrationDVRK.ini", rig.calibration())
    write_text_atomic(out / "palette.yaml", yaml.safe_dump(STEREO_PAIR_PALETTE, sort_keys=False))
    write_csv_atomic(out / "tips_3d.csv", ("instrument", "frame", "tip", "x_mm", "y_mm", "z_mm"), tips3d)
    typer.echo(f"wrote {pairs} pairs of two instruments to {out} (left/, right/: SAM 2 object ids named in "
               f"palette.yaml; StereoCalibrationDVRK.ini, tips_3d.csv)")


def motion_cmd(
    tracks: Path = typer.Argument(..., help="trajectory.csv from tooltipnet track (pixels) or the CSV of "
                                  "tooltipnet triangulate (millimetres)."),
    fps: Optional[float] = typer.Option(None, help="Frame rate, for times in seconds (default: times in frames)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the metrics as JSON."),
    csv_out: Optional[Path] = typer.Option(None, "--csv", help="Write the metrics as CSV, one row per instrument."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the grasp point's speed and the jaw opening "
                                        "against time into this PNG."),
    drop_inferred: bool = typer.Option(False, "--drop-inferred", help="Treat the frames with a tip put back by "
                                       "--fill-hidden (track, triangulate) as gaps (default: use them, and report "
                                       "their share)."),
) -> None:
    """Motion metrics of each instrument for skill assessment: path length, speed, idle share, smoothness (log
    dimensionless jerk, SPARC), jaw opening and workspace of the grasp point (the midpoint of the two tips).
    Frames without tips are gaps; nothing is counted across them."""
    from rich.console import Console
    from rich.table import Table

    from tooltipnet.downstream.motion import motion_metrics, plot_motion, read_tip_tracks
    from tooltipnet.io.atomic import write_text_atomic

    found = read_tip_tracks(tracks)
    if drop_inferred:
        found = [t.without_inferred() for t in found]
    results = [motion_metrics(t.frames, t.tips, fps, t.instrument, t.length_unit, t.inferred) for t in found]
    first = results[0]
    length, time_unit = first.length_unit, first.time_unit
    area = f"{length}^{found[0].tips.shape[2]}"
    table = Table(title=f"motion of {tracks}")
    for heading in ("instrument", "frames", "coverage", f"path ({length})", f"mean speed ({length}/{time_unit})",
                    f"p95 speed ({length}/{time_unit})", "idle", "LDLJ", "SPARC", f"opening ({length})",
                    f"workspace ({area})", "tips put back"):
        table.add_column(heading, justify="right")

    def num(v: float, digits: int = 1) -> str:
        return "-" if v != v else f"{v:.{digits}f}"

    for m in results:
        table.add_row(str(m.instrument), str(m.frames), num(m.coverage, 3), num(m.path_length), num(m.mean_speed),
                      num(m.speed_p95), num(m.idle_share, 3), num(m.log_dimensionless_jerk, 2),
                      num(m.spectral_arc_length, 2), f"{num(m.opening_mean)} ({num(m.opening_p5)}-{num(m.opening_p95)})",
                      num(m.workspace, 0), num(m.inferred_share, 3))
    Console(width=160).print(table)
    if json_out is not None:
        write_text_atomic(json_out, json.dumps({"source": str(tracks), "fps": fps,
                                                "instruments": [m.to_dict() for m in results]}, indent=1))
        typer.echo(f"wrote {json_out}")
    if csv_out is not None:
        rows = [{k: "" if v is None else v for k, v in m.to_dict().items()} for m in results]
        write_csv_atomic(csv_out, rows[0].keys(), rows)
        typer.echo(f"wrote {csv_out}")
    if plot is not None:
        plot_motion(plot, found, fps)
        typer.echo(f"wrote {plot}")


def touches_cmd(
    tracks: Path = typer.Argument(..., help="The CSV of tooltipnet triangulate (millimetres) or trajectory.csv of "
                                  "tooltipnet track (pixels)."),
    out: Path = typer.Option(Path("touches.csv"), "--out", "-o", help="Where the touches go: for millimetres, the "
                             "point pairs tooltipnet register reads (source = each touch)."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="The other image's points (e.g. the "
                                           "ultrasound's), one per touch in touch order: CSV with x, y, z. Without "
                                           "it the target columns are left empty to fill in."),
    radius: Optional[float] = typer.Option(None, "--radius", help="How far the held grasp point may wander, in the "
                                           "CSV's unit (default: 1.5 times the trajectory's own frame-to-frame "
                                           "noise, at least 1 mm or 2 px)."),
    min_frames: int = typer.Option(15, "--min-frames", help="Shortest hold in frames (0.5 s at 30 fps)."),
    max_missing: int = typer.Option(2, "--max-missing", help="Frames without tips in a row that do not end a hold."),
    instrument: Optional[int] = typer.Option(None, "--instrument", help="Only this instrument's touches (the "
                                             "CSV's instrument column; default: every instrument's, each in turn)."),
    drop_inferred: bool = typer.Option(False, "--drop-inferred", help="Treat frames with a tip put back by "
                                       "--fill-hidden as frames without tips."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the grasp point's speed with the holds shaded, "
                                        "and its path with each touch numbered, into this PNG."),
) -> None:
    """Find the touches in a tip trajectory: the holds through which the grasp point (the midpoint of the tips)
    stays within --radius for --min-frames or more, as when the tip is pressed on tissue to register an ultrasound.
    Writes each touch's median position, frames and spread; for 3D trajectories in the pairs format of
    tooltipnet register."""
    from rich.console import Console
    from rich.table import Table

    from tooltipnet.downstream.motion import read_tip_tracks
    from tooltipnet.downstream.touches import (
        auto_radius, find_touches, plot_touches, read_target_points, touch_order, touch_rows, touches_csv,
    )
    from tooltipnet.io.atomic import write_text_atomic

    target_points = read_target_points(targets) if targets is not None else None  # before the search
    found = read_tip_tracks(tracks)
    if instrument is not None:
        ids = [t.instrument for t in found]
        found = [t for t in found if t.instrument == instrument]
        if not found:
            from tooltipnet.errors import InputError

            raise InputError(f"--instrument {instrument}: {tracks} holds instrument(s) {', '.join(map(str, ids))}")
    if drop_inferred:
        found = [t.without_inferred() for t in found]
    unit = found[0].length_unit
    radii = {t.instrument: auto_radius(t.tips, unit) if radius is None else radius for t in found}
    by_instrument = {t.instrument: find_touches(t.frames, t.tips, radii[t.instrument], min_frames, max_missing,
                                                t.inferred) for t in found}
    columns, rows = touch_rows(by_instrument, unit, target_points)
    write_text_atomic(out, touches_csv(columns, rows))
    within = ", ".join(f"{r:.2f}" for r in dict.fromkeys(radii.values()))
    table = Table(title=f"touches in {tracks} (within {within} {unit} for {min_frames}+ frames)")
    for heading in ("id", "instrument", "frames", "held", "position", f"spread ({unit})", "tips put back"):
        table.add_column(heading, justify="right")
    for row, (instrument, touch) in zip(rows, touch_order(by_instrument)):
        table.add_row(row["id"], str(instrument), f"{touch.first}-{touch.last}", str(touch.frames),
                      "(" + ", ".join(f"{v:.1f}" for v in touch.position) + ")", f"{touch.spread:.2f}",
                      str(touch.inferred))
    Console(width=140).print(table)
    typer.echo(f"{len(rows)} touches; wrote {out}" + ("" if unit != "mm" or targets is not None else
                                                    ": fill in the target columns, then tooltipnet register " + str(out)))
    if plot is not None:
        plot_touches(plot, found, by_instrument, radii)
        typer.echo(f"wrote {plot}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``tooltipnet`` app."""
    app.command("register")(register_cmd)
    app.command("triangulate")(triangulate_cmd)
    app.command("track")(track_cmd)
    app.command("motion")(motion_cmd)
    app.command("touches")(touches_cmd)
    app.command("simulate-sequence")(simulate_sequence_cmd)
    app.command("simulate-stereo")(simulate_stereo_cmd)
