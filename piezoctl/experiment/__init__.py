"""Experiments: calibration and closed-loop tracking on a stage."""
