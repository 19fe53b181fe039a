"""The white-noise tracking optimum: the exact-tracking joint path of highest predicted reliability.

An arm with one redundant DOF (n joints, a task of dimension n - 1: the 6-D pose of a 7-joint
arm, or a 2-D position of a planar 3-joint arm) tracks a desired path given at the s + 1 cycle
boundaries. At each boundary the configurations with exact task value form a one-dimensional
self-motion manifold. Joint errors are Gaussian, independent per joint and per cycle ("white"),
with std ``error_model.std(q)`` (n,) rad, so the linearised end-effector position error of cycle
k is ``e_k ~ N(0, S_k)``, ``S_k = J_v(q_k) diag(std(q_k)^2) J_v(q_k)^T``, and the predicted path
reliability at threshold l is

    R = prod_{k=1..s} P(|e_k| < l),     -log R = sum_k c_k(q_k),   c(q) = -log P(|e(q)| < l).

The cost is additive over cycles and each q_k lives on a curve, so a dynamic programme over a
grid along the curves, with the joint limits as node constraints and the joint speed limit as
the allowed transitions, is globally optimal up to the grid. The grid is refined by halving the
arc step until the optimum's predicted reliability settles (`TrackingOptimum.convergence`).

**Exact for white sampling only.** Under systematic (one draw per run) or random-walk joint
errors the cycles are not independent, R is not a product and the white optimum is no longer
optimal: it is then a heuristic path, to be measured under the true sampling (Monte Carlo).

Pipeline (array code, jitted; Python loops only over refinement levels and cost chunks):

1. The w = 0 path: minimum-norm resolved-rate tracking (Newton with the damped pseudo-inverse
   from the previous cycle's configuration), the start of continuation and the reference the
   optimum is compared with (`min_norm_q`).
2. Skeleton: from each cycle's w = 0 node, arc-length continuation along the unit null vector of
   the task Jacobian (its sign fixed at the start node by the generalised cross product, then
   carried by projecting the previous tangent onto the new null space), Newton-corrected onto
   the pose. All cycles and both directions advance together (vmap inside one while loop). A
   curve stops at the first joint-limit crossing, at a near-singular Jacobian (a branch point),
   at a Newton failure, or where the speed limit cannot reach from q0 by that cycle; a return to
   the start node (a closed loop) is reported and continuation goes on around it, so each
   cycle's manifold is held in its universal cover (the "lifted" arc coordinate from the w = 0
   node): a continuous path on a loop is a continuous path in the lift, so nothing is lost and
   no seam is needed.
3. Exact costs on a lattice of skeleton nodes (every ``cost_stride``-th node) with the exact
   3-D Gaussian ball probability (`mrel_jax.gaussian_ball`; no moment fit, no bound).
4. Per refinement level: grid nodes every ``arc_step / 2^j`` along each cycle's curve, their
   joint positions by cubic Hermite interpolation of the skeleton (nodes and unit tangents, with
   the segment's arc length), their costs by cubic interpolation of log(cost) on the exact
   lattice (its error: docs/performance.md §12). Because the
   arc coordinate of every cycle starts at the w = 0 node, which moves with zero self-motion,
   neighbouring cycles' coordinates agree and the speed-feasible transitions form a band in the
   node index (its edges are checked: a feasible transition there is reported). Exact pruning
   keeps only nodes that can lie on a path better than the best known one (node cost <= that
   path's cost minus every other cycle's smallest node cost), a window per cycle. The DP (the
   recursion of `dp_over_grid`: a `lax.scan` over cycles with a (nodes,) cost vector, min over
   the band with the speed limit checked joint by joint) and the backtrack give the optimal
   nodes, which are then Newton-corrected exactly onto the poses.
5. Every reported reliability is exact: the corrected path's per-cycle log probabilities are
   recomputed with the exact ball probability (`predicted_reliability`), not taken from the
   interpolated DP costs.

Torque (``|I_r qdd| <= tau_rated``, qdd by backward differences from rest) couples three cycles
and is not a DP transition here: it is checked on the result and reported in ``violations``.
Units: radians, metres, seconds throughout.

Figures on the paper task (what the optimum gains, the bound, the run time): docs/performance.md
§12.
"""

from __future__ import annotations

import math
import time
import warnings
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from ..reliability.gaussian_ball import (  # noqa: F401 (predicted_reliability: re-exported)
    node_log_probabilities,
    path_log_terms,
    predicted_reliability,
)
from ..arm.kinematics import fk_and_jacobian
from ..arm.robot import Arm
from ..motion.tasks import Task, desired_path

_DEG = math.pi / 180.0
POSE_ROWS = (0, 1, 2, 3, 4, 5)  # rows of [v; omega]: the full 6-D pose task
POSITION_ROWS = (0, 1, 2)  # 3-D position task (a 4-joint spatial arm)
PLANAR_ROWS = (0, 1)  # x-y position task (a 3-joint planar arm)

# Termination codes of a traced curve (one cycle, one direction); _RANGE: traced as far as
# asked (the speed-reachable range or max_arc_rad), the component may go on beyond.
_RANGE, _LIMIT, _SINGULAR, _NEWTON = 0, 1, 2, 3
_REASONS = {_LIMIT: "joint_limit", _SINGULAR: "singular", _NEWTON: "newton_failed"}
# Skeleton steps per compiled block of the self-motion trace (`_skeleton`, `_trace`).
_TRACE_BLOCK_STEPS = 512


# ------------------------------------------------------------------------------ results
class NoFeasiblePath(ValueError):
    """No tracking path meets the joint speed and angle limits on the grid: the task asks more
    of the joints than their limits allow (the message names the first cycle out of reach)."""


class Branch(NamedTuple):
    """One event met while tracing the self-motion manifold of one cycle.

    cycle: cycle index k; direction: +1 / -1 along the null vector from the w = 0 node;
    kind: ``"joint_limit"`` (end of the component inside the limits; ``detail`` names the
    joint), ``"singular"`` (near-singular Jacobian: a branch point, continuation stops there),
    ``"newton_failed"`` (continuation stops there) or ``"closed_loop"`` (the curve returned to
    the w = 0 node: ``arc_rad`` is the loop length; continuation goes on around it); arc_rad:
    lifted arc coordinate from the w = 0 node (joint-space Euclidean, radians, signed by
    direction; the loop length unsigned). A curve with no event was traced as far as asked.
    """

    cycle: int
    direction: int
    kind: str
    arc_rad: float
    detail: str = ""


class TrackingOptimum(NamedTuple):
    """Result of `tracking_optimum`.

    q                      (s+1, n) rad: the optimal joint path (exact tracking, q[0] = q0)
    predicted_reliability  exact white-noise linearised reliability of ``q`` (product, k=1..s)
    log_terms              (s,) ``log P(|e_k| < l)`` of ``q``, cycles 1..s (exact)
    upper_bound            product of the per-cycle bounds: no speed-feasible tracking path from
                           q0 on the traced manifold component has a higher predicted
                           reliability (up to the cost interpolation, ~1e-7 relative per cycle,
                           and the parabolic refinement between the finest grid's nodes)
    upper_bound_log_terms  (s,) best ``log P`` at each cycle over the traced range (with
                           ``reach_cone``: the nodes the speed limit can reach from q0 by that
                           cycle), the coupling between cycles ignored
    min_norm_q             (s+1, n) the w = 0 minimum-norm path corrected onto the poses (exact
                           tracking; not the planned w = 0 path of `experiment`, which drifts)
    min_norm_reliability   its exact predicted reliability
    arc_rad                (s+1,) lifted arc coordinate of ``q`` on each cycle's manifold (rad,
                           from the w = 0 node)
    convergence            list of ``(arc_step_rad, predicted R of that level's optimum)``
    levels                 list of dicts per refinement level: grid nodes per cycle, DP window
                           after pruning, band, DP objective (interpolated costs) and exact R,
                           largest cost-interpolation error and Newton correction on the path,
                           band saturation, time
    converged              whether successive levels agreed within ``tol``
    branches               list of `Branch` events of the tracing
    feasible               speed limits, joint limits and exact tracking all met by ``q``
    violations             dict: max pose residual (m, rad), speed and torque excess, joint-limit
                           excess, counts of violating cycles, and whether the DP band was ever
                           saturated (then a wider band could find more)
    evaluations            dict: exact cost evaluations, skeleton nodes, DP transitions
    timing                 dict of wall-clock seconds per stage (the first call with given shapes
                           includes compiling; a repeat call reuses the compiled code)
    """

    q: Any
    predicted_reliability: float
    log_terms: Any
    upper_bound: float
    upper_bound_log_terms: Any
    min_norm_q: Any
    min_norm_reliability: float
    arc_rad: Any
    convergence: list
    levels: list
    converged: bool
    branches: list
    feasible: bool
    violations: dict
    evaluations: dict
    timing: dict


