"""The white-noise linearised path reliability, without sampling: the probability that a 3-D
Gaussian error stays in a ball, cycle by cycle, and the product over the path.

Per cycle k the linearised position error of independent joint errors of std ``s_k`` (rad) is
``e_k ~ N(0, S_k)``, ``S_k = J_v(q_k) diag(s_k^2) J_v(q_k)^T`` (eq. 10, `cycle_covariances`).
For white errors (independent cycles) the path reliability at a threshold ``l`` is
``R = prod_k P(|e_k| < l)`` (`path_reliability`, `predicted_reliability`), its complement
``P_f = -expm1(sum_k log1p(-P(|e_k| >= l)))`` (`path_failure`, no cancellation at 1e-300). This
is the building block of the Gaussian reliability objective, the tracking optimum, the free
path's bound and the rare-event estimators.

Method (a quadrature, not a bound or a moment fit). Writing ``e = r u`` in whitened form,
``|e|^2 = r^2 u^T S u`` with ``r ~ chi_3`` and ``u`` uniform on the unit sphere, independent, so

    P(|e| >= l) = E_u[ chi3_sf(l / sqrt(u^T S u)) ],
    chi3_sf(t)  = erfc(t / sqrt 2) + sqrt(2 / pi) t exp(-t^2 / 2),

a sum of positive terms: no cancellation, so tails down to 1e-300 keep full relative accuracy.
The average over the sphere is a product rule in the frame of S's principal axes (polar axis
on the largest eigenvalue): Gauss-Legendre in ``cos(polar)`` on [0, 1] (the integrand is even
under u -> -u) and the trapezoid rule in azimuth (spectrally accurate for a periodic
integrand). In that frame ``u^T S u = l1 sin^2(p) cos^2(f) + l2 sin^2(p) sin^2(f) + l3 cos^2(p)``
depends on the azimuth through ``cos^2 f`` only, so of the ``n_azimuth`` trapezoid nodes only a
quarter circle is distinct (`sphere_rule`). The axes are held constant under differentiation:
the integral does not depend on the frame, so the gradient is exact and no eigenvector
derivative (NaN at repeated eigenvalues) is ever formed.

One covariance per call of the ``ball_*`` functions; batch with ``jax.vmap``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..arm.kinematics import fk_and_jacobian, geometric_jacobian
from ..arm.robot import Arm

# Nodes of the default rule: 48 in cos(polar), 48 in azimuth. Accuracy, against closed forms and
# a 20-panel x 256 rule (tests/test_gaussian_ball.py): exceedances (the failure side, per-cycle
# exceedances from 0.5 down to 1e-13) to 1e-13 relative for full-rank covariances up to
# eigenvalue ratios of 1e4. The inside probability is harder when it is small (the radius below
# the smaller stds: the integrand then has a sharp feature around the minor axes): 3e-6 relative
# at P = 0.26 and 3e-4 at P = 0.016 for a paper-arm covariance (eigenvalue ratio 230). An exactly
# singular S is the hardest case: rank one 7e-8 (radius 0.1 std) to 1e-13 (radius >= 1 std);
# rank two 3e-4 (radius 0.1 std), 3e-6 (0.5 std), 6e-11 (7 std).
POLAR_NODES = 48
AZIMUTH_NODES = 48


class SphereRule:
    """A product rule on the unit sphere for averages of functions of ``u^T S u`` in S's
    principal frame: ``A`` (m, 3) the weights of S's three eigenvalues (ascending) at each node,
    ``w`` (m,) the node weights (summing to 1). Hashable by its node counts, so it can be a
    static argument of a jitted function."""

    def __init__(self, n_polar: int, n_azimuth: int):
        if n_polar < 1 or n_azimuth < 4 or n_azimuth % 4:
            raise ValueError(f"sphere rule: n_polar must be >= 1 and n_azimuth a positive "
                             f"multiple of 4, got {n_polar}, {n_azimuth}")
        self.n_polar, self.n_azimuth = int(n_polar), int(n_azimuth)
        x, wl = np.polynomial.legendre.leggauss(n_polar)
        c = 0.5 * (x + 1.0)  # cos(polar) in (0, 1)
        wc = 0.5 * wl
        m = n_azimuth // 4
        phi = 2.0 * math.pi * np.arange(m + 1) / n_azimuth
        wa = np.full(m + 1, 4.0 / n_azimuth)  # j and its three mirror images
        wa[0] = wa[-1] = 2.0 / n_azimuth      # f = 0 and pi/2: two images each
        c2 = np.broadcast_to((c * c)[:, None], (n_polar, m + 1))
        cp2 = np.broadcast_to((np.cos(phi) ** 2)[None, :], (n_polar, m + 1))
        self.A = np.stack([((1 - c2) * cp2).ravel(), ((1 - c2) * (1 - cp2)).ravel(), c2.ravel()],
                          axis=1)
        self.w = (wc[:, None] * wa[None, :]).ravel()

    def __iter__(self):  # ``A, w = rule``
        return iter((self.A, self.w))

    def __getitem__(self, i):
        return (self.A, self.w)[i]

    def __hash__(self):
        return hash((SphereRule, self.n_polar, self.n_azimuth))

    def __eq__(self, other):
        return isinstance(other, SphereRule) and (other.n_polar, other.n_azimuth) == (
            self.n_polar, self.n_azimuth)

    def __repr__(self):
        return f"SphereRule({self.n_polar}, {self.n_azimuth})"


@functools.lru_cache(maxsize=None)
def sphere_rule(n_polar: int = POLAR_NODES, n_azimuth: int = AZIMUTH_NODES) -> SphereRule:
    """The product rule with ``n_polar`` Gauss-Legendre nodes in cos(polar) and the trapezoid
    rule of ``n_azimuth`` nodes (a multiple of 4) in azimuth, reduced to its distinct quarter
    circle: ``n_polar * (n_azimuth / 4 + 1)`` nodes (48 x 13 for the default)."""
    return SphereRule(n_polar, n_azimuth)


EXACT_RULE = sphere_rule()
# About 1e-4 relative on the exceedance: for searches that only need to rank points.
SEARCH_RULE = sphere_rule(16, 24)


# ============================================================================ one covariance
def cycle_covariances(Jv, joint_std):
    """Linearised position-error covariances ``J_v diag(s^2) J_v^T`` m^2 of independent joint
    errors of std ``s`` rad: Jv (..., 3, n) m/rad and joint_std (..., n) -> (..., 3, 3), the
    leading axes (cycles, configurations) elementwise."""
    Jv, joint_std = jnp.asarray(Jv), jnp.asarray(joint_std)
    return jnp.einsum("...ij,...kj->...ik", Jv * (joint_std * joint_std)[..., None, :], Jv)


def path_covariances(robot: Arm, q_path, joint_std, jacobian=None):
    """`cycle_covariances` along a path: q_path, joint_std (cycles, n) rad -> (cycles, 3, 3)
    m^2. ``jacobian`` (cycles, 6, n): the geometric Jacobians, when the caller has them."""
    # Shapes checked statically: an einsum would broadcast a (1, n) std over every cycle.
    q_path, joint_std = jnp.asarray(q_path), jnp.asarray(joint_std)
    if q_path.ndim != 2 or q_path.shape[1] != robot.n:
        raise ValueError(f"q_path: expected shape (cycles, {robot.n}), got {q_path.shape}")
    if joint_std.shape != q_path.shape:
        raise ValueError(f"joint_std: expected shape {q_path.shape} (as q_path), got "
                         f"{joint_std.shape}")
    if jacobian is None:
        jacobian = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, q_path)
    return cycle_covariances(jacobian[:, :3, :], joint_std)


def position_covariance(robot: Arm, error_model, q):
    """The covariance (3, 3) m^2 at one configuration q (n,) rad, with the error model's std
    there (``error_model.std(q)``)."""
    return cycle_covariances(fk_and_jacobian(robot, q)[1][:3], error_model.std(q))


# ============================================================================ one ball
def _floor(dtype) -> float:
    """The floor under a probability before its log: 1e-300 in float64 (as it always was, so
    float64 results keep their bits), the smallest normal number in a narrower float (1e-300
    rounds to 0 in float32, and log(0) is -inf)."""
    return 1e-300 if jnp.dtype(dtype) == jnp.float64 else float(jnp.finfo(dtype).tiny)


def chi3_sf(t):
    """Survival function of the chi distribution with 3 degrees of freedom, ``P(r >= t)``."""
    return jax.scipy.special.erfc(t / math.sqrt(2.0)) + math.sqrt(2.0 / math.pi) * t * jnp.exp(-0.5 * t * t)


def chi3_cdf(t):
    """CDF of the chi distribution with 3 degrees of freedom, ``P(r < t)``, t >= 0: its power
    series below t = 0.5 (no cancellation), ``erf(t / sqrt 2) - sqrt(2 / pi) t exp(-t^2 / 2)``
    above. Cheap elementwise code (the incomplete gamma function is far slower on CPU)."""
    small = t < 0.5
    ts = jnp.where(small, t, 0.0)
    x = -0.5 * ts * ts
    # sqrt(2/pi) sum_k x^k / k! t^3 / (2k + 3): ten terms reach float64 rounding for t < 0.5.
    term, series = jnp.ones_like(ts), jnp.zeros_like(ts)
    for k in range(10):
        series = series + term / (2 * k + 3)
        term = term * x / (k + 1)
    low = math.sqrt(2.0 / math.pi) * ts**3 * series
    tl = jnp.where(small, 1.0, t)
    high = jax.scipy.special.erf(tl / math.sqrt(2.0)) - math.sqrt(2.0 / math.pi) * tl * jnp.exp(
        -0.5 * tl * tl)
    return jnp.where(small, low, high)


def _scaled_radii(S, radius, rule):
    """``radius / sqrt(u^T S u)`` at the rule's nodes, the node weights, and where the form is
    positive; the form in S's principal frame, the frame held constant."""
    A, w = (jnp.asarray(x, dtype=S.dtype) for x in rule)
    S = 0.5 * (S + S.T)
    _, V = jnp.linalg.eigh(jax.lax.stop_gradient(S))  # ascending: the last column is the major axis
    lam = jnp.einsum("ij,ik,kj->j", V, S, V)  # the eigenvalues, differentiable
    qf = A @ lam
    pos = qf > 0
    return jnp.where(pos, radius / jnp.sqrt(jnp.where(pos, qf, 1.0)), 0.0), w, pos


