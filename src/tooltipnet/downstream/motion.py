"""Motion metrics of tip trajectories, as surgical skill assessment uses them.

Skill studies score an instrument's motion by how far it travels, how fast, how smoothly, how much it idles and how
much room it takes (the path length, speed and jerk measures of the JIGSAWS and dVSS literature). This module
computes them from what ``tooltipnet track`` writes (tips in pixels) or ``tooltipnet triangulate`` writes (tips in
millimetres).

The point measured is the instrument's grasp point, the midpoint of its two jaw tips: it moves as the instrument
moves, and the jaws opening and closing about it do not add to its path. The jaw opening (the distance between the
tips) is reported beside it.

Frames without tips are gaps, and nothing is bridged across them. The path, speeds and jerk come from unbroken runs
of frames, so the motion that the camera did not see is not counted. ``coverage`` says how much that left out.

Smoothness is measured twice, because a detector's noise weighs on the two measures differently:

* ``log_dimensionless_jerk``: the log dimensionless jerk of the speed profile (Balasubramanian et al., 2015;
  -ln(T^3 / v_peak^2 * integral |d^2v/dt^2|^2 dt), per run, weighted by the run's duration). Higher (less
  negative) is smoother. It takes the third derivative of position, so a trajectory that is not smoothed first
  (``track --smoothing none``) reads as far less smooth than it moved.
* ``spectral_arc_length``: SPARC, the arc length of the speed profile's normalised Fourier magnitude spectrum up to
  an adaptive cut-off (Balasubramanian et al., 2015; 10 Hz at most, where the spectrum falls below 0.05 of its
  peak). Higher (less negative) is smoother, and it is less sensitive to noise than jerk.

Units follow the input: ``px`` or ``mm`` for lengths, seconds where the frame rate is known, else frames.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from tooltipnet.errors import InputError

#: A run shorter than this many frames gives no smoothness figure: too short to have a speed profile.
MIN_RUN_FRAMES = 10
#: A step counts as idle when the grasp point moves slower than this share of its 95th-percentile speed.
IDLE_FRACTION = 0.1
#: SPARC's cut-off: the highest frequency considered (Hz), and the spectrum's share of its peak below which it ends.
SPARC_MAX_HZ = 10.0
SPARC_AMPLITUDE = 0.05


@dataclass(frozen=True)
class MotionMetrics:
    """The motion of one instrument. Lengths in ``length_unit``, times in ``time_unit``; NaN where undefined
    (fewer than two frames with tips; no run long enough for smoothness; too few points for a workspace)."""

    instrument: int
    length_unit: str
    time_unit: str
    frames: int
    coverage: float
    duration: float
    path_length: float
    mean_speed: float
    speed_p95: float
    idle_share: float
    log_dimensionless_jerk: float
    spectral_arc_length: float
    opening_mean: float
    opening_p5: float
    opening_p95: float
    workspace: float  # convex hull area (2-D, unit^2) or volume (3-D, unit^3) of the grasp point's positions
    #: Share of the frames with tips where a tip was put back from the frames around (``--fill-hidden`` of
    #: ``track`` or ``triangulate``);
    #: NaN where the source does not say.
    inferred_share: float = float("nan")

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}


def unbroken_runs(frames: np.ndarray, present: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive frame numbers (steps of 1) whose every frame is ``present``."""
    runs, start = [], None
    for k in range(len(frames) + 1):
        inside = k < len(frames) and present[k] and (start is None or frames[k] == frames[k - 1] + 1)
        if start is not None and not inside:
            runs.append(np.arange(start, k))
            start = None
        if start is None and k < len(frames) and present[k]:
            start = k
    return runs


def grasp_point(tips: np.ndarray) -> np.ndarray:
    """(F, D): the midpoint of each frame's two tips ``(F, 2, D)``, the point the motion metrics follow."""
    return tips.mean(axis=1)


