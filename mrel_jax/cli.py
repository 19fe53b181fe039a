"""Command line: ``mrel-jax reproduce`` (the paper's experiment end to end) and ``mrel-jax bench``.

``reproduce`` validates the whole configuration (`mrel_jax.config`) and the output directory
before computing anything, then runs

    problem = optimize.make_problem(robot, task, error_model, mode, reduction, h_unit)
    result  = optimize.optimise(problem, n_sweep, per_joint, max_steps)   # baseline, paper, gradient
    Monte Carlo of each candidate's path rows 1..s with common random numbers (one key)
    the matched threshold: where the baseline has the paper's 39.12 % (report.matched_threshold)

and writes `mrel_jax.report`'s files into the output directory. A user error (bad flag, bad
config, unreachable target, non-empty output directory) prints one line,
``mrel-jax: error: <field>: <reason>``, and exits 2; a bug still raises.

The JAX persistent compilation cache is switched on here (never on library import): the 400-cycle
gradient takes tens of seconds to compile, and a repeat run reads it back.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

PROG = "mrel-jax"
DEFAULT_OUT = "mrel_out"
CACHE_ENV = "MREL_JAX_CACHE"
# Only compilations slower than this are cached: the many tiny jits (validation, summaries)
# would otherwise fill the cache with entries that cost more to read than to rebuild.
CACHE_MIN_COMPILE_S = 0.5

# Command-line flags and the configuration keys they override (errors name the flag).
FLAG_KEYS = {
    "runs": ("reliability.runs", "--runs"),
    "seed": ("reliability.seed", "--seed"),
    "sampling": ("reliability.sampling", "--sampling"),
    "mode": ("optimiser.mode", "--mode"),
    "convention": ("robot.convention", "--convention"),
}


class UsageError(ValueError):
    """A bad command line or output directory: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of argparse's usage + message
        raise UsageError(message)


# --------------------------------------------------------------------------- progress


_EOL = "\x1b[K"  # on a terminal: clear the rest of a redrawn line


class Progress:
    """Tiny dependency-free progress on a stream (stderr): stages with a running clock, and bars.

    On a terminal, lines are redrawn in place (``\\r``); otherwise (a log file, a test) each stage
    prints one line when it starts and one when it ends, so the log stays readable.
    """

    def __init__(self, stream=None, enabled: bool = True, width: int = 30):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.width = width
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())

    def write(self, text: str) -> None:
        if self.enabled:
            self.stream.write(text)
            self.stream.flush()

    def stage(self, label: str) -> "_Stage":
        return _Stage(self, label)

    def bar(self, label: str, total: int) -> "_Bar":
        return _Bar(self, label, total)


class _Stage:
    """``with progress.stage("sweep"):`` prints the label and, on a terminal, a ticking clock
    (from a thread: the work is one blocking call that reports nothing while it runs)."""

    def __init__(self, progress: Progress, label: str):
        self.p, self.label = progress, label
        self.t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = None
        self.done = False

    def __enter__(self):
        self.t0 = time.perf_counter()
        if self.p.tty and self.p.enabled:
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        else:
            self.p.write(f"{self.label} ...\n")
        return self

    def _tick(self):
        while not self._stop.wait(0.5):
            self.p.write(f"\r{self.label} ... {time.perf_counter() - self.t0:.0f} s{_EOL}")

    def finish(self, note: str = "") -> None:
        """End the stage (idempotent) with a closing line."""
        if self.done:
            return
        self.done = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        extra = f", {note}" if note else ""
        start = "\r" if self.p.tty else ""
        clear = _EOL if self.p.tty else ""
        self.p.write(f"{start}{self.label}: {time.perf_counter() - self.t0:.1f} s{extra}{clear}\n")

    def __exit__(self, *exc):
        self.finish()
        return False


