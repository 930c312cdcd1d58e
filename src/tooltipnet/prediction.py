"""What every tip detector returns (the SVD baseline, ToolTipNet, and the per-instrument wrappers)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Status words, so that a "no tip" answer always says why.
OK = "ok"
NO_GRIPPER = "no_gripper"
NO_WRIST = "no_wrist"
TIPS_OUTSIDE = "tips_outside"
LOW_CONFIDENCE = "low_confidence"
INSEPARABLE = "instruments_inseparable"
SHAFT_ONLY = "shaft_only"
UNREADABLE = "unreadable"  # a frame of a sequence whose mask file could not be read (tooltipnet track)


@dataclass
class TipPrediction:
    """Two tips ``(2, 2)`` in the pixels of the input mask (project convention), NaN rows where there is no answer;
    ``confidence`` ``(2,)`` in [0, 1] (NaN where the method has none); ``status`` one of the words above."""

    tips: np.ndarray
    confidence: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    status: str = OK
    instance_id: int = 0

    def __post_init__(self) -> None:
        self.tips = np.asarray(self.tips, dtype=np.float64).reshape(2, 2)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(2)

    @property
    def answered(self) -> bool:
        return bool(np.isfinite(self.tips).all())

    @classmethod
    def no_answer(cls, status: str, instance_id: int = 0) -> "TipPrediction":
        return cls(np.full((2, 2), np.nan), np.zeros(2), status, instance_id)