def ball_exceedance(S, radius, rule: SphereRule = EXACT_RULE):
    """``P(|e| >= radius)`` for ``e ~ N(0, S)``; S (3, 3) m^2 symmetric PSD, radius > 0 m.

    Exact to quadrature accuracy (module docstring); 0 for S = 0. Differentiable in S and radius.
    """
    S = jnp.asarray(S)
    t, w, pos = _scaled_radii(S, radius, rule)
    return jnp.sum(w * jnp.where(pos, chi3_sf(t), 0.0))


def ball_probability(S, radius, rule: SphereRule = EXACT_RULE):
    """``P(|e| < radius)``: one minus `ball_exceedance`, computed directly where the exceedance
    is above one half (`chi3_cdf` along each direction), so neither tail loses digits."""
    S = jnp.asarray(S)
    t, w, pos = _scaled_radii(S, radius, rule)
    out = jnp.sum(w * jnp.where(pos, chi3_sf(t), 0.0))
    inside = jnp.sum(w * jnp.where(pos, chi3_cdf(t), 1.0))
    return jnp.where(out < 0.5, 1.0 - out, inside)


def log_ball_probability(S, radius, rule: SphereRule = EXACT_RULE):
    """``log P(|e| < radius)``, accurate when the probability is near 1 (``log1p(-exceedance)``)
    and when it is small (the inside computed directly): the per-cycle term of ``log R``."""
    S = jnp.asarray(S)
    t, w, pos = _scaled_radii(S, radius, rule)
    out = jnp.sum(w * jnp.where(pos, chi3_sf(t), 0.0))
    inside = jnp.sum(w * jnp.where(pos, chi3_cdf(t), 1.0))
    return jnp.where(out < 0.5, jnp.log1p(-jnp.minimum(out, 0.5)),
                     jnp.log(jnp.maximum(inside, _floor(inside.dtype))))


