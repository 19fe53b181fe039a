"""Covariance reduction of the three indexes to Z (eq. 14-17, read as in docs/paper_reading.md §5).

Expectations come from numpy (``np.cov``, ``np.linalg.eigh``) and from the algebra: the literal
Euclidean reduction is invariant under the orthogonal M, so it equals the norm of the scaled
indexes whatever the covariance is.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.accuracy import objective

REDUCTIONS = objective.REDUCTIONS


def _series(seed, s=60, corr=0.6):
    """Positive, correlated magnitude series (s, 3) in very different units (m, m/s, N)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(s, 1))
    x = corr * base + (1 - corr) * rng.normal(size=(s, 3))
    return np.exp(0.3 * x) * np.array([[3e-3, 2e-4, 5e-1]])


def _numpy_reference(m):
    mean = m.mean(axis=0)
    y = m / mean
    C = np.cov(y, rowvar=False, ddof=1)
    lam, V = np.linalg.eigh(C)
    return mean, C, lam, V


def _numpy_z(m, reduction, mean, C, lam, V):
    y = m / mean
    u = y @ V
    if reduction == "literal":
        return np.sqrt(np.sum(u * u, axis=1))
    if reduction == "l1_decoupled":
        return np.abs(u).sum(axis=1)
    if reduction == "principal":
        return np.abs(y @ V[:, np.argmax(lam)])
    return np.sqrt(np.einsum("ki,ij,kj->k", y, C, y) / np.trace(C))


# --------------------------------------------------------------------------- eq. 14-16


def test_reference_matches_numpy_cov():
    m = _series(0)
    ref = objective.reference_from(jnp.asarray(m))
    mean, C, lam, V = _numpy_reference(m)
    np.testing.assert_allclose(np.asarray(ref.mean), mean, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(ref.cov), C, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(np.asarray(ref.eigenvalues), lam, rtol=1e-10, atol=1e-16)
    # Eigenvectors up to sign: C M = M diag(lam), M orthogonal.
    M = np.asarray(ref.eigenvectors)
    np.testing.assert_allclose(C @ M, M * lam[None, :], atol=1e-12)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    # Unbiased: the divisor is s - 1, not s.
    s = m.shape[0]
    y = m / mean
    biased = (y - y.mean(0)).T @ (y - y.mean(0)) / s
    assert not np.allclose(np.asarray(ref.cov), biased, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ref.cov) * (s - 1) / s, biased, rtol=1e-12)


def test_scaling_makes_series_dimensionless():
    # Eq. 14: rescaling one index's unit (m -> mm) changes nothing in Z.
    m = _series(1)
    m_mm = m * np.array([[1000.0, 1.0, 1.0]])
    for red in REDUCTIONS:
        a = np.asarray(objective.z_per_cycle(jnp.asarray(m), red))
        b = np.asarray(objective.z_per_cycle(jnp.asarray(m_mm), red))
        np.testing.assert_allclose(a, b, rtol=1e-10, err_msg=red)


# --------------------------------------------------------------------------- eq. 17 variants


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_literal_equals_norm_of_scaled_indexes(seed):
    m = _series(seed)
    y = m / m.mean(axis=0)
    z = np.asarray(objective.z_per_cycle(jnp.asarray(m), "literal"))
    np.testing.assert_allclose(z, np.linalg.norm(y, axis=1), rtol=1e-12)
    # ... also against a reference taken from another series: only its means matter.
    other = objective.reference_from(jnp.asarray(_series(seed + 100)))
    z2 = np.asarray(objective.z_per_cycle(jnp.asarray(m), "literal", other))
    np.testing.assert_allclose(z2, np.linalg.norm(m / np.asarray(other.mean), axis=1), rtol=1e-12)


