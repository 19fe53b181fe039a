"""The planned joint path: null-space resolved-rate control over the task (eq. 20-21), and the
constraints on a motion (eq. 4-8).

`plan` is the kernel: one jitted ``lax.scan`` over control cycles, differentiable with respect
to the weight schedule, the start configuration, the target and the robot's DH parameters, its
settings one `PlanSettings`. `plan_path` validates its inputs and calls it.

Units (docs/paper_reading.md). Each cycle the joint increment is

    dq_k = J+ dx_k + (I - J+ J) h_k,    h_k = -W_k (q_k - theta_tilde)

with q in radians, so ``h`` is a joint increment in radians per cycle and ``w`` is a
dimensionless fraction per cycle (w = 0.01 pulls the null-space component 1 % of the way to
``theta_tilde`` each cycle). ``h_unit="deg"`` takes the other reading, q in degrees inside h with
the result applied as radians, i.e. ``w_deg = w_rad * pi / 180``; it scales revolute joints
only (a prismatic joint's q is metres in either reading). Eq. 21 prints ``J^-1`` and
``(I - J^T J)``; we use the damped pseudo-inverse ``J+`` and the projector ``I - J+ J``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from .._numerics import backward_difference
from .._pytree import is_traced, label_field, pytree_dataclass, static_field
from ..arm.kinematics import fk_and_jacobian
from ..arm.robot import Arm
from .tasks import DesiredPath, Task, check_task, desired_path

MODES = ("open", "closed")
H_UNITS = {"rad": 1.0, "deg": 180.0 / math.pi}


@pytree_dataclass
class PlanSettings:
    """How the planner resolves the redundancy.

    mode: ``"open"`` (the paper's: integrate the feed-forward Cartesian step, so the null-space
      term and the discretisation make the path drift) or ``"closed"`` (CLIK: feed back the pose
      error each cycle with ``gain``). Static.
    h_unit: units of theta inside ``h = -W (theta - theta~)``: ``"rad"`` or ``"deg"`` (eq. 20).
      A label: the two readings differ only by the factor ``h_scale`` (a leaf, 1 or 180 / pi),
      so they share one compiled planner.
    gain: closed-loop gain in (0, 2) (1 removes the whole error in one cycle, to first order).
    damping: lambda of the damped pseudo-inverse, >= 0.
    """

    mode: str = static_field(default="open")
    h_unit: str = label_field(default="rad")
    gain: float = 1.0
    damping: float = 1e-4
    h_scale: float = dataclasses.field(init=False, default=None)  # from h_unit

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {MODES}, got {self.mode!r}")
        if self.h_unit not in H_UNITS:
            raise ValueError(f"h_unit: must be one of {tuple(H_UNITS)}, got {self.h_unit!r}")
        if isinstance(self.gain, (int, float)) and not 0.0 < float(self.gain) < 2.0:
            raise ValueError(f"gain: must be in (0, 2), got {self.gain!r}")
        if isinstance(self.damping, (int, float)) and not float(self.damping) >= 0.0:
            raise ValueError(f"damping: must be >= 0, got {self.damping!r}")
        object.__setattr__(self, "h_scale", H_UNITS[self.h_unit])


class Motion(NamedTuple):
    """A joint motion of s cycles: q (s+1, n) rad; qd (s, n) rad/s the velocity during each
    cycle, ``(q_{k+1} - q_k) / dt``; qdd (s, n) rad/s^2 its backward difference from rest
    (eq. 18 corrected: ``qdd_0 = qd_0 / dt``, ``qdd_k = (qd_k - qd_{k-1}) / dt``); tau (s, n)
    N m ``= I_r qdd`` (the paper's torque model, eq. 6, 18). At a prismatic joint q is in m,
    qd m/s, qdd m/s^2 and tau a force in N (I_r then the moving mass, kg). These are the
    discrete speed and acceleration every limit is checked on (`constraint_margins`), the free
    path and its bound included (`beyond.free_path_bound.reach_profile`)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    tau: jax.Array


def motion(robot: Arm, q, dt_s) -> Motion:
    """The `Motion` of a joint path q (s+1, n) rad sampled every ``dt_s`` seconds."""
    qd = backward_difference(q, dt_s)
    qdd = backward_difference(qd, dt_s, before=jnp.zeros_like(qd[0]))
    return Motion(q, qd, qdd, robot.I_r[None, :] * qdd)


class PlannedPath(NamedTuple):
    """A planned path of s cycles for an n-joint arm (row k is time ``k dt``).

    q, qd, qdd, tau: the `Motion` (see there); ``.motion`` gives it as one.
    weights (s, n): the W schedule used (the diagonal of W per cycle).
    position (s+1, 3) m and rotation (s+1, 3, 3): the actual end-effector pose.
    jacobian (s+1, 6, n): the geometric Jacobian at each row (world frame, rows [v; omega]).
    desired: the `DesiredPath` being tracked.
    tracking_error (s+1,) m: ``|p - p_desired|`` (h1, eq. 7).
    orientation_error (s+1,) rad: angle of ``R_desired R^T``.
    null_space_trace (s,): ``trace(I - J+ J)``; equals the null space's dimension (n - 6 for a
      full-rank 6 x n J), the projector's rank check.
    manipulability (s,): ``sqrt(det(J J^T + l^2 I))`` per cycle, a distance-to-singularity check.
    A diverged path (a weight that blows the joints up) has NaN rows from the first bad cycle
    on: `first_nonfinite_row` finds it and `constraint_report` flags it.
    """

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    tau: jax.Array
    weights: jax.Array
    position: jax.Array
    rotation: jax.Array
    jacobian: jax.Array
    desired: DesiredPath
    tracking_error: jax.Array
    orientation_error: jax.Array
    null_space_trace: jax.Array
    manipulability: jax.Array

    @property
    def t(self):
        """(s+1,) seconds."""
        return self.desired.t

    @property
    def motion(self) -> Motion:
        return Motion(self.q, self.qd, self.qdd, self.tau)


def weight_schedule(weights, cycles: int, n: int):
    """Broadcast a weight schedule to the diagonal of W per cycle, (cycles, n).

    ``weights``: a scalar (the paper's constant ``W = w I``), an array (cycles,) (one scalar w per
    cycle, e.g. a fitted curve, eq. 24) or (cycles, n) (a diagonal W per cycle).
    """
    w = jnp.asarray(weights)
    if w.ndim == 0:
        return jnp.broadcast_to(w, (cycles, n))
    if w.shape == (cycles,):
        return jnp.broadcast_to(w[:, None], (cycles, n))
    if w.shape == (cycles, n):
        return w
    raise ValueError(
        f"weights: must be a scalar, shape ({cycles},) or ({cycles}, {n}); got shape {w.shape}"
    )


def task_increments(desired: DesiredPath):
    """Feed-forward task-space step per cycle, (s, 6): position difference and the world-frame
    rotation vector from one desired orientation to the next."""
    dp = desired.position[1:] - desired.position[:-1]
    dr = jax.vmap(geometry.rotation_error)(desired.rotation[1:], desired.rotation[:-1])
    return jnp.concatenate([dp, dr], axis=1)


def plan_step(robot: Arm, settings: PlanSettings, theta_tilde, q, dx, w, p_desired,
              R_desired):
    """One control cycle from joint variables q (n,) rad (eq. 21): the feed-forward task step
    dx (6,) (plus, closed loop, the pose error to the desired pose p_desired (3,), R_desired
    (3, 3) at this row), the null-space term with weights w (n,) (or a scalar).

    Returns ``(q_next, T, J, trace(I - J+ J), manipulability)`` with T (4, 4) and J (6, n) at q.
    """
    T, J = fk_and_jacobian(robot, q)
    Jp, L = geometry.damped_pinv_and_chol(J, settings.damping)
    if settings.mode == "closed":
        err = jnp.concatenate([p_desired - T[:3, 3],
                               geometry.rotation_error(R_desired, T[:3, :3])])
        dx = dx + settings.gain * err
    N = jnp.eye(robot.n, dtype=J.dtype) - Jp @ J
    scale = settings.h_scale
    if robot.has_prismatic:
        # h_unit is the unit of an angle: a prismatic joint's variable stays in metres (static
        # mask; an all-revolute arm multiplies by the scalar as before).
        scale = jnp.where(jnp.asarray(robot.prismatic), jnp.ones((), J.dtype), scale)
    h = -w * (q - theta_tilde) * scale
    dq = Jp @ dx + N @ h
    return q + dq, T, J, jnp.trace(N), jnp.prod(jnp.diagonal(L))


@jax.jit
def plan(robot: Arm, task: Task, W, theta_tilde, settings: PlanSettings) -> PlannedPath:
    """The planner kernel: W (s, n) the diagonal of W per cycle, theta_tilde (n,) rad.

    Pure and jitted; no validation (see `plan_path`). Every argument is a pytree, so it
    differentiates and vmaps over any of them; it compiles once per shape and static setting.
    """
    desired = desired_path(robot, task)

    def step(q, inputs):
        q_next, T, J, ntrace, manip = plan_step(robot, settings, theta_tilde, q, *inputs)
        return q_next, (q_next, T, J, ntrace, manip)

    inputs = (task_increments(desired), W, desired.position[:-1], desired.rotation[:-1])
    q_end, (qs, Ts, Js, ntrace, manip) = jax.lax.scan(step, task.q0, inputs)
    # The scan already has the pose and Jacobian at every row but the last: reuse them rather
    # than run the chain again (its gradient dominates compile time).
    T_end, J_end = fk_and_jacobian(robot, q_end)
    T_all = jnp.concatenate([Ts, T_end[None]], axis=0)
    jac = jnp.concatenate([Js, J_end[None]], axis=0)
    q = jnp.concatenate([task.q0[None], qs], axis=0)
    m = motion(robot, q, task.dt_s)
    position, rotation = T_all[:, :3, 3], T_all[:, :3, :3]
    tracking = geometry.safe_norm(position - desired.position)
    orient = geometry.safe_norm(jax.vmap(geometry.rotation_error)(desired.rotation, rotation))
    return PlannedPath(*m, W, position, rotation, jac, desired, tracking, orient, ntrace, manip)


def plan_path(
    robot: Arm,
    task: Task,
    weights=0.0,
    *,
    mode: str = "open",
    theta_tilde=None,
    h_unit: str = "rad",
    gain: float = 1.0,
    damping: float = 1e-4,
    check: bool = True,
) -> PlannedPath:
    """Plan the joint path for ``task`` with the null-space weight schedule ``weights``.

    robot, task: the arm and the task (pytrees; differentiable).
    weights: scalar, (cycles,) or (cycles, n) diagonal of W per cycle, dimensionless per cycle
      (see the module docstring for units; ``h_unit="deg"`` for the degrees reading). With one
      redundant joint (a full-rank 6 x 7 J) the null space is a line, so a diagonal W reaches
      nothing a per-cycle scalar w cannot: it only reparameterises the step along that line.
    mode, h_unit, gain, damping: the `PlanSettings`.
    theta_tilde: (n,) rad, the least-error angles the null-space term pulls toward; default 0
      (the paper's statement), or ``joint_errors.theta_tilde(model, robot)``.
    check: validate inputs and the task against the robot first (off inside jit/grad loops).

    Returns a `PlannedPath`; ``path.q`` is (cycles + 1, n) radians and ``path.tracking_error``
    (cycles + 1,) metres.
    """
    settings = PlanSettings(mode, h_unit, gain, damping)
    if check:
        check_task(robot, task)
        # Traced weights (jax.grad / jit over the schedule, the optimiser's use) cannot be
        # inspected; check only concrete ones rather than fail in np.asarray.
        if not isinstance(weights, jax.core.Tracer):
            w = np.asarray(weights)
            if not np.all(np.isfinite(w)):
                raise ValueError("weights: must be finite")
    # Cast before deriving theta_tilde's dtype, and give theta_tilde the same dtype: otherwise a
    # float32 or integer input changes plan's argument types and forces a retrace/recompile.
    W = jnp.asarray(weight_schedule(weights, task.cycles, robot.n), dtype=jnp.result_type(float))
    if theta_tilde is None:
        theta_tilde = jnp.zeros(robot.n, dtype=W.dtype)
    theta_tilde = jnp.asarray(theta_tilde, dtype=W.dtype)
    if theta_tilde.shape != (robot.n,):
        raise ValueError(f"theta_tilde: must have shape ({robot.n},), got {theta_tilde.shape}")
    return plan(robot, task, W, theta_tilde, settings)


def first_nonfinite_row(path) -> int | None:
    """The first row of ``path.q`` that is not finite (a diverged plan), or None."""
    bad = ~np.all(np.isfinite(np.asarray(path.q)), axis=1)
    return int(np.argmax(bad)) if bad.any() else None


# --------------------------------------------------------------------------- constraints


class Violation(NamedTuple):
    """One violated constraint: which, which joint (1-based, None for task-space), which cycles
    (row indices), and the worst excess in the constraint's unit (NaN for a diverged path)."""

    constraint: str
    joint: int | None
    cycles: list
    max_excess: float
    unit: str

    def as_dict(self) -> dict:
        return {"constraint": self.constraint, "joint": self.joint,
                "cycles": [int(c) for c in self.cycles], "max_excess": float(self.max_excess),
                "unit": self.unit}


CONSTRAINTS = ("angle", "velocity", "torque", "acceleration", "tracking")
_UNITS = {"angle": "rad", "velocity": "rad/s", "torque": "N m", "acceleration": "rad/s^2",
          "tracking": "m"}


def _has_acceleration_limit(robot: Arm) -> bool:
    """Whether the margins carry ``acceleration``: the robot states a finite ``qdd_max``
    somewhere, or its limits are traced (inside jit the values are unknown, and a traced
    program must have one structure whatever they are; an unlimited joint's margin is inf,
    which is never a violation nor a penalty)."""
    qdd = robot.qdd_max
    return is_traced(qdd) or bool(np.any(np.isfinite(np.asarray(qdd))))


def constraint_margins(robot: Arm, motion: Motion, tracking_error=None,
                       tracking_tolerance_m=None) -> dict:
    """Signed margins (negative = violated) of every constraint, per cycle and joint.

    ``angle`` (s+1, n) rad (eq. 4, both sides: distance to the nearer limit), ``velocity`` (s, n)
    rad/s (eq. 5), ``torque`` (s, n) N m (eq. 6, ``|tau| <= tau_rated``), ``acceleration``
    (s, n) rad/s^2 (``|qdd| <= qdd_max``, the robot's own joint acceleration limit; present only
    when it is finite for some joint, or traced: `_has_acceleration_limit`) and, when a tracking
    error (s+1,) m and its tolerance are given, ``tracking`` (s+1,) m (h1, eq. 7). The torque
    margin stays its own: together the two hold ``|qdd| <= Arm.acceleration_limit()``. The
    paper has no h2 force target for an unloaded transfer; it is not modelled.
    """
    out = {
        "angle": jnp.minimum(motion.q - robot.q_min[None, :], robot.q_max[None, :] - motion.q),
        "velocity": robot.qd_max[None, :] - jnp.abs(motion.qd),
        "torque": robot.tau_rated[None, :] - jnp.abs(motion.tau),
    }
    if _has_acceleration_limit(robot):
        out["acceleration"] = robot.qdd_max[None, :] - jnp.abs(motion.qdd)
    if tracking_error is not None:
        out["tracking"] = tracking_tolerance_m - tracking_error
    return out


def path_margins(robot: Arm, task: Task, path: PlannedPath) -> dict:
    """`constraint_margins` of a planned path, tracking included (the task's tolerance)."""
    return constraint_margins(robot, path.motion, path.tracking_error, task.tracking_tolerance_m)


def violations(margins: dict) -> list[Violation]:
    """Every violated constraint of a margins dict, as a list of `Violation` (empty when
    feasible). Non-finite margins (a diverged path) are violations with NaN excess."""
    out = []
    for name, m in margins.items():
        m = np.asarray(m)
        cols = [(None, m)] if m.ndim == 1 else [(j + 1, m[:, j]) for j in range(m.shape[1])]
        for joint, col in cols:
            bad = np.nonzero(~(col >= 0) & ~np.isposinf(col))[0]  # NaN counts as violated
            if bad.size:
                worst = float(-np.min(col[bad])) if np.all(np.isfinite(col[bad])) else math.nan
                out.append(Violation(name, joint, bad.tolist(), worst, _UNITS[name]))
    return out


def constraint_report(robot: Arm, task: Task, path: PlannedPath) -> list[Violation]:
    """Every violated constraint of a planned path (`violations` of `path_margins`)."""
    return violations(path_margins(robot, task, path))


def constraint_penalty(robot: Arm, margins: dict, tracking_tolerance_m=None, *,
                       which=CONSTRAINTS):
    """Differentiable penalty: sum over constraints of ``sum(relu(-margin / scale)^2)``.

    Each margin is scaled by its own bound (the tracking tolerance, the limit's magnitude) so the
    terms are dimensionless; infinite limits contribute nothing. ``margins`` from
    `constraint_margins` / `path_margins`; constraints missing from it are skipped.
    """
    scales = {
        "angle": jnp.maximum(robot.q_max - robot.q_min, 1e-9),
        "velocity": robot.qd_max,
        "torque": robot.tau_rated,
        "acceleration": robot.qdd_max,
        "tracking": tracking_tolerance_m,
    }
    total = 0.0
    for name in which:
        if name not in margins:
            continue
        m, s = margins[name], jnp.asarray(scales[name])
        if s.ndim == 1:  # per-joint scale against (s, n) margins: explicit row, no rank promotion
            s = s[None, :]
        finite = jnp.isfinite(m)
        v = jnp.where(finite, jax.nn.relu(-jnp.where(finite, m, 0.0) / s), 0.0)
        total = total + jnp.sum(v * v)
    return total


# --------------------------------------------------------------------------- feasible interval


_BATCH = 33  # constant weights planned per vmapped batch in the feasible-interval search


class FeasibleInterval(NamedTuple):
    """The widest interval ``[low, high]`` around w = 0 of constant weights whose planned path
    meets every constraint in ``constraints`` (the tracking one at ``threshold_m``);
    ``baseline_error_m`` is the w = 0 path's maximum tracking error."""

    low: float
    high: float
    threshold_m: float
    baseline_error_m: float
    evaluations: int
    constraints: tuple = ("tracking",)


@jax.jit
def _feasible_batch(robot, task, ws, theta_tilde, settings, threshold_m, checked):
    """For constant weights ws (m,): (feasible (m,) bool, max tracking error (m,) m), feasible
    under the constraints whose entry of ``checked`` ((len(CONSTRAINTS),) bool, in the order of
    `CONSTRAINTS`) is set. A traced mask, not a static tuple: every choice of constraints (the
    all-constraint and the tracking-only interval) shares one compiled program."""
    def one(w):
        W = jnp.full((task.cycles, robot.n), w)
        path = plan(robot, task, W, theta_tilde, settings)
        margins = constraint_margins(robot, path.motion, path.tracking_error, threshold_m)
        # NaN (a diverged plan) compares False: infeasible.
        met = jnp.stack([jnp.all(margins[c] >= 0) for c in CONSTRAINTS])
        return jnp.all(met | ~checked), jnp.max(path.tracking_error)
    return jax.vmap(one)(ws)


def feasible_interval(
    robot: Arm,
    task: Task,
    settings: PlanSettings | None = None,
    *,
    theta_tilde=None,
    constraints: tuple = CONSTRAINTS,
    threshold_m: float | None = None,
    w_max: float = 1.0,
    rel_tol: float = 1e-4,
) -> FeasibleInterval:
    """Search (not hard-code) the feasible interval of a constant w (section 5.2, eq. 13).

    constraints: which of `CONSTRAINTS` a feasible path must meet (eq. 4-8: angle, velocity,
      torque, the robot's acceleration limit and tracking by default; ``("tracking",)`` is the tracking-only interval).
    threshold_m: the tracking tolerance (default the task's).
    Each side is bracketed on a logarithmic grid from ``w_max * 1e-8`` to ``w_max``, evaluated as
    one vmapped batch of plans, then the bracket is refined by batched grid search until its
    width is below ``rel_tol`` of its end. Assumes the first crossing outward from 0 bounds the
    interval (a narrower infeasible spike between grid points can be missed). A side on which no
    grid point is infeasible ends at ``+-w_max``.
    """
    settings = PlanSettings() if settings is None else settings
    constraints = tuple(constraints)
    unknown = [c for c in constraints if c not in CONSTRAINTS]
    if unknown or not constraints:
        raise ValueError(f"constraints: must be a non-empty subset of {CONSTRAINTS}, got "
                         f"{constraints}")
    check_task(robot, task)
    thr = task.tracking_tolerance_m if threshold_m is None else float(threshold_m)
    if not thr > 0:
        raise ValueError(f"threshold_m: must be > 0, got {threshold_m!r}")
    if not w_max > 0:
        raise ValueError(f"w_max: must be > 0, got {w_max!r}")
    tt = jnp.zeros(robot.n) if theta_tilde is None else jnp.asarray(theta_tilde)
    checked = jnp.asarray([c in constraints for c in CONSTRAINTS])
    evals = 0

    def feasible(ws):
        # Every batch is padded to one size, so the vmapped planner compiles once.
        nonlocal evals
        evals += len(ws)
        padded = np.zeros(_BATCH)
        padded[: len(ws)] = ws
        ok, err = _feasible_batch(robot, task, jnp.asarray(padded), tt, settings,
                                  jnp.asarray(thr), checked)
        return np.asarray(ok)[: len(ws)], np.asarray(err)[: len(ws)]

    ok0, err0 = feasible(np.zeros(1))
    base = float(err0[0])
    if not ok0[0]:
        return FeasibleInterval(0.0, 0.0, thr, base, evals, constraints)
    ends = []
    for sign in (1.0, -1.0):
        grid = sign * w_max * np.logspace(-8, 0, _BATCH)
        bad = np.nonzero(~feasible(grid)[0])[0]
        if not bad.size:
            ends.append(sign * w_max)
            continue
        i = int(bad[0])
        lo, hi = (0.0 if i == 0 else grid[i - 1]), grid[i]
        while abs(hi - lo) > rel_tol * abs(hi):
            g = np.linspace(lo, hi, _BATCH)
            j = int(np.nonzero(~feasible(g)[0])[0][0])
            lo, hi = g[j - 1], g[j]
        ends.append(float(lo))
    return FeasibleInterval(float(ends[1]), float(ends[0]), thr, base, evals, constraints)


__all__ = [
    "PlanSettings",
    "Motion",
    "PlannedPath",
    "motion",
    "plan",
    "plan_step",
    "plan_path",
    "weight_schedule",
    "first_nonfinite_row",
    "constraint_margins",
    "path_margins",
    "violations",
    "constraint_report",
    "constraint_penalty",
    "feasible_interval",
    "FeasibleInterval",
    "Violation",
    "CONSTRAINTS",
]
