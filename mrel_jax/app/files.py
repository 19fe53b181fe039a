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

The swap replaces the destination's whole contents, so only a directory this program wrote may
be replaced: every run directory holds `MANIFEST` (the program, its version and the name of
every entry the run wrote, the manifest's own included), written into the staging directory
with the run's files so that it appears with them. `prepare` accepts a missing or empty
destination, or with ``force`` a previous run (each entry a regular file its manifest lists);
anything else, a user's file beside a run or a directory with no manifest, is refused naming
one such entry, before any computation. After the swap the previous run is removed by the
names its manifest lists, never as a whole tree: an entry that arrived during the run goes
back into the destination (or, if a new file took its name, stays in a kept directory beside
it), so nothing this program did not write is deleted.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Mapping

from .._io import _write, atomic_write, json_ready  # noqa: F401 - the application's file API
from .._io import DirectoryBusy, DirectoryLock, process_alive


class OutputError(ValueError):
    """A destination that cannot receive the run's files; the message names the flag."""


PROGRAM = "mrel-jax"
# Hidden, so that a listing of the run shows its report; its name says whose it is.
MANIFEST = ".mrel-jax-run.json"

_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _renameat2(a: Path, b: Path, flags: int) -> bool:
    """Linux ``renameat2(a, b, flags)``; False where the call or the flag is unavailable."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), flags)
    if rc != 0:
        err = ctypes.get_errno()
        if err in (38, 22, 95):  # ENOSYS, EINVAL, EOPNOTSUPP: the file system cannot do it
            return False
        raise OSError(err, os.strerror(err), str(b))
    return True


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where the call is unavailable."""
    return _renameat2(a, b, _RENAME_EXCHANGE)


def _version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("mrel_jax")
    except Exception:  # not installed (a source tree on the path): the package's own
        from .. import __version__

        return __version__


def manifest_bytes(names) -> bytes:
    """The manifest of a run whose files are ``names`` (the manifest itself is added)."""
    doc = {"program": PROGRAM, "version": _version(),
           "files": sorted({*names, MANIFEST})}
    return (json.dumps(doc, indent=2) + "\n").encode()


def read_manifest(out: Path) -> set[str] | None:
    """The entry names the manifest in ``out`` lists, or None where there is none this program
    wrote (missing, unreadable, another program's, malformed)."""
    try:
        doc = json.loads((out / MANIFEST).read_text("utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("program") != PROGRAM:
        return None
    files = doc.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return {*files, MANIFEST}


def foreign_entries(out: Path) -> list[str]:
    """The entries of directory ``out`` that no run of this program wrote: all of them without
    a manifest, else those its manifest does not list or that are not regular files (a
    directory or link a user put in a listed file's place). Sorted, the manifest last (it is
    the least telling name to show)."""
    names = sorted(os.listdir(out), key=lambda n: (n == MANIFEST, n))
    listed = read_manifest(out)
    if listed is None:
        return names
    return [n for n in names if n not in listed or not (out / n).is_file()
            or (out / n).is_symlink()]


def _is_cwd_or_above(out: Path) -> bool:
    try:
        cwd = Path.cwd().resolve()
    except OSError:  # the working directory was removed: it cannot be inside out
        return False
    real = out.resolve()
    return cwd == real or real in cwd.parents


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
        # Where commit kept entries a user added during the run whose names the new run took
        # (None: nothing was kept).
        self.kept: Path | None = None

    @classmethod
    def prepare(cls, out: str | Path, *, force: bool, flag: str = "--out") -> "RunDir":
        """Check ``out``, take its lock, remove dead runs' staging directories and create this
        run's staging directory beside it; `OutputError` otherwise.

        Refused: a path that exists and is not a directory, a mount point (the files are
        swapped in by renaming a directory, which a mount point cannot be), the current
        directory or one above it (renamed away, it would leave the shell in a removed
        directory), a directory holding anything no run of this program wrote (module
        docstring; even with ``force``), a previous run without ``force``, a destination
        another live run holds, a parent that cannot be created or written.
        """
        # abspath, not Path.absolute: "x/.." must name the directory itself (its name and
        # parent place the staging directory and the lock beside it).
        out = Path(os.path.abspath(out))
        if out.is_symlink() and out.is_dir():
            # The swap renames the path itself: a link would be replaced and its target kept
            # as it was. The run goes where the link points.
            out = Path(os.path.realpath(out))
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
        if out.is_dir() and _is_cwd_or_above(out):
            raise OutputError(f"{flag}: {out} is the current directory or holds it; a run's "
                              f"files are swapped in by renaming the directory, which would "
                              f"leave this shell in a removed one: give a directory inside it "
                              f"(e.g. {out / 'mrel_out'})")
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
            if out.is_dir() and any(out.iterdir()):
                foreign = foreign_entries(out)
                if foreign:
                    raise OutputError(f"{flag}: {out} holds {foreign[0]}, which no {PROGRAM} "
                                      f"run wrote; --force replaces only a previous run's "
                                      f"files: choose another {flag} or move it")
                if not force:
                    raise OutputError(f"{flag}: {out} is not empty; use --force to replace "
                                      f"the previous run it holds")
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
        """Write ``files`` and the `MANIFEST` naming them into the staging directory and swap
        it in for the destination; the lock is released once the destination holds the new
        run. Returns the paths of ``files`` (the manifest not among them)."""
        for name in files:
            if name == MANIFEST or not name or Path(name).name != name:
                raise ValueError(f"a run's file must be a plain name other than {MANIFEST}, "
                                 f"got {name!r}")
        for name, data in files.items():
            _write(self.staging / name, data)
        _write(self.staging / MANIFEST, manifest_bytes(files))
        if not self.out.exists():
            os.rename(self.staging, self.out)
        elif _exchange(self.staging, self.out):
            self._remove_previous(self.staging)  # now the old run
        else:
            # No atomic exchange here: the old run moves aside for the instant of one rename.
            old = self.staging.with_name(self.staging.name + "-old")
            os.rename(self.out, old)
            os.rename(self.staging, self.out)
            self._remove_previous(old)
        self.release()
        return [self.out / name for name in files]

    def _remove_previous(self, old: Path) -> None:
        """Remove the previous run, swapped out to ``old``, by the names its manifest lists
        (`prepare` checked it held nothing else). Anything a user put into the destination
        while this run computed is moved back into it; where a new file took its name, the
        rest of ``old`` is kept beside the destination under a visible name (`kept`)."""
        listed = read_manifest(old)  # None: it was empty (prepare refused anything else)
        for name in sorted(listed - {MANIFEST}) + [MANIFEST] if listed else ():
            path = old / name
            if path.is_file() and not path.is_symlink():
                path.unlink()
        for name in sorted(os.listdir(old)):
            if not (self.out / name).exists() and not (self.out / name).is_symlink():
                if not _renameat2(old / name, self.out / name, _RENAME_NOREPLACE):
                    os.rename(old / name, self.out / name)  # checked just above
        try:
            old.rmdir()
        except OSError:
            kept = self.out.with_name(f"{self.out.name}.kept-{os.getpid()}-"
                                      f"{secrets.token_hex(4)}")
            os.rename(old, kept)
            self.kept = kept

    def abort(self) -> None:
        """Remove the staging directory (the destination is untouched) and release the lock."""
        shutil.rmtree(self.staging, ignore_errors=True)
        self.release()

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()
