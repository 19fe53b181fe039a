"""The probability that a 3-D Gaussian error leaves a ball: ``P(|e| >= l)``, ``e ~ N(0, S)``.

This is the per-cycle failure probability of the linearised position error under white joint
errors (``S = J_v diag(s^2) J_v^T``, eq. 10), the building block of the exact white-noise path
reliability, of the tracking optimum and of the rare-event estimators.

Method (a quadrature, not a bound or a moment fit). Writing ``e = r u`` in whitened form,
``|e|^2 = r^2 u^T S u`` with ``r ~ chi_3`` and ``u`` uniform on the unit sphere, independent, so

    P(|e| >= l) = E_u[ chi3_sf(l / sqrt(u^T S u)) ],
    chi3_sf(t)  = erfc(t / sqrt 2) + sqrt(2 / pi) t exp(-t^2 / 2),

a sum of positive terms: no cancellation, so tails down to 1e-300 keep full relative accuracy.
The average over the sphere is a product rule in the frame of S's principal axes (polar axis
on the largest): Gauss-Legendre in ``cos(polar)`` and the trapezoid rule (spectrally accurate
for a periodic integrand) in azimuth. The axes are held constant under differentiation: the
integral does not depend on the frame, so the gradient is exact and no eigenvector derivative
(NaN at repeated eigenvalues) is ever formed.

One covariance per call; batch with ``jax.vmap``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

# Nodes: 48 in cos(polar) on [0, 1] (the integrand is even under u -> -u), 48 in azimuth.
# Accuracy, against closed forms and a 20-panel x 256 rule. Exceedances (the failure side, the
# regime of reliability: per-cycle exceedances from 0.5 down to 1e-13): 1e-13 relative for
# full-rank covariances up to eigenvalue ratios of 1e4. The inside probability is harder when
# it is small (the radius below the smaller stds: the integrand then has a sharp feature around
# the minor axes): 3e-6 relative at P = 0.26 and 3e-4 at P = 0.016 for a paper-arm covariance
# (eigenvalue ratio 230). An exactly singular S is the hardest case: rank one 7e-8 (radius 0.1
# std) to 1e-13 (radius >= 1 std); rank two 3e-4 (radius 0.1 std), 3e-6 (0.5 std), 6e-11 (7 std).
_POLAR_NODES = 48
_AZIMUTH_NODES = 48


def _nodes(n_polar: int, n_azimuth: int):
    x, w = np.polynomial.legendre.leggauss(n_polar)
    c = 0.5 * (x + 1.0)  # cos(polar) in (0, 1)
    wc = 0.5 * w
    phi = 2.0 * math.pi * np.arange(n_azimuth) / n_azimuth
    s = np.sqrt(1.0 - c * c)
    u = np.stack([s[:, None] * np.cos(phi)[None, :], s[:, None] * np.sin(phi)[None, :],
                  np.broadcast_to(c[:, None], (n_polar, n_azimuth))], axis=-1).reshape(-1, 3)
    weights = np.broadcast_to(wc[:, None] / n_azimuth, (n_polar, n_azimuth)).reshape(-1)
    return u, weights  # weights sum to 1: the mean over the sphere


_U, _W = _nodes(_POLAR_NODES, _AZIMUTH_NODES)


def chi3_sf(t):
    """Survival function of the chi distribution with 3 degrees of freedom, ``P(r >= t)``."""
    return jax.scipy.special.erfc(t / math.sqrt(2.0)) + math.sqrt(2.0 / math.pi) * t * jnp.exp(-0.5 * t * t)


def _quadratic_forms(S):
    """``u^T S u`` at the sphere nodes, in the frame of S's principal axes (held constant)."""
    S = 0.5 * (S + S.T)
    _, V = jnp.linalg.eigh(jax.lax.stop_gradient(S))  # ascending: the last column is the major axis
    Sp = V.T @ S @ V
    u = jnp.asarray(_U, dtype=S.dtype)
    return jnp.einsum("ki,ij,kj->k", u, Sp, u)


def ball_exceedance(S, radius):
    """``P(|e| >= radius)`` for ``e ~ N(0, S)``; S (3, 3) m^2 symmetric PSD, radius > 0 m.

    Exact to quadrature accuracy (module docstring); 0 for S = 0. Differentiable in S and radius.
    """
    S = jnp.asarray(S)
    qf = _quadratic_forms(S)
    pos = qf > 0
    t = radius / jnp.sqrt(jnp.where(pos, qf, 1.0))
    sf = jnp.where(pos, chi3_sf(jnp.where(pos, t, 0.0)), 0.0)
    return jnp.sum(jnp.asarray(_W, dtype=S.dtype) * sf)


def chi3_cdf(t):
    """CDF of the chi distribution with 3 degrees of freedom, ``P(r < t)``, t >= 0: its power
    series below t = 0.5 (no cancellation), ``erf(t / sqrt 2) - sqrt(2 / pi) t exp(-t^2 / 2)``
    above. Cheap elementwise code (the incomplete gamma function is about 100x slower here)."""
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


def ball_probability(S, radius):
    """``P(|e| < radius)``: one minus `ball_exceedance`, computed directly where the exceedance
    is above one half (`chi3_cdf` along each direction), so neither tail loses digits."""
    S = jnp.asarray(S)
    qf = _quadratic_forms(S)
    pos = qf > 0
    t = radius / jnp.sqrt(jnp.where(pos, qf, 1.0))
    cdf = jnp.where(pos, chi3_cdf(jnp.where(pos, t, 0.0)), 1.0)
    inside = jnp.sum(jnp.asarray(_W, dtype=S.dtype) * cdf)
    out = ball_exceedance(S, radius)
    return jnp.where(out < 0.5, 1.0 - out, inside)


def log_ball_probability(S, radius):
    """``log P(|e| < radius)``, accurate when the probability is near 1 (``log1p(-exceedance)``),
    the per-cycle term of ``log R`` for white errors."""
    out = ball_exceedance(S, radius)
    return jnp.where(out < 0.5, jnp.log1p(-jnp.minimum(out, 0.5)),
                     jnp.log(jnp.maximum(ball_probability(S, radius), 1e-300)))
