"""Forward kinematics and the geometric Jacobian of a `DHRobot`, for one configuration.

Batch with ``jax.vmap`` (over configurations, or over robots: a `DHRobot` whose leaves carry a
leading batch axis). The chain is unrolled in Python over joints and composed column by column
(``x, y, z`` axes and origin ``p`` as (3,) arrays) rather than by 4x4 matrix products: XLA:CPU
turns the resulting elementwise code into one fused loop, which is what makes batched FK fast
(PERF_NOTES). The Jacobian reuses the same per-joint frames, never recomputing the chain per
column.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .geometry import safe_norm
from .robot import DHRobot


class Frame(NamedTuple):
    """A rigid frame as its axes and origin in the world: each (3,)."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    p: jax.Array


def _frame_from_transform(T) -> Frame:
    return Frame(T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3])


def _frame_to_transform(f: Frame):
    R_p = jnp.stack([f.x, f.y, f.z, f.p], axis=1)
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=R_p.dtype)
    return jnp.concatenate([R_p, bottom], axis=0)


def _apply(f: Frame, T) -> Frame:
    """``f`` composed with a constant transform ``T`` (4, 4) on the right."""
    x = f.x * T[0, 0] + f.y * T[1, 0] + f.z * T[2, 0]
    y = f.x * T[0, 1] + f.y * T[1, 1] + f.z * T[2, 1]
    z = f.x * T[0, 2] + f.y * T[1, 2] + f.z * T[2, 2]
    p = f.p + f.x * T[0, 3] + f.y * T[1, 3] + f.z * T[2, 3]
    return Frame(x, y, z, p)


def _link(convention: str, f: Frame, ct, st, ca, sa, a, d):
    """One link: ``(axis z, point on the axis, frame after the link)`` for joint angle (ct, st).

    Standard DH: link i is ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, joint i turns about the z axis of
    frame i-1. Modified DH: link i is ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``, joint i turns about the
    z axis reached after ``Rx Tx``.
    """
    if convention == "standard":
        u = ct * f.x + st * f.y
        v = -st * f.x + ct * f.y
        nf = Frame(u, ca * v + sa * f.z, -sa * v + ca * f.z, f.p + d * f.z + a * u)
        return f.z, f.p, nf
    y1 = ca * f.y + sa * f.z
    z1 = -sa * f.y + ca * f.z
    p1 = f.p + a * f.x
    nf = Frame(ct * f.x + st * y1, -st * f.x + ct * y1, z1, p1 + d * z1)
    return z1, p1, nf


def _link_params(robot: DHRobot, q):
    theta = q + robot.offset
    return (jnp.cos(theta), jnp.sin(theta), jnp.cos(robot.alpha), jnp.sin(robot.alpha),
            robot.a, robot.d)


def _chain(robot: DHRobot, q):
    """Per-joint axes and axis points, and the frame after each link (lists of n), unrolled."""
    params = _link_params(robot, q)
    f = _frame_from_transform(robot.base)
    axes, points, frames = [], [], []
    for i in range(robot.n):
        z, p, f = _link(robot.convention, f, *(x[i] for x in params))
        axes.append(z)
        points.append(p)
        frames.append(f)
    return axes, points, frames


def _chain_scan(robot: DHRobot, q):
    """The same chain as a ``lax.scan`` over joints: ``(last frame, axes (n, 3), points (n, 3))``.

    A rolled loop compiles to one link's code instead of n, which cuts the compile time of
    gradients through the Jacobian (used inside the planner's scan) about five-fold, and batches
    as fast as the unrolled chain (PERF_NOTES: 1.2 M vs 0.8 M Jacobians/s).
    """
    def body(f, x):
        z, p, nf = _link(robot.convention, f, *x)
        return nf, (z, p)

    f, (axes, points) = jax.lax.scan(body, _frame_from_transform(robot.base),
                                     _link_params(robot, q))
    return f, axes, points


def link_frames(robot: DHRobot, q):
    """World transforms of the base and of every link frame: (n + 1, 4, 4); tool not applied."""
    _, _, frames = _chain(robot, q)
    return jnp.stack([robot.base] + [_frame_to_transform(f) for f in frames])


def forward_kinematics(robot: DHRobot, q):
    """World-to-end-effector transform ``T_world_ee`` (4, 4) at joint variables ``q`` (n,) rad."""
    _, _, frames = _chain(robot, q)
    return _frame_to_transform(_apply(frames[-1], robot.tool))


def ee_position(robot: DHRobot, q):
    """End-effector position (3,) in metres: the translation of :func:`forward_kinematics`."""
    _, _, frames = _chain(robot, q)
    return _apply(frames[-1], robot.tool).p




def geometric_jacobian(robot: DHRobot, q):
    """Geometric Jacobian in the world (base) frame, (6, n), rows ``[v; omega]``.

    The same quantity as roboticstoolbox-python's ``jacob0``: column i is
    ``[z_i x (p_ee - p_i); z_i]`` for revolute joint i with world axis ``z_i`` through ``p_i``.
    """
    return fk_and_jacobian(robot, q)[1]


def fk_and_jacobian(robot: DHRobot, q):
    """``(forward_kinematics(robot, q), geometric_jacobian(robot, q))`` from one pass of the chain."""
    f, axes, points = _chain_scan(robot, q)
    ee = _apply(f, robot.tool)
    Jv = jnp.cross(axes, ee.p[None, :] - points).T
    return _frame_to_transform(ee), jnp.concatenate([Jv, axes.T], axis=0)


def reach_bound(robot: DHRobot) -> float:
    """An upper bound (metres) on the distance from the base origin to the end-effector.

    Each link moves the origin by at most ``sqrt(a^2 + d^2)``; the tool by its offset. Norms are
    zero-safe: a joint with ``a = d = 0`` (the Panda's) or a pure-rotation tool would otherwise
    give a NaN gradient.
    """
    link = jnp.sum(safe_norm(jnp.stack([robot.a, robot.d], axis=-1)))
    return link + safe_norm(robot.tool[:3, 3])