class _Bar:
    """``label [#####.....] done/total note elapsed``; redrawn in place on a terminal, else
    printed at about every tenth of the way."""

    def __init__(self, progress: Progress, label: str, total: int):
        self.p, self.label, self.total = progress, label, max(int(total), 1)
        self.t0 = time.perf_counter()
        self.done = 0
        self._last_decile = -1
        self.closed = False

    def update(self, done: int, note: str = "") -> None:
        self.done = min(int(done), self.total)
        filled = int(self.p.width * self.done / self.total)
        line = (f"{self.label} [{'#' * filled}{'.' * (self.p.width - filled)}] "
                f"{self.done}/{self.total} {note} {time.perf_counter() - self.t0:.1f} s")
        if self.p.tty:
            self.p.write("\r" + line + _EOL)
        else:
            decile = 10 * self.done // self.total
            if decile != self._last_decile:
                self._last_decile = decile
                self.p.write(line + "\n")

    def close(self, note: str = "") -> None:
        if self.closed:
            return
        self.closed = True
        end = "\n" if self.p.tty else ""
        self.p.write(f"{end}{self.label}: {time.perf_counter() - self.t0:.1f} s"
                     f"{', ' + note if note else ''}\n")


# --------------------------------------------------------------------------- cache, out dir


def cache_dir() -> Path:
    """``$MREL_JAX_CACHE`` if set, else ``~/.cache/mrel_jax/xla``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mrel_jax" / "xla"


def enable_compilation_cache(path: Path) -> Path:
    """Switch on JAX's persistent compilation cache in ``path`` (process-wide)."""
    import jax

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return path


