"""Point-to-point tasks with a free path (beyond the paper; its conclusion names this lever).

In a point-to-point task only the start configuration (at rest), the target pose and the stop
there (at rest) are fixed, so the joint path's whole shape is free. Two methods optimise it for
reliability at a threshold:

``method="increments"`` (the default for white joint errors)
    The path is its per-cycle joint increments: per joint, the moving average (width ``w``,
    `smoothing_windows`) of squashed pre-increments,

        x_k = A_k tanh(v_k - lam)  (k < s - w + 1, else 0),   A_k = a e_k,
        a = dt qd_max (1 - 1e-9),   dq_k = mean(x_{k-w+1..k}),   q_k = q0 + sum_{i<=k} dq_i,

    with e_k the rest envelope (`free_path_bound.rest_envelope`): 0 in the first and the last
    cycle of the horizon, 1 in between (the opt-in ``rest_ramp_s`` makes it rise from 0 over
    that time and fall back before the end instead; the robot has no such limit, so it is off
    by default). So the speed limit holds by construction, the arm is at rest in its first and
    last cycle (``qd_0 = qd_{s-1} = 0``, the planner's ``qd``), and so does the acceleration
    limit ``|dq_k - dq_{k-1}| <= b = dt^2 min(qdd_max, tau_rated / I_r)`` (`step_limits`: the
    robot's own acceleration limit and its torque limit through ``tau = I_r qdd``, from rest
    and to rest, on the backward differences `planning.motion` checks): w is the smallest
    width with ``2 a / w <= 0.9 b``, 1 (no smoothing) where the acceleration cannot bind, as on
    the paper arm (2 a / b = 0.07). The per-joint shift ``lam`` (n,) solves
    ``sum_k x_k = q_e - q0`` (a monotone scalar equation per joint: bisection, with its implicit
    derivative), so *every* iterate ends exactly on the end configuration ``q_e``, which moves
    along the target's self-motion manifold (a coordinate t along its null direction, polished
    back onto the target by Newton steps inside the loss, re-centred between L-BFGS rounds).
    The joint limits and the reach of ``q_e`` are penalties. The objective is the exact
    white-noise linearised reliability ``R = prod_k P(|e_k| < l)`` (the `gaussian_ball`
    quadrature, `gaussian_ball.ball_exceedance`: the value of
    `gaussian_ball.path_reliability`), deterministic, without sampling noise,
    differentiable, minimised as ``-log R`` by L-BFGS (scipy's, on a jitted value and gradient).

    Starts. What matters most is where the path goes early (the per-cycle failure is largest
    near q0) and where it ends (the last cycles sit near the end configuration). So: per-cycle
    targets, the maximisers of the bound (`free_path_bound`, or a quick 4-start version of it);
    end configurations, the tracking path's and the best found on the target pose
    (`end_candidates`: inverse kinematics from random starts, then an ascent of the per-cycle
    reliability along the self-motion manifold); for each end, `feasible_path` towards it from
    the targets and from the tracking path, each meeting every limit exactly. L-BFGS runs from
    the ``lbfgs_starts`` most reliable of these, and the best result meeting every limit is
    returned.
``method="sine"``
    A smooth family ``q(t) = q0 + sigma(t) dq + sum_j sin(j pi sigma(t)) c_j`` with the
    task's trapezoid ``sigma`` (zero slope at both ends), on the smoothed Monte Carlo estimate
    (`soft_reliability.smoothed_reliability`) with Adam. It serves the samplings other than
    white, where R does not factorise over cycles (``method="auto"`` picks it there).

On the paper task the increments method comes within a small fraction of a point of the bound
on any rest-to-rest free path under the robot's limits (`free_path_bound`; docs/performance.md
§12 has the figures), far above the sine family, whose trapezoid time law keeps the arm near
q0, where the per-cycle failure is largest, for its first seconds. `optimize_point_to_point_task` runs it from
a robot and a task alone (any arm, any target); `optimize_point_to_point` from an
`optimize.Problem`.
"""

from __future__ import annotations

import inspect
import math
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jax.flatten_util import ravel_pytree

from .._numerics import bisect
from ..arm import geometry
from ..accuracy import joint_errors
from .. import reliability as rel
from ..reliability.gaussian_ball import ball_exceedance
from .free_path_bound import FreePathBound, free_path_bound, log_exceedance
from .free_path_bound import position_covariance, predicted_reliability, ramp_cycles_of
from .free_path_bound import reach_profile, rest_envelope
from ..arm.kinematics import fk_and_jacobian, forward_kinematics
from ..optimize import Problem, evaluate, minimize
from ..motion.planning import constraint_margins, constraint_penalty, motion, plan_path, violations
from .soft_reliability import smoothed_reliability
from ..motion.tasks import check_task, trapezoid

METHODS = ("auto", "increments", "sine")
__all__ = ["FreePath", "IncrementPath", "PointToPointResult", "free_path_bound",
           "FreePathBound", "optimize_point_to_point", "optimize_point_to_point_task",
           "increment_path", "feasible_path", "joint_path", "fit_params", "polish_end",
           "target_error"]


# =========================================================================== shared pieces


def target_error(robot, task, q_end):
    """``(position error m, orientation error rad)`` of the end configuration to the target."""
    T = forward_kinematics(robot, q_end)
    e_p = geometry.safe_norm(task.target_position - T[:3, 3])
    e_r = geometry.safe_norm(geometry.rotation_error(task.target_rotation, T[:3, :3]))
    return e_p, e_r


@partial(jax.jit, static_argnames=("iterations",))
def polish_end(robot, task, q_end, *, iterations: int = 30):
    """Newton (pseudo-inverse) steps taking ``q_end`` onto the target pose: minimum-norm
    corrections, so the configuration moves as little as the target allows."""
    def body(q, _):
        T, J = fk_and_jacobian(robot, q)
        e = jnp.concatenate([task.target_position - T[:3, 3],
                             geometry.rotation_error(task.target_rotation, T[:3, :3])])
        return q + geometry.damped_pinv(J, 1e-9) @ e, None
    return jax.lax.scan(body, q_end, None, length=iterations)[0]


def _limit_margins(robot, task, q):
    # The joint limits only: a free path has no Cartesian path to track.
    return constraint_margins(robot, motion(robot, q, task.dt_s))


def _penalty(robot, task, q):
    return constraint_penalty(robot, _limit_margins(robot, task, q))


# =========================================================================== the sine family