class DPResult(NamedTuple):
    """Result of `dp_over_grid`: ``path`` (s+1,) node index per cycle (``path[0]`` the start),
    ``total_cost`` sum of ``costs[k, path[k]]`` over k = 1..s (inf if no feasible path),
    ``band_saturated`` whether a feasible transition was found at the band's edge (the band may
    then be too narrow)."""

    path: Any
    total_cost: float
    band_saturated: bool


# ------------------------------------------------------------------------------ the task
def _task_residual(robot: Arm, rows: tuple, q, p_d, R_d):
    """Task residual ``(m,)`` (desired minus actual: ``[dp; rotation error]`` rows), the task
    Jacobian ``(m, n)`` and the position Jacobian ``(3, n)`` at one configuration ``q`` (n,)."""
    T, J6 = fk_and_jacobian(robot, q)
    dp = p_d - T[:3, 3]
    if max(rows) >= 3:
        e6 = jnp.concatenate([dp, geometry.rotation_error(R_d, T[:3, :3])])
    else:  # position-only task: no orientation to compute
        e6 = jnp.concatenate([dp, jnp.zeros(3, dtype=dp.dtype)])
    idx = np.asarray(rows)
    return e6[idx], J6[idx], J6[:3]


def _newton(robot, rows, q, p_d, R_d, iters: int, damping):
    """``iters`` Newton steps onto the task value; returns (q, last step norm, last J, last L)
    (J and L at the point before the last step). A rolled loop: one body to compile."""
    def it(_, c):
        q = c[0]
        e, J, _ = _task_residual(robot, rows, q, p_d, R_d)
        dq, L = geometry.damped_least_squares(J, e, damping)
        return q + dq, jnp.linalg.norm(dq), J, L

    m = len(rows)
    init = (q, jnp.zeros((), q.dtype), jnp.zeros((m, q.shape[0]), q.dtype),
            jnp.zeros((m, m), q.dtype))
    return jax.lax.fori_loop(0, iters, it, init)


@partial(jax.jit, static_argnames=("rows", "iters"))
def _w0_path(robot, rows, q0, P, Rs, iters, damping):
    """The w = 0 (minimum-norm) tracking path: cycle k Newton-corrected from cycle k-1's node.

    q0 (n,) rad; P (s+1, 3) m; Rs (s+1, 3, 3). Returns the path (s+1, n) (row 0 is q0
    corrected onto pose 0, a no-op when q0 is the task's start) and its unit null vectors
    (s+1, n) (`_start_tangents`)."""
    def step(q, x):
        q, _, _, _ = _newton(robot, rows, q, x[0], x[1], iters, damping)
        return q, q

    _, Q = jax.lax.scan(step, q0, (P, Rs))
    return Q, _start_tangents(robot, rows, Q, P, Rs)


@partial(jax.jit, static_argnames=("rows", "iters"))
def _correct_rows(robot, rows, Q, P, Rs, iters, damping):
    """Newton-correct each row of Q (C, n) onto its own pose; returns (corrected Q, max |task
    residual| (C,) after the correction, the same before it)."""
    def one(q, p, R):
        e0, _, _ = _task_residual(robot, rows, q, p, R)
        q, _, _, _ = _newton(robot, rows, q, p, R, iters, damping)
        e, _, _ = _task_residual(robot, rows, q, p, R)
        return q, jnp.max(jnp.abs(e)), jnp.max(jnp.abs(e0))

    return jax.vmap(one)(Q, P, Rs)


@partial(jax.jit, static_argnames=("rows",))
def _start_tangents(robot, rows, Q, P, Rs):
    """Unit null vectors (C, n) at the start nodes Q (C, n), sign from `geometry.null_direction`."""
    def one(q, p, R):
        _, J, _ = _task_residual(robot, rows, q, p, R)
        t = geometry.null_direction(J)
        return t / jnp.linalg.norm(t)

    return jax.vmap(one)(Q, P, Rs)


def _hadamard_ratio(J, L):
    """``sqrt(det J J^T) / prod(row norms of J)`` in [0, 1]: 1 for orthogonal rows, 0 at a
    singularity (also when a row vanishes); invariant to the rows' units (metres vs radians)."""
    den = jnp.prod(jnp.linalg.norm(J, axis=1))
    return jnp.where(den > 0, jnp.prod(jnp.diagonal(L)) / jnp.where(den > 0, den, 1.0), 0.0)


@partial(jax.jit, static_argnames=("pad",))
def _trace_start(robot, q_start, t_start, reach, pad):
    """The state `_trace` starts from: B curves at their start nodes (step 0). One program
    (its dozen eager operations would each be a program of their own)."""
    B = q_start.shape[0]
    in_lim0 = jnp.all((q_start >= robot.q_min[None, :]) & (q_start <= robot.q_max[None, :]),
                      axis=1)
    return dict(
        j=jnp.asarray(0), q=q_start, t=t_start,
        active=jnp.ones(B, bool),
        stop_at=reach + pad,  # last step to take
        n_traced=jnp.ones(B, jnp.int32),
        n_valid=jnp.where(in_lim0, reach + 1, 0).astype(jnp.int32),
        reason=jnp.where(in_lim0, _RANGE, _LIMIT).astype(jnp.int32),
        closed_at=jnp.full(B, -1, jnp.int32),
        ratio_min=jnp.ones(B, q_start.dtype),
    )


