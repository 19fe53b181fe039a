"""Serial arms of revolute and prismatic joints: `DHRobot` (a Denavit-Hartenberg table) and
`Chain` (a joint placement and axis per joint, as a URDF file gives them). Both are `Arm`s.

Everything downstream (planning, indexes, reliability kernels, the beyond-the-paper solvers,
studies) takes any `Arm`: it uses `mrel_jax.arm.kinematics` and the fields every arm has
(``q_min``, ``q_max``, ``qd_max``, ``qdd_max``, ``tau_rated``, ``I_r``, ``base``, ``tool``,
``n``, ``name``)
and the methods ``replace``, ``astype``, ``to_dict``. A DH table keeps its own kinematics kernel
(`kinematics` picks it) and converts exactly to a chain (`DHRobot.to_chain`).

A robot is a frozen pytree: its numeric fields are leaves (so it can be jitted, vmapped over a
batch of arms and differentiated with respect to its parameters); `convention` is static and
`name` (and a chain's `joint_names`) labels that take no part in the tree's structure. Units
inside are radians, metres, rad/s, N m and kg m^2; degrees appear only at the edges
(`from_dict` / `from_toml` with keys ending in `_deg`).

Joint kinds (`JOINT_TYPES`, the static field ``joint_types``, default every joint revolute): a
prismatic joint's variable is a length along its axis, so its limits are metres (``q_min``,
``q_max`` m, ``qd_max`` m/s, ``qdd_max`` m/s^2), its ``tau_rated`` a force (N) and its ``I_r``
a mass (kg): the torque model ``tau = I_r qdd`` is then a force. At the edges the degree keys
(``q_min_deg``) list the revolute joints only and the metre keys (``q_min_m``,
``qd_max_m_per_s``, ``qdd_max_m_per_s2``) the prismatic ones (`metre_key`); an unsuffixed key
lists every joint in SI. The kind is static because it changes the kernels' code: arms of one
kind pattern share compiled programs, and an all-revolute arm runs exactly the code it ran
before prismatic joints existed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import is_traced, label_field, pytree_dataclass, static_field
from .._io import round_written

CONVENTIONS = ("standard", "modified")

# Fields whose value is one number per joint, in the order the pytree flattens them.
JOINT_FIELDS = ("a", "alpha", "d", "offset", "q_min", "q_max", "qd_max", "tau_rated", "I_r",
                "qdd_max")
# Fields given in radians (or rad/s, rad/s^2); a TOML/dict key may carry them in degrees with the
# unit in the key (`DEGREE_KEYS`).
ANGLE_FIELDS = ("alpha", "offset", "q_min", "q_max", "qd_max", "qdd_max")
# The degrees key of an angle field: ``<name>_deg`` but for the rates.
_DEGREE_SUFFIX = {"qd_max": "_deg_per_s", "qdd_max": "_deg_per_s2"}


def degree_key(field: str) -> str:
    """The key of ``field`` in degrees (``q_min_deg``, ``qd_max_deg_per_s``,
    ``qdd_max_deg_per_s2``)."""
    return field + _DEGREE_SUFFIX.get(field, "_deg")


# The joint-variable fields: radians (rad/s, rad/s^2) for a revolute joint, metres (m/s, m/s^2)
# for a prismatic one. Their metre keys carry a prismatic joint's value at the edges.
JOINT_VARIABLE_FIELDS = ("q_min", "q_max", "qd_max", "qdd_max")
_METRE_SUFFIX = {"qd_max": "_m_per_s", "qdd_max": "_m_per_s2"}


def metre_key(field: str) -> str:
    """The key of a joint-variable field for the prismatic joints, in metres (``q_min_m``,
    ``q_max_m``, ``qd_max_m_per_s``, ``qdd_max_m_per_s2``)."""
    return field + _METRE_SUFFIX.get(field, "_m")


JOINT_TYPES = ("revolute", "prismatic")
# roboticstoolbox-python's per-joint ``sigma``: 0 revolute, 1 prismatic.
SIGMA = {0: "revolute", 1: "prismatic"}


def _joint_types(value, n: int, key: str = "joint_types") -> tuple:
    """``value`` (None or empty: all revolute; names from `JOINT_TYPES`) as a tuple of n
    names; ValueError naming ``key`` otherwise."""
    if value is None or (isinstance(value, (tuple, list)) and len(value) == 0):
        return ("revolute",) * n
    if isinstance(value, str) or not isinstance(value, (tuple, list)):
        raise ValueError(f"{key}: must be one joint kind per joint ({', '.join(JOINT_TYPES)}), "
                         f"got {value!r}")
    out = tuple(value)
    if len(out) != n:
        raise ValueError(f"{key}: expected {n} joint kinds (one per joint), got {len(out)}")
    for j, t in enumerate(out):
        if t not in JOINT_TYPES:
            raise ValueError(f"{key}: joint {j + 1} kind must be one of {JOINT_TYPES}, got {t!r}")
    return out


def _sigma_types(value, key: str = "sigma") -> tuple:
    """roboticstoolbox's ``sigma`` list (0 revolute, 1 prismatic) as joint kinds."""
    if isinstance(value, (str, bool)) or not isinstance(value, (tuple, list)):
        raise ValueError(f"{key}: must be one 0 (revolute) or 1 (prismatic) per joint, "
                         f"got {value!r}")
    out = []
    for j, v in enumerate(value):
        if isinstance(v, bool) or v not in SIGMA:
            raise ValueError(f"{key}: joint {j + 1} must be 0 (revolute) or 1 (prismatic), "
                             f"got {v!r}")
        out.append(SIGMA[int(v)])
    return tuple(out)


