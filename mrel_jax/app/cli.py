"""Command line: ``mrel-jax reproduce`` (the paper's experiment end to end) and ``mrel-jax bench``.

``reproduce`` validates the whole configuration (`app.config`) and prepares the output directory
(`app.files.RunDir`: locked for this run, dead runs' staging directories removed, writability
probed) before computing anything, runs `mrel_jax.experiment.run`, renders the
report (`app.report`) and swaps the files into place together. A user error (bad flag, bad
config, unreachable target, unusable output directory) prints one line,
``mrel-jax: error: <field>: <reason>``, and exits 2; an interrupt (Ctrl-C, SIGTERM) prints one
line saying what was kept and exits 130; a bug still raises.

The JAX persistent compilation cache is switched on here (never on library import): the 400-cycle
gradient takes seconds to compile, and a repeat run reads it back.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import sys
import time
from typing import Sequence

from ..compilation_cache import CACHE_ENV, MIN_COMPILE_S, cache_dir, enable_compilation_cache
from .interrupts import Interrupts

PROG = "mrel-jax"
DEFAULT_OUT = "mrel_out"
# The cache is the library's (one directory and floor for the command line, studies and notebooks).
CACHE_MIN_COMPILE_S = MIN_COMPILE_S

# Command-line flags and the configuration keys they override (errors name the flag).
FLAG_KEYS = {
    "runs": ("reliability.runs", "--runs"),
    "seed": ("reliability.seed", "--seed"),
    "sampling": ("reliability.sampling", "--sampling"),
    "mode": ("optimizer.mode", "--mode"),
    "convention": ("robot.convention", "--convention"),
}

# What each file of a run holds, for the closing lines of `reproduce`.
FILE_NOTES = {
    "summary.json": "every number of the run, inputs and timings",
    "report.md": "the results in words and tables, with the figures",
    "schedule.csv": "the weight w per cycle of each schedule",
    "reliability.csv": "reliability against threshold, with intervals",
    "max_error.csv": "each Monte Carlo run's maximum error per schedule",
    "readings.csv": "reliability under every combination of the open readings",
    "fig2_objective_region.png": "Z per cycle over the sweep (Fig. 2)",
    "fig3_optimal_coefficient.png": "the per-cycle optimal w and its fit (Fig. 3)",
    "fig4_joint2.png": "a joint and its error std (Fig. 4: joint 2 on the paper arm)",
    "fig5_reliability.png": "density of the maximum error and reliability curves (Fig. 5)",
    "tracking_error.png": "tracking error against the tolerance",
    "path_3d.png": "the desired path in 3-D beside the tracked ones",
    "constraint_margins.png": "margins of the joint and tracking constraints",
    "fig_failure_probability.png": "failure probability against threshold (rare events)",
    "fig_beyond_reliability.png": "reliability of every optimiser, free path's joints",
    "fig_explanations.png": "which joint drives the error, which to calibrate first",
}


class UsageError(ValueError):
    """A bad command line: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of argparse's usage + message
        raise UsageError(message)


def versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for pkg in ("mrel_jax", "jax", "jaxlib", "optax", "numpy", "matplotlib"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Motion reliability of redundant manipulators "
                     "(Li, Jia, Chen, Sun), differentiable in JAX.")
    parser.add_argument("--version", action="version",
                        version=f"{PROG} {importlib.metadata.version('mrel_jax')}")
    sub = parser.add_subparsers(dest="command", metavar="{reproduce,study,bench}",
                                parser_class=_Parser)
    r = sub.add_parser(
        "reproduce", help="run the paper's experiment end to end and write the report",
        description="Run the paper's experiment end to end (the embedded paper preset unless "
        "--config is given) and write summary.json, CSV tables and figures into --out. Flags "
        "override the configuration.")
    r.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"output directory (default: {DEFAULT_OUT}); missing, empty, or a "
                   f"previous run's with --force; a directory holding any file no run wrote is "
                   f"refused")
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
    r.add_argument("--force", action="store_true",
                   help="replace a previous run in --out (every entry listed in its "
                   ".mrel-jax-run.json) once the run completes; never deletes any other file")
    r.add_argument("--allow-infeasible", action="store_true",
                   help="measure a planned path that breaks a limit (joint range, speed, torque, "
                   "tracking tolerance) instead of stopping; the report says INFEASIBLE")
    r.add_argument("--no-cache", action="store_true",
                   help=f"do not use the persistent XLA compilation cache "
                   f"(${CACHE_ENV}, default ~/.cache/mrel_jax/xla)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    sub.add_parser("study", help="a batched reliability study from a spec (docs/study.md); "
                   "arguments pass through", add_help=False)
    sub.add_parser("bench", help="benchmarks (mrel_jax.app.bench); arguments pass through",
                   add_help=False)
    return parser


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _interrupted(message: str) -> int:
    print(f"{PROG}: interrupted: {message}", file=sys.stderr)
    return 130