@partial(jax.jit, static_argnames=("rows", "block", "pad", "iters"))
def _trace(robot, rows, state, q_start, P, Rs, h, block, pad, iters, damping, newton_tol,
           sing_tol):
    """Arc-length continuation of B curves at once (one per cycle and direction), ``block``
    steps on from ``state`` (`_trace_start`, or the state a previous block returned).

    q_start (B, n): the curves' start nodes (on the manifold; the start tangents are in the
    first state), oriented along the direction of travel; P (B, 3), Rs (B, 3, 3) the curve's
    pose. The state's ``stop_at`` (B,) is the last step to take: the speed-reachable range plus
    ``pad`` steps; ``pad`` steps are taken past a joint-limit crossing as well, so that the cost
    interpolation has its stencil at the component's ends. Step ``h`` rad of arc.

    Returns the state after the block and its nodes and unit tangents Q, T (B, block, n), the
    block's step i at index i - 1 (a curve that stopped repeats its last node; zeros past the
    last step any curve took). In the state:
    ``n_traced`` (B,) nodes written (positions trustworthy), ``n_valid`` (B,) nodes from the start
    before the first joint-limit crossing / failure / reach (take the minimum with
    ``n_traced``), ``reason`` (B,) termination code, ``closed_at`` (B,) step at which the curve
    came back to the start (-1 if never), ``ratio_min`` (B,) smallest Hadamard ratio met on the
    valid part, ``active`` (B,) whether the curve goes on (trace another block).
    """
    B, n = q_start.shape
    lo, hi = robot.q_min, robot.q_max
    j0 = state["j"]

    def step(q, t, p, R):
        qn, dq_norm, J, L = _newton(robot, rows, q + h * t, p, R, iters, damping)
        # The new tangent: the previous one projected onto the null space at the new node
        # (keeps the orientation; J is from before the last, ~1e-9 rad, correction).
        tn = t - geometry.damped_least_squares(J, J @ t, damping)[0]
        tn = tn / jnp.linalg.norm(tn)
        return qn, tn, dq_norm, _hadamard_ratio(J, L)

    def cond(c):
        return (c["j"] < j0 + block) & jnp.any(c["active"])

    def body(c):
        j = c["j"] + 1
        qn, tn, dqn, ratio = jax.vmap(step)(c["q"], c["t"], P, Rs)
        active = c["active"]
        still_valid = active & (j < c["n_valid"])  # this node would be inside the valid part
        fail_newton = ~(dqn < newton_tol)  # also catches NaN
        fail_sing = ratio < sing_tol
        failed = active & (fail_newton | fail_sing)
        out_lim = ~jnp.all((qn >= lo[None, :]) & (qn <= hi[None, :]), axis=1)
        hit_limit = still_valid & out_lim & ~failed
        # Failure ends the curve at once (positions beyond are not trustworthy).
        n_valid = jnp.where(failed & (j < c["n_valid"]), j, c["n_valid"])
        n_valid = jnp.where(hit_limit, j, n_valid)
        reason = jnp.where(failed & still_valid,
                           jnp.where(fail_sing, _SINGULAR, _NEWTON), c["reason"])
        reason = jnp.where(hit_limit, _LIMIT, reason)
        stop_at = jnp.where(hit_limit, jnp.minimum(c["stop_at"], j + pad), c["stop_at"])
        write = active & ~failed
        q = jnp.where(write[:, None], qn, c["q"])
        t = jnp.where(write[:, None], tn, c["t"])
        Q = c["Q"].at[:, j - j0 - 1].set(q)
        T = c["T"].at[:, j - j0 - 1].set(t)
        n_traced = jnp.where(write, j + 1, c["n_traced"])
        back = write & (c["closed_at"] < 0) & (j >= 4) & (
            jnp.linalg.norm(qn - q_start, axis=1) < 0.5 * h)
        closed_at = jnp.where(back, j, c["closed_at"])
        ratio_min = jnp.where(still_valid & ~failed, jnp.minimum(c["ratio_min"], ratio),
                              c["ratio_min"])
        active = write & (j < stop_at)
        return dict(c, j=j, q=q, t=t, Q=Q, T=T, active=active, stop_at=stop_at,
                    n_traced=n_traced, n_valid=n_valid, reason=reason, closed_at=closed_at,
                    ratio_min=ratio_min)

    zeros = jnp.zeros((B, block, n), q_start.dtype)
    c = jax.lax.while_loop(cond, body, dict(state, Q=zeros, T=zeros))
    Q, T = c.pop("Q"), c.pop("T")
    return c, Q, T


# ------------------------------------------------------------------------------ exact costs
# The node costs are `gaussian_ball.node_log_probabilities`; a path's value is
# `gaussian_ball.predicted_reliability` (re-exported here with `path_log_terms`).


# ------------------------------------------------------------------------------ the DP kernel
def _dp_scan(V0, X0, a0, xs, node_fn, step_limit, band: int, pad: int):
    """Forward DP over cycles 1..s: ``V_{k+1}(y) = c_{k+1}(y) + min V_k(x)`` over predecessors
    x with ``|x - y| <= band`` (global node indices) and ``|X_{k+1}(y) - X_k(x)| <=
    step_limit`` joint by joint.

    Each cycle holds a window of m nodes, global indices ``a_k + [0, m)`` (a_k = 0: the whole
    grid). V0 (m,) cost at cycle 0 (inf where not a start); X0 (n, m) positions at cycle 0
    (joints first: each offset's check reads contiguous rows, faster on CPU); a0 its
    window start; xs: per-cycle inputs (leading axis s) that ``node_fn`` turns into (positions
    (n, m), costs (m,) with inf at invalid nodes, window start a_k). ``pad`` (static) >= band +
    max |a_{k+1} - a_k|. Returns the final cost vector (m,), the global arg offsets (s, m) int32
    (predecessor = y + offset), per-cycle band saturation flags (s,), the window starts (s,) and
    whether any node of the cycle is reachable (s,).
    """
    m = V0.shape[0]
    n = X0.shape[0]
    inf = jnp.asarray(jnp.inf, V0.dtype)

    def cycle(carry, x):
        V, X, a = carry
        Xn, cn, an = node_fn(x)
        Vp = jnp.concatenate([jnp.full(pad, inf), V, jnp.full(pad, inf)])
        Xp = jnp.concatenate([jnp.broadcast_to(X[:, :1], (n, pad)), X,
                              jnp.broadcast_to(X[:, -1:], (n, pad))], axis=1)
        # Offset o = d - band of local node y reads the previous window at y + o + (an - a).
        base = pad - band + (an - a)

        def feasible(d):
            Vs = jax.lax.dynamic_slice_in_dim(Vp, base + d, m)
            Xs = jax.lax.dynamic_slice_in_dim(Xp, base + d, m, axis=1)
            return Vs, jnp.all(jnp.abs(Xn - Xs) <= step_limit[:, None], axis=0)

        def offset(d, acc):
            best, arg = acc
            Vs, ok = feasible(d)
            cand = jnp.where(ok, Vs, inf)  # an unreachable predecessor has Vs = inf anyway
            better = cand < best
            return jnp.where(better, cand, best), jnp.where(better, d - band, arg)

        best, arg = jax.lax.fori_loop(0, 2 * band + 1, offset,
                                      (jnp.full(m, inf), jnp.zeros(m, jnp.int32)))
        # Band check, outside the loop (a reduction inside it would stop XLA fusing the loop
        # body): a feasible transition from a reachable node at either edge of the band.
        edge = jnp.asarray(False)
        for d in (0, 2 * band):
            Vs, ok = feasible(d)
            edge = edge | jnp.any(ok & (Vs < inf) & (cn < inf))
        Vn = jnp.where(cn < inf, cn + best, inf)
        return (Vn, Xn, an), (arg, edge, an, jnp.any(Vn < inf))

    (V, _, _), (args, edges, starts, reached) = jax.lax.scan(
        cycle, (V0, X0, jnp.asarray(a0, jnp.int32)), xs)
    return V, args, edges, starts, reached


def _backtrack(V, args, starts, a0):
    """Optimal global node index per cycle (s+1,) from the final costs V (m,), the offsets
    (s, m) and the window starts (s,) of cycles 1..s (a0: cycle 0's)."""
    g_last = starts[-1] + jnp.argmin(V)

    def back(g, x):
        a_row, a = x
        return g + a_row[g - a], g

    g0, path = jax.lax.scan(back, g_last, (args, starts), reverse=True)
    return jnp.concatenate([g0[None], path])


@partial(jax.jit, static_argnames=("band",))
def _dp_arrays(costs, positions, step_limit, start_index, band):
    m = costs.shape[1]
    V0 = jnp.where(jnp.arange(m) == start_index, 0.0, jnp.inf).astype(costs.dtype)
    XT = jnp.swapaxes(positions, 1, 2)  # (s+1, n, m)
    zeros = jnp.zeros(costs.shape[0] - 1, jnp.int32)
    V, args, edges, starts, _ = _dp_scan(V0, XT[0], 0, (XT[1:], costs[1:], zeros),
                                         lambda x: x, step_limit, band, band)
    return V, _backtrack(V, args, starts, 0), edges


