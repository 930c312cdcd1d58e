"""ToolTipNet: the two jaw tips of a surgical instrument from its part-level segmentation mask."""

__version__ = "0.1.0"
