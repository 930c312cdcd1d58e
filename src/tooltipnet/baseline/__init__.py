"""The SVD principal-axis tip detector of Yang et al. 2025 (the paper's baseline)."""

from tooltipnet.baseline.svd import detect_tips_svd, split_jaws

__all__ = ["detect_tips_svd", "split_jaws"]