def dp_over_grid(costs, positions, step_limit, *, start_index: int = 0,
                 band: int | None = None) -> DPResult:
    """Exact DP over a grid of nodes on s+1 cycles: the minimum-cost path from a fixed start.

    costs (s+1, m): node cost (e.g. ``-log P``), ``inf`` (or NaN) marks an invalid node; row 0 is
      ignored (cycle 0 is fixed at ``start_index``).
    positions (s+1, m, n): joint positions of the nodes, rad.
    step_limit (n,): largest allowed ``|q_{k+1} - q_k|`` per joint per cycle (``qd_max * dt``).
    band: only predecessors with ``|index difference| <= band`` are considered (nodes ordered
      along each cycle's curve, so the feasible ones are near the same index); None: all.

    Returns `DPResult`: the optimal node index per cycle and the total cost of cycles 1..s.
    """
    costs = jnp.asarray(costs)
    costs = jnp.where(jnp.isnan(costs), jnp.inf, costs)
    m = costs.shape[1]
    band = m - 1 if band is None else int(min(band, m - 1))
    V, path, edges = _dp_arrays(costs, jnp.asarray(positions, costs.dtype),
                                jnp.asarray(step_limit, costs.dtype), start_index, band)
    total = float(jnp.min(V))
    saturated = bool(jnp.any(edges)) and band < m - 1
    if not math.isfinite(total):
        return DPResult(None, math.inf, saturated)
    return DPResult(np.asarray(path), total, saturated)


# ------------------------------------------------------------------------------ grid levels
def _hermite(Qs, Ts, ell, x):
    """Joint positions (M, n) at fractional skeleton coordinates x (M,) by cubic Hermite on
    nodes Qs (N, n), unit tangents Ts (N, n) and segment arc lengths ell (N-1,)."""
    N = Qs.shape[0]
    seg = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, N - 2)
    H = _hermite_basis(x - seg)
    l = ell[seg][:, None]
    return (H[0][:, None] * Qs[seg] + H[1][:, None] * l * Ts[seg]
            + H[2][:, None] * Qs[seg + 1] + H[3][:, None] * l * Ts[seg + 1])


def _lagrange(logc, z):
    """Cubic (4-point Lagrange) interpolation of lattice values logc (K,) at coordinates z
    (M,) in lattice units (stencil: the cell's nodes and one either side, shifted inwards at
    the ends); NaN where the stencil touches a missing value."""
    K = logc.shape[0]
    b = jnp.clip(jnp.floor(z).astype(jnp.int32) - 1, 0, K - 4)
    L = _lagrange_weights(z - b)
    return L[0] * logc[b] + L[1] * logc[b + 1] + L[2] * logc[b + 2] + L[3] * logc[b + 3]


def _hermite_basis(u):
    """Cubic Hermite basis (4, len(u)) at parameters u in [0, 1]."""
    return jnp.stack([2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2,
                      u**3 - u**2])


def _lagrange_weights(t):
    """4-point Lagrange weights (4, ...) on nodes 0, 1, 2, 3 at coordinates t."""
    return jnp.stack([-(t - 1) * (t - 2) * (t - 3) / 6, t * (t - 2) * (t - 3) / 2,
                      -t * (t - 1) * (t - 3) / 2, t * (t - 1) * (t - 2) / 6])


def _node_costs(cycle_data, g, r, cost_stride: int):
    """Interpolated costs at global grid indices g (any shape) of one cycle at subdivision r,
    inf outside the cycle's valid arc range (joint limits not checked node by node: used
    where a superset of the valid nodes is safe, for pruning and bounds)."""
    _, _, _, logc, lo, hi = cycle_data
    x = g.astype(logc.dtype) / r
    c = jnp.exp(_lagrange(logc, x / cost_stride))
    return jnp.where((x >= lo) & (x <= hi) & jnp.isfinite(c), c, jnp.inf)


def _window_nodes(cycle_data, a, width: int, r, cost_stride: int, q_min, q_max):
    """Grid nodes ``a + [0, width)`` (global indices; index g sits at skeleton coordinate
    g / r) of one cycle at subdivision r: positions (n, width) (joints first, for `_dp_scan`)
    and costs (width,) (``-log P``, inf where invalid: outside the valid arc range, outside the
    joint limits, or no exact costs in the interpolation stencil)."""
    Qs, Ts, ell, _, _, _ = cycle_data
    g = a + jnp.arange(width)
    X = _hermite(Qs, Ts, ell, g.astype(Qs.dtype) / r).T
    c = _node_costs(cycle_data, g, r, cost_stride)
    inside = jnp.all((X >= q_min[:, None]) & (X <= q_max[:, None]), axis=0)
    return X, jnp.where(inside, c, jnp.inf)


@partial(jax.jit, static_argnames=("cost_stride", "chunk"))
def _level_scan(skel, tau, r, m, cost_stride, chunk=4096):
    """Per cycle (s+1,), over the m grid nodes at subdivision r: the smallest node cost, the
    smallest parabola-refined cost (at each local minimum, the vertex of the parabola through
    it and its neighbours: the per-cycle bound between grid nodes), and the first / last node
    index with cost <= tau (s+1,) (-1 / -2 if none). Costs only (`_node_costs`), in chunks
    of nodes, with r and m traced: one compile serves every refinement level."""
    inf = jnp.inf

    def one(x):
        data, t = x

        def chunk_stats(i, acc):
            cmin, vmin, first, last = acc
            g = i * chunk + jnp.arange(chunk)
            here = g < m
            c = jnp.where(here, _node_costs(data, g, r, cost_stride), inf)
            cm = jnp.where(g - 1 >= 0, _node_costs(data, g - 1, r, cost_stride), inf)
            cp = jnp.where(g + 1 < m, _node_costs(data, g + 1, r, cost_stride), inf)
            curv = cm - 2 * c + cp
            ok = (c <= cm) & (c <= cp) & (cm < inf) & (cp < inf) & (curv > 0)
            vertex = jnp.where(ok, jnp.minimum(c - (cp - cm) ** 2 / (8 * jnp.where(ok, curv, 1.0)),
                                               c), c)
            keep = c <= t
            return (jnp.minimum(cmin, jnp.min(c)), jnp.minimum(vmin, jnp.min(vertex)),
                    jnp.minimum(first, jnp.min(jnp.where(keep, g, m))),
                    jnp.maximum(last, jnp.max(jnp.where(keep, g, -1))))

        n_chunks = (m + chunk - 1) // chunk
        cmin, vmin, first, last = jax.lax.fori_loop(
            0, n_chunks, chunk_stats, (inf, inf, m, jnp.asarray(-1, m.dtype)))
        none = first > last
        return cmin, vmin, jnp.where(none, -1, first), jnp.where(none, -2, last)

    return jax.lax.map(one, (skel, tau))


@partial(jax.jit, static_argnames=("cost_stride", "width", "pad"))
def _dp_level(skel, starts, start_index, step_limit, q_min, q_max, r, band, cost_stride,
              width, pad):
    """The DP at one refinement level (subdivision r of the skeleton, band in grid nodes).

    skel: per-cycle skeleton arrays (leading axis s+1). Cycle k holds the window
    ``starts[k] + [0, width)`` of grid nodes: the nodes that survived pruning, or the whole
    grid (starts 0). r and band are traced: one compile serves every level with the same
    (width, pad). Returns the optimal global node index per cycle (s+1,), their positions
    (s+1, n) and interpolated costs (s+1,), the DP objective, the band saturation flag and
    per cycle (s,) whether any node is reachable."""
    def node_fn(x):
        return (*_window_nodes(x[0], x[1], width, r, cost_stride, q_min, q_max), x[1])

    X0, c0, a0 = node_fn((jax.tree_util.tree_map(lambda a: a[0], skel), starts[0]))
    V0 = jnp.where(a0 + jnp.arange(width) == start_index, 0.0, jnp.inf).astype(c0.dtype)
    rest = (jax.tree_util.tree_map(lambda a: a[1:], skel), starts[1:])
    V, args, edges, wstarts, reached = _dp_scan(V0, X0, a0, rest, node_fn, step_limit, band,
                                                pad)
    path = _backtrack(V, args, wstarts, a0)

    def chosen(data, g):
        # The chosen node alone: the same interpolation as `_window_nodes`, at one point.
        Qs, Ts, ell, logc, _, _ = data
        x = (g / r).astype(Qs.dtype)[None]
        return _hermite(Qs, Ts, ell, x)[0], jnp.exp(_lagrange(logc, x / cost_stride))[0]

    Xp, cp = jax.vmap(chosen)(skel, path)
    return path, Xp, cp, jnp.min(V), jnp.any(edges), reached