def check_out_dir(path: Path, force: bool) -> None:
    """Refuse (`UsageError`) a path that is a file, or a non-empty directory without force."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out: {path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise UsageError(f"--out: {path} is not empty; use --force to overwrite its files")


def versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for pkg in ("mrel_jax", "jax", "jaxlib", "optax", "numpy", "matplotlib"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


# --------------------------------------------------------------------------- the pipeline


def reproduce(cfg, *, progress: Progress | None = None) -> dict:
    """Run the experiment for a validated `config.RunConfig`; return the report record
    (`report.RECORD_KEYS`). Pure apart from the progress output."""
    import jax.numpy as jnp
    import numpy as np

    from . import errors, optimize, reliability, report

    p = progress or Progress(enabled=False)
    rel, opt = cfg.reliability, cfg.optimiser
    timings = {}

    t0 = time.perf_counter()
    with p.stage("problem (theta~, the w = 0 reference path)"):
        problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=opt.mode,
                                        reduction=opt.reduction, h_unit=opt.h_unit)
    timings["problem"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    state = {"bar": None}
    with p.stage("optimise: feasible interval, sweep, Gaussian fit, gradient compile") as st:
        def on_step(step, total, value):
            if state["bar"] is None:
                st.finish()
                state["bar"] = p.bar("gradient descent", total)
            state["bar"].update(step, f"total Z {value:.6g}")

        result = optimize.optimise(problem, n_sweep=opt.n_sweep, per_joint=opt.per_joint,
                                   max_steps=opt.max_steps, progress=on_step)
        if state["bar"] is not None:
            d = result.descent
            state["bar"].close(f"{d.steps} steps, {'converged' if d.converged else 'step limit'}")
    timings.update({k: float(v) for k, v in result.timings_s.items()})
    timings["optimise"] = time.perf_counter() - t0

    # Common random numbers: run r of every candidate draws from fold_in(key(seed), r), so the
    # candidates' differences are not sampling noise.
    t0 = time.perf_counter()
    mc = {}
    for c in report.CANDIDATES:
        path = getattr(result, c).path
        q = path.q[1:]  # rows 1..s: the cycles whose errors count (eq. 22)
        std = errors.joint_std_along(problem.error_model, q)
        p.write(f"monte carlo: {c}\n")
        mc[c] = reliability.monte_carlo(cfg.robot, q, std, jnp.asarray([rel.threshold_m]),
                                        runs=rel.runs, key=rel.seed, sampling=rel.sampling,
                                        progress=p.enabled, confidence=rel.confidence)
    timings["monte_carlo"] = time.perf_counter() - t0

    maxima = np.stack([np.asarray(mc[c].max_error) for c in report.CANDIDATES])  # (3, runs)
    matched = report.matched_threshold(maxima[0], rel.matched_reliability)
    grid = report.curve_thresholds(maxima, rel.curve_points, rel.curve_min_m, rel.curve_max_m)
    grid = np.unique(np.concatenate([grid, [rel.threshold_m, matched.threshold_m]]))
    r, lo, hi = reliability.reliability_curve(maxima, grid, rel.confidence)
    curve = report.Curve(grid, np.asarray(r), np.asarray(lo), np.asarray(hi))
    k = int(np.searchsorted(grid, matched.threshold_m))
    at_matched = {c: (curve.reliability[i, k], curve.ci_low[i, k], curve.ci_high[i, k])
                  for i, c in enumerate(report.CANDIDATES)}
    record = {
        "config": cfg,
        "optimisation": result,
        "monte_carlo": mc,
        "curve": curve,
        "matched": matched,
        "at_matched": at_matched,
        "timings_s": timings,
        "versions": versions(),
    }
    if cfg.beyond.enabled:
        record.update(_beyond(cfg, problem, result, matched, p, timings))
    return record


def _beyond(cfg, problem, result, matched, p, timings) -> dict:
    """Issue 8's stages: the schedule optimised for reliability itself, the free point-to-point
    path, and the explanations. Both optimisers train on their own draws (seed + 1) at the
    matched threshold, and are measured on the main Monte Carlo's draws (key = seed, common
    with the other candidates, never seen in training)."""
    import numpy as np

    from . import errors, explain, free_path, reliability, soft_reliability

    rel, b = cfg.reliability, cfg.beyond
    thresholds = np.asarray([rel.threshold_m, matched.threshold_m])
    width = b.width_fraction * matched.threshold_m

    def measure(q_rows):
        std = errors.joint_std_along(problem.error_model, q_rows)
        return reliability.monte_carlo(cfg.robot, q_rows, std, thresholds, runs=rel.runs,
                                       key=rel.seed, sampling=rel.sampling,
                                       confidence=rel.confidence)

    out = {}
    t0 = time.perf_counter()
    with p.stage("beyond: schedule optimised for reliability at the matched threshold"):
        ro = soft_reliability.optimise_schedule_reliability(
            problem, matched.threshold_m, runs=b.train_runs, fresh_runs=0, width_m=width,
            sampling=rel.sampling, per_joint=cfg.optimiser.per_joint,
            max_steps=b.max_steps, interval=(result.interval.low, result.interval.high),
            seed=rel.seed + 1)
    out["reliability_objective"] = {"result": ro, "mc": measure(ro.path.q[1:])}
    timings["reliability_objective"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with p.stage("beyond: free point-to-point path optimised for reliability"):
        pp = free_path.optimise_point_to_point(
            problem, matched.threshold_m, basis=b.basis, runs=b.train_runs, fresh_runs=0,
            width_m=width, sampling=rel.sampling, max_steps=b.max_steps, seed=rel.seed + 1)
    out["point_to_point"] = {"result": pp, "mc": measure(pp.q[1:])}
    timings["point_to_point"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    base_q = result.baseline.path.q[1:]
    std = errors.joint_std_along(problem.error_model, base_q)
    out["explain"] = {
        "contributions": explain.error_contributions(cfg.robot, base_q, std),
        "sensitivity": explain.calibration_sensitivity(cfg.robot, base_q, std,
                                                       matched.threshold_m),
    }
    timings["explain"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- parser, main


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Motion reliability of redundant manipulators "
                     "(Li, Jia, Chen, Sun), differentiable in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="{reproduce,bench}", parser_class=_Parser)
    r = sub.add_parser(
        "reproduce", help="run the paper's experiment end to end and write the report",
        description="Run the paper's experiment end to end (the embedded paper preset unless "
        "--config is given) and write summary.json, schedule.csv, reliability.csv and figures "
        "into --out. Flags override the configuration.")
    r.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"output directory (default: {DEFAULT_OUT}); must be empty unless --force")
    r.add_argument("--config", metavar="FILE.toml",
                   help="TOML configuration read on top of the paper preset")
    r.add_argument("--runs", type=int, help="Monte Carlo runs (preset: 500)")
    r.add_argument("--seed", type=int, help="Monte Carlo seed (preset: 0)")
    r.add_argument("--convention", choices=("standard", "modified"),
                   help="DH reading of the robot table (preset: standard)")
    r.add_argument("--sampling", choices=("white", "systematic", "random_walk"),
                   help="how joint errors are drawn (preset: white)")
    r.add_argument("--mode", choices=("open", "closed"),
                   help="open-loop (the paper's) or closed-loop (CLIK) planning (preset: open)")
    r.add_argument("--force", action="store_true", help="overwrite files in a non-empty --out")
    r.add_argument("--no-cache", action="store_true",
                   help=f"do not use the persistent XLA compilation cache "
                   f"(${CACHE_ENV}, default ~/.cache/mrel_jax/xla)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    sub.add_parser("bench", help="benchmarks (mrel_jax.bench); arguments pass through",
                   add_help=False)
    return parser


def _bench(argv: Sequence[str]) -> int:
    try:
        bench = importlib.import_module("mrel_jax.bench")
    except ModuleNotFoundError as exc:
        if exc.name != "mrel_jax.bench":
            raise
        print(f"{PROG}: error: bench: mrel_jax.bench is not available in this installation",
              file=sys.stderr)
        return 2
    rc = bench.main(list(argv))
    return int(rc or 0)


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrel-jax`` / ``python -m mrel_jax``; returns the exit status."""
    import tomllib

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        return _bench(argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        return _fail(str(exc))
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2

    t_start = time.perf_counter()
    from . import config, report

    out = Path(args.out)
    try:
        if args.runs is not None and args.runs < 2:
            # Also checked by config; caught here too so the message names the flag alone.
            raise UsageError(f"--runs: must be an integer >= 2, got {args.runs}")
        check_out_dir(out, args.force)
        cache = None if args.no_cache else enable_compilation_cache(cache_dir())
        overrides = {key: getattr(args, name) for name, (key, _) in FLAG_KEYS.items()}
        flags = {key: flag for key, flag in FLAG_KEYS.values()}
        t0 = time.perf_counter()
        cfg = config.load(args.config, overrides, flags=flags)
        t_config = time.perf_counter() - t0
    except (UsageError, config.ConfigError) as exc:
        return _fail(str(exc))
    except (FileNotFoundError, tomllib.TOMLDecodeError) as exc:
        return _fail(f"--config: {exc}")

    progress = Progress(enabled=not args.quiet)
    record = reproduce(cfg, progress=progress)
    record["timings_s"] = {"config": t_config, **record["timings_s"]}
    record["compilation_cache"] = None if cache is None else str(cache)
    bar = progress.bar("report", len(report.outputs(record)))
    try:
        written = report.write_report(out, record, t_start=t_start,
                                      on_file=lambda i, n, name: bar.update(i, name))
    except PermissionError as exc:
        return _fail(f"--out: cannot write {exc.filename}: {exc.strerror}")
    bar.close(f"{len(written)} files in {out}")
    summary = report.build_summary(record)
    print(report.summary_text(summary))
    return 0


__all__ = ["main", "reproduce", "build_parser", "Progress", "cache_dir",
           "enable_compilation_cache", "check_out_dir", "UsageError"]