def jaw_opening(tips: np.ndarray) -> np.ndarray:
    """(F,): the distance between each frame's two tips."""
    return np.linalg.norm(tips[:, 0] - tips[:, 1], axis=1)


def speed_profile(points: np.ndarray, dt: float) -> np.ndarray:
    """(N,): the speed along one unbroken run of positions ``(N, D)`` sampled every ``dt``."""
    return np.linalg.norm(np.gradient(points, dt, axis=0), axis=1)


def log_dimensionless_jerk(speed: np.ndarray, dt: float) -> float:
    """LDLJ of one speed profile sampled every ``dt`` (:func:`speed_profile`)."""
    peak = speed.max()
    if len(speed) < 5 or peak <= 0:
        return float("nan")
    second = np.gradient(np.gradient(speed, dt), dt)
    duration = dt * (len(speed) - 1)
    integral = np.trapezoid(second ** 2, dx=dt)
    return float(-np.log(duration ** 3 / peak ** 2 * integral)) if integral > 0 else float("nan")


def spectral_arc_length(speed: np.ndarray, fs: float, max_hz: float = SPARC_MAX_HZ,
                        amplitude: float = SPARC_AMPLITUDE, padding: int = 4) -> float:
    """SPARC of a speed profile sampled at ``fs`` Hz."""
    if len(speed) < 4 or not np.any(speed > 0):
        return float("nan")
    n = int(2 ** (np.ceil(np.log2(len(speed))) + padding))
    freq = np.arange(n) * fs / n
    magnitude = np.abs(np.fft.fft(speed, n))
    magnitude = magnitude / magnitude.max()
    keep = freq <= max_hz
    freq, magnitude = freq[keep], magnitude[keep]
    above = np.flatnonzero(magnitude >= amplitude)
    freq, magnitude = freq[: above[-1] + 1], magnitude[: above[-1] + 1]
    if len(freq) < 2:
        return float("nan")
    steps = np.diff(freq) / (freq[-1] - freq[0])
    return float(-np.sum(np.sqrt(steps ** 2 + np.diff(magnitude) ** 2)))


