"""Files the application writes: JSON-ready values, atomic single files, and run directories
whose files appear together or not at all.

A run directory is prepared before any computation (`RunDir.prepare`: the destination is
checked and a hidden staging directory is created beside it, so an unwritable or impossible
destination fails at once) and committed at the end (`RunDir.commit`: every file is written
into the staging directory, then the staging directory is swapped in for the destination in
one ``renameat2(RENAME_EXCHANGE)``). The destination therefore always holds one complete run,
the old one or the new one, never a mixture; an interrupted run leaves it untouched.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import secrets
import shutil
from pathlib import Path
from typing import Mapping

from .._io import _write, atomic_write, json_ready  # noqa: F401 - the application's file API


class OutputError(ValueError):
    """A destination that cannot receive the run's files; the message names the flag."""


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where the call is unavailable."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc != 0:
        err = ctypes.get_errno()
        if err in (38, 22, 95):  # ENOSYS, EINVAL, EOPNOTSUPP: the file system cannot exchange
            return False
        raise OSError(err, os.strerror(err), str(a))
    return True


class RunDir:
    """A destination directory for one run's files (module docstring)."""

    def __init__(self, out: Path, staging: Path):
        self.out, self.staging = out, staging

    @classmethod
    def prepare(cls, out: str | Path, *, force: bool, flag: str = "--out") -> "RunDir":
        """Check ``out`` and create the staging directory beside it; `OutputError` otherwise.

        Refused: a path that exists and is not a directory, a non-empty directory without
        ``force``, a parent that cannot be created or written.
        """
        out = Path(out).absolute()
        if out.exists() and not out.is_dir():
            raise OutputError(f"{flag}: {out} exists and is not a directory")
        if out.is_dir() and any(out.iterdir()) and not force:
            raise OutputError(f"{flag}: {out} is not empty; use --force to replace its contents")
        for parent in out.parents:  # mkdir would say "File exists" for a file on the way
            if parent.exists():
                if not parent.is_dir():
                    raise OutputError(f"{flag}: cannot create {out}: {parent} is a file, not a "
                                      f"directory")
                break
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            staging = out.parent / f".{out.name}.staging-{os.getpid()}-{secrets.token_hex(4)}"
            staging.mkdir()
            probe = staging / ".probe"
            _write(probe, b"")
            probe.unlink()
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise OutputError(f"{flag}: cannot create or write {out}: {reason}") from None
        return cls(out, staging)

    def commit(self, files: Mapping[str, bytes]) -> list[Path]:
        """Write ``files`` into the staging directory and swap it in for the destination."""
        for name, data in files.items():
            _write(self.staging / name, data)
        if not self.out.exists():
            os.rename(self.staging, self.out)
        elif _exchange(self.staging, self.out):
            shutil.rmtree(self.staging)  # now the old run
        else:
            # No atomic exchange here: the old run moves aside for the instant of one rename.
            old = self.staging.with_name(self.staging.name + "-old")
            os.rename(self.out, old)
            os.rename(self.staging, self.out)
            shutil.rmtree(old)
        return [self.out / name for name in files]

    def abort(self) -> None:
        """Remove the staging directory (the destination is untouched)."""
        shutil.rmtree(self.staging, ignore_errors=True)
