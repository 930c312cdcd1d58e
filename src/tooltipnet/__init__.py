"""ToolTipNet: the two jaw tips of a surgical instrument from its part-level segmentation mask.

The names most scripts need are here: ``tooltipnet.TipDetector`` (:mod:`tooltipnet.models.detector`) and
``tooltipnet.read_mask`` (:mod:`tooltipnet.io.masks`). They load on first use, so that ``import tooltipnet`` and
``tooltipnet --help`` stay fast (the detector imports torch).
"""

__version__ = "0.1.0"

_EXPORTS = {"TipDetector": "tooltipnet.models.detector", "TipPrediction": "tooltipnet.prediction",
            "read_mask": "tooltipnet.io.masks"}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'tooltipnet' has no attribute {name!r}")
