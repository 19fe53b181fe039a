"""An upper bound on the white-noise reliability of *any* free point-to-point path.

Setting. A point-to-point task fixes the start configuration ``q0`` at rest and the target pose;
the joint path ``q_1 .. q_s`` in between is free, subject to the robot's own limits, on the
planner's discrete definitions (`planning.motion`): the joint range, the speed
``|qd_k| = |q_{k+1} - q_k| / dt <= qd_max``, the acceleration ``|qdd_k| <= min(qdd_max,
tau_rated / I_r)`` (``qdd`` the backward difference of ``qd`` from rest; the torque limit
through the planner's ``tau = I_r qdd``), and at rest at both ends (no motion in the first and
the last cycle). Joint errors are white (independent per cycle), so to first order the position
error of cycle k is ``e_k ~ N(0, S(q_k))``, ``S(q) = J_v(q) diag(std(q)^2) J_v(q)^T``, and the
path reliability at threshold ``l`` factorises:

    R(q_1..q_s) = prod_k P(|e_k| < l | q_k) = prod_k p(q_k).

Whatever the path, ``q_k`` lies in the box of what is reachable from q0 at rest,

    B_k = {q : |q - q0| <= F_k (per joint), q_min <= q <= q_max},   F_k = sum_{i<=k} u_i,

with ``u_i`` the largest increment a rest-to-rest path can have in cycle i (`reach_profile`:
``min`` of the speed cap and the greedy acceleration profiles from both ends of the task; on
the paper arm the acceleration allows 100 rad/s^2 against the 3.5 rad/s^2 it takes to reach
full speed in one cycle, so ``u`` is the speed cap but for the two cycles at rest). Hence
``R <= prod_k max_{q in B_k} p(q)``: the cycles decouple, each an n-dimensional maximisation
over a box. This is the bound `free_path_bound` computes.

The end. The path must also end on the target, at rest: B_k could be cut to within
``G_k = sum_{i>k} u_i`` of the target's self-motion manifold. A box around that manifold is a
valid cut only if it holds *every* configuration on the target within the limits; the manifold
of a 7-joint arm is a curve with possibly several branches, and nothing here certifies its
joint range, so by default the end is left free (the one-sided bound, valid for any target;
`FreePathBound.assumes` says so). A caller who can certify such a box passes it (``end_box``).
On the paper task the end constraint can tighten the bound by little: the free path ends within
a fraction of a point of the one-sided bound (docs/performance.md §12). The opt-in
``rest_ramp_s`` bounds the paths that also keep a speed limit ramped from rest over that time
(the free path's former default envelope, which the robot does not have).

Method. For every cycle (vmapped over cycles x starts together) ``log P(|e| >= l)`` is
minimised over the box by projected Rprop (sign-of-gradient steps with per-coordinate step
sizes, monotone: a step is taken only if it lowers the objective; the projection onto a box is a
clip), from ``q0`` and ``starts - 1`` points drawn uniformly in the box, on the cheap sphere rule
`gaussian_ball.SEARCH_RULE` (about 1e-4 relative); the best point of each cycle is then polished
on the full rule and its value computed exactly (`gaussian_ball.node_log_probabilities`).
Because the boxes are nested (``B_{k-1} subset B_k``, without an end box), the best point found
for an earlier cycle is feasible for every later one: the per-cycle values are made non-decreasing in k (a running
max), which can only bring each closer to its true maximum.

**What kind of bound.** Each per-cycle value is ``p`` at a point of ``B_k``: a *lower* estimate
of ``max_{B_k} p``. The product is an upper bound on every free path's predicted reliability
*if* each per-cycle search found the global maximum. That is not proven (the problem is not
concave); the check offered is the multistart agreement: the bound from the first
``check_starts`` starts against the bound from all ``starts`` (`FreePathBound.converged`, with
the largest per-cycle disagreement in ``max_log_gap``), and the projected-gradient residual at
each returned maximiser (``kkt_residual``); docs/performance.md records the agreement on the
paper task. Also: the bound is on the *linearised* (first-order) Gaussian reliability that
`gaussian_ball.path_reliability` computes; a Monte Carlo estimate with exact kinematics
differs from it by the linearisation error (small here) and by sampling noise.

Units: radians, metres, seconds.
"""