TRANSFORM_FIELDS = ("base", "tool")

DEFAULTS = {
    # Documented defaults for what a DH table alone does not give.
    "q_min": -2.0 * math.pi,  # rad: two turns in all, a typical space-arm joint range
    "q_max": 2.0 * math.pi,  # rad
    "qd_max": math.inf,  # rad/s: unlimited unless stated
    # rad/s^2: no joint acceleration limit of its own unless stated; the torque limit still
    # bounds it through the rotor inertia (|I_r qdd| <= tau_rated), see `acceleration_limit`.
    "qdd_max": math.inf,
    "tau_rated": math.inf,  # N m: unlimited unless stated
    "I_r": 1.0,  # kg m^2: unit rotational inertia (the paper gives none)
}


# The last one, qdd_max, was added after the others: it is last in every field order, so arms
# built positionally and the order of the other leaves are unchanged.
LIMIT_FIELDS = ("q_min", "q_max", "qd_max", "tau_rated", "I_r", "qdd_max")


# Written by `to_dict` only when some joint differs from the default: an arm without an
# acceleration limit of its own is described as before the field existed (summaries written
# then still compare equal), and `from_dict` fills the default back in.
_OMITTED_WHEN_DEFAULT = ("qdd_max",)


def _fields_dict(robot, fields, degrees: bool, angles=()) -> dict:
    """``fields`` of ``robot`` and its base and tool as lists; the angle fields (`ANGLE_FIELDS`
    and ``angles``) in degrees under `degree_key`'s keys (``qd_max_deg_per_s``) when
    ``degrees``, to `round_written`'s digits: a value the user gave in degrees is written back
    as given, without the radian round trip's noise. With prismatic joints a joint-variable
    field's degree key lists the revolute joints only and its `metre_key` the prismatic ones
    (metres are SI: written as they are)."""
    out: dict = {}
    prismatic = np.asarray(robot.prismatic, dtype=bool)
    for f in (*fields, *TRANSFORM_FIELDS):
        v = np.asarray(robot.__dict__[f], dtype=np.float64)
        if f in _OMITTED_WHEN_DEFAULT and np.all(v == DEFAULTS[f]):
            continue
        if degrees and (f in ANGLE_FIELDS or f in angles):
            if f in JOINT_VARIABLE_FIELDS and prismatic.any():
                if not prismatic.all():
                    out[degree_key(f)] = round_written(np.degrees(v[~prismatic]).tolist())
                out[metre_key(f)] = v[prismatic].tolist()
            else:
                out[degree_key(f)] = round_written(np.degrees(v).tolist())
        else:
            out[f] = v.tolist()
    return out


def _pop_joint_variable(spec: dict, f: str, types: tuple, joint_names, angle_unit: str = "rad"):
    """Pop ``f``'s keys from ``spec``: the SI key ``f`` (every joint: rad, or m for a prismatic
    joint), its degree key (the revolute joints only) and its `metre_key` (the prismatic ones
    only); a scalar under a kind's key applies to every joint of that kind. Returns the (n,)
    array, NaN where nothing was given (the caller's default), or None if no key was.
    ``angle_unit="deg"`` (a DH table's ``units``) reads the SI key's values in degrees, which
    a prismatic joint's cannot be: refused."""
    n = len(types)
    prismatic = np.array([t == "prismatic" for t in types])
    dkey, mkey = degree_key(f), metre_key(f)
    given = [k for k in (f, dkey, mkey) if k in spec]
    if not given:
        return None
    if f in spec and len(given) > 1:
        raise ValueError(f"{f}: given twice (as {' and '.join(given)})")

    def name(j):
        return f"joint {j + 1} ({joint_names[j]!r})" if joint_names else f"joint {j + 1}"

    if f in spec:
        v = _as_float_array(spec.pop(f), f)
        if angle_unit == "deg":
            if prismatic.any():
                j = int(np.nonzero(prismatic)[0][0])
                raise ValueError(f"{f}: units.angles = 'deg' cannot apply to {name(j)}, which is "
                                 f"prismatic (metres): give the revolute joints' values in "
                                 f"{dkey} and the prismatic ones' in {mkey}")
            v = v * (math.pi / 180.0)
        return v
    out = np.full(n, np.nan)
    for key, mask, scale, unit in ((dkey, ~prismatic, math.pi / 180.0, "revolute"),
                                   (mkey, prismatic, 1.0, "prismatic")):
        if key not in spec:
            continue
        v = _as_float_array(spec.pop(key), key)
        count = int(mask.sum())
        if count == 0:
            other = dkey if unit == "prismatic" else mkey
            raise ValueError(f"{key}: this arm has no {unit} joint (give {other} or {f})")
        if v.ndim == 0:
            v = np.full(count, float(v))
        if v.ndim != 1 or v.shape[0] != count:
            hint = ""
            if v.ndim == 1 and v.shape[0] == n and count < n:
                j = int(np.nonzero(~mask)[0][0])
                kind = "prismatic (metres)" if unit == "revolute" else "revolute (radians)"
                other = mkey if unit == "revolute" else dkey
                hint = (f": {name(j)} is {kind}; give its value in {other} and one value per "
                        f"{unit} joint here")
            raise ValueError(f"{key}: expected {count} values (one per {unit} joint), got "
                             f"shape {v.shape}{hint}")
        out[mask] = v * scale
    return out


