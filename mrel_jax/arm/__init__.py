"""The arm: robot descriptions, presets, rotations and kinematics (forward kinematics, Jacobians)."""

from . import geometry, kinematics, robot, robots, urdf

__all__ = ["geometry", "kinematics", "robot", "robots", "urdf"]
