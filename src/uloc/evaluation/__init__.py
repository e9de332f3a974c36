"""Evaluation beyond the paper's metric: frame-G scoring, coverage split, plots, seed aggregation."""
