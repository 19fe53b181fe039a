"""Covariance reduction of the three indexes to one objective Z (eq. 14-17).

The magnitude series ``x_k = [|dP_k|, |dV_k|, |dF_k|]`` (k = 1..s) are scaled by their means
(eq. 14, "average processing", making them dimensionless), ``C`` is the unbiased 3x3 covariance
of the scaled series (eq. 15-16) and ``M`` its eigenvectors.

Reductions, chosen by name (docs/paper_reading.md):
  ``"literal"``            eq. 17 as printed, ``Z_k = |M y_k|`` with the Euclidean norm. M is
                           orthogonal, so this equals ``|y_k|``: C plays no part (tested).
  ``"l1_decoupled"``       ``Z_k = sum_i |(M^T y_k)_i|``: the 1-norm of the decoupled indexes.
                           The paper preset's choice: eq. 17 with the one change that makes M
                           matter.
  ``"principal"``          ``Z_k = |m_1^T y_k|``: the component on C's first principal axis.
  ``"variance_weighted"``  ``Z_k = sqrt(y_k^T C y_k / tr C)``: components weighted by their
                           eigenvalues; smooth and needs no eigenvectors.

The scaling means and C form a `Reference`. Eq. 14-16 take them from the path being scored; to
compare different weights (Fig. 2's per-cycle argmin, any optimiser) they must be common, or a
path whose errors all shrink by one factor would score the same. So the default reference is the
w = 0 baseline path's (``reference_from``); ``reference=None`` gives the literal per-path form.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._numerics import sqrt0

REDUCTIONS = ("literal", "l1_decoupled", "principal", "variance_weighted")
DEFAULT_REDUCTION = "l1_decoupled"
_TINY = 1e-300


class Reference(NamedTuple):
    """Scaling means (3,) in the indexes' units (m, m/s, N), the scaled series' covariance C
    (3, 3), its eigenvalues (3,) ascending and eigenvectors M (3, 3) (columns)."""

    mean: jax.Array
    cov: jax.Array
    eigenvalues: jax.Array
    eigenvectors: jax.Array


@jax.custom_jvp
def safe_eigh(C):
    """``jnp.linalg.eigh`` whose derivative is finite when eigenvalues repeat.

    The eigenvector derivative has ``1 / (l_j - l_i)`` terms; within a repeated eigenvalue the
    eigenvectors are not unique and those terms are set to 0 (the derivative of one valid choice
    of basis, the usual degenerate-perturbation convention).
    """
    return jnp.linalg.eigh(C)


@safe_eigh.defjvp
def _safe_eigh_jvp(primals, tangents):
    (C,), (dC,) = primals, tangents
    lam, V = jnp.linalg.eigh(C)
    dC = 0.5 * (dC + dC.T)
    A = V.T @ dC @ V
    gap = lam[None, :] - lam[:, None]
    scale = jnp.maximum(jnp.max(jnp.abs(lam)), 1.0)
    close = jnp.abs(gap) <= 1e-9 * scale
    F = jnp.where(close, 0.0, 1.0 / jnp.where(close, 1.0, gap))
    return (lam, V), (jnp.diagonal(A), V @ (F * A))


def _warn(flags):
    if bool(flags[0]):
        warnings.warn(
            "objective: an index series has zero mean; it is left unscaled (scale 1) instead of "
            "dividing by zero", RuntimeWarning, stacklevel=2)
    if bool(flags[1]):
        warnings.warn(
            "objective: an index series is constant (zero variance); its covariance row is zero "
            "and its eigenvector is arbitrary", RuntimeWarning, stacklevel=2)


def reference_from(magnitudes) -> Reference:
    """Means, covariance and eigen-decomposition of a magnitude series (s, 3) (eq. 14-16).

    Degenerate series give a defined result and a ``RuntimeWarning``, never NaN: a zero-mean
    series is left unscaled, a constant series has a zero covariance row.
    """
    s = magnitudes.shape[0]
    if s < 2:
        raise ValueError(f"magnitudes: need at least 2 cycles for a covariance, got {s}")
    mean = jnp.mean(magnitudes, axis=0)
    zero_mean = mean <= _TINY
    scale = jnp.where(zero_mean, 1.0, mean)
    y = magnitudes / scale[None, :]
    yc = y - jnp.mean(y, axis=0)[None, :]
    cov = yc.T @ yc / (s - 1)
    var = jnp.diagonal(cov)
    jax.debug.callback(_warn, jnp.stack([jnp.any(zero_mean), jnp.any(var <= 1e-28)]))
    lam, V = safe_eigh(cov)
    return Reference(scale, cov, lam, V)


def z_per_cycle(magnitudes, reduction: str = DEFAULT_REDUCTION, reference: Reference | None = None):
    """Z for each cycle, (s,), from the index magnitudes (s, 3) (eq. 17 and the variants above).

    reference: the common scaling (see the module docstring); ``None`` computes it from
    ``magnitudes`` itself (the literal per-path reading of eq. 14-16).
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction: must be one of {REDUCTIONS}, got {reduction!r}")
    ref = reference_from(magnitudes) if reference is None else reference
    y = magnitudes / ref.mean[None, :]
    if reduction == "variance_weighted":
        tr = jnp.trace(ref.cov)
        q = jnp.einsum("ki,ij,kj->k", y, ref.cov, y) / jnp.where(tr > _TINY, tr, 1.0)
        # With tr C = 0 (all series constant) the weighting is undefined: fall back to |y|.
        q = jnp.where(tr > _TINY, q, jnp.sum(y * y, axis=1))
        return sqrt0(q)
    u = y @ ref.eigenvectors  # (M^T y_k) for each k: the decoupled indexes
    if reduction == "literal":
        return sqrt0(jnp.sum(u * u, axis=1))
    if reduction == "l1_decoupled":
        return jnp.sum(jnp.abs(u), axis=1)
    return jnp.abs(u[:, -1])  # principal: eigh sorts ascending, the largest is last


def total_z(magnitudes, reduction: str = DEFAULT_REDUCTION, reference: Reference | None = None):
    """The path's total objective: the sum of Z over its cycles (scalar)."""
    return jnp.sum(z_per_cycle(magnitudes, reduction, reference))