# ------------------------------------------------------------------------------ main entry
_MIN_WIDTH, _MIN_PAD = 2048, 256  # DP window floors (grid nodes): cheap, and fewer compiles


def _round_up(x: int) -> int:
    """x rounded up to 64 or to 1, 1.5, 2, 3, 4, 6, ... times a power of two (<= 50% waste;
    few distinct static shapes)."""
    v = 64
    while v < x:
        v = v * 3 // 2 if (v & (v - 1)) == 0 else v * 4 // 3
    return v


def _torque_and_speed(robot, q, dt):
    """(speed excess (s,) rad/s, torque excess (s,) N m, max |qd|/qd_max, max |tau|/tau_rated):
    qd by differences, qdd by backward differences from rest (q_{-1} = q_0)."""
    q = np.asarray(q)
    qd = np.diff(q, axis=0) / dt  # (s, n): speed over cycle k -> k+1
    qd_full = np.concatenate([np.zeros((1, q.shape[1])), qd], axis=0)  # at rest before cycle 0
    qdd = np.diff(qd_full, axis=0) / dt  # (s, n)
    tau = np.asarray(robot.I_r)[None, :] * qdd
    vmax, tmax = np.asarray(robot.qd_max), np.asarray(robot.tau_rated)
    speed_excess = np.max(np.abs(qd) - vmax[None, :], axis=1)
    torque_excess = np.max(np.abs(tau) - tmax[None, :], axis=1)
    return speed_excess, torque_excess, float(np.max(np.abs(qd) / vmax[None, :])), float(
        np.max(np.abs(tau) / tmax[None, :]))


_desired_path = jax.jit(desired_path)  # one compile instead of ~150 small eager ones


def tracking_optimum(robot: Arm, task: Task, error_model, threshold_m: float, *,
                     q_init=None, arc_step_rad: float = 0.5 * _DEG, tol: float = 1e-4,
                     max_refinements: int = 4, damping: float = 1e-9, cost_stride: int = 4,
                     rows: tuple = POSE_ROWS, **options) -> TrackingOptimum:
    """The white-noise tracking optimum of ``task`` (see the module docstring).

    robot: an arm (`Arm`) with ``n = len(rows) + 1`` joints (one redundant DOF).
    task: the `Task`; its desired path (`desired_path`) is tracked exactly at every cycle
      boundary, cycle 0 is fixed at ``task.q0`` and the arm starts from rest.
    error_model: any object with ``std(q (n,) rad) -> (n,) rad`` (jax-traceable).
    threshold_m: the position error threshold l, metres.
    q_init: optional (s+1, n) rad path whose rows (Newton-corrected onto their poses) seed the
      manifold tracing instead of the w = 0 path; the component connected to them is searched.
      `min_norm_q` stays the w = 0 path. A seed path that moves along the manifold between
      cycles widens the band and the traced reach by its own arc motion.
    arc_step_rad: first grid step along the manifold (joint-space Euclidean arc, rad). The grids
      are nested (each halving keeps the previous nodes), so the DP optimum never gets worse.
    tol: refinement stops when the optimum's predicted R (absolute, 0..1) changed by less than
      ``tol`` at two successive halvings (one is not enough: where the speed limit binds, the
      grid quantises the arc rate to a multiple of the step, and a halving can by coincidence
      give the same rate: on the paper task 0.5 and 0.25 deg both allow 0.5 deg per cycle).
    max_refinements: halvings of the arc step at most (level j uses ``arc_step / 2^j``).
    damping: of the damped least-squares Newton corrections (units of J's singular values).
    cost_stride: exact costs at every ``cost_stride``-th skeleton node, cubic interpolation of
      log(cost) in between (1: exact at every skeleton node).
    rows: task rows of ``[v; omega]``: `POSE_ROWS` (6-D pose), `POSITION_ROWS`, `PLANAR_ROWS`.
    options: ``newton_iters`` (3), ``sing_tol`` (1e-4: Hadamard ratio below which continuation
      stops at a branch point), ``speed_margin`` (1e-6: relative tightening of the speed limit
      in the DP, covering the interpolated positions' ~1e-10 rad error), ``band_safety`` (1.25,
      see `tracking_optimum_path`),
      ``reach_cone`` (True: at cycle k trace only the arc range the speed limit can reach from
      q0 in k cycles, at most ``max_arc_rad``; False: every cycle ``max_arc_rad`` each way, by
      default as far as the whole task can reach), ``max_arc_rad`` (lifted arc traced each way;
      default: the speed-limit reach, or 8 pi when the arm has no speed limit),
      ``skeleton_step_rad`` (1 deg: the traced nodes are at most this far apart; the grids
      subdivide the skeleton, positions by Hermite interpolation), ``prune`` (True: the DP
      runs on the nodes that can beat the best known path only; exact, and a guard redoes a
      level on the whole grid if the pruned DP ever finds less than that path).

    **Exact for white sampling only**: under systematic or random-walk joint errors the white
    optimum is a heuristic path, to be measured under the true sampling.
    """
    dp = _desired_path(robot, task)
    return tracking_optimum_path(
        robot, task.q0, dp.position, dp.rotation, task.dt_s, error_model, threshold_m,
        q_init=q_init, arc_step_rad=arc_step_rad, tol=tol, max_refinements=max_refinements,
        damping=damping, cost_stride=cost_stride, rows=rows, **options)


def tracking_optimum_path(robot: Arm, q0, position, rotation, dt_s: float, error_model,
                          threshold_m: float, *, band_safety: float = 1.25,
                          **kwargs) -> TrackingOptimum:
    """`tracking_optimum` for a desired path given as arrays.

    q0 (n,) rad start; position (s+1, 3) m and rotation (s+1, 3, 3) desired poses at the cycle
    boundaries (rotation unused for position-only ``rows``); dt_s the cycle, seconds. Other
    arguments as in `tracking_optimum`.

    The band of allowed index offsets (and the traced reach) come from a first-order bound on
    the arc moved per cycle, times ``band_safety``. Where the manifold bends sharply within one
    cycle's joint-speed box that bound can be too small; every DP checks the band's edges, and
    when a feasible transition lies there the whole solve is repeated with ``band_safety``
    doubled (twice at most, then a warning). ``violations["band_safety"]`` is the value used.
    """
    for _ in range(3):
        res = _solve(robot, q0, position, rotation, dt_s, error_model, threshold_m,
                     band_safety=band_safety, **kwargs)
        if not res.violations["band_saturated"]:
            break
        band_safety *= 2.0
    else:
        warnings.warn("tracking_optimum: a feasible transition still lay at the DP band's edge "
                      f"with band_safety {band_safety / 2:g}; the optimum may be missed",
                      RuntimeWarning, stacklevel=2)
    used = band_safety if not res.violations["band_saturated"] else band_safety / 2.0
    # A new result, not the solve's mutated: a returned value is never changed afterwards.
    return res._replace(violations={**res.violations, "band_safety": used})


class _Skeleton(NamedTuple):
    """The lifted skeleton of every cycle's self-motion curve (step 2 of `_solve`).

    Qs, Ts (C, N, n): nodes and unit tangents, index ``Nb`` the start node (lifted step 0; the
    backward curve reversed, tangents oriented along +); ell (C, N-1) arc lengths between nodes
    and arc (C, N) the lifted arc coordinate (0 at the start node); tr_lo, tr_hi (C,) the traced
    (trustworthy) index range and lo_f, hi_f (C,) the valid range (float; inf/-inf where a
    cycle has none); n_traced (2C,) nodes per curve; branches: where the curves ended and why.
    """

    Qs: np.ndarray
    Ts: np.ndarray
    ell: np.ndarray
    arc: np.ndarray
    tr_lo: np.ndarray
    tr_hi: np.ndarray
    lo_f: np.ndarray
    hi_f: np.ndarray
    Nb: int
    n_traced: np.ndarray
    branches: list


