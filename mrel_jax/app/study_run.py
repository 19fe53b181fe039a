"""A study with its files and its scheduling: the study directory (`ChunkStore`: spec.json,
one file per finished chunk, resumption; the final study.csv, study.parquet and study.json) and
where the chunks run (this process, a local Dask cluster or a running one). `run` is what
``mrel-jax study`` calls; the evaluation itself is the library's (`mrel_jax.study`), and a run
here gives the table `mrel_jax.study.run` gives, row for row, however it is chunked, resumed or
distributed.
"""

from __future__ import annotations

import csv
import importlib.metadata
import io
import itertools
import json
import time
from functools import partial
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from .._io import DirectoryBusy, DirectoryLock, atomic_write, json_ready, process_alive
from .._types import Progress
from ..study import ChunkResult, StudyError, assemble, evaluate_chunks, parse, run_chunk
from ..study import table_columns
from ..study.spec import as_study_error
from .. import _validate

FILES = ("spec.json", "study.csv", "study.parquet", "study.json")


# ============================================================================ files


def first_difference(old, new, path: str = "") -> str | None:
    """The dotted path of the first key where two JSON-ready specs differ (None: equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(new) + [k for k in old if k not in new]:
            sub = f"{path}.{k}" if path else str(k)
            if k not in old or k not in new:
                return sub
            d = first_difference(old[k], new[k], sub)
            if d is not None:
                return d
        return None
    if (isinstance(old, list) and isinstance(new, list) and len(old) == len(new)
            and any(isinstance(x, dict) for x in new)):
        for i, (a, b) in enumerate(zip(old, new)):
            d = first_difference(a, b, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    return None if old == new else (path or "spec")


def _lookup(spec, dotted):
    cur = spec
    for part in dotted.replace("[", ".[").split("."):
        if part.startswith("["):
            cur = cur[int(part[1:-1])] if isinstance(cur, list) and int(part[1:-1]) < len(cur) \
                else None
        else:
            cur = cur.get(part) if isinstance(cur, dict) else None
    return cur


class ChunkStore:
    """A study directory: ``spec.json`` (the spec as run), ``chunks/chunk_00012.json`` (one
    per finished chunk, written atomically by ``write(path, bytes)``) and the final files.
    `prepare` takes the directory's `DirectoryLock` (one study writes it at a time); `release`
    drops it."""

    def __init__(self, out, write: Callable[[Path, bytes], None] | None = None):
        self.out = Path(out)
        self.write = write or atomic_write
        self.chunks = self.out / "chunks"
        self.lock: DirectoryLock | None = None

    def path(self, index: int) -> Path:
        return self.chunks / f"chunk_{index:05d}.json"

    def prepare(self, spec: dict, force: bool) -> int:
        """Start or continue the study of ``spec`` (JSON-ready). A directory holding another
        spec is refused with the first key that differs, unless ``force`` (start over:
        finished chunks and outputs removed). Returns the number of finished chunks kept."""
        text = json.dumps(spec, indent=2, allow_nan=False) + "\n"
        spec_path = self.out / "spec.json"
        if self.out.exists() and not self.out.is_dir():
            raise StudyError(f"out: {self.out} exists and is not a directory")
        self.lock = DirectoryLock(self.out)
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.lock.acquire()
        except DirectoryBusy as exc:
            raise StudyError(f"out: {self.out} is in use by another study (pid {exc.pid}, lock "
                             f"file {exc.path}); wait for it to finish or choose another "
                             f"out") from None
        except OSError as exc:
            raise StudyError(f"out: cannot create or write {self.out}: "
                             f"{exc.strerror or exc}") from None
        try:
            return self._prepare(spec_path, text, force)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Drop the directory's lock (taken by `prepare`)."""
        if self.lock is not None:
            self.lock.release()

    def _prepare(self, spec_path: Path, text: str, force: bool) -> int:
        if spec_path.exists() and not force:
            try:
                old = json.loads(spec_path.read_text("utf-8"))
            except (OSError, ValueError) as exc:
                raise StudyError(f"out: {spec_path} cannot be read ({exc}); use force to start "
                                 f"over") from None
            where = first_difference(old, json.loads(text))
            if where is not None:
                raise StudyError(
                    f"spec: {where} differs from the study in {self.out} (was "
                    f"{json.dumps(_lookup(old, where))}, now "
                    f"{json.dumps(_lookup(json.loads(text), where))}); use force to start over")
        elif self.out.is_dir() and any(self.out.iterdir()) and not spec_path.exists():
            # Not a study (no spec.json): its files are the user's, and force, which removes a
            # study's files by name, must not take a user's study.csv or chunks/ for ours.
            first = sorted(p.name for p in self.out.iterdir())[0]
            raise StudyError(f"out: {self.out} holds {first} and no spec.json, so no study "
                             f"wrote it; choose another out (an empty or new directory) or "
                             f"move its files")
        if force and spec_path.exists():
            # A study's own files by name; anything else in the directory (or in chunks/) stays.
            for p in [*self.chunks.glob("chunk_*.json"), *(self.out / f for f in FILES),
                      *self.out.glob("study_*.png")]:
                p.unlink(missing_ok=True)
        self._remove_dead_temporaries()
        try:
            self.chunks.mkdir(parents=True, exist_ok=True)
            if not spec_path.exists():
                self.write(spec_path, text.encode())
        except OSError as exc:
            raise StudyError(f"out: cannot create or write {self.out}: "
                             f"{exc.strerror or exc}") from None
        return len(self.finished())

    def _remove_dead_temporaries(self) -> None:
        """Remove the half-written files (``.<name>.<pid>.<hex>.tmp``, `atomic_write`) of
        studies whose process is gone (killed mid-write); a live writer's stay."""
        for folder in (self.out, self.chunks):
            for tmp in folder.glob(".*.tmp") if folder.is_dir() else ():
                parts = tmp.name.split(".")
                pid = parts[-3] if len(parts) >= 4 else ""
                if pid.isdigit() and not process_alive(int(pid)):
                    tmp.unlink(missing_ok=True)

    def finished(self) -> set[int]:
        return {int(p.stem.split("_")[1]) for p in self.chunks.glob("chunk_*.json")}

    def save(self, result: ChunkResult) -> None:
        doc = {"chunk": result.index, "seconds": result.seconds, "worker": result.worker,
               "columns": json_ready(result.columns)}
        self.write(self.path(result.index), (json.dumps(doc, allow_nan=False) + "\n").encode())

    def load(self, index: int) -> ChunkResult | None:
        """A finished chunk, or None when its file is missing or unreadable (recomputed)."""
        try:
            doc = json.loads(self.path(index).read_text("utf-8"))
            return ChunkResult(int(doc["chunk"]), doc["columns"], float(doc["seconds"]),
                               str(doc["worker"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None


# ============================================================================ the table's files


def csv_bytes(table: Mapping[str, np.ndarray]) -> bytes:
    """The table as CSV (floats written with repr: they read back exactly)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(table)
    w.writerow(names)
    cols = [table[n].tolist() for n in names]
    for row in zip(*cols):
        w.writerow([repr(v) if isinstance(v, float) else v for v in row])
    return buf.getvalue().encode()


def parquet_bytes(table: Mapping[str, np.ndarray]) -> bytes | None:
    """The table as Parquet, or None when pyarrow is not importable."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    buf = io.BytesIO()
    pq.write_table(pa.table({k: v for k, v in table.items()}), buf)
    return buf.getvalue()


def versions() -> dict:
    out = {}
    for pkg in ("mrel_jax", "jax", "jaxlib", "numpy", "dask", "distributed", "pyarrow"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


# ============================================================================ scheduling


# Seconds to wait for a Dask scheduler given by address before saying it is unreachable (the
# default of `run`'s scheduler_timeout_s and of `mrel-jax study --scheduler-timeout`).
SCHEDULER_TIMEOUT_S = 10.0


def _connect(workers, scheduler, timeout_s):
    """A Dask client: on a new local cluster of ``workers`` processes, or on the scheduler at
    ``scheduler`` (refused with `StudyError` naming the address when it does not answer within
    ``timeout_s``). Returns (client, cluster or None)."""
    try:
        import distributed
    except ImportError:
        flag = "workers" if workers is not None else "scheduler"
        raise StudyError(f"{flag}: needs the optional extra mrel_jax[distributed]") from None
    if scheduler is None:
        import logging

        cluster = distributed.LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                           processes=True, dashboard_address=None,
                                           silence_logs=logging.ERROR)
        return distributed.Client(cluster), cluster
    try:
        return distributed.Client(scheduler, timeout=timeout_s), None
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise StudyError(f"scheduler: cannot connect to the Dask scheduler at {scheduler}: "
                         f"{reason}") from None


def _on_dask(chunks, on_result, client, workers):
    """Chunks as Dask tasks (``retries=2``: a worker that dies costs only its chunk), a
    bounded number in flight, results collected as completed and handed to ``on_result`` on
    this (the client's) process."""
    import distributed

    n_workers = max(1, len(client.scheduler_info().get("workers", {})) or int(workers or 1))
    pending = iter(chunks)
    done = distributed.as_completed()
    for chunk in itertools.islice(pending, 2 * n_workers + 1):
        done.add(client.submit(run_chunk, chunk, pure=False, retries=2))
    for future in done:
        result = future.result()
        future.release()
        on_result(result)
        nxt = next(pending, None)
        if nxt is not None:
            done.add(client.submit(run_chunk, nxt, pure=False, retries=2))


def run(spec: Mapping, *, workers: int | None = None, scheduler: str | None = None,
        out=None, progress: Progress | None = None, force: bool = False,
        memory_gb: float = 8.0, write: Callable[[Path, bytes], None] | None = None,
        scheduler_timeout_s: float = SCHEDULER_TIMEOUT_S) -> dict:
    """Run a study and return its table ``{column: numpy array}``, one row per (point,
    threshold), points in index order (`mrel_jax.study.columns` lists them): the table of
    `mrel_jax.study.run`, with files and Dask.

    spec: see `mrel_jax.study.parse` and docs/study.md. workers: a local Dask cluster of that
    many worker processes; scheduler: the address of a running one; neither: in this process
    (no Dask). out: a directory for spec.json, chunks/ and the final study.csv, study.parquet
    (pyarrow) and study.json; an existing one with the same spec is continued (finished chunks
    are read back, not recomputed), one with another spec refused unless ``force``. progress:
    ``progress(points done, points, note)`` after each chunk. memory_gb: refuse a study that
    would not fit (`mrel_jax.study.check_memory`). write: ``write(path, bytes)``, atomic
    (default: the library's own). scheduler_timeout_s: how long to wait for ``scheduler``
    before refusing it. Errors in the spec or ``out`` raise `StudyError` before anything runs.
    """
    t0 = time.perf_counter()
    scheduler_timeout_s = as_study_error(_validate.number, "scheduler_timeout_s",
                                         scheduler_timeout_s, low=0.0, low_open=True, unit="s")
    study = parse(spec)
    if workers is not None and scheduler is not None:
        raise StudyError("workers: give workers or scheduler, not both")
    if workers is not None:
        as_study_error(_validate.integer, "workers", workers, low=1)
    study.validate(memory_gb)
    client = cluster = None
    if workers is not None or scheduler is not None:
        # Before any file: an unreachable scheduler leaves nothing behind.
        client, cluster = _connect(workers, scheduler, scheduler_timeout_s)
    store = ChunkStore(out, write) if out is not None else None
    try:
        return _execute(study, store, force, progress, client, workers, scheduler, t0)
    finally:
        if store is not None:
            store.release()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


def _execute(study, store, force, progress, client, workers, scheduler, t0) -> dict:
    """`run` after validation, with the Dask client (or None) connected."""
    described = study.describe()
    done: dict[int, ChunkResult] = {}
    if store is not None:
        store.prepare(described, force)
        for i in sorted(store.finished()):
            r = store.load(i) if i < study.n_chunks else None
            if r is not None:
                done[i] = r
    execute = None if client is None else partial(_on_dask, client=client, workers=workers)
    ordered = evaluate_chunks(study, done, execute=execute,
                              on_result=None if store is None else store.save,
                              progress=progress)
    schema = table_columns(study, ordered)
    table = assemble(ordered, schema)
    if store is not None:
        w = store.write
        w(store.out / "study.csv", csv_bytes(table))
        pq = parquet_bytes(table)
        if pq is not None:
            w(store.out / "study.parquet", pq)
        meta = {"spec": described, "points": study.n_points, "rows": int(len(table["point"])),
                "chunks": study.n_chunks, "resumed_chunks": len(done),
                "columns": schema, "share_columns": share_column_names(study),
                "versions": versions(),
                "execution": {"workers": workers, "scheduler": scheduler},
                "timings_s": {"total": time.perf_counter() - t0,
                              "chunks": {f"{r.index:05d}": {"seconds": r.seconds,
                                                            "worker": r.worker}
                                         for r in ordered}},
                "files": ["spec.json", "chunks/", "study.csv"]
                + (["study.parquet"] if pq is not None else [])}
        w(store.out / "study.json", (json.dumps(json_ready(meta), indent=2, allow_nan=False)
                                     + "\n").encode())
    return table


def share_column_names(study) -> dict:
    """{``share_jK``: the base arm's name for joint K} (a URDF arm's joint names, else ``joint
    K``): the table's columns stay indexed, so points of arms with other joints share them."""
    from ..experiment import joint_label
    from ..study.points import point_config

    robot = point_config(study.base, (), {}).robot
    return {f"share_j{j + 1}": joint_label(robot, j) for j in range(robot.n)}


__all__ = ["run", "ChunkStore", "csv_bytes", "parquet_bytes", "versions", "first_difference",
           "FILES"]
