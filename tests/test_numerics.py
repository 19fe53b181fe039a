"""Shared numerics (`mrel_jax._numerics`): the one sine-cosine range reduction against NumPy in
float64 and float32, with its exact derivative; the fixed-count bisection against known roots."""

import jax
import jax.numpy as jnp
import numpy as np

import mrel_jax  # noqa: F401  (float64)
from mrel_jax._numerics import bisect, sincos


def test_sincos_matches_jnp_and_has_exact_derivative():
    x = np.concatenate([np.random.default_rng(0).uniform(-60, 60, 100_000),
                        np.arange(-40, 41) * (np.pi / 4), [0.0, -0.0, 1e-300, 1e5 + 0.3]])
    s, c = sincos(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(s), np.sin(x), rtol=0, atol=4.5e-16)
    np.testing.assert_allclose(np.asarray(c), np.cos(x), rtol=0, atol=4.5e-16)
    g = jax.grad(lambda v: jnp.sum(sincos(v)[0] + 2 * sincos(v)[1]))(jnp.asarray(x[:50]))
    np.testing.assert_allclose(np.asarray(g), np.cos(x[:50]) - 2 * np.sin(x[:50]), atol=1e-15)


def test_sincos_float32_is_within_two_ulp_and_stays_float32():
    x = np.random.default_rng(1).uniform(-1e3, 1e3, 100_000).astype(np.float32)
    s, c = sincos(jnp.asarray(x))
    assert s.dtype == jnp.float32 and c.dtype == jnp.float32
    ulp = np.spacing(np.float32(1.0)) / 2  # 6e-8 near |sin| = 1, where the error is largest
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(x.astype(np.float64)),
                               rtol=0, atol=2 * ulp)
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(x.astype(np.float64)),
                               rtol=0, atol=2 * ulp)


def test_bisect_brackets_each_root_to_its_halvings():
    """Roots of x^2 = c (increasing) and of 1 / x = c (decreasing, the predicate reversed) for
    several c at once: each bracket holds its root and is (hi - lo) / 2^iterations wide."""
    c = jnp.asarray([0.5, 2.0, 3.0, 10.0])
    lo, hi = bisect(lambda m: m * m < c, jnp.zeros(4), jnp.full(4, 4.0), 30)
    assert np.all(np.asarray(lo) <= np.sqrt(c)) and np.all(np.sqrt(c) <= np.asarray(hi))
    np.testing.assert_allclose(np.asarray(hi - lo), 4.0 / 2**30, rtol=1e-12)
    lo, hi = bisect(lambda m: 1.0 / m > c, jnp.full(4, 0.01), jnp.full(4, 5.0), 40)
    np.testing.assert_allclose(np.asarray(0.5 * (lo + hi)), 1.0 / np.asarray(c), atol=5e-12)


def test_norm_is_the_euclidean_norm_with_a_zero_gradient_at_zero_and_nan_kept():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mrel_jax._numerics import norm

    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 4))
    np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x))), np.linalg.norm(x, axis=-1),
                               rtol=1e-15)
    np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x), axis=0)),
                               np.linalg.norm(x, axis=0), rtol=1e-15)
    g = jax.grad(lambda v: norm(v))(jnp.zeros(3))
    assert np.all(np.asarray(g) == 0.0)
    assert np.isnan(float(norm(jnp.array([np.nan, 0.0, 0.0]))))  # never a silent 0