class FreePath(NamedTuple):
    """Free-path parameters: end offset ``dq`` (n,) rad and shape coefficients ``c`` (K, n) rad."""

    dq: jax.Array
    c: jax.Array


def _basis(task, K):
    t = jnp.arange(task.cycles + 1) * task.dt_s
    sig = trapezoid(t, task.duration_s, task.accel_time_s)[0]
    j = jnp.arange(1, K + 1)
    return sig, jnp.sin(math.pi * sig[:, None] * j[None, :])  # (s+1,), (s+1, K)


def joint_path(task, params: FreePath):
    """The joint path (s+1, n) rad of sine-family ``params`` for ``task`` (start ``task.q0``)."""
    sig, B = _basis(task, params.c.shape[0])
    return task.q0[None, :] + sig[:, None] * params.dq[None, :] + B @ params.c


def fit_params(task, q_path, K: int) -> FreePath:
    """Least-squares sine-family parameters reproducing a given path (s+1, n) with the same end:
    used to start the optimisation from the planned (tracking) baseline."""
    sig, B = _basis(task, K)
    dq = q_path[-1] - task.q0
    resid = q_path - task.q0[None, :] - sig[:, None] * dq[None, :]
    c = jnp.linalg.lstsq(B, resid)[0]
    return FreePath(dq, c)


# Newton steps inside the loss: each iterate starts within a few steps of the target's
# self-motion manifold, where the quadratic convergence needs only a few.
_LOSS_POLISH_ITERATIONS = 8


@partial(jax.jit, static_argnames=("sampling",))
def _p2p_loss_and_grad(robot, task, model, u, scale, threshold_m, width_m, draws, target_tol,
                       weight, *, sampling):
    def f(u):
        params = jax.tree_util.tree_map(lambda x: x * scale, u)
        # The end is polished onto the target *inside* the loss, so every iterate (and its
        # gradient, which the Newton steps project onto the self-motion directions) reaches the
        # target: with the target only as a penalty, Adam's first step moves the end by
        # centimetres and the penalty swamps the reliability.
        q_end = polish_end(robot, task, task.q0 + params.dq, iterations=_LOSS_POLISH_ITERATIONS)
        params = FreePath(q_end - task.q0, params.c)
        q = joint_path(task, params)
        std = joint_errors.joint_std_along(model, q[1:])
        R = smoothed_reliability(robot, q[1:], std, draws, threshold_m, width_m=width_m,
                                 sampling=sampling)
        e_p, e_r = target_error(robot, task, q[-1])
        # After the polish the target terms are ~0; they guard iterates whose polish did not
        # converge.
        pen = _penalty(robot, task, q) + (e_p / target_tol) ** 2 + (e_r / target_tol) ** 2
        return -jnp.log(jnp.maximum(R, 1e-300)) + weight * pen, (R, _penalty(robot, task, q))
    return jax.value_and_grad(f, has_aux=True)(u)


def _optimize_sine(robot, task, model, base_q, threshold_m, *, basis, runs, width, sampling,
                   optimizer, max_steps, first_step_rad, target_tol_m, penalty_weight, key,
                   progress):
    s, n = task.cycles, robot.n
    p0 = fit_params(task, base_q, basis)
    scale = first_step_rad / 0.05  # Adam's default first step is 0.05 per scaled parameter
    draws = rel.standard_normal_draws(key, runs, s, n)
    if sampling == "systematic":
        draws = draws[:, 0]
    args = (jnp.asarray(scale), jnp.asarray(float(threshold_m)), jnp.asarray(width), draws,
            jnp.asarray(float(target_tol_m)), jnp.asarray(float(penalty_weight)))
    u0 = jax.tree_util.tree_map(lambda x: x / scale, p0)
    out = minimize(lambda u: _p2p_loss_and_grad(robot, task, model, u, *args, sampling=sampling),
                   u0, optimizer=optimizer, max_steps=max_steps, scale=scale,
                   history_names=("reliability", "penalty"), maximize=True, progress=progress)
    params = jax.tree_util.tree_map(lambda x: x * scale, out.params)
    q_end = polish_end(robot, task, task.q0 + params.dq)
    params = FreePath(q_end - task.q0, params.c)
    return params, np.asarray(joint_path(task, params)), out.history, out.steps


# =========================================================================== the increments family

# Relative margin under the speed limit: the increments are a tanh of at most 1, times
# a (1 - 1e-9), so the first differences of q stay under dt qd_max after rounding (the cumulative
# sum's rounding is ~1e-15 rad, the margin ~1e-11 rad on the paper arm).
_SPEED_MARGIN = 1e-9
# Penalty margins: the joint-angle penalty starts this far (rad) inside the limits, the reach
# penalty at this fraction of the pre-increments' reach; each grows as the square of the excess
# over the margin, in units of the margin, so it reaches the weight (100: 2000x a typical
# -log R) at the limit itself. A margin of 1e-3 would be too stiff: its curvature, 1e6 per
# rad^2, stalls scipy's line search at a limit. The torque limit holds by construction, the
# smoothing windows leaving this fraction of it usable (a torque penalty, with its kink at the
# margin, stalls the line search the same way).
_ANGLE_MARGIN_RAD = 0.02
_TORQUE_FRACTION = 0.9
_REACH_FRACTION = 0.99
# The optimiser starts at most this fraction of the speed limit (the tanh's slope at full speed
# would be 0: the start keeps a gradient); the optimum may then go all the way.
_START_SPEED_FRACTION = 0.995


class IncrementPath(NamedTuple):
    """Increment-family parameters: ``v`` (s, n), the unsquashed (pre-)increments, and ``end``
    (n,) rad, the end configuration (on the target). `increment_path` maps them to the path."""

    v: jax.Array
    end: jax.Array


def step_limits(robot, task):
    """``(a, b)`` (n,) rad per cycle: the largest increment ``dt qd_max (1 - 1e-9)`` and the
    largest change of the increment between cycles, ``dt^2 min(qdd_max, tau_rated / I_r)``
    (`Arm.acceleration_limit`: the robot's acceleration limit and its torque limit with the
    paper's ``tau = I_r qdd``, qdd by backward differences as `planning.motion` has it)."""
    dt = task.dt_s
    return (robot.qd_max * dt * (1.0 - _SPEED_MARGIN), robot.acceleration_limit() * dt * dt)


