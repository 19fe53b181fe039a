"""`DHRobot`: a serial revolute arm described by Denavit-Hartenberg parameters.

The robot is a frozen pytree: its numeric fields are leaves (so it can be jitted, vmapped over a
batch of DH tables and differentiated with respect to its parameters) `convention` is static and
`name` a label that takes no part in the tree's structure. Units inside are radians, metres, rad/s, N m and kg m^2; degrees appear only at the
edges (`from_dict` / `from_toml` with keys ending in `_deg`).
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
JOINT_FIELDS = ("a", "alpha", "d", "offset", "q_min", "q_max", "qd_max", "tau_rated", "I_r")
# Fields given in radians (or rad/s); a TOML/dict key may carry them in degrees as `<name>_deg`.
ANGLE_FIELDS = ("alpha", "offset", "q_min", "q_max", "qd_max")
TRANSFORM_FIELDS = ("base", "tool")

DEFAULTS = {
    # Documented defaults for what a DH table alone does not give.
    "q_min": -2.0 * math.pi,  # rad: two turns in all, a typical space-arm joint range
    "q_max": 2.0 * math.pi,  # rad
    "qd_max": math.inf,  # rad/s: unlimited unless stated
    "tau_rated": math.inf,  # N m: unlimited unless stated
    "I_r": 1.0,  # kg m^2: unit rotational inertia (the paper gives none)
}


@pytree_dataclass
class DHRobot:
    """A serial arm of revolute joints in standard or modified (Craig) DH form.

    Per joint i (all shape ``(n,)``):
      a, d           link length and offset, metres
      alpha          link twist, radians
      offset         joint angle at joint variable 0: angle = q + offset, radians
      q_min, q_max   joint-variable limits, radians (default -2 pi, 2 pi)
      qd_max         joint speed limit, rad/s (default inf)
      tau_rated      rated joint torque, N m (default inf)
      I_r            joint rotational inertia, kg m^2 (default 1, eq. 18)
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

    def __post_init__(self):
        if self.convention not in CONVENTIONS:
            raise ValueError(
                f"convention: must be one of {CONVENTIONS}, got {self.convention!r}"
            )
        if not isinstance(self.name, str):
            raise ValueError(f"name: must be a string, got {self.name!r}")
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
        for f in ("q_min", "q_max"):
            if not np.all(np.isfinite(values[f])):
                raise ValueError(
                    f"{f}: joint limits must be finite radians, got {values[f].tolist()}"
                )
        bad = np.nonzero(values["q_min"] > values["q_max"])[0]
        if bad.size:
            j = int(bad[0])
            lo, hi = values["q_min"][j], values["q_max"][j]
            raise ValueError(
                f"q_min: lower limit above upper at joint {j + 1} ({lo:.6g} > {hi:.6g} rad, "
                f"{math.degrees(lo):.6g} > {math.degrees(hi):.6g} deg)"
            )
        for f in ("qd_max", "tau_rated"):
            if np.any(values[f] <= 0):
                raise ValueError(f"{f}: must be > 0 (inf for no limit), got {values[f].tolist()}")
        if np.any(values["I_r"] < 0):
            raise ValueError(f"I_r: rotational inertia must be >= 0, got {values['I_r'].tolist()}")
        for f in TRANSFORM_FIELDS:
            v = getattr(self, f)
            v = np.eye(4) if v is None else np.asarray(v, dtype=np.float64)
            if v.shape != (4, 4):
                raise ValueError(f"{f}: must be a (4, 4) homogeneous transform, got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{f}: must be finite")
            R = v[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-8) or not np.allclose(v[3], [0, 0, 0, 1]):
                raise ValueError(f"{f}: rotation part must be orthonormal and last row [0, 0, 0, 1]")
            values[f] = v
        for f, v in values.items():
            object.__setattr__(self, f, jnp.asarray(v))

    # ----------------------------------------------------------------------------- helpers
    @property
    def n(self) -> int:
        """Number of joints (static)."""
        return self.a.shape[-1]

    def replace(self, **changes) -> "DHRobot":
        """A copy with some fields changed (validated again when values are concrete)."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        kw.update(changes)
        return DHRobot(**kw)

    def astype(self, dtype) -> "DHRobot":
        """The same robot with every numeric leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def to_dict(self, degrees: bool = True) -> dict:
        """Plain-Python description (angles in degrees with ``_deg`` keys when ``degrees``, to
        15 significant digits: no radian round-trip noise)."""
        out: dict = {"name": self.name, "convention": self.convention}
        for f in JOINT_FIELDS:
            v = np.asarray(self.__dict__[f], dtype=np.float64)
            if degrees and f in ANGLE_FIELDS:
                out[f + ("_deg_per_s" if f == "qd_max" else "_deg")] = round_written(
                    np.degrees(v).tolist())
            else:
                out[f] = v.tolist()
        for f in TRANSFORM_FIELDS:
            out[f] = np.asarray(self.__dict__[f]).tolist()
        return out

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> "DHRobot":
        """Build from a mapping.

        Each per-joint field is given in SI (``alpha``, ``offset``, ``q_min``, ``q_max`` in
        radians, ``qd_max`` in rad/s) or in degrees with the unit in the key (``alpha_deg``,
        ``q_min_deg``, ``qd_max_deg_per_s``), or with a ``units`` table such as
        ``units = {angles = "deg"}`` that applies to every unsuffixed angle key.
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
        for f in JOINT_FIELDS:
            deg_key = f + ("_deg_per_s" if f == "qd_max" else "_deg")
            if f in ANGLE_FIELDS and deg_key in spec:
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


