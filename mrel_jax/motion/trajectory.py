"""Given trajectories: a table of timed poses to track, or a joint path to measure as it is.

Resampling to the control cycle (``t_k = k dt`` from the table's first time):

* position: a cubic spline through the table's points (scipy's ``CubicSpline``, not-a-knot
  ends); the desired velocity and acceleration are its first and second derivatives, so both
  are continuous (a C2 curve);
* orientation: slerp between consecutive poses of the table (scipy's ``Slerp``: the geodesic,
  at constant angular rate within each interval); the angular velocity is that rate, the
  angular acceleration zero within an interval (the rate jumps at the table's times);
* a joint path: a cubic spline per joint (not-a-knot), then the usual `planning.motion`.

The table must span a whole number of cycles (``(t_last - t_first) / dt``). The CSV form has
the header ``t_s,x_m,y_m,z_m,angle1_rad,angle2_rad,angle3_rad`` (angles in the task's
``orientation_convention``) and one row per pose, times strictly increasing.

Where a message points into a table: arrays count rows from 0 (``q: row 3``, numpy's index);
files count lines from 1 as an editor does, the header being line 1 and blank lines counted
(``file: joints.csv line 5``).

A joint path given with the robot (``joint_trajectory(..., robot=robot)``,
``read_joint_csv(path, robot=robot)``) is refused, naming the row or line and the joint, when
it leaves the robot's joint range (a path in degrees, a path past a limit) or moves a joint
faster than its ``qd_max`` between two timed rows (a jump of 300 deg in 0.1 s).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.interpolate
import scipy.spatial.transform as sst

from ..arm import geometry
from .._pytree import label_field, pytree_dataclass, static_field
from .._validate import joint_range, joint_speed

CSV_HEADER = ("t_s", "x_m", "y_m", "z_m", "angle1_rad", "angle2_rad", "angle3_rad")


@pytree_dataclass
class TrajectoryTask:
    """A Cartesian task that tracks a given trajectory, resampled to the cycle (see the module
    docstring): q0 (n,) rad; t (s+1,) s from 0; position (s+1, 3) m; rotation (s+1, 3, 3);
    velocity, acceleration (s+1, 6) world frame. Static: dt_s and the cycle count (the rows)."""

    q0: Any
    t: Any
    position: Any
    rotation: Any
    velocity: Any
    acceleration: Any
    tracking_tolerance_m: Any = 0.05
    dt_s: float = static_field(default=0.05)
    orientation_convention: str = static_field(default="rpy_xyz")
    spec: Any = label_field(default=None)

    @property
    def cycles(self) -> int:
        return int(np.shape(self.t)[0]) - 1

    @property
    def duration_s(self) -> float:
        return self.cycles * self.dt_s

    @property
    def kind(self) -> str:
        return "trajectory"

    @property
    def target_position(self):
        return self.position[-1]

    @property
    def target_rotation(self):
        return self.rotation[-1]

    @property
    def accel_time_s(self) -> float:
        """The free path's ramp from and to rest: a tenth of the duration."""
        return 0.1 * self.duration_s

    def replace(self, **changes) -> "TrajectoryTask":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = dict(self.spec or {"kind": "trajectory"})
        out["cycles"] = self.cycles
        return out

    def desired(self, robot=None):
        from .tasks import DesiredPath
        return DesiredPath(self.t, self.position, self.rotation, self.velocity,
                           self.acceleration)