def smoothing_windows(robot, task) -> tuple:
    """Per-joint moving-average width (n ints) that makes any speed-feasible sequence of
    increments acceleration- and torque-feasible: ``w >= 2 a / (0.9 b)`` (`step_limits`; the
    mean of w steps of at most a changes by at most 2 a / w per cycle), 1 where the
    acceleration cannot bind (the paper arm: 2 a / b = 0.07)."""
    a, b = (np.asarray(x, dtype=float) for x in step_limits(robot, task))
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.ceil(2.0 * a / (_TORQUE_FRACTION * b) - 1e-12)
    w = np.clip(np.where(np.isfinite(w), w, 1.0), 1, task.cycles)
    return tuple(int(x) for x in w)


def _shift(ma, v, D, iterations: int = 100):
    """``lam`` (n,) with ``sum_k ma_k tanh(v_k - lam) = D`` (bisection; ``ma`` (s, n) the
    amplitudes, `amplitudes`), differentiable in v and D by the implicit function theorem (one
    Newton step from the converged root carries the exact first derivatives). Where
    ``|D| >= sum ma`` no root exists; lam then sits at its bracket's end (the reach penalty keeps
    iterates away from that)."""
    vs, Ds = jax.lax.stop_gradient(v), jax.lax.stop_gradient(D)
    lo, hi = bisect(lambda mid: jnp.sum(ma * jnp.tanh(vs - mid[None, :]), axis=0) > Ds,
                    jnp.min(vs, axis=0) - 40.0, jnp.max(vs, axis=0) + 40.0, iterations)
    lam = jax.lax.stop_gradient(0.5 * (lo + hi))
    slope = jax.lax.stop_gradient(jnp.sum(ma / jnp.cosh(vs - lam[None, :]) ** 2, axis=0))
    F = jnp.sum(ma * jnp.tanh(v - lam[None, :]), axis=0) - D
    return lam + F / jnp.maximum(slope, 1e-300)


def _window_arrays(s, windows):
    """Traced-friendly: the widths (n,) as an integer array (a pytree leaf, so arms with
    different widths share one compilation), the mask of used pre-increments (s, n) and the
    cumulative-sum rows bounding each moving average."""
    w = jnp.asarray(windows, dtype=jnp.int32)
    k = jnp.arange(s, dtype=jnp.int32)[:, None]
    mask = (k < (s - w + 1)[None, :]).astype(jnp.result_type(float))
    hi = jnp.broadcast_to(k + 1, (s, w.shape[0]))
    return w, mask, hi, jnp.maximum(hi - w[None, :], 0)


def rest_ramp_cycles(task, rest_ramp_s=None) -> float:
    """The opt-in speed ramp in cycles, ``rest_ramp_s / dt`` (None or 0: no ramp, the
    default). With a ramp the speed limit rises from rest over it and falls back to rest before
    the end (`free_path_bound.rest_envelope`); without one the path is at rest in its first and
    last cycle only, and the robot's acceleration limit (`step_limits`) shapes the rest."""
    return ramp_cycles_of(task, rest_ramp_s)


def amplitudes(robot, task, windows, ramp_cycles):
    """``A`` (s, n) rad: the largest pre-increment per cycle and joint, ``a`` (`step_limits`)
    times the rest-to-rest envelope (`free_path_bound.rest_envelope` over the horizon
    ``s - w + 1``: the opt-in ramp, or none), 0 past the horizon. Rows 0 and ``s - w`` are 0:
    the path's first and last cycles are at rest."""
    a, _ = step_limits(robot, task)
    w, mask, _, _ = _window_arrays(task.cycles, windows)
    env = rest_envelope(task.cycles, ramp_cycles, task.cycles - w + 1)
    return mask * a[None, :] * env


def _increments(robot, task, v, q_end, windows, ramp_cycles):
    """Increments (s, n): the moving average (width ``windows[j]`` per joint) of the squashed
    pre-increments ``A tanh(v - lam)`` (`amplitudes`), which sum to ``q_end - q0``."""
    w, _, hi, lo = _window_arrays(task.cycles, windows)
    A = amplitudes(robot, task, windows, ramp_cycles)
    lam = _shift(A, v, q_end - task.q0)
    x = A * jnp.tanh(v - lam[None, :])
    C = jnp.concatenate([jnp.zeros_like(x[:1]), jnp.cumsum(x, axis=0)])
    return ((jnp.take_along_axis(C, hi, axis=0) - jnp.take_along_axis(C, lo, axis=0))
            / w[None, :].astype(x.dtype))


def increment_path(robot, task, params: IncrementPath, windows=None, ramp_cycles=None):
    """The joint path (s+1, n) rad of increment-family ``params``: ``q0``, then the cumulative
    increments; the last row is ``params.end`` itself (the cumulative sum reaches it to
    rounding; the speed margin covers the difference). ``windows``: `smoothing_windows`
    (computed from a concrete robot when None); ``ramp_cycles``: `rest_ramp_cycles` (the
    task's default when None)."""
    windows = smoothing_windows(robot, task) if windows is None else windows
    ramp_cycles = rest_ramp_cycles(task) if ramp_cycles is None else ramp_cycles
    dq = _increments(robot, task, params.v, params.end, windows, ramp_cycles)
    q = task.q0[None, :] + jnp.cumsum(dq, axis=0)
    return jnp.concatenate([task.q0[None, :], q[:-1], params.end[None, :]], axis=0)


