"""Joint error models: joint angle -> per-joint error standard deviation (eq. 19, 23).

A model is a pytree with a method ``std(q) -> (n,)`` in radians for joint variables ``q`` (n,)
in radians (a prismatic joint's variable and std in metres: every unit is the joint's own).
Models are separable, as eq. 19 states (``dtheta_i = v(theta_i)``): joint i's error
depends on joint i's angle only. That is what makes ``theta_tilde`` (the least-error angle inside
the limits) a per-joint minimisation.

The paper's eq. 23 ``v(theta) = 0.03 / 270^2 theta^2 + 0.005`` is read with theta in degrees and
v a standard deviation in degrees (docs/paper_reading.md); `QuadraticErrorModel` states its units in its
field names. A prismatic joint's error is a length: the model's metre fields (``coeff_per_m2``,
``const_m``, ``center_m``) give it, selected by the static mask ``prismatic``
(`QuadraticErrorModel.for_robot`); a model without that mask is every joint revolute and runs
exactly the arithmetic it ran before joint kinds existed.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import sqrt0
from .._pytree import is_traced, label_field, pytree_dataclass, static_field
from ..arm.robot import Arm

_DEG = math.pi / 180.0
READINGS = ("std", "variance")


@pytree_dataclass
class QuadraticErrorModel:
    """``v(theta) = coeff_per_deg2 * (theta_deg - center_deg)^2 + const_deg`` per joint (eq. 23),
    read as the error's standard deviation in degrees (``reading="std"``, the default) or as
    its variance in deg^2 (``reading="variance"``: std_deg = sqrt(v); docs/paper_reading.md §7).

    The coefficients are scalars or (n,) per joint, pytree leaves, so a batch of models (leaves
    with a leading axis) can be vmapped over in a sensitivity study. ``reading`` is a label:
    the two readings differ only in the leaf ``variance`` (0.0 or 1.0, set from ``reading``),
    so they share one compiled program (the readings table compiles each stage once per DH
    convention, not twice). The defaults are eq. 23.

    Prismatic joints (``prismatic``, a static tuple of bools per joint, e.g. ``robot.prismatic``;
    empty: every joint revolute): at a joint marked True the std is
    ``v = coeff_per_m2 * (q_m - center_m)^2 + const_m`` in metres (q in metres; the variance
    reading: m^2), and the degree fields' entries there are unused; elsewhere the degree fields
    as above, whose metre fields' entries are unused. ``const_m`` is then required (no default:
    eq. 23 says nothing of a length), ``coeff_per_m2`` and ``center_m`` default 0. Without
    prismatic joints the metre fields must be left out (None: no leaves, so the model's
    leaves and compiled programs are those of eq. 23's model).
    """

    coeff_per_deg2: Any = 0.03 / 270.0**2
    const_deg: Any = 0.005
    center_deg: Any = 0.0
    reading: str = label_field(default="std")
    variance: Any = dataclasses.field(init=False, default=None)  # from reading
    coeff_per_m2: Any = None
    const_m: Any = None
    center_m: Any = None
    prismatic: tuple = static_field(default=())

    @classmethod
    def for_robot(cls, robot: Arm, **kwargs) -> "QuadraticErrorModel":
        """The model with ``robot``'s prismatic mask (every joint revolute: none)."""
        return cls(**kwargs, prismatic=robot.prismatic if robot.has_prismatic else ())

    def __post_init__(self):
        if self.reading not in READINGS:
            raise ValueError(f"reading: must be one of {READINGS}, got {self.reading!r}")
        object.__setattr__(self, "variance", jnp.asarray(float(self.reading == "variance")))
        mask = tuple(self.prismatic) if self.prismatic is not None else ()
        if not all(isinstance(x, (bool, np.bool_)) for x in mask):
            raise ValueError(f"prismatic: must be one True/False per joint, got {mask!r}")
        # All revolute: the empty mask, so a model built for a revolute arm is the plain model.
        mask = tuple(bool(x) for x in mask) if any(mask) else ()
        object.__setattr__(self, "prismatic", mask)
        metre = ("coeff_per_m2", "const_m", "center_m")
        if not mask:
            for name in metre:
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: only for prismatic joints, and this model has "
                                     f"none (build it with QuadraticErrorModel.for_robot(robot, "
                                     f"...) for an arm with prismatic joints)")
        else:
            if self.const_m is None:
                raise ValueError("const_m: required with prismatic joints (their error std in "
                                 "metres; eq. 23's degrees apply to revolute joints only)")
            for name in ("coeff_per_m2", "center_m"):
                if getattr(self, name) is None:
                    object.__setattr__(self, name, 0.0)
        coefficients = [f for f in dataclasses.fields(self)
                        if f.name not in ("reading", "variance", "prismatic")
                        and getattr(self, f.name) is not None]
        # Built from traced values (a study vmapping over a coefficient, a jitted sweep): keep the
        # tracers and skip the checks, as DHRobot and Task do.
        if is_traced(*(getattr(self, f.name) for f in coefficients)):
            return
        for f in coefficients:
            v = np.asarray(getattr(self, f.name), dtype=np.float64)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{f.name}: must be finite, got {v.tolist()}")
            if v.ndim > 1:
                raise ValueError(f"{f.name}: must be a scalar or one value per joint")
            if mask and v.ndim == 1 and v.shape[0] != len(mask):
                raise ValueError(f"{f.name}: expected a number or {len(mask)} values (one per "
                                 f"joint), got {v.shape[0]}")
            object.__setattr__(self, f.name, jnp.asarray(v))
        for name in ("coeff_per_deg2", "const_deg", "coeff_per_m2", "const_m"):
            if getattr(self, name) is None:
                continue
            v = np.asarray(getattr(self, name))
            if np.any(v < 0):
                raise ValueError(f"{name}: must be >= 0 so the std is never negative, got {v.tolist()}")

    def std(self, q):
        """(n,) rad -> (n,) rad standard deviation (m, from m, at a prismatic joint)."""
        q_deg = q / _DEG
        v = self.coeff_per_deg2 * (q_deg - self.center_deg) ** 2 + self.const_deg
        out = _DEG * jnp.where(self.variance > 0.5, sqrt0(v), v)
        if self.prismatic:
            # The length reading at prismatic joints; the static mask keeps a revolute model's
            # program free of it.
            vm = self.coeff_per_m2 * (q - self.center_m) ** 2 + self.const_m
            out = jnp.where(jnp.asarray(self.prismatic),
                            jnp.where(self.variance > 0.5, sqrt0(vm), vm), out)
        return out

    def to_dict(self) -> dict:
        out = {"kind": "quadratic", **{f.name: np.asarray(getattr(self, f.name)).tolist()
                                       for f in dataclasses.fields(self) if f.init
                                       and f.name not in ("prismatic", "coeff_per_m2",
                                                          "const_m", "center_m")},
               "units": "theta in degrees; v the std in degrees (reading std) or the variance "
                        "in deg^2 (reading variance), eq. 23"}
        if self.prismatic:
            out.update({name: np.asarray(getattr(self, name)).tolist()
                        for name in ("coeff_per_m2", "const_m", "center_m")})
            out["prismatic"] = list(self.prismatic)
            out["units"] += ("; at a prismatic joint (prismatic true) q and v in metres (the "
                             "variance in m^2), the metre keys; the degree keys' entries unused")
        return out