from __future__ import annotations

import math
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..reliability.gaussian_ball import (
    EXACT_RULE,
    SEARCH_RULE,
    ball_exceedance,
    node_log_probabilities,
    position_covariance,
    predicted_reliability,
)
from .._validate import integer, number
from ..arm.robot import Arm
from ..motion.tasks import Task

# --------------------------------------------------------------------------- the objective
# ``P(|e| >= radius)`` of a covariance, on a sphere rule (`gaussian_ball`), named for the search.


def log_exceedance(robot, error_model, q, threshold_m, rule=EXACT_RULE):
    """``log P(|e(q)| >= l)`` at one configuration: the per-cycle objective (minimised)."""
    return jnp.log(jnp.maximum(ball_exceedance(position_covariance(robot, error_model, q),
                                               threshold_m, rule), 1e-300))


# --------------------------------------------------------------------------- box search

# Its own loop, not `optimize.minimize` (one problem per call, a Python loop over steps: this is
# thousands of independent boxes advanced together inside one jitted loop) nor ``optax.rprop``
# with a projection: optax's Rprop has no monotone acceptance, so the per-cycle maxima agree to
# 1e-15 but the maximisers move along flat directions (up to 0.09 rad on the paper task), and the
# free path, which starts from them, then lands 7e-6 to 3e-5 lower in predicted R
# (docs/performance.md §12).


def _rprop(f_vg, q, lo, hi, step, iterations):
    """Projected Rprop on a batch of boxes: minimise f over [lo, hi] (each (P, n)) from q.

    ``f_vg`` maps (P, n) -> ((P,), (P, n)). Each coordinate has its own step, grown 1.2x while
    its gradient keeps its sign and halved when it flips; a move is kept only if it lowers f
    (otherwise the point stays and all its steps halve), so f never increases.
    """
    h, g = f_vg(q)

    def body(_, c):
        q, h, g, gprev, step = c
        same = g * gprev
        step = jnp.where(same > 0, step * 1.2, jnp.where(same < 0, step * 0.5, step))
        step = jnp.clip(step, 1e-13, 0.5)
        qn = jnp.clip(q - step * jnp.sign(g), lo, hi)
        hn, gn = f_vg(qn)
        ok = hn <= h
        step = jnp.where(ok[:, None], step, 0.5 * step)
        q = jnp.where(ok[:, None], qn, q)
        h = jnp.where(ok, hn, h)
        gprev = jnp.where(ok[:, None], g, 0.0)
        g = jnp.where(ok[:, None], gn, g)
        return q, h, g, gprev, step

    q, h, g, _, _ = jax.lax.fori_loop(0, iterations, body, (q, h, g, jnp.zeros_like(g), step))
    return q, h, g


@partial(jax.jit, static_argnames=("iterations", "rule"))
def _box_search(robot, error_model, threshold_m, q, lo, hi, step, *, iterations, rule):
    def f(x):
        return log_exceedance(robot, error_model, x, threshold_m, rule)

    q, h, g = _rprop(jax.vmap(jax.value_and_grad(f)), q, lo, hi, step, iterations)
    # Projected-gradient residual (per unit step): 0 at a KKT point of the box problem.
    t = 1e-8
    kkt = jnp.max(jnp.abs(jnp.clip(q - t * g, lo, hi) - q), axis=1) / t
    return q, h, kkt


@jax.jit
def _log_exceedances(robot, error_model, q_rows, threshold_m):
    return jax.vmap(lambda q: log_exceedance(robot, error_model, q, threshold_m))(q_rows)


