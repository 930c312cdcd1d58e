"""Scoring frames that hold several instruments: each true instrument is matched to one the splitter (or an
instance map) found, and scored with the project's metrics (:mod:`tooltipnet.eval.metrics`).

Per true instrument the frame RMSE of its matched answer (best pairing of the two tips), NaN where it was not found
or not answered; the summary is :func:`tooltipnet.eval.metrics.summarize` over those, so accuracy counts every true
instrument and coverage is the share answered, as for one-instrument frames. Answers matched to no true
instrument are counted apart (``extra``): a speck taken for an instrument, or an instrument nobody labelled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from tooltipnet.eval.metrics import DEFAULT_THRESHOLD_PX, Summary, frame_rmse, summarize

#: Status of a true instrument that no instrument of the split was matched to.
NOT_FOUND = "not_found"


@dataclass
class InstrumentMatch:
    """One true instrument of a frame: ``true_index`` into the frame's true tips, the ``instance_id`` and
    ``status`` of the answer matched to it (``None`` and ``not_found`` if none) and that answer's ``rmse`` (NaN
    if no tips)."""

    frame: str
    true_index: int
    instance_id: int | None
    status: str
    rmse: float


@dataclass
class InstrumentEvaluation:
    """Every true instrument's match, the answered instruments matched to none (``extra``) and the summary."""

    matches: list[InstrumentMatch] = field(default_factory=list)
    extra: int = 0
    threshold_px: float = DEFAULT_THRESHOLD_PX

    @property
    def summary(self) -> Summary:
        return summarize(np.array([m.rmse for m in self.matches], np.float64), self.threshold_px)

    def add_frame(self, frame: str, results: Sequence, true_tips: np.ndarray) -> list[InstrumentMatch]:
        """Match one frame's :class:`tooltipnet.instances.InstanceResult` list to its true tips ``(K, 2, 2)``
        (:func:`tooltipnet.instances.match_instances`) and keep the matches."""
        from tooltipnet.instances import match_instances

        true_tips = np.asarray(true_tips, np.float64).reshape(-1, 2, 2)
        pairs = dict((j, i) for i, j in match_instances(list(results), true_tips))
        matches = []
        for j in range(len(true_tips)):
            if j not in pairs:
                matches.append(InstrumentMatch(frame, j, None, NOT_FOUND, float("nan")))
                continue
            res = results[pairs[j]]
            pred = res.prediction
            rmse = float(frame_rmse(pred.tips[None], true_tips[j][None])[0]) if pred.answered else float("nan")
            matches.append(InstrumentMatch(frame, j, res.instance_id, res.status, rmse))
        matched = set(pairs.values())
        self.extra += sum(1 for i, r in enumerate(results) if i not in matched and r.prediction.answered)
        self.matches += matches
        return matches

    def to_dict(self) -> dict:
        s = self.summary
        statuses: dict[str, int] = {}
        for m in self.matches:
            statuses[m.status] = statuses.get(m.status, 0) + 1
        return {"true_instruments": len(self.matches), "extra_answers": self.extra, "threshold_px": self.threshold_px,
                "accuracy": s.accuracy, "coverage": s.coverage, "rmse_mean": s.rmse_mean,
                "rmse_median": s.rmse_median, "statuses": statuses}
