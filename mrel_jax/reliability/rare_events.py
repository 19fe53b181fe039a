"""Rare-event estimators of the path failure probability ``P_f = 1 - R(l)``, with intervals.

A run draws joint errors ``e`` (cycles, n) rad around the nominal path ``q_path`` and fails when
the largest position error over the cycles reaches the threshold ``l`` (``max_k |err_k| >= l``,
the complement of eq. 1's strict ``<``). At the paper's 0.03 m the failure probability of a
white or systematic error model is far below what plain Monte Carlo resolves (~1e-33 on the
paper arm), so this module estimates it by methods whose cost does not grow like ``1 / P_f``.

Standard-normal space and the per-cycle coordinates
---------------------------------------------------
Every error model is ``e = A z`` with ``z`` standard normal: (n,) for ``"systematic"``
(``e_k = s_k z``), (cycles, n) for ``"white"`` (``e_k = s_k z_k``) and ``"random_walk"``
(``e_k = sum_{i<=k} s_i z_i``). The error at cycle k depends on ``z`` only through the
n-vector ``zhat_k = e_k / c_k`` (elementwise), which is itself standard normal, where
``c_k = s_k`` (white, systematic) or ``c_k = sqrt(sum_{i<=k} s_i^2)`` (random walk): the
per-cycle *effective std*. The map ``z -> zhat_k`` has orthonormal rows (``P_k``), so a Gaussian
proposal written in ``zhat_k`` and left standard normal in the complement lifts exactly to the
full space, and its density ratio to the nominal one is a function of ``zhat_k`` alone. That is
what makes a design-point mixture affordable in the 2800-dimensional random-walk space: every
proposal density below costs O(n^2) per component, whatever the number of cycles.

Methods (``method=``: a name, or a settings object behind the `Method` protocol)
--------------------------------------------------------------------------------
``"quadrature"`` (`Quadrature`; white, linearised; exact): cycles are independent and the
  per-cycle error ``J_v e_k`` is a 3-D Gaussian, so ``P_f = 1 - prod_k (1 - p_k)`` with ``p_k``
  from `gaussian_ball.ball_exceedance`, summed as ``-expm1(sum log1p(-p_k))`` (no cancellation
  at 1e-300). Differentiable: `gaussian_ball.path_failure`.
``"is"`` (`ImportanceSampling`): importance sampling from a Gaussian mixture centred on design
  points, with a defensive share ``alpha`` of the nominal density (weights never exceed
  ``1 / alpha``).
  * white: per cycle (independent cycles), with the exact linearised ``p_k`` as a control
    variate (exact kinematics differ from the linearisation in a thin shell only); the cycle
    estimates combine into ``P_f`` by the delta method.
  * systematic / random_walk: one path-level mixture over the most probable, mutually distinct
    per-cycle design points, then refined by the cross-entropy method (weighted EM on the
    failures; covariances kept ``>= I`` so the proposal is never lighter-tailed than the
    target), then a fresh estimation stage run in fixed-size chunks to a target CoV.
``"subset"`` (`SubsetSimulation`): subset simulation (Au & Beck 2001) with adaptive conditional
  sampling in standard normal space (Papaioannou et al. 2015: ``z' = rho z + sqrt(1 - rho^2) xi``, accepted when it
  stays above the level; prior-preserving, so no Metropolis ratio). ``diagnostic`` is the
  Au-Beck CoV with the chain-correlation factor; the interval is log-normal in the
  conservative fully-correlated bound ``sum_j delta_j`` (``info["cov_upper"]``). Limitation:
  at 30+ levels (P_f ~ 1e-34 on the paper arm) with 1000 draws a level the chains lose failure
  modes and the estimate runs low by 10-1000x, beyond even that interval; its CoV (~0.95) then
  sets trustworthy=False. Use ``level_samples >= 10_000`` there (CoV 0.3, agrees with IS).
``"mc"`` (`PlainMonteCarlo`): plain Monte Carlo (`mrel_jax.reliability.monte_carlo`),
  Clopper-Pearson interval.
``"form"`` (`Form`): FORM, ``Phi(-beta)`` per design point (no interval; never flagged
  trustworthy).

Default per sampling: white -> quadrature if linearised else is; systematic, random_walk -> is,
or mc where FORM says the event is not rare (``P_f > mc_above``, e.g. random walks at 0.03 m).

Before any method, `failure_probability` bounds P_f from above (`failure_bound`: the joints'
lever arms, a chi-square tail, the union over cycles; `bounds`); where the bound is below the
smallest normal float64 (`NEGLIGIBLE_BELOW`; every threshold beyond the arm's reach,
`bounds.max_possible_error_m`) it answers at once, method "negligible": P_f = 0 to double
precision, the bound as the interval's top. `negligible` is that test alone, for a caller that
skips the stage.

Design points (`design_point`): per cycle, the nearest failure point in ``zhat_k`` along each of
the linearised principal axes (a fixed-point root along the ray), refined on the major axis by
HL-RF iterations with ``jax.grad`` of the exact kinematics. The path's design point is the
nearest over cycles (for every reading the path fails when one cycle does).

Everything numeric is float64 (the package switches x64 on); the jitted pieces take the robot,
path and threshold as traced arguments, so repeated calls with the same shapes never recompile.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import LAPACK_ROWS, map_in_chunks
from .._numerics import norm as _norm
from .._types import as_key
from .._validate import boolean, integer, number, probability
from . import bounds, gaussian_ball
from .draws import SAMPLINGS, normals as _normals
from .gaussian_ball import ball_exceedance
from ..arm.kinematics import ee_position, geometric_jacobian
from .driver import monte_carlo
from .kernels import max_position_error
from ..arm.robot import Arm


# Stand-in for beta = inf along an axis with zero error std: log_ndtr(-1e3) = -5e5 is a weight
# of exactly 0 after exp, but stays finite, so no inf - inf appears in a logsumexp.
_BIG_BETA = 1e3


def _z_value(confidence):
    return float(jax.scipy.special.ndtri(0.5 + 0.5 * confidence))


# ============================================================================ result types
class FailureEstimate(NamedTuple):
    """A failure-probability estimate ``P(max_k |err_k| >= threshold_m)`` with its interval.

    p_f: the estimate. ci_low, ci_high: its two-sided interval at ``confidence`` (from the
      method's own variance estimate; [0, 1] for FORM, which has none); always
      ``0 <= ci_low <= p_f <= ci_high <= 1``, never -0. method: "quadrature", "is", "subset",
      "mc", "form", or "negligible": an upper bound on P_f below the smallest normal float64
      (`negligible`), no search run; p_f is then 0, ci_high the bound (0 or subnormal) and
      ``diagnostic`` its natural log.
    evaluations: kinematics evaluations spent (one configuration's forward kinematics, value or
      value-and-gradient, counts one; a path evaluation counts ``cycles``).
    diagnostic_name, diagnostic: "cov" (the method's estimated coefficient of variation of
      ``p_f``; ESS and other checks are in ``info``) or "beta" for FORM. trustworthy: False
      when the diagnostics say the estimate is not to be relied on (too few effective samples,
      CoV over ``max_cov``, a dominant weight, chains stuck, final level not reached).
    std_error: the standard error behind the interval. sampling, threshold_m, linearised: what
      was estimated. p_form, beta: the FORM estimate and reliability index beside it.
    wall_s: seconds spent. info: method details (per-level data, ESS, counts, etc.).
    """

    p_f: float
    ci_low: float
    ci_high: float
    method: str
    evaluations: int
    diagnostic_name: str
    diagnostic: float
    trustworthy: bool
    std_error: float = math.nan
    sampling: str = "white"
    threshold_m: float = math.nan
    linearised: bool = False
    p_form: float = math.nan
    beta: float = math.nan
    wall_s: float = math.nan
    info: Any = None


class DesignPoint(NamedTuple):
    """The most likely failing standard-normal draw of a path.

    beta: ``|z*|``, the reliability index. cycle: the cycle whose error reaches the threshold.
    z: the draw in the sampling's own space, (n,) systematic or (cycles, n) otherwise (zero
      outside the cycles that matter). z_cycle (n,): the same point in that cycle's coordinates
      ``zhat = e_k / c_k``. joint_error (n,) rad: ``e_k`` at the design point.
    joint_shares (n,): ``z_cycle_j^2 / beta^2``, how much each joint carries (sums to 1).
    p_form: the FORM estimate of the path failure probability (see `form_estimate`).
    cycle_beta (cycles,): per-cycle reliability index (the nearer of the two sides).
    cycle_p_form (cycles,): per-cycle FORM, ``Phi(-beta_+) + Phi(-beta_-)`` (two-sided).
    residual: ``max(|g(z*)| / l, 1 - |cos(z*, grad g)|)`` at the path's design point: ~0 at
      a converged design point. converged: residual < 1e-6.
    """

    beta: float
    cycle: int
    z: Any
    z_cycle: Any
    joint_error: Any
    joint_shares: Any
    p_form: float
    cycle_beta: Any
    cycle_p_form: Any
    residual: float
    converged: bool


# ============================================================================ small helpers
def effective_std(joint_std, sampling: str):
    """Per-cycle std of ``e_k``, (cycles, n) rad: ``joint_std`` for white and systematic
    errors, ``sqrt(cumsum(joint_std^2))`` over cycles for random walks."""
    joint_std = jnp.asarray(joint_std)
    if sampling == "random_walk":
        return jnp.sqrt(jnp.cumsum(joint_std * joint_std, axis=0))
    return joint_std


def _check_inputs(robot, q_path, joint_std, threshold_m, sampling):
    if not isinstance(robot, Arm):
        raise ValueError(f"robot: must be an arm (DHRobot or Chain), got {type(robot).__name__}")
    if robot.batch_shape:
        raise ValueError(f"robot: one arm, not a batch (leaves of batch shape "
                         f"{robot.batch_shape})")
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling: must be one of {SAMPLINGS}, got {sampling!r}")
    q = np.asarray(q_path, dtype=np.float64)
    s = np.asarray(joint_std, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != robot.n or q.shape[0] < 1:
        raise ValueError(f"q_path: expected shape (cycles, {robot.n}) rad, got {q.shape}")
    if s.shape != q.shape:
        raise ValueError(f"joint_std: expected shape {q.shape} (as q_path), got {s.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(s))) or np.any(s < 0):
        raise ValueError("q_path, joint_std: must be finite, joint_std >= 0")
    l = number("threshold_m", threshold_m, low=0.0, low_open=True, unit="m")
    return jnp.asarray(q), jnp.asarray(s), l


def _float64_arm(robot):
    """The arm in float64: these estimators reach 1e-300 tails and compute in float64 only; a
    float32 arm (``robot.astype(jnp.float32)``) is widened exactly."""
    if all(getattr(x, "dtype", jnp.float64) == jnp.float64
           for x in jax.tree_util.tree_leaves(robot)):
        return robot
    return robot.astype(jnp.float64)


def _choose(u, logits):
    """Component indices (...,) for uniforms u (...,) under probabilities exp(logits) (K,),
    by inverse CDF (``jax.random.categorical`` adds a Gumbel draw and its compile time)."""
    cdf = jnp.cumsum(jnp.exp(logits - jax.scipy.special.logsumexp(logits)))
    idx = jnp.searchsorted(cdf, u.reshape(-1), side="right")
    return jnp.minimum(idx, logits.shape[0] - 1).reshape(u.shape)


# ============================================================================ exact quadrature
# White errors, linearised: exact (`gaussian_ball.path_failure`).
_white_linearised_jit = jax.jit(gaussian_ball.path_failure)
_cycle_covariances_jit = jax.jit(gaussian_ball.path_covariances)


@jax.jit
def _linear_beta(robot, q_path, c_path, l):
    """Linearised per-cycle reliability index ``l / sigma_1`` (cycles,), sigma_1 the largest
    principal std of the cycle's position error (the linearised design point, no iteration)."""
    S = gaussian_ball.path_covariances(robot, q_path, c_path)
    top = jnp.linalg.eigvalsh(S)[:, -1]
    return l / jnp.sqrt(jnp.maximum(top, 1e-300))