def reproduce(args, interrupts: Interrupts | None = None) -> int:
    from . import config, report
    from .files import OutputError, RunDir
    from .progress import ConsoleProgress

    t_start = time.perf_counter()
    try:
        cache = None if args.no_cache else enable_compilation_cache(cache_dir())
        overrides = {key: getattr(args, name) for name, (key, _) in FLAG_KEYS.items()}
        flags = {key: flag for key, flag in FLAG_KEYS.values()}
        loaded = config.load(args.config, overrides, flags=flags)
        run_dir = RunDir.prepare(args.out, force=args.force)
    except (UsageError, config.ConfigError, OutputError) as exc:
        return _fail(str(exc))
    out = run_dir.out
    for note in loaded.notes:  # what the run assumes that the configuration did not say
        print(f"{PROG}: note: {note}", file=sys.stderr)
    if run_dir.removed_stale and not args.quiet:
        print(f"{PROG}: removed {len(run_dir.removed_stale)} staging director"
              f"{'y' if len(run_dir.removed_stale) == 1 else 'ies'} of killed runs beside {out}",
              file=sys.stderr)
    kept = (f"{out} still holds the previous run" if out.exists() and any(out.iterdir())
            else f"nothing was written to {out}")
    console = ConsoleProgress(enabled=not args.quiet)
    interrupts = Interrupts() if interrupts is None else interrupts

    progress = interrupts.checking(console)
    try:
        interrupts.check()
        from .. import experiment

        try:
            record = experiment.run(loaded.config, progress=progress,
                                    allow_infeasible=args.allow_infeasible)
        except experiment.InfeasiblePath as exc:
            run_dir.abort()
            console.close()
            return _fail(f"{exc}; --allow-infeasible measures it anyway, marked INFEASIBLE")
        meta = {"source": loaded.source, "versions": versions(), "notes": list(loaded.notes),
                "compilation_cache": None if cache is None else str(cache)}
        # The report is one more stage: one line, its files as the steps of its loop.
        files = report.render(record, meta, on_file=lambda i, n, name: progress(
            0, 1, f"report: {i}/{n} {name}"))
        console.close()
        interrupts.check()
        run_dir.commit(files)
        interrupts.closing = True  # the run is in place: a late Ctrl-C changes nothing
        if run_dir.kept is not None:  # a file added during the run whose name the run took
            print(f"{PROG}: note: files added to {out} during the run whose names this run "
                  f"wrote are kept in {run_dir.kept}", file=sys.stderr)
    except KeyboardInterrupt:
        interrupts.closing = True
        run_dir.abort()
        console.close()
        return _interrupted(kept)
    except OSError as exc:
        run_dir.abort()
        return _fail(f"--out: cannot write {out}: {exc.strerror or exc}")
    except BaseException:
        run_dir.abort()  # a bug: the traceback follows, and no staging directory or lock stays
        raise
    import json

    print(report.summary_text(json.loads(files["summary.json"])))
    print(f"total {time.perf_counter() - t_start:.1f} s. Files in {out}:")
    for name in files:
        print(f"  {name:<30} {FILE_NOTES.get(name, '')}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrel-jax`` / ``python -m mrel_jax``; returns the exit status."""
    own_process = argv is None  # the process's own command line (not a call from Python)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        from . import bench

        return int(bench.main(argv[1:]) or 0)
    if argv and argv[0] == "study":
        from . import study_cli

        return int(study_cli.main(argv[1:]) or 0)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        return _fail(str(exc))
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    with Interrupts() as interrupts:
        try:
            rc = reproduce(args, interrupts)
        except KeyboardInterrupt:  # before the run directory exists: nothing was written
            interrupts.closing = True
            rc = _interrupted("nothing was written")
    if rc == 130 and own_process:
        # An interrupt can leave XLA compiling on its thread pool, and finalising the
        # interpreter under it crashes (SIGSEGV instead of status 130). Everything is cleaned
        # up and said: leave at once.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    return rc


__all__ = ["main", "build_parser", "cache_dir", "enable_compilation_cache", "UsageError"]
