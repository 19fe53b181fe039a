"""Accuracy along a path: joint error models (eq. 19, 23), the three indexes (eq. 9-12, 18, 22)
and their reduction to one objective Z (eq. 14-17)."""

from . import indexes, joint_errors, objective

__all__ = ["indexes", "joint_errors", "objective"]