@jax.jit
def _kkt_residual(robot, error_model, q_rows, lo, hi, threshold_m):
    """Projected-gradient residual of the exact ``log P(|e| >= l)`` per row (rows,)."""
    g = jax.vmap(jax.grad(lambda q: log_exceedance(robot, error_model, q, threshold_m)))(q_rows)
    t = 1e-8
    return jnp.max(jnp.abs(jnp.clip(q_rows - t * g, lo, hi) - q_rows), axis=1) / t


def _chunked_search(robot, model, thr, q, lo, hi, step, *, iterations, rule, chunk):
    """`_box_search` over P problems in fixed-size chunks (one compile; the last chunk padded)."""
    P = q.shape[0]
    outs = []
    for i in range(0, P, chunk):
        sl = slice(i, min(i + chunk, P))
        m = sl.stop - sl.start
        pad = chunk - m

        def padded(x):
            x = np.asarray(x)
            return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x

        o = _box_search(robot, model, thr, padded(q[sl]), padded(lo[sl]), padded(hi[sl]),
                        padded(step[sl]), iterations=iterations, rule=rule)
        outs.append([np.asarray(x)[:m] for x in o])
    return [np.concatenate(parts) for parts in zip(*outs)]


# --------------------------------------------------------------------------- the bound


class FreePathBound(NamedTuple):
    """An upper bound on the white-noise reliability of any free path of a point-to-point task.

    reliability: ``prod_k max_{B_k} P(|e| < l)``, the bound on R (see the module docstring for
      what kind of bound). log_terms (s,): the per-cycle maxima of ``log P`` (non-decreasing in
      k); maximisers (s, n) rad: where they are attained (a point of B_k each; not a path).
    starts, check_starts: the multistart sizes; check_reliability: the bound from the first
      ``check_starts`` starts only; max_log_gap: the largest per-cycle difference of the two
      (>= 0); converged: ``|log reliability - log check_reliability| <= tol``; tol.
    kkt_residual (s,): the projected-gradient residual of ``log P(|e| >= l)`` at each maximiser
      (0 at a local optimum of the box problem).
    threshold_m; seconds: wall time (compilation included on a first call).
    assumes: the set of paths the bound holds over, in one sentence (for the report).
    """

    reliability: float
    log_terms: np.ndarray
    maximisers: np.ndarray
    starts: int
    check_starts: int
    check_reliability: float
    max_log_gap: float
    converged: bool
    tol: float
    kkt_residual: np.ndarray
    threshold_m: float
    seconds: float
    assumes: str = ""

    @property
    def failure_per_cycle(self) -> np.ndarray:
        """``1 - max_{B_k} P`` per cycle (s,)."""
        return -np.expm1(self.log_terms)


def speed_envelope(cycles: int, ramp_cycles, horizon):
    """(cycles, n) fraction of the speed limit a free path may use in cycle k (rows k = 0 ..
    cycles - 1, per joint): ``min(1, k / r, (h - 1 - k) / r)`` clipped to [0, 1], with r =
    ``ramp_cycles`` and h the joint's horizon (n,) (the cycles its increments may use): 0 in
    the first and the last cycle of the horizon (the path starts and ends at rest), the limit
    reached after r cycles, the acceleration at most ``qd_max / (r dt)``. ``ramp_cycles <= 0``:
    1 everywhere (no envelope). jnp, traceable."""
    k = jnp.arange(cycles, dtype=jnp.result_type(float))[:, None]
    h = jnp.asarray(horizon, dtype=k.dtype)[None, :]
    r = jnp.asarray(ramp_cycles, dtype=k.dtype)
    on = r > 0
    r_safe = jnp.where(on, r, 1.0)
    env = jnp.clip(jnp.minimum(k / r_safe, (h - 1.0 - k) / r_safe), 0.0, 1.0)
    return jnp.where(on, env, jnp.ones_like(env))


