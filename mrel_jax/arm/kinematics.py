"""Forward kinematics and the geometric Jacobian of a `DHRobot`, for one configuration.

Batch with ``jax.vmap`` (over configurations, or over robots: a `DHRobot` whose leaves carry a
leading batch axis). The chain is written once per direction:

  * ``_carry_to_base``: the tool's point (and, for the full frame, its three axes) carried
    through the links right to left, tool to base. A carried point costs a third of the
    arithmetic of composing frames, and XLA:CPU fuses the elementwise chain into one loop
    without recomputing it per output element (docs/performance.md). `ee_position` carries the
    point alone (the Monte Carlo kernel's inner function); `forward_kinematics` the full frame.
  * ``_link``: one link composed base to tip as columns (axes and origin as (3,) arrays), run
    as a ``lax.scan`` over joints: the per-joint axes and axis points that the Jacobian needs,
    and the link frames.

Sines and cosines of the joint angles come from `_numerics.sincos` (one shared range
reduction).

The public functions are jitted: called eagerly (a notebook, a host-side check) the scan would
otherwise be traced and compiled again on every call, since its body is a new closure each time.
Inside a user's jit or vmap they are inlined as usual.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._numerics import sincos, sqrt0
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


def _check_q(robot: DHRobot, q):
    q = jnp.asarray(q)
    if q.shape != (robot.n,):
        raise ValueError(f"q: expected shape ({robot.n},), one joint variable per joint in "
                         f"radians, got shape {q.shape}")
    return q


def _trig(robot: DHRobot, q):
    """``(sin theta, cos theta, sin alpha, cos alpha)``, each (n,), theta = q + offset."""
    st, ct = sincos(q + robot.offset)
    return st, ct, jnp.sin(robot.alpha), jnp.cos(robot.alpha)


def _carry_to_base(robot: DHRobot, trig, point, directions=()):
    """Apply links n..1, then the base, to ``point`` (x, y, z) and to each direction (x, y, z)
    given in the flange frame; returns ``(point, directions)`` in the world, component-wise.

    Standard DH link i is ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, modified ``Rx(alpha) Tx(a)
    Rz(theta) Tz(d)``; applied to a vector right to left, directions skip the translations.
    """
    st, ct, sa, ca = trig
    vecs = [point, *directions]
    for i in reversed(range(robot.n)):
        out = []
        for k, (x, y, z) in enumerate(vecs):
            moves = k == 0  # only the point is translated
            if robot.convention == "standard":
                y, z = ca[i] * y - sa[i] * z, sa[i] * y + ca[i] * z
                if moves:
                    x, z = x + robot.a[i], z + robot.d[i]
                x, y = ct[i] * x - st[i] * y, st[i] * x + ct[i] * y
            else:
                if moves:
                    z = z + robot.d[i]
                x, y = ct[i] * x - st[i] * y, st[i] * x + ct[i] * y
                if moves:
                    x = x + robot.a[i]
                y, z = ca[i] * y - sa[i] * z, sa[i] * y + ca[i] * z
            out.append((x, y, z))
        vecs = out
    B = robot.base
    world = []
    for k, (x, y, z) in enumerate(vecs):
        t = (B[0, 3], B[1, 3], B[2, 3]) if k == 0 else (0.0, 0.0, 0.0)
        world.append((B[0, 0] * x + B[0, 1] * y + B[0, 2] * z + t[0],
                      B[1, 0] * x + B[1, 1] * y + B[1, 2] * z + t[1],
                      B[2, 0] * x + B[2, 1] * y + B[2, 2] * z + t[2]))
    return world[0], world[1:]


@jax.jit
def ee_position_xyz(robot: DHRobot, q):
    """`ee_position` as three scalars ``(x, y, z)``: the Monte Carlo kernel's form (a stack then
    split again would cost XLA:CPU a fusion)."""
    q = _check_q(robot, q)
    T = robot.tool
    p, _ = _carry_to_base(robot, _trig(robot, q), (T[0, 3], T[1, 3], T[2, 3]))
    return p


@jax.jit
def ee_position(robot: DHRobot, q):
    """End-effector position (3,) in metres at joint variables ``q`` (n,) rad."""
    return jnp.stack(ee_position_xyz(robot, q))


@jax.jit
def forward_kinematics(robot: DHRobot, q):
    """World-to-end-effector transform ``T_world_ee`` (4, 4) at joint variables ``q`` (n,) rad."""
    q = _check_q(robot, q)
    T = robot.tool
    # The barrier makes XLA:CPU compute the sines once per configuration: fused into the (4, 4)
    # output they were recomputed per element (docs/performance.md §2.3; 2x10^5 configurations:
    # 5.2-6.3x -> 6.9-7.2x NumPy in the same process).
    trig = jax.lax.optimization_barrier(_trig(robot, q))
    p, (x, y, z) = _carry_to_base(robot, trig, (T[0, 3], T[1, 3], T[2, 3]),
                                  [(T[0, c], T[1, c], T[2, c]) for c in range(3)])
    return _frame_to_transform(Frame(jnp.stack(x), jnp.stack(y), jnp.stack(z), jnp.stack(p)))


def _apply(f: Frame, T) -> Frame:
    """``f`` composed with a constant transform ``T`` (4, 4) on the right."""
    x = f.x * T[0, 0] + f.y * T[1, 0] + f.z * T[2, 0]
    y = f.x * T[0, 1] + f.y * T[1, 1] + f.z * T[2, 1]
    z = f.x * T[0, 2] + f.y * T[1, 2] + f.z * T[2, 2]
    p = f.p + f.x * T[0, 3] + f.y * T[1, 3] + f.z * T[2, 3]
    return Frame(x, y, z, p)


def _link(convention: str, f: Frame, st, ct, sa, ca, a, d):
    """One link base to tip: ``(axis z, point on the axis, frame after the link)``.

    Standard DH: joint i turns about the z axis of frame i-1. Modified DH: about the z axis
    reached after ``Rx(alpha) Tx(a)``.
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