# ============================================================================ per-cycle geometry
class _Geometry(NamedTuple):
    """Per-cycle candidate proposal centres, batched over cycles (leading axis C).

    means (C, Q, n): candidate centres in zhat; Q = 2r (both signs of the r = min(3, n)
      linearised principal axes, the major axis first: index 0 is +major, r is -major).
    chol (C, Q, n, n): Cholesky factors of the candidate covariances (>= I).
    log_form (C, Q): log Phi(-beta) per candidate. beta (C, Q): |mean|.
    residual (C, Q): design-point residual (meaningful on the major axis).
    p_lin (C,): exact linearised exceedance of the cycle. Jv (C, 3, n): position Jacobian.
    """

    means: Any
    chol: Any
    log_form: Any
    beta: Any
    residual: Any
    p_lin: Any
    Jv: Any


def _cycle_geometry(robot, q, c, l, linearised, ray_iters, hlrf_iters):
    """Candidate centres and covariances for one cycle; q (n,) rad, c (n,) rad effective std,
    l m, linearised a traced bool (exact kinematics when False).

    Why these candidates: linearised, the cycle fails outside an elliptic cylinder
    ``|M zhat| >= l`` (``M = J_v diag(c)``, singular values sigma_1 >= sigma_2 >= sigma_3), whose
    nearest points are ``+-(l / sigma_1) v_1``. Near them the failure region's conditional law
    is, to second order, Gaussian with variance ``1 / (1 - sigma_j^2 / sigma_1^2)`` along the
    other principal axes (the surface curves away like an ellipse), so those set the proposal's
    inflation. The minor axes' points ``+-(l / sigma_j) v_j`` are candidates too: they carry the
    failure mass when the covariance is nearly isotropic (a ring or sphere of failure points),
    and their FORM weight makes them vanish otherwise.
    """
    n = q.shape[0]
    r = min(3, n)
    p_nom = ee_position(robot, q)
    Jv = geometric_jacobian(robot, q)[:3, :]
    M = Jv * c[None, :]
    _, sig, Vt = jnp.linalg.svd(jax.lax.stop_gradient(M), full_matrices=False)
    sig, Vt = sig[:r], Vt[:r]
    ok = sig > 1e-12 * jnp.maximum(sig[0], 1e-300)

    def err(zh):
        # `linearised` is traced (a bool array): one compiled program serves both readings.
        return jnp.where(linearised, _norm(M @ zh),
                         _norm(ee_position(robot, q + c * zh) - p_nom))

    dirs = jnp.concatenate([Vt, -Vt], axis=0)  # (2r, n)
    okq = jnp.concatenate([ok, ok])
    t0 = jnp.where(okq, l / jnp.where(okq, jnp.concatenate([sig, sig]), 1.0), _BIG_BETA)

    # Boundary point along each axis: the fixed point t <- t l / err(t d), derivative-free
    # (err(t d) = sigma t (1 + O(t)) at these tiny joint errors, so it converges like the
    # curvature term, to rounding in a few steps; a derivative here only costs compile time).
    def ray_body(_, t):
        e = jax.vmap(err)(t[:, None] * dirs)
        t = jnp.where(e > 0, t * l / jnp.where(e > 0, e, 1.0), t)
        # A threshold the ray never reaches (beyond the arm's reach, 1e9 m) made t grow by l / e
        # per step until it overflowed; inf * 0 then gave NaN points, whose zero-safe norm is
        # 0: beta = 0 and FORM's P_f = 1 beside R = 1. Past _BIG_BETA the failure probability is
        # exp(-5e5), 0 in float64, so the ray stops there (NaN compares False: it stops too).
        # On paths whose points lie nearer (beta 12..124 on the paper's path) nothing changes.
        return jnp.where(t < _BIG_BETA, t, _BIG_BETA)

    t = jax.lax.fori_loop(0, ray_iters, ray_body, jnp.where(okq, t0, 1.0))
    t = jnp.where(okq, t, _BIG_BETA)
    pts = t[:, None] * dirs

    def g(zh):
        return l - err(zh)

    g_and_grad = jax.vmap(jax.value_and_grad(g))

    # Hasofer-Lind-Rackwitz-Fiessler on the two major-axis points: project onto the limit
    # state linearised at z. The carry keeps the point the last step started from with its g
    # and gradient, so the residual below is that of the returned point, without another
    # (compile-costly) gradient evaluation.
    def hlrf_body(_, carry):
        z, _, _, _ = carry
        gv, gr = g_and_grad(z)
        gn2 = jnp.sum(gr * gr, axis=-1)
        z_new = ((jnp.sum(gr * z, axis=-1) - gv) / jnp.where(gn2 > 0, gn2, 1.0))[:, None] * gr
        z_new = jnp.where((gn2 > 0)[:, None], z_new, z)
        return z_new, z, gv, gr

    major = jnp.stack([pts[0], pts[r]])
    zero2 = jnp.zeros(2, dtype=major.dtype)
    _, refined, gv, gr = jax.lax.fori_loop(0, hlrf_iters, hlrf_body,
                                           (major, major, zero2, jnp.zeros_like(major)))
    cos = jnp.abs(jnp.sum(gr * refined, axis=-1)) / jnp.maximum(
        _norm(gr) * _norm(refined), 1e-300)
    res_major = jnp.maximum(jnp.abs(gv) / l, 1.0 - cos)
    b_ray = _norm(major)
    b_ref = _norm(refined)
    # Keep the refinement only where it converged to a nearer, finite point (HL-RF can cycle on
    # strongly curved surfaces; the ray point is a feasible fallback).
    keep = (jnp.all(jnp.isfinite(refined), axis=-1) & (b_ref <= b_ray * (1.0 + 1e-9))
            & (jnp.abs(gv) < 1e-6 * l))
    refined = jnp.where(keep[:, None], refined, major)
    pts = pts.at[0].set(refined[0]).at[r].set(refined[1])
    pts = jnp.where(okq[:, None], pts, _BIG_BETA * dirs)
    beta = _norm(pts)
    # Residual: HL-RF's on the major axis (inf where it was not kept), 0 on the minor axes
    # (boundary points by construction, not design points).
    res = jnp.zeros(2 * r).at[0].set(jnp.where(keep[0], res_major[0], jnp.inf))
    res = res.at[r].set(jnp.where(keep[1], res_major[1], jnp.inf))
    res = jnp.where(okq, res, jnp.inf)

    axis = jnp.concatenate([jnp.arange(r), jnp.arange(r)])

    def covariance(m, b, a):
        dhat = m / jnp.maximum(b, 1e-300)
        u = Vt - (Vt @ dhat)[:, None] * dhat[None, :]
        un = _norm(u)
        u = jnp.where(un[:, None] > 1e-6, u / jnp.maximum(un, 1e-300)[:, None], 0.0)
        rho = (sig / jnp.maximum(sig[a], 1e-300)) ** 2
        cap = 1.0 + 0.5 * b * b
        tau2 = jnp.where(rho < 1.0, 1.0 / jnp.maximum(1.0 - rho, 1e-300), cap)
        tau2 = jnp.where(jnp.arange(r) == a, 1.0, jnp.clip(tau2, 1.0, cap))
        tau2 = jnp.where(ok & ok[a], tau2, 1.0)
        Sigma = jnp.eye(n) + jnp.einsum("k,ki,kj->ij", tau2 - 1.0, u, u)
        return jnp.linalg.cholesky(Sigma)

    chol = jax.vmap(covariance)(pts, beta, axis)
    log_form = jax.scipy.special.log_ndtr(-beta)
    p_lin = ball_exceedance(M @ M.T, l)
    return _Geometry(pts, chol, log_form, beta, res, p_lin, Jv)


