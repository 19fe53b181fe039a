"""The planned joint path: null-space resolved-rate control over the task (eq. 20-21), and the
constraints on it (eq. 4-8).

One jitted ``lax.scan`` over control cycles, differentiable with respect to the weight schedule,
the start configuration, the target and the robot's DH parameters.

Units (PAPER_NOTES 3). Each cycle the joint increment is

    dq_k = J+ dx_k + (I - J+ J) h_k,    h_k = -W_k (q_k - theta_tilde)

with q in radians, so ``h`` is a joint increment in radians per cycle and ``w`` is a
dimensionless fraction per cycle (w = 0.01 pulls the null-space component 1 % of the way to
``theta_tilde`` each cycle). ``h_unit="deg"`` takes the other reading, q in degrees inside h with
the result applied as radians, i.e. ``w_deg = w_rad * pi / 180``. Eq. 21 prints ``J^-1`` and
``(I - J^T J)``; we use the damped pseudo-inverse ``J+`` and the projector ``I - J+ J``.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry
from .kinematics import ee_position, fk_and_jacobian
from .robot import DHRobot
from .tasks import DesiredPath, Task, check_task, desired_path

MODES = ("open", "closed")
H_UNITS = {"rad": 1.0, "deg": 180.0 / math.pi}


class Path(NamedTuple):
    """A planned path of s cycles for an n-joint arm (row k is time ``k dt``).

    q (s+1, n) rad: the start and the joint variables after each cycle.
    qd (s, n) rad/s: ``(q_{k+1} - q_k) / dt``, the velocity during cycle k.
    qdd (s, n) rad/s^2: backward difference of qd, starting from rest (eq. 18 corrected).
    tau (s, n) N m: ``I_r * qdd`` (the paper's torque model, eq. 6, 18).
    weights (s, n): the W schedule used (the diagonal of W per cycle).
    position (s+1, 3) m and rotation (s+1, 3, 3): the actual end-effector pose.
    jacobian (s+1, 6, n): the geometric Jacobian at each row (world frame, rows [v; omega]).
    desired: the `DesiredPath` being tracked.
    tracking_error (s+1,) m: ``|p - p_desired|`` (h1, eq. 7).
    orientation_error (s+1,) rad: angle of ``R_desired R^T``.
    null_space_trace (s,): ``trace(I - J+ J)``; equals the null space's dimension (n - 6 for a
      full-rank 6 x n J), the projector's rank check.
    manipulability (s,): ``sqrt(det(J J^T + l^2 I))`` per cycle, a distance-to-singularity check.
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


def _task_increments(desired: DesiredPath):
    """Feed-forward task-space step per cycle, (s, 6): position difference and the world-frame
    rotation vector from one desired orientation to the next."""
    dp = desired.position[1:] - desired.position[:-1]
    dr = jax.vmap(geometry.rotation_error)(desired.rotation[1:], desired.rotation[:-1])
    return jnp.concatenate([dp, dr], axis=1)


