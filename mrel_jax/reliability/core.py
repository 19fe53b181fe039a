"""Monte Carlo motion reliability of a planned path (eq. 1-3), its intervals and studies.

A run draws one joint-error history ``e`` (cycles, joints) radians around the nominal path
``q_path`` (cycles, joints) and records the largest position error over the cycles; the path
reliability at a threshold ``l`` is the fraction of runs whose maximum stays under ``l`` (eq. 1:
the index is under its threshold in *every* cycle, ``<`` as printed). Reliabilities come with
Clopper-Pearson intervals.

Error models (``sampling``; the paper does not say how errors are drawn, docs/paper_reading.md). With
``z`` standard normals and ``s_k = joint_std[k]`` the per-joint standard deviation at cycle k:
  ``"systematic"``   e_k = s_k * z            one draw per run and joint, scaled each cycle;
  ``"white"``        e_k = s_k * z_k          an independent draw each cycle;
  ``"random_walk"``  e_k = sum_{i<=k} s_i z_i errors accumulate: the increment at cycle i has
                     std s_i, so e_k has std sqrt(sum_{i<=k} s_i^2) (not s_k).

Position error per cycle: ``|p(q_k + e_k) - p(q_k)|`` from exact forward kinematics, or
``|J_v(q_k) e_k|`` with ``linearised=True`` (eq. 10). The exact estimate always reports the
linearised one from the same draws too, and their difference.

Layers, from pure to convenient:
  * `max_position_error`, `max_index_errors`: pure, jittable and differentiable maps from fixed
    standard-normal ``draws`` to per-run maxima, for one path (vmap for more).
  * `monte_carlo`, `multi_index`, `study`: validate inputs, run the pure kernel in fixed-size
    chunks (draws made per chunk, never all at once), and summarise with intervals.
  * `clopper_pearson`, `reliability_curve`, `max_error_density`: summaries ready to plot (Fig. 5).

Speed (docs/performance.md): the kernel computes the end-effector *position only*
(`kinematics.ee_position`: the tool point carried through the links right to left, about a
third of the arithmetic of propagating frames, with one shared sine/cosine range reduction). The
per-cycle work ends in a stack of rows (exact, linearised) before the maximum over cycles, the
shape XLA:CPU compiles into one vectorised loop (`_reduce_cycles`). Draws come from 64 random bits
per *pair* of normals (Box-Muller), about 4x faster than ``jax.random.normal`` in float64 on CPU.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from ..accuracy import joint_errors
from .._pytree import pytree_dataclass, static_field
from .._numerics import backward_difference, sincos, sq3, sqrt0
from .._types import Progress, as_key
from ..arm.kinematics import ee_position, ee_position_xyz, geometric_jacobian
from ..arm.robot import Arm, DHRobot

SAMPLINGS = ("systematic", "white", "random_walk")
INDEX_NAMES = ("position", "velocity", "force")
INDEX_UNITS = {"position": "m", "velocity": "m/s", "force": "N"}

# Elements of (runs, cycles, joints) one chunk may hold: 2^20 float64 = 8 MiB per array, so that a
# chunk's draws and what the kernel makes of them stay in a last-level cache: measured on the
# paper task, 2^21 took 1.5-1.9x as long per run past about 1.7x10^6 draws per chunk (10^5 runs:
# 65 against 34 us a run; docs/performance.md §4.1). Memory does not grow with the run count
# (10^6 runs x 400 cycles x 7 joints: 2674 chunks of 374 runs). The study's blocks use it too.
_CHUNK_ELEMENTS = 2**20

# Trace counters of the jitted chunk functions, so tests can check that chunks never recompile.
TRACE_COUNTS = {"monte_carlo": 0, "multi_index": 0}


# ============================================================================ kernels
def _matvec3(A, v):
    """Rows of ``A (3, n) @ v (n,)`` written out as three sums (fuses; no small dot on CPU).
    Trailing axes broadcast elementwise: A (3, n, ...) against v (n, ...), or against a sequence
    of n arrays (no stack to build)."""
    return tuple(sum(A[r, j] * v[j] for j in range(A.shape[1])) for r in range(3))


def sample_joint_errors(joint_std, z, sampling: str):
    """Joint errors ``e`` (cycles, joints) rad of one run from standard normals ``z``.

    joint_std (cycles, joints) rad; z (joints,) for ``"systematic"``, else (cycles, joints).
    """
    if sampling == "systematic":
        return joint_std * z[None, :]
    if sampling == "white":
        return joint_std * z
    if sampling == "random_walk":
        return jnp.cumsum(joint_std * z, axis=0)
    raise ValueError(f"sampling: must be one of {SAMPLINGS}, got {sampling!r}")


class _Nominal(NamedTuple):
    """What a kernel needs of the nominal path, computed once per call, not per run or chunk:
    positions p (cycles, 3), position Jacobians Jv (cycles, 3, n) and, for the force index,
    A_force (cycles, 3, n) = force rows of J+^T with I_r folded in (else None)."""

    p: jax.Array
    Jv: jax.Array
    A_force: jax.Array | None = None


def _nominal(robot, q_path, need_force=False, damping=1e-4) -> _Nominal:
    p = jax.vmap(ee_position, in_axes=(None, 0))(robot, q_path)
    J = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, q_path)  # (c, 6, n)
    if not need_force:
        return _Nominal(p, J[:, :3, :])
    Jp = jax.vmap(geometry.damped_pinv, in_axes=(0, None))(J, damping)  # (c, n, 6)
    return _Nominal(p, J[:, :3, :], jnp.swapaxes(Jp, 1, 2)[:, :3, :] * robot.I_r[None, None, :])


def _nominal_axis(axes):
    """in_axes of the nominal quantities in a batched kernel: batched when the robot or the
    path is (``axes`` the in_axes of robot, q_path, joint_std; None: no batch)."""
    return None if axes is None or axes[:2] == (None, None) else 0


@functools.partial(jax.jit, static_argnames=("need_force", "axes"))
def _nominal_of(robot, q_path, damping=1e-4, *, need_force=False, axes=None) -> _Nominal:
    """`_nominal` as its own program, batched over ``axes`` like the kernels, so that the
    chunked Monte Carlo computes it once per call. Inside every chunk it made the time per cycle
    grow with the path (3200 cycles, 500 runs: 11 chunks; 39-43 -> 30-31 us a cycle once
    hoisted, docs/performance.md §4.1)."""
    def one(robot, q_path):
        return _nominal(robot, q_path, need_force, damping)

    if _nominal_axis(axes) is None:
        return one(robot, q_path)
    return jax.vmap(one, in_axes=axes[:2])(robot, q_path)


def _reduce_cycles(sq):
    """Per-run maxima over cycles, (k, runs) m, of per-cycle squares ``sq`` (runs, cycles, k).

    Why rows: XLA:CPU (jaxlib 0.10) compiles the per-cycle work well only when the fused loop
    ends in a stack of two or more computed rows; a lone row gets split into a dozen fusions that
    each recompute the sines (3-6x slower, measured). The barrier keeps that shape when a caller
    uses one row only (the unused row is then not dropped before fusion).
    """
    sq = jax.lax.optimization_barrier(sq)
    return sqrt0(jnp.max(sq, axis=1)).T


def _position_rows(robot, q_path, joint_std, nominal, z, sampling):
    """Squared position errors of one run, (cycles, 2): columns [exact, linearised]. The
    linearised column costs 21 multiply-adds a cycle; computing it beside the exact one is what
    keeps the kernel fast (`_reduce_cycles`)."""
    e = sample_joint_errors(joint_std, z, sampling)

    def cycle(q_k, p_k, Jv_k, e_k):
        # Beside the exact error the linearised one is a reported comparison, not a quantity to
        # differentiate: without its gradient (through the Jacobian) the backward pass compiles
        # in a third of the time.
        lin = sq3(*_matvec3(jax.lax.stop_gradient(Jv_k), jax.lax.stop_gradient(e_k)))
        x, y, z = ee_position_xyz(robot, q_k + e_k)
        return jnp.stack([sq3(x - p_k[0], y - p_k[1], z - p_k[2]), lin])

    return jax.vmap(cycle)(q_path, nominal.p, nominal.Jv, e)


def _check_kernel_shapes(robot, q_path, joint_std, draws, sampling):
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling: must be one of {SAMPLINGS}, got {sampling!r}")
    if q_path.ndim != 2 or q_path.shape[1] != robot.n:
        raise ValueError(f"q_path: expected shape (cycles, {robot.n}), got {q_path.shape}")
    if joint_std.shape != q_path.shape:
        raise ValueError(f"joint_std: expected shape {q_path.shape} (as q_path), got {joint_std.shape}")
    want = (q_path.shape[1],) if sampling == "systematic" else q_path.shape
    if draws.ndim != 1 + len(want) or draws.shape[1:] != want:
        raise ValueError(f"draws: expected shape (runs, {', '.join(map(str, want))}), got {draws.shape}")


def _halving_max(x):
    """Maximum over the last axis by halving: elementwise maxima of the two halves until at most
    32 remain, then one reduction behind a barrier.

    Why: XLA:CPU (jaxlib 0.10) emits a reduction fused with the elementwise work that feeds it as
    a scalar loop; elementwise maxima fuse into one vectorised loop instead. On the linearised
    kernel (500 x 400, one process) the plain maximum took 3.9-6.7 ms, this 1.6-2.5 ms, with the
    same bits (a maximum is exact in any order). The exact kernel is bound by its sines and gains nothing.
    """
    while x.shape[-1] > 32:
        h = x.shape[-1] // 2
        m = jnp.maximum(x[..., :h], x[..., h:2 * h])
        x = m if x.shape[-1] % 2 == 0 else jnp.concatenate([m, x[..., 2 * h:]], axis=-1)
    return jnp.max(jax.lax.optimization_barrier(x), axis=-1)


def _linearised_maxima(nominal, joint_std, draws, sampling):
    """(1, runs) per-run maxima of ``|J_v e|``, as whole-batch arrays: the Jacobian entries,
    scaled by the joint std, against the (runs, cycles) draws of each joint, then the maximum by
    halving (`_halving_max`). Not the per-cycle map of the exact kernel: that map ends in a lone
    row here, which XLA:CPU splits into many fusions (`_reduce_cycles`)."""
    # Random walks arrive unaccumulated only when joint_std is batched (`_estimate`).
    joint_std, draws, sampling = _split_random_walk(joint_std, draws, sampling)
    A = jnp.moveaxis(nominal.Jv * joint_std[:, None, :], 0, -1)[:, :, None, :]  # (3, n, 1, c)
    z = [draws[:, :, j] if sampling == "white" else draws[:, None, j]
         for j in range(draws.shape[-1])]  # e = joint_std * z, folded into A
    return sqrt0(_halving_max(sq3(*_matvec3(A, z))))[None]  # _matvec3: 3 x (runs, c)


def _position_maxima(robot, q_path, joint_std, nominal, draws, sampling, linearised):
    """(k, runs) per-run maxima: rows [exact, linearised], or [linearised]."""
    if linearised:
        return _linearised_maxima(nominal, joint_std, draws, sampling)
    sq = jax.vmap(lambda z: _position_rows(robot, q_path, joint_std, nominal, z, sampling))(draws)
    return _reduce_cycles(sq)


@jax.jit
def _accumulate(joint_std, draws):
    """Random-walk errors (runs, cycles, n) rad: ``cumsum(joint_std * draws)`` over cycles.

    Its own program on purpose: fused with the kinematics, XLA:CPU lays the cumulative sum out
    with cycles minor and the kernel then reads the errors strided (about 4x slower, measured).
    The result is then fed to the "white" kernel with unit std, which computes the same thing.
    """
    return jnp.cumsum(joint_std[None] * draws, axis=1)


def _split_random_walk(joint_std, draws, sampling):
    """(joint_std, draws, sampling) for the kernel: random walks pre-accumulated (see
    `_accumulate`), anything else unchanged."""
    if sampling != "random_walk":
        return joint_std, draws, sampling
    return jnp.ones_like(joint_std), _accumulate(joint_std, draws), "white"


def max_position_error(robot: DHRobot, q_path, joint_std, draws, sampling: str = "white",
                       linearised: bool = False):
    """Per-run maximum position error over the path, (runs,) metres. Pure; jit/grad/vmap freely.

    robot: one `DHRobot` (vmap for a batch of robots).
    q_path (cycles, n) rad: the nominal path. joint_std (cycles, n) rad: error std per cycle.
    draws: standard normals, (runs, n) for ``"systematic"``, else (runs, cycles, n).
    sampling, linearised: Python values (static under jit). Runs as jitted pieces; works inside
    jit, grad and vmap. Differentiable w.r.t. robot, q_path, joint_std (the maximum picks the
    worst cycle; its gradient is that cycle's). Only shapes are checked here, not values (see
    `monte_carlo` for validated, chunked use).
    """
    q_path, joint_std, draws = jnp.asarray(q_path), jnp.asarray(joint_std), jnp.asarray(draws)
    _check_kernel_shapes(robot, q_path, joint_std, draws, sampling)
    joint_std, draws, sampling = _split_random_walk(joint_std, draws, sampling)
    return _mc_kernel(robot, q_path, joint_std, _nominal_of(robot, q_path), draws,
                      sampling=sampling, linearised=bool(linearised), axes=None)[0]


def max_index_errors(robot: DHRobot, q_path, joint_std, draws, sampling: str = "white", *,
                     dt_s: float, linearised: bool = False, damping: float = 1e-4):
    """Per-run maxima over the path of the three indexes, (runs, 3): ``[|dP|, |dV|, |dF|]``.

    Units m, m/s, N. Shapes as in `max_position_error`; ``dt_s`` the control cycle in seconds.
    Per cycle k (eq. 10-12 as read in docs/paper_reading.md, Jacobians at the nominal q_k):
      dP_k = p(q_k + e_k) - p(q_k)  (or J_v e_k when ``linearised``)
      dV_k = J_v(q_k) edot_k,                   edot_k  = (e_k - e_{k-1}) / dt
      dF_k = rows 1-3 of J+(q_k)^T (I_r eddot_k), eddot_k = (edot_k - edot_{k-1}) / dt
    with ``e_{-1} = e_0`` and ``edot_{-1} = 0``: the error is steady before the first cycle, so
    the first cycle has no velocity or force error (eq. 18 is printed with t + dt twice; it is a
    backward difference). From the second cycle on this is `mrel_jax.indexes.indexes` with the
    first row as its starting row. J+ is `mrel_jax.geometry.damped_pinv` with ``damping``. Pure
    and differentiable like `max_position_error`.
    """
    q_path, joint_std, draws = jnp.asarray(q_path), jnp.asarray(joint_std), jnp.asarray(draws)
    _check_kernel_shapes(robot, q_path, joint_std, draws, sampling)
    joint_std, draws, sampling = _split_random_walk(joint_std, draws, sampling)
    nominal = _nominal_of(robot, q_path, damping, need_force=True)
    return _mi_kernel(robot, q_path, joint_std, nominal, draws, dt_s, sampling=sampling,
                      linearised=bool(linearised)).T


def _index_maxima(robot, q_path, joint_std, nominal, draws, sampling, dt_s, linearised):
    """(3, runs) per-run maxima of [|dP|, |dV|, |dF|]."""

    def one_run(z):
        e = sample_joint_errors(joint_std, z, sampling)
        edot = backward_difference(e, dt_s, before=e[0])  # steady before the first cycle
        eddot = backward_difference(edot, dt_s, before=jnp.zeros_like(edot[0]))

        def cycle(q_k, p_k, Jv_k, A_k, e_k, edot_k, eddot_k):
            if linearised:
                dp = sq3(*_matvec3(Jv_k, e_k))
            else:
                x, y, z = ee_position_xyz(robot, q_k + e_k)
                dp = sq3(x - p_k[0], y - p_k[1], z - p_k[2])
            return jnp.stack([dp, sq3(*_matvec3(Jv_k, edot_k)), sq3(*_matvec3(A_k, eddot_k))])

        return jax.vmap(cycle)(q_path, nominal.p, nominal.Jv, nominal.A_force, e, edot, eddot)

    return _reduce_cycles(jax.vmap(one_run)(draws))


# ============================================================================ draws
def _box_muller(bits):
    """Standard normals (2m,) float64 from m uint64 words: the high word sets the radius, the
    low word the angle (Box-Muller; exact normals from uniforms). With u1 = (hi + 1/2) 2^-32 the
    largest |z| is 6.76: the tail beyond it (probability 1.4e-11 per draw) is lost."""
    hi = jnp.right_shift(bits, jnp.uint64(32)).astype(jnp.float64)
    lo = jnp.bitwise_and(bits, jnp.uint64(0xFFFFFFFF)).astype(jnp.float64)
    u1 = (hi + 0.5) * 2.0**-32
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    s, c = sincos((2.0 * math.pi * 2.0**-32) * lo)
    return jnp.concatenate([radius * c, radius * s])


def _run_normals(key, run_index, shape):
    """Standard normals of one run, ``shape``; run r's draws depend on (key, r) only."""
    size = math.prod(shape)
    bits = jax.random.bits(jax.random.fold_in(key, run_index), ((size + 1) // 2,), jnp.uint64)
    return _box_muller(bits)[:size].reshape(shape)


def _draw_shape(sampling, cycles, joints):
    return (joints,) if sampling == "systematic" else (cycles, joints)


def standard_normal_draws(key, runs: int, cycles: int, joints: int, *, first_run: int = 0):
    """Standard normals (runs, cycles, joints) float64, the draws `monte_carlo` makes from ``key``.

    Run r uses ``fold_in(key, first_run + r)`` alone, so its draws do not depend on how runs are
    chunked. ``monte_carlo(..., key=k)`` equals ``monte_carlo(..., draws=standard_normal_draws(k,
    runs, cycles, joints))``; for ``"systematic"`` it uses ``standard_normal_draws(k, runs, 1,
    joints)[:, 0]``. Pass the same draws to two calls for common random numbers.
    Normals come from Box-Muller on 64 random bits per pair (see `_box_muller`).
    """
    key = as_key(key)
    for name, v in (("runs", runs), ("cycles", cycles), ("joints", joints)):
        _check_count(name, v)
    _check_count("first_run", first_run, 0)
    return _chunk_normals(key, jnp.asarray(first_run, dtype=jnp.int64), runs, (cycles, joints))


# ============================================================================ intervals
@functools.partial(jax.jit, static_argnames=("iterations",))
def _beta_quantile(p, a, b, iterations=64):
    """Quantile of Beta(a, b) at probability p, by bisection on the regularised betainc."""
    lo = jnp.zeros(jnp.broadcast_shapes(p.shape, a.shape, b.shape), dtype=jnp.float64)
    hi = jnp.ones_like(lo)

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = jax.scipy.special.betainc(a, b, mid) < p
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    return 0.5 * (lo + hi)


def _clopper_pearson(k, n, confidence):
    """Clopper-Pearson bounds (numpy float64) for integer arrays k, n (broadcast; unchecked).

    Flattened and padded to a power-of-two length (at least 16), so a session compiles the
    bisection a few times, not once per shape.
    """
    k, n = np.broadcast_arrays(np.asarray(k, dtype=np.int64), np.asarray(n, dtype=np.int64))
    size = max(16, 1 << max(0, (k.size - 1).bit_length()))
    kf = np.zeros(size, dtype=np.int64)
    nf = np.ones(size, dtype=np.int64)
    kf[:k.size], nf[:k.size] = k.ravel(), n.ravel()
    low, high = _cp_flat(kf, nf, np.float64(confidence))
    return np.asarray(low)[:k.size].reshape(k.shape), np.asarray(high)[:k.size].reshape(k.shape)


@jax.jit
def _cp_flat(k, n, confidence):
    k = k.astype(jnp.float64)
    n = n.astype(jnp.float64)
    alpha = 1.0 - confidence
    k_lo = jnp.where(k > 0, k, 1.0)  # placeholder parameters where the bound is exact (0 or 1)
    k_hi = jnp.where(k < n, k, n - 1.0)
    low = _beta_quantile(alpha / 2, k_lo, n - k_lo + 1.0)
    high = _beta_quantile(1.0 - alpha / 2, k_hi + 1.0, n - k_hi)
    return jnp.where(k > 0, low, 0.0), jnp.where(k < n, high, 1.0)


def clopper_pearson(successes, trials, confidence: float = 0.95):
    """Exact (Clopper-Pearson) two-sided interval for a binomial proportion.

    successes: int array (any shape), 0 <= successes <= trials; trials: int (or same shape).
    Returns ``(low, high)`` float64 arrays: low = Beta^-1(alpha/2; k, n-k+1), high =
    Beta^-1(1-alpha/2; k+1, n-k), alpha = 1 - confidence; exactly 0 at k = 0 and 1 at k = n.
    Quantiles by 64 bisection steps on ``jax.scipy.special.betainc`` (no scipy at run time).
    """
    k = np.asarray(successes)
    n = np.asarray(trials)
    if not (np.issubdtype(k.dtype, np.integer) and np.issubdtype(n.dtype, np.integer)):
        raise ValueError("successes/trials: must be integers")
    if np.any(n < 1):
        raise ValueError(f"trials: must be >= 1, got {n.min()}")
    if np.any(k < 0) or np.any(k > n):
        raise ValueError("successes: must lie in [0, trials]")
    _check_confidence(confidence)
    low, high = _clopper_pearson(k, n, confidence)
    return jnp.asarray(low), jnp.asarray(high)


# ============================================================================ results
@pytree_dataclass
class MonteCarloResult:
    """Path reliability (eq. 1) per threshold. A pytree.

    thresholds (T,) m.
    reliability (T,): fraction of runs whose maximum position error is under the threshold.
    ci_low, ci_high (T,): its Clopper-Pearson interval at ``confidence``.
    successes (T,) int: the counts behind ``reliability``.
    max_error (runs,) m: per-run maximum over cycles of the position error (exact FK, or
      linearised when ``linearised``).
    linearised_max_error (runs,) m or None: the linearised ``|J_v e|`` maximum from the same
      draws when ``max_error`` is exact; None when ``linearised`` (it would be ``max_error``).
    linearised_reliability (T,) or None: the reliability from ``linearised_max_error``.
    runs, sampling, linearised, confidence: static.
    From `study`, every array carries a leading batch axis: (B, T), (B, runs).
    """

    thresholds: Any
    reliability: Any
    ci_low: Any
    ci_high: Any
    successes: Any
    max_error: Any
    linearised_max_error: Any
    linearised_reliability: Any
    runs: int = static_field()
    sampling: str = static_field()
    linearised: bool = static_field()
    confidence: float = static_field()

    @property
    def linearisation_difference(self):
        """Exact minus linearised reliability (T,), or None when not computed."""
        if self.linearised_reliability is None:
            return None
        return self.reliability - self.linearised_reliability


@pytree_dataclass
class MultiIndexResult:
    """Multi-index reliability (eq. 2-3). A pytree.

    names: the indexes, in the order of every (K,) axis (a subset of ``INDEX_NAMES``).
    thresholds (K,): per index, in m, m/s, N.
    reliability, ci_low, ci_high (K,), successes (K,) int: per index, eq. 1 with its interval.
    product (): the paper's eq. 2, the product of the per-index reliabilities (assumes the
      indexes independent; no interval).
    joint (), joint_ci_low, joint_ci_high, joint_successes: the probability that every index
      stays under its threshold in every cycle, from the same runs, with its interval (eq. 3 read
      as an intersection; it equals ``product`` only under independence).
    max_errors (runs, K): per-run maxima over cycles, in the indexes' units.
    """

    thresholds: Any
    reliability: Any
    ci_low: Any
    ci_high: Any
    successes: Any
    product: Any
    joint: Any
    joint_ci_low: Any
    joint_ci_high: Any
    joint_successes: Any
    max_errors: Any
    names: tuple = static_field()
    runs: int = static_field()
    sampling: str = static_field()
    linearised: bool = static_field()
    confidence: float = static_field()
    dt_s: float = static_field()

    def index(self, name: str) -> dict:
        """``{"threshold", "reliability", "ci_low", "ci_high"}`` of one index by name."""
        i = self.names.index(name)
        return {"threshold": self.thresholds[i], "reliability": self.reliability[i],
                "ci_low": self.ci_low[i], "ci_high": self.ci_high[i]}


# ============================================================================ validation
def _check_count(name, v, minimum=1):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {v!r}")
    if v < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {v}")


def _check_confidence(confidence):
    if not isinstance(confidence, (float, int, np.floating)) or not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: must be a number in (0, 1), got {confidence!r}")


def _float_array(name, v):
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers, got {type(v).__name__}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite (no NaN or inf)")
    return arr


def _robot_batch(robot):
    """Batch size of a robot's leaves (None for one robot), checking they agree."""
    if not isinstance(robot, Arm):
        raise ValueError(f"robot: must be an arm (DHRobot or Chain), got {type(robot).__name__}")
    leaves = jax.tree_util.tree_leaves(robot)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError("robot: must be concrete here (use max_position_error under jit/grad)")
    # Built by tree_map/unflatten (a batch, a cast), a robot skips its constructor's validation.
    try:
        robot.check_finite()
    except ValueError as exc:
        raise ValueError(f"robot.{exc}") from None
    batch = robot.batch_shape
    if not batch:
        return None
    if len(batch) != 1:
        raise ValueError(f"robot: leaves must be (n,) or (batch, n), got q_min of shape "
                         f"{robot.q_min.shape}")
    B = batch[0]
    if any(np.ndim(x) < 1 or np.shape(x)[0] != B for x in leaves):
        raise ValueError(f"robot: every leaf of a batched robot needs the leading batch axis {B}")
    return B


def _check_path(robot_n, q_path, joint_std, batched_ok):
    """Validate q_path and joint_std ([batch,] cycles, n); return them as float64 arrays."""
    q = _float_array("q_path", q_path)
    s = _float_array("joint_std", joint_std)
    allowed = (2, 3) if batched_ok else (2,)
    for name, arr in (("q_path", q), ("joint_std", s)):
        if arr.ndim not in allowed or arr.shape[-1] != robot_n or arr.shape[-2] < 1:
            lead = "[batch, ]" if batched_ok else ""
            raise ValueError(f"{name}: expected shape ({lead}cycles, {robot_n}) rad with cycles >= 1, "
                             f"got {arr.shape}")
    if q.shape[-2:] != s.shape[-2:]:
        raise ValueError(f"joint_std: expected (cycles, joints) = {q.shape[-2:]} as q_path, "
                         f"got {s.shape[-2:]}")
    if np.any(s < 0):
        raise ValueError(f"joint_std: standard deviations must be >= 0 rad, got min {s.min():.6g}")
    return q, s


def _check_thresholds(thresholds, batched_ok):
    t = _float_array("thresholds", thresholds)
    if t.ndim == 0:
        t = t[None]
    if t.ndim not in ((1, 2) if batched_ok else (1,)) or t.shape[-1] < 1:
        raise ValueError(f"thresholds: must be a positive scalar or a non-empty 1-D array (m), "
                         f"got shape {t.shape}")
    if np.any(t <= 0):
        raise ValueError(f"thresholds: must be > 0 m, got min {t.min():.6g}")
    return t


@jax.jit
def _all_finite(x):
    """One fused pass on the device (copying 500 x 400 x 7 draws to the host to check them
    took longer than the linearised Monte Carlo itself)."""
    return jnp.all(jnp.isfinite(x))


def _check_common(sampling, runs, draws, key, chunk_size, progress, confidence, cycles, joints):
    """Validate the shared keywords; return (runs, draws normalised or None, key or None)."""
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling: must be one of {SAMPLINGS}, got {sampling!r}")
    if chunk_size is not None:
        _check_count("chunk_size", chunk_size)
    if progress is not None and not callable(progress):
        raise ValueError(f"progress: must be None or a callable progress(done, total, note), "
                         f"got {progress!r}")
    _check_confidence(confidence)
    if draws is not None:
        if key is not None:
            raise ValueError("key: give key or draws, not both (draws replace the key)")
        if isinstance(draws, jax.Array) and draws.dtype == jnp.float64:
            # Already on the device: check it in place instead of copying it through numpy.
            if not bool(_all_finite(draws)):
                raise ValueError("draws: must be finite (no NaN or inf)")
            d = draws
        else:
            d = jnp.asarray(_float_array("draws", draws))
        full = (cycles, joints)
        if sampling == "systematic" and d.ndim == 2 and d.shape[1:] == (joints,):
            pass
        elif d.ndim == 3 and d.shape[1:] == full:
            if sampling == "systematic":
                d = d[:, 0]
        else:
            allowed = f"(runs, {cycles}, {joints})"
            if sampling == "systematic":
                allowed += f" or (runs, {joints})"
            raise ValueError(f"draws: expected standard normals of shape {allowed}, got {d.shape}")
        if d.shape[0] < 1:
            raise ValueError("draws: need at least one run (runs >= 1)")
        if runs is None:
            runs = d.shape[0]
        _check_count("runs", runs)
        if runs != d.shape[0]:
            raise ValueError(f"runs: {runs} does not match draws' {d.shape[0]} runs")
        return runs, d, None
    if runs is None:
        raise ValueError("runs: required (an integer >= 1) unless draws are given")
    _check_count("runs", runs)
    return runs, None, as_key(key)


# ============================================================================ chunk driver
def _default_chunk(runs, cycles, joints, batch):
    """Runs per chunk: at most `_CHUNK_ELEMENTS` draws, and the runs split evenly over the
    fewest chunks that allow (500 runs over a 374-run limit: two chunks of 250, not two of 374
    with the last moved back, which computed 748 runs for 500)."""
    most = max(1, min(runs, _CHUNK_ELEMENTS // (cycles * joints * max(batch or 1, 1))))
    n_chunks = -(-runs // most)
    return -(-runs // n_chunks)


def _run_chunks(kernel, source, from_key, draw_shape, runs, chunk_size, progress, label):
    """``kernel(z)`` over fixed-size chunks of draws ``z`` (chunk,) + draw_shape covering
    ``runs``; outputs joined along their last (run) axis.

    The chunk's draws are made from the key (``source``) or cut from the given draws by one small
    jitted function, and the kernel compiles once for all chunks: every call has the same shapes
    and a traced start. The last chunk is moved back to end at ``runs`` (overlapping the one
    before) and the overlap dropped, instead of padding: run r's draws depend on r only.
    """
    n_chunks = -(-runs // chunk_size)
    pieces = []
    for i in range(n_chunks):
        begin = i * chunk_size
        start = jnp.asarray(min(begin, runs - chunk_size), dtype=jnp.int64)
        if from_key:
            z = _chunk_normals(source, start, chunk_size, draw_shape)
        elif chunk_size == runs:
            z = source
        else:
            z = _chunk_slice(source, start, chunk_size)
        out = kernel(z)
        pieces.append((begin - int(start), out))
        if progress is not None:
            jax.block_until_ready(out)  # report work done, not work dispatched
            progress(i + 1, n_chunks, f"{label} chunks")
    if len(pieces) == 1:
        return pieces[0][1]
    # Joined on the host in numpy: no compiled slice/concatenate per shape.
    return jax.tree_util.tree_map(
        lambda *xs: np.concatenate([np.asarray(x)[..., skip:] for (skip, _), x in zip(pieces, xs)],
                                   axis=-1),
        *[out for _, out in pieces])


@functools.partial(jax.jit, static_argnums=(2, 3))
def _chunk_normals(key, start, chunk_size, shape):
    return jax.vmap(lambda r: _run_normals(key, r, shape))(start + jnp.arange(chunk_size,
                                                                            dtype=jnp.int64))


@functools.partial(jax.jit, static_argnums=2)
def _chunk_slice(draws, start, chunk_size):
    return jax.lax.dynamic_slice_in_dim(draws, start, chunk_size, axis=0)


@functools.partial(jax.jit, static_argnames=("sampling", "linearised", "axes"))
def _mc_kernel(robot, q_path, joint_std, nominal, z, *, sampling, linearised, axes):
    """Per-run maxima for one chunk of draws z: (k, chunk), rows [exact, linearised] or
    [linearised]; batched over ``axes`` (in_axes of robot, q_path, joint_std; the nominal
    quantities `_nominal_of` made with the same axes): (B, k, chunk)."""
    TRACE_COUNTS["monte_carlo"] += 1  # runs at trace time only

    def member(robot, q_path, joint_std, nominal):
        return _position_maxima(robot, q_path, joint_std, nominal, z, sampling, linearised)

    if axes is not None:
        member = jax.vmap(member, in_axes=(*axes, _nominal_axis(axes)))
    return member(robot, q_path, joint_std, nominal)


@functools.partial(jax.jit, static_argnames=("sampling", "linearised"))
def _mi_kernel(robot, q_path, joint_std, nominal, z, dt_s, *, sampling, linearised):
    """Per-run index maxima for one chunk of draws z, (3, chunk)."""
    TRACE_COUNTS["multi_index"] += 1
    return _index_maxima(robot, q_path, joint_std, nominal, z, sampling, dt_s, linearised)


# ============================================================================ summaries
def _counts_below(max_error, thresholds):
    """Number of runs with ``max_error < threshold`` (strict, eq. 1), numpy int64.

    max_error (..., runs); thresholds (..., T) with the same leading axes, or (T,) shared.
    """
    m = np.sort(np.asarray(max_error), axis=-1)
    t = np.asarray(thresholds)
    lead = m.shape[:-1]
    t = np.broadcast_to(t, lead + t.shape[-1:])
    m2, t2 = m.reshape(-1, m.shape[-1]), t.reshape(-1, t.shape[-1])
    k = np.stack([np.searchsorted(mi, ti, side="left") for mi, ti in zip(m2, t2)])
    return k.reshape(lead + t.shape[-1:]).astype(np.int64), t


def _summary(max_error, thresholds, confidence):
    """(thresholds, reliability, ci_low, ci_high, successes) as numpy arrays (..., T)."""
    runs = np.shape(max_error)[-1]
    k, t = _counts_below(max_error, thresholds)
    low, high = _clopper_pearson(k, runs, confidence)
    return np.array(t, dtype=np.float64), k / runs, low, high, k


def reliability_curve(max_error, thresholds, confidence: float = 0.95):
    """Reliability against threshold from per-run maxima, ready to plot (Fig. 5, right).

    max_error (..., runs): per-run maxima (any index, any unit); thresholds (T,) in that unit.
    Returns numpy ``(reliability, ci_low, ci_high)``, each (..., T): the fraction of runs with
    ``max_error < threshold`` and its Clopper-Pearson interval.
    """
    m = _float_array("max_error", max_error)
    if m.ndim < 1 or m.shape[-1] < 1:
        raise ValueError(f"max_error: expected (..., runs) with runs >= 1, got {m.shape}")
    t = _float_array("thresholds", thresholds)
    if t.ndim != 1 or t.size < 1:
        raise ValueError(f"thresholds: must be a non-empty 1-D array, got shape {t.shape}")
    _check_confidence(confidence)
    _, r, lo, hi, _ = _summary(m, t, confidence)
    return r, lo, hi


def max_error_density(max_error, grid=256, *, method: str = "kde", bandwidth=None):
    """Density of the per-run maximum error, ready to plot (Fig. 5, left). numpy.

    max_error (runs,). ``grid``: number of points (default 256, spanning the data plus three
    bandwidths, not below 0) or a 1-D array of points (``method="kde"``) / bin edges
    (``method="histogram"``). Returns ``(centres, density)``, density in 1/unit of max_error.
    ``"kde"``: Gaussian kernel, Scott's bandwidth unless given, reflected at 0 because a maximum
    of norms is never negative (so the density integrates to 1 over [0, inf)).
    ``"histogram"``: normalised histogram; centres are the bin centres.
    """
    m = _float_array("max_error", max_error)
    if m.ndim != 1 or m.size < 2:
        raise ValueError(f"max_error: expected (runs,) with runs >= 2, got shape {m.shape}")
    if method not in ("kde", "histogram"):
        raise ValueError(f"method: must be 'kde' or 'histogram', got {method!r}")
    if method == "histogram":
        bins = grid if np.ndim(grid) else int(grid)
        density, edges = np.histogram(m, bins=bins, density=True)
        return 0.5 * (edges[1:] + edges[:-1]), density
    sd = m.std(ddof=1)
    if bandwidth is None:
        h = 1.06 * sd * m.size ** (-1 / 5) if sd > 0 else max(abs(m[0]), 1.0) * 1e-3
    else:
        h = float(bandwidth)
        if not h > 0:
            raise ValueError(f"bandwidth: must be > 0, got {bandwidth!r}")
    if np.ndim(grid) == 0:
        _check_count("grid", grid, 2)
        x = np.linspace(max(0.0, m.min() - 3 * h), m.max() + 3 * h, int(grid))
    else:
        x = _float_array("grid", grid)
    density = np.zeros_like(x)
    norm = 1.0 / (m.size * h * math.sqrt(2 * math.pi))
    for lo in range(0, m.size, 4096):  # bounded memory for 10^6 runs
        c = m[lo:lo + 4096]
        density += np.exp(-0.5 * ((x[:, None] - c[None, :]) / h) ** 2).sum(axis=1)
        density += np.exp(-0.5 * ((x[:, None] + c[None, :]) / h) ** 2).sum(axis=1)
    density *= norm
    return x, np.where(x >= 0, density, 0.0)


# ============================================================================ estimators
def monte_carlo(robot: DHRobot, q_path, joint_std, thresholds, *, runs=None, key=None,
                sampling: str = "white", draws=None, linearised: bool = False,
                chunk_size=None, progress: Progress | None = None,
                confidence: float = 0.95) -> MonteCarloResult:
    """Monte Carlo path reliability of the position index (eq. 1), with intervals.

    robot: one `DHRobot`. q_path (cycles, n) rad: nominal path. joint_std (cycles, n) rad:
    per-cycle, per-joint error std. thresholds: metres, scalar or (T,), each > 0.
    runs: number of runs (>= 1); may be omitted when ``draws`` are given.
    key: a ``jax.random.key`` or int seed (None: key 0); run r draws from ``fold_in(key, r)``.
    draws: standard normals (runs, cycles, n), or (runs, n) for ``"systematic"`` (which uses
      ``draws[:, 0]`` of a 3-D array); replaces ``key`` (common random numbers across calls).
    sampling: ``"systematic"``, ``"white"`` or ``"random_walk"`` (module docstring).
    linearised: use ``|J_v e|`` instead of exact forward kinematics. With exact kinematics the
      linearised estimate from the same draws is reported too (``linearised_max_error``,
      ``linearised_reliability``, ``linearisation_difference``); it costs little
      (`_position_rows`).
    chunk_size: runs per jitted chunk (default: about 2^20 draws per chunk); results do not
      depend on it. progress: ``progress(done, total, note)`` after each chunk. confidence: of the Clopper-Pearson interval.
    Every argument is validated before any computation; errors are ``ValueError`` naming it.
    """
    B = _robot_batch(robot)
    if B is not None:
        raise ValueError("robot: a batched robot (leaves with a batch axis) goes to study(), "
                         "monte_carlo takes one")
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=False)
    t = _check_thresholds(thresholds, batched_ok=False)
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape)
    return _estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
                     confidence, axes=None, batch=None)


def _estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
              confidence, axes, batch):
    cycles, joints = q.shape[-2:]
    if chunk_size is None:
        chunk_size = _default_chunk(runs, cycles, joints, batch)
    chunk_size = min(chunk_size, runs)
    from_key = d is None
    qj, sj = jnp.asarray(q), jnp.asarray(s)
    nominal = _nominal_of(robot, qj, axes=axes)  # once per call, not per chunk
    if sampling == "random_walk" and (axes is None or axes[2] is None):
        def kernel(z):  # accumulate in its own program (see _accumulate)
            return _mc_kernel(robot, qj, jnp.ones_like(sj), nominal, _accumulate(sj, z),
                              sampling="white", linearised=bool(linearised), axes=axes)
    else:
        kernel = functools.partial(_mc_kernel, robot, qj, sj, nominal, sampling=sampling,
                                   linearised=bool(linearised), axes=axes)
    rows = np.asarray(_run_chunks(kernel, k if from_key else d, from_key,
                                  _draw_shape(sampling, cycles, joints), runs, chunk_size,
                                  progress, "monte_carlo"))  # (..., k, runs)
    lin = None if linearised else rows[..., 1, :]
    return _result(rows[..., 0, :], lin, t, runs, sampling, linearised, confidence)


def _result(main, lin, t, runs, sampling, linearised, confidence):
    thr, rel, lo, hi, kk = _summary(main, t, confidence)
    lin_rel = None if lin is None else _counts_below(lin, thr)[0] / runs
    arrays = [None if a is None else jnp.asarray(a)
              for a in (thr, rel, lo, hi, kk, main, lin, lin_rel)]
    return MonteCarloResult(*arrays, runs, sampling, bool(linearised), float(confidence))


def study(robot: DHRobot, q_path, joint_std, thresholds, *, runs=None, key=None,
          sampling: str = "white", draws=None, linearised: bool = False, chunk_size=None,
          progress: Progress | None = None, confidence: float = 0.95) -> MonteCarloResult:
    """`monte_carlo` over a batch of robots, paths, error levels and thresholds, in one call.

    Any of these may carry a leading batch axis B (all that do share B); the others are shared:
      robot: a `DHRobot` whose every leaf has a leading axis (e.g. ``jax.tree.map(lambda *x:
        jnp.stack(x), r1, r2, ...)``; the convention is shared);
      q_path, joint_std: (B, cycles, n) rad;  thresholds: (B, T) m (or (T,) / scalar, shared).
    Every member uses the same draws (common random numbers, made from ``key`` as in
    `monte_carlo` or given as ``draws``), so differences across the batch are not sampling noise.
    Returns a `MonteCarloResult` whose arrays have a leading B: reliability (B, T), max_error
    (B, runs), ... . The batch is one ``jax.vmap`` of the same kernel (in_axes set by which
    arguments are batched).
    """
    B_r = _robot_batch(robot)
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=True)
    t = _check_thresholds(thresholds, batched_ok=True)
    sizes = {"robot": B_r, "q_path": q.shape[0] if q.ndim == 3 else None,
             "joint_std": s.shape[0] if s.ndim == 3 else None,
             "thresholds": t.shape[0] if t.ndim == 2 else None}
    given = {k: v for k, v in sizes.items() if v is not None}
    if not given:
        raise ValueError("study: nothing is batched (give robot, q_path, joint_std or thresholds "
                         "a leading batch axis), or call monte_carlo")
    if len(set(given.values())) != 1:
        raise ValueError(f"study: batched arguments disagree on the batch size: {given}")
    B = next(iter(given.values()))
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape[-2:])
    axes = (0 if B_r is not None else None, 0 if q.ndim == 3 else None,
            0 if s.ndim == 3 else None)
    if all(a is None for a in axes):
        # Only thresholds vary: one estimate, summarised per member's thresholds.
        res = _estimate(robot, q, s, t[0] if t.ndim == 2 else t, runs, d, k, sampling,
                        linearised, chunk_size, progress, confidence, axes=None, batch=None)

        def tile(x):
            return None if x is None else np.broadcast_to(np.asarray(x), (B,) + x.shape)

        return _result(tile(res.max_error), tile(res.linearised_max_error), t, runs, sampling,
                       linearised, confidence)
    return _estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
                     confidence, axes=axes, batch=B)


