"""Touches: the moments an instrument's tip is held still on tissue, found in its trajectory.

To register a transrectal ultrasound to the laparoscope, the surgeon presses the instrument's tip on tissue at points
that both images show, and holds it there for a moment. The laparoscope's side of each pair is the tip's position
while it was held: ``tooltipnet triangulate`` gives it in millimetres, frame by frame, and this module finds the holds
in that trajectory, so that nobody has to pick the frames by hand.

A touch is a run of frames through which the grasp point (:func:`tooltipnet.downstream.motion.grasp_point`: the
midpoint of the two tips, which the jaws opening and closing do not move) stays within ``radius`` of the run's
median position for at least ``min_frames`` frames, and goes nowhere (:data:`DRIFT_SHARE`: a slow pass stays
within the radius too, but drifts across it). Where no radius is given it follows the trajectory's own noise
(:func:`auto_radius`): a tremor moves a held tip by a fraction of a millimetre, but stereo depth noise grows with
the tips' distance. A few frames without tips (``max_missing`` in a row) do not end a run. The runs are decided on
a running median of ``SMOOTHING_FRAMES`` frames, so that one frame whose tips went astray does not cut a touch in
two, and pieces of a run that meet with their medians within ``radius`` are one touch (the grasp point steps in
mid-hold where a hidden tip is put back or lost). The touch's position is the median of its frames' own points,
and its spread the median distance of those points from it. The motion slows down before it stops, so a run may
begin a few frames before the instrument comes to rest; the median keeps the position where it rested.

:func:`touch_rows` lays them out as the point pairs ``tooltipnet register`` reads: the source columns hold each
touch, the target columns the other image's points, taken in the order of the touches from a file of them
(:func:`read_target_points`), or left empty for the user to fill in.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from tooltipnet.downstream.motion import grasp_point
from tooltipnet.errors import InputError

#: Frames of the running median that decides the runs.
SMOOTHING_FRAMES = 5
#: The least radius by the trajectory's unit: how far a held grasp point may wander with tremor alone.
MIN_RADIUS = {"mm": 1.0, "px": 2.0}
#: The radius where none is given: ``NOISE_RADII`` times the trajectory's own noise (:func:`noise_level`), at least
#: ``MIN_RADIUS``. A detector's noise differs from one video to the next (stereo depth: with the tips' distance).
NOISE_RADII = 1.5
#: The shortest hold: 0.5 s at 30 fps.
DEFAULT_MIN_FRAMES = 15
DEFAULT_MAX_MISSING = 2
#: A hold goes nowhere: the median of its last third lies within this share of the radius of its first third's.
#: A slow pass that stays within the radius drifts across it (seed 5 of ``benchmarks/bench_touches.py``: with 1 px
#: of noise per view, 0.58 -> 0.08 other touches per sequence; the bundled model's holds all kept).
DRIFT_SHARE = 1.0
#: Runs this short are kept as pieces of a hold, which may be joined into one (:func:`find_touches`).
MIN_PIECE_FRAMES = 3


@dataclass(frozen=True)
class Touch:
    """One hold: frame numbers ``first`` to ``last``; ``position`` (D,) the median grasp point, ``spread`` the
    median distance of the run's points from it; ``frames`` the frames with tips in it, ``inferred`` how many of
    them hold a tip put back by ``--fill-hidden``."""

    first: int
    last: int
    position: np.ndarray
    spread: float
    frames: int
    inferred: int = 0

    @property
    def middle(self) -> float:
        return (self.first + self.last) / 2


def noise_level(points: np.ndarray) -> float:
    """A robust estimate of the frame-to-frame noise of positions ``(F, D)``: per axis, 1.4826 times the median
    absolute deviation of the second differences, over sqrt(6) (the second difference of white noise of sigma has
    sigma sqrt(6); smooth motion adds little to it at video rates); the norm over the axes. NaN without 3 frames."""
    points = np.asarray(points, dtype=np.float64)
    second = points[:-2] - 2 * points[1:-1] + points[2:]
    second = second[np.isfinite(second).all(axis=1)]
    if not len(second):
        return float("nan")
    mad = np.median(np.abs(second - np.median(second, axis=0)), axis=0)
    return float(np.linalg.norm(1.4826 * mad / np.sqrt(6)))


def auto_radius(tips: np.ndarray, unit: str) -> float:
    """The radius for ``tips`` (F, 2, D) where none is given: :data:`NOISE_RADII` times :func:`noise_level` of the
    grasp point, at least :data:`MIN_RADIUS` of ``unit``."""
    if unit not in MIN_RADIUS:
        raise InputError(f"touches: unit {unit!r} has no default radius; give one")
    noise = noise_level(grasp_point(np.asarray(tips, dtype=np.float64)))
    return max(MIN_RADIUS[unit], NOISE_RADII * noise) if np.isfinite(noise) else MIN_RADIUS[unit]


def _running_median(points: np.ndarray, window: int) -> np.ndarray:
    half = window // 2
    out = np.full_like(points, np.nan)
    for k in range(len(points)):
        near = points[max(0, k - half):k + half + 1]
        near = near[np.isfinite(near).all(axis=1)]
        if len(near) and np.isfinite(points[k]).all():
            out[k] = np.median(near, axis=0)
    return out


def find_touches(frames: Sequence[int], tips: np.ndarray, radius: float, min_frames: int = DEFAULT_MIN_FRAMES,
                 max_missing: int = DEFAULT_MAX_MISSING, inferred: np.ndarray | None = None) -> list[Touch]:
    """The touches (module docstring) of one instrument: ``frames`` (F,) increasing frame numbers, ``tips``
    (F, 2, D) (NaN where a tip is missing), ``inferred`` (F,) bool, frames with a put-back tip."""
    frames = np.asarray(frames, dtype=np.int64)
    tips = np.asarray(tips, dtype=np.float64)
    if tips.ndim != 3 or tips.shape[1] != 2 or tips.shape[0] != len(frames):
        raise InputError(f"tips must be (F, 2, D) for {len(frames)} frames, got {tips.shape}")
    if len(frames) > 1 and (np.diff(frames) <= 0).any():
        raise InputError("frames must increase")
    if not radius > 0 or min_frames < 2 or max_missing < 0:
        raise InputError(f"touches: radius must be > 0, min_frames >= 2 and max_missing >= 0, got {radius}, "
                         f"{min_frames}, {max_missing}")
    points = grasp_point(tips)
    smooth = _running_median(points, SMOOTHING_FRAMES)
    present = np.isfinite(smooth).all(axis=1)
    spans: list[list[int]] = []  # [first, last] indices of each piece of MIN_PIECE_FRAMES or more
    i = 0
    while i < len(frames):
        if not present[i]:
            i += 1
            continue
        members = [i]
        end = i
        for j in range(i + 1, len(frames)):
            if frames[j] - frames[end] > max_missing + 1:
                break  # too many frames without tips since the run's last point
            if not present[j]:
                continue
            held = smooth[members + [j]]
            if np.linalg.norm(held - np.median(held, axis=0), axis=1).max() > radius:
                break
            members.append(j)
            end = j
        if frames[end] - frames[i] + 1 >= MIN_PIECE_FRAMES:
            spans.append([i, end])
            i = end + 1
        else:
            i += 1
    # A hold whose grasp point stepped by more than the radius (a tip put back, or lost, in mid-hold; maybe more
    # than once) is found in pieces that meet: one touch, where each piece lies within the radius of the touch so
    # far (not of the piece before, or slow motion would chain into one long touch).
    merged: list[list[int]] = []
    for span in spans:
        if merged and frames[span[0]] - frames[merged[-1][1]] <= max_missing + 1 and np.linalg.norm(
                _median_point(points, *span) - _median_point(points, *merged[-1])) <= radius:
            merged[-1][1] = span[1]
        else:
            merged.append(span)
    touches = []
    for first, last in merged:
        if frames[last] - frames[first] + 1 < min_frames:
            continue
        own = points[first:last + 1]
        own = own[np.isfinite(own).all(axis=1)]
        third = max(len(own) // 3, 1)
        if np.linalg.norm(np.median(own[-third:], axis=0) - np.median(own[:third], axis=0)) > DRIFT_SHARE * radius:
            continue  # a slow pass, not a hold
        position = np.median(own, axis=0)
        flagged = int(np.asarray(inferred)[first:last + 1].sum()) if inferred is not None else 0
        touches.append(Touch(int(frames[first]), int(frames[last]), position,
                             float(np.median(np.linalg.norm(own - position, axis=1))), len(own), flagged))
    return touches


def _median_point(points: np.ndarray, first: int, last: int) -> np.ndarray:
    own = points[first:last + 1]
    return np.median(own[np.isfinite(own).all(axis=1)], axis=0)


def read_target_points(path: str | Path) -> np.ndarray:
    """The other image's points, one per touch in touch order: a CSV with columns ``x, y, z`` (or ``target_x,
    target_y, target_z``) -> (N, 3)."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in reader.fieldnames or []]
            rows = list(reader)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    for names in (("x", "y", "z"), ("target_x", "target_y", "target_z")):
        if set(names) <= set(header):
            break
    else:
        raise InputError(f"{path}: needs the columns x, y, z (or target_x, target_y, target_z), has {header}")
    points = []
    for line, row in enumerate(rows, start=2):
        try:
            points.append([float(row[n]) for n in names])
        except (TypeError, ValueError):
            raise InputError(f"{path}, line {line}: {[row.get(n) for n in names]} are not three numbers") from None
    if not points:
        raise InputError(f"{path}: holds no points")
    return np.asarray(points)


