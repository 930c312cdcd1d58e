"""A jaw hidden for a while in a video: put its tip back from the frames around it.

Where one jaw hides behind the other or behind the wrist, a single-frame detector sees one tip and hands it back
twice: both tips on the visible one ("collapsed"; ToolTipNet does this on most of its misses, docs/bench-model.md,
"Session 9"). In a video the frames before and after still show both jaws. The hidden jaw's tip is then placed
at the visible tip plus the opening vector (hidden tip minus visible tip) of those frames: held from the one
frame next to the run, or interpolated between the frames on both sides. The interpolation goes at the pace of the
visible jaw's path (``pace="path"``): a hidden jaw does not drift while the instrument holds still, as when its tip
is pressed on tissue (``benchmarks/bench_touches.py``); ``pace="frames"`` interpolates by frame number.

A collapse is told from jaws that really shut by two tests, each with a parameter:

* the answer before (or after) it had the tips at least ``jump_px`` apart, at most ``max_gap`` frame numbers
  away: jaws that close pass through small openings on the way;
* the collapsed point lies on one of that frame's tips (within ``near_share`` of the opening): a pair of jaws
  that shuts meets near the middle (0.5 of the opening from each tip), a hidden jaw leaves the visible one where
  it was.

Inside a run the two jaws are carried from frame to frame: a detector may put the collapsed point on one jaw,
then on the other, and the point is taken for whichever jaw it lies nearer. ``causal=True`` (online tracking) uses
the frames before a run only.

Every filled tip is flagged and carries a confidence of its own, the chance that it lies within 10 px of the true
tip, which falls as the visible jaw moves away from the frame the opening was carried from
(:func:`fill_confidence`). ``max_anchor_distance`` leaves frames too far from such a frame as the detector gave them.

Shapes: F frames, 2 tips, 2 pixel coordinates (project convention); NaN = no answer. Nothing is filled for a
frame without an answer, and every filled tip is flagged, so a user can keep or drop it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from tooltipnet.downstream.motion import jaw_opening
from tooltipnet.downstream.tracking import check_frame_order
from tooltipnet.errors import InputError
from tooltipnet.eval.calibration import logistic

#: A frame's two tips closer than this (px) are one answer given for both jaws.
COLLAPSE_PX = 3.0
#: The frame next to a collapse must have had its tips at least this far apart (px).
JUMP_PX = 15.0
#: The collapsed point must lie within this share of that frame's opening from one of its tips. On 34 collapse
#: edges of the bundled model in 20 simulated sequences (``benchmarks/bench_hidden_tips.py --seed 5``) the share
#: was 0.05-0.30 for 30 of them; jaws shutting symmetrically meet at 0.5.
NEAR_SHARE = 0.35
#: Inside a run, a collapsed point farther than this share of the opening from both carried jaws lies on
#: neither, and its frame is left as it is (on those sequences 0.6 filled 216 frames and fixed 97, 1.0 filled
#: 259 and fixed 108, no limit 263 and 108 with a larger RMSE).
WALK_SHARE = 1.0
#: At most this many frame numbers between the collapse and the frame whose opening is carried over.
MAX_GAP = 3
#: Between two anchors the opening changes at the pace the visible jaw moves; where it moves less than this (px)
#: from one anchor to the other, at the pace of the frames.
PATH_MIN_PX = 1.0
#: A frame farther than this many frame numbers from every anchor is not filled (None: no limit). No limit by
#: default: on 60 simulated sequences (seeds 5-7) the filled frames were hits more often than the same frames
#: unfilled at every distance (10-19 frames away: 0.19 against 0.06), though not in every seed (seed 6: 0.00
#: against 0.35; docs/bench-downstream.md, "A confidence for filled tips").
MAX_ANCHOR_DISTANCE: int | None = None
#: A filled tip's chance of lying within 10 px of the true tip: ``1 / (1 + exp(-(a path + b)))``, with ``path`` the
#: pixels the visible jaw moved from the frame whose opening was carried over. Fitted by ``python
#: benchmarks/bench_hidden_tips.py --seed 5 6 7 --fit-out FILE`` on the bundled model's 547 filled tips at 30 fps;
#: fitted on two seeds and scored on the third, the path beat the frame count (mean Brier 0.179 against 0.193; a
#: constant, 0.243).
FILL_CONFIDENCE_LOGISTIC = (-0.0406, 1.3101)


@dataclass
class HiddenTipFill:
    """``tips`` (F, 2, 2): the detections with each collapsed frame's second tip put back (tip 0 the visible one,
    tip 1 the filled one there; elsewhere as given); ``inferred`` (F, 2) bool: True for a filled tip;
    ``anchor_distance`` (F,): frame numbers to the nearest frame whose opening was carried over, and
    ``anchor_path`` (F,): how far (px) the visible jaw moved from there, the nearer anchor by that path (both NaN
    where nothing was filled); ``confidence`` (F,): the filled tip's chance of lying within 10 px of the true one
    (:func:`fill_confidence`; NaN where nothing was filled)."""

    tips: np.ndarray
    inferred: np.ndarray
    anchor_distance: np.ndarray
    anchor_path: np.ndarray
    confidence: np.ndarray

    @property
    def filled_frames(self) -> int:
        return int(self.inferred.any(axis=1).sum())


def fill_confidence(anchor_path: np.ndarray) -> np.ndarray:
    """(F,) the chance that each filled tip lies within 10 px of the true one (:data:`FILL_CONFIDENCE_LOGISTIC`),
    from :class:`HiddenTipFill`'s ``anchor_path`` (px); NaN where it is NaN (nothing filled)."""
    a, b = FILL_CONFIDENCE_LOGISTIC
    return logistic(a * np.asarray(anchor_path, float) + b)