def _fill_defaults(values: dict, f: str, types: tuple, joint_names) -> np.ndarray:
    """``values[f]`` with NaN entries (nothing given) set to `DEFAULTS`; a prismatic joint's
    travel (``q_min``, ``q_max``) has no default: its metres depend on the machine."""
    v = values[f]
    missing = np.isnan(v)
    if f in ("q_min", "q_max"):
        for j in np.nonzero(missing)[0]:
            if types[j] == "prismatic":
                label = f" ({joint_names[j]!r})" if joint_names else ""
                raise ValueError(f"{f}: required for prismatic joint {j + 1}{label} (its "
                                 f"travel in metres, {metre_key(f)} at the edges; no default)")
    v = np.where(missing, DEFAULTS[f], v)
    return v


class Arm:
    """What every serial arm offers downstream (a mixin of the robot dataclasses).

    ``n`` (static joint count), the limit fields `LIMIT_FIELDS` (n,) and ``base``, ``tool``
    (4, 4); ``replace``, ``astype``, ``to_dict``; ``check_finite`` for arms rebuilt by JAX
    (a batch, a cast), which skip the constructor's validation.
    """

    # Leaves that must be finite (the speed, acceleration and torque limits may be inf).
    FINITE_FIELDS = ()
    # The geometry parameters (what calibration estimates; explain's sensitivities).
    GEOMETRY_FIELDS = ()

    @property
    def n(self) -> int:
        """Number of joints (static)."""
        return self.q_min.shape[-1]

    @property
    def prismatic(self) -> tuple:
        """Static per-joint mask (n,) of bools: True for a prismatic joint."""
        return tuple(t == "prismatic" for t in self.joint_types)

    @property
    def has_prismatic(self) -> bool:
        """Whether any joint is prismatic (static: the kernels branch on it)."""
        return "prismatic" in self.joint_types

    def joint_unit(self, j: int) -> str:
        """The unit of joint ``j``'s variable: ``"rad"`` or ``"m"``."""
        return "m" if self.joint_types[j] == "prismatic" else "rad"

    @property
    def batch_shape(self) -> tuple:
        """Leading batch axes of the leaves: () for one arm, (B,) for a stacked batch."""
        return tuple(self.q_min.shape[:-1])

    def replace(self, **changes):
        """A copy with some fields changed (validated again when values are concrete)."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in changes:
            if k not in kw:
                raise ValueError(f"{k}: not a field of {type(self).__name__} "
                                 f"(fields: {', '.join(kw)})")
        kw.update(changes)
        return type(self)(**kw)

    def astype(self, dtype):
        """The same robot with every numeric leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def acceleration_limit(self):
        """(n,) rad/s^2 (m/s^2 for a prismatic joint): the joint acceleration a motion may have,
        ``min(qdd_max, tau_rated / I_r)`` (the planner's torque model ``tau = I_r qdd``, a force
        over a mass for a prismatic joint; inf where neither limits it, as with ``I_r = 0``).
        jnp, traceable."""
        I_r = jnp.asarray(self.I_r)
        tau = jnp.asarray(self.tau_rated)
        # tau / 0 is inf for tau > 0 (validated); where keeps a traced 0 free of NaN gradients.
        by_torque = jnp.where(I_r > 0, tau / jnp.where(I_r > 0, I_r, 1.0), jnp.inf)
        return jnp.minimum(jnp.asarray(self.qdd_max), by_torque)

    def check_finite(self) -> None:
        """Raise ``ValueError("<field>: must be finite")`` for a non-finite geometry leaf
        (concrete values only)."""
        for f in self.FINITE_FIELDS:
            if not np.all(np.isfinite(np.asarray(getattr(self, f)))):
                raise ValueError(f"{f}: must be finite")