def _feasible(robot, task, targets, q_end, speed_fraction=1.0, ramp_cycles=None):
    """`feasible_path` and its pre-smoothing path p (s+1, n)."""
    ramp_cycles = rest_ramp_cycles(task) if ramp_cycles is None else ramp_cycles
    s, n = task.cycles, robot.n
    w = np.asarray(smoothing_windows(robot, task))
    A = np.asarray(amplitudes(robot, task, tuple(int(x) for x in w), ramp_cycles),
                   dtype=float) * speed_fraction
    y = np.asarray(targets, dtype=float)
    q0, qe = np.asarray(task.q0, dtype=float), np.asarray(q_end, dtype=float)
    lo_lim, hi_lim = np.asarray(robot.q_min), np.asarray(robot.q_max)
    k = np.arange(1, s + 1)[:, None]
    horizon = (s - w + 1)[None, :]
    # Reach left after step i (rows i.. of the amplitudes): the bounds move by A_i per step.
    rem = np.concatenate([np.cumsum(A[::-1], axis=0)[::-1][1:], np.zeros((1, n))])
    lo = np.maximum(qe[None, :] - rem, lo_lim[None, :])
    hi = np.minimum(qe[None, :] + rem, hi_lim[None, :])
    lead = np.minimum(k - 1 + (w // 2)[None, :], s - 1)
    yl = np.take_along_axis(y, lead, axis=0)
    p = np.empty((s + 1, n))
    p[0] = q0
    for i in range(1, s + 1):
        p[i] = np.clip(p[i - 1] + np.clip(yl[i - 1] - p[i - 1], -A[i - 1], A[i - 1]),
                       lo[i - 1], hi[i - 1])
    p[1:] = np.where(k >= horizon, qe[None, :], p[1:])  # q_end from the horizon on
    # Moving average of width w_j over p_{k-w+1..k}, p = q0 before row 0.
    pad = int(w.max())
    P = np.concatenate([np.repeat(q0[None, :], pad, axis=0), p])
    C = np.concatenate([np.zeros((1, n)), np.cumsum(P, axis=0)])
    rows = np.arange(s + 1)[:, None] + pad + 1
    q = (np.take_along_axis(C, rows, axis=0) - np.take_along_axis(C, rows - w[None, :], axis=0))
    q = q / w[None, :]
    q[0], q[-1] = q0, qe
    return q, p


def feasible_path(robot, task, targets, q_end, *, speed_fraction: float = 1.0,
                  ramp_cycles=None):
    """A joint path (s+1, n) that follows ``targets`` (s, n) (rows 1..s) as closely as the limits
    and the end allow, meeting the joint-angle, speed and torque limits and ending at ``q_end``
    exactly, provided ``|q_end - q0| <= (s - w + 1) a`` per joint (numpy; concrete inputs).

    Per joint (independently): over the horizon ``s' = s - w + 1`` (``w`` from
    `smoothing_windows`), ``p_k = clip(p_{k-1} + clip(y_{k+h} - p_{k-1}, -a, a), lo_k, hi_k)``
    with ``[lo_k, hi_k] = [q_end - (s'-k) a, q_end + (s'-k) a]`` cut by the joint limits, ``a``
    the step limit times ``speed_fraction`` and ``h = w // 2`` a lead against the smoothing's
    delay: every step is within ``a`` (the clip is 1-Lipschitz in the point and in bounds that
    move by at most ``a`` per cycle), the joint limits hold and ``p_{s'} = q_end``. Then
    ``q_k`` is the mean of ``p_{k-w+1..k}`` (``p = q0`` before 0, ``q_end`` after s'): a mean
    of in-limit points, steps within ``a``, the change of step within ``2 a / w`` (the torque
    limit) including the start from rest and the stop, and ``q_s = q_end``. This is the
    increment family's own structure (`increment_path`), so the path is also a start for it.
    With the speed envelope (``ramp_cycles``, `rest_ramp_cycles`, the task's default when None)
    the step limit of cycle k is the amplitude ``A_k`` (`amplitudes`), and the bounds' reach
    the sum of the amplitudes left: the first and last cycles are at rest."""
    return _feasible(robot, task, targets, q_end, speed_fraction, ramp_cycles)[0]


def _start_from_pre(robot, task, p, windows=None, ramp_cycles=None):
    """``v`` reproducing (about) the pre-smoothing path p (s+1, n) of `_feasible`: the
    pre-increments ``p_{k+1} - p_k`` (zero from the horizon on), squashed back (0 where the
    amplitude is 0). Defaults: `smoothing_windows`, the task's `rest_ramp_cycles`."""
    windows = smoothing_windows(robot, task) if windows is None else windows
    ramp_cycles = rest_ramp_cycles(task) if ramp_cycles is None else ramp_cycles
    A = amplitudes(robot, task, windows, ramp_cycles)
    pos = A > 0
    dq = jnp.diff(jnp.asarray(p), axis=0) / jnp.where(pos, A, 1.0)
    v = jnp.arctanh(jnp.clip(dq, -_START_SPEED_FRACTION, _START_SPEED_FRACTION))
    return jnp.where(pos, v, 0.0)


def _reach_excess(robot, task, D, windows, ramp_cycles):
    """``|D| / sum_k A_k - 0.99`` per joint (`amplitudes`): > 0 when the pre-increments can
    (nearly) no longer sum to D."""
    reach = jnp.sum(amplitudes(robot, task, windows, ramp_cycles), axis=0)
    return jnp.abs(D) / reach - _REACH_FRACTION


def _end_of(robot, task, end_ref, null_ref, t, iterations=_LOSS_POLISH_ITERATIONS):
    """The end configuration at self-motion coordinate t: ``end_ref + t null_ref`` polished onto
    the target (for small t, the point of the target's self-motion manifold near the tangent
    step; end_ref is on the manifold and null_ref its unit null-space direction there)."""
    return polish_end(robot, task, end_ref + t * null_ref, iterations=iterations)


def _increment_terms(robot, task, model, x, end_ref, null_ref, threshold_m, target_tol, weight,
                     windows, ramp_cycles):
    """(loss, (R, penalty)) of the optimiser's variables ``x = (v, t)``: v (s, n) the
    unsquashed pre-increments, t the end's coordinate along the target's self-motion manifold.
    The speed and torque limits hold by construction; the joint limits and the reach (the end
    within ``s dt qd_max`` of q0, where the increments can still sum to it) are penalties."""
    v, t = x
    q_end = _end_of(robot, task, end_ref, null_ref, t)
    dq = _increments(robot, task, v, q_end, windows, ramp_cycles)
    q = task.q0[None, :] + jnp.cumsum(dq, axis=0)  # rows 1..s
    exc = jax.vmap(lambda qk: ball_exceedance(position_covariance(robot, model, qk),
                                              threshold_m))(q)
    nll = -jnp.sum(jnp.log1p(-jnp.clip(exc, 0.0, 1.0 - 1e-12)))
    relu2 = lambda x: jnp.sum(jax.nn.relu(x) ** 2)  # noqa: E731
    m, rf = _ANGLE_MARGIN_RAD, _REACH_FRACTION
    pen = (relu2((robot.q_min[None, :] + m - q) / m) + relu2((q - robot.q_max[None, :] + m) / m)
           + relu2(_reach_excess(robot, task, q_end - task.q0, windows, ramp_cycles)
                   / (1.0 - rf)))
    e_p, e_r = target_error(robot, task, q_end)
    guard = (e_p / target_tol) ** 2 + (e_r / target_tol) ** 2
    return nll + weight * (pen + guard), (jnp.exp(-nll), pen)


@jax.jit
def _increment_loss_and_grad(robot, task, model, x, end_ref, null_ref, threshold_m, target_tol,
                             weight, *, windows, ramp_cycles):
    return jax.value_and_grad(_increment_terms, argnums=3, has_aux=True)(
        robot, task, model, x, end_ref, null_ref, threshold_m, target_tol, weight, windows,
        ramp_cycles)


@jax.jit
def _finish(robot, task, v, t, end_ref, null_ref, *, windows, ramp_cycles):
    """The polished end and the path of the optimiser's variables."""
    q_end = _end_of(robot, task, end_ref, null_ref, t, iterations=50)
    return q_end, increment_path(robot, task, IncrementPath(v, q_end), windows, ramp_cycles)


def _null_direction(robot, q):
    """Unit null-space direction (n,) of the full Jacobian at q (the self-motion tangent)."""
    _, J = fk_and_jacobian(robot, jnp.asarray(q))
    return jnp.asarray(np.linalg.svd(np.asarray(J))[2][-1])


def _lbfgs(robot, task, model, v0, end0, threshold_m, *, max_steps, target_tol_m,
           penalty_weight, progress, label, windows, ramp_cycles):
    """scipy L-BFGS on the jitted loss, in rounds: a round that stops before ``max_steps``
    (converged, or a line search that found no decrease) re-centres the end's self-motion
    coordinate on the end reached and starts a fresh curvature memory. Returns the final
    ``(v, t, end_ref, null_ref)``, the history of the accepted iterates and the iterations.

    scipy's, not ``optax.lbfgs`` through `optimize.minimize`: scipy calls the one compiled
    value-and-gradient, shared by every start and round, while optax's line search is traced
    into the update, which `minimize` compiles on every call (36 s a call on a 60-cycle task,
    against 1 s of scipy's 60 iterations). Per iteration neither wins: docs/performance.md §12.
    """
    consts = (jnp.asarray(float(threshold_m)), jnp.asarray(float(target_tol_m)),
              jnp.asarray(float(penalty_weight)))
    hist = {"reliability": [], "penalty": [], "loss": []}
    end_ref = jnp.asarray(end0)
    x = (jnp.asarray(v0), jnp.zeros((), dtype=end_ref.dtype))
    steps = 0
    while True:
        null_ref = _null_direction(robot, end_ref)
        flat0, unravel = ravel_pytree(x)
        last = {}

        def fun(flat):
            (loss, (R, pen)), g = _increment_loss_and_grad(
                robot, task, model, unravel(jnp.asarray(flat)), end_ref, null_ref, *consts,
                windows=windows, ramp_cycles=ramp_cycles)
            last.update(x=np.array(flat), aux=(float(loss), float(R), float(pen)))
            return float(loss), np.asarray(ravel_pytree(g)[0], dtype=np.float64)

        def record(xf):
            if "x" not in last or not np.array_equal(last["x"], xf):
                fun(xf)
            for name, value in zip(("loss", "reliability", "penalty"), last["aux"]):
                hist[name].append(value)

        if not hist["loss"]:
            record(np.asarray(flat0))

        def callback(intermediate_result):
            record(intermediate_result.x)
            if progress is not None:
                progress(len(hist["loss"]) - 1, max_steps,
                         f"{label}: reliability {hist['reliability'][-1]:.6g}")

        before = hist["loss"][-1]
        out = scipy.optimize.minimize(
            fun, np.asarray(flat0, dtype=np.float64), jac=True, method="L-BFGS-B",
            callback=callback,
            options=dict(maxiter=int(max_steps - steps), maxfun=int(4 * (max_steps - steps) + 20),
                         maxcor=20, ftol=1e-15, gtol=1e-12))
        steps += int(out.nit)
        x = unravel(jnp.asarray(out.x))
        if steps >= max_steps or out.nit == 0 or before - float(out.fun) <= 1e-12 * abs(before):
            break
        end_ref = _end_of(robot, task, end_ref, null_ref, x[1], iterations=50)
        x = (x[0], jnp.zeros_like(x[1]))
    return (x[0], x[1], end_ref, null_ref), {k: np.asarray(v) for k, v in hist.items()}, steps


# --------------------------------------------------------------------------- end candidates


def _pose_residual(robot, task, q):
    T, J = fk_and_jacobian(robot, q)
    e = jnp.concatenate([task.target_position - T[:3, 3],
                         geometry.rotation_error(task.target_rotation, T[:3, :3])])
    return e, J


@partial(jax.jit, static_argnames=("iterations", "ascent_iterations"))
def _end_search(robot, task, model, threshold_m, Q, *, iterations, ascent_iterations):
    """From each start in Q (m, n): inverse kinematics onto the target (step-limited damped
    Newton, then the polish), then a monotone ascent of the configuration's ``log P(|e| < l)``
    along the self-motion manifold (a step along the null direction, polished back onto the
    target; kept only if it lowers the exceedance and stays on the target, within the limits).
    Returns (configurations, pose error, log exceedance)."""
    def f(q):
        return log_exceedance(robot, model, q, threshold_m)

    def valid(q):
        e, _ = _pose_residual(robot, task, q)
        ok = jnp.all(q >= robot.q_min) & jnp.all(q <= robot.q_max)
        return ok & (jnp.max(jnp.abs(e)) < 1e-9), jnp.max(jnp.abs(e))

    def one(q):
        def ik(q, _):
            e, J = _pose_residual(robot, task, q)
            dq = geometry.damped_pinv(J, 1e-2) @ e
            return q + dq * jnp.minimum(1.0, 0.3 / (jnp.max(jnp.abs(dq)) + 1e-300)), None

        q = jax.lax.scan(ik, q, None, length=iterations)[0]
        q = polish_end(robot, task, q, iterations=10)
        ok0, _ = valid(q)
        h = jnp.where(ok0, f(q), jnp.inf)

        def ascend(c, _):
            q, h, eta = c
            _, J = fk_and_jacobian(robot, q)
            n = jnp.linalg.svd(J)[2][-1]
            d = jnp.dot(jax.grad(f)(q), n)
            qn = polish_end(robot, task, q - eta * jnp.sign(d) * n, iterations=8)
            hn = f(qn)
            ok = valid(qn)[0] & (hn < h)
            return (jnp.where(ok, qn, q), jnp.where(ok, hn, h),
                    jnp.where(ok, 1.3 * eta, 0.5 * eta)), None

        (q, h, _), _ = jax.lax.scan(ascend, (q, h, jnp.asarray(0.05, q.dtype)), None,
                                    length=ascent_iterations)
        return q, valid(q)[1], h

    return jax.vmap(one)(Q)


def end_candidates(robot, task, error_model, threshold_m, *, starts: int = 128,
                   reach_fraction: float = 0.9, count: int = 2, seed: int = 0,
                   include=(), ramp_cycles: float = 0.0) -> np.ndarray:
    """Configurations on the target pose (count, n) where the per-cycle reliability is high,
    best first: `_end_search` from ``starts`` uniform draws in the joint limits (and the
    configurations in ``include``), keeping those within ``reach_fraction`` of the speed-limited
    reach from ``task.q0`` (``|q - q0| <= reach_fraction s dt qd_max``: time left to go
    elsewhere first), distinct by more than 0.05 rad. A local search: a good end, not the
    best one proven."""
    n = robot.n
    Q = np.asarray(jax.random.uniform(jax.random.key(seed), (starts, n), dtype=jnp.float64,
                                      minval=robot.q_min, maxval=robot.q_max))
    if len(include):
        Q = np.concatenate([np.asarray(include, dtype=float).reshape(-1, n), Q])
    q, err, h = (np.asarray(x) for x in _end_search(
        robot, task, error_model, jnp.asarray(float(threshold_m)), jnp.asarray(Q),
        iterations=100, ascent_iterations=60))
    # The reach over the whole task of a rest-to-rest path (speed, acceleration, the ramp).
    total = np.sum(reach_profile(robot, task, ramp_cycles * task.dt_s), axis=0)
    reach = np.max(np.abs(q - np.asarray(task.q0)[None, :]) / total[None, :], axis=1)
    ok = np.isfinite(h) & (err < 1e-9) & (reach <= reach_fraction)
    out = []
    for i in np.argsort(np.where(ok, h, np.inf)):
        if not ok[i] or len(out) >= count:
            break
        if all(np.max(np.abs(q[i] - o)) > 0.05 for o in out):
            out.append(q[i])
    return np.asarray(out).reshape(-1, n)


def _optimize_increments(robot, task, model, base_q, threshold_m, *, bound, max_steps,
                         target_tol_m, penalty_weight, progress, timings, seed, end_starts,
                         ends, lbfgs_starts, target_starts, ramp_cycles):
    """Build the start paths, run L-BFGS from the most reliable ones, return the best feasible:
    (params, q, history, steps, per-start summary, best)."""
    thr = float(threshold_m)
    # Per-cycle targets: the bound's maximisers (or a quick few-start version of them).
    t = time.perf_counter()
    if bound is None:
        targets = free_path_bound(robot, task, model, thr, starts=target_starts, check_starts=1,
                                  iterations=60, polish_iterations=0, seed=seed,
                                  rest_ramp_s=ramp_cycles * task.dt_s).maximisers
    else:
        targets = bound.maximisers
    timings["targets_s"] = time.perf_counter() - t
    # End configurations: the tracking path's (polished) and the best found on the target.
    t = time.perf_counter()
    track_end = np.asarray(polish_end(robot, task, jnp.asarray(base_q[-1])))
    found = end_candidates(robot, task, model, thr, starts=end_starts, count=ends, seed=seed,
                           include=[track_end], ramp_cycles=ramp_cycles
                           ) if ends else np.zeros((0, robot.n))
    timings["ends_s"] = time.perf_counter() - t
    t = time.perf_counter()
    end_list = [("tracking_end", track_end)] + [(f"end{i}", e) for i, e in enumerate(found)]
    windows = smoothing_windows(robot, task)
    w_arr = jnp.asarray(windows, dtype=jnp.int32)  # a leaf: one compilation for every arm
    ramp = jnp.asarray(float(ramp_cycles))
    paths = {}  # name: (path, pre-smoothing path)
    A = np.asarray(amplitudes(robot, task, w_arr, ramp))
    # The tracking path itself is in the family when nothing is smoothed and it keeps the
    # speed envelope.
    if max(windows) == 1 and np.all(np.abs(np.diff(base_q, axis=0)) <= A * _START_SPEED_FRACTION):
        paths["tracking"] = (np.asarray(base_q), np.asarray(base_q))
    for ename, e in end_list:
        for sname, targ in (("maximisers", targets), ("tracking", base_q[1:])):
            paths[f"{sname}->{ename}"] = _feasible(robot, task, targ, e, _START_SPEED_FRACTION,
                                                   ramp_cycles)
    start_R = {k: predicted_reliability(robot, model, q, thr) for k, (q, _) in paths.items()}
    ranked = sorted(paths, key=lambda k: -start_R[k])[:max(1, int(lbfgs_starts))]
    timings["starts_s"] = time.perf_counter() - t
    t = time.perf_counter()
    consts = (jnp.asarray(thr), jnp.asarray(float(target_tol_m)),
              jnp.asarray(float(penalty_weight)))
    end0 = jnp.asarray(paths[ranked[0]][0][-1])
    null0 = _null_direction(robot, end0)
    zero = jnp.zeros((), dtype=end0.dtype)
    v0 = _start_from_pre(robot, task, paths[ranked[0]][1], w_arr, ramp)
    jax.block_until_ready(_increment_loss_and_grad(robot, task, model, (v0, zero), end0, null0,
                                                   *consts, windows=w_arr, ramp_cycles=ramp))
    jax.block_until_ready(_finish(robot, task, v0, zero, end0, null0, windows=w_arr,
                                  ramp_cycles=ramp))
    timings["compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    results = {}
    for name in ranked:
        qs, ps = paths[name]
        x, hist, steps = _lbfgs(robot, task, model, _start_from_pre(robot, task, ps, w_arr, ramp),
                                polish_end(robot, task, jnp.asarray(qs[-1])), thr,
                                max_steps=max_steps, target_tol_m=target_tol_m,
                                penalty_weight=penalty_weight, progress=progress, label=name,
                                windows=w_arr, ramp_cycles=ramp)
        q_end, q = _finish(robot, task, *x, windows=w_arr, ramp_cycles=ramp)
        q = np.asarray(q)
        viol = violations(_limit_margins(robot, task, jnp.asarray(q)))
        R = predicted_reliability(robot, model, q, thr)
        results[name] = (IncrementPath(x[0], q_end), q, hist, steps, viol, R)
    timings["optimise_s"] = time.perf_counter() - t
    # The best start among those meeting every limit (the best of all if none does).
    feasible = [k for k, r in results.items() if not r[4]] or list(results)
    best = max(feasible, key=lambda k: results[k][5])
    summary = {k: {"start_reliability": start_R[k]} for k in paths}
    for k, r in results.items():
        summary[k].update(predicted_reliability=r[5], steps=r[3], feasible=not r[4])
    params, q, hist, steps, _, _ = results[best]
    return params, q, hist, steps, summary, best


# =========================================================================== the result


class PointToPointResult(NamedTuple):
    """The optimised free path of `optimize_point_to_point`.

    params (`IncrementPath` or, for ``method="sine"``, `FreePath`); q (s+1, n) rad, the
    optimised path; target_error_m and target_error_rad at its end; violations
    (`planning.Violation` list, joint angle, speed and torque at every cycle); history of the
    training objective per step (``reliability``: the predicted R, or the smoothed Monte Carlo
    for the sine method; ``penalty``; ``loss``); steps; fresh / baseline_fresh: plain Monte
    Carlo (`reliability.monte_carlo`, exact kinematics) of the optimised path and of the w = 0
    tracking baseline on the same fresh draws at ``thresholds`` (None with ``fresh_runs=0``);
    baseline_q; method (the one that ran: ``"increments"`` or ``"sine"``); threshold_m;
    predicted_reliability and baseline_predicted_reliability (the white-noise linearised R at
    threshold_m, `free_path_bound.predicted_reliability`, the value of
    `gaussian_ball.path_reliability`); bound (a `free_path_bound.FreePathBound`, or None
    when not computed); starts ({start: {predicted_reliability, steps, feasible}}, and
    ``best``); timings (seconds: ``baseline_s``, ``bound_s``, ``compile_s``, ``optimise_s``,
    ``check_s``, ``fresh_s``, ``total_s``; compile_s is the first value-and-gradient call and
    the end polish, most of it compilation on a first call).

    ``gap_points`` and ``predicted_gap_points``: the bound minus the fresh (or predicted)
    reliability, in points.
    """

    params: object
    q: np.ndarray
    target_error_m: float
    target_error_rad: float
    violations: list
    history: dict
    steps: int
    fresh: object
    baseline_fresh: object
    baseline_q: np.ndarray
    method: str = "sine"
    threshold_m: float | None = None
    predicted_reliability: float | None = None
    baseline_predicted_reliability: float | None = None
    bound: FreePathBound | None = None
    starts: dict | None = None
    timings: dict | None = None

    def _fresh_at_threshold(self):
        if self.fresh is None or self.threshold_m is None:
            return None
        t = np.asarray(self.fresh.thresholds)
        i = np.nonzero(np.isclose(t, self.threshold_m, rtol=1e-12, atol=0.0))[0]
        return None if not i.size else int(i[0])

    @property
    def fresh_reliability(self):
        """``(R, ci_low, ci_high)`` of the fresh Monte Carlo at threshold_m, or None."""
        i = self._fresh_at_threshold()
        if i is None:
            return None
        f = self.fresh
        return float(f.reliability[i]), float(f.ci_low[i]), float(f.ci_high[i])

    @property
    def gap_points(self):
        """``100 (bound - fresh R)`` at threshold_m, or None."""
        fr = self.fresh_reliability
        if self.bound is None or fr is None:
            return None
        return 100.0 * (self.bound.reliability - fr[0])

    @property
    def predicted_gap_points(self):
        """``100 (bound - predicted R)`` at threshold_m, or None."""
        if self.bound is None or self.predicted_reliability is None:
            return None
        return 100.0 * (self.bound.reliability - self.predicted_reliability)


# =========================================================================== the entry points


def _check_inputs(threshold_m, basis, runs, fresh_runs, method, sampling, max_steps):
    if not threshold_m > 0:
        raise ValueError(f"threshold_m: must be > 0, got {threshold_m!r}")
    if basis < 1:
        raise ValueError(f"basis: must be >= 1, got {basis}")
    if runs < 1 or fresh_runs < 0:
        raise ValueError(f"runs, fresh_runs: must be >= 1 and >= 0, got {runs}, {fresh_runs}")
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
    if sampling not in rel.SAMPLINGS:
        raise ValueError(f"sampling: must be one of {rel.SAMPLINGS}, got {sampling!r}")
    if method == "increments" and sampling != "white":
        raise ValueError("method: 'increments' optimises the white-noise reliability; use "
                         "sampling='white' or method='sine' (or 'auto')")
    if max_steps < 1:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")


def _run(robot, task, model, base_q, threshold_m, *, thresholds, basis, runs, fresh_runs,
         width_m, sampling, optimizer, max_steps, first_step_rad, target_tol_m, penalty_weight,
         seed, progress, method, bound, bound_starts, end_starts, ends, lbfgs_starts,
         target_starts, rest_ramp_s, timings, t_start):
    method = ("increments" if sampling == "white" else "sine") if method == "auto" else method
    width = 0.1 * threshold_m if width_m is None else float(width_m)
    key = jax.random.key(seed)
    base_q = np.asarray(base_q)
    white = sampling == "white"
    if method == "increments":
        a = np.asarray(robot.qd_max)
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError("robot.qd_max: the increments method needs a finite speed limit "
                             f"per joint, got {a.tolist()}")
    ramp = rest_ramp_cycles(task, rest_ramp_s)
    if bound is True:
        t = time.perf_counter()
        bound = free_path_bound(robot, task, model, threshold_m, starts=bound_starts, seed=seed,
                                rest_ramp_s=ramp * task.dt_s)
        timings["bound_s"] = time.perf_counter() - t
    elif bound is None or bound is False:
        bound = None
    elif not isinstance(bound, FreePathBound):
        raise ValueError(f"bound: must be a bool, None or a FreePathBound, got {bound!r}")
    if method == "increments":
        params, q, history, steps, starts, best = _optimize_increments(
            robot, task, model, base_q, threshold_m, bound=bound, max_steps=max_steps,
            target_tol_m=target_tol_m, penalty_weight=penalty_weight, progress=progress,
            timings=timings, seed=seed, end_starts=end_starts, ends=ends,
            lbfgs_starts=lbfgs_starts, target_starts=target_starts, ramp_cycles=ramp)
        starts = {**starts, "best": best}
    else:
        t = time.perf_counter()
        params, q, history, steps = _optimize_sine(
            robot, task, model, base_q, threshold_m, basis=basis, runs=runs, width=width,
            sampling=sampling, optimizer=optimizer, max_steps=max_steps,
            first_step_rad=first_step_rad, target_tol_m=target_tol_m,
            penalty_weight=penalty_weight, key=key, progress=progress)
        timings["optimise_s"] = time.perf_counter() - t
        starts = None
    t = time.perf_counter()
    e_p, e_r = target_error(robot, task, jnp.asarray(q[-1]))
    viol = violations(_limit_margins(robot, task, jnp.asarray(q)))
    pred = predicted_reliability(robot, model, q, threshold_m) if white else None
    base_pred = predicted_reliability(robot, model, base_q, threshold_m) if white else None
    timings["check_s"] = time.perf_counter() - t
    thr = [threshold_m] if thresholds is None else list(thresholds)
    fresh = base_fresh = None
    if fresh_runs:
        t = time.perf_counter()
        fresh_key = jax.random.fold_in(key, 1)
        fresh, base_fresh = (rel.measure_path(robot, model, qp, thr, runs=fresh_runs,
                                              key=fresh_key, sampling=sampling)
                             for qp in (q, base_q))
        timings["fresh_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    return PointToPointResult(params, np.asarray(q), float(e_p), float(e_r), viol, history,
                              steps, fresh, base_fresh, base_q, method, float(threshold_m),
                              pred, base_pred, bound, starts, dict(timings))


def optimize_point_to_point(
    problem: Problem,
    threshold_m: float,
    *,
    thresholds=None,
    basis: int = 6,
    runs: int = 200,
    fresh_runs: int = 2000,
    width_m: float | None = None,
    sampling: str = "white",
    optimizer=None,
    max_steps: int = 150,
    first_step_rad: float = 0.002,
    target_tol_m: float = 1e-3,
    penalty_weight: float = 100.0,
    seed: int = 0,
    progress=None,
    method: str = "auto",
    bound=False,
    bound_starts: int = 64,
    ends: int = 6,
    end_starts: int = 256,
    lbfgs_starts: int = 2,
    target_starts: int = 4,
    rest_ramp_s: float | None = None,
) -> PointToPointResult:
    """Maximise the path reliability at ``threshold_m`` over the free joint path of
    ``problem``'s task (start ``task.q0`` at rest, end on the target pose).

    method: ``"increments"`` (exact white-noise reliability over the per-cycle increments,
      L-BFGS; the module docstring), ``"sine"`` (the smooth sine family on smoothed Monte
      Carlo, Adam) or ``"auto"`` (increments for ``sampling="white"``, sine otherwise).
    max_steps: optimiser iterations (L-BFGS iterations, or Adam steps for sine).
    penalty_weight: weight of the squared constraint excesses (joint angles, torque, reach,
      and the target guard at ``target_tol_m``) beside ``-log R``.
    bound: False (default), True (compute `free_path_bound` with ``bound_starts`` starts: it
      is reported, and its per-cycle maximisers are the starts' targets), or a `FreePathBound`
      computed before (for this robot, task, error model and threshold).
    The increments method only: ends (end configurations found on the target besides the
      tracking path's), end_starts (their inverse-kinematics starts), lbfgs_starts (start
      paths optimised), target_starts (starts of the quick per-cycle maximisation when no
      bound is given).
    rest_ramp_s: opt-in (None or 0, the default: off) for the increments method: a speed limit
      that rises from 0 over this time at the start and falls back to 0 over it before the end
      (`rest_ramp_cycles`), which the robot itself does not have; the bound (``bound=True``)
      is then computed under the same ramp. Either way the path is at rest in its first and
      last cycles and keeps the robot's speed, acceleration and torque limits.
    The sine method only: basis (sine terms per joint), runs (training draws), width_m (the
    sigmoid's width, default a tenth of the threshold), optimizer (an optax transformation),
    first_step_rad (Adam's first step per parameter).
    The starting point and the baseline: the w = 0 path planned for ``problem``. The reliability
    is then re-measured by plain Monte Carlo on ``fresh_runs`` new draws (key ``seed`` folded
    with 1) at ``thresholds`` (default ``[threshold_m]``), beside the baseline on the same draws
    (``fresh_runs=0`` skips it).
    """
    _check_inputs(threshold_m, basis, runs, fresh_runs, method, sampling, max_steps)
    t0 = time.perf_counter()
    base_q = np.asarray(evaluate(problem, 0.0).path.q)
    timings = {"baseline_s": time.perf_counter() - t0}
    return _run(problem.robot, problem.task, problem.error_model, base_q, threshold_m,
                thresholds=thresholds, basis=basis, runs=runs, fresh_runs=fresh_runs,
                width_m=width_m, sampling=sampling, optimizer=optimizer, max_steps=max_steps,
                first_step_rad=first_step_rad, target_tol_m=target_tol_m,
                penalty_weight=penalty_weight, seed=seed, progress=progress, method=method,
                bound=bound, bound_starts=bound_starts, end_starts=end_starts, ends=ends,
                lbfgs_starts=lbfgs_starts, target_starts=target_starts,
                rest_ramp_s=rest_ramp_s, timings=timings, t_start=t0)


def optimize_point_to_point_task(robot, task, threshold_m: float, *, error_model=None,
                                 mode: str = "closed", bound=True, **kwargs
                                 ) -> PointToPointResult:
    """`optimize_point_to_point` from a robot and a `tasks.Task` alone: any arm, any start and
    target (``tasks.task_to_configuration`` builds a reachable one).

    error_model: default eq. 23 (`joint_errors.paper_error_model`). mode: how the w = 0
    tracking baseline (the first start and the comparison) is planned, ``"closed"`` (CLIK, ends
    on the target) or ``"open"``. bound: as there, but computed by default. ``kwargs``: those of
    `optimize_point_to_point`.
    """
    check_task(robot, task)
    model = joint_errors.paper_error_model() if error_model is None else error_model
    # optimize_point_to_point's keyword defaults, read from its signature (one list of them).
    kw = {k: p.default for k, p in inspect.signature(optimize_point_to_point).parameters.items()
          if p.kind is inspect.Parameter.KEYWORD_ONLY and k != "bound"}
    unknown = set(kwargs) - set(kw)
    if unknown:
        raise TypeError(f"optimize_point_to_point_task: unexpected arguments {sorted(unknown)}")
    kw.update(kwargs)
    _check_inputs(threshold_m, kw["basis"], kw["runs"], kw["fresh_runs"], kw["method"],
                  kw["sampling"], kw["max_steps"])
    t0 = time.perf_counter()
    base_q = np.asarray(plan_path(robot, task, 0.0, mode=mode).q)
    timings = {"baseline_s": time.perf_counter() - t0}
    return _run(robot, task, model, base_q, threshold_m, bound=bound, timings=timings,
                t_start=t0, **kw)