def multi_index(robot: DHRobot, q_path, joint_std, thresholds: Mapping[str, float], *, dt_s,
                runs=None, key=None, draws=None, sampling: str = "white",
                linearised: bool = False, damping: float = 1e-4, chunk_size=None,
                progress: Progress | None = None, confidence: float = 0.95) -> MultiIndexResult:
    """Multi-index path reliability (eq. 2-3): per index, their product, and the joint estimate.

    thresholds: a mapping from a non-empty subset of ``("position", "velocity", "force")`` to a
      positive threshold in m, m/s, N. dt_s: control cycle, seconds (> 0).
    Index definitions, the first-cycle convention and the rotational inertia ``robot.I_r``: see
    `max_index_errors`. Other arguments as in `monte_carlo` (same draws for the same key).
    """
    if _robot_batch(robot) is not None:
        raise ValueError("robot: multi_index takes one robot, not a batch")
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=False)
    if not isinstance(thresholds, Mapping) or not thresholds:
        raise ValueError(f"thresholds: must be a non-empty mapping with keys from {INDEX_NAMES}")
    names = tuple(n for n in INDEX_NAMES if n in thresholds)
    unknown = sorted(set(thresholds) - set(INDEX_NAMES))
    if unknown:
        raise ValueError(f"thresholds: unknown index {unknown[0]!r} (allowed: {INDEX_NAMES})")
    thr = []
    for n in names:
        v = thresholds[n]
        if np.ndim(v) != 0 or not np.isfinite(float(v)) or float(v) <= 0:
            raise ValueError(f"thresholds[{n!r}]: must be a finite scalar > 0 "
                             f"{INDEX_UNITS[n]}, got {v!r}")
        thr.append(float(v))
    if isinstance(dt_s, bool) or np.ndim(dt_s) != 0 or not np.isfinite(float(dt_s)) or float(dt_s) <= 0:
        raise ValueError(f"dt_s: must be a finite number of seconds > 0, got {dt_s!r}")
    if np.ndim(damping) != 0 or not np.isfinite(float(damping)) or float(damping) < 0:
        raise ValueError(f"damping: must be a finite number >= 0, got {damping!r}")
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape)
    cycles, joints = q.shape
    chunk_size = min(chunk_size or _default_chunk(runs, cycles, joints, None), runs)
    from_key = d is None
    qj, sj = jnp.asarray(q), jnp.asarray(s)
    nominal = _nominal_of(robot, qj, jnp.float64(damping), need_force=True)

    def kernel(z):
        std_k, z_k, sampling_k = _split_random_walk(sj, z, sampling)
        return _mi_kernel(robot, qj, std_k, nominal, z_k, jnp.float64(dt_s),
                          sampling=sampling_k, linearised=bool(linearised))
    maxima = _run_chunks(kernel, k if from_key else d, from_key,
                         _draw_shape(sampling, cycles, joints), runs, chunk_size, progress,
                         "multi_index")
    maxima = np.asarray(maxima)[[INDEX_NAMES.index(n) for n in names]]  # (K, runs)
    thr_arr = np.asarray(thr)
    _, rel, lo, hi, kk = (x[:, 0] for x in _summary(maxima, thr_arr[:, None], confidence))
    kj = np.int64(np.sum(np.all(maxima < thr_arr[:, None], axis=0)))
    jlo, jhi = _clopper_pearson(kj, runs, confidence)
    arrays = [jnp.asarray(a) for a in (thr_arr, rel, lo, hi, kk, np.prod(rel), kj / runs, jlo, jhi,
                                       kj, maxima.T)]
    return MultiIndexResult(*arrays, names, runs, sampling, bool(linearised), float(confidence),
                            float(dt_s))