@partial(jax.jit, static_argnames=("mode",))
def _plan(robot, task, W, theta_tilde, h_scale, gain, damping, *, mode):
    desired = desired_path(robot, task)
    dx_ff = _task_increments(desired)
    n = robot.n
    eye = jnp.eye(n, dtype=W.dtype)

    def step(q, inputs):
        dx, w, p_now, R_now = inputs
        T, J = fk_and_jacobian(robot, q)
        Jp, L = geometry.damped_pinv_and_chol(J, damping)
        if mode == "closed":
            # CLIK: the feed-forward step plus the current pose error times the gain
            # (gain = 1 removes the whole error in one cycle, to first order).
            err = jnp.concatenate([
                p_now - T[:3, 3],
                geometry.rotation_error(R_now, T[:3, :3]),
            ])
            dx = dx + gain * err
        N = eye - Jp @ J
        h = -w * (q - theta_tilde) * h_scale
        dq = Jp @ dx + N @ h
        return q + dq, (q + dq, T, J, jnp.trace(N), jnp.prod(jnp.diagonal(L)))

    inputs = (dx_ff, W, desired.position[:-1], desired.rotation[:-1])
    q_end, (qs, Ts, Js, ntrace, manip) = jax.lax.scan(step, task.q0, inputs)
    # The scan already has the pose and Jacobian at every row but the last: reuse them rather
    # than run the chain again (its gradient dominates compile time).
    T_end, J_end = fk_and_jacobian(robot, q_end)
    T_all = jnp.concatenate([Ts, T_end[None]], axis=0)
    jac = jnp.concatenate([Js, J_end[None]], axis=0)
    q = jnp.concatenate([task.q0[None], qs], axis=0)
    dt = task.dt_s
    qd = (q[1:] - q[:-1]) / dt
    qdd = jnp.diff(jnp.concatenate([jnp.zeros_like(qd[:1]), qd], axis=0), axis=0) / dt
    tau = robot.I_r[None, :] * qdd  # explicit row: no implicit rank promotion
    position, rotation = T_all[:, :3, 3], T_all[:, :3, :3]
    e = position - desired.position
    tracking = geometry.safe_norm(e)
    orient = geometry.safe_norm(jax.vmap(geometry.rotation_error)(desired.rotation, rotation))
    return Path(q, qd, qdd, tau, W, position, rotation, jac, desired, tracking, orient, ntrace,
                manip)


def plan_path(
    robot: DHRobot,
    task: Task,
    weights=0.0,
    *,
    mode: str = "open",
    theta_tilde=None,
    h_unit: str = "rad",
    gain: float = 1.0,
    damping: float = 1e-4,
    check: bool = True,
) -> Path:
    """Plan the joint path for ``task`` with the null-space weight schedule ``weights``.

    robot, task: the arm and the task (pytrees; differentiable).
    weights: scalar, (cycles,) or (cycles, n) diagonal of W per cycle, dimensionless per cycle
      (see the module docstring for units; ``h_unit="deg"`` for the degrees reading). With one
      redundant joint (a full-rank 6 x 7 J) the null space is a line, so a diagonal W reaches
      nothing a per-cycle scalar w cannot: it only reparameterises the step along that line.
    mode: ``"open"`` (the paper's: integrate the feed-forward Cartesian step, so the null-space
      term and the discretisation make the path drift) or ``"closed"`` (CLIK: feed back the pose
      error each cycle with ``gain`` in (0, 2)).
    theta_tilde: (n,) rad, the least-error angles the null-space term pulls toward; default 0
      (the paper's statement), or ``error_model.theta_tilde(robot)``.
    damping: lambda of the damped pseudo-inverse.
    check: validate inputs and the task against the robot first (off inside jit/grad loops).

    Returns a `Path` (see its docstring); ``path.q`` is (cycles + 1, n) radians and
    ``path.tracking_error`` (cycles + 1,) metres.
    """
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    if h_unit not in H_UNITS:
        raise ValueError(f"h_unit: must be one of {tuple(H_UNITS)}, got {h_unit!r}")
    if check:
        check_task(robot, task)
        if not (0.0 < float(gain) < 2.0):
            raise ValueError(f"gain: must be in (0, 2), got {gain!r}")
        if not float(damping) >= 0.0:
            raise ValueError(f"damping: must be >= 0, got {damping!r}")
        # Traced weights (jax.grad / jit over the schedule, the optimiser's use) cannot be
        # inspected; check only concrete ones rather than fail in np.asarray.
        if not isinstance(weights, jax.core.Tracer):
            w = np.asarray(weights)
            if not np.all(np.isfinite(w)):
                raise ValueError("weights: must be finite")
    # Cast before deriving theta_tilde's dtype, and give theta_tilde the same dtype: otherwise a
    # float32 or integer input changes _plan's argument types and forces a retrace/recompile.
    W = jnp.asarray(weight_schedule(weights, task.cycles, robot.n), dtype=jnp.result_type(float))
    if theta_tilde is None:
        theta_tilde = jnp.zeros(robot.n, dtype=W.dtype)
    theta_tilde = jnp.asarray(theta_tilde, dtype=W.dtype)
    if theta_tilde.shape != (robot.n,):
        raise ValueError(f"theta_tilde: must have shape ({robot.n},), got {theta_tilde.shape}")
    return _plan(robot, task, W, theta_tilde, H_UNITS[h_unit], gain, damping, mode=mode)