def rest_envelope(cycles: int, ramp_cycles, horizon):
    """`speed_envelope` of a rest-to-rest path: the first and the last cycle of the horizon
    without motion (the path at rest there), full speed in between unless the opt-in ramp
    (``ramp_cycles`` > 1) makes the speed limit rise from 0 over it and fall back before the
    end. jnp, traceable."""
    return speed_envelope(cycles, jnp.maximum(jnp.asarray(ramp_cycles, dtype=float), 1.0),
                          horizon)


def ramp_cycles_of(task: Task, rest_ramp_s) -> float:
    """``rest_ramp_s / dt``: the opt-in ramp in cycles; None or 0: no ramp (0)."""
    if rest_ramp_s is None:
        return 0.0
    r = number("rest_ramp_s", rest_ramp_s, low=0.0, unit="s")
    if not math.isfinite(r):
        raise ValueError(f"rest_ramp_s: must be finite (or None for no ramp), got {r!r}")
    return r / task.dt_s


def reach_profile(robot: Arm, task: Task, rest_ramp_s: float | None = None) -> np.ndarray:
    """``u`` (s, n) rad: the largest increment ``|q_k - q_{k-1}|`` (row k - 1) a rest-to-rest
    path can have in cycle k, per joint, under the planner's own discrete definitions
    (`planning.motion`: ``qd_k = (q_{k+1} - q_k) / dt``, ``qdd`` its backward difference from
    rest): ``|d_k| <= a = dt qd_max`` (times the opt-in ramp's envelope, `rest_envelope`),
    ``|d_k - d_{k-1}| <= b = dt^2 min(qdd_max, tau_rated / I_r)`` (`Arm.acceleration_limit`)
    with ``d_0 = 0``, and the first and last cycles at rest (``d_1 = d_s = 0``). Per joint the
    greedy profiles from each end, ``u^f_k = min(c_k, u^f_{k-1} + b)`` and its mirror, bound
    every admissible ``d_k``; their minimum is itself admissible (a minimum of two b-Lipschitz
    sequences under the caps), so it is the exact pointwise maximum and the cumulative sums are
    the exact per-joint reach (`reachable_boxes`). numpy; inf where a joint has no speed limit.
    """
    s, n = task.cycles, robot.n
    a = np.asarray(robot.qd_max, dtype=float) * task.dt_s
    b = np.asarray(robot.acceleration_limit(), dtype=float) * task.dt_s ** 2
    env = np.asarray(rest_envelope(s, ramp_cycles_of(task, rest_ramp_s), np.full(n, s)))
    cap = np.where(env > 0, a[None, :] * np.where(env > 0, env, 1.0), 0.0)  # no inf * 0

    def greedy(c):
        u = np.empty_like(c)
        u[0] = c[0]
        for k in range(1, c.shape[0]):
            u[k] = np.minimum(c[k], u[k - 1] + b)
        return u

    return np.minimum(greedy(cap), greedy(cap[::-1])[::-1])


def reachable_boxes(robot: Arm, task: Task, rest_ramp_s: float | None = None, end_box=None):
    """``(lo, hi)`` (s, n) rad: the box B_k of configurations a rest-to-rest path can have at
    cycle k = 1..s: within ``F_k = sum_{i<=k} u_i`` of ``task.q0`` (`reach_profile`, exact per
    joint), cut by the joint limits. ``end_box``: ``(lo_e, hi_e)`` (n,) rad, a box the caller
    knows holds every admissible end configuration (e.g. a certified joint range of the
    target's self-motion manifold); each B_k is then also cut to within
    ``G_k = sum_{i>k} u_i`` (the reach back from the end at rest) of it. None: the end is
    free (any end configuration the limits allow; the boxes hold for any target)."""
    s, n = task.cycles, robot.n
    q0 = np.asarray(task.q0, dtype=float)
    u = reach_profile(robot, task, rest_ramp_s)
    F = np.cumsum(u, axis=0)
    lo = np.maximum(q0[None, :] - F, np.asarray(robot.q_min)[None, :])
    hi = np.minimum(q0[None, :] + F, np.asarray(robot.q_max)[None, :])
    if end_box is not None:
        elo, ehi = (np.asarray(x, dtype=float) for x in end_box)
        if elo.shape != (n,) or ehi.shape != (n,):
            raise ValueError(f"end_box: must be two arrays of shape ({n},), got "
                             f"{elo.shape}, {ehi.shape}")
        if not np.all(elo <= ehi):
            raise ValueError("end_box: lower corner must be <= upper corner per joint")
        # G_k = sum_{i>k} u_i by a reversed cumulative sum (total - F_k would be inf - inf).
        G = np.concatenate([np.cumsum(u[::-1], axis=0)[::-1][1:], np.zeros((1, n))])
        lo = np.maximum(lo, elo[None, :] - G)
        hi = np.minimum(hi, ehi[None, :] + G)
        if np.any(lo > hi):
            raise ValueError("end_box: no rest-to-rest path from q0 within the limits ends "
                             "in it")
    return lo, hi


