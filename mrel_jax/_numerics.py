"""Small numerical kernels shared by every stage: zero-safe roots and norms, backward
differences, a sine/cosine pair with one shared range reduction, a map in chunks that keeps
batched LAPACK calls under the size jaxlib splits over threads, and a fixed-count bisection.

Each has one definition here and the stages import it, so that every stage agrees on the
gradient at zero and on the first row of a difference.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def sqrt0(x):
    """``sqrt(x)`` for ``x >= 0`` whose gradient is finite (zero) at 0 (double ``where``)."""
    pos = ~(x <= 0)  # True for NaN: sqrt0(NaN) is NaN, never 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def sq3(x, y, z):
    """``x^2 + y^2 + z^2`` written out: XLA:CPU runs a reduction over a size-3 axis several
    times slower (docs/performance.md §4.1)."""
    return x * x + y * y + z * z


def norm3(v):
    """Euclidean norm over a trailing axis of size 3, zero-safe (see `sq3`, `sqrt0`)."""
    return sqrt0(sq3(v[..., 0], v[..., 1], v[..., 2]))


def norm(v, axis=-1):
    """Euclidean norm over ``axis``, zero-safe (`sqrt0` of the sum of squares: a zero gradient
    at 0, NaN for a NaN vector). For a trailing axis of size 3 in a hot kernel use `norm3`."""
    return sqrt0(jnp.sum(v * v, axis=axis))


def backward_difference(x, dt_s, *, before=None):
    """``(x_k - x_{k-1}) / dt`` along axis 0, one row per row of ``x``.

    ``before``: the row preceding ``x[0]``. ``None`` drops the first row (result has one row
    fewer: the derivative between given rows); an array is used as ``x_{-1}`` (``zeros`` for a
    motion that starts from rest, ``x[0]`` for a quantity steady before the first row).
    """
    if before is None:
        return (x[1:] - x[:-1]) / dt_s
    prev = jnp.concatenate([jnp.asarray(before, dtype=x.dtype)[None], x[:-1]], axis=0)
    return (x - prev) / dt_s


# Cephes' three-part split of pi/2: n * _PIO2_1 is exact for |n| < 2^29, so the reduction is
# accurate to float64 rounding for |x| up to about 1e8 rad.
_PIO2_1 = 2.0 * 7.85398125648498535156e-1
_PIO2_2 = 2.0 * 3.77489470793079817668e-8
_PIO2_3 = 2.0 * 2.69515142907905952645e-15
# Cephes' minimax polynomials for sin and cos on [-pi/4, pi/4] (relative error < 2.2e-16).
_SIN_COEF = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
             -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_COEF = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
             2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


# float32: Cephes' sinf/cosf (single-precision minimax polynomials on [-pi/4, pi/4]) and a
# three-part split of pi/2 exact in float32 (accurate for |x| up to about 1e4 rad).
_PIO2F = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN_COEF_F = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_COEF_F = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)


def _horner(coef, x):
    acc = coef[0]
    for c in coef[1:]:
        acc = acc * x + c
    return acc


@jax.custom_jvp
def sincos(x):
    """``(sin(x), cos(x))`` with one shared range reduction; elementwise, any shape.

    XLA:CPU reduces the argument separately for ``jnp.sin`` and ``jnp.cos``; sharing it makes the
    pair several times cheaper (docs/performance.md §4.1), which matters in the Monte Carlo
    kernel (one pair per run, cycle and joint). float64: within 1 ulp of ``jnp.sin``/``jnp.cos``
    for |x| < 1e8 rad; float32: within a few ulp for |x| < 1e4 rad (Cephes' single-precision
    polynomials). Other dtypes fall back to
    ``jnp.sin``/``jnp.cos``. The derivative is the exact ``(cos, -sin)``.
    """
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        pio2, sin_coef, cos_coef = (_PIO2_1, _PIO2_2, _PIO2_3), _SIN_COEF, _COS_COEF
    elif x.dtype == jnp.float32:
        pio2, sin_coef, cos_coef = _PIO2F, _SIN_COEF_F, _COS_COEF_F
    else:
        return jnp.sin(x), jnp.cos(x)
    n = jnp.round(x * (2.0 / math.pi))
    r = ((x - n * pio2[0]) - n * pio2[1]) - n * pio2[2]
    rr = r * r
    s = r + r * rr * _horner(sin_coef, rr)
    c = 1.0 - 0.5 * rr + rr * rr * _horner(cos_coef, rr)
    quadrant = n.astype(jnp.int32) & 3
    odd = (quadrant & 1) == 1
    s1 = jnp.where(odd, c, s)
    c1 = jnp.where(odd, s, c)
    sin_x = jnp.where(quadrant >= 2, -s1, s1)
    cos_x = jnp.where((quadrant == 1) | (quadrant == 2), -c1, c1)
    return sin_x, cos_x


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


# jaxlib 0.10.0 to 0.11.0's LAPACK kernels (jaxlib/cpu/lapack_kernels.cc,
# GetLapackBatchChunkSize) split a batch whose estimated cost is past 2x10^5 flops over XLA:CPU's
# intra-op thread pool, and the calling pool thread blocks until the pieces are done: a call
# splits when its batch exceeds ceil(2x10^5 / cost per matrix). When as many split calls run at
# once as the pool has threads (two on a two-core machine), every thread waits and the program
# never finishes (docs/performance.md, §9). Split calls that depend on each other run one after
# the other and are safe; independent ones in one program are the hazard (the gradient of a
# pseudo-inverse batched over a long path's rows; the rare-event geometry of a long path).
# Mapped over chunks of rows, each call holds one chunk's matrices, and every matrix goes
# through the same LAPACK routines as in one call.
#
# LAPACK_ROWS: the rows per call where a stage batches LAPACK over a path's rows. A 6 x n
# pseudo-inverse and its derivative cost at most 36 n flops per matrix (a triangular solve with
# n right-hand sides: 252 for 7 joints), so 512 stay unsplit for up to 10 joints; paths of up to
# 512 cycles (the paper's 400) keep the one batched call.
LAPACK_ROWS = 512


def map_in_chunks(f, xs, max_rows: int):
    """``f(xs)`` for a function ``f`` batched over the leading axis of the pytree ``xs``, in
    ``ceil(k / max_rows)`` equal chunks of at most ``max_rows`` rows (``jax.lax.map``); one call
    when the k rows fit. The last chunk is filled up with copies of the last row, sliced off
    again, so the program holds one copy of ``f`` (and of its derivative), inside the loop."""
    k = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if k <= max_rows:
        return f(xs)
    chunks = -(-k // max_rows)
    size = -(-k // chunks)

    def split(x):
        x = jnp.pad(x, [(0, chunks * size - k)] + [(0, 0)] * (x.ndim - 1), mode="edge")
        return x.reshape((chunks, size) + x.shape[1:])

    out = jax.lax.map(f, jax.tree_util.tree_map(split, xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((chunks * size,) + y.shape[2:])[:k], out)


def bisect(root_above, lo, hi, iterations: int):
    """Bisection of a bracket ``[lo, hi]`` (arrays, elementwise) in ``iterations`` fixed
    halvings: ``root_above(mid)`` says where the root lies above ``mid``. Returns the last
    ``(lo, hi)``. A fixed count rather than a tolerance: one traced loop, the same work for
    every element."""

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        above = root_above(mid)
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    return jax.lax.fori_loop(0, iterations, body, (lo, hi))