def _check_limits(values: dict, types: tuple = ()) -> None:
    """The joint-limit rules shared by every arm: ``values`` maps `LIMIT_FIELDS` to (n,) arrays;
    ``types`` the joint kinds (messages give a prismatic joint's limits in metres)."""
    prismatic = any(t == "prismatic" for t in types)
    for f in ("q_min", "q_max"):
        if not np.all(np.isfinite(values[f])):
            unit = "radians (metres for a prismatic joint)" if prismatic else "radians"
            raise ValueError(
                f"{f}: joint limits must be finite {unit}, got {values[f].tolist()}"
            )
    bad = np.nonzero(values["q_min"] > values["q_max"])[0]
    if bad.size:
        j = int(bad[0])
        lo, hi = values["q_min"][j], values["q_max"][j]
        if types and types[j] == "prismatic":
            raise ValueError(f"q_min: lower limit above upper at joint {j + 1}, prismatic "
                             f"({lo:.6g} > {hi:.6g} m)")
        raise ValueError(
            f"q_min: lower limit above upper at joint {j + 1} ({lo:.6g} > {hi:.6g} rad, "
            f"{math.degrees(lo):.6g} > {math.degrees(hi):.6g} deg)"
        )
    for f in ("qd_max", "tau_rated", "qdd_max"):
        if np.any(values[f] <= 0):
            raise ValueError(f"{f}: must be > 0 (inf for no limit), got {values[f].tolist()}")
    if np.any(values["I_r"] < 0):
        raise ValueError(f"I_r: rotational inertia must be >= 0, got {values['I_r'].tolist()}")


def _check_transform(f: str, v) -> np.ndarray:
    v = np.eye(4) if v is None else np.asarray(v, dtype=np.float64)
    if v.shape != (4, 4):
        raise ValueError(f"{f}: must be a (4, 4) homogeneous transform, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{f}: must be finite")
    R = v[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-8) or not np.allclose(v[3], [0, 0, 0, 1]):
        raise ValueError(f"{f}: rotation part must be orthonormal and last row [0, 0, 0, 1]")
    return v