def _check_table(t, name="t_s", row_names=None):
    """Times (N,) s, N >= 2, finite and strictly increasing. row_names: ``index -> text`` for
    the message (``"row i"``, from 0, by default; a file's reader names its lines)."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"{name}: at least two timed rows are needed, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: must be finite")
    if np.any(np.diff(t) <= 0):
        i = int(np.nonzero(np.diff(t) <= 0)[0][0])
        label = row_names or (lambda k: f"row {k}")
        raise ValueError(f"{name}: times must increase strictly; {label(i + 1)} "
                         f"({t[i + 1]:g} s) does not follow {label(i)} ({t[i]:g} s)")
    return t


def _cycle_times(t, dt_s):
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
    span = float(t[-1] - t[0])
    ratio = span / dt_s
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ValueError(f"dt_s: the table spans {span:g} s, not a whole number of cycles of "
                         f"{dt_s:g} s")
    return t[0] + np.arange(int(round(ratio)) + 1) * dt_s


def trajectory_task(q0, t_s, positions_m, angles_rad, *, dt_s: float = 0.05,
                    orientation_convention: str = "rpy_xyz", tracking_tolerance_m=0.05,
                    spec=None) -> TrajectoryTask:
    """A `TrajectoryTask` from a table: times ``t_s`` (N,) s, positions (N, 3) m and angles
    (N, 3) rad in ``orientation_convention``, resampled to ``dt_s`` (the module docstring).
    The start pose must be the arm's pose at q0 (`tasks.check_task` checks it)."""
    t = _check_table(t_s)
    p = np.asarray(positions_m, dtype=np.float64)
    a = np.asarray(angles_rad, dtype=np.float64)
    for name, x in (("positions_m", p), ("angles_rad", a)):
        if x.shape != (t.size, 3):
            raise ValueError(f"{name}: must have shape ({t.size}, 3), one row per time, got "
                             f"{x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}: must be finite")
    if orientation_convention not in geometry.ORIENTATION_CONVENTIONS:
        raise ValueError(f"orientation_convention: must be one of "
                         f"{sorted(geometry.ORIENTATION_CONVENTIONS)}, got "
                         f"{orientation_convention!r}")
    if not (isinstance(tracking_tolerance_m, (int, float)) and tracking_tolerance_m > 0):
        raise ValueError(f"tracking_tolerance_m: must be > 0, got {tracking_tolerance_m!r}")
    tk = _cycle_times(t, dt_s)
    spline = scipy.interpolate.CubicSpline(t, p, axis=0) if t.size > 2 else None
    if spline is None:  # two rows: the straight line, at constant speed
        w = (tk - t[0]) / (t[1] - t[0])
        pos = p[0][None, :] + w[:, None] * (p[1] - p[0])[None, :]
        vel = np.broadcast_to((p[1] - p[0]) / (t[1] - t[0]), pos.shape)
        acc = np.zeros_like(pos)
    else:
        pos, vel, acc = spline(tk), spline(tk, 1), spline(tk, 2)
    Rs = np.stack([np.asarray(geometry.angles_to_matrix(jnp.asarray(x), orientation_convention))
                   for x in a])
    rot = sst.Rotation.from_matrix(Rs)
    R = sst.Slerp(t, rot)(np.clip(tk, t[0], t[-1])).as_matrix()
    # The world-frame rate of each interval: log(R_{i+1} R_i^T) / dt_i.
    rates = (rot[1:] * rot[:-1].inv()).as_rotvec() / np.diff(t)[:, None]
    idx = np.clip(np.searchsorted(t, tk, side="right") - 1, 0, t.size - 2)
    omega = rates[idx]
    q0 = np.asarray(q0, dtype=np.float64)
    if q0.ndim != 1 or not np.all(np.isfinite(q0)):
        raise ValueError(f"q0: must be a finite 1-D array of joint variables, got {q0.tolist()}")
    return TrajectoryTask(
        q0=jnp.asarray(q0), t=jnp.asarray(tk - t[0]), position=jnp.asarray(pos),
        rotation=jnp.asarray(R),
        velocity=jnp.asarray(np.concatenate([vel, omega], axis=1)),
        acceleration=jnp.asarray(np.concatenate([acc, np.zeros_like(omega)], axis=1)),
        tracking_tolerance_m=float(tracking_tolerance_m), dt_s=float(dt_s),
        orientation_convention=orientation_convention, spec=spec)


def _read_table(path, header_ok, header_text: str, what: str):
    """The header (stripped fields), the numbers (N, fields) of a CSV table and each row's line
    in the file (N,) (from 1, the header's line included, blank lines counted); a bad file
    raises ``ValueError`` naming it and the line. ``header_ok(fields)`` accepts the header."""
    path = Path(path)
    try:
        text = path.read_text("utf-8")
    except FileNotFoundError:
        raise ValueError(f"file: {path} does not exist") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ValueError(f"file: {path} cannot be read ({type(exc).__name__})") from None
    # Blank lines are skipped but counted: csv's line_num is the file's line (an editor's), so
    # every message below names the line a reader finds.
    reader = csv.reader(text.splitlines())
    rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    header = tuple(c.strip() for c in rows[0][1]) if rows else ()
    if not header_ok(header):
        raise ValueError(f"file: {path} must start with the header {header_text}")
    data, lines = [], []
    for i, r in rows[1:]:
        lines.append(i)
        if len(r) != len(header):
            raise ValueError(f"file: {path} line {i} has {len(r)} fields, not {len(header)}")
        try:
            data.append([float(c) for c in r])
        except ValueError:
            raise ValueError(f"file: {path} line {i} is not numbers: {','.join(r)}") from None
        if not all(math.isfinite(x) for x in data[-1]):
            raise ValueError(f"file: {path} line {i} has a value that is not finite: "
                             f"{','.join(r)}")
    if len(data) < 2:
        raise ValueError(f"file: {path} has {len(data)} {what} rows; at least 2 are needed")
    data = np.asarray(data)
    _check_table(data[:, 0], f"file: {path} t_s", lambda k: f"line {lines[k]}")
    return header, data, np.asarray(lines)


def _write_table(path, header, columns) -> None:
    rows = np.column_stack([np.asarray(c, float) for c in columns])
    lines = [",".join(header)] + [",".join(f"{x:.17g}" for x in r) for r in rows]
    Path(path).write_text("\n".join(lines) + "\n", "utf-8")


