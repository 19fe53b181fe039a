"""Point-to-point Cartesian tasks and the trapezoidal time law (paper section 5.2).

A `Task` fixes the start joint configuration, the target pose, the duration, the acceleration
(blend) time and the control cycle. The desired end-effector path moves on the straight line in
position and on the geodesic in orientation, both timed by the same trapezoidal law ``s(t)``
(linear segment with parabolic blends, PAPER_NOTES 2).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry
from .kinematics import forward_kinematics, reach_bound
from .robot import DHRobot

_DEG = math.pi / 180.0


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """A point-to-point Cartesian task.

    q0                 (n,) start joint variables, radians
    target_position    (3,) metres, world frame
    target_angles      (3,) radians, in ``orientation_convention`` (static):
                       ``"rpy_xyz"`` (fixed-axis X-Y-Z roll-pitch-yaw, ``Rz(y) Ry(p) Rx(r)``,
                       the paper preset's reading) or ``"euler_zyx"``
    duration_s         total time T, seconds (static)
    accel_time_s       blend time t_a <= T / 2, seconds (static)
    dt_s               control cycle, seconds; must divide T (static)
    tracking_tolerance_m  threshold of the tracking constraint h1 (eq. 7), metres (static)

    Numeric fields are pytree leaves (differentiable: the start configuration, the target);
    times are static so the number of cycles is a compile-time constant.
    """

    q0: Any
    target_position: Any
    target_angles: Any
    duration_s: float = 20.0
    accel_time_s: float = 5.0
    dt_s: float = 0.05
    orientation_convention: str = "rpy_xyz"
    tracking_tolerance_m: float = 0.05

    def __post_init__(self):
        leaves = (self.q0, self.target_position, self.target_angles)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return
        for name in ("duration_s", "accel_time_s", "dt_s", "tracking_tolerance_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or isinstance(v, bool):
                raise ValueError(f"{name}: must be a number, got {v!r}")
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.accel_time_s > 0.5 * self.duration_s:
            raise ValueError(
                f"accel_time_s: must be <= duration_s / 2 = {0.5 * self.duration_s:g} s, "
                f"got {self.accel_time_s:g} s"
            )
        ratio = self.duration_s / self.dt_s
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(
                f"dt_s: the control cycle {self.dt_s:g} s must divide duration_s "
                f"{self.duration_s:g} s into a whole number of cycles"
            )
        if self.orientation_convention not in geometry.ORIENTATION_CONVENTIONS:
            raise ValueError(
                f"orientation_convention: must be one of "
                f"{sorted(geometry.ORIENTATION_CONVENTIONS)}, got {self.orientation_convention!r}"
            )
        for name, shape in (("q0", None), ("target_position", (3,)), ("target_angles", (3,))):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if shape is not None and v.shape != shape:
                raise ValueError(f"{name}: must have shape {shape}, got {v.shape}")
            if shape is None and v.ndim != 1:
                raise ValueError(f"{name}: must be a 1-D array of joint variables, got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: must be finite, got {v.tolist()}")
            object.__setattr__(self, name, jnp.asarray(v))

    @property
    def cycles(self) -> int:
        """Number of control cycles s (static)."""
        return int(round(self.duration_s / self.dt_s))

    @property
    def target_rotation(self):
        """(3, 3) target orientation."""
        return geometry.angles_to_matrix(self.target_angles, self.orientation_convention)

    def replace(self, **changes) -> "Task":
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        kw.update(changes)
        return Task(**kw)

    def to_dict(self) -> dict:
        """Plain-Python description (angles in degrees, keys say so)."""
        return {
            "q0_deg": np.degrees(np.asarray(self.q0)).tolist(),
            "target_position_m": np.asarray(self.target_position).tolist(),
            "target_angles_rad": np.asarray(self.target_angles).tolist(),
            "orientation_convention": self.orientation_convention,
            "duration_s": self.duration_s,
            "accel_time_s": self.accel_time_s,
            "dt_s": self.dt_s,
            "cycles": self.cycles,
            "tracking_tolerance_m": self.tracking_tolerance_m,
        }

    @classmethod
    def from_dict(cls, spec: dict) -> "Task":
        """From a mapping: ``q0_deg`` or ``q0`` (rad), ``target_position_m``, ``target_angles_rad``
        or ``target_angles_deg``, ``duration_s``, ``accel_time_s``, ``dt_s``,
        ``orientation_convention``, ``tracking_tolerance_m``. Unknown keys raise, naming the key."""
        spec = dict(spec)
        kw: dict[str, Any] = {}

        def take(key, dest, scale=1.0):
            if key in spec:
                v = spec.pop(key)
                try:
                    arr = np.asarray(v, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{key}: must be numbers, got {v!r}") from None
                if dest in kw:
                    raise ValueError(f"{key}: {dest} given twice")
                kw[dest] = arr * scale

        take("q0_deg", "q0", _DEG)
        take("q0", "q0")
        take("target_position_m", "target_position")
        take("target_angles_deg", "target_angles", _DEG)
        take("target_angles_rad", "target_angles")
        for key in ("duration_s", "accel_time_s", "dt_s", "tracking_tolerance_m"):
            if key in spec:
                kw[key] = spec.pop(key)
        if "orientation_convention" in spec:
            kw["orientation_convention"] = spec.pop("orientation_convention")
        # `to_dict` writes the derived `cycles`; accept it back (so the round trip works) but
        # only when it agrees with duration_s / dt_s.
        cycles = spec.pop("cycles", None)
        if spec:
            raise ValueError(f"{sorted(spec)[0]}: unknown task key")
        for dest, key in (("q0", "q0_deg"), ("target_position", "target_position_m"),
                          ("target_angles", "target_angles_rad")):
            if dest not in kw:
                raise ValueError(f"{key}: required task key missing")
        task = cls(**kw)
        if cycles is not None and cycles != task.cycles:
            raise ValueError(
                f"cycles: {cycles!r} does not match duration_s / dt_s = {task.cycles}"
            )
        return task


def _task_flatten(t: Task):
    aux = (t.duration_s, t.accel_time_s, t.dt_s, t.orientation_convention, t.tracking_tolerance_m)
    return (t.q0, t.target_position, t.target_angles), aux


def _task_unflatten(aux, children):
    obj = object.__new__(Task)
    for f, c in zip(("q0", "target_position", "target_angles"), children):
        object.__setattr__(obj, f, c)
    for f, a in zip(("duration_s", "accel_time_s", "dt_s", "orientation_convention",
                     "tracking_tolerance_m"), aux):
        object.__setattr__(obj, f, a)
    return obj


jax.tree_util.register_pytree_node(Task, _task_flatten, _task_unflatten)


def paper_task() -> Task:
    """The paper's task (section 5.2): start ``[-50,-170,150,-60,130,170,0]`` deg, target
    ``[9.6 m, 0, 3 m, -1, -0.5, -2 rad]`` (fixed-axis XYZ roll-pitch-yaw, PAPER_NOTES 2), 20 s,
    5 s acceleration, 50 ms cycle: 400 cycles; tracking threshold 0.05 m."""
    return Task(
        q0=np.array([-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0]) * _DEG,
        target_position=np.array([9.6, 0.0, 3.0]),
        target_angles=np.array([-1.0, -0.5, -2.0]),
        duration_s=20.0,
        accel_time_s=5.0,
        dt_s=0.05,
        orientation_convention="rpy_xyz",
        tracking_tolerance_m=0.05,
    )


def task_to_configuration(robot: DHRobot, q0, q_target, **timing) -> Task:
    """A task from ``q0`` to the pose the arm has at ``q_target`` (both (n,) rad): reachable by
    construction, the target angles in fixed-axis XYZ roll-pitch-yaw. ``timing``: the other
    `Task` fields (``duration_s``, ``accel_time_s``, ``dt_s``, ``tracking_tolerance_m``)."""
    T = np.asarray(forward_kinematics(robot, jnp.asarray(q_target)))
    angles = np.asarray(geometry.matrix_to_rpy(jnp.asarray(T[:3, :3])))
    return Task(q0=q0, target_position=T[:3, 3], target_angles=angles,
                orientation_convention="rpy_xyz", **timing)


def trapezoid(t, duration_s: float, accel_time_s: float):
    """Trapezoidal time law: ``(s, ds/dt, d2s/dt2)`` at times ``t`` (any shape), s from 0 to 1.

    Constant acceleration for ``t_a``, constant speed ``1 / (T - t_a)``, constant deceleration.
    """
    T, ta = duration_s, accel_time_s
    v = 1.0 / (T - ta)
    acc = v / ta
    t = jnp.clip(t, 0.0, T)
    rising = t < ta
    falling = t > T - ta
    s = jnp.where(rising, 0.5 * acc * t**2,
                  jnp.where(falling, 1.0 - 0.5 * acc * (T - t) ** 2, v * (t - 0.5 * ta)))
    sd = jnp.where(rising, acc * t, jnp.where(falling, acc * (T - t), v))
    sdd = jnp.where(rising, acc, jnp.where(falling, -acc, 0.0))
    return s, sd, sdd


class DesiredPath(NamedTuple):
    """The desired end-effector motion at the s + 1 cycle boundaries ``t_k = k dt``.

    t (s+1,) s; position (s+1, 3) m; rotation (s+1, 3, 3); velocity (s+1, 6) ``[m/s; rad/s]``
    world frame; acceleration (s+1, 6) ``[m/s^2; rad/s^2]``.
    """

    t: jax.Array
    position: jax.Array
    rotation: jax.Array
    velocity: jax.Array
    acceleration: jax.Array


def desired_path(robot: DHRobot, task: Task) -> DesiredPath:
    """Straight line in position and geodesic in orientation from the start pose to the target."""
    T0 = forward_kinematics(robot, task.q0)
    p0, R0 = T0[:3, 3], T0[:3, :3]
    dp = task.target_position - p0
    # Body-frame rotation vector from the start to the target orientation.
    phi = geometry.so3_log(R0.T @ task.target_rotation)
    t = jnp.arange(task.cycles + 1, dtype=p0.dtype) * task.dt_s
    s, sd, sdd = trapezoid(t, task.duration_s, task.accel_time_s)
    # Explicit [None, :] on the (3,) vectors: no implicit rank promotion (the test suite runs
    # with jax_numpy_rank_promotion="raise", and so may users).
    dp_row = dp[None, :]
    position = p0[None, :] + s[:, None] * dp_row
    rotation = jax.vmap(lambda si: R0 @ geometry.so3_exp(si * phi))(s)
    omega = (R0 @ phi)[None, :]  # the geodesic's angular velocity direction, world frame
    velocity = jnp.concatenate([sd[:, None] * dp_row, sd[:, None] * omega], axis=1)
    acceleration = jnp.concatenate([sdd[:, None] * dp_row, sdd[:, None] * omega], axis=1)
    return DesiredPath(t, position, rotation, velocity, acceleration)


def check_task(robot: DHRobot, task: Task) -> None:
    """Raise ``ValueError`` if the task does not fit the robot (before any planning).

    Checks the start configuration's length and limits and that the target lies within the arm's
    reach bound (the sum of ``sqrt(a^2 + d^2)`` over links, from the base origin).
    """
    q0 = np.asarray(task.q0)
    if q0.shape != (robot.n,):
        raise ValueError(f"q0: the robot has {robot.n} joints, q0 has shape {q0.shape}")
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    bad = np.nonzero((q0 < lo - 1e-12) | (q0 > hi + 1e-12))[0]
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"q0: joint {j + 1} starts at {np.degrees(q0[j]):.6g} deg, outside its limits "
            f"[{np.degrees(lo[j]):.6g}, {np.degrees(hi[j]):.6g}] deg"
        )
    base = np.asarray(robot.base)[:3, 3]
    dist = float(np.linalg.norm(np.asarray(task.target_position) - base))
    # Evaluate eagerly even when called while tracing (plan_path(check=True) inside a user's
    # jit/grad with a concrete robot): otherwise the jnp ops are staged and float() fails.
    with jax.ensure_compile_time_eval():
        reach = float(reach_bound(robot))
    if dist > reach:
        raise ValueError(
            f"target_position: {dist:.6g} m from the base, {dist - reach:.6g} m beyond the arm's "
            f"reach of {reach:.6g} m"
        )
