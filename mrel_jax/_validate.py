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


def finite_array(name: str, v) -> np.ndarray:
    """``v`` as a float64 array with every entry finite (no NaN or inf)."""
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers, got {type(v).__name__}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite (no NaN or inf)")
    return arr


def callable_or_none(name: str, v, signature: str):
    """None or a callable; ``signature`` says how it is called."""
    if v is not None and not callable(v):
        raise ValueError(f"{name}: must be None or a callable {signature}, got {v!r}")
    return v