@pytest.mark.parametrize("reduction", REDUCTIONS)
def test_reductions_match_numpy(reduction):
    m = _series(4)
    got = np.asarray(objective.z_per_cycle(jnp.asarray(m), reduction))
    np.testing.assert_allclose(got, _numpy_z(m, reduction, *_numpy_reference(m)), rtol=1e-9)
    assert float(objective.total_z(jnp.asarray(m), reduction)) == pytest.approx(got.sum(), rel=1e-12)


def test_only_literal_is_blind_to_the_covariance():
    m = _series(5)
    ref_a = objective.reference_from(jnp.asarray(_series(6, corr=0.9)))
    ref_b0 = objective.reference_from(jnp.asarray(_series(8, corr=0.1)))
    # Same means (so the scaling is common), a different covariance and eigenvectors.
    ref_b = ref_b0._replace(mean=ref_a.mean)
    assert not np.allclose(np.asarray(ref_a.cov), np.asarray(ref_b.cov), rtol=0.1)
    for red in REDUCTIONS:
        za = np.asarray(objective.z_per_cycle(jnp.asarray(m), red, ref_a))
        zb = np.asarray(objective.z_per_cycle(jnp.asarray(m), red, ref_b))
        if red == "literal":
            np.testing.assert_allclose(za, zb, rtol=1e-12)
        else:
            rel = np.max(np.abs(za - zb) / za)
            assert rel > 1e-3, (red, rel)
        # Each also matches the independent formula with that reference.
        mean, C = np.asarray(ref_b.mean), np.asarray(ref_b.cov)
        lam, V = np.linalg.eigh(C)
        np.testing.assert_allclose(zb, _numpy_z(m, red, mean, C, lam, V), rtol=1e-9, err_msg=red)


def test_unknown_reduction_and_short_series_raise():
    with pytest.raises(ValueError, match="reduction"):
        objective.z_per_cycle(jnp.ones((5, 3)), "euclid")
    with pytest.raises(ValueError, match="magnitudes"):
        objective.reference_from(jnp.ones((1, 3)))


# --------------------------------------------------------------------------- degenerate inputs


def _degenerate_cases():
    m = _series(9, s=20)
    const = m.copy()
    const[:, 1] = 0.25  # a constant series: zero variance
    zero = m.copy()
    zero[:, 2] = 0.0  # an all-zero series: zero mean
    both = m.copy()
    both[:, 0] = 1.0
    both[:, 2] = 0.0  # two degenerate series: C has a repeated zero eigenvalue
    return {"constant": (const, "constant"), "zero_mean": (zero, "zero mean"),
            "both": (both, "constant")}


@pytest.mark.parametrize("case", ["constant", "zero_mean", "both"])
@pytest.mark.parametrize("reduction", REDUCTIONS)
def test_degenerate_series_finite_with_warning(case, reduction):
    m, msg = _degenerate_cases()[case]
    with pytest.warns(RuntimeWarning) as rec:
        z = objective.z_per_cycle(jnp.asarray(m), reduction)
        z = np.asarray(jax.block_until_ready(z))
    assert any(msg in str(w.message) for w in rec), [str(w.message) for w in rec]
    assert np.all(np.isfinite(z)), z
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        g = jax.grad(lambda x: objective.total_z(x, reduction))(jnp.asarray(m))
        g = np.asarray(jax.block_until_ready(g))
    assert np.all(np.isfinite(g)), g


def test_zero_mean_series_is_left_unscaled():
    m, _ = _degenerate_cases()["zero_mean"]
    with pytest.warns(RuntimeWarning):
        ref = objective.reference_from(jnp.asarray(m))
    assert float(ref.mean[2]) == 1.0
    np.testing.assert_allclose(np.asarray(ref.cov)[2], 0.0, atol=0)


def test_healthy_series_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        jax.block_until_ready(objective.z_per_cycle(jnp.asarray(_series(10)), "l1_decoupled"))


# --------------------------------------------------------------------------- safe_eigh


def _sym(a):
    return 0.5 * (a + a.T)


