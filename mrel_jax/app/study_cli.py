"""``mrel-jax study SPEC.toml --out DIR``: a parameter study from a TOML spec (docs/study.md).

The split: `mrel_jax.study` (the library) parses the axes and design, chunks the points and
evaluates chunks; it works on any `mrel_jax.study.Builder`. `mrel_jax.app.study_run` writes
and resumes ``DIR`` and runs the chunks here or on Dask. This module makes the builder from the
spec's ``[base]`` tables with `mrel_jax.app.config` (so a point's configuration is validated,
and fails with the same messages, as ``mrel-jax reproduce``'s), handles the flags, progress and
signals, and draws the figures.

Exit status: 0 done; 2 a user error (bad flag, spec, value, output directory), one line
``mrel-jax: error: <key>: <reason>``; 130 interrupted (Ctrl-C, SIGTERM), one line saying how many
chunks are saved: run the same command again to continue.
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
import sys
import time
import tomllib
from pathlib import Path
from typing import Any, Mapping, Sequence

from . import cli, config, files, study_run
from .interrupts import Interrupts
from .progress import LoopProgress

PROG = "mrel-jax study"
FIG_SIZE_IN = (8.0, 5.0)
FIG_DPI = 100  # 800 x 500 pixels, as the report's figures
_CACHE_ENTRIES = 256


# --------------------------------------------------------------------------- the builder


def _freeze(table: Mapping) -> str:
    return json.dumps(table, sort_keys=True, default=str)


def _unitless(key: str) -> str:
    return key.removesuffix("_deg_per_s").removesuffix("_deg")


class _LRU(collections.OrderedDict):
    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        if len(self) > _CACHE_ENTRIES:
            self.popitem(last=False)
        return value


class TableBuilder:
    """A `mrel_jax.study.Builder` over TOML tables (the paper preset merged with the spec's
    ``[base]``, `config.merge`).

    ``build(overrides)`` sets each dotted key on the tables as a user file would (``task`` keys
    through `config.merge`, so ``task.q0`` replaces ``q0_deg``; a ``robot`` key replaces the
    key naming the same field in another unit, keeping the preset) and validates with
    `config.build`. Configurations are assembled from cached parts: the robot-task pair is
    built and checked once by `config.build` (it is what costs milliseconds), the error model
    and settings tables once each; a point that changes only those reuses the checked pair.
    """

    def __init__(self, tables: Mapping):
        self.tables = {k: dict(v) for k, v in tables.items()}
        self._caches()

    def _caches(self):
        self._pairs, self._parts = _LRU(), _LRU()

    def __getstate__(self):  # the caches stay behind (a Dask task carries the tables only)
        return {"tables": self.tables}

    def __setstate__(self, state):
        self.tables = state["tables"]
        self._caches()

    def describe(self) -> dict:
        return self.tables

    def point_tables(self, overrides: Mapping[str, Any]) -> dict:
        """The tables with ``overrides`` (``{"table.key": value}``) set."""
        user: dict = collections.defaultdict(dict)
        for dotted, v in overrides.items():
            table, key = dotted.split(".", 1)
            user[table][key] = v
        tables = {k: dict(v) for k, v in self.tables.items()}
        for table, kw in user.items():
            if table == "task":
                tables = config.merge(tables, {"task": kw})
            elif table == "robot":
                given = {_unitless(k) for k in kw}
                old = {k: v for k, v in tables.get("robot", {}).items()
                       if _unitless(k) not in given}
                tables["robot"] = {**old, **kw}
            else:
                tables[table] = {**tables.get(table, {}), **kw}
        return tables

    def build(self, overrides: Mapping[str, Any]):
        tables = self.point_tables(overrides)
        keys = {k: _freeze(v) for k, v in tables.items()}
        pair = (keys.get("robot"), keys.get("task"))
        template = self._pairs.get(pair)
        if template is None:
            cfg = config.build(tables)  # every check, reproduce's messages
            self._pairs.get_or(pair, lambda: cfg)
            return cfg
        self._pairs.move_to_end(pair)
        model = self._parts.get_or(
            ("error_model", template.robot.n, keys.get("error_model")),
            lambda: config.build_error_model(tables.get("error_model", {}), template.robot))
        settings = {name: self._parts.get_or(
            (name, keys.get(name)), lambda name=name: config.build_settings(
                name, tables.get(name, {}))) for name in config.SETTINGS}
        # The pair's checks (task against robot, cycles) hold for any model and settings:
        # only the new parts are checked.
        return template.with_parts(error_model=model, **settings)


def read_spec(path: str | Path) -> dict:
    """The spec file's tables; a missing or malformed file is a `config.ConfigError`."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise config.ConfigError(f"SPEC: {path} does not exist") from None
    except IsADirectoryError:
        raise config.ConfigError(f"SPEC: {path} is a directory, not a TOML file") from None
    except PermissionError:
        raise config.ConfigError(f"SPEC: {path} cannot be read (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise config.ConfigError(f"SPEC: {path} is not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise config.ConfigError(f"SPEC: {path} is not valid TOML ({exc})") from None


def spec_from_tables(doc: Mapping) -> dict:
    """A study spec (`mrel_jax.study.parse`) from the TOML document: ``[base]`` (tables as in
    ``reproduce``, on top of the paper preset) becomes a `TableBuilder`; the rest passes on.
    One difference from ``reproduce``: a preset robot whose ``convention`` the user did not set
    takes its preset's own (the paper arm's is the preset file's "standard")."""
    base = doc.get("base", {})
    if not isinstance(base, Mapping):
        raise config.ConfigError("base: must be a table of tables ([base.task], ...)")
    try:
        tables = config.on_preset(base)  # as reproduce reads a file: a user's arm inherits
        # none of the paper arm's start, target, tolerance or threshold
    except config.ConfigError as exc:
        raise config.ConfigError(f"base.{exc}") from None
    robot = tables.get("robot", {})
    if "preset" in robot and "convention" not in base.get("robot", {}):
        # The preset file's convention is the paper arm's; unless the user chose one, each
        # preset takes its own (the paper arm's default is the same "standard"), so that a
        # robot.preset axis over paper_arm and panda builds both.
        robot.pop("convention", None)
    return {**doc, "base": TableBuilder(tables)}


# --------------------------------------------------------------------------- figures


def _axis_codes(table, axis):
    """(x per row, tick labels or None): numeric scalar axes as numbers, others as category
    codes with their labels."""
    import numpy as np

    if axis.width is None and axis.dtype in ("int", "float"):
        return np.asarray(table[axis.name], dtype=float), None
    if axis.width is None:
        raw = [str(v) for v in table[axis.name]]
    else:
        comps = [table[c] for c in axis.columns()]
        raw = ["[" + ", ".join(f"{float(x):g}" for x in row) + "]" for row in zip(*comps)]
    labels = list(dict.fromkeys(raw))
    return np.array([labels.index(r) for r in raw], dtype=float), labels


def _thresholds(table):
    import numpy as np

    return list(np.unique(table["threshold_m"]))[:4]


def _fig_one_axis(table, axes, fig):
    import numpy as np

    (axis,) = axes
    ax = fig.add_subplot()
    x, labels = _axis_codes(table, axis)
    for t in _thresholds(table):
        sel = table["threshold_m"] == t
        order = np.argsort(x[sel], kind="stable")
        xs = x[sel][order]
        ax.plot(xs, table["reliability"][sel][order], marker="o", ms=3, label=f"l = {t:g} m")
        ax.fill_between(xs, table["ci_low"][sel][order], table["ci_high"][sel][order], alpha=0.25)
    if labels is not None:
        ax.set_xticks(range(len(labels)), labels, rotation=20)
    elif axis.values is None and axis.scale == "log":
        ax.set_xscale("log")
    ax.set_xlabel(axis.name)
    ax.set_ylabel("reliability (95 % Clopper-Pearson band)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend()
    ax.set_title(f"Reliability against {axis.name}")


def _fig_heatmap(table, axes, fig, grid):
    import numpy as np

    thr = _thresholds(table)
    (xa, xl), (ya, yl) = (_axis_codes(table, a) for a in axes)
    panels = fig.subplots(1, len(thr), squeeze=False)[0]
    for ax, t in zip(panels, thr):
        sel = table["threshold_m"] == t
        if grid:
            xs, ys = np.unique(xa[sel]), np.unique(ya[sel])
            img = np.full((len(ys), len(xs)), np.nan)
            img[np.searchsorted(ys, ya[sel]), np.searchsorted(xs, xa[sel])] = \
                table["reliability"][sel]
            im = ax.imshow(img, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis")
            ax.set_xticks(range(len(xs)), xl if xl else [f"{v:.3g}" for v in xs], rotation=30,
                          fontsize=7)
            ax.set_yticks(range(len(ys)), yl if yl else [f"{v:.3g}" for v in ys], fontsize=7)
        else:
            im = ax.scatter(xa[sel], ya[sel], c=table["reliability"][sel], vmin=0, vmax=1,
                            cmap="viridis", s=12)
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(axes[1].name)
        ax.set_title(f"l = {t:g} m", fontsize=9)
    fig.colorbar(im, ax=list(panels), label="reliability")


def _fig_marginals(table, axes, fig):
    import numpy as np

    k = len(axes)
    cols = min(3, k)
    rows = -(-k // cols)
    panels = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, axis in zip(panels, axes):
        x, labels = _axis_codes(table, axis)
        for t in _thresholds(table):
            sel = table["threshold_m"] == t
            xs, r = x[sel], table["reliability"][sel]
            levels = np.unique(xs)
            if labels is None and len(levels) > 12:  # a sampled axis: ten bins
                edges = np.quantile(xs, np.linspace(0, 1, 11))
                idx = np.clip(np.searchsorted(edges, xs, side="right") - 1, 0, 9)
                centres = [xs[idx == i].mean() for i in range(10) if np.any(idx == i)]
                means = [r[idx == i].mean() for i in range(10) if np.any(idx == i)]
            else:
                centres = list(levels)
                means = [r[xs == v].mean() for v in levels]
            ax.plot(centres, means, marker="o", ms=3, label=f"l = {t:g} m")
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=7)
        elif axis.values is None and axis.scale == "log":
            ax.set_xscale("log")
        ax.set_xlabel(axis.name, fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.tick_params(labelsize=7)
    for ax in panels[k:]:
        ax.set_visible(False)
    panels[0].set_ylabel("mean reliability")
    panels[0].legend(fontsize=7)
    fig.suptitle("Marginal mean reliability per axis")


def figures(table: Mapping, study) -> dict[str, bytes]:
    """The figures chosen by the sweep's shape, as PNG bytes (800 x 500 px, Agg): one axis:
    ``study_reliability.png`` (reliability against it, interval bands); two: ``study_heatmap.png``
    (a heat map per threshold, a scatter for sampled designs); more: ``study_marginals.png``
    (one panel per axis, marginal means). No axis: none. Up to four thresholds are drawn."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    axes = list(study.axes)
    if not axes:
        return {}
    if len(axes) == 1:
        name, draw = "study_reliability.png", _fig_one_axis
    elif len(axes) == 2:
        name = "study_heatmap.png"

        def draw(t, a, f):
            _fig_heatmap(t, a, f, study.design.kind == "grid")
    else:
        name, draw = "study_marginals.png", _fig_marginals
    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    draw(table, axes, fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI)
    return {name: buf.getvalue()}


# --------------------------------------------------------------------------- command line


class UsageError(ValueError):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="A parameter study: the spec's [base] configuration "
                "swept over its [[axis]] entries, evaluated in chunks that are saved as they "
                "finish (docs/study.md). Re-running the same command continues a study.")
    p.add_argument("spec", metavar="SPEC.toml", help="the study spec")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="study directory: spec.json, chunks/, study.csv, study.parquet, "
                   "study.json and figures")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="run chunks on a local Dask cluster of N worker processes")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="run chunks on the Dask cluster at ADDRESS (tcp://host:8786)")
    p.add_argument("--scheduler-timeout", type=float, default=study_run.SCHEDULER_TIMEOUT_S,
                   metavar="S", help="seconds to wait for --scheduler before giving up "
                   f"(default {study_run.SCHEDULER_TIMEOUT_S:g})")
    p.add_argument("--force", action="store_true",
                   help="start over: discard DIR's finished chunks and outputs")
    p.add_argument("--memory-gb", type=float, default=8.0, metavar="GB",
                   help="refuse a study whose chunk or table would need more (default 8)")
    p.add_argument("--no-cache", action="store_true",
                   help=f"do not use the persistent XLA compilation cache (${cli.CACHE_ENV}, "
                   f"default ~/.cache/mrel_jax/xla)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return p


def _fail(message: str) -> int:
    print(f"mrel-jax: error: {message}", file=sys.stderr)
    return 2


# Library keys -> the flags that set them, for error messages.
_FLAG_NAMES = {"out:": "--out:", "workers:": "--workers:", "scheduler:": "--scheduler:",
               "scheduler_timeout_s:": "--scheduler-timeout:"}


def _flag_message(msg: str) -> str:
    for key, flag in _FLAG_NAMES.items():
        if msg.startswith(key):
            msg = flag + msg[len(key):]
    return msg.replace("use force to", "use --force to").replace("memory_gb", "--memory-gb")


def _enable_cache(no_cache: bool) -> str | None:
    """The persistent compilation cache (`cli.enable_compilation_cache`), here and in local Dask
    workers (which inherit the environment): the planner and Monte Carlo kernels take seconds to
    compile per process."""
    if no_cache:
        return None
    path = cli.enable_compilation_cache(cli.cache_dir())
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(path)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(cli.CACHE_MIN_COMPILE_S)
    return str(path)


# In a log (stdout/stderr not a terminal), a progress line at least this often.
LOG_INTERVAL_S = 30.0


class _LogPace:
    """Progress for a log file: `LoopProgress` prints a line per tenth of the study there,
    which is hours apart on a large one. This adds the first estimate (after the first chunk)
    and a line at least every `LOG_INTERVAL_S` seconds, each written and flushed at once."""

    def __init__(self, console: LoopProgress, interval_s: float = LOG_INTERVAL_S):
        self.console, self.interval_s = console, interval_s
        self.calls = 0
        self.last = time.perf_counter()

    def __call__(self, done: int, total: int, note: str = "") -> None:
        before = self.console._last_key
        self.console(done, total, note)
        self.calls += 1
        if self.console.tty or not self.console.enabled:
            return
        now = time.perf_counter()
        if self.console._last_key != before:  # the console wrote a line
            self.last = now
        elif self.calls == 2 or now - self.last >= self.interval_s:  # 2: the first chunk's
            self.last = now
            self.console.write(f"[{done}/{total}] {note}  {now - self.console.t0:.1f} s\n")


def main(argv: Sequence[str] | None = None) -> int:
    """``mrel-jax study`` with ``argv`` the arguments after ``study``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        return _fail(str(exc))
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    from .. import study

    t0 = time.perf_counter()
    try:
        doc = read_spec(args.spec)
        if isinstance(doc.get("base"), Mapping):  # [base.task] file: against the spec's folder
            doc = {**doc, "base": config.resolve_files(doc["base"], Path(args.spec).parent)}
        spec = spec_from_tables(doc)
        parsed = study.parse(spec)
        if args.workers is not None or args.scheduler is not None:
            try:
                import distributed  # noqa: F401
            except ImportError:
                flag = "--workers" if args.workers is not None else "--scheduler"
                raise UsageError(f"{flag}: needs the optional extra mrel_jax[distributed]")
            if args.workers is not None and args.workers < 1:
                raise UsageError(f"--workers: must be >= 1, got {args.workers}")
        if not args.memory_gb > 0:
            raise UsageError(f"--memory-gb: must be > 0, got {args.memory_gb:g}")
    except (UsageError, config.ConfigError, study.StudyError) as exc:
        return _fail(_flag_message(str(exc)))
    cache = _enable_cache(args.no_cache)
    out = Path(args.out).absolute()
    progress = LoopProgress(enabled=not args.quiet)
    paced = _LogPace(progress)
    interrupts = Interrupts()  # SIGINT and SIGTERM; one Python dropped is raised at a chunk

    try:
        with interrupts:
            table = study_run.run(spec, workers=args.workers, scheduler=args.scheduler,
                                  out=out, progress=interrupts.checking(paced),
                                  force=args.force, memory_gb=args.memory_gb,
                                  write=files.atomic_write,
                                  scheduler_timeout_s=args.scheduler_timeout)
        progress.close()
        figs = figures(table, parsed)
        for name, data in figs.items():
            files.atomic_write(out / name, data)
    except KeyboardInterrupt:
        progress.close()
        saved = len(list((out / "chunks").glob("chunk_*.json"))) if (out / "chunks").is_dir() \
            else 0
        print(f"mrel-jax: interrupted: {saved} of {parsed.n_chunks} chunks are saved in "
              f"{out / 'chunks'}; run the same command again to continue", file=sys.stderr)
        return 130
    except study.StudyError as exc:
        progress.close()
        return _fail(_flag_message(str(exc)))
    except OSError as exc:
        progress.close()
        return _fail(f"--out: cannot write {out}: {exc.strerror or exc}")
    rows = len(table["point"])
    print(f"study: {parsed.n_points} points, {rows} rows in {time.perf_counter() - t0:.1f} s"
          + ("" if cache is None else f" (compilation cache {cache})") + f". Files in {out}:")
    for name in ["study.csv", "study.parquet", "study.json", *figs]:
        if (out / name).exists():
            print(f"  {name}")
    return 0


__all__ = ["main", "TableBuilder", "spec_from_tables", "read_spec", "figures", "build_parser"]