# ============================================================================ one path
def path_log_probabilities(robot: Arm, q_path, joint_std, threshold_m, *,
                           rule: SphereRule = EXACT_RULE, jacobian=None):
    """Per-cycle ``log P(|e_k| < threshold_m)`` (cycles,) of the white-noise linearised error
    along q_path (cycles, n) rad with std joint_std (cycles, n) rad. Pure, jittable,
    differentiable in robot, q_path, joint_std and threshold_m."""
    S = path_covariances(robot, q_path, joint_std, jacobian)
    return jax.vmap(log_ball_probability, in_axes=(0, None, None))(S, threshold_m, rule)


def path_reliability(robot: Arm, q_path, joint_std, threshold_m, *,
                     rule: SphereRule = EXACT_RULE, jacobian=None):
    """The white-noise linearised path reliability ``prod_k P(|e_k| < threshold_m)``, ():
    independent cycles, each a 3-D Gaussian ball probability. Pure, differentiable."""
    return jnp.exp(jnp.sum(path_log_probabilities(robot, q_path, joint_std, threshold_m,
                                                  rule=rule, jacobian=jacobian)))


def path_exceedances(robot: Arm, q_path, joint_std, threshold_m, *,
                     rule: SphereRule = EXACT_RULE):
    """Per-cycle ``p_k = P(|e_k| >= threshold_m)`` (cycles,) of the white-noise linearised
    error. Pure, differentiable."""
    S = path_covariances(robot, q_path, joint_std)
    return jax.vmap(ball_exceedance, in_axes=(0, None, None))(S, threshold_m, rule)