def _start_nodes(robot, rows, q0, P, Rs, q_init, iters, damping):
    """Step 1: the w = 0 path (the baseline and the start of continuation), the seed nodes the
    curves start from (the w = 0 path, or ``q_init`` corrected onto the poses) and their unit
    null vectors. Row 0 of the w = 0 path is q0 corrected onto pose 0 (cycle 0 is fixed)."""
    w0, t_start = _w0_path(robot, rows, q0, P, Rs, iters, damping)
    seeds = w0 if q_init is None else _correct_rows(
        robot, rows, jnp.asarray(q_init), P, Rs, iters, damping)[0].at[0].set(w0[0])
    if q_init is not None:
        t_start = _start_tangents(robot, rows, seeds, P, Rs)
    jax.block_until_ready(t_start)
    return w0, seeds, t_start


def _reach(seed_np, t_np, step_limit_true, h, band_safety, reach_cone, max_arc_rad):
    """Skeleton steps each cycle's curves need, (C,) int, and the seeds' own arc motion per
    cycle (s,) rad. The arc coordinate moves by at most ~ ``|t . dq| <= ||step||_2`` per cycle
    (plus slack), so cycle k needs at most k times that (the DP's band check verifies it).

    Arc coordinates are measured from each cycle's seed. The w = 0 seeds move with zero
    self-motion (their steps are orthogonal to the null space), so coordinates of neighbouring
    cycles agree; a q_init path may move along the manifold: its first-order arc motion per
    cycle widens the band and the reach."""
    C = seed_np.shape[0]
    s = C - 1
    vnorm = float(np.linalg.norm(step_limit_true))
    per_cycle = band_safety * vnorm / h + 2.0  # skeleton steps the arc can move per cycle
    seed_shift = np.abs(np.sum(t_np[:-1] * np.diff(seed_np, axis=0), axis=1))  # (s,) rad
    seed_drift = np.concatenate([[0.0], np.cumsum(seed_shift)]) / h  # (C,) steps
    if max_arc_rad is None:
        max_arc_rad = math.inf if math.isfinite(per_cycle) else 8.0 * math.pi
    if reach_cone:
        full = min(s * per_cycle + seed_drift[-1], max_arc_rad / h)  # the most any cycle needs
        reach_steps = np.minimum(np.arange(C) * per_cycle + seed_drift, full)
    else:  # every cycle as far as asked (default: what the whole task can reach)
        full = max_arc_rad / h if math.isfinite(max_arc_rad) else s * per_cycle
        reach_steps = np.full(C, full)
    return np.ceil(reach_steps).astype(np.int64), seed_shift