def check_model(model, robot: Arm) -> None:
    """Raise ``ValueError`` if a `QuadraticErrorModel`'s prismatic mask is not ``robot``'s
    (its degree formula would read a prismatic joint's metres as degrees, or the reverse).
    Static: works inside a trace. Other models are the user's: not checked."""
    if not isinstance(model, QuadraticErrorModel):
        return
    want = tuple(robot.prismatic) if robot.has_prismatic else ()
    if model.prismatic == want:
        return
    if not want:
        raise ValueError("error_model: has prismatic joints but the robot has none (build it "
                         "with QuadraticErrorModel.for_robot(robot, ...))")
    names = getattr(robot, "joint_names", ()) or tuple(f"joint{i + 1}" for i in range(robot.n))
    which = ", ".join(repr(names[j]) for j in range(robot.n) if want[j])
    raise ValueError(f"error_model: the robot's prismatic joints ({which}) need the model's "
                     f"metre keys (const_m, coeff_per_m2, center_m) and its mask: build it with "
                     f"QuadraticErrorModel.for_robot(robot, const_m=...), not the degree "
                     f"formula alone")


@pytree_dataclass
class FunctionErrorModel:
    """Any differentiable ``fn(q_rad (n,), params) -> std_rad (n,)``, elementwise per joint.

    ``params`` is a pytree (its leaves are traced, so a study can vmap over them); ``fn`` is
    static. Example: ``FunctionErrorModel(lambda q, p: p["s0"] * (1 + jnp.sin(q) ** 2), {"s0":
    1e-4})``.
    """

    fn: Callable = static_field()
    params: Any = None

    def __post_init__(self):
        # A non-callable fn would otherwise fail only later, deep inside a jitted plan.
        if not callable(self.fn):
            raise ValueError(f"fn: must be callable fn(q_rad, params) -> std_rad, got {self.fn!r}")

    def std(self, q):
        return self.fn(q, self.params)

    def to_dict(self) -> dict:
        return {"kind": "function", "fn": getattr(self.fn, "__name__", repr(self.fn)),
                "units": "q and std in radians"}


