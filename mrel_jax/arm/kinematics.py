"""Forward kinematics and the geometric Jacobian of an arm, for one configuration.

Any `robot.Arm`: a `DHRobot` runs its own kernel (DH links, a third of a general placement's
arithmetic), a `Chain` the general one; callers never branch on the kind. Batch with
``jax.vmap`` (over configurations, or over robots: an arm whose leaves carry a leading batch
axis). Each kernel is written once per direction:

  * ``_carry_to_base`` (DH only): the tool's point (and, for the full frame, its three axes) carried
    through the links right to left, tool to base. A carried point costs a third of the
    arithmetic of composing frames, and XLA:CPU fuses the elementwise chain into one loop
    without recomputing it per output element (docs/performance.md). `ee_position` carries the
    point alone (the Monte Carlo kernel's inner function); `forward_kinematics` the full frame.
  * ``_link``: one link composed base to tip as columns (axes and origin as (3,) arrays), run
    as a ``lax.scan`` over joints: the per-joint axes and axis points that the Jacobian needs,
    and the link frames.

Sines and cosines of the joint angles come from `_numerics.sincos` (one shared range
reduction).

Joint kinds. A prismatic joint (the arm's static ``joint_types``) slides by q metres along the
axis a revolute joint would turn about: a DH row's q adds to ``d`` (its angle is the constant
``offset``), a chain's joint translates its z-aligned frame along z instead of rotating it, and
its Jacobian column is ``[k; 0]``. The kind is static, so the branch is taken in Python: an arm
with no prismatic joint traces exactly the code it traced before joint kinds existed (same
arithmetic, bit for bit, same compiled programs); a mixed arm selects per joint with a constant
mask (``jnp.where``: a revolute joint's entries are the revolute arithmetic unchanged, a
prismatic joint's angle is its offset and its sine 0, cosine 1 exactly).

A `Chain` is first rewritten so that every joint turns about its frame's z axis: with ``A_i`` a
rotation taking z to joint i's axis, ``Rot(k_i, q) = A_i Rz(q) A_i^T``, so the arm is
``M_0 Rz(q_1) M_1 ... Rz(q_n) M_n`` with constant transforms ``M_0 = base P_1 A_1``,
``M_i = A_i^T P_{i+1} A_{i+1}``, ``M_n = A_n^T tool`` (`_chain_constants`): per joint a
rotation about z and one constant rigid transform, computed on each traced call from the leaves
(so gradients reach the placements); an eager call on a concrete Chain computes them once per
Chain object and reuses them (`_eager_constants`). A chain runs the scan form only: carried, each
link mixes all three components, and XLA:CPU's fused loop would re-evaluate the chain
exponentially often.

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

import weakref
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    """``q`` as an array of the arm's shape (n,). Outside a trace the array is left to the
    jitted call's own conversion: ``jnp.asarray`` of a concrete array is an eager dispatch of
    its own, about 15 us (docs/performance.md §11)."""
    shape = np.shape(q)
    if shape != (robot.n,):
        unit = "radians (metres for a prismatic joint)" if robot.has_prismatic else "radians"
        raise ValueError(f"q: expected shape ({robot.n},), one joint variable per joint in "
                         f"{unit}, got shape {shape}")
    return q if isinstance(q, jax.Array) else jnp.asarray(q)


def _trig(robot: DHRobot, q):
    """``(sin theta, cos theta, sin alpha, cos alpha)``, each (n,), theta = q + offset (a
    prismatic joint's theta: its offset alone)."""
    theta = q + robot.offset
    if robot.has_prismatic:
        theta = jnp.where(jnp.asarray(robot.prismatic), robot.offset, theta)
    st, ct = sincos(theta)
    return st, ct, jnp.sin(robot.alpha), jnp.cos(robot.alpha)


def _link_d(robot: DHRobot, q):
    """Each DH row's length along z, (n,): ``d``, plus q at a prismatic joint. An all-revolute
    arm gets its leaf itself (no arithmetic added)."""
    if not robot.has_prismatic:
        return robot.d
    return robot.d + jnp.where(jnp.asarray(robot.prismatic), q, jnp.zeros_like(q))


# A rigid transform here is ``(R, t)``: R a 3x3 nested tuple and t a 3-tuple of arrays of one
# shape (scalars, or (n,) per joint). Kept as separate elementwise arrays, the constants fuse
# into the kernels' loops as the DH parameters' sines do; built as (n, 4, 4) stacks with
# products and concatenations they would be a dozen separate XLA:CPU kernels, several times one
# call's cost.


def _compose(T1, T2):
    (R1, t1), (R2, t2) = T1, T2
    R = tuple(tuple(R1[r][0] * R2[0][c] + R1[r][1] * R2[1][c] + R1[r][2] * R2[2][c]
                    for c in range(3)) for r in range(3))
    t = tuple(R1[r][0] * t2[0] + R1[r][1] * t2[1] + R1[r][2] * t2[2] + t1[r] for r in range(3))
    return R, t


def _transposed(R):
    return tuple(tuple(R[c][r] for c in range(3)) for r in range(3))


def _index(T, idx):
    R, t = T
    return tuple(tuple(x[idx] for x in row) for row in R), tuple(x[idx] for x in t)


def _from_matrix(T):
    R = tuple(tuple(T[r, c] for c in range(3)) for r in range(3))
    return R, tuple(T[r, 3] for r in range(3))


def _axis_rotations(axis):
    """Rotations ``A_i`` with ``A_i e_z = axis_i`` (unit axes), each entry an (n,) array;
    smooth in the axis.

    For an axis with non-negative z: the rotation about ``e_z x k`` taking z to ``k``
    (``I + [v]x + [v]x^2 / (1 + k_z)``, denominator >= 1). For negative z, the one taking z to
    ``-k`` times ``Rx(pi)`` (which takes z to -z): no division near zero either way.
    """
    s = jnp.where(axis[..., 2] >= 0, 1.0, -1.0).astype(axis.dtype)
    kx, ky, kz = s * axis[..., 0], s * axis[..., 1], s * axis[..., 2]
    vx, vy = -ky, kx
    h = 1.0 / (1.0 + kz)
    return ((1.0 - h * vy * vy, s * h * vx * vy, s * vy),
            (h * vx * vy, s * (1.0 - h * vx * vx), -s * vx),
            (-vy, s * vx, s * (1.0 - h * (vx * vx + vy * vy))))


def _placements(robot):
    """Each joint's placement ``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` as ``(R, t)`` of (n,)."""
    rpy, xyz = robot.origin_rpy, robot.origin_xyz
    sr, sp, sy = (jnp.sin(rpy[..., k]) for k in range(3))
    cr, cp, cy = (jnp.cos(rpy[..., k]) for k in range(3))
    R = ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
         (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
         (-sp, cp * sr, cp * cr))
    return R, tuple(xyz[..., k] for k in range(3))


def _chain_constants(robot):
    """``(M_0, M_rest, M_n, A^T)`` of a `Chain` (see the module docstring) as ``(R, t)``:
    ``M_0`` (scalars) precedes joint 1's z rotation, ``M_rest`` ((n-1,) arrays) joints 2..n's,
    ``M_n`` (scalars) follows the last; ``A^T`` ((n,) arrays, rotation only) turns each joint's
    z-aligned frame back into its link frame."""
    A = _axis_rotations(robot.axis)
    zero = jnp.zeros_like(A[0][0])
    PA = _compose(_placements(robot), (A, (zero, zero, zero)))
    At = (_transposed(A), (zero, zero, zero))
    M0 = _compose(_from_matrix(robot.base), _index(PA, 0))
    rest = _compose(_index(At, slice(None, -1)), _index(PA, slice(1, None)))
    Mn = _compose(_index(At, -1), _from_matrix(robot.tool))
    return M0, rest, Mn, At


def _carry_to_base(robot: DHRobot, trig, point, directions=(), d=None):
    """Apply links n..1, then the base, to ``point`` (x, y, z) and to each direction (x, y, z)
    given in the flange frame; returns ``(point, directions)`` in the world, component-wise.

    Standard DH link i is ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, modified ``Rx(alpha) Tx(a)
    Rz(theta) Tz(d)``; applied to a vector right to left, directions skip the translations.
    ``d``: the rows' lengths (`_link_d`: q added at prismatic joints); default ``robot.d``.
    """
    st, ct, sa, ca = trig
    d = robot.d if d is None else d
    vecs = [point, *directions]
    for i in reversed(range(robot.n)):
        out = []
        for k, (x, y, z) in enumerate(vecs):
            moves = k == 0  # only the point is translated
            if robot.convention == "standard":
                y, z = ca[i] * y - sa[i] * z, sa[i] * y + ca[i] * z
                if moves:
                    x, z = x + robot.a[i], z + d[i]
                x, y = ct[i] * x - st[i] * y, st[i] * x + ct[i] * y
            else:
                if moves:
                    z = z + d[i]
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
        p, _ = _carry_to_base(robot, _trig(robot, q), (T[0, 3], T[1, 3], T[2, 3]),
                              d=_link_d(robot, q))
    else:
        p = _chain_end(robot, _chain_scan(robot, q)[0]).p
        p = (p[0], p[1], p[2])
    return p


@jax.jit
def _ee_position(robot: Arm, q):
    return jnp.stack(ee_position_xyz(robot, q))


def ee_position(robot: Arm, q):
    """End-effector position (3,) in metres at joint variables ``q`` (n,) rad (m for a
    prismatic joint)."""
    return _dispatch(robot, q, _ee_position, _eager_position, _eager_position_mixed)


@jax.jit
def _fk_carried(robot: Arm, q):
    q = _check_q(robot, q)
    if isinstance(robot, DHRobot):
        T = robot.tool
        # The barrier makes XLA:CPU compute the sines once per configuration: fused into the
        # (4, 4) output they would be recomputed per element (docs/performance.md §2.3).
        trig = jax.lax.optimization_barrier(_trig(robot, q))
        p, (x, y, z) = _carry_to_base(robot, trig, (T[0, 3], T[1, 3], T[2, 3]),
                                      [(T[0, c], T[1, c], T[2, c]) for c in range(3)],
                                      d=_link_d(robot, q))
    else:
        return _fk_scanned(robot, q)
    return _frame_to_transform(Frame(jnp.stack(x), jnp.stack(y), jnp.stack(z), jnp.stack(p)))


@jax.jit
def _fk_scanned(robot: Arm, q):
    return fk_and_jacobian(robot, q)[0]


def forward_kinematics(robot: Arm, q):
    """World-to-end-effector transform ``T_world_ee`` (4, 4) at joint variables ``q`` (n,) rad
    (m for a prismatic joint)."""
    if isinstance(q, jax.core.Tracer) or isinstance(robot.base, jax.core.Tracer):
        return _fk_carried(robot, q)
    return _dispatch(robot, q, _fk_scanned, _eager_fk, _eager_fk_mixed)


def _apply(f: Frame, T) -> Frame:
    """``f`` composed with a constant transform ``T`` (4, 4) on the right."""
    return _apply_entries(f, [T[r, c] for r in range(3) for c in range(3)]
                          + [T[r, 3] for r in range(3)])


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


def _chain_scan(robot: Arm, q, frames: bool = False, packed=None, prismatic=None):
    """The chain base to tip as a ``lax.scan`` over joints: ``(last frame, axes (n, 3), points
    (n, 3), frames or None)``; the link frames only when asked (an output per joint costs the
    Jacobian time). A rolled loop compiles one link's code instead of n, which cuts the compile
    time of gradients through the Jacobian (inside the planner's scan) several-fold.

    For a `Chain` the last frame is before ``M_n`` (apply `_chain_end`); ``packed`` is its
    `_packed_constants` when already known (`_eager_constants`), and then ``prismatic`` its
    static mask (None: every joint revolute). A prismatic joint's frame slides along its z axis
    (the joint axis, through the joint's origin: the Jacobian's axis and point are the same)."""
    if isinstance(robot, DHRobot):
        def body(f, x):
            z, p, nf = _link(robot.convention, f, *x)
            return nf, (z, p, nf) if frames else (z, p)

        f, out = jax.lax.scan(body, _frame_from_transform(robot.base),
                              (*_trig(robot, q), robot.a, _link_d(robot, q)))
        return (f, *out) if frames else (f, *out, None)

    M_a, M_b, _, At = _packed_constants(robot) if packed is None else packed
    if robot is not None:
        prismatic = robot.prismatic if robot.has_prismatic else None
    if prismatic is None:
        st, ct = sincos(q)
        slide = None
    else:
        # Per joint: a revolute joint's sine and cosine as they are, a prismatic joint's of
        # angle 0 (no rotation) and its q as a slide along z.
        m = jnp.asarray(prismatic)
        st, ct = sincos(jnp.where(m, jnp.zeros_like(q), q))
        slide = jnp.where(m, q, jnp.zeros_like(q))

    def chain_body(f, x):
        a, b, Ati, s, c, t = x
        g = _apply_entries(f, [a[k] for k in range(6)] + [b[k] for k in range(6)])
        nf = Frame(c * g.x + s * g.y, -s * g.x + c * g.y, g.z,
                   g.p if t is None else g.p + t * g.z)
        if not frames:
            return nf, (g.z, g.p)
        R, tr = Ati
        return nf, (g.z, g.p, _apply_entries(nf, [e for row in R for e in row] + list(tr)))

    one = jnp.ones((), q.dtype)
    zero = jnp.zeros((), q.dtype)
    start = Frame(jnp.stack([one, zero, zero]), jnp.stack([zero, one, zero]),
                  jnp.stack([zero, zero, one]), jnp.stack([zero, zero, zero]))
    f, out = jax.lax.scan(chain_body, start, (M_a, M_b, At if frames else None, st, ct, slide))
    return (f, *out) if frames else (f, *out, None)


def _packed_constants(robot):
    """`_chain_constants` as the scan reads them: ``(M_a, M_b, M_n, A^T)``, ``M_0..M_{n-1}``
    as the entries ``R_00 R_01 ... R_22 t_0 t_1 t_2`` of each, split in two (n, 6) arrays, and
    ``M_n`` as those 12 entries. XLA:CPU runs a program whose buffers all hold at most 512 bytes
    in order on the calling thread, and hands its kernels to the thread pool otherwise: one
    (n, 12) array would pass that at 6 joints, and each further argument costs an eager call
    about 0.2 us (docs/performance.md §11)."""
    M0, rest, Mn, At = _chain_constants(robot)

    def entries(T):
        R, t = T
        return [x for row in R for x in row] + list(t)

    first, others = entries(M0), entries(rest)
    M = [jnp.concatenate([jnp.reshape(a, (1,)), b]) for a, b in zip(first, others)]
    return (jnp.stack(M[:6], axis=-1), jnp.stack(M[6:], axis=-1), jnp.stack(entries(Mn)), At)


def _apply_entries(f: Frame, m) -> Frame:
    """``f`` composed with the rigid transform of entries ``m`` (`_packed_constants`' order)."""
    return Frame(f.x * m[0] + f.y * m[3] + f.z * m[6],
                 f.x * m[1] + f.y * m[4] + f.z * m[7],
                 f.x * m[2] + f.y * m[5] + f.z * m[8],
                 f.p + f.x * m[9] + f.y * m[10] + f.z * m[11])


def _chain_end(robot: Arm, f: Frame, packed=None) -> Frame:
    """The end-effector frame from `_chain_scan`'s last frame."""
    if isinstance(robot, DHRobot):
        return _apply(f, robot.tool)
    M_n = (_packed_constants(robot) if packed is None else packed)[2]
    return _apply_entries(f, [M_n[k] for k in range(12)])


@jax.jit
def link_frames(robot: Arm, q):
    """World transforms of the base and of every link frame (the frame each joint moves):
    (n + 1, 4, 4); tool not applied."""
    q = _check_q(robot, q)
    _, _, _, frames = _chain_scan(robot, q, frames=True)
    T = jax.vmap(_frame_to_transform)(frames)
    return jnp.concatenate([robot.base[None], T], axis=0)


def geometric_jacobian(robot: Arm, q):
    """Geometric Jacobian in the world (base) frame, (6, n), rows ``[v; omega]``.

    The same quantity as roboticstoolbox-python's ``jacob0``: column i is
    ``[z_i x (p_ee - p_i); z_i]`` for revolute joint i with world axis ``z_i`` through ``p_i``,
    ``[z_i; 0]`` for a prismatic joint (per metre of q_i).
    """
    return _dispatch(robot, q, _geometric_jacobian, _eager_jacobian, _eager_jacobian_mixed)


@jax.jit
def _geometric_jacobian(robot: Arm, q):
    return _fk_and_jacobian(robot, q)[1]


def fk_and_jacobian(robot: Arm, q):
    """``(forward_kinematics(robot, q), geometric_jacobian(robot, q))`` from one pass of the chain."""
    return _dispatch(robot, q, _fk_and_jacobian, _eager_fk_and_jacobian,
                     _eager_fk_and_jacobian_mixed)


def _jacobian_from_scan(f: Frame, axes, points, prismatic=None):
    """``(T, J)``; ``prismatic`` the static mask (None: every joint revolute, whose columns are
    ``[z x (p - p_i); z]``); a prismatic joint's column is ``[z; 0]``."""
    Jv = jnp.cross(axes, f.p[None, :] - points).T
    Jw = axes.T
    if prismatic is not None:
        m = jnp.asarray(prismatic)[None, :]
        Jv = jnp.where(m, axes.T, Jv)
        Jw = jnp.where(m, jnp.zeros_like(Jw), Jw)
    return _frame_to_transform(f), jnp.concatenate([Jv, Jw], axis=0)


@jax.jit
def _fk_and_jacobian(robot: Arm, q):
    q = _check_q(robot, q)
    f, axes, points, _ = _chain_scan(robot, q)
    return _jacobian_from_scan(_chain_end(robot, f), axes, points,
                               robot.prismatic if robot.has_prismatic else None)


# One eager call (a notebook, a host-side loop) on a concrete `Chain` reuses its constants,
# computed once per Chain object: on one call they are a dozen small XLA:CPU kernels, more than
# the chain itself (docs/performance.md §11). Traced calls compute them from the leaves, so
# gradients reach the placements. The leaves of a built Chain are jax arrays, which nobody can
# change in place; the entry goes when the Chain does.
_EAGER_CONSTANTS: dict = {}
_packed_constants_jit = jax.jit(lambda robot: _packed_constants(robot)[:3] + (None,))


def _eager_constants(robot: Arm, q):
    """`_packed_constants` of ``robot`` for a call outside any trace on a concrete, unbatched
    `Chain`; None otherwise (a `DHRobot`, a tracer, a leaf that is not a jax array)."""
    if isinstance(robot, DHRobot) or isinstance(q, jax.core.Tracer):
        return None
    key = id(robot)
    entry = _EAGER_CONSTANTS.get(key)
    if entry is not None and entry[0]() is robot:
        return entry[1]
    leaves = jax.tree_util.tree_leaves(robot)
    if (any(isinstance(x, jax.core.Tracer) or not isinstance(x, jax.Array) for x in leaves)
            or robot.origin_xyz.ndim != 2):
        return None
    constants = _packed_constants_jit(robot)

    def drop(ref, key=key):
        if _EAGER_CONSTANTS.get(key, (None,))[0] is ref:
            del _EAGER_CONSTANTS[key]

    _EAGER_CONSTANTS[key] = (weakref.ref(robot, drop), constants)
    return constants


@jax.jit
def _eager_fk_and_jacobian(constants, q):
    f, axes, points, _ = _chain_scan(None, q, packed=constants)
    return _jacobian_from_scan(_chain_end(None, f, constants), axes, points)


def _dispatch(robot: Arm, q, traced, eager, eager_mixed):
    """``traced(robot, q)``; for an eager call on a concrete Chain, ``eager(constants, q)`` on
    its `_eager_constants`, or for a chain with prismatic joints ``eager_mixed(constants, q,
    prismatic)`` (the mask static: a separate program, so the all-revolute call is unchanged)."""
    constants = _eager_constants(robot, q)
    if constants is None:
        return traced(robot, q)
    if robot.has_prismatic:
        return eager_mixed(constants, _check_q(robot, q), robot.prismatic)
    return eager(constants, _check_q(robot, q))


@jax.jit
def _eager_fk(constants, q):
    return _eager_fk_and_jacobian(constants, q)[0]


@jax.jit
def _eager_jacobian(constants, q):
    return _eager_fk_and_jacobian(constants, q)[1]


@jax.jit
def _eager_position(constants, q):
    return _chain_end(None, _chain_scan(None, q, packed=constants)[0], constants).p


# The eager forms of a chain with prismatic joints: the mask (a tuple of bools) is static.
@partial(jax.jit, static_argnums=2)
def _eager_fk_and_jacobian_mixed(constants, q, prismatic):
    f, axes, points, _ = _chain_scan(None, q, packed=constants, prismatic=prismatic)
    return _jacobian_from_scan(_chain_end(None, f, constants), axes, points, prismatic)


@partial(jax.jit, static_argnums=2)
def _eager_fk_mixed(constants, q, prismatic):
    return _eager_fk_and_jacobian_mixed(constants, q, prismatic)[0]


@partial(jax.jit, static_argnums=2)
def _eager_jacobian_mixed(constants, q, prismatic):
    return _eager_fk_and_jacobian_mixed(constants, q, prismatic)[1]


@partial(jax.jit, static_argnums=2)
def _eager_position_mixed(constants, q, prismatic):
    f = _chain_scan(None, q, packed=constants, prismatic=prismatic)[0]
    return _chain_end(None, f, constants).p


def reach_bound(robot: Arm) -> float:
    """An upper bound (metres) on the distance from the base origin to the end-effector.

    Each link moves the origin by at most ``sqrt(a^2 + d^2)`` (a chain's joint by the length of
    its placement's translation); the tool by its offset; a prismatic joint's slide by at most
    ``max(|q_min|, |q_max|)`` more (triangle inequality). Norms are zero-safe: a joint with
    ``a = d = 0`` (the Panda's) or a pure-rotation tool would otherwise give a NaN gradient.
    """
    if isinstance(robot, DHRobot):
        link = jnp.sum(sqrt0(robot.a * robot.a + robot.d * robot.d))
    else:
        link = jnp.sum(sqrt0(jnp.sum(robot.origin_xyz * robot.origin_xyz, axis=-1)))
    if robot.has_prismatic:
        travel = jnp.maximum(jnp.abs(robot.q_min), jnp.abs(robot.q_max))
        link = link + jnp.sum(jnp.where(jnp.asarray(robot.prismatic), travel, 0.0))
    return link + safe_norm(robot.tool[:3, 3])
