"""Explanations: which joint drives the error, and which one to calibrate first.

``error_contributions``
    The linearised position-error variance at each cycle split by joint (eq. 10 with
    independent joint errors): joint j contributes ``s_kj^2 |J_v[:, j]|^2`` of
    ``trace(J_v diag(s_k^2) J_v^T)``.
``calibration_sensitivity``
    The gradient of path reliability at a threshold, on a fixed path, with respect to each
    joint's error level (``d R / d log s_j``: the gain from making joint j's errors 1 % smaller
    is about ``-0.01`` times it) and to each geometry parameter of the arm: a DH table's ``a``,
    ``d`` (per metre), ``alpha``, ``offset`` (per radian); a chain's joint placements
    ``origin_xyz`` (per metre) and ``origin_rpy`` (per radian), (n, 3) each: the joint whose
    origin moves R most is the one to calibrate first. Uses the Gaussian approximation (no
    sampling noise) or the smoothed Monte Carlo estimate on given draws (`soft_reliability`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arm.kinematics import geometric_jacobian
from ..reliability.gaussian_ball import path_reliability
from .soft_reliability import smoothed_reliability


class Contributions(NamedTuple):
    """variance (cycles,) m^2: the linearised position-error variance; share (cycles, n): each
    joint's fraction of it (rows sum to 1); mean_share (n,): the shares averaged over cycles
    weighted by variance (each joint's share of the whole path's error variance)."""

    variance: np.ndarray
    share: np.ndarray
    mean_share: np.ndarray


@jax.jit
def contributions(robot, q_path, joint_std):
    """`error_contributions` as a pure, jittable function of one path, without the checks:
    ``(variance, share, mean_share)`` as arrays (vmap for a batch of paths)."""
    J = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, q_path)[:, :3, :]
    col = jnp.sum(J * J, axis=1)  # (cycles, n): |J_v[:, j]|^2
    per_joint = joint_std * joint_std * col
    var = jnp.sum(per_joint, axis=1)
    share = per_joint / jnp.where(var > 0, var, 1.0)[:, None]
    mean_share = jnp.sum(per_joint, axis=0) / jnp.maximum(jnp.sum(var), 1e-300)
    return var, share, mean_share


def error_contributions(robot, q_path, joint_std) -> Contributions:
    """Per-joint split of the linearised position-error variance along a path.

    q_path, joint_std (cycles, n) rad.
    """
    q_path, joint_std = jnp.asarray(q_path), jnp.asarray(joint_std)
    if q_path.ndim != 2 or q_path.shape[1] != robot.n or joint_std.shape != q_path.shape:
        raise ValueError(f"q_path, joint_std: expected two (cycles, {robot.n}) arrays, got "
                         f"{q_path.shape} and {joint_std.shape}")
    return Contributions(*(np.asarray(x) for x in contributions(robot, q_path, joint_std)))


class Sensitivity(NamedTuple):
    """reliability: the estimate at the threshold; d_log_std (n,): dR/d log s_j; d_a, d_d (n,)
    per metre; d_alpha, d_offset (n,) per radian (a DH table; None for a chain); estimate: which
    estimate was used; d_geometry: ``{field: dR/d field}`` for every geometry field of the arm
    (a DH table's a, alpha, d, offset; a chain's origin_xyz, origin_rpy (n, 3))."""

    reliability: float
    d_log_std: np.ndarray
    d_a: np.ndarray | None
    d_alpha: np.ndarray | None
    d_d: np.ndarray | None
    d_offset: np.ndarray | None
    estimate: str
    d_geometry: dict | None = None


@partial(jax.jit, static_argnames=("estimate", "sampling"))
def _sensitivity(robot, q_path, joint_std, threshold_m, width_m, draws, *, estimate, sampling):
    # One module-level jitted function (not a closure jitted per call): calls with the same
    # shapes reuse its compiled gradient.
    def R(robot, log_scale):
        std = joint_std * jnp.exp(log_scale)[None, :]
        if estimate == "gaussian":
            return path_reliability(robot, q_path, std, threshold_m)
        return smoothed_reliability(robot, q_path, std, draws, threshold_m, width_m=width_m,
                                    sampling=sampling)

    return jax.value_and_grad(R, argnums=(0, 1))(robot, jnp.zeros(robot.n, dtype=q_path.dtype))


def calibration_sensitivity(robot, q_path, joint_std, threshold_m, *, estimate="gaussian",
                            draws=None, width_m=None, sampling="white") -> Sensitivity:
    """Gradient of the path reliability at ``threshold_m`` (metres) on a fixed path.

    estimate: ``"gaussian"`` (white sampling) or ``"smoothed"`` (needs ``draws``, standard
    normals (runs, cycles, n); ``width_m`` default a tenth of the threshold).
    """
    q_path, joint_std = jnp.asarray(q_path), jnp.asarray(joint_std)
    if estimate not in ("gaussian", "smoothed"):
        raise ValueError(f"estimate: must be 'gaussian' or 'smoothed', got {estimate!r}")
    if not threshold_m > 0:
        raise ValueError(f"threshold_m: must be > 0, got {threshold_m!r}")
    if estimate == "smoothed" and draws is None:
        raise ValueError("draws: the smoothed estimate needs fixed standard-normal draws")
    # The Gaussian estimate assumes independent cycles: another sampling would get the white
    # answer under the wrong name. A width <= 0 flips or breaks the sigmoid.
    if estimate == "gaussian" and sampling != "white":
        raise ValueError(f"sampling: the gaussian estimate assumes independent cycles "
                         f"('white'), got {sampling!r}")
    if q_path.ndim != 2 or q_path.shape[1] != robot.n or joint_std.shape != q_path.shape:
        raise ValueError(f"q_path, joint_std: expected two (cycles, {robot.n}) arrays, got "
                         f"{q_path.shape} and {joint_std.shape}")
    width = 0.1 * threshold_m if width_m is None else width_m
    if not width > 0:
        raise ValueError(f"width_m: must be > 0, got {width_m!r}")

    draws = None if estimate == "gaussian" else jnp.asarray(draws)
    value, (g_robot, g_scale) = _sensitivity(robot, q_path, joint_std, float(threshold_m),
                                             float(width), draws, estimate=estimate,
                                             sampling=sampling)
    geometry = {f: np.asarray(getattr(g_robot, f)) for f in robot.GEOMETRY_FIELDS}
    dh = [geometry.get(f) for f in ("a", "alpha", "d", "offset")]
    return Sensitivity(float(value), np.asarray(g_scale), *dh, estimate, geometry)