def _spd(seed, lam):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q @ np.diag(lam) @ Q.T


_W = jnp.asarray([[1.0, 2.0, 0.5], [0.3, 1.5, 2.5], [2.0, 0.7, 1.1]])


def _f_vec(C):
    # Sign-invariant function of the eigenvectors (and eigenvalues).
    lam, V = objective.safe_eigh(C)
    return jnp.sum(_W * V * V * (1.0 + lam[None, :]))


def _f_mat(C):
    # A matrix function V diag(g(lam)) V^T, weighted.
    lam, V = objective.safe_eigh(C)
    return jnp.sum(_W * (V @ jnp.diag(jnp.exp(lam)) @ V.T))


def _f_spectral(C):
    lam, _ = objective.safe_eigh(C)
    return jnp.sum(jnp.log1p(lam) * lam)


def _fd_directional(f, C, D, h=1e-6):
    return (float(f(C + h * D)) - float(f(C - h * D))) / (2 * h)


@pytest.mark.parametrize("f", [_f_vec, _f_mat, _f_spectral], ids=["vec", "mat", "spectral"])
def test_safe_eigh_gradient_matches_fd_distinct(f):
    C = jnp.asarray(_spd(0, [0.5, 1.3, 2.9]))
    g = np.asarray(jax.grad(f)(C))
    rng = np.random.default_rng(1)
    for _ in range(3):
        D = _sym(rng.normal(size=(3, 3)))
        fd = _fd_directional(f, C, jnp.asarray(D))
        assert float(np.sum(g * D)) == pytest.approx(fd, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("lam", [[1.0, 1.0, 2.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.3]])
def test_safe_eigh_gradient_finite_repeated(lam):
    C = jnp.asarray(_spd(2, lam))
    for f in (_f_vec, _f_mat, _f_spectral):
        g = np.asarray(jax.grad(f)(C))
        assert np.all(np.isfinite(g)), (f.__name__, g)
        assert np.max(np.abs(g)) < 1e3, (f.__name__, g)
    # Plain eigh's derivative blows up here (1 / (l_j - l_i) at a rounding-level gap, or 1/0):
    # the reason safe_eigh exists.
    g_plain = np.asarray(jax.grad(lambda C: jnp.sum(_W * jnp.linalg.eigh(C)[1] ** 2))(C))
    assert not (np.all(np.isfinite(g_plain)) and np.max(np.abs(g_plain)) < 1e8), g_plain


def test_safe_eigh_spectral_gradient_exact_at_repeated():
    # A symmetric function of the eigenvalues is smooth even where they repeat: sum g(lam) =
    # tr g(C), gradient V diag(g'(lam)) V^T, and safe_eigh's eigenvalue derivative gives it.
    C = jnp.asarray(_spd(3, [1.0, 1.0, 2.0]))
    g = np.asarray(jax.grad(_f_spectral)(C))
    rng = np.random.default_rng(4)
    for _ in range(3):
        D = _sym(rng.normal(size=(3, 3)))
        fd = _fd_directional(_f_spectral, C, jnp.asarray(D), h=1e-5)
        assert float(np.sum(g * D)) == pytest.approx(fd, rel=1e-6)


def test_z_gradient_through_self_reference_matches_fd():
    # Reference computed from the series itself: the gradient flows through C's eigenvectors.
    m = jnp.asarray(_series(11, s=30))
    for red in ("l1_decoupled", "principal", "variance_weighted"):
        f = lambda x: objective.total_z(x, red)  # noqa: E731
        g = np.asarray(jax.grad(f)(m))
        rng = np.random.default_rng(12)
        D = jnp.asarray(rng.normal(size=m.shape) * np.asarray(m))
        h = 1e-6
        fd = (float(f(m + h * D)) - float(f(m - h * D))) / (2 * h)
        assert float(np.sum(g * np.asarray(D))) == pytest.approx(fd, rel=1e-6), red
