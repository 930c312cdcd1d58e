"""Evaluation: the metrics (defined once, in :mod:`tooltipnet.eval.metrics`) and the evaluation report."""
