"""Point-to-point Cartesian tasks and the trapezoidal time law (paper section 5.2).

A `Task` fixes the start joint configuration, the target pose, the duration, the acceleration
(blend) time and the control cycle. The desired end-effector path moves on the straight line in
position and on the geodesic in orientation, both timed by the same trapezoidal law ``s(t)``
(linear segment with parabolic blends, docs/paper_reading.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from .._pytree import is_traced, pytree_dataclass, static_field
from .._io import round_written
from ..arm.kinematics import forward_kinematics, reach_bound
from ..arm.robot import DHRobot

_DEG = math.pi / 180.0


def _keys(**keys):
    """Field metadata: the mapping keys a field may be given under, each with its scale to SI
    (the first key is the one `Task.to_dict` writes; None for a string field)."""
    return {"keys": keys}


@pytree_dataclass
class Task:
    """A point-to-point Cartesian task.

    q0                 (n,) start joint variables, radians
    target_position    (3,) metres, world frame
    target_angles      (3,) radians, in ``orientation_convention``
    duration_s         total time T, seconds (static: it sets the number of cycles)
    accel_time_s       blend time t_a <= T / 2, seconds
    dt_s               control cycle, seconds; must divide T (static)
    orientation_convention  ``"rpy_xyz"`` (fixed-axis X-Y-Z roll-pitch-yaw, ``Rz(y) Ry(p)
                       Rx(r)``, the paper preset's reading) or ``"euler_zyx"`` (static)
    tracking_tolerance_m  threshold of the tracking constraint h1 (eq. 7), metres

    Only what fixes the number of cycles or the code is static; the start, the target, the
    blend time and the tolerance are leaves (sweep them without recompiling, differentiate with
    respect to them).
    """

    q0: Any = dataclasses.field(metadata=_keys(q0_deg=_DEG, q0=1.0))
    target_position: Any = dataclasses.field(metadata=_keys(target_position_m=1.0))
    target_angles: Any = dataclasses.field(
        metadata=_keys(target_angles_rad=1.0, target_angles_deg=_DEG))
    duration_s: float = static_field(default=20.0, metadata=_keys(duration_s=1.0))
    accel_time_s: float = dataclasses.field(default=5.0, metadata=_keys(accel_time_s=1.0))
    dt_s: float = static_field(default=0.05, metadata=_keys(dt_s=1.0))
    orientation_convention: str = static_field(default="rpy_xyz",
                                               metadata=_keys(orientation_convention=None))
    tracking_tolerance_m: float = dataclasses.field(default=0.05,
                                                    metadata=_keys(tracking_tolerance_m=1.0))

    def __post_init__(self):
        if is_traced(self.q0, self.target_position, self.target_angles, self.accel_time_s,
                     self.tracking_tolerance_m):
            return
        for name in ("duration_s", "accel_time_s", "dt_s", "tracking_tolerance_m"):
            v = getattr(self, name)
            if isinstance(v, (np.ndarray, jax.Array)) and np.ndim(v) == 0:
                v = float(v)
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
            try:
                v = np.asarray(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: must be numbers, got {getattr(self, name)!r}") from None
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
        return dataclasses.replace(self, **changes)

    @classmethod
    def keys(cls) -> dict:
        """``{mapping key: (field, scale to SI)}`` for every key `from_dict` accepts, derived
        from the fields (``cycles`` is accepted too, as a check)."""
        return {key: (f.name, scale) for f in dataclasses.fields(cls)
                for key, scale in f.metadata["keys"].items()}

    def to_dict(self) -> dict:
        """Plain-Python description under each field's first key (angles in degrees where the
        key says so, to 15 significant digits), plus the derived ``cycles``."""
        out = {}
        for f in dataclasses.fields(self):
            key, scale = next(iter(f.metadata["keys"].items()))
            v = getattr(self, f.name)
            if scale is None:
                out[key] = v
            elif np.ndim(v):
                out[key] = (np.asarray(v, dtype=np.float64) / scale).tolist()
            else:
                out[key] = float(v) / scale
            if scale not in (None, 1.0):  # a converted unit: no conversion noise
                out[key] = round_written(out[key])
        out["cycles"] = self.cycles
        return out

    @classmethod
    def from_dict(cls, spec: Mapping) -> "Task":
        """From a mapping of `keys`, at most one key per field; unknown keys raise, naming the key."""
        spec = dict(spec)
        keys = cls.keys()
        kw: dict[str, Any] = {}
        given: dict[str, str] = {}
        cycles = spec.pop("cycles", None)
        for key, v in spec.items():
            if key not in keys:
                raise ValueError(f"{key}: unknown task key (allowed: {', '.join(keys)})")
            field, scale = keys[key]
            if field in given:
                raise ValueError(f"{key}: {field} given twice (as {given[field]} and {key})")
            given[field] = key
            if scale is None:
                kw[field] = v
                continue
            try:
                arr = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{key}: must be numbers, got {v!r}") from None
            kw[field] = arr * scale if arr.ndim else float(arr) * scale
        for f in dataclasses.fields(cls):
            if f.name not in kw and f.default is dataclasses.MISSING:
                raise ValueError(f"{next(iter(f.metadata['keys']))}: required task key missing")
        task = cls(**kw)
        if cycles is not None and cycles != task.cycles:
            raise ValueError(
                f"cycles: {cycles!r} does not match duration_s / dt_s = {task.cycles}"
            )
        return task


def paper_task() -> Task:
    """The paper's task (section 5.2): start ``[-50,-170,150,-60,130,170,0]`` deg, target
    ``[9.6 m, 0, 3 m, -1, -0.5, -2 rad]`` (fixed-axis XYZ roll-pitch-yaw), 20 s,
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


_reach_bound_jit = jax.jit(reach_bound)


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
    # Jitted: op by op it was 0.34 ms of plan_path's validation (0.02 ms compiled).
    with jax.ensure_compile_time_eval():
        reach = float(_reach_bound_jit(robot))
    if dist > reach:
        raise ValueError(
            f"target_position: {dist:.6g} m from the base, {dist - reach:.6g} m beyond the arm's "
            f"reach of {reach:.6g} m"
        )
