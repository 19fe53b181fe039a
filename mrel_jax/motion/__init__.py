"""The planned motion: task descriptions (the desired Cartesian path) and the planner (eq. 20-21,
the constraints of eq. 4-8)."""

from . import planning, tasks

__all__ = ["planning", "tasks"]