# --------------------------------------------------------------------------- constraints


class Violation(NamedTuple):
    """One violated constraint: which, which joint (1-based, None for task-space), which cycles
    (row indices), and the worst excess in the constraint's unit."""

    constraint: str
    joint: int | None
    cycles: list
    max_excess: float
    unit: str

    def as_dict(self) -> dict:
        return {"constraint": self.constraint, "joint": self.joint,
                "cycles": [int(c) for c in self.cycles], "max_excess": float(self.max_excess),
                "unit": self.unit}


def constraint_margins(robot: DHRobot, task: Task, path: Path) -> dict:
    """Signed margins (negative = violated) of every constraint, per cycle and joint.

    ``angle`` (s+1, n) rad (eq. 4, both sides: distance to the nearer limit), ``velocity`` (s, n)
    rad/s (eq. 5), ``torque`` (s, n) N m (eq. 6, ``|tau| <= tau_rated``), ``tracking`` (s+1,) m
    (h1, eq. 7). The paper has no h2 force target for an unloaded transfer; it is not modelled.
    """
    # Per-joint limits (n,) against per-cycle rows (s, n): broadcast explicitly ([None, :]),
    # never by implicit rank promotion.
    angle = jnp.minimum(path.q - robot.q_min[None, :], robot.q_max[None, :] - path.q)
    velocity = robot.qd_max[None, :] - jnp.abs(path.qd)
    torque = robot.tau_rated[None, :] - jnp.abs(path.tau)
    tracking = task.tracking_tolerance_m - path.tracking_error
    return {"angle": angle, "velocity": velocity, "torque": torque, "tracking": tracking}


_UNITS = {"angle": "rad", "velocity": "rad/s", "torque": "N m", "tracking": "m"}


def constraint_report(robot: DHRobot, task: Task, path: Path) -> list[Violation]:
    """Every violated constraint, as a list of `Violation` (empty when the path is feasible)."""
    out = []
    for name, m in constraint_margins(robot, task, path).items():
        m = np.asarray(m)
        if m.ndim == 1:
            bad = np.nonzero(m < 0)[0]
            if bad.size:
                out.append(Violation(name, None, bad.tolist(), float(-m.min()), _UNITS[name]))
            continue
        for j in range(m.shape[1]):
            bad = np.nonzero(m[:, j] < 0)[0]
            if bad.size:
                out.append(Violation(name, j + 1, bad.tolist(), float(-m[:, j].min()), _UNITS[name]))
    return out


def constraint_penalty(robot: DHRobot, task: Task, path: Path, *, which=("angle", "velocity",
                       "torque", "tracking")):
    """Differentiable penalty: sum over constraints of ``sum(relu(-margin / scale)^2)``.

    Each margin is scaled by its own bound (the tracking tolerance, the limit's magnitude) so the
    terms are dimensionless; infinite limits contribute nothing.
    """
    margins = constraint_margins(robot, task, path)
    scales = {
        "angle": jnp.maximum(robot.q_max - robot.q_min, 1e-9),
        "velocity": robot.qd_max,
        "torque": robot.tau_rated,
        "tracking": task.tracking_tolerance_m,
    }
    total = 0.0
    for name in which:
        m, s = margins[name], scales[name]
        s = jnp.asarray(s)
        if s.ndim == 1:  # per-joint scale against (s, n) margins: explicit row, no rank promotion
            s = s[None, :]
        finite = jnp.isfinite(m)
        v = jnp.where(finite, jax.nn.relu(-jnp.where(finite, m, 0.0) / s), 0.0)
        total = total + jnp.sum(v * v)
    return total