@functools.partial(jax.jit, static_argnames=("ray_iters", "hlrf_iters"))
def _geometry_jit(robot, q_path, c_path, l, linearised, *, ray_iters=6, hlrf_iters=30):
    # In chunks of at most LAPACK_ROWS cycles: past about 1500 cycles the position covariance's
    # 3 x 3 eigendecomposition is a third LAPACK call that jaxlib splits over the thread pool,
    # independent of the two (SVD, then the design points' Cholesky factors) that already
    # split; independent split calls can block every pool thread for good (`_numerics`). Up to
    # LAPACK_ROWS cycles it is one call, whatever the joint count (the eigendecomposition is of
    # a 3 x 3 matrix, 135 flops, unsplit below 1482 cycles).
    one = jax.vmap(lambda q, c: _cycle_geometry(robot, q, c, l, linearised, ray_iters,
                                                hlrf_iters))
    return map_in_chunks(lambda qc: one(*qc), (q_path, c_path), LAPACK_ROWS)


def _geometry(robot, q_path, c_path, l, *, linearised, ray_iters=6, hlrf_iters=30):
    """`_cycle_geometry` for every cycle: q_path, c_path (C, n) rad -> `_Geometry` batched."""
    return _geometry_jit(robot, q_path, c_path, l, jnp.asarray(bool(linearised)),
                         ray_iters=ray_iters, hlrf_iters=hlrf_iters)


def _geometry_evaluations(cycles, n, ray_iters=6, hlrf_iters=30):
    """Kinematics evaluations of `_geometry` (a value-and-gradient counted as one)."""
    r = min(3, n)
    return cycles * (2 + 2 * r * ray_iters + 2 * hlrf_iters)


@jax.jit
def _form_per_cycle(geo):
    """Two-sided per-cycle FORM from the major-axis design points: log(Phi(-b+) + Phi(-b-))."""
    r = geo.beta.shape[1] // 2
    return jnp.logaddexp(geo.log_form[:, 0], geo.log_form[:, r])


# ============================================================================ mixtures
class _Mixture(NamedTuple):
    """A Gaussian mixture proposal in the per-cycle coordinates, with a defensive component.

    cycle (K,) int: the cycle whose coordinates ``zhat_cycle`` component k lives in.
    mean (K, n), chol (K, n, n), linv (K, n, n) = chol^-1, logdet (K,) = log det Sigma.
    logits (K + 1,): log mixture probabilities, normalised; index 0 is the defensive nominal.
    """

    cycle: Any
    mean: Any
    chol: Any
    linv: Any
    logdet: Any
    logits: Any


def _make_mixture(cycle, mean, chol, logw, log_alpha):
    n = mean.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n), chol.shape)
    linv = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    logw = logw - jax.scipy.special.logsumexp(logw)
    logits = jnp.concatenate([log_alpha[None], jnp.log1p(-jnp.exp(log_alpha)) + logw])
    return _Mixture(cycle, mean, chol, linv, logdet, logits)


def _lead(a, ndim):
    """``a`` with leading unit axes up to ``ndim`` dimensions (explicit broadcasting)."""
    return a.reshape((1,) * (ndim - a.ndim) + a.shape)


def _component_ell(zh, mix):
    """``log N(zhat_k; m_k, Sigma_k) - log phi(zhat_k)`` per component, (..., K); zh (..., K, n)."""
    x = zh - _lead(mix.mean, zh.ndim)
    y = jnp.einsum("kij,...kj->...ki", mix.linv, x)
    return (-0.5 * jnp.sum(y * y, axis=-1) - 0.5 * _lead(mix.logdet, zh.ndim - 1)
            + 0.5 * jnp.sum(zh * zh, axis=-1))


def _log_weights(ell, mix):
    """``log(phi / q)`` from the component log-ratios ell (..., K): (...,)."""
    lead = ell.shape[:-1]
    parts = jnp.concatenate([jnp.broadcast_to(mix.logits[0], lead)[..., None],
                             _lead(mix.logits[1:], ell.ndim) + ell], axis=-1)
    return -jax.scipy.special.logsumexp(parts, axis=-1)


# ============================================================================ white: per-cycle IS
@jax.jit
def _white_mixtures(geo, log_alpha):
    """Per-cycle proposal mixtures (batched `_Mixture`, leading axis C) from the candidates:
    FORM-weighted, with the defensive share exp(log_alpha)."""
    C, Q, _ = geo.means.shape
    cyc = jnp.zeros((C, Q), dtype=jnp.int32)
    return jax.vmap(_make_mixture, in_axes=(0, 0, 0, 0, None))(cyc, geo.means, geo.chol,
                                                               geo.log_form, log_alpha)


@functools.partial(jax.jit, static_argnames=("samples",))
def _white_round(robot, q_path, c_path, l, Jv, mix, ref, key, linearised, *, samples):
    """One round of per-cycle importance sampling: ``samples`` draws per cycle.

    Returns per-cycle sums (C,) of Y = w 1{exact fails} and X = w 1{linearised fails}, scaled
    by ``exp(-ref)`` (ref (C,) the cycle's log FORM) so that no weight underflows:
    (Sy, Syy, Sx, Sxx, Sxy, failures, max Y).
    """
    C, n = q_path.shape
    # One random-bits call for everything (each call is a threefry instance to compile): the
    # extra normal per draw picks the component through its CDF, an exact uniform.
    xi_all = _normals(key, (C, samples, n + 1))
    u = jax.scipy.special.ndtr(xi_all[..., n])
    xi_all = xi_all[..., :n]

    def one(q, c, Jk, mix, ref_k, uk, xi):
        comp = _choose(uk, mix.logits)
        idx = jnp.maximum(comp - 1, 0)
        moved = mix.mean[idx] + jnp.einsum("sij,sj->si", mix.chol[idx], xi)
        zh = jnp.where((comp > 0)[:, None] & (c > 0)[None, :], moved, xi)
        K = mix.mean.shape[0]
        zk = jnp.broadcast_to(zh[:, None, :], (samples, K, n))
        logw = _log_weights(_component_ell(zk, mix), mix) - ref_k
        lin = _norm(jnp.einsum("ij,sj->si", Jk * c[None, :], zh))
        # Traced flag (one program for both readings); the exact error is cheap beside the
        # mixture density.
        ex = jnp.where(linearised, lin,
                       max_position_error(robot, q[None], c[None], zh[:, None, :], "white"))
        w = jnp.exp(logw)
        y = jnp.where(ex >= l, w, 0.0)
        x = jnp.where(lin >= l, w, 0.0)
        return (jnp.sum(y), jnp.sum(y * y), jnp.sum(x), jnp.sum(x * x), jnp.sum(x * y),
                jnp.sum(ex >= l), jnp.max(y))

    return jax.vmap(one)(q_path, c_path, Jv, mix, ref, u, xi_all)


_LOG_TINY = math.log(np.finfo(np.float64).tiny)


