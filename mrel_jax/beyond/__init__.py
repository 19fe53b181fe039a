"""Stages beyond the paper: the smoothed and exact-Gaussian reliability and the schedule optimised
for it, the certified tracking optimum, the free point-to-point path and its bound, and
explanations (variance shares, sensitivities)."""

from . import explain, free_path, free_path_bound, soft_reliability, tracking_optimum

__all__ = ["explain", "free_path", "free_path_bound", "soft_reliability", "tracking_optimum"]