# --------------------------------------------------------------------------- feasible interval


_BATCH = 33  # constant weights planned per vmapped batch in the feasible-interval search


class FeasibleInterval(NamedTuple):
    """The widest interval ``[low, high]`` around w = 0 of constant weights whose path keeps the
    maximum tracking error under ``threshold_m``; ``baseline_error_m`` is the w = 0 maximum."""

    low: float
    high: float
    threshold_m: float
    baseline_error_m: float
    evaluations: int


@partial(jax.jit, static_argnames=("mode",))
def _max_tracking_error(robot, task, ws, theta_tilde, h_scale, gain, damping, *, mode):
    def one(w):
        W = jnp.full((task.cycles, robot.n), w)
        return jnp.max(_plan(robot, task, W, theta_tilde, h_scale, gain, damping, mode=mode)
                       .tracking_error)
    return jax.vmap(one)(ws)


def feasible_interval(
    robot: DHRobot,
    task: Task,
    *,
    mode: str = "open",
    theta_tilde=None,
    h_unit: str = "rad",
    threshold_m: float | None = None,
    w_max: float = 1.0,
    rel_tol: float = 1e-4,
    gain: float = 1.0,
    damping: float = 1e-4,
) -> FeasibleInterval:
    """Search (not hard-code) the feasible interval of a constant w (section 5.2).

    Each side is bracketed on a logarithmic grid from ``w_max * 1e-8`` to ``w_max``, evaluated as
    one vmapped batch of plans, then the bracket is refined by batched grid search until its
    width is below ``rel_tol`` of its end. Assumes the first crossing outward from 0 bounds the
    interval (a narrower infeasible spike between grid points can be missed). A side on which no
    grid point is infeasible ends at ``+-w_max``.
    """
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    check_task(robot, task)
    thr = task.tracking_tolerance_m if threshold_m is None else float(threshold_m)
    if not thr > 0:
        raise ValueError(f"threshold_m: must be > 0, got {threshold_m!r}")
    if not w_max > 0:
        raise ValueError(f"w_max: must be > 0, got {w_max!r}")
    tt = jnp.zeros(robot.n) if theta_tilde is None else jnp.asarray(theta_tilde)
    scale = H_UNITS[h_unit]
    evals = 0

    def err(ws):
        # Every batch is padded to one size, so the vmapped planner compiles once.
        nonlocal evals
        evals += len(ws)
        padded = np.zeros(_BATCH)
        padded[: len(ws)] = ws
        e = _max_tracking_error(robot, task, jnp.asarray(padded), tt, scale, gain, damping,
                                mode=mode)
        return np.asarray(e)[: len(ws)]

    base = float(err(np.zeros(1))[0])
    if not base < thr:
        return FeasibleInterval(0.0, 0.0, thr, base, evals)
    ends = []
    for sign in (1.0, -1.0):
        grid = sign * w_max * np.logspace(-8, 0, _BATCH)
        e = err(grid)
        bad = np.nonzero(~(e < thr))[0]  # NaN counts as infeasible
        if not bad.size:
            ends.append(sign * w_max)
            continue
        i = int(bad[0])
        lo, hi = (0.0 if i == 0 else grid[i - 1]), grid[i]
        while abs(hi - lo) > rel_tol * abs(hi):
            g = np.linspace(lo, hi, _BATCH)
            e = err(g)
            bad = np.nonzero(~(e < thr))[0]
            j = int(bad[0])
            lo, hi = g[j - 1], g[j]
        ends.append(float(lo))
    return FeasibleInterval(float(ends[1]), float(ends[0]), thr, base, evals)


__all__ = [
    "Path",
    "plan_path",
    "weight_schedule",
    "constraint_margins",
    "constraint_report",
    "constraint_penalty",
    "feasible_interval",
    "FeasibleInterval",
    "Violation",
    "ee_position",
]
