"""Files the application writes: JSON-ready values, atomic single files, and run directories
whose files appear together or not at all.

A run directory is prepared before any computation (`RunDir.prepare`: the destination is
checked and a hidden staging directory is created beside it, so an unwritable or impossible
destination fails at once) and committed at the end (`RunDir.commit`: every file is written
into the staging directory, then the staging directory is swapped in for the destination in
one ``renameat2(RENAME_EXCHANGE)``). The destination therefore always holds one complete run,
the old one or the new one, never a mixture; an interrupted run leaves it untouched. A run
holds the destination's lock from `prepare` to `commit` (a second run into it is refused at
once), and `prepare` removes the staging directories of runs whose process is gone.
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
from .._io import DirectoryBusy, DirectoryLock, process_alive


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


_STAGING = ".{name}.staging-"


def _staging_pid(path: Path, prefix: str) -> int | None:
    """The pid in a staging directory's name (``.<name>.staging-<pid>-<hex>[-old]``)."""
    head = path.name[len(prefix):].split("-", 1)[0]
    return int(head) if head.isdigit() else None


def remove_stale_staging(out: Path) -> list[Path]:
    """Remove the staging directories beside ``out`` left by runs whose process is gone (a
    run killed with SIGKILL, a crashed machine); those of live processes stay. Returns the
    directories removed."""
    prefix = _STAGING.format(name=out.name)
    removed = []
    for path in out.parent.glob(prefix + "*"):
        pid = _staging_pid(path, prefix)
        if pid is None or pid == os.getpid() or process_alive(pid) or not path.is_dir():
            continue
        shutil.rmtree(path, ignore_errors=True)
        if not path.exists():
            removed.append(path)
    return removed


class RunDir:
    """A destination directory for one run's files (module docstring).

    While prepared it holds the destination's `DirectoryLock` (``.<name>.lock`` beside it, with
    the pid): a second run into the same destination is refused at once instead of silently
    replacing the first run's files when it finishes."""

    def __init__(self, out: Path, staging: Path, lock: DirectoryLock | None = None):
        self.out, self.staging, self.lock = out, staging, lock
        self.removed_stale: list[Path] = []

    @classmethod
    def prepare(cls, out: str | Path, *, force: bool, flag: str = "--out") -> "RunDir":
        """Check ``out``, take its lock, remove dead runs' staging directories and create this
        run's staging directory beside it; `OutputError` otherwise.

        Refused: a path that exists and is not a directory, a mount point (the files are
        swapped in by renaming a directory, which a mount point cannot be), a non-empty
        directory without ``force``, a destination another live run holds, a parent that
        cannot be created or written.
        """
        out = Path(out).absolute()
        if out.exists() and not out.is_dir():
            raise OutputError(f"{flag}: {out} exists and is not a directory")
        for parent in out.parents:  # mkdir would say "File exists" for a file on the way
            if parent.exists():
                if not parent.is_dir():
                    raise OutputError(f"{flag}: cannot create {out}: {parent} is a file, not a "
                                      f"directory")
                break
        if out.is_dir() and os.path.ismount(out):
            raise OutputError(f"{flag}: {out} is a mount point; a run's files are swapped in "
                              f"by renaming a directory, which a mount point cannot be: give a "
                              f"directory inside it (e.g. {out / 'run'})")
        lock = DirectoryLock(out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except DirectoryBusy as exc:
            raise OutputError(f"{flag}: {out} is in use by another run (pid {exc.pid}, lock "
                              f"file {exc.path}); wait for it to finish or choose another "
                              f"{flag}") from None
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise OutputError(f"{flag}: cannot create or write {out}: {reason}") from None
        try:
            removed = remove_stale_staging(out)
            if out.is_dir() and any(out.iterdir()) and not force:
                raise OutputError(f"{flag}: {out} is not empty; use --force to replace its "
                                  f"contents")
            if out.is_dir() and force and not os.access(out, os.W_OK):
                raise OutputError(f"{flag}: cannot replace {out}: it is not writable")
            try:
                staging = out.parent / (_STAGING.format(name=out.name)
                                        + f"{os.getpid()}-{secrets.token_hex(4)}")
                staging.mkdir()
                probe = staging / ".probe"
                _write(probe, b"")
                probe.unlink()
            except OSError as exc:
                reason = exc.strerror or str(exc)
                raise OutputError(f"{flag}: cannot create or write {out}: {reason}") from None
        except BaseException:
            lock.release()
            raise
        run = cls(out, staging, lock)
        run.removed_stale = removed
        return run

    def commit(self, files: Mapping[str, bytes]) -> list[Path]:
        """Write ``files`` into the staging directory and swap it in for the destination;
        the lock is released once the destination holds the new run."""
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
        self.release()
        return [self.out / name for name in files]

    def abort(self) -> None:
        """Remove the staging directory (the destination is untouched) and release the lock."""
        shutil.rmtree(self.staging, ignore_errors=True)
        self.release()

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()
