"""`gaussian_ball`: P(|e| >= l) for e ~ N(0, S) in 3-D, against closed forms, an independent
Monte Carlo, finite differences, and its invariances."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from mrel_jax.reliability import gaussian_ball as gb


def _rotation(seed):
    return stats.special_ortho_group.rvs(3, random_state=seed)


@pytest.mark.parametrize("t", [0.3, 1.0, 3.0, 5.0, 7.0, 8.0])
def test_isotropic_is_the_chi_3_tail(t):
    # |e|^2 / sigma^2 ~ chi^2_3 exactly: the tail from 0.97 down to 8e-14.
    sigma = 2e-3
    S = sigma**2 * np.eye(3)
    got = float(gb.ball_exceedance(S, t * sigma))
    assert got == pytest.approx(stats.chi.sf(t, 3), rel=1e-12)
    assert float(gb.ball_probability(S, t * sigma)) == pytest.approx(stats.chi.cdf(t, 3),
                                                                     rel=1e-12)


@pytest.mark.parametrize("t", [1.0, 3.0, 7.0])
def test_rank_one_is_a_gaussian_tail_in_any_frame(t):
    v = _rotation(1)[:, 0]
    S = np.outer(v, v)
    assert float(gb.ball_exceedance(S, t)) == pytest.approx(special.erfc(t / math.sqrt(2)),
                                                            rel=1e-9)


def test_rank_two_isotropic_is_exponential():
    R = _rotation(2)
    S = R @ np.diag([1.0, 1.0, 0.0]) @ R.T
    for t in (2.0, 5.0, 7.0):
        assert float(gb.ball_exceedance(S, t)) == pytest.approx(math.exp(-t * t / 2), rel=1e-7)


def test_anisotropic_agrees_with_monte_carlo_and_is_rotation_invariant():
    R = _rotation(3)
    S = R @ np.diag([0.05, 0.4, 1.0]) @ R.T
    rng = np.random.default_rng(0)
    e = rng.multivariate_normal(np.zeros(3), S, size=400_000)
    r = np.linalg.norm(e, axis=1)
    for l in (0.5, 1.5, 3.0):
        p = float(gb.ball_exceedance(S, l))
        k = int(np.sum(r >= l))
        lo, hi = stats.beta.ppf([0.0005, 0.9995], [k, k + 1], [r.size - k + 1, r.size - k])
        assert lo <= p <= hi, (l, p, lo, hi)
        assert p + float(gb.ball_probability(S, l)) == pytest.approx(1.0, abs=1e-13)
        # The frame is held constant under differentiation, the value must not depend on it.
        assert float(gb.ball_exceedance(np.diag([0.05, 0.4, 1.0]), l)) == pytest.approx(p,
                                                                                      rel=1e-12)


def test_gradient_matches_finite_differences_and_is_finite_at_repeated_eigenvalues():
    R = _rotation(4)
    S = jnp.asarray(R @ np.diag([0.2, 0.5, 1.0]) @ R.T)
    f = lambda S, l: gb.log_ball_probability(S, l)  # noqa: E731
    gS, gl = jax.grad(f, argnums=(0, 1))(S, 2.0)
    D = jnp.asarray(np.random.default_rng(5).normal(size=(3, 3)))
    D = D + D.T
    h = 1e-6
    fd = (f(S + h * D, 2.0) - f(S - h * D, 2.0)) / (2 * h)
    assert float(jnp.sum(gS * D)) == pytest.approx(float(fd), rel=1e-6)
    assert float(gl) == pytest.approx(float((f(S, 2.0 + h) - f(S, 2.0 - h)) / (2 * h)), rel=1e-6)
    for S in (jnp.eye(3), jnp.zeros((3, 3)), jnp.diag(jnp.array([0.0, 1.0, 1.0]))):
        g = jax.grad(lambda S: gb.ball_exceedance(S, 1.0))(S)
        assert np.all(np.isfinite(np.asarray(g)))


def test_chi3_cdf_is_accurate_on_both_sides_of_its_switch():
    t = np.array([1e-4, 1e-2, 0.3, 0.4999, 0.5, 0.5001, 1.0, 4.0])
    np.testing.assert_allclose(np.asarray(gb.chi3_cdf(jnp.asarray(t))), stats.chi.cdf(t, 3),
                               rtol=1e-13)