def path_failure(robot: Arm, q_path, joint_std, threshold_m, *,
                 rule: SphereRule = EXACT_RULE):
    """The white-noise linearised path failure probability ``1 - prod_k (1 - p_k)``, (),
    computed as ``-expm1(sum_k log1p(-p_k))``: the product's complement would lose every digit
    below 1e-16. Pure, differentiable."""
    p = path_exceedances(robot, q_path, joint_std, threshold_m, rule=rule)
    return -jnp.expm1(jnp.sum(jnp.log1p(-p)))


# ============================================================================ many configurations
# Configurations per call of the node kernel: one compile for every count.
_NODE_CHUNK = 512


class _ByIdentity:
    """Hashable wrapper (by identity) so that an opaque error model can be a static jit arg."""

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, _ByIdentity) and other.obj is self.obj


def _split_model(model):
    """(dynamic leaves, static part): a pytree of arrays/numbers travels as traced leaves (one
    compile for all models of its structure); anything else is static, by identity."""
    leaves, treedef = jax.tree_util.tree_flatten(model)
    if leaves and all(isinstance(x, (np.ndarray, jax.Array, float, int, np.number))
                      for x in leaves):
        return [jnp.asarray(x) for x in leaves], treedef
    return [], _ByIdentity(model)


def _join_model(leaves, static):
    return static.obj if isinstance(static, _ByIdentity) else static.unflatten(leaves)


@functools.partial(jax.jit, static_argnames=("model_static", "rule"))
def _node_exceedances(robot, model_leaves, model_static, Q, radius, rule):
    model = _join_model(model_leaves, model_static)

    def one(q):
        S = position_covariance(robot, model, q)
        return ball_exceedance(S, radius, rule), S

    # Small batches: the rule makes (batch, nodes) temporaries, and a batch that fits in cache
    # runs several times faster than one big vmap on CPU.
    return jax.lax.map(one, Q, batch_size=8)


_log_ball_batch = jax.jit(jax.vmap(log_ball_probability, in_axes=(0, None, None)),
                          static_argnums=2)


def node_log_probabilities(robot: Arm, error_model, Q, threshold_m, *,
                           rule: SphereRule = EXACT_RULE) -> np.ndarray:
    """``log P(|e| < threshold_m)`` (N,) numpy at each configuration of Q (N, n) rad, with the
    error model's std there: `log_ball_probability`'s value, computed faster for many
    configurations (the exceedance alone, in fixed-size chunks; the inside probability only
    where the exceedance is a half or more)."""
    Q = np.asarray(Q, dtype=np.float64)
    N = Q.shape[0]
    if N == 0:
        return np.zeros(0)
    Np = -(-N // _NODE_CHUNK) * _NODE_CHUNK
    Qp = np.concatenate([Q, np.broadcast_to(Q[:1], (Np - N, Q.shape[1]))], axis=0)
    radius = jnp.asarray(threshold_m, jnp.float64)
    leaves, static = _split_model(error_model)
    out, S = [], []
    for i in range(0, Np, _NODE_CHUNK):
        o, Si = _node_exceedances(robot, leaves, static, jnp.asarray(Qp[i:i + _NODE_CHUNK]),
                                  radius, rule)
        out.append(np.asarray(o))
        S.append(Si)
    out = np.concatenate(out)[:N]
    logp = np.log1p(-np.minimum(out, 0.5))
    big = np.nonzero(~(out < 0.5))[0]
    if big.size:
        S = np.concatenate([np.asarray(x) for x in S])[:N]
        logp[big] = np.asarray(_log_ball_batch(jnp.asarray(S[big]), radius, rule))
    return logp


def path_log_terms(robot: Arm, error_model, q_path, threshold_m, *,
                   rule: SphereRule = EXACT_RULE) -> np.ndarray:
    """Per-cycle ``log P(|e_k| < threshold_m)`` (s,) numpy of a planned joint path q_path
    (s+1, n) rad: rows 1..s count (row 0, the start, is not executed under error), as in
    `reliability.measure_path`."""
    return node_log_probabilities(robot, error_model, np.asarray(q_path)[1:], threshold_m,
                                  rule=rule)


def predicted_reliability(robot: Arm, error_model, q_path, threshold_m, *,
                          rule: SphereRule = EXACT_RULE) -> float:
    """The white-noise linearised reliability of a planned joint path q_path (s+1, n) rad:
    ``prod_{k=1..s} P(|J_v(q_k) dq_k| < threshold_m)``, ``dq_k ~ N(0, diag(std(q_k)^2))``
    independent per cycle (`path_reliability`'s value, for a path and an error model)."""
    return float(np.exp(np.sum(path_log_terms(robot, error_model, q_path, threshold_m,
                                              rule=rule))))