def _white_is(robot, q, s, l, key, *, linearised, samples, target_cov, max_evaluations,
              defensive, confidence, max_cov, min_ess, t0):
    C, n = q.shape
    geo = _geometry(robot, q, s, l, linearised=linearised)
    ref = _form_per_cycle(geo)
    log_alpha = jnp.log(jnp.asarray(defensive, dtype=jnp.float64))
    mix = _white_mixtures(geo, log_alpha)
    sums = np.zeros((7, C))
    N = 0
    evals = _geometry_evaluations(C, n)
    rounds = 0
    cv = not linearised
    # p_lin / exp(ref) in logs: a cycle's FORM can be far below exp(-709), where exp(-ref)
    # overflows (and a p_lin of 0 then gave 0 * inf = nan).
    with np.errstate(divide="ignore"):
        p_lin_scaled = np.exp(np.log(np.asarray(geo.p_lin, dtype=np.float64)) - np.asarray(ref))
    refn = np.asarray(ref)
    while True:
        key, sub = jax.random.split(key)
        out = _white_round(robot, q, s, l, geo.Jv, mix, ref, sub, jnp.asarray(bool(linearised)),
                           samples=samples)
        out = [np.asarray(o, dtype=np.float64) for o in out]
        sums[:6] += np.stack(out[:6])
        sums[6] = np.maximum(sums[6], out[6])
        N += samples
        rounds += 1
        evals += C * samples
        est = _white_combine(sums, N, p_lin_scaled, refn, cv)
        if est["cov"] <= target_cov or evals + C * samples > max_evaluations:
            break
        if est["p_f"] == 0.0 and np.max(refn) < _LOG_TINY - 50.0:
            # Every cycle's estimate is its scaled mean (order 1) times exp(FORM's log), here
            # below e^-50 of the smallest float: no number of draws lifts it off 0, so the
            # estimate is the underflow it is (reported as a bound) without the whole budget.
            break
    z = _z_value(confidence)
    p, se = est["p_f"], est["se"]
    dominant = est["p_t"] >= 0.01 * max(np.max(est["p_t"]), 1e-300)
    ess_min = float(np.min(np.where(dominant, est["ess"], np.inf))) if p > 0 else 0.0
    # With the control variate the linearised part of every cycle is exact (quadrature) and
    # only the exact-minus-linearised shell is sampled, so a low raw ESS does not make the
    # estimate unreliable; it must still have seen failures in every cycle that matters.
    trust = bool(p > 0 and est["cov"] <= max_cov and ess_min >= (min(5.0, min_ess) if cv
                                                                 else min_ess))
    info = {"samples_per_cycle": N, "rounds": rounds, "cycle_p_f": est["p_t"],
            "cycle_std_error": est["se_t"], "cycle_ess": est["ess"], "ess_min": ess_min,
            "failures": int(sums[5].sum()), "control_variate": cv,
            "linearised_p_f": float(-np.expm1(np.sum(np.log1p(-np.asarray(geo.p_lin))))),
            "path_evaluations": None, "design_residual_max": float(np.max(
                np.asarray(geo.residual)[:, [0, geo.beta.shape[1] // 2]]))}
    lfp = _form_per_cycle(geo)
    p_form = float(-np.expm1(np.sum(np.log1p(-np.exp(np.asarray(lfp))))))
    return FailureEstimate(p, max(p - z * se, 0.0), min(p + z * se, 1.0), "is", int(evals),
                           "cov", est["cov"], trust, se, "white", l, bool(linearised), p_form,
                           float(np.min(geo.beta)), time.perf_counter() - t0, info)


def _white_combine(sums, N, p_lin_scaled, ref, cv):
    """Per-cycle estimates (with the linearised control variate when ``cv``) and the path
    ``P_f`` with its delta-method standard error, from accumulated scaled sums."""
    Sy, Syy, Sx, Sxx, Sxy = sums[:5]
    ybar, xbar = Sy / N, Sx / N
    Syy_c = np.maximum(Syy - N * ybar * ybar, 0.0)
    if cv:
        Sxx_c = np.maximum(Sxx - N * xbar * xbar, 0.0)
        Sxy_c = Sxy - N * xbar * ybar
        beta_cv = np.where(Sxx_c > 0, Sxy_c / np.where(Sxx_c > 0, Sxx_c, 1.0), 0.0)
        p_sc = ybar - beta_cv * (xbar - p_lin_scaled)
        resid = np.maximum(Syy_c - 2.0 * beta_cv * Sxy_c + beta_cv ** 2 * Sxx_c, 0.0)
    else:
        p_sc, resid = ybar, Syy_c
    var_sc = resid / max(N - 1, 1) / N
    if cv:
        # The shell where exact and linearised kinematics disagree can be too thin for any
        # draw to land in it, and then the residual variance is exactly 0. A difference carried
        # by fewer than ~3 of N draws is invisible at 95 % (rule of three), so the interval keeps
        # that resolution: a relative standard error of at least 1.5 / N per cycle.
        var_sc = var_sc + (1.5 / N * np.abs(p_sc)) ** 2
    scale = np.exp(ref)
    p_t = np.clip(p_sc * scale, 0.0, 1.0)
    se_t = np.sqrt(var_sc) * scale
    log_r = np.sum(np.log1p(-np.minimum(p_t, 1.0 - 1e-16)))
    p_f = float(-np.expm1(log_r))
    grad = np.exp(log_r) / (1.0 - np.minimum(p_t, 1.0 - 1e-16))  # dP_f / dp_t
    se = float(np.sqrt(np.sum((grad * se_t) ** 2)))
    ess = np.where(Syy > 0, Sy * Sy / np.where(Syy > 0, Syy, 1.0), 0.0)
    cov = se / p_f if p_f > 0 else math.inf
    return {"p_f": p_f, "se": se, "cov": cov, "p_t": p_t, "se_t": se_t, "ess": ess}


# ============================================================================ path-level IS / CE
def _path_zshape(sampling, C, n):
    return (n,) if sampling == "systematic" else (C, n)


def _project(z, mix, s, c_path, sampling):
    """``zhat`` of draws z (N, *zshape) in every component's cycle coordinates: (N, K, n)."""
    ck = c_path[mix.cycle]  # (K, n)
    if sampling == "systematic":
        return jnp.where((ck > 0)[None], z[:, None, :], 0.0)
    e = jnp.cumsum(s[None] * z, axis=1)[:, mix.cycle, :]  # (N, K, n)
    return jnp.where((ck > 0)[None], e / jnp.where(ck > 0, ck, 1.0)[None], 0.0)


def _lift(a, k, s, c_path, sampling):
    """``P_k^T a``: an (N, n) set of cycle-k coordinate vectors into the draw space (N, *zshape).
    k (N,) int: each row's component cycle."""
    ck = c_path[k]  # (N, n)
    if sampling == "systematic":
        return jnp.where(ck > 0, a, 0.0)
    # Random walk: increment i <= k gets s_i a / c_k, so the walk reaches e_k = c_k a.
    coef = jnp.where(ck > 0, a / jnp.where(ck > 0, ck, 1.0), 0.0)
    C = s.shape[0]
    upto = (jnp.arange(C)[None, :] <= k[:, None]).astype(s.dtype)  # (N, C)
    return upto[:, :, None] * s[None] * coef[:, None, :]


def _sample_path(key, mix, s, c_path, sampling, samples):
    """Draws (samples, *zshape) from the mixture, in the full standard-normal space.

    Component k moves only the cycle-k coordinates: ``z = xi + P_k^T (m_k + (L_k - I) P_k xi)``,
    which leaves the orthogonal complement standard normal.
    """
    C, n = s.shape
    zshape = _path_zshape(sampling, C, n)
    size = math.prod(zshape)
    # One random-bits call (see `_white_round`): the last normal of each row picks the component.
    raw = _normals(key, (samples, size + 1))
    comp = _choose(jax.scipy.special.ndtr(raw[:, size]), mix.logits)
    xi = raw[:, :size].reshape((samples,) + zshape)
    idx = jnp.maximum(comp - 1, 0)
    cyc = mix.cycle[idx]  # (S,)
    ck = c_path[cyc]
    if sampling == "systematic":
        eta = jnp.where(ck > 0, xi, 0.0)
    else:
        e = jnp.cumsum(s[None] * xi, axis=1)
        ek = jnp.take_along_axis(e, cyc[:, None, None], axis=1)[:, 0, :]
        eta = jnp.where(ck > 0, ek / jnp.where(ck > 0, ck, 1.0), 0.0)
    a = mix.mean[idx] + jnp.einsum("sij,sj->si", mix.chol[idx], eta) - eta
    a = jnp.where((comp > 0)[:, None] & (ck > 0), a, 0.0)
    return xi + _lift(a, cyc, s, c_path, sampling)


@functools.partial(jax.jit, static_argnames=("samples", "sampling", "linearised"))
def _path_round(robot, q_path, s, c_path, mix, key, *, samples, sampling, linearised):
    """Draws from the mixture, their path maxima Y (S,) m, log weights (S,) and the
    per-component coordinates and log-ratios (for the cross-entropy update)."""
    z = _sample_path(key, mix, s, c_path, sampling, samples)
    Y = max_position_error(robot, q_path, s, z, sampling, linearised)
    zh = _project(z, mix, s, c_path, sampling)
    ell = _component_ell(zh, mix)
    return Y, _log_weights(ell, mix), zh, ell


@jax.jit
def _ce_step(mix, Y, logw, zh, ell, level, shrink, log_alpha):
    """`_ce_update` and the refitted `_Mixture`, in one program."""
    mean, chol, lw = _ce_update(mix, Y, logw, zh, ell, level, shrink)
    return _make_mixture(mix.cycle, mean, chol, lw, log_alpha)


def _ce_update(mix, Y, logw, zh, ell, level, shrink):
    """One cross-entropy (weighted EM) update of the mixture from draws whose path maxima
    reach ``level``: weights ``w 1{Y >= level}``, responsibilities from ell.

    Every component's update is shrunk toward its old value by its effective sample size
    (``n_eff / (n_eff + shrink)``), and covariances are held >= I: a proposal narrower than the
    nominal density in some direction would give unbounded weights in that direction's tail.
    """
    K, n = mix.mean.shape
    lw = jnp.where(Y >= level, logw, -jnp.inf)
    top = jnp.max(lw)
    W = jnp.exp(lw - jnp.where(jnp.isfinite(top), top, 0.0))  # (S,); all 0 if none reach level
    lr = mix.logits[1:][None, :] + ell
    resp = jnp.exp(lr - jax.scipy.special.logsumexp(lr, axis=-1, keepdims=True))  # (S, K)
    Wk = W[:, None] * resp
    tot = jnp.sum(Wk, axis=0)
    neff = tot ** 2 / jnp.maximum(jnp.sum(Wk * Wk, axis=0), 1e-300)
    lam = neff / (neff + shrink)
    mean_new = jnp.einsum("sk,skn->kn", Wk, zh) / jnp.maximum(tot, 1e-300)[:, None]
    d = zh - mean_new[None]
    cov_new = jnp.einsum("sk,ski,skj->kij", Wk, d, d) / jnp.maximum(tot, 1e-300)[:, None, None]
    cov_old = jnp.einsum("kij,klj->kil", mix.chol, mix.chol)
    mean = lam[:, None] * mean_new + (1.0 - lam[:, None]) * mix.mean
    cov = lam[:, None, None] * cov_new + (1.0 - lam[:, None, None]) * cov_old
    cov = 0.5 * (cov + jnp.swapaxes(cov, 1, 2))
    ev, V = jnp.linalg.eigh(cov)
    ev = jnp.clip(ev, 1.0, 1e6)
    cov = jnp.einsum("kij,kj,klj->kil", V, ev, V)
    # Coordinates a component does not move (zero std) have zero weighted spread: the floor
    # puts them back to the nominal unit variance.
    chol = jnp.linalg.cholesky(cov)
    ok = (tot > 0) & jnp.all(jnp.isfinite(chol), axis=(1, 2)) & jnp.all(jnp.isfinite(mean), axis=1)
    mean = jnp.where(ok[:, None], mean, mix.mean)
    chol = jnp.where(ok[:, None, None], chol, mix.chol)
    logw_old = mix.logits[1:]
    gtot = jnp.sum(W)
    gneff = gtot ** 2 / jnp.maximum(jnp.sum(W * W), 1e-300)
    glam = gneff / (gneff + shrink)
    w_new = tot / jnp.maximum(gtot, 1e-300)
    w_old = jnp.exp(logw_old - jax.scipy.special.logsumexp(logw_old))
    w = glam * w_new + (1.0 - glam) * w_old
    return mean, chol, jnp.log(jnp.maximum(w, 1e-300))


def _select_components(geo, c_path, shared, components, radius=1.0, window=40.0):
    """Up to ``components`` distinct candidates (cycle, side, axis), greedily by FORM weight.

    A candidate within ``radius`` (standard-normal units, in the full space) of a picked one is
    covered by it and adds its FORM mass to the pick's weight: on a smooth path neighbouring
    cycles share nearly the same design point, and one component per cluster covers them all.
    Candidates more than ``window`` below the best log FORM weight (e^-40) are ignored.
    shared: traced bool, True when all cycles share one draw (systematic), False for random
    walks, whose cycle-k coordinates are lifted: ``<lift_k(a), lift_j(b)> = sum_n a_n b_n
    min(c_kn, c_jn) / max(c_kn, c_jn)`` (the walks share their first min(k, j) increments).
    Returns (cycle (K,), candidate index (K,), log weight (K,) with -inf for unused slots).
    """
    C, Q, n = geo.means.shape
    m = geo.means.reshape(C * Q, n)
    lf = geo.log_form.reshape(C * Q)
    cyc = jnp.repeat(jnp.arange(C), Q)
    cc = c_path[cyc]  # (CQ, n)
    lf = jnp.where(lf >= jnp.max(lf) - window, lf, -jnp.inf)

    def dist2(i):
        lo = jnp.minimum(cc, cc[i][None])
        hi = jnp.maximum(cc, cc[i][None])
        ratio = jnp.where(shared, 1.0, jnp.where(hi > 0, lo / jnp.where(hi > 0, hi, 1.0), 0.0))
        inner = jnp.sum(m * m[i][None] * ratio, axis=-1)
        return jnp.sum(m * m, axis=-1) + jnp.sum(m[i] * m[i]) - 2.0 * inner

    def body(carry, _):
        covered = carry
        score = jnp.where(covered, -jnp.inf, lf)
        i = jnp.argmax(score)
        valid = jnp.isfinite(score[i])
        newly = (~covered) & (dist2(i) < radius * radius) & jnp.isfinite(lf)
        newly = newly.at[i].set(valid)
        w = jax.scipy.special.logsumexp(jnp.where(newly, lf, -jnp.inf))
        covered = covered | newly
        return covered, (i, jnp.where(valid, w, -jnp.inf))

    _, (idx, logw) = jax.lax.scan(body, ~jnp.isfinite(lf), None, length=components)
    return cyc[idx], idx, logw


@functools.partial(jax.jit, static_argnames=("components",))
def _path_mixture(geo, c_path, log_alpha, shared, *, components):
    """The initial path-level proposal: the selected candidates, FORM-cluster weighted."""
    C, Q, n = geo.means.shape
    cyc, idx, logw = _select_components(geo, c_path, shared, components)
    mean = geo.means.reshape(C * Q, n)[idx]
    chol = geo.chol.reshape(C * Q, n, n)[idx]
    logw = jnp.where(jnp.isfinite(logw), logw, -1e30)
    return _make_mixture(cyc, mean, chol, logw, log_alpha)


def _path_is(robot, q, s, l, key, *, sampling, linearised, components, ce_iterations,
             ce_samples, samples, target_cov, max_evaluations, defensive, confidence, max_cov,
             min_ess, ce_quantile, shrink, t0):
    C, n = q.shape
    c_path = effective_std(s, sampling)
    geo = _geometry(robot, q, c_path, l, linearised=linearised)
    log_alpha = jnp.log(jnp.asarray(defensive, dtype=jnp.float64))
    mix = _path_mixture(geo, c_path, log_alpha, jnp.asarray(sampling == "systematic"),
                        components=components)
    evals = _geometry_evaluations(C, n)
    path_evals = 0
    levels = []
    for _ in range(ce_iterations):
        key, sub = jax.random.split(key)
        Y, logw, zh, ell = _path_round(robot, q, s, c_path, mix, sub, samples=ce_samples,
                                       sampling=sampling, linearised=linearised)
        path_evals += ce_samples
        Yn = np.asarray(Y)
        # Multilevel CE: when too few draws fail, fit to the top ce_quantile instead.
        level = min(l, float(np.quantile(Yn, 1.0 - ce_quantile)))
        levels.append(level)
        mix = _ce_step(mix, Y, logw, zh, ell, level, shrink, log_alpha)
    # Estimation stage: fresh draws from the fitted proposal, in fixed-size chunks, scaled by
    # the FORM weight so that e^-75 weights neither underflow nor lose digits.
    ref = float(np.max(np.asarray(geo.log_form)))
    S1 = S2 = 0.0
    wmax = 0.0
    N = 0
    nfail = 0
    while True:
        key, sub = jax.random.split(key)
        Y, logw, _, _ = _path_round(robot, q, s, c_path, mix, sub, samples=samples,
                                    sampling=sampling, linearised=linearised)
        fail = np.asarray(Y) >= l
        w = np.where(fail, np.exp(np.asarray(logw) - ref), 0.0)
        S1 += float(w.sum())
        S2 += float((w * w).sum())
        wmax = max(wmax, float(w.max()))
        N += samples
        nfail += int(fail.sum())
        path_evals += samples
        mean_w = S1 / N
        var = max(S2 / N - mean_w * mean_w, 0.0) * N / max(N - 1, 1)
        se_sc = math.sqrt(var / N)
        cov = se_sc / mean_w if mean_w > 0 else math.inf
        if cov <= target_cov or (path_evals + samples) * C + evals > max_evaluations:
            break
    evals += path_evals * C
    p_raw = mean_w * math.exp(ref)
    p = min(p_raw, 1.0)  # unbiased IS can exceed 1 when the event is not rare
    se = se_sc * math.exp(ref)
    ess = S1 * S1 / S2 if S2 > 0 else 0.0
    share = wmax / S1 if S1 > 0 else 1.0
    trust = bool(p > 0 and cov <= max_cov and ess >= min_ess and share <= 0.1)
    z = _z_value(confidence)
    lfp = _form_per_cycle(geo)
    dp = np.argmax(np.asarray(lfp))
    info = {"ess": ess, "max_weight_share": share, "failures": nfail, "estimation_draws": N,
            "p_raw": p_raw,
            "path_evaluations": path_evals, "ce_levels": levels,
            "components": int(np.sum(np.asarray(mix.logits[1:]) > -600)),
            "component_cycles": np.asarray(mix.cycle), "mixture_logits": np.asarray(mix.logits)}
    return FailureEstimate(p, max(p - z * se, 0.0), min(p + z * se, 1.0), "is", int(evals),
                           "cov", cov, trust, se, sampling, l, bool(linearised),
                           float(np.exp(np.asarray(lfp)[dp])),
                           float(np.min(np.asarray(geo.beta))), time.perf_counter() - t0, info)


# ============================================================================ subset simulation
@functools.partial(jax.jit, static_argnames=("sampling", "linearised"))
def _model(robot, q_path, s, z, *, sampling, linearised):
    return max_position_error(robot, q_path, s, z, sampling, linearised)


@functools.partial(jax.jit, static_argnames=("steps", "sampling", "linearised"))
def _ss_level(robot, q_path, s, seeds, seedY, level, log_lam, key, *, steps, sampling,
              linearised, target=0.44):
    """Grow ``steps - 1`` conditional-sampling states from each seed, all chains in lockstep.

    Candidate ``z' = rho z + sigma xi`` per coordinate with ``sigma = min(1, lam * sd)``
    (``sd`` the seeds' spread per coordinate, as in aCS), accepted iff its path maximum stays
    ``>= level``. The AR(1) move preserves the standard normal, so the accept rule alone keeps
    the conditional law invariant. ``lam`` adapts after every step toward ``target`` acceptance.
    Returns states (Nc, steps, *zshape), maxima (Nc, steps), mean acceptance, final log lam.
    """
    sd = jnp.std(seeds, axis=0)
    sd = jnp.where(sd > 0, sd, 1.0)

    def step(carry, inp):
        z, Y, log_lam = carry
        t, k = inp
        sigma = jnp.minimum(1.0, jnp.exp(log_lam) * sd)
        rho = jnp.sqrt(1.0 - sigma * sigma)
        cand = rho[None] * z + sigma[None] * _normals(k, z.shape)
        Yc = max_position_error(robot, q_path, s, cand, sampling, linearised)
        acc = Yc >= level
        accb = acc.reshape(acc.shape + (1,) * (z.ndim - 1))
        z = jnp.where(accb, cand, z)
        Y = jnp.where(acc, Yc, Y)
        rate = jnp.mean(acc)
        log_lam = log_lam + (rate - target) / jnp.sqrt(t)
        return (z, Y, log_lam), (z, Y, rate)

    keys = jax.random.split(key, steps - 1)
    ts = jnp.arange(1, steps, dtype=jnp.float64)
    (_, _, log_lam), (zs, Ys, rates) = jax.lax.scan(step, (seeds, seedY, log_lam), (ts, keys))
    zs = jnp.concatenate([seeds[None], zs], axis=0)
    Ys = jnp.concatenate([seedY[None], Ys], axis=0)
    return jnp.swapaxes(zs, 0, 1), jnp.swapaxes(Ys, 0, 1), jnp.mean(rates), log_lam


def _chain_gamma(I):
    """Au-Beck correlation factor ``gamma`` of indicator chains I (Nc, Ns)."""
    Nc, Ns = I.shape
    p = I.mean()
    R0 = p * (1.0 - p)
    if R0 <= 0 or Ns < 2:
        return 0.0
    gamma = 0.0
    for k in range(1, Ns):
        Rk = float(np.mean(I[:, :Ns - k] * I[:, k:])) - p * p
        gamma += 2.0 * (1.0 - k / Ns) * Rk / R0
    return max(gamma, 0.0)


def _subset(robot, q, s, l, key, *, sampling, linearised, level_samples, p0, max_levels,
            confidence, max_cov):
    C, n = q.shape
    Nc = int(round(p0 * level_samples))
    Ns = level_samples // Nc
    N = Nc * Ns
    zshape = _path_zshape(sampling, C, n)
    key, sub = jax.random.split(key)
    z = _normals(sub, (N,) + zshape)
    Y = np.asarray(_model(robot, q, s, z, sampling=sampling, linearised=linearised))
    path_evals = N
    deltas2, thresholds, rates = [], [], []
    chains = None  # (Nc, Ns) maxima of the current level's chains (None at level 0)
    log_p = 0.0
    log_lam = jnp.asarray(0.0, dtype=jnp.float64)  # strongly typed: one compile for all levels
    reached = False
    for j in range(max_levels):
        nF = int(np.sum(Y >= l))
        if nF >= Nc:
            reached = True
            break
        order = np.argsort(-Y)
        b = 0.5 * (Y[order[Nc - 1]] + Y[order[Nc]])
        thresholds.append(float(b))
        I = (Y >= b).astype(np.float64)
        pj = I.mean()
        gamma = 0.0 if chains is None else _chain_gamma(I.reshape(Nc, Ns))
        deltas2.append((1.0 - pj) / (N * pj) * (1.0 + gamma))
        log_p += math.log(pj)
        seeds = jnp.asarray(np.asarray(z)[order[:Nc]])
        seedY = jnp.asarray(Y[order[:Nc]])
        key, sub = jax.random.split(key)
        zs, Ys, rate, log_lam = _ss_level(robot, q, s, seeds, seedY, b, log_lam, sub,
                                          steps=Ns, sampling=sampling, linearised=linearised)
        rates.append(float(rate))
        path_evals += Nc * (Ns - 1)
        z = zs.reshape((N,) + zshape)
        Y = np.asarray(Ys).reshape(N)
        chains = Ys
    nF = int(np.sum(Y >= l))
    reached = reached or nF >= Nc
    pm = nF / N
    if pm > 0:
        gamma = 0.0 if chains is None else _chain_gamma((Y >= l).astype(np.float64).reshape(Nc, Ns))
        deltas2.append((1.0 - pm) / (N * pm) * (1.0 + gamma))
        p = math.exp(log_p) * pm
    else:
        deltas2.append(math.inf)
        p = 0.0
    delta = math.sqrt(sum(deltas2))
    delta_upper = sum(math.sqrt(d) for d in deltas2)
    zc = _z_value(confidence)
    if p > 0 and math.isfinite(delta):
        # The interval uses the fully correlated bound sum_j delta_j, not the Au-Beck
        # sqrt(sum_j delta_j^2): the level estimates share seeds (positively correlated), and
        # at many levels the chains can lose a failure mode (a side, a stretch of the path),
        # a bias Au-Beck does not see (the trust flag, not the interval, guards the worst of
        # it). Log-normal: P_f is a product of level estimates.
        sl = math.sqrt(math.log1p(delta_upper * delta_upper))
        lo, hi = p * math.exp(-zc * sl), min(p * math.exp(zc * sl), 1.0)
    else:
        # No failure at the last level reached: P_f <= P(Y >= last level), estimated.
        lo, hi = 0.0, math.exp(log_p)
    stuck = bool(rates) and min(rates) < 0.05
    trust = bool(reached and p > 0 and delta <= max_cov and not stuck)
    info = {"levels": len(thresholds), "thresholds": thresholds, "acceptance": rates,
            "level_cov": [math.sqrt(d) for d in deltas2], "cov_upper": delta_upper,
            "reached": reached, "final_failures": nF, "samples_per_level": N,
            "path_evaluations": path_evals}
    return FailureEstimate(p, lo, hi, "subset", int(path_evals * C), "cov", delta, trust,
                           p * delta if math.isfinite(delta) else math.inf, sampling, l,
                           bool(linearised), info=info)


# ============================================================================ design point / FORM
def _design(robot, q, s, l, sampling, linearised):
    c_path = effective_std(s, sampling)
    geo = _geometry(robot, q, c_path, l, linearised=linearised)
    return c_path, geo


def design_point(robot: Arm, q_path, joint_std, threshold_m, *, sampling: str = "white",
                 linearised: bool = False) -> DesignPoint:
    """The most likely failing draw ``z* = argmin |z| s.t. max_k |err_k(z)| >= threshold_m``.

    robot: an arm (`Arm`); q_path, joint_std (cycles, n) rad; threshold_m in m. Per cycle the
    problem lives in the n-dimensional coordinates ``zhat_k`` (module docstring) and is solved
    from the linearised major-axis point by a root along the ray and 30 HL-RF iterations
    with ``jax.grad`` (exact kinematics unless ``linearised``); the path's design point is the
    nearest over cycles and both signs. Returns a `DesignPoint`.
    """
    q, s, l = _check_inputs(robot, q_path, joint_std, threshold_m, sampling)
    robot = _float64_arm(robot)
    C, n = q.shape
    c_path, geo = _design(robot, q, s, l, sampling, linearised)
    beta = np.asarray(geo.beta)
    r = beta.shape[1] // 2
    major = beta[:, [0, r]]
    flat = int(np.argmin(major))
    k, side = divmod(flat, 2)
    zc = np.asarray(geo.means)[k, 0 if side == 0 else r]
    b = float(major[k, side])
    ck = np.asarray(c_path)[k]
    if sampling == "systematic":
        z = zc.copy()
    elif sampling == "white":
        z = np.zeros((C, n))
        z[k] = zc
    else:
        sn = np.asarray(s)
        coef = np.where(ck > 0, zc / np.where(ck > 0, ck, 1.0), 0.0)
        z = (np.arange(C)[:, None] <= k) * sn * coef[None, :]
    lfp = np.asarray(_form_per_cycle(geo))
    p_form = _path_form(lfp, sampling)
    res = float(np.asarray(geo.residual)[k, 0 if side == 0 else r])
    return DesignPoint(b, k, z, zc, ck * zc, zc * zc / max(b * b, 1e-300), p_form,
                       np.min(major, axis=1), np.exp(lfp), res, bool(res < 1e-6))


def _path_form(log_form_cycle, sampling):
    """Path FORM from per-cycle two-sided FORM: white cycles are independent (product); for
    systematic and random-walk errors the cycles share their draws, and the path FORM is that of
    the governing cycle (a lower estimate: other cycles can only add failure mass)."""
    if sampling == "white":
        return float(-np.expm1(np.sum(np.log1p(-np.minimum(np.exp(log_form_cycle), 1.0 - 1e-16)))))
    return float(np.exp(np.max(log_form_cycle)))


def form_estimate(robot: Arm, q_path, joint_std, threshold_m, *, sampling: str = "white",
                  linearised: bool = False) -> FailureEstimate:
    """FORM: ``Phi(-beta_+) + Phi(-beta_-)`` per cycle at its two design points, combined over
    cycles as in `_path_form`. Exact for one joint error (a 1-D limit state); no interval
    (``ci_low, ci_high = 0, 1``: it states nothing) and ``trustworthy=False``: FORM carries no
    error estimate."""
    t0 = time.perf_counter()
    q, s, l = _check_inputs(robot, q_path, joint_std, threshold_m, sampling)
    robot = _float64_arm(robot)
    C, n = q.shape
    _, geo = _design(robot, q, s, l, sampling, linearised)
    p = _path_form(np.asarray(_form_per_cycle(geo)), sampling)
    beta = float(np.min(np.asarray(geo.beta)))
    p = p + 0.0  # -expm1(0) is -0.0
    return FailureEstimate(p, 0.0, 1.0, "form", _geometry_evaluations(C, n), "beta",
                           beta, False, math.nan, sampling, l, bool(linearised), p, beta,
                           time.perf_counter() - t0, {})


# ============================================================================ entry point
class Problem(NamedTuple):
    """What every method estimates: ``P(max_k |err_k| >= l)`` for the validated path ``q``
    (cycles, n) rad, std ``s`` (cycles, n) rad and threshold ``l`` m, under ``sampling``,
    linearised or not, with its interval at ``confidence``."""

    robot: Any
    q: Any
    s: Any
    l: float
    sampling: str
    linearised: bool
    confidence: float


class Method(Protocol):
    """A rare-event method: a frozen settings object with a ``name`` and one entry point,
    ``estimate(problem, key) -> FailureEstimate`` (optax's `GradientTransformation` and
    blackjax's ``init/step`` are the models: settings in the object, the work in a function)."""

    name: str

    def estimate(self, problem: Problem, key) -> FailureEstimate: ...


def _settings(cls):
    """A frozen dataclass whose fields are checked on construction (numbers in range)."""
    return dataclasses.dataclass(frozen=True)(cls)


@_settings
class Quadrature:
    """Exact for white errors with linearised kinematics (`gaussian_ball.path_failure`)."""

    name = "quadrature"

    def estimate(self, problem: Problem, key) -> FailureEstimate:
        robot, q, s, l = problem.robot, problem.q, problem.s, problem.l
        if problem.sampling != "white" or not problem.linearised:
            raise ValueError("method='quadrature' is exact only for sampling='white' with "
                             "linearised=True")
        C = q.shape[0]
        t0 = time.perf_counter()
        p = float(_white_linearised_jit(robot, q, s, l))
        beta_k = np.asarray(_linear_beta(robot, q, s, l))
        p_form = _path_form(np.log(2.0) + np.asarray(jax.scipy.special.log_ndtr(-beta_k)),
                            "white")
        # The quadrature's own error (gaussian_ball): ~1e-14 relative for full-rank
        # covariances, up to a few 1e-6 for an exactly singular one (a planar arm, a zero
        # std) at large exceedance; the stated band follows the worst cycle's conditioning.
        ev = np.linalg.eigvalsh(np.asarray(_cycle_covariances_jit(robot, q, s)))
        singular = bool(np.any(ev[:, 0] <= 1e-10 * np.maximum(ev[:, -1], 1e-300)))
        rel = 1e-5 if singular else 1e-12
        return FailureEstimate(p, p * (1 - rel), min(p * (1 + rel), 1.0), "quadrature", C,
                               "cov", rel, True, rel * p, "white", l, True, p_form,
                               float(np.min(beta_k)), time.perf_counter() - t0,
                               {"singular_covariance": singular})


@_settings
class Form:
    """FORM at the design points (`form_estimate`): no interval, never trustworthy."""

    name = "form"

    def estimate(self, problem: Problem, key) -> FailureEstimate:
        return form_estimate(problem.robot, problem.q, problem.s, problem.l,
                             sampling=problem.sampling, linearised=problem.linearised)


@_settings
class ImportanceSampling:
    """Importance sampling from a design-point mixture (module docstring).

    samples: draws per chunk (per cycle for white; None: 256 white, 1000 path-level).
    defensive: the nominal density's share of the mixture. components: path-level mixture size.
    ce_iterations, ce_samples, ce_quantile, shrink: the cross-entropy refinement (path level).
    target_cov, max_evaluations: stop once the estimated CoV is below target_cov, or before
    max_evaluations kinematics evaluations. max_cov, min_ess: trust thresholds.
    """

    samples: int | None = None
    defensive: float = 0.05
    components: int = 24
    ce_iterations: int = 2
    ce_samples: int = 1000
    ce_quantile: float = 0.1
    shrink: float = 20.0
    target_cov: float = 0.1
    max_evaluations: int = 20_000_000
    max_cov: float = 0.3
    min_ess: float = 30.0
    name = "is"

    def __post_init__(self):
        if self.samples is not None:
            integer("samples", self.samples, low=1)
        probability("defensive", self.defensive)
        integer("components", self.components, low=1)
        integer("ce_iterations", self.ce_iterations, low=0)
        integer("ce_samples", self.ce_samples, low=2)
        probability("ce_quantile", self.ce_quantile)
        number("shrink", self.shrink, low=0.0, low_open=True)
        _check_stopping(self)

    def estimate(self, problem: Problem, key) -> FailureEstimate:
        robot, q, s, l = problem.robot, problem.q, problem.s, problem.l
        C, n = q.shape
        t0 = time.perf_counter()
        common = dict(target_cov=self.target_cov, max_evaluations=self.max_evaluations,
                      defensive=self.defensive, confidence=problem.confidence,
                      max_cov=self.max_cov, min_ess=self.min_ess, t0=t0)
        if problem.sampling == "white":
            return _white_is(robot, q, s, l, key, linearised=problem.linearised,
                             samples=self.samples or 256, **common)
        return _path_is(robot, q, s, l, key, sampling=problem.sampling,
                        linearised=problem.linearised,
                        components=min(self.components, 2 * min(3, n) * C),
                        ce_iterations=self.ce_iterations, ce_samples=self.ce_samples,
                        samples=self.samples or 1000, ce_quantile=self.ce_quantile,
                        shrink=self.shrink, **common)


@_settings
class SubsetSimulation:
    """Subset simulation with adaptive conditional sampling (module docstring).

    level_samples: draws per level; p0: the level probability; max_levels: levels at most;
    max_cov: the trust threshold on the estimated CoV.
    """

    level_samples: int = 1000
    p0: float = 0.1
    max_levels: int = 60
    max_cov: float = 0.3
    name = "subset"

    def __post_init__(self):
        integer("max_levels", self.max_levels, low=1)
        number("p0", self.p0, low=0.0, high=0.5, low_open=True)
        integer("level_samples", self.level_samples, low=2)
        if int(round(self.p0 * self.level_samples)) < 1:
            raise ValueError(f"level_samples: p0 * level_samples must be >= 1 seed, got "
                             f"{self.p0} * {self.level_samples}")
        number("max_cov", self.max_cov, low=0.0, low_open=True)

    def estimate(self, problem: Problem, key) -> FailureEstimate:
        t0 = time.perf_counter()
        fe = form_estimate(problem.robot, problem.q, problem.s, problem.l,
                           sampling=problem.sampling, linearised=problem.linearised)
        est = _subset(problem.robot, problem.q, problem.s, problem.l, key,
                      sampling=problem.sampling, linearised=problem.linearised,
                      level_samples=self.level_samples, p0=self.p0, max_levels=self.max_levels,
                      confidence=problem.confidence, max_cov=self.max_cov)
        return est._replace(p_form=fe.p_f, beta=fe.beta, wall_s=time.perf_counter() - t0)


@_settings
class PlainMonteCarlo:
    """Plain Monte Carlo (`reliability.monte_carlo`) with its Clopper-Pearson interval.

    runs: None for enough runs to reach target_cov at the FORM estimate (at most
    max_evaluations / cycles).
    """

    runs: int | None = None
    target_cov: float = 0.1
    max_evaluations: int = 20_000_000
    name = "mc"

    def __post_init__(self):
        if self.runs is not None:
            integer("runs", self.runs, low=1)
        _check_stopping(self)

    def estimate(self, problem: Problem, key) -> FailureEstimate:
        t0 = time.perf_counter()
        fe = form_estimate(problem.robot, problem.q, problem.s, problem.l,
                           sampling=problem.sampling, linearised=problem.linearised)
        est = _mc(problem.robot, problem.q, problem.s, problem.l, key,
                  sampling=problem.sampling, linearised=problem.linearised, runs=self.runs,
                  target_cov=self.target_cov, max_evaluations=self.max_evaluations,
                  confidence=problem.confidence, p_form=fe.p_f)
        return est._replace(p_form=fe.p_f, beta=fe.beta, wall_s=time.perf_counter() - t0)


def _check_stopping(settings):
    number("target_cov", settings.target_cov, low=0.0, low_open=True)
    integer("max_evaluations", settings.max_evaluations, low=1)
    for name in ("max_cov", "min_ess"):
        if hasattr(settings, name):
            number(name, getattr(settings, name), low=0.0, low_open=True)


# Every method by its name: ``failure_probability(..., method="is", samples=512)`` builds
# ``ImportanceSampling(samples=512)``.
METHOD_SETTINGS = {m.name: m for m in (Quadrature, ImportanceSampling, SubsetSimulation,
                                       PlainMonteCarlo, Form)}
METHODS = tuple(METHOD_SETTINGS)


# Below the smallest normal float64 a probability has lost its relative precision, and a
# product or a complement of it is 0 or 1 exactly: the failure probability is 0 to double
# precision (R = 1) and no estimator can say more.
NEGLIGIBLE_BELOW = float(np.finfo(np.float64).tiny)


def failure_bound(robot: Arm, q_path, joint_std, threshold_m, *, sampling: str = "white",
                  linearised: bool = False) -> float:
    """Natural log of an upper bound on the path failure probability (`bounds.log_failure_bound`:
    the joints' lever arms, a chi-square tail, the union over cycles; -inf when the threshold is
    beyond what the arm can reach, `bounds.max_possible_error_m`). Cheap (numpy, no compile)
    and loose: it says a probability is negligible, never how large it is."""
    q, s, l = _check_inputs(robot, q_path, joint_std, threshold_m, sampling)
    robot = _float64_arm(robot)
    return bounds.log_failure_bound(robot, np.asarray(effective_std(s, sampling)), l,
                                    linearised=boolean("linearised", linearised))


def negligible(robot: Arm, q_path, joint_std, threshold_m, *, sampling: str = "white",
               linearised: bool = False) -> bool:
    """True when the path failure probability is below `NEGLIGIBLE_BELOW` (the smallest normal
    float64) by a rigorous bound (`failure_bound`): the reliability is 1 to double precision
    and a rare-event stage has nothing to estimate. Arguments as `failure_probability`'s
    (q_path, joint_std the cycles' rows (cycles, n) rad); validated."""
    return failure_bound(robot, q_path, joint_std, threshold_m, sampling=sampling,
                         linearised=linearised) < math.log(NEGLIGIBLE_BELOW)


def _negligible_estimate(robot, s, l, sampling, linearised, log_bound, t0):
    c = np.asarray(effective_std(s, sampling))
    top = math.exp(log_bound)  # 0.0 or a subnormal: the bound, as float64 holds it
    return FailureEstimate(0.0, 0.0, top, "negligible", 0, "log_bound", log_bound, True, 0.0,
                           sampling, l, bool(linearised), math.nan,
                           bounds.beta_lower_bound(robot, c, l), time.perf_counter() - t0,
                           {"log_upper_bound": log_bound,
                            "max_possible_error_m": bounds.max_possible_error_m(robot),
                            "reason": "an upper bound on P_f is below the smallest normal "
                                      "float64: P_f = 0 (R = 1) to double precision; no "
                                      "method ran (p_form NaN: not computed, beta a lower "
                                      "bound)"})


def _checked(est) -> FailureEstimate:
    """The estimate with -0 made +0, refused when it is not a number or lies outside its own
    interval (a method's bug must not reach a report as a plausible figure)."""
    p, lo, hi = (float(x) + 0.0 for x in (est.p_f, est.ci_low, est.ci_high))
    if not all(math.isfinite(x) for x in (p, lo, hi)):
        raise FloatingPointError(f"failure_probability: method {est.method!r} returned p_f = "
                                 f"{p}, interval [{lo}, {hi}]: not finite")
    if not 0.0 <= lo <= p <= hi <= 1.0:
        raise FloatingPointError(f"failure_probability: method {est.method!r} returned p_f = "
                                 f"{p:.6g} outside its interval [{lo:.6g}, {hi:.6g}] or [0, 1]")
    return est._replace(p_f=p, ci_low=lo, ci_high=hi)


def _build_method(method, settings):
    """A settings object from a name and keyword settings, or the object given (then without
    keywords); every setting checked."""
    if isinstance(method, str):
        cls = METHOD_SETTINGS.get(method)
        if cls is None:
            raise ValueError(f"method: must be one of {METHODS}, a settings object or None, "
                             f"got {method!r}")
        fields = tuple(f.name for f in dataclasses.fields(cls))
        unknown = sorted(set(settings) - set(fields))
        if unknown:
            raise ValueError(f"{unknown[0]}: not a setting of method {method!r} (its settings: "
                             f"{', '.join(fields) or 'none'})")
        return cls(**settings)
    if settings:
        raise ValueError(f"{sorted(settings)[0]}: give settings in the method object "
                         f"{type(method).__name__}, not as keywords")
    if not callable(getattr(method, "estimate", None)):
        raise ValueError(f"method: must have an estimate(problem, key) method, got {method!r}")
    return method


def failure_probability(robot: Arm, q_path, joint_std, threshold_m, *,
                        sampling: str = "white", method: str | Method | None = None, key=None,
                        linearised: bool = False, confidence: float = 0.95,
                        mc_above: float = 0.02, skip_negligible: bool = True,
                        **settings) -> FailureEstimate:
    """Path failure probability ``P(max_k |err_k| >= threshold_m)`` and its interval.

    robot: one arm (`Arm`). q_path (cycles, n) rad: nominal path. joint_std (cycles, n) rad:
    per-cycle, per-joint error std (increment std for random walks). threshold_m: metres.
    sampling: "white", "systematic" or "random_walk". linearised: ``|J_v e|`` instead of exact
    forward kinematics. key: a jax PRNG key or int seed (None: 0). confidence: of the interval.
    method: a settings object (`Quadrature`, `ImportanceSampling`, `SubsetSimulation`,
      `PlainMonteCarlo`, `Form`, or anything with a ``name`` and an ``estimate(problem, key)``),
      a name from `METHODS` (built with ``settings``, the fields of that method's settings), or
      None for the default: white -> "quadrature" if linearised else "is"; systematic and
      random_walk -> "is", or "mc" when the FORM estimate exceeds ``mc_above`` (the event is
      not rare and plain Monte Carlo is cheaper and exact in its interval).
    skip_negligible: first bound P_f (`failure_bound`, no search); below `NEGLIGIBLE_BELOW` return
      at once with method "negligible" (P_f 0, the bound as ci_high) instead of running a method
      that can only find 0 (a search at a threshold of 1e9 m ran for minutes). False: always
      run the method (to test it there).
    Returns a `FailureEstimate` with ``0 <= ci_low <= p_f <= ci_high <= 1``; ``evaluations``
    counts single-configuration kinematics.
    """
    t0 = time.perf_counter()
    q, s, l = _check_inputs(robot, q_path, joint_std, threshold_m, sampling)
    robot = _float64_arm(robot)
    linearised = boolean("linearised", linearised)
    confidence = probability("confidence", confidence)
    skip_negligible = boolean("skip_negligible", skip_negligible)
    key = as_key(key)
    mc_above = number("mc_above", mc_above, low=0.0, high=1.0)
    # The method and its settings are checked before the bound below answers, so that a wrong
    # call fails the same way at every threshold.
    method = _build_method(method, settings) if method is not None else None
    if getattr(method, "name", None) == "quadrature" and not (sampling == "white"
                                                            and linearised):
        raise ValueError("method='quadrature' is exact only for sampling='white' with "
                         "linearised=True")
    if skip_negligible:
        log_bound = bounds.log_failure_bound(robot, np.asarray(effective_std(s, sampling)), l,
                                             linearised=linearised)
        if log_bound < math.log(NEGLIGIBLE_BELOW):
            return _negligible_estimate(robot, s, l, sampling, linearised, log_bound, t0)
    if method is None:
        if sampling == "white":
            name = "quadrature" if linearised else "is"
        else:
            fe = form_estimate(robot, q, s, l, sampling=sampling, linearised=linearised)
            name = "mc" if fe.p_f > mc_above else "is"
        method = _build_method(name, settings)
    est = method.estimate(Problem(robot, q, s, l, sampling, linearised, confidence), key)
    return _checked(est)._replace(wall_s=time.perf_counter() - t0)


def _mc(robot, q, s, l, key, *, sampling, linearised, runs, target_cov, max_evaluations,
        confidence, p_form):
    C, n = q.shape
    if runs is None:
        # Enough runs for target_cov at the FORM guess (clamped: FORM can be far off).
        p = min(max(p_form, 1e-6), 0.5)
        runs = int(min(max((1 - p) / (p * target_cov ** 2), 1000), max_evaluations // C))
    res = monte_carlo(robot, q, s, l, runs=int(runs), key=key, sampling=sampling,
                      linearised=linearised, confidence=confidence)
    R = float(res.reliability[0])
    p = 1.0 - R
    se = math.sqrt(max(p * (1 - p), 0.0) / runs)
    cov = se / p if p > 0 else math.inf
    k = int(round(p * runs))
    return FailureEstimate(p, 1.0 - float(res.ci_high[0]), 1.0 - float(res.ci_low[0]), "mc",
                           int(runs) * C, "cov", cov, bool(k >= 10), se, sampling, l,
                           bool(linearised), info={"runs": int(runs), "failures": k,
                                                   "path_evaluations": int(runs)})