def touch_order(touches_by_instrument: dict[int, list[Touch]]) -> list[tuple[int, Touch]]:
    """``(instrument, touch)`` in the order the touches are numbered and paired with targets: by instrument, then
    in time."""
    return [(instrument, t) for instrument in sorted(touches_by_instrument) for t in touches_by_instrument[instrument]]


def touch_rows(touches_by_instrument: dict[int, list[Touch]], unit: str, targets: np.ndarray | None = None
               ) -> tuple[list[str], list[dict]]:
    """Columns and rows of ``touches.csv``, in :func:`touch_order`. For 3D touches the position columns are
    ``tooltipnet register``'s ``source_x..z`` and the ``target_x..z`` columns hold ``targets`` (N, 3) in touch
    order, or are left empty."""
    touches = touch_order(touches_by_instrument)
    if targets is not None and len(targets) != len(touches):
        raise InputError(f"{len(targets)} target points for {len(touches)} touches found; they pair up in order, so "
                         f"the counts must match (see the touches listed, and --radius / --min-frames)")
    dims = touches[0][1].position.shape[0] if touches else (3 if unit == "mm" else 2)
    if dims == 3:
        position = ["source_x", "source_y", "source_z"]
        columns = ["id", "instrument", "first_frame", "last_frame", "frames", *position, "target_x", "target_y",
                   "target_z", f"spread_{unit}", "inferred_frames"]
    else:
        position = [f"x_{unit}", f"y_{unit}"]
        columns = ["id", "instrument", "first_frame", "last_frame", "frames", *position, f"spread_{unit}",
                   "inferred_frames"]
    rows = []
    for k, (instrument, t) in enumerate(touches):
        row = {"id": f"touch{k + 1}", "instrument": instrument, "first_frame": t.first, "last_frame": t.last,
               "frames": t.frames, **{c: f"{v:.4f}" for c, v in zip(position, t.position)},
               f"spread_{unit}": f"{t.spread:.4f}", "inferred_frames": t.inferred}
        if dims == 3:
            row.update({c: "" if targets is None else f"{v:.4f}"
                        for c, v in zip(("target_x", "target_y", "target_z"),
                                        targets[k] if targets is not None else (0, 0, 0))})
        rows.append(row)
    return columns, rows


