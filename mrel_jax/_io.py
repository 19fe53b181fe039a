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


# Significant digits of a derived value as written (a unit conversion, a grid point): 15 is
# what a float64 holds exactly in decimal, so -60 deg through radians reads -60.0, not
# -59.99999999999999.
WRITTEN_DIGITS = 15


def round_written(x):
    """``x`` (a float, or nested lists of floats) rounded to `WRITTEN_DIGITS` significant
    digits: a derived value written as the decimal the user gave, without conversion noise."""
    if isinstance(x, (list, tuple)):
        return [round_written(v) for v in x]
    v = float(x)
    return float(f"{v:.{WRITTEN_DIGITS}g}") if math.isfinite(v) else v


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


class DirectoryBusy(OSError):
    """Another live process holds the lock of a destination directory."""

    def __init__(self, path: Path, pid: int | None):
        self.path, self.pid = path, pid
        who = f"pid {pid}" if pid else "another process"
        super().__init__(f"{path} is in use by another run ({who})")


def lock_path(out: str | Path) -> Path:
    """The lock file of destination ``out``: ``.<name>.lock`` beside it (the destination
    itself may be swapped whole, and may not exist yet)."""
    out = Path(out).absolute()
    return out.parent / f".{out.name}.lock"


class DirectoryLock:
    """An exclusive, non-blocking ``flock`` on `lock_path` of a destination, holding the
    owner's pid. The kernel drops it when the process ends, however it ends, so a killed run
    never blocks a later one. `acquire` raises `DirectoryBusy` (naming the holder's pid) at
    once when a live process holds it."""

    def __init__(self, out: str | Path):
        self.path = lock_path(out)
        self.fd: int | None = None

    def acquire(self) -> "DirectoryLock":
        import fcntl

        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = _read_pid(fd)
                os.close(fd)
                raise DirectoryBusy(self.path, pid) from None
            except BaseException:
                os.close(fd)
                raise
            # The holder before us may have unlinked the file between our open and our lock:
            # then this lock is on a name nobody else can see, and we start again.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and drop the lock (unlinked while held, so no process can
        take a lock on a name about to disappear)."""
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


def process_alive(pid: int) -> bool:
    """Whether a process with this pid exists (``os.kill(pid, 0)``; one we may not signal
    exists too)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