def _workspace(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    if len(points) <= points.shape[1]:
        return float("nan")
    try:
        return float(ConvexHull(points).volume)  # in 2-D, scipy's "volume" is the area
    except QhullError:  # all on a line (or a plane, in 3-D)
        return 0.0


def motion_metrics(frames: Sequence[int], tips: np.ndarray, fps: float | None = None, instrument: int = 1,
                   length_unit: str = "px", inferred: np.ndarray | None = None) -> MotionMetrics:
    """The metrics of one instrument: ``frames`` (F,) strictly increasing frame numbers, ``tips`` (F, 2, D) its
    two tips (D = 2 pixels, or 3 for triangulated points), NaN where there is none; ``fps`` makes times seconds;
    ``inferred`` (F,) bool: frames where a tip was put back rather than seen (only counted, as
    ``inferred_share``)."""
    frames = np.asarray(frames, dtype=np.int64)
    tips = np.asarray(tips, dtype=np.float64)
    if tips.ndim != 3 or tips.shape[1] != 2 or tips.shape[2] not in (2, 3) or len(tips) != len(frames):
        raise InputError(f"motion: tips must be (F, 2, 2) or (F, 2, 3) for F = {len(frames)} frames, got {tips.shape}")
    if len(frames) > 1 and np.any(np.diff(frames) <= 0):
        raise InputError("motion: frame numbers must increase")
    if fps is not None and not fps > 0:
        raise InputError(f"motion: fps must be positive, got {fps}")
    dt = 1.0 / fps if fps else 1.0
    present = np.isfinite(tips).all(axis=(1, 2))
    grasp = grasp_point(tips)
    opening = jaw_opening(tips)
    runs = [r for r in unbroken_runs(frames, present) if len(r) >= 2]
    steps = np.concatenate([np.linalg.norm(np.diff(grasp[r], axis=0), axis=1) for r in runs]) if runs else np.zeros(0)
    moving_time = dt * len(steps)
    speeds = steps / dt
    p95 = float(np.percentile(speeds, 95)) if len(speeds) else float("nan")
    smooth_runs = [r for r in runs if len(r) >= MIN_RUN_FRAMES]
    weights = np.array([len(r) - 1 for r in smooth_runs], float)

    def weighted(values: list[float]) -> float:
        values_arr = np.array(values)
        ok = np.isfinite(values_arr)
        return float(np.average(values_arr[ok], weights=weights[ok])) if ok.any() else float("nan")

    profiles = [speed_profile(grasp[r], dt) for r in smooth_runs]
    ldlj = weighted([log_dimensionless_jerk(speed, dt) for speed in profiles])
    sparc = weighted([spectral_arc_length(speed, 1.0 / dt) for speed in profiles])
    seen = opening[present]
    nan = float("nan")
    return MotionMetrics(
        instrument=int(instrument), length_unit=length_unit, time_unit="s" if fps else "frame",
        frames=int(len(frames)), coverage=float(present.mean()) if len(frames) else nan,
        duration=float(dt * (frames[-1] - frames[0])) if len(frames) else nan,
        path_length=float(steps.sum()) if runs else nan,
        mean_speed=float(steps.sum() / moving_time) if moving_time else nan,
        speed_p95=p95, idle_share=float(np.mean(speeds < IDLE_FRACTION * p95)) if len(speeds) else nan,
        log_dimensionless_jerk=ldlj, spectral_arc_length=sparc,
        opening_mean=float(seen.mean()) if len(seen) else nan,
        opening_p5=float(np.percentile(seen, 5)) if len(seen) else nan,
        opening_p95=float(np.percentile(seen, 95)) if len(seen) else nan,
        workspace=_workspace(grasp[present]),
        inferred_share=(float(np.asarray(inferred, bool)[present].mean()) if inferred is not None and present.any()
                        else nan),
    )


@dataclass
class TipTrack:
    """Tips of one instrument as read from a CSV: ``frames`` (F,), ``tips`` (F, 2, D); ``inferred`` (F,) bool,
    frames with a tip put back by ``track`` or ``triangulate --fill-hidden``, where the CSV has the column
    (else None)."""

    instrument: int
    frames: np.ndarray
    tips: np.ndarray
    length_unit: str
    inferred: np.ndarray | None = None

    def without_inferred(self) -> "TipTrack":
        """The same track with the frames holding a put-back tip emptied (gaps, as frames without tips)."""
        if self.inferred is None:
            return self
        tips = self.tips.copy()
        tips[self.inferred] = np.nan
        return TipTrack(self.instrument, self.frames, tips, self.length_unit, np.zeros_like(self.inferred))


def read_tip_tracks(path: str | Path) -> list[TipTrack]:
    """Tracks from ``tooltipnet track``'s ``trajectory.csv`` (instrument, frame, tip, x, y) or ``tooltipnet
    triangulate``'s CSV (frame, tip, x_mm, y_mm, z_mm; frames named by file, ordered by the number in the name)."""
    from tooltipnet.io.keypoints import frame_number

    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    columns = set(rows[0]) if rows else set()
    if {"x_mm", "y_mm", "z_mm"} <= columns:
        axes, unit = ("x_mm", "y_mm", "z_mm"), "mm"
    elif {"x", "y"} <= columns:
        axes, unit = ("x", "y"), "px"
    else:
        raise InputError(f"{path}: neither a track trajectory.csv (x, y) nor a triangulate CSV (x_mm, y_mm, z_mm)"
                         + ("" if rows else ": it holds no rows"))
    if not {"frame", "tip"} <= columns:
        raise InputError(f"{path}: needs the columns frame and tip")
    by_instrument: dict[int, dict[int, np.ndarray]] = {}
    inferred: dict[int, set[int]] = {}  # instrument -> frames with a put-back tip
    has_inferred = "inferred" in columns
    for line, row in enumerate(rows, start=2):
        try:
            instrument = int(row.get("instrument") or 1)
            raw = row["frame"]
            frame = int(raw) if raw.strip().lstrip("-").isdigit() else frame_number(raw)
            tip = int(row["tip"])
            point = [float(row[a]) if row[a] not in ("", None) else np.nan for a in axes]
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path}, line {line}: {exc}") from None
        if frame is None:
            raise InputError(f"{path}, line {line}: frame {row['frame']!r} holds no number to order it by")
        if tip not in (1, 2):
            raise InputError(f"{path}, line {line}: tip must be 1 or 2, got {tip}")
        frames = by_instrument.setdefault(instrument, {})
        frames.setdefault(frame, np.full((2, len(axes)), np.nan))[tip - 1] = point
        if has_inferred and (row["inferred"] or "0").strip() not in ("0", ""):
            inferred.setdefault(instrument, set()).add(frame)
    tracks = []
    for instrument in sorted(by_instrument):
        numbers = sorted(by_instrument[instrument])
        flagged = inferred.get(instrument, set())
        tracks.append(TipTrack(instrument, np.array(numbers), np.stack([by_instrument[instrument][n] for n in numbers]),
                               unit, np.array([n in flagged for n in numbers]) if has_inferred else None))
    return tracks