def _skeleton(robot, rows, seeds, t_start, P, Rs, reach_steps, h, cost_stride, iters, damping,
              sing_tol) -> _Skeleton:
    """Step 2: trace every cycle's self-motion curve both ways from its seed (`_trace`) and
    lift the two halves into one skeleton per cycle (`_Skeleton`)."""
    C = P.shape[0]
    pad = 2 * cost_stride + 1
    multiple = lambda m: -(-m // cost_stride) * cost_stride  # noqa: E731 (lattice aligned at 0)
    both = lambda a: jnp.concatenate([a, a], axis=0)  # noqa: E731
    q_start, t_both = both(seeds), jnp.concatenate([t_start, -t_start], axis=0)
    P2, Rs2 = both(P), both(Rs)
    # The curves are traced in blocks of one size, the loop's state carried from block to
    # block: one compiled program whatever the path's length, no step taken twice, and buffers
    # for the steps taken only. (The speed-reachable range grows with the cycles, so one buffer
    # for it would grow as the square of the path's length, 12 GiB at 4000 cycles, though the
    # joint limits end the curves long before: 375 steps on the paper task.)
    state = _trace_start(robot, q_start, t_both,
                         jnp.asarray(np.concatenate([reach_steps, reach_steps]), jnp.int32), pad)
    Qparts, Tparts = [np.asarray(q_start)[:, None]], [np.asarray(t_both)[:, None]]
    block = multiple(_TRACE_BLOCK_STEPS)
    while True:
        j0 = int(state["j"])
        state, Qb, Tb = _trace(robot, rows, state, q_start, P2, Rs2, h, block, pad, iters,
                               damping, 1e-7, sing_tol)
        # The last block's rest is zeros: kept to the lattice's next multiple only (the
        # skeleton below reads that far).
        keep = multiple(int(state["j"]) - j0)
        Qparts.append(np.asarray(Qb) if keep == block else np.asarray(Qb)[:, :keep].copy())
        Tparts.append(np.asarray(Tb) if keep == block else np.asarray(Tb)[:, :keep].copy())
        del Qb, Tb
        if not bool(jnp.any(state["active"])):
            break
    Qc = np.concatenate(Qparts, axis=1)
    del Qparts
    Tc = np.concatenate(Tparts, axis=1)
    del Tparts
    n_traced, reason = state["n_traced"], state["reason"]
    n_valid = jnp.minimum(state["n_valid"], n_traced)
    closed_at, ratio_min = state["closed_at"], state["ratio_min"]
    n_traced, n_valid = np.asarray(n_traced), np.asarray(n_valid)
    reason, closed_at, ratio_min = np.asarray(reason), np.asarray(closed_at), np.asarray(ratio_min)

    # Assemble the lifted skeleton: index i = n_max + lifted step (backward curve reversed,
    # tangents oriented along +).
    used = int(max(n_traced.max(), 1)) - 1  # steps actually taken by some curve
    used = -(-used // cost_stride) * cost_stride
    Nb = used
    fw, bw = slice(0, C), slice(C, 2 * C)
    Qs = np.concatenate([Qc[bw, used:0:-1], Qc[fw, :used + 1]], axis=1)  # (C, 2 used + 1, n)
    Ts = np.concatenate([-Tc[bw, used:0:-1], Tc[fw, :used + 1]], axis=1)
    N = Qs.shape[1]
    # Traced (trustworthy) and valid index ranges per cycle, in skeleton array coordinates.
    tr_lo = Nb - (n_traced[bw] - 1)
    tr_hi = Nb + (n_traced[fw] - 1)
    va_lo = Nb - (n_valid[bw] - 1)
    va_hi = Nb + (n_valid[fw] - 1)
    empty = (n_valid[fw] == 0) | (n_valid[bw] == 0)
    # The sliver up to the next traced node is valid where inside the limits (checked on the
    # interpolated positions).
    lo_f = np.where(va_lo - 1 >= tr_lo, va_lo - 1, va_lo).astype(np.float64)
    hi_f = np.where(va_hi + 1 <= tr_hi, va_hi + 1, va_hi).astype(np.float64)
    lo_f = np.where(empty, np.inf, lo_f)
    hi_f = np.where(empty, -np.inf, hi_f)
    # Untraced slots: repeat the end node so the Hermite code sees finite numbers there.
    idx = np.arange(N)[None, :]
    clamp = np.clip(idx, tr_lo[:, None], tr_hi[:, None])
    Qs = np.take_along_axis(Qs, clamp[:, :, None], axis=1)
    Ts = np.take_along_axis(Ts, clamp[:, :, None], axis=1)
    chord = np.linalg.norm(np.diff(Qs, axis=1), axis=2)
    cos_turn = np.clip(np.sum(Ts[:, 1:] * Ts[:, :-1], axis=2), -1.0, 1.0)
    ell = chord * (1.0 + np.arccos(cos_turn) ** 2 / 24.0)  # arc of a circle through the chord
    arc = np.concatenate([np.zeros((C, 1)), np.cumsum(ell, axis=1)], axis=1)
    arc = arc - arc[:, Nb:Nb + 1]  # lifted arc coordinate, 0 at the w = 0 node
    branches = _branches(robot, Qc, n_traced, n_valid, reason, closed_at, ratio_min, arc, Nb)
    return _Skeleton(Qs, Ts, ell, arc, tr_lo, tr_hi, lo_f, hi_f, Nb, n_traced, branches)


def _branches(robot, Qc, n_traced, n_valid, reason, closed_at, ratio_min, arc, Nb):
    """Where each cycle's two curves ended and why (`Branch`): a joint limit, a singularity or
    a failed Newton correction; and curves that closed on themselves."""
    C, N = arc.shape
    branches = []
    for k in range(C):
        for d, b in ((1, k), (-1, C + k)):
            code = int(reason[b])
            at = n_valid[b] - 1 if n_valid[b] > 0 else 0
            a_here = float(arc[k, Nb + d * at]) if 0 <= Nb + d * at < N else float("nan")
            if code == _LIMIT:
                qe = Qc[b, min(n_valid[b], n_traced[b] - 1)]
                j = np.nonzero((qe < np.asarray(robot.q_min)) | (qe > np.asarray(robot.q_max)))[0]
                detail = f"joint {int(j[0]) + 1}" if j.size else ""
                branches.append(Branch(k, d, "joint_limit", a_here, detail))
            elif code in (_SINGULAR, _NEWTON):
                branches.append(Branch(k, d, _REASONS[code], a_here,
                                       f"min Hadamard ratio {float(ratio_min[b]):.3g}"))
            if closed_at[b] >= 0:
                i_closed = Nb + d * closed_at[b]
                branches.append(Branch(k, d, "closed_loop", float(abs(arc[k, i_closed]))
                                       if 0 <= i_closed < N else float("nan")))
    return branches


def _lattice_costs(robot, error_model, threshold_m, sk: _Skeleton, cost_stride):
    """Step 3: exact costs on the lattice (every cost_stride-th skeleton node) where stencils
    of valid nodes reach: ``log(-log P)`` (C, K), NaN elsewhere, and the count computed."""
    C, N = sk.arc.shape
    K = (N - 1) // cost_stride + 1
    lat = np.arange(K) * cost_stride
    need = (lat[None, :] >= np.maximum(sk.lo_f - 2 * cost_stride, sk.tr_lo)[:, None]) & (
        lat[None, :] <= np.minimum(sk.hi_f + 2 * cost_stride, sk.tr_hi)[:, None])
    kk, mm = np.nonzero(need)
    logp = node_log_probabilities(robot, error_model, sk.Qs[kk, lat[mm]], threshold_m)
    logc = np.full((C, K), np.nan)
    logc[kk, mm] = np.log(np.maximum(-logp, 1e-300))
    return logc, int(kk.size)


def _refine(robot, rows, error_model, threshold_m, sk: _Skeleton, logc, *, P, Rs, q0, seeds,
            w0, seed_terms, seed_shift, step_limit, step_limit_true, h, p0, dt_s, tol,
            max_refinements, cost_stride, band_safety, prune, iters, damping):
    """Step 4: the DP on ever finer grids along the skeleton (arc step ``h / 2^j``), each
    optimum corrected onto the poses and its reliability computed exactly, until two
    successive levels agree within ``tol``. Returns (levels, convergence, best, converged,
    path evaluations)."""
    C, N = sk.arc.shape
    s = C - 1
    Nb = sk.Nb
    skel = (jnp.asarray(sk.Qs), jnp.asarray(sk.Ts), jnp.asarray(sk.ell), jnp.asarray(logc),
            jnp.asarray(sk.lo_f), jnp.asarray(sk.hi_f))
    # Band: the arc moves at most ~ sum_j |t_j| step_j per cycle (t unit), plus the seeds' own
    # arc motion; with slack.
    tan_l1 = (float(np.max(np.abs(sk.Ts) @ step_limit_true) + np.max(seed_shift, initial=0.0))
              if np.all(np.isfinite(step_limit_true)) else math.inf)
    qmin, qmax = robot.q_min, robot.q_max
    levels, convergence = [], []
    best = None
    converged = False
    # Pruning (exact): a node (k, i) can lie on a path of total cost <= U only if
    # c_k(i) <= U - sum_{k' != k} min c_k'. U: the best path known on the grid: the seed path
    # (lifted index 0, where the interpolated cost is the exact lattice value) if it is
    # feasible, then each level's optimum (the grids are nested: it stays on the next grid).
    seed_np = np.asarray(seeds)
    seed_ok = bool(np.all(np.abs(np.diff(seed_np, axis=0)) <= np.asarray(step_limit)[None, :])
                   and np.all(seed_np >= np.asarray(qmin)[None, :])
                   and np.all(seed_np <= np.asarray(qmax)[None, :]))
    incumbent = -float(seed_terms.sum()) if seed_ok else math.inf
    n_path_evals = 0
    small_changes = 0
    for j in range(max_refinements + 1):
        r = 2 ** (p0 + j)
        hj = h / r
        M = (N - 1) * r + 1
        band = int(math.ceil(band_safety * tan_l1 / hj)) + 1 if math.isfinite(tan_l1) else M
        band = min(band, M - 1)
        tl = time.perf_counter()
        start = Nb * r
        cmin, cref, _, _ = (np.asarray(a) for a in _level_scan(
            skel, np.full(C, -np.inf), r, M, cost_stride))
        # Widths and pads are rounded up, with a floor, so that levels share compiled code.
        width, starts = max(_round_up(M), _MIN_WIDTH), np.zeros(C, np.int64)  # the whole grid
        if prune and math.isfinite(incumbent) and np.all(np.isfinite(cmin[1:])):
            lower = float(np.sum(cmin[1:]))
            tau = incumbent - (lower - cmin) + 1e-9  # 1e-9: float noise between the two paths
            _, _, first, last = (np.array(a) for a in _level_scan(
                skel, np.asarray(tau, np.float64), r, M, cost_stride))
            first[0] = last[0] = start
            if np.all(first >= 0):
                w = int(np.max(last - first + 1))
                w = max(_round_up(w), _MIN_WIDTH)
                if w < width:
                    width, starts = w, first.astype(np.int64)
        pad = max(_round_up(band + int(np.max(np.abs(np.diff(starts))))), _MIN_PAD)
        path, Xp, cp, vmin, sat, reached = _dp_level(
            skel, jnp.asarray(starts, jnp.int32), start, step_limit, qmin, qmax, r, band,
            cost_stride, width, pad)
        vmin = float(vmin)
        fallback = not vmin <= incumbent + 1e-8
        if fallback:
            # Cannot happen when the pruning is right (the incumbent survives it); a guard:
            # redo the level on the whole grid.
            width = max(_round_up(M), _MIN_WIDTH)
            path, Xp, cp, vmin, sat, reached = _dp_level(
                skel, jnp.zeros(C, jnp.int32), start, step_limit, qmin, qmax, r, band,
                cost_stride, width, max(_round_up(band), _MIN_PAD))
            vmin = float(vmin)
        if not math.isfinite(vmin):
            k_bad = 1 + int(np.argmin(np.asarray(reached)))
            raise NoFeasiblePath(
                f"tracking_optimum: no speed-feasible tracking path on the grid: no node of cycle "
                f"{k_bad} (t = {k_bad * dt_s:g} s) can be reached from q0 within the joint speed "
                f"and angle limits (arc step {math.degrees(hj):g} deg; the w = 0 path needs up to "
                f"{float(np.max(np.abs(np.diff(np.asarray(w0), axis=0)) / step_limit_true)):.3g}"
                f" times the speed limit)")
        incumbent = min(incumbent, vmin)
        path = np.asarray(path)
        Xp = np.array(Xp)
        Xp[0] = np.asarray(seeds[0])
        qc, _, _ = _correct_rows(robot, rows, jnp.asarray(Xp), P, Rs, iters, damping)
        qc = np.array(qc)
        qc[0] = np.asarray(q0)
        terms = path_log_terms(robot, error_model, qc, threshold_m)
        n_path_evals += s
        R = float(np.exp(terms.sum()))
        dt_level = time.perf_counter() - tl
        x_path = path / r
        seg = np.clip(np.floor(x_path).astype(int), 0, N - 2)
        arc_path = sk.arc[np.arange(C), seg] + (x_path - seg) * sk.ell[np.arange(C), seg]
        m_used = min(width, M)
        levels.append(dict(arc_step_rad=hj, nodes_per_cycle=M, dp_window=m_used, band=band,
                           pruning_fallback=fallback,
                           dp_objective_R=math.exp(-vmin), R=R, band_saturated=bool(sat),
                           max_interp_cost_error=float(np.max(np.abs(
                               np.asarray(cp)[1:] + terms))),
                           max_correction_rad=float(np.max(np.abs(qc[1:] - Xp[1:]))),
                           time_s=dt_level,
                           transitions=int(s * m_used * (2 * band + 1))))
        convergence.append((hj, R))
        prev = best
        best = dict(q=qc, terms=terms, R=R, bound=-cref[1:], arc=arc_path)
        small_changes = small_changes + 1 if (prev is not None and abs(R - prev["R"]) < tol) else 0
        if small_changes >= 2:
            converged = True
            break
    return levels, convergence, best, converged, n_path_evals


def _result_checks(robot, rows, q, P, Rs, dt_s, iters, damping, levels):
    """Step 5: the limits, speeds, torques and pose residual of the result q, checked on q
    itself (the torque is not a DP constraint: it couples three cycles). Returns (violations,
    feasible)."""
    speed_excess, torque_excess, speed_ratio, torque_ratio = _torque_and_speed(robot, q, dt_s)
    # An explicit joint acceleration limit (qdd_max; inf unless stated), on the same
    # backward difference from rest as the torque.
    qd = np.concatenate([np.zeros((1, np.shape(q)[1])), np.diff(np.asarray(q), axis=0) / dt_s],
                        axis=0)
    accel_excess = np.max(np.abs(np.diff(qd, axis=0) / dt_s)
                          - np.asarray(robot.qdd_max, dtype=float)[None, :], axis=1)
    lim_excess = float(np.max(np.maximum(np.asarray(robot.q_min)[None, :] - q,
                                         q - np.asarray(robot.q_max)[None, :])))
    # The residual of q itself (the "before" output; the correction is not used).
    pose_res = float(np.max(np.asarray(
        _correct_rows(robot, rows, jnp.asarray(q), P, Rs, iters, damping)[2])))
    violations = dict(
        max_pose_residual=pose_res,
        speed_violations=int(np.sum(speed_excess > 1e-12)),
        max_speed_excess_rad_s=float(max(np.max(speed_excess), 0.0)),
        max_speed_ratio=speed_ratio,
        torque_violations=int(np.sum(torque_excess > 0)),
        max_torque_excess_Nm=float(max(np.max(torque_excess), 0.0)),
        max_torque_ratio=torque_ratio,
        torque_note="checked on the result, not a DP constraint (it couples three cycles)",
        acceleration_violations=int(np.sum(accel_excess > 0)),
        max_acceleration_excess_rad_s2=float(max(np.max(accel_excess), 0.0)),
        joint_limit_excess_rad=max(lim_excess, 0.0),
        band_saturated=any(lv["band_saturated"] for lv in levels),
    )
    feasible = (pose_res < 1e-9 and violations["speed_violations"] == 0
                and violations["torque_violations"] == 0
                and violations["acceleration_violations"] == 0 and lim_excess <= 0)
    return violations, bool(feasible)


def _solve(robot: Arm, q0, position, rotation, dt_s: float, error_model,
           threshold_m: float, *, q_init=None, arc_step_rad: float = 0.5 * _DEG,
           tol: float = 1e-4, max_refinements: int = 4, damping: float = 1e-9,
           cost_stride: int = 4, rows: tuple = POSE_ROWS, newton_iters: int = 3,
           sing_tol: float = 1e-4, speed_margin: float = 1e-6, band_safety: float = 1.25,
           reach_cone: bool = True, max_arc_rad: float | None = None,
           skeleton_step_rad: float = 1.0 * _DEG, prune: bool = True) -> TrackingOptimum:
    """One solve of `tracking_optimum_path` at a given ``band_safety``, in five steps: the
    start nodes, the skeleton, the exact lattice costs, the refinement levels, the checks."""
    timing: dict = {}
    t_all = time.perf_counter()
    rows = tuple(int(r) for r in rows)
    n = robot.n
    if len(rows) != n - 1:
        raise ValueError(f"rows: the arm has {n} joints, so the task needs {n - 1} rows "
                         f"(one redundant DOF), got {len(rows)}")
    if cost_stride < 1 or arc_step_rad <= 0:
        raise ValueError("cost_stride must be >= 1 and arc_step_rad > 0")
    P = jnp.asarray(position)
    Rs = jnp.asarray(rotation)
    s = P.shape[0] - 1
    q0 = jnp.asarray(q0)
    iters = newton_iters + 2  # corrections onto a pose: a little more than a trace step's
    step_limit_true = np.asarray(robot.qd_max) * dt_s  # (n,) rad per cycle (inf: no limit)
    step_limit = jnp.asarray(step_limit_true * (1.0 - speed_margin))
    # The skeleton step: the first grid step times the largest power of two not above
    # skeleton_step_rad, so that every grid subdivides the skeleton.
    p0 = max(0, int(math.floor(math.log2(skeleton_step_rad / arc_step_rad) + 1e-9)))
    h = float(arc_step_rad) * 2**p0

    t0 = time.perf_counter()
    w0, seeds, t_start = _start_nodes(robot, rows, q0, P, Rs, q_init, iters, damping)
    timing["w0_path_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    reach_steps, seed_shift = _reach(np.asarray(seeds), np.asarray(t_start), step_limit_true, h,
                                     band_safety, reach_cone, max_arc_rad)
    sk = _skeleton(robot, rows, seeds, t_start, P, Rs, reach_steps, h, cost_stride,
                   newton_iters, damping, sing_tol)
    timing["trace_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    logc, n_exact = _lattice_costs(robot, error_model, threshold_m, sk, cost_stride)
    timing["exact_costs_s"] = time.perf_counter() - t0

    base_terms = path_log_terms(robot, error_model, w0, threshold_m)  # the baseline, exact
    R_base = float(np.exp(base_terms.sum()))
    seed_terms = base_terms if q_init is None else path_log_terms(robot, error_model,
                                                                  np.asarray(seeds), threshold_m)

    t0 = time.perf_counter()
    levels, convergence, best, converged, n_dp_evals = _refine(
        robot, rows, error_model, threshold_m, sk, logc, P=P, Rs=Rs, q0=q0, seeds=seeds, w0=w0,
        seed_terms=seed_terms, seed_shift=seed_shift, step_limit=step_limit,
        step_limit_true=step_limit_true, h=h, p0=p0, dt_s=dt_s, tol=tol,
        max_refinements=max_refinements, cost_stride=cost_stride, band_safety=band_safety,
        prune=prune, iters=iters, damping=damping)
    timing["dp_s"] = time.perf_counter() - t0
    n_path_evals = s * (1 + (q_init is not None)) + n_dp_evals

    q = best["q"]
    violations, feasible = _result_checks(robot, rows, q, P, Rs, dt_s, iters, damping, levels)
    bound_terms = best["bound"]
    timing["total_s"] = time.perf_counter() - t_all
    return TrackingOptimum(
        q=q, predicted_reliability=best["R"], log_terms=best["terms"],
        upper_bound=float(np.exp(bound_terms.sum())), upper_bound_log_terms=bound_terms,
        min_norm_q=np.asarray(w0), min_norm_reliability=R_base, arc_rad=best["arc"],
        convergence=convergence, levels=levels, converged=converged, branches=sk.branches,
        feasible=feasible, violations=violations,
        evaluations=dict(exact_cost_evaluations=n_exact + n_path_evals,
                         skeleton_nodes=int(np.sum(sk.n_traced)), skeleton_step_rad=h,
                         dp_transitions=int(sum(lv["transitions"] for lv in levels))),
        timing=timing)