def touches_csv(columns: list[str], rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def plot_touches(path: str | Path, tracks: Sequence, touches_by_instrument: dict[int, list[Touch]],
                 radii: dict[int, float]) -> None:
    """Two panels: the grasp point's speed against the frame (of its running median, which decides the holds, and
    faint, of the raw points) with each touch shaded and numbered, and its path
    (the first two axes) with each touch's position numbered and circled at its instrument's radius. ``tracks``:
    :class:`tooltipnet.downstream.motion.TipTrack` list."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tooltipnet.downstream.motion import step_speeds
    from tooltipnet.io.atomic import atomic_path

    fig, (ax_speed, ax_path) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1.6, 1]})
    unit = tracks[0].length_unit if tracks else "px"
    number = 0
    for track in tracks:
        grasp = grasp_point(track.tips)
        raw = ax_speed.plot(track.frames, step_speeds(track.frames, grasp), lw=0.6, alpha=0.35)[0]
        line, = ax_speed.plot(track.frames, step_speeds(track.frames, _running_median(grasp, SMOOTHING_FRAMES)),
                              lw=1.2, color=raw.get_color(), label=f"instrument {track.instrument}")
        ax_path.plot(grasp[:, 0], grasp[:, 1], lw=0.8, color=line.get_color())
        for touch in touches_by_instrument.get(track.instrument, []):
            number += 1
            ax_speed.axvspan(touch.first - 0.5, touch.last + 0.5, color=line.get_color(), alpha=0.15, lw=0)
            ax_speed.annotate(str(number), (touch.middle, 1.0), xycoords=("data", "axes fraction"), ha="center",
                              va="top", fontsize=8)
            ax_path.add_patch(plt.Circle(touch.position[:2], radii[track.instrument], fill=False,
                                         color=line.get_color()))
            ax_path.annotate(str(number), touch.position[:2], ha="center", va="center", fontsize=8)
    ax_speed.set_xlabel("frame")
    ax_speed.set_ylabel(f"grasp point speed ({unit}/frame)")
    ax_speed.set_title(f"{number} touches (shaded); speed of the {SMOOTHING_FRAMES}-frame running median, faint: raw",
                       fontsize=10)
    if len(tracks) > 1:
        ax_speed.legend(loc="upper left", fontsize=8)
    ax_path.set_xlabel(f"x ({unit})")
    ax_path.set_ylabel(f"y ({unit})")
    ax_path.set_aspect("equal", adjustable="datalim")
    if unit == "px":
        ax_path.invert_yaxis()  # image rows grow downwards
    ax_path.set_title(f"path; circles: touches, radius {', '.join(f'{r:.2f}' for r in radii.values())} {unit}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
