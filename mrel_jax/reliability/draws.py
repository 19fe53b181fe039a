"""Standard-normal draws and the joint errors made of them.

Error models (``sampling``; the paper does not say how errors are drawn, docs/paper_reading.md).
With ``z`` standard normals and ``s_k = joint_std[k]`` the per-joint standard deviation at
cycle k:
  ``"systematic"``   e_k = s_k * z            one draw per run and joint, scaled each cycle;
  ``"white"``        e_k = s_k * z_k          an independent draw each cycle;
  ``"random_walk"``  e_k = sum_{i<=k} s_i z_i errors accumulate: the increment at cycle i has
                     std s_i, so e_k has std sqrt(sum_{i<=k} s_i^2) (not s_k).

Normals come from Box-Muller on random bits (`box_muller`): faster than ``jax.random.normal``
in float64 on CPU, and cheaper to compile (docs/performance.md §5).
Run r of a Monte Carlo draws from ``fold_in(key, r)`` alone, so its draws do not depend on how
runs are chunked or batched.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from .._numerics import sincos
from .._types import as_key
from .._validate import integer

SAMPLINGS = ("systematic", "white", "random_walk")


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


def draw_shape(sampling: str, cycles: int, joints: int) -> tuple:
    """The shape of one run's standard normals: (joints,) for ``"systematic"``, else
    (cycles, joints)."""
    return (joints,) if sampling == "systematic" else (cycles, joints)


def box_muller(bits, precision: int = 32):
    """Standard normals from uint64 random words (Box-Muller: exact normals from uniforms).

    ``precision=32``: ``bits`` (m,), one word per pair, 2m normals; the high 32 bits set the
    radius, the low 32 the angle. With u1 = (hi + 1/2) 2^-32 the largest |z| is 6.76: the tail
    beyond it (probability 1.4e-11 per draw) is lost, which plain Monte Carlo never resolves.
    ``precision=53``: ``bits`` (2, m), two words per pair, 53-bit uniforms: the largest radius
    is sqrt(-2 log 2^-54) = 8.65, the tail lost below 1e-17 per draw, as the rare-event
    estimators need (their proposals reach far into the tails).
    Returns (2m,): the m cosines, then the m sines.
    """
    if precision == 32:
        hi = jnp.right_shift(bits, jnp.uint64(32)).astype(jnp.float64)
        lo = jnp.bitwise_and(bits, jnp.uint64(0xFFFFFFFF)).astype(jnp.float64)
        radius = jnp.sqrt(-2.0 * jnp.log((hi + 0.5) * 2.0**-32))
        s, c = sincos((2.0 * math.pi * 2.0**-32) * lo)
        return jnp.concatenate([radius * c, radius * s])
    if precision == 53:
        u = (jnp.right_shift(bits, jnp.uint64(11)).astype(jnp.float64) + 0.5) * 2.0**-53
        radius = jnp.sqrt(-2.0 * jnp.log(u[0]))
        angle = (2.0 * math.pi) * u[1]
        return jnp.concatenate([radius * jnp.cos(angle), radius * jnp.sin(angle)])
    raise ValueError(f"precision: must be 32 or 53, got {precision!r}")


def normals(key, shape, precision: int = 53):
    """Standard normals of ``shape`` float64 from one key (`box_muller` at ``precision``)."""
    size = math.prod(shape)
    pairs = (size + 1) // 2
    if precision == 32:
        bits = jax.random.bits(key, (pairs,), jnp.uint64)
    else:
        bits = jax.random.bits(key, (2, pairs), jnp.uint64)
    return box_muller(bits, precision)[:size].reshape(shape)


def run_normals(key, run_index, shape):
    """Standard normals of one Monte Carlo run, ``shape``; run r's draws depend on (key, r)
    only."""
    return normals(jax.random.fold_in(key, run_index), shape, precision=32)


@functools.partial(jax.jit, static_argnums=(2, 3))
def chunk_normals(key, start, chunk_size: int, shape: tuple):
    """Standard normals (chunk_size,) + shape of runs ``start .. start + chunk_size`` (start a
    traced int64: one program for every chunk)."""
    return jax.vmap(lambda r: run_normals(key, r, shape))(start + jnp.arange(chunk_size,
                                                                           dtype=jnp.int64))


def standard_normal_draws(key, runs: int, cycles: int, joints: int, *, first_run: int = 0):
    """Standard normals (runs, cycles, joints) float64, the draws `monte_carlo` makes from ``key``.

    Run r uses ``fold_in(key, first_run + r)`` alone, so its draws do not depend on how runs are
    chunked. ``monte_carlo(..., key=k)`` equals ``monte_carlo(..., draws=standard_normal_draws(k,
    runs, cycles, joints))``; for ``"systematic"`` it uses ``standard_normal_draws(k, runs, 1,
    joints)[:, 0]``. Pass the same draws to two calls for common random numbers.
    """
    key = as_key(key)
    for name, v in (("runs", runs), ("cycles", cycles), ("joints", joints)):
        integer(name, v, low=1)
    integer("first_run", first_run, low=0)
    return chunk_normals(key, jnp.asarray(first_run, dtype=jnp.int64), runs, (cycles, joints))