def step_speeds(frames: np.ndarray, points: np.ndarray, fps: float | None = None) -> np.ndarray:
    """(F,): the distance ``points`` (F, D) moved since the frame before, per second with ``fps`` else per frame;
    NaN where the frame before is not the previous frame number or has no point (the plots' speed line)."""
    speed = np.full(len(frames), np.nan)
    consecutive = np.diff(frames) == 1
    step = np.linalg.norm(np.diff(points, axis=0), axis=1) * (fps or 1.0)
    speed[1:][consecutive] = step[consecutive]
    return speed


def plot_motion(path: str | Path, tracks: Sequence[TipTrack], fps: float | None = None) -> None:
    """Speed of the grasp point and jaw opening against time, one line per instrument; rings on the opening mark
    the frames whose tip ``track --fill-hidden`` put back."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tooltipnet.io.atomic import atomic_path

    fig, (ax_speed, ax_open) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    time_unit = "s" if fps else "frame"
    for track in tracks:
        t = track.frames / fps if fps else track.frames.astype(float)
        speed = step_speeds(track.frames, grasp_point(track.tips), fps)
        ax_speed.plot(t, speed, label=f"instrument {track.instrument}")
        opening = jaw_opening(track.tips)
        line, = ax_open.plot(t, opening)
        if track.inferred is not None and track.inferred.any():
            put_back = track.inferred
            ax_open.plot(t[put_back], opening[put_back], "o", ms=3, mfc="none",
                         color=line.get_color(), label=f"instrument {track.instrument}: a tip put back")
    unit = tracks[0].length_unit if tracks else "px"
    ax_speed.set_ylabel(f"grasp point speed ({unit}/{time_unit})")
    ax_open.set_ylabel(f"jaw opening ({unit})")
    ax_open.set_xlabel(f"time ({time_unit})")
    ax_speed.legend(loc="upper right")
    if ax_open.get_legend_handles_labels()[0]:
        ax_open.legend(loc="best", fontsize=8)
    ax_speed.set_title("the grasp point (midpoint of the two tips); breaks: frames without tips")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


__all__ = ("MIN_RUN_FRAMES", "IDLE_FRACTION", "MotionMetrics", "unbroken_runs", "grasp_point", "jaw_opening",
           "speed_profile", "log_dimensionless_jerk", "spectral_arc_length", "motion_metrics", "TipTrack",
           "read_tip_tracks", "step_speeds", "plot_motion")