# ============================================================================ a planned path
def measure_path(robot: DHRobot, error_model, q_path, thresholds, **kwargs) -> MonteCarloResult:
    """`monte_carlo` of a planned path with an error model: rows 1..s of ``q_path`` (s+1, n)
    rad, the cycles whose errors count (eq. 22), with ``joint_errors.joint_std_along(model,
    rows)``. ``kwargs``: those of `monte_carlo` (runs, key or draws, sampling, ...)."""
    rows = jnp.asarray(q_path)[1:]
    std = joint_errors.joint_std_along(error_model, rows)
    return monte_carlo(robot, rows, std, thresholds, **kwargs)


class MatchedThreshold(NamedTuple):
    """The threshold (m) at which the baseline's empirical reliability is ``successes / runs``,
    the achievable value nearest to ``target``."""

    threshold_m: float
    successes: int
    runs: int
    target: float

    @property
    def reliability(self) -> float:
        return self.successes / self.runs


def matched_threshold(max_error, target: float) -> MatchedThreshold:
    """The threshold where the empirical reliability of ``max_error`` (runs,) is nearest ``target``.

    Reliability at l is ``#{runs: max_error < l} / runs`` (eq. 1, strict). With the maxima
    sorted, ``m_(1) <= ... <= m_(N)``, any l in ``(m_(k), m_(k+1)]`` gives exactly k successes.
    We take ``k = round(target N)`` (the count nearest the target, so the reliability is within
    ``1 / (2N)`` of it; with tied maxima, the nearest count a threshold can give) and l the
    midpoint ``(m_(k) + m_(k+1)) / 2`` of that gap: strictly inside,
    so the count does not hinge on rounding at an order statistic. At the ends (k = 0 or N) l is
    half the smallest maximum or 1.001 times the largest.
    """
    m = np.sort(np.asarray(max_error, dtype=np.float64).ravel())
    n = m.size
    if n < 1:
        raise ValueError("max_error: need at least one run")
    if not 0.0 < target < 1.0:
        raise ValueError(f"target: must be in (0, 1), got {target!r}")
    k = int(np.clip(np.round(target * n), 0, n))
    # Ties (equal maxima) leave some counts unreachable (no gap between m_(k) and m_(k+1)):
    # then the reachable count nearest the target.
    reachable = np.concatenate([[0], np.nonzero(np.diff(m) > 0)[0] + 1, [n]])
    if k not in reachable:
        k = int(reachable[np.argmin(np.abs(reachable - target * n))])
    if k == 0:
        thr = 0.5 * m[0]
    elif k == n:
        thr = 1.001 * m[-1]
    else:
        thr = 0.5 * (m[k - 1] + m[k])
    return MatchedThreshold(float(thr), int(np.sum(m < thr)), n, float(target))