def _assumes(rest_ramp_s, end_box) -> str:
    """`FreePathBound.assumes`: the set of paths bounded, in one sentence."""
    ramp = ("" if rest_ramp_s is None or not float(rest_ramp_s) > 0 else
            f", the speed limit ramped from and to rest over {float(rest_ramp_s):g} s")
    end = ("ending in the given end box" if end_box is not None else
           "ending anywhere (the target pose is not used)")
    return ("Bounds every path from q0 that is at rest in its first and last cycle and keeps "
            "the joint range, |qd| <= qd_max and |qdd| <= min(qdd_max, tau_rated / I_r) (the "
            f"planner's backward differences){ramp}, {end}, if each cycle's multistart search "
            "found its maximum.")


def free_path_bound(robot: Arm, task: Task, error_model, threshold_m: float, *,
                    starts: int = 64, check_starts: int | None = None, iterations: int = 80,
                    polish_iterations: int = 40, tol: float = 1e-6, seed: int = 0,
                    chunk: int = 4096, rest_ramp_s: float | None = None,
                    end_box=None) -> FreePathBound:
    """Upper bound on the predicted (white, linearised) reliability of any free path.

    Per cycle k = 1..s, ``max log P(|e| < threshold_m)`` over the box B_k of configurations a
    rest-to-rest path from ``task.q0`` can have there (`reachable_boxes`: the robot's joint
    range, speed and acceleration/torque limits), by multistart projected Rprop (``starts`` per
    cycle: q0 and uniform draws in the box, key ``seed``; ``iterations`` on the search rule,
    then ``polish_iterations`` on the exact rule from the best); the bound is the product. The
    check: the same from the first ``check_starts`` starts (default ``max(1, starts // 4)``),
    agreeing within ``tol`` in log R. Only the start, the limits and the cycle count are used
    (unless ``end_box`` is given): the bound holds whatever the target.
    rest_ramp_s: opt-in (None or 0: off, the default): the paths bounded also keep their speed
      under a limit that rises from 0 over this time and falls back to 0 over it before the end
      (`rest_envelope`), as the free path does when asked to (the robot itself has no such limit).
    end_box: ``(lo_e, hi_e)`` (n,) rad, a box that the caller guarantees holds every end
      configuration a path may have (the target's self-motion manifold within the limits); the
      boxes are then cut to what can still return to it at rest. A box that misses an
      admissible end makes the "bound" no bound: give one only if it is certified.
    ``assumes`` in the result says which set was bounded. See the module docstring for the
    local-optimisation caveat.
    """
    threshold_m = number("threshold_m", threshold_m, low=0.0, low_open=True, unit="m")
    starts = integer("starts", starts, low=1)
    check_starts = integer("check_starts", max(1, starts // 4) if check_starts is None
                           else check_starts, low=1, high=starts)
    iterations = integer("iterations", iterations, low=0)
    polish_iterations = integer("polish_iterations", polish_iterations, low=0)
    tol = number("tol", tol, low=0.0)
    chunk = integer("chunk", chunk, low=1)
    t0 = time.perf_counter()
    s, n = task.cycles, robot.n
    q0 = np.asarray(task.q0, dtype=float)
    lo, hi = reachable_boxes(robot, task, rest_ramp_s, end_box)
    # Draw starts in the box, clamped to a finite window (a joint without limits or speed limit).
    slo, shi = np.maximum(lo, q0 - 2 * math.pi), np.minimum(hi, q0 + 2 * math.pi)
    u = np.asarray(jax.random.uniform(jax.random.key(seed), (s, starts, n), dtype=jnp.float64))
    Q = slo[:, None, :] + u * (shi - slo)[:, None, :]
    Q[:, 0, :] = np.clip(q0, lo, hi)
    LO, HI = np.repeat(lo, starts, axis=0), np.repeat(hi, starts, axis=0)
    step = np.minimum(0.1 * (np.repeat(shi - slo, starts, axis=0)) + 1e-3, 0.5)
    thr = float(threshold_m)
    chunk = max(1, min(int(chunk), s * starts))
    q_found, _, _ = _chunked_search(robot, error_model, thr, Q.reshape(-1, n), LO, HI, step,
                                    iterations=iterations, rule=SEARCH_RULE, chunk=chunk)
    # Exact values at every found point: the multistart check compares these.
    exact = -np.concatenate([  # -log exceedance: larger is better
        np.asarray(_log_exceedances(robot, error_model, jnp.asarray(q_found[i:i + chunk]), thr))
        for i in range(0, s * starts, chunk)]).reshape(s, starts)
    q_found = q_found.reshape(s, starts, n)
    best_all = np.argmax(exact, axis=1)
    best_sub = np.argmax(exact[:, :check_starts], axis=1)
    # Polish each cycle's best point on the exact rule, with small steps.
    qb = q_found[np.arange(s), best_all]
    if polish_iterations > 0:
        q_pol, _, _ = _chunked_search(robot, error_model, thr, qb, lo, hi,
                                      np.full_like(qb, 1e-4), iterations=polish_iterations,
                                      rule=EXACT_RULE, chunk=min(chunk, s))
    else:
        q_pol = qb
    terms_pol = node_log_probabilities(robot, error_model, q_pol, thr)
    terms_raw = node_log_probabilities(robot, error_model, qb, thr)
    better = terms_pol >= terms_raw
    q_best = np.where(better[:, None], q_pol, qb)
    terms = np.where(better, terms_pol, terms_raw)
    terms_sub = node_log_probabilities(robot, error_model, q_found[np.arange(s), best_sub],
                                       thr)

    def running_max(t, q):
        # An earlier cycle's point is feasible later on wherever it lies in the later box (all
        # of them when the boxes are nested, as without an end box): its value then is a better
        # lower estimate of the later maximum.
        idx = np.zeros(s, dtype=int)
        for k in range(1, s):
            j = idx[k - 1]
            inside = np.all(q[j] >= lo[k]) and np.all(q[j] <= hi[k])
            idx[k] = j if inside and t[j] > t[k] else k
        return t[idx], q[idx]

    terms, q_best = running_max(terms, q_best)
    terms_sub, _ = running_max(terms_sub, q_found[np.arange(s), best_sub])
    kkt = np.asarray(_kkt_residual(robot, error_model, jnp.asarray(q_best), lo, hi, thr))
    logR, logR_sub = float(np.sum(terms)), float(np.sum(terms_sub))
    return FreePathBound(
        reliability=math.exp(logR), log_terms=terms, maximisers=q_best, starts=int(starts),
        check_starts=check_starts, check_reliability=math.exp(logR_sub),
        max_log_gap=float(np.max(terms - terms_sub)), converged=abs(logR - logR_sub) <= tol,
        tol=float(tol), kkt_residual=kkt, threshold_m=thr, seconds=time.perf_counter() - t0,
        assumes=_assumes(rest_ramp_s, end_box))