def collapsed(tips: np.ndarray, collapse_px: float = COLLAPSE_PX) -> np.ndarray:
    """(F,) bool: frames answered with both tips within ``collapse_px`` of each other (NaN compares False)."""
    return jaw_opening(np.asarray(tips, np.float64)) < collapse_px


def frame_numbers(names: Sequence[str]) -> np.ndarray:
    """Frame numbers for frames named by file (``left_0012`` -> 12): the last number in each name where every name
    has one and they increase, else the positions 0, 1, 2, ... (the frames taken as consecutive)."""
    from tooltipnet.io.keypoints import frame_number

    numbers = [frame_number(str(n)) for n in names]
    if all(n is not None for n in numbers) and (len(numbers) < 2 or bool(np.all(np.diff(numbers) > 0))):
        return np.asarray(numbers, np.int64)
    return np.arange(len(names))


def _on_a_tip(tips_anchor: np.ndarray, point: np.ndarray, near_share: float) -> bool:
    """Whether ``point`` lies within ``near_share`` of the opening from one of an anchor frame's tips (2, 2)."""
    opening = float(np.linalg.norm(tips_anchor[0] - tips_anchor[1]))
    return float(np.linalg.norm(tips_anchor - point, axis=1).min()) <= near_share * opening


def fill_hidden_tips(frames: Sequence[int], tips: np.ndarray, collapse_px: float = COLLAPSE_PX,
                     jump_px: float = JUMP_PX, near_share: float = NEAR_SHARE, max_gap: int = MAX_GAP,
                     causal: bool = False, pace: str = "path",
                     max_anchor_distance: int | None = MAX_ANCHOR_DISTANCE) -> HiddenTipFill:
    """Put back the second tip of collapsed frames from the frames around them (module docstring).

    ``frames`` (F,) strictly increasing frame numbers; ``tips`` (F, 2, 2). A run of collapsed frames is the
    answered frames between two answered frames that are not collapsed; frames without an answer inside it are
    skipped, not filled. ``pace``: ``path`` or ``frames`` (module docstring). ``max_anchor_distance``: a frame
    farther than this many frame numbers from every anchor is left as the detector gave it (None: no limit).
    """
    if pace not in ("path", "frames"):
        raise InputError(f"pace {pace!r}: choose path or frames")
    frames = check_frame_order(frames)
    tips = np.asarray(tips, np.float64)
    if tips.shape != (len(frames), 2, 2):
        raise InputError(f"tips must have shape ({len(frames)}, 2, 2) for {len(frames)} frames, got {tips.shape}")
    if max_anchor_distance is not None and max_anchor_distance < 1:
        raise InputError(f"max_anchor_distance must be at least 1 frame, not {max_anchor_distance}")
    out = tips.copy()
    inferred = np.zeros(tips.shape[:2], bool)
    anchor_distance = np.full(len(tips), np.nan)
    anchor_path = np.full(len(tips), np.nan)
    answered = np.flatnonzero(np.isfinite(tips).all(axis=(1, 2)))
    opening = jaw_opening(tips)
    is_collapsed = opening < collapse_px

    i = 0
    while i < len(answered):
        if not is_collapsed[answered[i]]:
            i += 1
            continue
        j = i
        while j + 1 < len(answered) and is_collapsed[answered[j + 1]]:
            j += 1
        run = answered[i:j + 1]
        before = answered[i - 1] if i > 0 else None
        after = answered[j + 1] if j + 1 < len(answered) and not causal else None
        i = j + 1
        anchors = [a for a, edge in ((before, run[0]), (after, run[-1]))
                   if a is not None and opening[a] >= jump_px and abs(frames[a] - frames[edge]) <= max_gap
                   and _on_a_tip(tips[a], tips[edge].mean(axis=0), near_share)]
        if not anchors:
            continue
        # The opening vector (jaw 1 minus jaw 0) of each anchor, the right one turned to agree with the left one:
        # within a run the jaws turn far less than half a turn.
        openings = [tips[a, 1] - tips[a, 0] for a in anchors]
        if len(anchors) == 2 and openings[0] @ openings[1] < 0:
            openings[1] = -openings[1]
        order = run if anchors[0] == before else run[::-1]
        if len(anchors) == 1:
            placed = _walk(tips, order, tips[anchors[0]], lambda k: openings[0])
        else:
            span = frames[anchors[1]] - frames[anchors[0]]
            by_frames = {k: (frames[k] - frames[anchors[0]]) / span for k in order}
            placed = _walk(tips, order, tips[anchors[0]], _blend(openings, by_frames))
            moved = np.cumsum([placed[k][2] if k in placed else 0.0 for k in order])
            total = moved[-1] + _last_step(tips, placed, anchors[1])
            # Paced by the visible jaw's own path: where the instrument holds still, so does the hidden jaw.
            if pace == "path" and total > PATH_MIN_PX:
                placed = _walk(tips, order, tips[anchors[0]], _blend(openings, dict(zip(order, moved / total))))
        path = np.cumsum([step for _, _, step in placed.values()])
        if len(anchors) == 2 and placed:
            path = np.minimum(path, path[-1] + _last_step(tips, placed, anchors[1]) - path)
        for (k, (visible, hidden, _)), moved_from_anchor in zip(placed.items(), path):
            gap = min(abs(frames[k] - frames[a]) for a in anchors)
            if max_anchor_distance is not None and gap > max_anchor_distance:
                continue
            out[k, 0], out[k, 1] = visible, hidden
            inferred[k, 1] = True
            anchor_distance[k] = gap
            anchor_path[k] = moved_from_anchor
    return HiddenTipFill(out, inferred, anchor_distance, anchor_path, fill_confidence(anchor_path))