def read_poses_csv(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_s (N,), positions_m (N, 3), angles_rad (N, 3))`` from a CSV with the header
    `CSV_HEADER` exactly; a bad file raises ``ValueError`` naming it and the row."""
    _, d, _ = _read_table(path, lambda h: h == CSV_HEADER, ",".join(CSV_HEADER), "pose")
    return d[:, 0], d[:, 1:4], d[:, 4:7]


def write_poses_csv(path, t_s, positions_m, angles_rad) -> None:
    """Write a table of timed poses in the `read_poses_csv` format (17 significant digits)."""
    _write_table(path, CSV_HEADER, [t_s, positions_m, angles_rad])


def joint_csv_header(n: int) -> tuple:
    """The header of a joint path with ``n`` joints: ``t_s,q1_rad,...,qn_rad``."""
    return ("t_s", *(f"q{i}_rad" for i in range(1, n + 1)))


def read_joint_csv(path, *, robot=None) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s (N,), q (N, n) rad)`` from a CSV with the header `joint_csv_header` (n >= 1: the
    file's column count sets it); a bad file raises ``ValueError`` naming it and the line
    (from 1, the header line 1). robot: when given, the file must have its joint count, stay in
    its joint range and move no joint faster than its ``qd_max`` between two lines (the
    module docstring)."""
    ok = lambda h: len(h) >= 2 and h == joint_csv_header(len(h) - 1)  # noqa: E731
    _, d, lines = _read_table(path, ok, "t_s,q1_rad,...,qn_rad (one column per joint, in order)",
                              "joint")
    t, q = d[:, 0], d[:, 1:]
    if robot is not None:
        if q.shape[1] != robot.n:
            raise ValueError(f"file: {path} has {q.shape[1]} joint columns; the robot has "
                             f"{robot.n} joints")
        _check_limits(robot, q, np.diff(t), f"file: {path}", lambda k: f"line {lines[k]}")
    return t, q


def write_joint_csv(path, t_s, q) -> None:
    """Write a timed joint path (N, n) rad in the `read_joint_csv` format (17 significant
    digits)."""
    q = np.asarray(q, float)
    if q.ndim != 2:
        raise ValueError(f"q: must have shape (N, n), got {q.shape}")
    _write_table(path, joint_csv_header(q.shape[1]), [t_s, q])


class JointTrajectory(NamedTuple):
    """A given joint path resampled to the cycle: t (s+1,) s from 0, q (s+1, n) rad, dt_s.
    ``q`` is what `reliability.measure_path` and `planning.motion` take."""

    t: np.ndarray
    q: np.ndarray
    dt_s: float


def _check_limits(robot, q, dt, name, row_names):
    """Refuse ``q`` (rows, n) rad outside the robot's joint range, or moving faster than its
    ``qd_max`` over the steps ``dt`` (rows - 1,) s (`_validate.joint_range`, `joint_speed`)."""
    joint_range(name, q, robot.q_min, robot.q_max, row_names=row_names)
    joint_speed(name, q, robot.qd_max, dt, row_names=row_names)


def joint_trajectory(t_s, q, *, dt_s: float = 0.05, robot=None) -> JointTrajectory:
    """A joint path (N, n) rad at times ``t_s`` (N,) s, resampled to ``dt_s`` by a cubic spline
    per joint (not-a-knot; exact when the times are already the cycle boundaries).

    robot: when given, the path must have its joint count, and both the given rows (at their
    own times) and the resampled ones (a spline can overshoot between rows) must stay in its
    joint range and under its ``qd_max``; the message names the row (from 0) and the joint."""
    t = _check_table(t_s)
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] != t.size:
        raise ValueError(f"q: must have shape ({t.size}, n), one row per time, got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q: must be finite")
    if robot is not None:
        if q.shape[1] != robot.n:
            raise ValueError(f"q: has {q.shape[1]} joint columns; the robot has {robot.n} "
                             f"joints")
        _check_limits(robot, q, np.diff(t), "q", lambda k: f"row {k} (t = {t[k]:g} s)")
    tk = _cycle_times(t, dt_s)
    if t.size == tk.size and np.allclose(t, tk, rtol=0, atol=1e-12 * max(1.0, abs(t[-1]))):
        qk = q.copy()
    elif t.size > 2:
        qk = scipy.interpolate.CubicSpline(t, q, axis=0)(tk)
    else:
        qk = q[0][None, :] + ((tk - t[0]) / (t[1] - t[0]))[:, None] * (q[1] - q[0])[None, :]
    if robot is not None:
        _check_limits(robot, qk, float(dt_s), f"q resampled to dt_s = {dt_s:g} s",
                      lambda k: f"cycle {k} (t = {tk[k] - t[0]:g} s)")
    return JointTrajectory(tk - t[0], qk, float(dt_s))


__all__ = ["TrajectoryTask", "trajectory_task", "read_poses_csv", "write_poses_csv",
           "JointTrajectory", "joint_trajectory", "read_joint_csv", "write_joint_csv",
           "joint_csv_header", "CSV_HEADER"]