@pytree_dataclass
class DHRobot(Arm):
    """A serial arm of revolute (and prismatic) joints in standard or modified (Craig) DH form.

    Per joint i (all shape ``(n,)``):
      a, d           link length and offset, metres
      alpha          link twist, radians
      offset         joint angle at joint variable 0: angle = q + offset, radians
      q_min, q_max   joint-variable limits, radians (default -2 pi, 2 pi)
      qd_max         joint speed limit, rad/s (default inf)
      tau_rated      rated joint torque, N m (default inf)
      I_r            joint rotational inertia, kg m^2 (default 1, eq. 18)
      qdd_max        joint acceleration limit, rad/s^2 (default inf: only the torque limit
                     bounds the acceleration, ``|I_r qdd| <= tau_rated``)
    joint_types: static, one of `JOINT_TYPES` per joint (default all revolute; ``sigma`` in
      `from_dict`, roboticstoolbox's 0/1). A prismatic joint's variable adds to ``d`` instead of
      the angle: angle = offset (constant), length = d + q. Its offset is then roboticstoolbox
      ``PrismaticDH``'s ``theta`` and its d that class's ``offset``; its limits are metres
      (m/s, m/s^2; no default travel), tau_rated a force (N), I_r a mass (kg).
    base, tool: (4, 4) homogeneous transforms world<-base and flange<-tool (default identity).
    convention: ``"standard"`` (link i is Rz(theta) Tz(d) Tx(a) Rx(alpha)) or ``"modified"``
      (Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta) Tz(d), the row i holding ``a_{i-1}, alpha_{i-1}``
      as in roboticstoolbox-python's ``RevoluteMDH``). Static: it changes the code.
    name: a label; it takes no part in the pytree's structure, so arms that differ only in name
      stack into one batch and share compiled programs.

    Defaults are filled in whether the values are concrete or traced (building a robot inside a
    differentiated function works). Validation runs when the values are concrete; JAX's
    unflattening (inside jit/vmap/grad) bypasses it.
    """

    a: Any
    alpha: Any
    d: Any
    offset: Any
    convention: str = static_field(default="standard")
    q_min: Any = None
    q_max: Any = None
    qd_max: Any = None
    tau_rated: Any = None
    I_r: Any = None
    base: Any = None
    tool: Any = None
    name: str = label_field(default="robot")
    qdd_max: Any = None
    joint_types: tuple = static_field(default=())

    def __post_init__(self):
        if self.convention not in CONVENTIONS:
            raise ValueError(
                f"convention: must be one of {CONVENTIONS}, got {self.convention!r}"
            )
        if not isinstance(self.name, str):
            raise ValueError(f"name: must be a string, got {self.name!r}")
        if self.a is None:
            raise ValueError("a: required")
        shape = np.shape(self.a)
        object.__setattr__(self, "joint_types",
                           _joint_types(self.joint_types, shape[-1] if shape else 0))
        leaves = [getattr(self, f) for f in JOINT_FIELDS + TRANSFORM_FIELDS]
        if is_traced(*(x for x in leaves if x is not None)):
            self._fill_traced()
        else:
            self._validate()

    def _fill_traced(self):
        """Defaults for a robot built from traced values: the shape and dtype of ``a``."""
        a = jnp.asarray(self.a)
        n, dtype = a.shape[-1], jnp.result_type(a, float)
        for f in JOINT_FIELDS:
            v = getattr(self, f)
            v = jnp.full(a.shape, DEFAULTS[f], dtype) if v is None else jnp.asarray(v)
            if v.shape[-1:] != (n,):
                raise ValueError(f"{f}: expected {n} values (one per joint, as in 'a'), "
                                 f"got shape {v.shape}")
            object.__setattr__(self, f, v)
        for f in TRANSFORM_FIELDS:
            v = getattr(self, f)
            object.__setattr__(self, f, jnp.eye(4, dtype=dtype) if v is None else jnp.asarray(v))

    def _validate(self):
        n = None
        values = {}
        for f in JOINT_FIELDS:
            v = getattr(self, f)
            if v is None:
                if n is None:
                    raise ValueError("a: required")
                if f in ("q_min", "q_max"):
                    _fill_defaults({f: np.full(n, np.nan)}, f, self.joint_types, ())
                v = np.full(n, DEFAULTS[f])
            v = np.asarray(v, dtype=np.float64)
            if v.ndim == 0 and n is not None and f not in ("a", "alpha", "d", "offset"):
                v = np.full(n, float(v))
            if v.ndim != 1:
                raise ValueError(f"{f}: must be a 1-D array of one value per joint, got shape {v.shape}")
            if n is None:
                n = v.shape[0]
                if n < 1:
                    raise ValueError("a: the robot needs at least one joint")
            if v.shape[0] != n:
                raise ValueError(f"{f}: expected {n} values (one per joint, as in 'a'), got {v.shape[0]}")
            if np.any(np.isnan(v)):
                raise ValueError(f"{f}: contains NaN")
            if f in ("a", "alpha", "d", "offset", "I_r") and not np.all(np.isfinite(v)):
                raise ValueError(f"{f}: must be finite, got {v.tolist()}")
            values[f] = v
        _check_limits(values, self.joint_types)
        for f in TRANSFORM_FIELDS:
            values[f] = _check_transform(f, getattr(self, f))
        for f, v in values.items():
            object.__setattr__(self, f, jnp.asarray(v))

    # ----------------------------------------------------------------------------- helpers
    FINITE_FIELDS = ("a", "alpha", "d", "offset", "I_r", "base", "tool")
    GEOMETRY_FIELDS = ("a", "alpha", "d", "offset")

    @property
    def n(self) -> int:
        """Number of joints (static)."""
        return self.a.shape[-1]

    def to_chain(self) -> "Chain":
        """The same arm as a `Chain`: placements that are differentiable closed forms of the DH
        parameters (exact up to rounding; the limits, base, name carried over).

        Standard DH: link i is ``Rz(q_i) [Rz(offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)]``, so the
        bracket is joint i+1's placement (rpy ``(alpha_i, 0, offset_i)``) and the last one joins
        the tool. Modified DH: link i is ``[Rx(alpha_i) Tx(a_i) Tz(d_i)] Rz(q_i) Rz(offset_i)``:
        the bracket is joint i's placement, and ``Rz(offset_i)`` moves to the front of the next
        one (rpy ``(alpha_{i+1}, 0, offset_i)``) or of the tool. Every joint turns about z.
        A prismatic joint's ``Tz(q)`` takes the place of ``Rz(q)``: it commutes with the
        ``Rz(offset)`` and ``Tz(d)`` beside it, so the placements are the same and the chain's
        joint i slides along z (``joint_types`` carried over).
        """
        a, al, d, off = (jnp.asarray(x) for x in (self.a, self.alpha, self.d, self.offset))
        zero = jnp.zeros_like(a)
        sa, ca, so, co = jnp.sin(al), jnp.cos(al), jnp.sin(off), jnp.cos(off)
        if self.convention == "standard":
            xyz = jnp.stack([a * co, a * so, d], axis=-1)
            rpy = jnp.stack([al, zero, off], axis=-1)
            last = _xyz_rpy_matrix(xyz[..., -1, :], rpy[..., -1, :])
            pad = jnp.zeros_like(xyz[..., :1, :])
            xyz = jnp.concatenate([pad, xyz[..., :-1, :]], axis=-2)
            rpy = jnp.concatenate([pad, rpy[..., :-1, :]], axis=-2)
        else:
            off_prev = jnp.concatenate([jnp.zeros_like(off[..., :1]), off[..., :-1]], axis=-1)
            sp, cp = jnp.sin(off_prev), jnp.cos(off_prev)
            y0, z0 = -d * sa, d * ca  # Rx(alpha) (a, 0, d)
            xyz = jnp.stack([cp * a - sp * y0, sp * a + cp * y0, z0], axis=-1)
            rpy = jnp.stack([al, zero, off_prev], axis=-1)
            last = _xyz_rpy_matrix(jnp.zeros_like(xyz[..., -1, :]),
                                   jnp.stack([zero[..., -1], zero[..., -1], off[..., -1]], -1))
        axis = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype=xyz.dtype), xyz.shape)
        return Chain(origin_xyz=xyz, origin_rpy=rpy, axis=axis, q_min=self.q_min,
                     q_max=self.q_max, qd_max=self.qd_max, tau_rated=self.tau_rated,
                     I_r=self.I_r, qdd_max=self.qdd_max, base=self.base,
                     tool=last @ jnp.asarray(self.tool),
                     name=self.name,
                     joint_names=tuple(f"joint{i + 1}" for i in range(self.n)),
                     joint_types=self.joint_types)

    def to_dict(self, degrees: bool = True) -> dict:
        """Plain-Python description (angles in degrees with ``_deg`` keys when ``degrees``, to
        15 significant digits: no radian round-trip noise). With prismatic joints, ``sigma``
        and the prismatic joints' limits under the metre keys (`_fields_dict`); an
        all-revolute arm's description has neither, as before joint kinds existed."""
        out = {"name": self.name, "convention": self.convention,
               **_fields_dict(self, JOINT_FIELDS, degrees)}
        if self.has_prismatic:
            out["sigma"] = [int(p) for p in self.prismatic]
        return out

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> "DHRobot":
        """Build from a mapping.

        Each per-joint field is given in SI (``alpha``, ``offset``, ``q_min``, ``q_max`` in
        radians, ``qd_max`` in rad/s, ``qdd_max`` in rad/s^2) or in degrees with the unit in
        the key (``alpha_deg``, ``q_min_deg``, ``qd_max_deg_per_s``, ``qdd_max_deg_per_s2``), or
        with a ``units`` table such as
        ``units = {angles = "deg"}`` that applies to every unsuffixed angle key.
        ``sigma`` (one 0 revolute / 1 prismatic per joint, as roboticstoolbox) or
        ``joint_types`` give the joint kinds; with prismatic joints the degree keys of the
        joint-variable fields list the revolute joints only and the metre keys (``q_min_m``,
        ``qd_max_m_per_s``) the prismatic ones (`_pop_joint_variable`).
        Unknown keys raise, naming the key.
        """
        spec = dict(spec)
        units = spec.pop("units", {}) or {}
        if not isinstance(units, Mapping):
            raise ValueError("units: must be a table such as {angles = 'deg'}")
        for k in units:
            if k != "angles":
                raise ValueError(f"units.{k}: unknown unit key (allowed: angles)")
        angle_unit = units.get("angles", "rad")
        if angle_unit not in ("rad", "deg"):
            raise ValueError(f"units.angles: must be 'rad' or 'deg', got {angle_unit!r}")
        kw: dict[str, Any] = {}
        for key in ("name", "convention"):
            if key in spec:
                kw[key] = spec.pop(key)
        if "sigma" in spec and "joint_types" in spec:
            raise ValueError("sigma: given twice (as sigma and joint_types)")
        kinds_key = "sigma" if "sigma" in spec else "joint_types"
        if "sigma" in spec:
            kw["joint_types"] = _sigma_types(spec.pop("sigma"))
        elif "joint_types" in spec:
            kw["joint_types"] = spec.pop("joint_types")
        # The kinds decide what the limit keys mean, so they are read first (n from a).
        shape = np.shape(_as_float_array(spec["a"], "a")) if "a" in spec else ()
        types = ()
        if len(shape) == 1 and shape[0] > 0:
            types = _joint_types(kw.get("joint_types"), shape[0], kinds_key)
            if "joint_types" in kw:
                kw["joint_types"] = types
        for f in JOINT_FIELDS:
            deg_key = degree_key(f)
            if f in JOINT_VARIABLE_FIELDS and types and (
                    "prismatic" in types or metre_key(f) in spec):
                v = _pop_joint_variable(spec, f, types, (), angle_unit)
                if v is not None:
                    kw[f] = _fill_defaults({f: v}, f, types, ())
            elif f in ANGLE_FIELDS and deg_key in spec:
                if f in spec:
                    raise ValueError(f"{f}: given twice (as {f} and {deg_key})")
                kw[f] = _as_float_array(spec.pop(deg_key), deg_key) * (math.pi / 180.0)
            elif f in spec:
                v = _as_float_array(spec.pop(f), f)
                kw[f] = v * (math.pi / 180.0) if (f in ANGLE_FIELDS and angle_unit == "deg") else v
        for f in TRANSFORM_FIELDS:
            if f in spec:
                kw[f] = _as_float_array(spec.pop(f), f)
        if spec:
            raise ValueError(f"{sorted(spec)[0]}: unknown robot key")
        for f in ("a", "alpha", "d", "offset"):
            if f not in kw:
                raise ValueError(f"{f}: required robot key missing")
        if "name" in kw and not isinstance(kw["name"], str):
            raise ValueError("name: must be a string")
        return cls(**kw)

    @classmethod
    def from_toml(cls, path: str | Path, table: str | None = None) -> "DHRobot":
        """Build from a TOML file (top level, or the table ``table``, e.g. ``"robot"``)."""
        path = Path(path)
        try:
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise ValueError(f"robot file: {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"robot file: {path} is not valid TOML ({exc})") from None
        if table is not None:
            if table not in data:
                raise ValueError(f"{table}: table missing from {path}")
            data = data[table]
        return cls.from_dict(data)

    def __repr__(self) -> str:
        return f"DHRobot(name={self.name!r}, convention={self.convention!r}, n={self.n})"


def _as_float_array(v: Any, key: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: must be numbers, got {v!r}") from None
    return arr




def _xyz_rpy_matrix(xyz, rpy):
    """(..., 4, 4) transforms ``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's ``origin``) from
    (..., 3) translations and fixed-axis roll-pitch-yaw angles in radians."""
    xyz, rpy = jnp.asarray(xyz), jnp.asarray(rpy)
    sr, sp, sy = (jnp.sin(rpy[..., k]) for k in range(3))
    cr, cp, cy = (jnp.cos(rpy[..., k]) for k in range(3))
    R = jnp.stack([
        jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        jnp.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)
    top = jnp.concatenate([R, xyz[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=top.dtype),
                              top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


CHAIN_JOINT_FIELDS = ("origin_xyz", "origin_rpy", "axis")


@pytree_dataclass
class Chain(Arm):
    """A serial arm of revolute and prismatic joints, each placed relative to the previous
    joint's frame.

    Joint i's frame (the frame of the link it moves) is, in the world,
    ``base @ P_1 @ Rot(k_1, q_1) @ ... @ P_i @ Rot(k_i, q_i)`` and the end effector is that of
    the last joint ``@ tool``; a prismatic joint's ``Rot(k_i, q_i)`` is the translation
    ``T(q_i k_i)`` by q_i metres along its axis. Per joint (URDF's ``<origin>`` and ``<axis>``):
      origin_xyz (n, 3)  the placement's translation, metres
      origin_rpy (n, 3)  its rotation as fixed-axis roll, pitch, yaw, radians: ``Rz Ry Rx``
      axis (n, 3)        the joint axis in the joint's frame, a unit vector (normalised here)
      q_min, q_max, qd_max, tau_rated, I_r, qdd_max (n,)  as for `DHRobot` (same defaults;
                         a URDF file has no acceleration limit: `from_urdf` leaves qdd_max inf)
    base, tool: (4, 4) world<-first placement's parent frame and last joint frame<-tool.
    name, joint_names: labels (no part of the pytree's structure).
    joint_types: static, one of `JOINT_TYPES` per joint (default all revolute). A prismatic
      joint's limits are metres (m/s, m/s^2; no default travel), its tau_rated a force (N) and
      its I_r a mass (kg).

    Every numeric field is a leaf: ``jax.grad`` differentiates with respect to the placements
    (calibration) as it does for a DH table's parameters; a study perturbs
    ``origin_xyz[j][c]``. Built from traced values the defaults are filled and the checks skipped.
    """

    origin_xyz: Any
    origin_rpy: Any
    axis: Any
    q_min: Any = None
    q_max: Any = None
    qd_max: Any = None
    tau_rated: Any = None
    I_r: Any = None
    base: Any = None
    tool: Any = None
    name: str = label_field(default="chain")
    joint_names: tuple = label_field(default=())
    qdd_max: Any = None
    joint_types: tuple = static_field(default=())

    FINITE_FIELDS = ("origin_xyz", "origin_rpy", "axis", "I_r", "base", "tool")
    GEOMETRY_FIELDS = ("origin_xyz", "origin_rpy")

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise ValueError(f"name: must be a string, got {self.name!r}")
        if self.origin_xyz is None:
            raise ValueError("origin_xyz: required")
        shape = np.shape(self.origin_xyz)
        object.__setattr__(self, "joint_types",
                           _joint_types(self.joint_types, shape[-2] if len(shape) >= 2 else 0))
        leaves = [getattr(self, f) for f in CHAIN_JOINT_FIELDS + LIMIT_FIELDS + TRANSFORM_FIELDS]
        if is_traced(*(x for x in leaves if x is not None)):
            xyz = jnp.asarray(self.origin_xyz)
            shape, dtype = xyz.shape[:-1], jnp.result_type(xyz, float)
            for f in LIMIT_FIELDS:
                v = getattr(self, f)
                object.__setattr__(self, f, jnp.full(shape, DEFAULTS[f], dtype) if v is None
                                   else jnp.asarray(v))
            for f in TRANSFORM_FIELDS:
                v = getattr(self, f)
                object.__setattr__(self, f, jnp.eye(4, dtype=dtype) if v is None
                                   else jnp.asarray(v))
        else:
            self._validate()
        names = tuple(self.joint_names) or tuple(f"joint{i + 1}" for i in range(self.n))
        if len(names) != self.n or not all(isinstance(x, str) for x in names):
            raise ValueError(f"joint_names: expected {self.n} strings (one per joint), "
                             f"got {list(names)!r}")
        object.__setattr__(self, "joint_names", names)

    def _validate(self):
        values = {}
        n = None
        for f in CHAIN_JOINT_FIELDS:
            v = getattr(self, f)
            if v is None:
                raise ValueError(f"{f}: required")
            v = _as_float_array(v, f)
            if v.ndim != 2 or v.shape[1] != 3:
                raise ValueError(f"{f}: must be one (x, y, z) row per joint, shape (n, 3), "
                                 f"got shape {v.shape}")
            if n is None:
                n = v.shape[0]
                if n < 1:
                    raise ValueError(f"{f}: the robot needs at least one joint")
            if v.shape[0] != n:
                raise ValueError(f"{f}: expected {n} rows (one per joint, as in origin_xyz), "
                                 f"got {v.shape[0]}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{f}: must be finite, got {v.tolist()}")
            values[f] = v
        norm = np.linalg.norm(values["axis"], axis=1)
        bad = np.nonzero(np.abs(norm - 1.0) > 1e-6)[0]
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"axis: joint {j + 1} axis {values['axis'][j].tolist()} must be a "
                             f"unit vector (norm {norm[j]:.6g})")
        values["axis"] = values["axis"] / norm[:, None]
        for f in LIMIT_FIELDS:
            v = getattr(self, f)
            if v is None and f in ("q_min", "q_max"):
                _fill_defaults({f: np.full(n, np.nan)}, f, self.joint_types,
                               tuple(self.joint_names) if len(self.joint_names) == n else ())
            v = np.full(n, DEFAULTS[f]) if v is None else _as_float_array(v, f)
            if v.ndim == 0:
                v = np.full(n, float(v))
            if v.shape != (n,):
                raise ValueError(f"{f}: expected {n} values (one per joint), got shape {v.shape}")
            if np.any(np.isnan(v)):
                raise ValueError(f"{f}: contains NaN")
            if f == "I_r" and not np.all(np.isfinite(v)):
                raise ValueError(f"{f}: must be finite, got {v.tolist()}")
            values[f] = v
        _check_limits(values, self.joint_types)
        for f in TRANSFORM_FIELDS:
            values[f] = _check_transform(f, getattr(self, f))
        for f, v in values.items():
            object.__setattr__(self, f, jnp.asarray(v))

    def placements(self):
        """Each joint's placement ``T(origin_xyz) R(origin_rpy)`` from its parent frame,
        (..., n, 4, 4)."""
        return _xyz_rpy_matrix(self.origin_xyz, self.origin_rpy)

    def to_dict(self, degrees: bool = True) -> dict:
        """Plain-Python description (rpy and angle limits in degrees, ``_deg`` keys, when
        ``degrees``; a prismatic joint's limits in metres under the metre keys, with
        ``joint_types``; an all-revolute chain's has no ``joint_types``); `Chain.from_dict`
        reads it back."""
        out = {"name": self.name, "joint_names": list(self.joint_names),
               **_fields_dict(self, (*CHAIN_JOINT_FIELDS, *LIMIT_FIELDS), degrees,
                              angles=("origin_rpy",))}
        if self.has_prismatic:
            out["joint_types"] = list(self.joint_types)
        return out

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> "Chain":
        """Build from a mapping: the fields, angles in radians or in degrees with the unit in
        the key (``origin_rpy_deg``, ``q_min_deg``, ``qd_max_deg_per_s``,
        ``qdd_max_deg_per_s2``); ``joint_types`` (default all revolute), and with prismatic
        joints their limits under the metre keys (``q_min_m``, ``qd_max_m_per_s``: the degree
        keys then list the revolute joints only). Unknown keys raise."""
        spec = dict(spec)
        kw: dict[str, Any] = {}
        for key in ("name", "joint_names", "joint_types"):
            if key in spec:
                kw[key] = spec.pop(key)
        if "joint_names" in kw:
            kw["joint_names"] = tuple(kw["joint_names"])
        # The kinds decide what the limit keys mean, so they are read first (n from the rows).
        shape = np.shape(_as_float_array(spec["origin_xyz"], "origin_xyz")) \
            if "origin_xyz" in spec else ()
        types = ()
        if len(shape) == 2 and shape[0] > 0:
            types = _joint_types(kw.get("joint_types"), shape[0])
            if "joint_types" in kw:
                kw["joint_types"] = types
        names = kw.get("joint_names", ())
        names = names if len(names) == len(types) else ()
        for f in CHAIN_JOINT_FIELDS + LIMIT_FIELDS:
            deg_key = degree_key(f)
            if f in JOINT_VARIABLE_FIELDS and types and (
                    "prismatic" in types or metre_key(f) in spec):
                v = _pop_joint_variable(spec, f, types, names)
                if v is not None:
                    kw[f] = _fill_defaults({f: v}, f, types, names)
            elif f in ANGLE_FIELDS + ("origin_rpy",) and deg_key in spec:
                if f in spec:
                    raise ValueError(f"{f}: given twice (as {f} and {deg_key})")
                kw[f] = _as_float_array(spec.pop(deg_key), deg_key) * (math.pi / 180.0)
            elif f in spec:
                kw[f] = _as_float_array(spec.pop(f), f)
        for f in TRANSFORM_FIELDS:
            if f in spec:
                kw[f] = _as_float_array(spec.pop(f), f)
        if spec:
            raise ValueError(f"{sorted(spec)[0]}: unknown chain key")
        for f in CHAIN_JOINT_FIELDS:
            if f not in kw:
                raise ValueError(f"{f}: required chain key missing")
        return cls(**kw)

    def __repr__(self) -> str:
        return f"Chain(name={self.name!r}, n={self.n})"


def is_arm(robot) -> bool:
    """Whether ``robot`` is an arm the pipeline takes (a `DHRobot` or a `Chain`)."""
    return isinstance(robot, Arm)
