"""Forward kinematics and the geometric Jacobian of an arm, for one configuration.

Any `robot.Arm`: a `DHRobot` runs its own kernel (DH links, a third of a general placement's
arithmetic), a `Chain` the general one; callers never branch on the kind. Batch with
``jax.vmap`` (over configurations, or over robots: an arm whose leaves carry a leading batch
axis). Each kernel is written once per direction:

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

A `Chain` is first rewritten so that every joint turns about its frame's z axis: with ``A_i`` a
rotation taking z to joint i's axis, ``Rot(k_i, q) = A_i Rz(q) A_i^T``, so the arm is
``M_0 Rz(q_1) M_1 ... Rz(q_n) M_n`` with constant transforms ``M_0 = base P_1 A_1``,
``M_i = A_i^T P_{i+1} A_{i+1}``, ``M_n = A_n^T tool`` (`_chain_constants`): per joint a
rotation about z and one constant rigid transform.

`forward_kinematics` called with a concrete ``q`` (one eager call) runs the scan form: the
carried form's (4, 4) output is one XLA:CPU loop fusion whose every element re-evaluates the
unrolled chain of its carried direction, which costs little per configuration in a batch but
dominates one call (docs/performance.md). Traced (inside a jit, vmap or grad) it is the carried
form. The two agree to rounding.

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
from .robot import Arm, DHRobot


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


def _check_q(robot: Arm, q):
    q = jnp.asarray(q)
    if q.shape != (robot.n,):
        raise ValueError(f"q: expected shape ({robot.n},), one joint variable per joint in "
                         f"radians, got shape {q.shape}")
    return q


def _trig(robot: DHRobot, q):
    """``(sin theta, cos theta, sin alpha, cos alpha)``, each (n,), theta = q + offset."""
    st, ct = sincos(q + robot.offset)
    return st, ct, jnp.sin(robot.alpha), jnp.cos(robot.alpha)


def _axis_rotations(axis):
    """(n, 3, 3) rotations ``A_i`` with ``A_i e_z = axis_i`` (unit axes), smooth in the axis.

    For an axis with non-negative z: the rotation about ``e_z x k`` taking z to ``k``
    (``I + [v]x + [v]x^2 / (1 + k_z)``, denominator >= 1). For negative z, the one taking z to
    ``-k`` times ``Rx(pi)`` (which takes z to -z): no division near zero either way.
    """
    s = jnp.where(axis[..., 2] >= 0, 1.0, -1.0).astype(axis.dtype)
    k = axis * s[..., None]
    vx, vy, c = -k[..., 1], k[..., 0], k[..., 2]
    h = 1.0 / (1.0 + c)
    one = jnp.ones_like(c)
    R = jnp.stack([
        jnp.stack([one - h * vy * vy, s * h * vx * vy, s * vy], -1),
        jnp.stack([h * vx * vy, s * (one - h * vx * vx), -s * vx], -1),
        jnp.stack([-vy, s * vx, s * (one - h * (vx * vx + vy * vy))], -1),
    ], -2)
    return R


def _rigid(R, p=None):
    """A (..., 4, 4) transform from a (..., 3, 3) rotation and an optional (..., 3) translation."""
    p = jnp.zeros(R.shape[:-1], R.dtype) if p is None else p
    top = jnp.concatenate([R, p[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=R.dtype),
                              R.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def _chain_constants(robot):
    """``(M (n, 4, 4), M_n (4, 4), A^T (n, 4, 4))`` of a `Chain` (see the module docstring):
    ``M[i]`` precedes joint i's z rotation, ``M_n`` follows the last; ``A^T[i]`` turns joint
    i's z-aligned frame back into its link frame."""
    A = _rigid(_axis_rotations(robot.axis))
    At = jnp.swapaxes(A, -1, -2)
    PA = robot.placements() @ A
    first = robot.base[None] @ PA[:1]
    rest = At[:-1] @ PA[1:]
    return jnp.concatenate([first, rest], axis=0), At[-1] @ robot.tool, At


def _carry_chain(robot, sc, point, directions=()):
    """`_carry_to_base` for a `Chain`: ``point`` and ``directions`` given in the tool frame."""
    st, ct = sc
    M, Mn, _ = _chain_constants(robot)

    def affine(T, vecs):
        out = []
        for k, (x, y, z) in enumerate(vecs):
            out.append(tuple(T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + (T[r, 3] if k == 0 else 0.0)
                             for r in range(3)))
        return out

    vecs = affine(Mn, [point, *directions])
    for i in reversed(range(robot.n)):
        vecs = [(ct[i] * x - st[i] * y, st[i] * x + ct[i] * y, z) for x, y, z in vecs]
        vecs = affine(M[i], vecs)
    return vecs[0], vecs[1:]


def _carry(robot, q, point, directions=(), barrier=False):
    """The tool's point and directions carried to the world, for either kind of arm."""
    if isinstance(robot, DHRobot):
        trig = _trig(robot, q)
        if barrier:
            trig = jax.lax.optimization_barrier(trig)
        return _carry_to_base(robot, trig, point, directions)
    sc = sincos(q)
    if barrier:
        sc = jax.lax.optimization_barrier(sc)
    return _carry_chain(robot, sc, point, directions)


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
def ee_position_xyz(robot: Arm, q):
    """`ee_position` as three scalars ``(x, y, z)``: the Monte Carlo kernel's form (a stack then
    split again would cost XLA:CPU a fusion)."""
    q = _check_q(robot, q)
    T = robot.tool
    if isinstance(robot, DHRobot):
        p, _ = _carry_to_base(robot, _trig(robot, q), (T[0, 3], T[1, 3], T[2, 3]))
    else:
        p, _ = _carry_chain(robot, sincos(q), (0.0, 0.0, 0.0))
    return p


