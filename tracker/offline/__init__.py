"""Offline runs: tracking a data set, accuracy against ground truth, the report."""
