"""Tasks: what the arm is asked to do, as a desired end-effector path (paper section 5.2).

Every task kind is a frozen pytree with the same small protocol, which is all the planner and
everything downstream read:

    q0                    (n,) start joint variables, rad (the arm starts at rest)
    dt_s, cycles          the control cycle and the number of cycles s (static)
    tracking_tolerance_m  the tracking constraint h1 (eq. 7), m
    desired_path(robot, task) -> DesiredPath at the s + 1 cycle boundaries
    target_position, target_rotation   the pose at the end (the free path's target)
    to_dict()             a plain description (the report's, ``cycles`` included)

The kinds (`KINDS`, ``[task] kind`` in a configuration):

* ``"line"``: `Task`, the paper's: the straight line in position and the geodesic in
  orientation from the start pose to a target pose, timed by the trapezoidal law ``s(t)``
  (linear segment with parabolic blends, docs/paper_reading.md);
* ``"point_to_point"``: the same line to the pose the arm has at a target configuration
  (`task_to_configuration`);
* ``"waypoints"``: `paths.PathTask`, lines and arcs through via points, blended or with stops
  and dwells, trapezoid or quintic timing (`waypoints_task`, `segment_task`);
* ``"trajectory"``: `trajectory.TrajectoryTask`, a table of timed poses resampled to the cycle
  (`trajectory_task`, `trajectory.read_poses_csv`).

A joint path measured as it is (no planning) is `trajectory.joint_trajectory`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from .._pytree import is_traced, pytree_dataclass, static_field
from .._io import round_written
from ..arm.kinematics import forward_kinematics, reach_bound
from ..arm.robot import Arm
from .paths import ArcAbout, ArcThrough, Line, PathTask, SegmentNames, build_path_task  # noqa: F401
from .paths import trapezoid  # noqa: F401  (the line's time law; re-exported)
from .trajectory import TrajectoryTask, joint_trajectory  # noqa: F401
from .trajectory import trajectory_task as _trajectory_task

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


def task_to_configuration(robot: Arm, q0, q_target, **timing) -> Task:
    """A task from ``q0`` to the pose the arm has at ``q_target`` (both (n,) rad): reachable by
    construction, the target angles in fixed-axis XYZ roll-pitch-yaw. ``timing``: the other
    `Task` fields (``duration_s``, ``accel_time_s``, ``dt_s``, ``tracking_tolerance_m``)."""
    T = np.asarray(forward_kinematics(robot, jnp.asarray(q_target)))
    angles = np.asarray(geometry.matrix_to_rpy(jnp.asarray(T[:3, :3])))
    return Task(q0=q0, target_position=T[:3, 3], target_angles=angles,
                orientation_convention="rpy_xyz", **timing)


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


def desired_path(robot: Arm, task) -> DesiredPath:
    """The desired path of any task kind at its s + 1 cycle boundaries: for a `Task`, the
    straight line in position and the geodesic in orientation from the start pose to the
    target; for every other kind, its own ``desired(robot)``."""
    if not isinstance(task, Task):
        return task.desired(robot)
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


def check_task(robot: Arm, task: Task) -> None:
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
    # Evaluate eagerly even when called while tracing (plan_path(check=True) inside a user's
    # jit/grad with a concrete robot): otherwise the jnp ops are staged and float() fails.
    # Jitted: run op by op, the reach bound would be most of plan_path's validation time
    # (docs/performance.md §3).
    with jax.ensure_compile_time_eval():
        reach = float(_reach_bound_jit(robot))
    base = np.asarray(robot.base)[:3, 3]
    if isinstance(task, Task):
        dist = float(np.linalg.norm(np.asarray(task.target_position) - base))
        if dist > reach:
            raise ValueError(
                f"target_position: {dist:.6g} m from the base, {dist - reach:.6g} m beyond the "
                f"arm's reach of {reach:.6g} m")
        return
    if not is_task(task):
        raise ValueError(f"task: must be a task ({', '.join(KINDS)}), got {type(task).__name__}")
    with jax.ensure_compile_time_eval():
        dp = desired_path(robot, task)
        T0 = np.asarray(forward_kinematics(robot, jnp.asarray(task.q0)))
    pos = np.asarray(dp.position)
    if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(np.asarray(dp.rotation))):
        raise ValueError("task: the desired path is not finite")
    dist = np.linalg.norm(pos - base[None, :], axis=1)
    k = int(np.argmax(dist))
    if dist[k] > reach:
        raise ValueError(
            f"task: the path reaches {dist[k]:.6g} m from the base at t = {k * task.dt_s:.6g} s, "
            f"{dist[k] - reach:.6g} m beyond the arm's reach of {reach:.6g} m")
    off = float(np.linalg.norm(pos[0] - T0[:3, 3]))
    if off > float(task.tracking_tolerance_m):
        raise ValueError(
            f"q0: the path starts {off:.6g} m from the arm's position at q0, more than "
            f"tracking_tolerance_m = {float(task.tracking_tolerance_m):g} m")
    with jax.ensure_compile_time_eval():
        ang = float(geometry.safe_norm(geometry.rotation_error(
            jnp.asarray(np.asarray(dp.rotation)[0]), jnp.asarray(T0[:3, :3]))))
    if ang > _START_ANGLE_RAD:
        raise ValueError(
            f"q0: the path starts {np.degrees(ang):.6g} deg from the arm's orientation at q0 "
            f"(at most {np.degrees(_START_ANGLE_RAD):g} deg)")


# Start orientation of a given path against the arm's at q0: the planner would make this jump in
# its first cycle.
_START_ANGLE_RAD = 0.01

KINDS = ("line", "waypoints", "trajectory", "point_to_point")


def is_task(task) -> bool:
    """Whether ``task`` is one of the task kinds (`KINDS`)."""
    return isinstance(task, (Task, PathTask, TrajectoryTask))


def start_pose(robot: Arm, q0):
    """``(position (3,), rotation (3, 3))`` of the arm at q0, numpy."""
    T = np.asarray(forward_kinematics(robot, jnp.asarray(np.asarray(q0, dtype=np.float64))))
    return T[:3, 3], T[:3, :3]


def segment_task(robot: Arm, q0, segments, **timing) -> PathTask:
    """A `paths.PathTask` from the arm's pose at ``q0`` along ``segments`` (`paths.Line`,
    `paths.ArcThrough`, `paths.ArcAbout`); ``timing``: the keywords of
    `paths.build_path_task` (duration_s or durations_s, timing, time_law, accel_time_s, dwell_s,
    blend_radius_m, dt_s, orientation_convention, tracking_tolerance_m, the limits)."""
    p, R = start_pose(robot, q0)
    return build_path_task(q0, p, R, segments, **timing)


def waypoints_task(robot: Arm, q0, positions_m, angles=None, *, durations_s=None,
                   duration_s=None, timing: str = "per_segment", dwell_s=0.0, arcs=None,
                   **kwargs) -> PathTask:
    """Via points as one task: from the arm's pose at ``q0`` through ``positions_m`` (k, 3) m,
    a straight line to each (or an arc: ``arcs = {leg: via (3,)}``, legs counted from 0), the
    orientation ``angles`` (k, 3) rad at each (None: held). ``timing="per_segment"`` (default):
    ``durations_s`` per leg, the arm at rest at every via point for ``dwell_s``; ``"whole"``:
    one law over ``duration_s``, corners blended by ``blend_radius_m``. ``kwargs``: the rest
    of `paths.build_path_task`."""
    P = np.asarray(positions_m, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1:
        raise ValueError(f"positions_m: must have shape (k, 3), k >= 1, got {P.shape}")
    A = None if angles is None else np.asarray(angles, dtype=np.float64)
    if A is not None and A.shape != P.shape:
        raise ValueError(f"angles: must have shape {P.shape} (one row per position), got "
                         f"{A.shape}")
    arcs = dict(arcs or {})
    for leg in arcs:
        if not (isinstance(leg, int) and 0 <= leg < P.shape[0]):
            raise ValueError(f"arcs: leg {leg!r} is not a leg (0 to {P.shape[0] - 1})")
    segs = []
    for i, to in enumerate(P):
        ang = None if A is None else A[i]
        segs.append(ArcThrough(arcs[i], to, ang) if i in arcs else Line(to, ang))
    kwargs.setdefault("names", via_point_names(P.shape[0], {i: f"arcs[{i}]" for i in arcs}))
    return segment_task(robot, q0, segs, durations_s=durations_s, duration_s=duration_s,
                        timing=timing, dwell_s=dwell_s, **kwargs)


def via_point_names(k: int, arc_keys: Mapping[int, str], first_leg: int = 0,
                    arc_shape: str = "its via point") -> SegmentNames:
    """The path's messages in the terms of via points: leg i (numbered from ``first_leg``)
    runs to ``positions_m[i]``, as an arc where ``arc_keys[i]`` names its entry; the corner
    where leg i starts is the via point ``positions_m[i - 1]``."""
    legs = [f"leg {i + first_leg} ("
            + (f"{arc_keys[i]}: an arc" if i in arc_keys else "a line")
            + f" to positions_m[{i}])" for i in range(k)]
    return SegmentNames(legs, ["start"] + [f"positions_m[{i - 1}]" for i in range(1, k)],
                        arc_shape)


def trajectory_task(robot: Arm | None, q0, t_s, positions_m, angles_rad, **kwargs
                    ) -> TrajectoryTask:
    """A `trajectory.TrajectoryTask` (the table resampled to the cycle; ``kwargs``: dt_s,
    orientation_convention, tracking_tolerance_m), checked against ``robot`` when given."""
    task = _trajectory_task(q0, t_s, positions_m, angles_rad, **kwargs)
    if robot is not None:
        check_task(robot, task)
    return task


# --------------------------------------------------------------------------- mappings

_COMMON = {"q0_deg": _DEG, "q0": 1.0, "dt_s": 1.0, "tracking_tolerance_m": 1.0,
           "orientation_convention": None}
KIND_KEYS = {
    "line": tuple(Task.keys()),
    "point_to_point": ("q0_deg", "q0", "target_q_deg", "target_q", "duration_s",
                       "accel_time_s", "dt_s", "tracking_tolerance_m"),
    "waypoints": ("q0_deg", "q0", "positions_m", "position<k>_m", "angles_rad", "angles_deg",
                  "arcs", "timing", "durations_s", "duration_s", "dwell_s", "time_law",
                  "accel_time_s", "blend_radius_m", "max_speed_m_per_s", "max_accel_m_per_s2",
                  "dt_s", "orientation_convention", "tracking_tolerance_m"),
    "trajectory": ("q0_deg", "q0", "file", "t_s", "positions_m", "angles_rad", "dt_s",
                   "orientation_convention", "tracking_tolerance_m"),
}
# Keys a task of another kind keeps when ``kind`` changes (a configuration file on the preset).
COMMON_KEYS = tuple(_COMMON)


def _one_of(spec, names, required=True, what=None):
    given = [k for k in names if k in spec]
    if len(given) > 1:
        raise ValueError(f"{given[1]}: given twice (as {given[0]} and {given[1]})")
    if not given:
        if required:
            raise ValueError(f"{what or names[0]}: required task key missing")
        return None, None
    return given[0], spec[given[0]]


def _numbers(key, v, scale=1.0):
    if isinstance(v, (str, bool)):
        raise ValueError(f"{key}: must be numbers, got {v!r}")
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: must be numbers, got {v!r}") from None
    return arr * scale


def _q0(spec):
    key, v = _one_of(spec, ("q0_deg", "q0"))
    return _numbers(key, v, _DEG if key == "q0_deg" else 1.0)


def _scalar(spec, key, default=None):
    if key not in spec:
        return default
    a = _numbers(key, spec[key])
    if a.ndim:
        raise ValueError(f"{key}: must be a number, got {spec[key]!r}")
    return float(a)


def from_dict(spec: Mapping, robot: Arm | None = None):
    """A task of any kind from a mapping: ``kind`` (`KINDS`, default ``"line"``) and its keys
    (`KIND_KEYS`; the README's configuration reference says what each means). ``"line"`` is
    `Task.from_dict`; the other kinds need the robot (their path starts at its pose at q0).
    ``file`` (trajectory) is a CSV path (`trajectory.read_poses_csv`). Unknown keys raise,
    naming the key."""
    spec = dict(spec)
    kind = spec.pop("kind", "line")
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "line":
        return Task.from_dict(spec)
    cycles = spec.pop("cycles", None)
    allowed = KIND_KEYS[kind]
    for key in spec:
        if key not in allowed and not (kind == "waypoints" and _POSITION_K.fullmatch(key)):
            raise ValueError(f"{key}: unknown key for kind = {kind} (allowed: "
                             f"{', '.join(allowed)})")
    if robot is None:
        raise ValueError(f"kind: a {kind} task needs the robot (its path starts at the arm's "
                         f"pose at q0)")
    common = dict(dt_s=_scalar(spec, "dt_s", 0.05),
                  tracking_tolerance_m=_scalar(spec, "tracking_tolerance_m", 0.05))
    described = {"kind": kind, **spec}
    if kind == "point_to_point":
        key, v = _one_of(spec, ("target_q_deg", "target_q"))
        qt = _numbers(key, v, _DEG if key == "target_q_deg" else 1.0)
        if qt.shape != (robot.n,):
            raise ValueError(f"{key}: the robot has {robot.n} joints, got shape {qt.shape}")
        timing = {k: _scalar(spec, k) for k in ("duration_s", "accel_time_s") if k in spec}
        task = task_to_configuration(robot, _q0(spec), qt, **timing, **common)
    elif kind == "waypoints":
        task = _waypoints_from(spec, robot, common, described)
    else:
        task = _trajectory_from(spec, robot, common, described)
    if cycles is not None and cycles != task.cycles:
        raise ValueError(f"cycles: {cycles!r} does not match the task's {task.cycles} cycles")
    check_task(robot, task)
    return task


_POSITION_K = re.compile(r"position([1-9][0-9]*)_m")


def _waypoints_from(spec, robot, common, described):
    P = _numbers("positions_m", spec["positions_m"]) if "positions_m" in spec else None
    if P is None:
        raise ValueError("positions_m: required task key missing (the via points, (k, 3) m)")
    if P.ndim != 2 or P.shape[1:] != (3,):
        raise ValueError(f"positions_m: must be a list of [x, y, z] points, got shape {P.shape}")
    P = P.copy()
    for key in spec:
        m = _POSITION_K.fullmatch(key)
        if m:
            k = int(m.group(1))
            if k > P.shape[0]:
                raise ValueError(f"{key}: there are {P.shape[0]} positions (position1_m to "
                                 f"position{P.shape[0]}_m)")
            v = _numbers(key, spec[key])
            if v.shape != (3,):
                raise ValueError(f"{key}: must be [x, y, z], got shape {v.shape}")
            P[k - 1] = v
    akey, av = _one_of(spec, ("angles_rad", "angles_deg"), required=False)
    A = None if akey is None else _numbers(akey, av, _DEG if akey == "angles_deg" else 1.0)
    arcs, arc_keys = {}, {}
    for j, a in enumerate(spec.get("arcs", [])):
        if not isinstance(a, Mapping) or set(a) != {"leg", "via_m"}:
            raise ValueError(f"arcs[{j}]: must be a table with leg (from 1) and via_m")
        leg = a["leg"]
        if not isinstance(leg, int) or isinstance(leg, bool) or not 1 <= leg <= P.shape[0]:
            raise ValueError(f"arcs[{j}].leg: must be an integer in [1, {P.shape[0]}], got "
                             f"{leg!r}")
        arcs[leg - 1] = _numbers(f"arcs[{j}].via_m", a["via_m"])
        arc_keys[leg - 1] = f"arcs[{j}]"
    kw = dict(timing=spec.get("timing", "per_segment"),
              time_law=spec.get("time_law", "trapezoid"),
              orientation_convention=spec.get("orientation_convention", "rpy_xyz"),
              dwell_s=_numbers("dwell_s", spec.get("dwell_s", 0.0)),
              blend_radius_m=_scalar(spec, "blend_radius_m", 0.0),
              accel_time_s=_scalar(spec, "accel_time_s"),
              max_speed_m_per_s=_scalar(spec, "max_speed_m_per_s"),
              max_accel_m_per_s2=_scalar(spec, "max_accel_m_per_s2"),
              # The file's own terms: legs counted from 1 (as arcs' leg), arcs by their entry.
              names=via_point_names(P.shape[0], arc_keys, first_leg=1,
                                    arc_shape="its via_m"))
    if "durations_s" in spec:
        kw["durations_s"] = _numbers("durations_s", spec["durations_s"])
    if "duration_s" in spec:
        kw["duration_s"] = _scalar(spec, "duration_s")
    if "durations_s" not in spec and "duration_s" not in spec:
        raise ValueError("durations_s: required task key missing (one per leg; or duration_s "
                         "with timing = whole)")
    return waypoints_task(robot, _q0(spec), P, A, arcs=arcs, spec=described, **kw, **common)


def _trajectory_from(spec, robot, common, described):
    conv = spec.get("orientation_convention", "rpy_xyz")
    if "file" in spec:
        if any(k in spec for k in ("t_s", "positions_m", "angles_rad")):
            raise ValueError("file: give the poses either in a file or as t_s, positions_m, "
                             "angles_rad, not both")
        from .trajectory import read_poses_csv
        t, P, A = read_poses_csv(spec["file"])
    else:
        missing = [k for k in ("t_s", "positions_m", "angles_rad") if k not in spec]
        if missing:
            raise ValueError(f"{missing[0]}: required task key missing (or file)")
        t, P, A = (_numbers(k, spec[k]) for k in ("t_s", "positions_m", "angles_rad"))
    return _trajectory_task(_q0(spec), t, P, A, orientation_convention=conv, spec=described,
                            **common)