def paper_error_model() -> QuadraticErrorModel:
    """Eq. 23: ``v(theta) = 0.03 / 270^2 theta^2 + 0.005``, theta and v in degrees."""
    return QuadraticErrorModel()


@jax.jit
def joint_std_along(model, q_path):
    """Per-cycle, per-joint std along a path: (rows, n) rad -> (rows, n) rad (eq. 22). Jitted,
    so an eager call does not trace its vmap again."""
    return jax.vmap(model.std)(q_path)


@partial(jax.jit, static_argnames=("grid", "iters"))
def theta_tilde(model, robot: Arm, *, grid: int = 2049, iters: int = 60):
    """The least-error angle of each joint inside its limits, (n,) rad (eq. 20's ``theta~``).

    Computed from the model, not assumed: a dense grid over ``[q_min, q_max]`` per joint, then
    golden-section refinement of the best grid cell. Exact for models unimodal on that cell;
    a minimum at a limit is returned at the limit. A prismatic joint's in metres (its limits').
    """
    check_model(model, robot)
    lo, hi = jnp.asarray(robot.q_min), jnp.asarray(robot.q_max)
    u = jnp.linspace(0.0, 1.0, grid)
    Q = lo[None, :] + u[:, None] * (hi - lo)[None, :]
    S = jax.vmap(model.std)(Q)
    k = jnp.argmin(S, axis=0)
    step = (hi - lo) / (grid - 1)
    a = jnp.clip(lo + (k - 1) * step, lo, hi)
    b = jnp.clip(lo + (k + 1) * step, lo, hi)
    g = (math.sqrt(5.0) - 1.0) / 2.0

    def body(_, ab):
        a, b = ab
        c, d = b - g * (b - a), a + g * (b - a)
        left = model.std(c) < model.std(d)
        return jnp.where(left, a, c), jnp.where(left, d, b)

    a, b = jax.lax.fori_loop(0, iters, body, (a, b))
    mid = 0.5 * (a + b)
    # Keep the grid point if refinement did not beat it (flat or non-unimodal cells).
    best_grid = lo + k * step
    better = model.std(mid) < model.std(best_grid)
    return jnp.where(better, mid, best_grid)
