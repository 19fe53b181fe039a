"""Input checks shared by the stages: each names the field and the allowed range, and raises
``ValueError`` before any computation.

Every check returns the value in its plain Python type (a float, an int, a str, a bool), so a
caller writes ``runs = integer("runs", runs, low=1)`` and goes on with a checked value.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def _range(low, high, low_open, high_open, fmt) -> str:
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{fmt(low)}, {fmt(high)}{')' if high_open else ']'}"
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {fmt(low)}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {fmt(high)}")
    return " and ".join(parts)


def number(name: str, v, *, low=None, high=None, low_open: bool = False,
           high_open: bool = False, unit: str = "") -> float:
    """A finite real number (not a bool) within ``[low, high]`` (an end open when ``low_open``
    / ``high_open``; None: unbounded). ``unit`` is named in the message."""
    where = f" {unit}" if unit else ""
    allowed = _range(low, high, low_open, high_open, lambda x: f"{x:g}")
    want = f"a finite number{' ' + allowed if allowed else ''}{where}"
    bad = isinstance(v, (bool, np.bool_, str, bytes)) or np.ndim(v) != 0
    try:
        x = float(v) if not bad else math.nan
    except (TypeError, ValueError):
        bad = True
    if bad or getattr(getattr(v, "dtype", None), "kind", "f") == "b":
        raise ValueError(f"{name}: must be {want}, got {type(v).__name__} {v!r}")
    if not math.isfinite(x) or (low is not None and (x <= low if low_open else x < low)) or (
            high is not None and (x >= high if high_open else x > high)):
        raise ValueError(f"{name}: must be {want}, got {x!r}")
    return x


def integer(name: str, v, *, low: int | None = None, high: int | None = None) -> int:
    """An integer (not a bool, not a float) within ``[low, high]`` (None: unbounded)."""
    allowed = _range(low, high, False, False, str)
    want = f"an integer{' ' + allowed if allowed else ''}"
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name}: must be {want}, got {type(v).__name__} {v!r}")
    if (low is not None and v < low) or (high is not None and v > high):
        raise ValueError(f"{name}: must be {want}, got {v}")
    return int(v)


def choice(name: str, v, allowed: Sequence[str]) -> str:
    """One of the strings ``allowed``."""
    if not isinstance(v, str) or v not in allowed:
        raise ValueError(f"{name}: must be one of {tuple(allowed)}, got {v!r}")
    return v


def boolean(name: str, v) -> bool:
    """True or False (a Python or numpy bool; not 0 or 1)."""
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{name}: must be true or false, got {v!r}")
    return bool(v)


def probability(name: str, v) -> float:
    """A number strictly inside (0, 1): a confidence level, a target reliability."""
    return number(name, v, low=0.0, high=1.0, low_open=True, high_open=True)


def finite_array(name: str, v, *, shape=None, min_shape=None, dims: str | None = None,
                 unit: str = "") -> np.ndarray:
    """``v`` as a float64 array with every entry finite (no NaN or inf).

    shape: the required shape, an int per axis or None for any size (None: any shape).
    min_shape: the smallest size per axis (an int or None per axis of ``shape``).
    dims, unit: how the message names the axes (``"rows, 7"``) and the unit (``"rad"``).
    """
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers, got {type(v).__name__}") from None
    if shape is not None:
        want = dims or ", ".join("?" if d is None else str(d) for d in shape)
        if len(shape) == 1:
            want += ","
        low = min_shape or (None,) * len(shape)
        if arr.ndim != len(shape) or any(
                (d is not None and a != d) or (m is not None and a < m)
                for a, d, m in zip(arr.shape, shape, low)):
            least = ", ".join(f"axis {i} >= {m}" for i, m in enumerate(low) if m is not None)
            raise ValueError(f"{name}: expected shape ({want}){' ' + unit if unit else ''}"
                             f"{' with ' + least if least else ''}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = f" (first at index {tuple(int(i) for i in bad)})" if arr.ndim else ""
        raise ValueError(f"{name}: must be finite (no NaN or inf){where}")
    return arr


def _angle(x: float) -> str:
    return f"{x:.6g} rad ({math.degrees(x):.6g} deg)"


# Slack on joint limits, rad: a path planned to stop exactly at a limit passes (rounding in the
# planner or a CSV's 17 digits), a path beyond it by more than rounding does not.
JOINT_LIMIT_TOL_RAD = 1e-9


def _limit_tol(q: np.ndarray, dtype) -> float:
    """`JOINT_LIMIT_TOL_RAD`, or a few rounding units of the path's own precision if larger (a
    float32 path: its rows carry ~1e-7 relative rounding, which a float64 slack would refuse)."""
    eps = float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0
    scale = max(1.0, float(np.max(np.abs(q)))) if q.size else 1.0
    return max(JOINT_LIMIT_TOL_RAD, 8.0 * eps * scale)


def joint_range(name: str, q, q_min, q_max, *, row_names=None, dtype=np.float64) -> None:
    """Refuse a joint path ``q`` (rows, n) rad outside ``[q_min, q_max]`` (n,) rad, naming the
    first offending row and joint (1-based), its value and the limit in rad and deg.

    row_names: a callable ``row index -> text`` (``"row 3"`` by default; ``"line 5"`` for a
    file). dtype: the precision the path was given in (sets the slack, `_limit_tol`)."""
    q = np.asarray(q, dtype=np.float64)
    lo, hi = np.asarray(q_min, dtype=np.float64), np.asarray(q_max, dtype=np.float64)
    tol = _limit_tol(q, dtype)
    bad = (q < lo - tol) | (q > hi + tol)
    if not np.any(bad):
        return
    k, j = (int(i) for i in np.argwhere(bad)[0])
    label = row_names(k) if row_names else f"row {k}"
    below = q[k, j] < lo[j]
    side, limit = ("below q_min", lo[j]) if below else ("above q_max", hi[j])
    raise ValueError(f"{name}: {label}, joint {j + 1} = {_angle(q[k, j])} is {side} "
                     f"{_angle(limit)} (the robot's joint range is [{_angle(lo[j])}, "
                     f"{_angle(hi[j])}]; a path in degrees? give radians)")


def joint_speed(name: str, q, qd_max, dt_s, *, row_names=None, dtype=np.float64) -> None:
    """Refuse a joint path ``q`` (rows, n) rad whose step between consecutive rows,
    ``|q_k - q_{k-1}| / dt``, exceeds ``qd_max`` (n,) rad/s, naming the first offending step and
    joint. dt_s: the time step in seconds, a number or (rows - 1,) per step."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[0] < 2:
        return
    dt = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), (q.shape[0] - 1,))[:, None]
    limit = np.asarray(qd_max, dtype=np.float64)
    step = np.abs(np.diff(q, axis=0))
    bad = step > limit[None, :] * dt + 2.0 * _limit_tol(q, dtype)  # a difference of two rows
    if not np.any(bad):
        return
    k, j = (int(i) for i in np.argwhere(bad)[0])
    label = (lambda i: row_names(i)) if row_names else (lambda i: f"row {i}")
    speed = step[k, j] / dt[k, 0]
    raise ValueError(f"{name}: joint {j + 1} moves {_angle(step[k, j])} from {label(k)} to "
                     f"{label(k + 1)} in {dt[k, 0]:.6g} s: {speed:.6g} rad/s "
                     f"({math.degrees(speed):.6g} deg/s), above qd_max {limit[j]:.6g} rad/s "
                     f"({math.degrees(limit[j]):.6g} deg/s)")


def callable_or_none(name: str, v, signature: str):
    """None or a callable; ``signature`` says how it is called."""
    if v is not None and not callable(v):
        raise ValueError(f"{name}: must be None or a callable {signature}, got {v!r}")
    return v
