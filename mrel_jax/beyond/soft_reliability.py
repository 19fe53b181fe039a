"""Reliability itself as a differentiable objective (beyond the paper).

The paper minimises the proxy Z and measures reliability afterwards. With the whole chain in JAX
the path reliability can be optimised directly, through one of two differentiable estimates:

``smoothed_reliability``
    Monte Carlo on a *fixed* set of standard-normal draws (common random numbers, the
    reparameterisation trick): ``R ~= mean_r sigmoid((l - m_r) / width)`` with ``m_r`` the run's
    maximum position error over the path (exact kinematics). As ``width -> 0`` it is the plain
    estimate on those draws; a finite width gives the indicator a gradient.
``gaussian_ball.path_reliability``
    The linearised model with independent cycles (``"white"`` sampling): the position error at
    cycle k is ``N(0, S_k)``, ``S_k = J_v diag(s_k^2) J_v^T``; ``P(|e_k| < l)`` is computed
    exactly (`gaussian_ball.path_reliability`, a quadrature over the sphere), and the path
    reliability is the product over cycles. No sampling noise; exact for white errors up to the
    linearisation.

`optimize_schedule_reliability` maximises either estimate over the null-space weight schedule of
an `optimize.Problem`, and reports the reliability reached on fresh draws.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..accuracy import joint_errors
from .. import reliability as rel
from .._validate import choice, integer, number
from ..reliability import gaussian_ball
from ..optimize import Problem, cap_scale, evaluate, minimize, penalty
from ..motion.planning import plan, weight_schedule

ESTIMATES = ("smoothed", "gaussian")


def smoothed_reliability(robot, q_path, joint_std, draws, threshold_m, *, width_m,
                         sampling: str = "white"):
    """Smoothed Monte Carlo path reliability on fixed draws (scalar, in [0, 1]).

    q_path, joint_std (cycles, n) rad; draws (runs, cycles, n) standard normals ((runs, n) for
    ``"systematic"``); threshold_m, width_m metres (width > 0: the sigmoid's scale).
    """
    m = rel.max_position_error(robot, q_path, joint_std, draws, sampling)
    return jnp.mean(jax.nn.sigmoid((threshold_m - m) / width_m))


# --------------------------------------------------------------------------- optimisation


def _path_rows(problem: Problem, W):
    """Planned rows 1..s (cycles, n), their error std and the path."""
    path = plan(problem.robot, problem.task, W, problem.theta_tilde, problem.settings)
    q = path.q[1:]
    return q, joint_errors.joint_std_along(problem.error_model, q), path


def schedule_reliability(problem: Problem, W, threshold_m, draws, *, estimate="smoothed",
                         width_m=None, sampling="white"):
    """Differentiable reliability of the path planned with schedule W (cycles, n)."""
    q, std, path = _path_rows(problem, W)
    if estimate == "gaussian":
        return gaussian_ball.path_reliability(problem.robot, q, std, threshold_m,
                                    jacobian=path.jacobian[1:]), path
    return smoothed_reliability(problem.robot, q, std, draws, threshold_m, width_m=width_m,
                                sampling=sampling), path


@partial(jax.jit, static_argnames=("estimate", "sampling", "per_joint"))
def _rel_loss_and_grad(problem, u, scale, threshold_m, width_m, draws, penalty_weight, *,
                       estimate, sampling, per_joint):
    def f(u):
        w = u * scale
        W = w if per_joint else jnp.broadcast_to(w[:, None], (w.shape[0], problem.robot.n))
        R, path = schedule_reliability(problem, W, threshold_m, draws, estimate=estimate,
                                       width_m=width_m, sampling=sampling)
        pen = penalty(problem, path)
        # -log R: the gradient does not vanish when R is small, and products over cycles
        # become sums.
        return -jnp.log(jnp.maximum(R, 1e-300)) + penalty_weight * pen, (R, pen)
    return jax.value_and_grad(f, has_aux=True)(u)


class ReliabilityOptimum(NamedTuple):
    """schedule (s,) or (s, n); path; the training estimate's history (``reliability``,
    ``penalty``, ``loss``, ``step_size`` per step); ``fresh``: the plain Monte Carlo result of
    the returned schedule on draws never used in training (a `reliability.MonteCarloResult`);
    ``baseline_fresh``: the w = 0 path on the same fresh draws."""

    schedule: np.ndarray
    path: object
    history: dict
    steps: int
    converged: bool
    fresh: object
    baseline_fresh: object


def optimize_schedule_reliability(
    problem: Problem,
    threshold_m: float,
    *,
    estimate: str = "smoothed",
    runs: int = 200,
    fresh_runs: int = 2000,
    width_m: float | None = None,
    sampling: str = "white",
    per_joint: bool = False,
    init=0.0,
    optimizer=None,
    max_steps: int = 100,
    scale: float | None = None,
    interval: tuple[float, float] | None = None,
    penalty_weight: float = 100.0,
    seed: int = 0,
    progress=None,
) -> ReliabilityOptimum:
    """Maximise the path reliability at ``threshold_m`` over the weight schedule.

    estimate: ``"smoothed"`` (Monte Carlo on ``runs`` fixed training draws, sigmoid width
      ``width_m``, default a tenth of the threshold) or ``"gaussian"`` (white sampling only).
    The result is re-measured by plain Monte Carlo on ``fresh_runs`` draws from another key, so
    the figure reported is not the optimised training estimate (``fresh_runs=0`` skips it, the
    caller measuring on draws of its own). ``scale`` and ``interval``
    set the parameter scale as in `optimize.gradient_descent`.
    """
    choice("estimate", estimate, ESTIMATES)
    threshold_m = number("threshold_m", threshold_m, low=0.0, low_open=True, unit="m")
    choice("sampling", sampling, rel.SAMPLINGS)
    if estimate == "gaussian" and sampling != "white":
        raise ValueError("sampling: the gaussian estimate assumes independent cycles ('white')")
    runs = integer("runs", runs, low=1)
    fresh_runs = integer("fresh_runs", fresh_runs, low=0)
    width = number("width_m", 0.1 * threshold_m if width_m is None else width_m, low=0.0,
                   low_open=True, unit="m")
    s, n = problem.task.cycles, problem.robot.n
    shape = (s, n) if per_joint else (s,)
    w0 = np.asarray(weight_schedule(init, s, n))
    w0 = w0 if per_joint else w0[:, 0]
    if w0.shape != shape:
        raise ValueError(f"init: must broadcast to {shape}")
    key = jax.random.key(seed)
    draws = rel.standard_normal_draws(key, runs, s, n)
    if sampling == "systematic":
        draws = draws[:, 0]
    args = dict(threshold_m=jnp.asarray(float(threshold_m)), width_m=jnp.asarray(width),
                draws=draws, penalty_weight=jnp.asarray(float(penalty_weight)))
    static = dict(estimate=estimate, sampling=sampling, per_joint=per_joint)

    def lg(u, sc):
        return _rel_loss_and_grad(problem, u, sc, **args, **static)

    if scale is None:
        (_, _), g0 = lg(jnp.asarray(w0), jnp.asarray(1.0))
        gnorm = float(jnp.linalg.norm(g0))
        # A first Adam step of 0.05 per scaled parameter changes -log R by at most 0.05 to
        # first order (as in `optimize.gradient_descent`).
        scale = 1.0 / (math.sqrt(g0.size) * gnorm) if gnorm > 0 else 1e-3
        scale = cap_scale(scale, interval)
    scale = float(scale)
    out = minimize(lambda u: lg(u, jnp.asarray(scale)), jnp.asarray(w0 / scale),
                   optimizer=optimizer,
                   max_steps=max_steps, scale=scale,
                   history_names=("reliability", "penalty"), maximize=True,
                   progress=progress)
    schedule = np.asarray(out.params) * scale
    ev = evaluate(problem, schedule)
    fresh = base_fresh = None
    if fresh_runs:
        fresh_key = jax.random.fold_in(key, 1)
        # A schedule may break a limit (its path's constraint report says so): measured as is.
        fresh, base_fresh = (rel.measure_path(problem.robot, problem.error_model, p.q,
                                              threshold_m, runs=fresh_runs, key=fresh_key,
                                              sampling=sampling, check_limits=False)
                             for p in (ev.path, evaluate(problem, 0.0).path))
    return ReliabilityOptimum(schedule, ev.path, out.history, out.steps, out.converged, fresh,
                              base_fresh)