def _blend(openings: list[np.ndarray], share: dict) -> "Callable[[int], np.ndarray]":
    """The opening at frame index k, ``share[k]`` of the way from the first anchor's opening to the second's."""
    return lambda k: (1.0 - share[k]) * openings[0] + share[k] * openings[1]


def _walk(tips: np.ndarray, order: np.ndarray, start: np.ndarray, opening_at) -> dict:
    """Walk a run's frames ``order`` away from an anchor whose tips are ``start`` (2, 2), carrying both jaws: the
    collapsed point is whichever jaw it lies on (a detector may put it on one jaw, then on the other), the other
    jaw sits the opening away. -> {frame index: (visible tip, hidden tip, how far the visible jaw moved since the
    frame before)}; a point on neither jaw is left out (left as the detector gave it)."""
    jaws = start.copy()
    placed = {}
    for k in order:
        offset = opening_at(k)
        point = tips[k].mean(axis=0)
        dist = np.linalg.norm(jaws - point, axis=1)
        if dist.min() > WALK_SHARE * float(np.linalg.norm(offset)):
            continue
        jaws = np.stack([point, point + offset]) if dist[0] <= dist[1] else np.stack([point - offset, point])
        visible = int(np.argmin(dist))
        placed[k] = (jaws[visible], jaws[1 - visible], float(dist.min()))
    return placed


def _last_step(tips: np.ndarray, placed: dict, anchor: int) -> float:
    """How far the visible jaw moves from the run's last placed frame to the far anchor's nearer tip."""
    if not placed:
        return 0.0
    last = placed[list(placed)[-1]][0]
    return float(np.linalg.norm(tips[anchor] - last, axis=1).min())
