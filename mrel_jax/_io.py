"""Files any stage may write (a study's chunks, the report): JSON-ready values and atomic
single files. The application's run directories build on these (`mrel_jax.app.files`)."""

from __future__ import annotations

import math
import os
import secrets
from pathlib import Path
from typing import Mapping

import numpy as np


def json_ready(x):
    """numpy / JAX values to JSON-ready Python. JSON has no non-finite numbers: NaN and
    infinities become the strings ``"nan"``, ``"inf"``, ``"-inf"`` (never ``null``, which would
    read as "absent")."""
    if isinstance(x, Mapping):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, str) or x is None:
        return x
    if hasattr(x, "shape") and np.ndim(x) > 0:
        return [json_ready(v) for v in np.asarray(x).tolist()]
    v = float(x)
    if math.isfinite(v):
        return v
    return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")


def _write(path: Path, data: bytes) -> None:
    # Opened with "x" (exclusive create): the usual permissions (0666 less the umask).
    with open(path, "xb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write one file through a temporary file in the same directory and ``os.replace``:
    readers see the old file or the whole new one, never a part."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    try:
        _write(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