@jax.jit
def ee_position(robot: Arm, q):
    """End-effector position (3,) in metres at joint variables ``q`` (n,) rad."""
    return jnp.stack(ee_position_xyz(robot, q))


@jax.jit
def _fk_carried(robot: Arm, q):
    q = _check_q(robot, q)
    if isinstance(robot, DHRobot):
        T = robot.tool
        # The barrier makes XLA:CPU compute the sines once per configuration: fused into the
        # (4, 4) output they were recomputed per element (docs/performance.md §2.3).
        p, (x, y, z) = _carry(robot, q, (T[0, 3], T[1, 3], T[2, 3]),
                              [(T[0, c], T[1, c], T[2, c]) for c in range(3)], barrier=True)
    else:
        # Carried from the tool frame: M_n holds the tool.
        p, (x, y, z) = _carry(robot, q, (0.0, 0.0, 0.0),
                              [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)], barrier=True)
    return _frame_to_transform(Frame(jnp.stack(x), jnp.stack(y), jnp.stack(z), jnp.stack(p)))


@jax.jit
def _fk_scanned(robot: Arm, q):
    return fk_and_jacobian(robot, q)[0]


def forward_kinematics(robot: Arm, q):
    """World-to-end-effector transform ``T_world_ee`` (4, 4) at joint variables ``q`` (n,) rad."""
    if isinstance(q, jax.core.Tracer) or isinstance(robot.base, jax.core.Tracer):
        return _fk_carried(robot, q)
    return _fk_scanned(robot, q)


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


def _chain_scan(robot: Arm, q, frames: bool = False):
    """The chain base to tip as a ``lax.scan`` over joints: ``(last frame, axes (n, 3), points
    (n, 3), frames or None)``; the link frames only when asked (an output per joint costs the
    Jacobian time). A rolled loop compiles one link's code instead of n, which cuts the compile
    time of gradients through the Jacobian (inside the planner's scan) several-fold.

    For a `Chain` the last frame is before ``M_n`` (apply `_chain_end`)."""
    if isinstance(robot, DHRobot):
        def body(f, x):
            z, p, nf = _link(robot.convention, f, *x)
            return nf, (z, p, nf) if frames else (z, p)

        f, out = jax.lax.scan(body, _frame_from_transform(robot.base),
                              (*_trig(robot, q), robot.a, robot.d))
        return (f, *out) if frames else (f, *out, None)

    M, _, At = _chain_constants(robot)
    st, ct = sincos(q)

    def chain_body(f, x):
        Mi, Ati, s, c = x
        g = _apply(f, Mi)
        nf = Frame(c * g.x + s * g.y, -s * g.x + c * g.y, g.z, g.p)
        return nf, (g.z, g.p, _apply(nf, Ati)) if frames else (g.z, g.p)

    one = jnp.ones((), q.dtype)
    zero = jnp.zeros((), q.dtype)
    start = Frame(jnp.stack([one, zero, zero]), jnp.stack([zero, one, zero]),
                  jnp.stack([zero, zero, one]), jnp.stack([zero, zero, zero]))
    f, out = jax.lax.scan(chain_body, start, (M, At, st, ct))
    return (f, *out) if frames else (f, *out, None)


def _chain_end(robot: Arm, f: Frame) -> Frame:
    """The end-effector frame from `_chain_scan`'s last frame."""
    if isinstance(robot, DHRobot):
        return _apply(f, robot.tool)
    return _apply(f, _chain_constants(robot)[1])


@jax.jit
def link_frames(robot: Arm, q):
    """World transforms of the base and of every link frame (the frame each joint moves):
    (n + 1, 4, 4); tool not applied."""
    q = _check_q(robot, q)
    _, _, _, frames = _chain_scan(robot, q, frames=True)
    T = jax.vmap(_frame_to_transform)(frames)
    return jnp.concatenate([robot.base[None], T], axis=0)


@jax.jit
def geometric_jacobian(robot: Arm, q):
    """Geometric Jacobian in the world (base) frame, (6, n), rows ``[v; omega]``.

    The same quantity as roboticstoolbox-python's ``jacob0``: column i is
    ``[z_i x (p_ee - p_i); z_i]`` for revolute joint i with world axis ``z_i`` through ``p_i``.
    """
    return fk_and_jacobian(robot, q)[1]


@jax.jit
def fk_and_jacobian(robot: Arm, q):
    """``(forward_kinematics(robot, q), geometric_jacobian(robot, q))`` from one pass of the chain."""
    q = _check_q(robot, q)
    f, axes, points, _ = _chain_scan(robot, q)
    ee = _chain_end(robot, f)
    Jv = jnp.cross(axes, ee.p[None, :] - points).T
    return _frame_to_transform(ee), jnp.concatenate([Jv, axes.T], axis=0)


def reach_bound(robot: Arm) -> float:
    """An upper bound (metres) on the distance from the base origin to the end-effector.

    Each link moves the origin by at most ``sqrt(a^2 + d^2)`` (a chain's joint by the length of
    its placement's translation); the tool by its offset. Norms are zero-safe: a joint with
    ``a = d = 0`` (the Panda's) or a pure-rotation tool would otherwise give a NaN gradient.
    """
    if isinstance(robot, DHRobot):
        link = jnp.sum(sqrt0(robot.a * robot.a + robot.d * robot.d))
    else:
        link = jnp.sum(sqrt0(jnp.sum(robot.origin_xyz * robot.origin_xyz, axis=-1)))
    return link + safe_norm(robot.tool[:3, 3])
