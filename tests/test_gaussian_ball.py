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


def _full_sphere_exceedance(S, radius, n_polar, n_azimuth):
    """The product rule on the upper hemisphere (the whole sphere, as the integrand is even
    under u -> -u), written independently: Gauss-Legendre in cos(polar) on [0, 1] and the
    trapezoid rule over the whole azimuth circle, the polar axis on S's major axis."""
    x, w = np.polynomial.legendre.leggauss(n_polar)
    x, w = 0.5 * (x + 1.0), w
    phi = 2.0 * math.pi * np.arange(n_azimuth) / n_azimuth
    sp = np.sqrt(1.0 - x * x)
    u = np.stack([sp[:, None] * np.cos(phi), sp[:, None] * np.sin(phi),
                  np.broadcast_to(x[:, None], (x.size, n_azimuth))], axis=-1).reshape(-1, 3)
    weights = np.broadcast_to(0.5 * w[:, None] / n_azimuth, (x.size, n_azimuth)).reshape(-1)
    _, V = np.linalg.eigh(S)
    qf = np.einsum("ki,ij,kj->k", u @ V.T, S, u @ V.T)
    return float(np.sum(weights * stats.chi.sf(radius / np.sqrt(qf), 3)))


@pytest.mark.parametrize("rule", [(48, 48), (16, 24), (8, 8)])
def test_the_quarter_circle_rule_is_the_full_sphere_rule(rule):
    # The reduced rule averages the same integrand on the same nodes as the full product rule
    # (by the symmetry of u^T S u in S's principal frame): the same value to rounding.
    rng = np.random.default_rng(sum(rule))
    for _ in range(5):
        R = _rotation(int(rng.integers(100)))
        lam = 10.0 ** rng.uniform(-2, 2, 3) * 1e-6
        S = R @ np.diag(lam) @ R.T
        r = float(rng.uniform(0.5, 5.0) * np.sqrt(lam.max()))
        want = _full_sphere_exceedance(S, r, *rule)
        got = float(gb.ball_exceedance(S, r, gb.sphere_rule(*rule)))
        assert got == pytest.approx(want, rel=1e-12)
    assert gb.sphere_rule(*rule) is gb.sphere_rule(*rule)  # built once; hashable for jit
    assert np.sum(gb.sphere_rule(*rule).w) == pytest.approx(1.0, rel=1e-14)


def test_sphere_rule_refuses_an_azimuth_count_the_symmetry_cannot_use():
    with pytest.raises(ValueError, match=r"n_azimuth.*multiple of 4"):
        gb.sphere_rule(16, 30)


def test_cycle_covariances_against_a_loop_and_the_path_terms_against_one_ball():
    rng = np.random.default_rng(3)
    Jv = rng.normal(size=(5, 3, 4))
    s = rng.uniform(0.0, 0.1, (5, 4))
    want = np.stack([Jv[k] @ np.diag(s[k] ** 2) @ Jv[k].T for k in range(5)])
    np.testing.assert_allclose(np.asarray(gb.cycle_covariances(Jv, s)), want, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(gb.cycle_covariances(Jv[0], s[0])), want[0],
                               rtol=1e-13)