def curve_thresholds(max_errors, points: int, low: float | None = None,
                     high: float | None = None) -> np.ndarray:
    """(points,) thresholds in metres for a reliability curve. Unless given, the range spans
    the maxima of every array in ``max_errors``, from 0.9 of the smallest to 1.1 of the largest,
    so the whole rise from 0 to 1 is shown."""
    m = np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in max_errors])
    lo = 0.9 * float(m.min()) if low is None else float(low)
    hi = 1.1 * float(m.max()) if high is None else float(high)
    lo = max(lo, 1e-12)  # thresholds must be > 0
    if not hi > lo:
        hi = lo * 1.1 + 1e-12
    return np.linspace(lo, hi, points)


class PairedComparison(NamedTuple):
    """Two schedules measured on the same runs (common draws) at one threshold: the exact
    McNemar test on the discordant runs.

    only_a: runs where A stays under the threshold and B does not; only_b: the reverse; both,
    neither: the concordant runs. p_value: exact two-sided binomial test of only_a against
    only_b (under the null each discordant run is A's or B's with probability 1/2).
    """

    only_a: int
    only_b: int
    both: int
    neither: int
    p_value: float

    @property
    def runs(self) -> int:
        return self.only_a + self.only_b + self.both + self.neither

    @property
    def difference(self) -> float:
        """R_A - R_B on these runs."""
        return (self.only_a - self.only_b) / self.runs


def mcnemar(max_error_a, max_error_b, threshold) -> PairedComparison:
    """Exact McNemar test of two per-run maxima (runs,) on common draws at ``threshold``
    (success = ``max_error < threshold``, eq. 1)."""
    a = np.asarray(max_error_a, dtype=np.float64) < threshold
    b = np.asarray(max_error_b, dtype=np.float64) < threshold
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"max_error_a, max_error_b: must be two (runs,) arrays on the same runs, "
                         f"got {np.shape(max_error_a)} and {np.shape(max_error_b)}")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        p = 1.0
    else:
        # P(X <= k) for X ~ Binomial(n, 1/2) is the regularised incomplete beta I_{1/2}(n-k, k+1).
        tail = float(jax.scipy.special.betainc(jnp.float64(n - k), jnp.float64(k + 1), 0.5))
        p = min(1.0, 2.0 * tail)
    return PairedComparison(only_a, only_b, int(np.sum(a & b)), int(np.sum(~a & ~b)), p)