def _chain_scan(robot: DHRobot, q, frames: bool = False):
    """The chain base to tip as a ``lax.scan`` over joints: ``(last frame, axes (n, 3), points
    (n, 3), frames or None)``; the link frames only when asked (an output per joint costs the
    Jacobian time). A rolled loop compiles one link's code instead of n, which cuts the compile
    time of gradients through the Jacobian (inside the planner's scan) several-fold."""
    def body(f, x):
        z, p, nf = _link(robot.convention, f, *x)
        return nf, (z, p, nf) if frames else (z, p)

    f, out = jax.lax.scan(body, _frame_from_transform(robot.base),
                          (*_trig(robot, q), robot.a, robot.d))
    return (f, *out) if frames else (f, *out, None)


@jax.jit
def link_frames(robot: DHRobot, q):
    """World transforms of the base and of every link frame: (n + 1, 4, 4); tool not applied."""
    q = _check_q(robot, q)
    _, _, _, frames = _chain_scan(robot, q, frames=True)
    T = jax.vmap(_frame_to_transform)(frames)
    return jnp.concatenate([robot.base[None], T], axis=0)


@jax.jit
def geometric_jacobian(robot: DHRobot, q):
    """Geometric Jacobian in the world (base) frame, (6, n), rows ``[v; omega]``.

    The same quantity as roboticstoolbox-python's ``jacob0``: column i is
    ``[z_i x (p_ee - p_i); z_i]`` for revolute joint i with world axis ``z_i`` through ``p_i``.
    """
    return fk_and_jacobian(robot, q)[1]


@jax.jit
def fk_and_jacobian(robot: DHRobot, q):
    """``(forward_kinematics(robot, q), geometric_jacobian(robot, q))`` from one pass of the chain."""
    q = _check_q(robot, q)
    f, axes, points, _ = _chain_scan(robot, q)
    ee = _apply(f, robot.tool)
    Jv = jnp.cross(axes, ee.p[None, :] - points).T
    return _frame_to_transform(ee), jnp.concatenate([Jv, axes.T], axis=0)


def reach_bound(robot: DHRobot) -> float:
    """An upper bound (metres) on the distance from the base origin to the end-effector.

    Each link moves the origin by at most ``sqrt(a^2 + d^2)``; the tool by its offset. Norms are
    zero-safe: a joint with ``a = d = 0`` (the Panda's) or a pure-rotation tool would otherwise
    give a NaN gradient.
    """
    link = jnp.sum(sqrt0(robot.a * robot.a + robot.d * robot.d))
    return link + safe_norm(robot.tool[:3, 3])
