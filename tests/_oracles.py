"""Independent numpy oracles shared by the tests (never the library's own code)."""

import numpy as np

# The paper's start moved by these degrees: a reachable nearby target for short test tasks
# (`tasks.task_to_configuration`).
NEARBY_DEG = [5.0, -4.0, 6.0, -5.0, 4.0, 3.0, 2.0]


def np_rpy_xyz(r, p, y):
    """Fixed-axis X-Y-Z roll-pitch-yaw, written out by hand: Rz(y) @ Ry(p) @ Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx
