"""Point-to-point tasks with a free path (beyond the paper; its conclusion names this lever).

In a point-to-point task only the start configuration and the target pose are fixed, so the
joint path's whole shape is free. The path is parameterised smoothly in joint space,

    q(t) = q0 + sigma(t) dq + sum_{j=1..K} sin(j pi sigma(t)) c_j,

with ``sigma`` the task's trapezoidal time law (0 -> 1, zero slope at both ends), so every
member starts at q0 at rest, ends at ``q0 + dq`` at rest, and is smooth in between. ``dq`` (n,)
and the shape coefficients ``c`` (K, n) are optimised to maximise the smoothed path reliability
(`soft_reliability.smoothed_reliability`) at a threshold, with the joint angle, velocity and
torque limits as penalties; the end configuration is polished onto the target by Newton steps
inside the loss, and again on the result (the shape terms vanish at t = T, so only ``dq``
moves the end).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry, joint_errors
from . import reliability as rel
from .kinematics import fk_and_jacobian, forward_kinematics
from .optimize import Problem, evaluate, minimize
from .planning import constraint_margins, constraint_penalty, motion, violations
from .soft_reliability import smoothed_reliability
from .tasks import trapezoid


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
    """The joint path (s+1, n) rad of ``params`` for ``task`` (start ``task.q0``)."""
    sig, B = _basis(task, params.c.shape[0])
    return task.q0[None, :] + sig[:, None] * params.dq[None, :] + B @ params.c


def fit_params(task, q_path, K: int) -> FreePath:
    """Least-squares free-path parameters reproducing a given path (s+1, n) with the same end:
    used to start the optimisation from the planned (tracking) baseline."""
    sig, B = _basis(task, K)
    dq = q_path[-1] - task.q0
    resid = q_path - task.q0[None, :] - sig[:, None] * dq[None, :]
    c = jnp.linalg.lstsq(B, resid)[0]
    return FreePath(dq, c)


def target_error(robot, task, q_end):
    """``(position error m, orientation error rad)`` of the end configuration to the target."""
    T = forward_kinematics(robot, q_end)
    e_p = geometry.safe_norm(task.target_position - T[:3, 3])
    e_r = geometry.safe_norm(geometry.rotation_error(task.target_rotation, T[:3, :3]))
    return e_p, e_r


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


# Newton steps inside the loss: each iterate starts within a few Adam steps of the target's
# self-motion manifold, where the quadratic convergence needs only a few.
_LOSS_POLISH_ITERATIONS = 8


@partial(jax.jit, static_argnames=("sampling",))
def _p2p_loss_and_grad(problem, u, scale, threshold_m, width_m, draws, target_tol, weight, *,
                       sampling):
    robot, task = problem.robot, problem.task

    def f(u):
        params = jax.tree_util.tree_map(lambda x: x * scale, u)
        # The end is polished onto the target *inside* the loss, so every iterate (and its
        # gradient, which the Newton steps project onto the self-motion directions) reaches the
        # target: with the target only as a penalty, Adam's first step moves the end by
        # centimetres and the penalty swamps the reliability.
        q_end = polish_end(robot, task, task.q0 + params.dq, iterations=_LOSS_POLISH_ITERATIONS)
        params = FreePath(q_end - task.q0, params.c)
        q = joint_path(task, params)
        std = joint_errors.joint_std_along(problem.error_model, q[1:])
        R = smoothed_reliability(robot, q[1:], std, draws, threshold_m, width_m=width_m,
                                 sampling=sampling)
        e_p, e_r = target_error(robot, task, q[-1])
        # The target terms are now ~0; they still guard iterates whose polish did not converge.
        pen = _penalty(robot, task, q) + (e_p / target_tol) ** 2 + (e_r / target_tol) ** 2
        return -jnp.log(jnp.maximum(R, 1e-300)) + weight * pen, (R, _penalty(robot, task, q))
    return jax.value_and_grad(f, has_aux=True)(u)


class PointToPointResult(NamedTuple):
    """params; q (s+1, n) rad, the optimised and polished path; target_error_m and
    target_error_rad at its end; violations (`planning.Violation` list); history of the
    training estimate; fresh / baseline_fresh: plain Monte Carlo (`reliability.monte_carlo`) of
    the optimised path and of the tracking baseline (w = 0) on the same fresh draws, at
    ``thresholds``."""

    params: FreePath
    q: np.ndarray
    target_error_m: float
    target_error_rad: float
    violations: list
    history: dict
    steps: int
    fresh: object
    baseline_fresh: object
    baseline_q: np.ndarray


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
) -> PointToPointResult:
    """Maximise the path reliability at ``threshold_m`` over the free joint path.

    Starts from the least-squares fit of the w = 0 tracking path. The reliability is then
    re-measured by plain Monte Carlo on ``fresh_runs`` new draws at ``thresholds`` (default
    ``[threshold_m]``), beside the baseline on the same draws (``fresh_runs=0`` skips it).
    ``first_step_rad``: Adam's first
    step, in radians per parameter.
    """
    if not threshold_m > 0:
        raise ValueError(f"threshold_m: must be > 0, got {threshold_m!r}")
    if basis < 1:
        raise ValueError(f"basis: must be >= 1, got {basis}")
    if runs < 1 or fresh_runs < 0:
        raise ValueError(f"runs, fresh_runs: must be >= 1 and >= 0, got {runs}, {fresh_runs}")
    width = 0.1 * threshold_m if width_m is None else float(width_m)
    robot, task = problem.robot, problem.task
    s, n = task.cycles, robot.n
    base = evaluate(problem, 0.0)
    p0 = fit_params(task, base.path.q, basis)
    scale = first_step_rad / 0.05  # Adam's default first step is 0.05 per scaled parameter
    key = jax.random.key(seed)
    draws = rel.standard_normal_draws(key, runs, s, n)
    if sampling == "systematic":
        draws = draws[:, 0]
    args = (jnp.asarray(scale), jnp.asarray(float(threshold_m)), jnp.asarray(width), draws,
            jnp.asarray(float(target_tol_m)), jnp.asarray(float(penalty_weight)))
    u0 = jax.tree_util.tree_map(lambda x: x / scale, p0)
    out = minimize(lambda u: _p2p_loss_and_grad(problem, u, *args, sampling=sampling), u0,
                   optimizer=optimizer,
                   max_steps=max_steps, scale=scale,
                   history_names=("reliability", "penalty"), maximize=True,
                   progress=progress)
    params = jax.tree_util.tree_map(lambda x: x * scale, out.params)
    q_end = polish_end(robot, task, task.q0 + params.dq)
    params = FreePath(q_end - task.q0, params.c)
    q = joint_path(task, params)
    e_p, e_r = target_error(robot, task, q[-1])
    viol = violations(_limit_margins(robot, task, q))
    thr = [threshold_m] if thresholds is None else list(thresholds)
    fresh = base_fresh = None
    if fresh_runs:
        fresh_key = jax.random.fold_in(key, 1)
        fresh, base_fresh = (rel.measure_path(robot, problem.error_model, qp, thr,
                                              runs=fresh_runs, key=fresh_key, sampling=sampling)
                             for qp in (q, base.path.q))
    return PointToPointResult(params, np.asarray(q), float(e_p), float(e_r), viol, out.history,
                              out.steps, fresh, base_fresh, np.asarray(base.path.q))
