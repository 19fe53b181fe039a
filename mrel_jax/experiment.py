"""The paper's experiment as one function: ``run(config) -> Record``.

A `Config` holds the inputs (robot, task, error model and the settings of each stage); `run`
executes the stages in the paper's order and returns a `Record`, a typed result with everything
the report needs:

  1. problem        theta~ from the error model, the w = 0 reference path (eq. 14-16)
  2. feasible       the feasible interval of constant w under every constraint of eq. 4-8
                    (eq. 13), and the tracking-only one beside it
  3. candidates     the w = 0 baseline, the paper's procedure (sweep, argmin, eq. 24 fit) in
                    each of its readings (`PAPER_READINGS`) and gradient descent on Z, each with
                    its path, total Z and constraint report
  4. monte carlo    every path on common random numbers (one key), eq. 1; the matched threshold
                    (where the baseline has the paper's before-reliability) and the curves
  5. optimum        the global optimum of white-noise tracking (`tracking_optimum`: a dynamic
                    programme over the self-motion manifold, with its grid convergence)
     beyond         (``config.beyond.enabled``) the schedule optimised for reliability itself,
                    the free point-to-point path, and the per-joint explanations
  6. confirmation   every schedule against the baseline: the exact McNemar test on the main
                    draws, and again on ``fresh_runs`` fresh draws (docs/paper_reading.md §11)
  7. failure        the failure probability at the threshold of every schedule, by the
                    rare-event estimators of `rare_events` (plain Monte Carlo cannot resolve it)
  8. readings       (``config.readings.enabled``) the readings table

`paper_config()` is the paper's setting (the same values as the application's embedded TOML
preset). The command line (`mrel_jax.app.cli`) parses arguments, calls `run` and hands the record
to the report writer; notebook 01 calls the same function.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from .beyond import explain, free_path
from .accuracy import joint_errors, objective
from . import optimize
from .motion import planning
from . import reliability as rel
from .reliability import rare_events
from .arm import robots
from .beyond import soft_reliability, tracking_optimum
from .motion import tasks
from ._types import Progress
from .arm.robot import Arm, DHRobot

CANDIDATES = ("baseline", "paper_procedure", "gradient")

# What the paper reports (section 5.2-5.3), for comparison only: nothing is tuned to it.
PAPER_FEASIBLE_INTERVAL = (-3e-5, 3e-5)
PAPER_REPORTED = {"threshold_m": 0.03, "before": 0.3912, "after": 0.7377}

# The six-Gaussian fit of eq. 24 has 18 parameters: it needs at least that many cycles.
MIN_CYCLES = 18
# End-effector coordinates a task prescribes (position and orientation): the null space that
# the weight w acts in has robot.n - TASK_DIMENSION dimensions.
TASK_DIMENSION = 6


# --------------------------------------------------------------------------- settings


def _number(name, v, *, low=None, high=None, low_open=False, high_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: must be a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v!r}")
    if low is not None and (v <= low if low_open else v < low):
        raise ValueError(f"{name}: must be {'>' if low_open else '>='} {low:g}, got {v:g}")
    if high is not None and (v >= high if high_open else v > high):
        raise ValueError(f"{name}: must be {'<' if high_open else '<='} {high:g}, got {v:g}")
    return v


def _integer(name, v, *, low, high=None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer, got {type(v).__name__} {v!r}")
    if v < low or (high is not None and v > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name}: must be an integer {allowed}, got {v}")
    return int(v)


def _choice(name, v, allowed) -> str:
    if not isinstance(v, str) or v not in allowed:
        raise ValueError(f"{name}: must be one of {', '.join(allowed)}; got {v!r}")
    return v


def _boolean(name, v) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{name}: must be true or false, got {v!r}")
    return v


@dataclasses.dataclass(frozen=True)
class ReliabilitySettings:
    """Monte Carlo settings (eq. 1, section 5.3).

    threshold_m: the position threshold (the paper's 0.03 m). matched_reliability in (0, 1): the
    matched threshold is where the baseline has this empirical reliability (the paper's 39.12 %).
    runs >= 2, seed in [0, 2^63): the common draws. sampling: how joint errors are drawn
    (`reliability.SAMPLINGS`). confidence in (0, 1): of the Clopper-Pearson intervals.
    curve_points >= 2, curve_min_m / curve_max_m (None: span the runs' maxima): the curve's grid.
    fresh_runs >= 0: every schedule is measured again on this many fresh runs (0 skips it), and
    compared with the baseline by the exact McNemar test on both sets of common draws
    (docs/paper_reading.md §11).
    """

    threshold_m: float = 0.03
    matched_reliability: float = 0.3912
    runs: int = 500
    seed: int = 0
    sampling: str = "white"
    confidence: float = 0.95
    curve_points: int = 200
    curve_min_m: float | None = None
    curve_max_m: float | None = None
    fresh_runs: int = 10_000

    def __post_init__(self):
        _integer("fresh_runs", self.fresh_runs, low=0)
        _number("threshold_m", self.threshold_m, low=0.0, low_open=True)
        _number("matched_reliability", self.matched_reliability, low=0.0, high=1.0,
                low_open=True, high_open=True)
        _integer("runs", self.runs, low=2)  # the density of the maximum error needs a spread
        _integer("seed", self.seed, low=0, high=2**63 - 1)
        _choice("sampling", self.sampling, rel.SAMPLINGS)
        _number("confidence", self.confidence, low=0.0, high=1.0, low_open=True, high_open=True)
        _integer("curve_points", self.curve_points, low=2)
        for name in ("curve_min_m", "curve_max_m"):
            if getattr(self, name) is not None:
                _number(name, getattr(self, name), low=0.0, low_open=True)
        if (self.curve_min_m is not None and self.curve_max_m is not None
                and not self.curve_max_m > self.curve_min_m):
            raise ValueError(f"curve_max_m: must be > curve_min_m = {self.curve_min_m:g}, got "
                             f"{self.curve_max_m:g}")


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The planner's and optimisers' settings (section 5.2): mode ``"open"`` (the paper's) or
    ``"closed"``; the eq. 17 reduction; h_unit (units of theta in h, eq. 20); n_sweep >= 3
    constant weights swept (Fig. 2); max_steps >= 1 of gradient descent; per_joint: a diagonal W
    per cycle instead of one w; paper_variant: the reading of the paper's procedure that is the
    ``paper_procedure`` candidate (`optimize.VARIANTS`; every reading is reported in
    ``Record.paper_readings``)."""

    mode: str = "open"
    reduction: str = objective.DEFAULT_REDUCTION
    h_unit: str = "rad"
    n_sweep: int = 41
    max_steps: int = 200
    per_joint: bool = False
    paper_variant: str = "causal"

    def __post_init__(self):
        _choice("paper_variant", self.paper_variant, optimize.VARIANTS)
        _choice("mode", self.mode, planning.MODES)
        _choice("reduction", self.reduction, objective.REDUCTIONS)
        _choice("h_unit", self.h_unit, tuple(planning.H_UNITS))
        _integer("n_sweep", self.n_sweep, low=3)
        _integer("max_steps", self.max_steps, low=1)
        _boolean("per_joint", self.per_joint)


@dataclasses.dataclass(frozen=True)
class BeyondSettings:
    """The stages beyond the paper (`soft_reliability`, `free_path`, `explain`): whether to run
    them, their training draws, optimiser steps, the free path's sine terms per joint and the
    smoothed indicator's width as a fraction of the threshold."""

    enabled: bool = True
    train_runs: int = 128
    max_steps: int = 60
    basis: int = 6
    width_fraction: float = 0.1

    def __post_init__(self):
        _boolean("enabled", self.enabled)
        _integer("train_runs", self.train_runs, low=1)
        _integer("max_steps", self.max_steps, low=1)
        _integer("basis", self.basis, low=1)
        _number("width_fraction", self.width_fraction, low=0.0, low_open=True)


@dataclasses.dataclass(frozen=True)
class ReadingsSettings:
    """The readings table (`readings_table`): whether `run` makes it, and the gradient steps
    each reading's descent gets (fewer than the main run's: the table has 8 problems)."""

    enabled: bool = True
    max_steps: int = 60

    def __post_init__(self):
        _boolean("enabled", self.enabled)
        _integer("max_steps", self.max_steps, low=1)


@dataclasses.dataclass(frozen=True)
class Config:
    """The experiment's inputs. The task is checked against the robot (`tasks.check_task`) and
    must have at least `MIN_CYCLES` cycles; a `ValueError` names the field."""

    robot: DHRobot
    task: Any  # any task kind (tasks.KINDS)
    error_model: Any = dataclasses.field(default_factory=joint_errors.paper_error_model)
    reliability: ReliabilitySettings = ReliabilitySettings()
    optimizer: OptimizerSettings = OptimizerSettings()
    beyond: BeyondSettings = BeyondSettings()
    readings: ReadingsSettings = ReadingsSettings()

    def __post_init__(self):
        if not isinstance(self.robot, Arm):
            raise ValueError(f"robot: must be an arm (DHRobot or Chain), got "
                             f"{type(self.robot).__name__}")
        if self.robot.n <= TASK_DIMENSION:
            raise ValueError(
                f"robot: has {self.robot.n} joints, and the task prescribes all "
                f"{TASK_DIMENSION} end-effector coordinates (position and orientation), so no "
                f"null space is left for the weight w to move; the experiment needs at least "
                f"{TASK_DIMENSION + 1} joints")
        if not tasks.is_task(self.task):
            raise ValueError(f"task: must be a task ({', '.join(tasks.KINDS)}), got "
                             f"{type(self.task).__name__}")
        if not callable(getattr(self.error_model, "std", None)):
            raise ValueError("error_model: must have a std(q) method (see mrel_jax.joint_errors)")
        tasks.check_task(self.robot, self.task)
        _check_error_model(self.error_model, self.task.q0)
        if self.task.cycles < MIN_CYCLES:
            raise ValueError(
                f"dt_s: the experiment needs at least {MIN_CYCLES} cycles (the six-Gaussian fit of "
                f"eq. 24 has 18 parameters); duration_s / dt_s = {self.task.cycles}")


def _check_error_model(model, q0) -> None:
    """Refuse an error model with no error at all (every std zero: Z is 0 along every path,
    so there is nothing to optimise, and the gradient of its normalised form is 0/0) and one
    whose std is not finite or negative at the start configuration."""
    if isinstance(model, joint_errors.QuadraticErrorModel):
        zero = (np.asarray(model.coeff_per_deg2) == 0) & (np.asarray(model.const_deg) == 0)
        if np.all(zero):
            raise ValueError(
                "error_model: const_deg and coeff_per_deg2 are both 0 for every joint, so no "
                "joint has any error: nothing to optimise or measure; give const_deg > 0 or "
                "coeff_per_deg2 > 0")
        return
    std = np.asarray(model.std(jax.numpy.asarray(q0)), dtype=np.float64)
    if not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"error_model: std(q0) must be finite and >= 0 for every joint, got "
                         f"{std.tolist()} rad")
    if not np.any(std > 0):
        raise ValueError("error_model: std(q0) is 0 for every joint: no joint has any error, "
                         "nothing to optimise or measure")


def paper_config(convention: str = "standard") -> Config:
    """The paper's experiment (section 5): Table 1 in the given DH reading, the section 5.2 task,
    eq. 23, 500 runs at 0.03 m with white errors, the defaults of every setting."""
    return Config(robots.paper_arm(convention), tasks.paper_task())


# --------------------------------------------------------------------------- readings table


READING_AXES = {"convention": ("standard", "modified"), "h_unit": ("rad", "deg"),
                "eq23": joint_errors.READINGS, "sampling": rel.SAMPLINGS}


def readings_table(config: Config, *, max_steps: int = 60, progress: Progress | None = None
                   ) -> list[dict]:
    """Baseline, paper procedure and gradient reliability for every combination of the open
    readings (`READING_AXES`: the DH convention the robot's table is read in, the units of theta
    inside h, eq. 23 as a std or a variance, the sampling of joint errors), at the threshold and
    at that combination's own matched threshold (where its baseline has the paper's 39.12 %).

    Per (convention, h_unit, eq23) one problem, its all-constraint interval, the paper's
    procedure (``config.optimizer.paper_variant``) and ``max_steps`` of gradient descent; the
    three paths are then measured for every sampling on the same draws (``reliability.runs``,
    key ``seed``). Nothing is tuned to the paper: the rows say which reading comes nearest.
    Returns one dict per combination.
    """
    cfg, r, o = config, config.reliability, config.optimizer
    combos = [(c, h, e) for c in READING_AXES["convention"] for h in READING_AXES["h_unit"]
              for e in READING_AXES["eq23"]]
    rows = []
    for i, (conv, h_unit, eq23) in enumerate(combos):
        if progress is not None:
            progress(i, len(combos), f"readings: {conv}, h in {h_unit}, eq. 23 as {eq23}")
        robot = cfg.robot.replace(convention=conv)
        model = dataclasses.replace(cfg.error_model, reading=eq23) \
            if hasattr(cfg.error_model, "reading") else cfg.error_model
        problem = optimize.make_problem(robot, cfg.task, model, mode=o.mode,
                                        reduction=o.reduction, h_unit=h_unit)
        iv = planning.feasible_interval(robot, cfg.task, problem.settings,
                                        theta_tilde=problem.theta_tilde)
        paper = optimize.paper_procedure(problem, (iv.low, iv.high), variant=o.paper_variant,
                                         n_sweep=o.n_sweep)
        descent = optimize.gradient_descent(problem, 0.0, max_steps=max_steps,
                                            interval=(iv.low, iv.high))
        paths = {"baseline": optimize.evaluate(problem, 0.0).path,
                 "paper_procedure": paper.evaluation.path,
                 "gradient": descent.evaluation.path}
        violations = {k: len(planning.constraint_report(robot, cfg.task, p))
                      for k, p in paths.items()}
        for sampling in READING_AXES["sampling"]:
            mc = {k: rel.measure_path(robot, model, p.q, [r.threshold_m], runs=r.runs,
                                      key=r.seed, sampling=sampling) for k, p in paths.items()}
            mt = rel.matched_threshold(mc["baseline"].max_error, r.matched_reliability)
            row = {"convention": conv, "h_unit": h_unit, "eq23": eq23, "sampling": sampling,
                   "interval_low": iv.low, "interval_high": iv.high,
                   "matched_threshold_m": mt.threshold_m}
            for k, m in mc.items():
                row[f"{k}_R_threshold"] = float(m.reliability[0])
                row[f"{k}_R_matched"] = float(np.mean(np.asarray(m.max_error) < mt.threshold_m))
                row[f"{k}_violations"] = violations[k]
            rows.append(row)
    return rows


# --------------------------------------------------------------------------- the record


class Candidate(NamedTuple):
    """One schedule's outcome: its weights (s,) or (s, n), path, total Z and violations."""

    name: str
    schedule: np.ndarray
    path: planning.PlannedPath
    total_z: float
    violations: list


class Curve(NamedTuple):
    """Reliability against threshold: thresholds (T,) m; reliability, ci_low, ci_high (C, T)
    for the C = 3 `CANDIDATES` in order."""

    thresholds: np.ndarray
    reliability: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray


class Confirmation(NamedTuple):
    """One schedule against the baseline at the matched threshold: ``main``, the exact McNemar
    test on the main Monte Carlo's draws; ``fresh``, the same schedule on `fresh_runs` fresh
    draws (a `reliability.MonteCarloResult` at [threshold, matched]) and its McNemar test
    against the baseline on those draws (None when fresh_runs = 0); ``verdict``: "better",
    "worse" or "no difference" — from the fresh test at the 5 % level when there is one (a
    difference the confirmation does not support is reported as no difference), else from the
    main one."""

    main: rel.PairedComparison
    fresh: rel.MonteCarloResult | None
    fresh_test: rel.PairedComparison | None
    verdict: str


@dataclasses.dataclass
class Record:
    """Everything one run produced.

    config; problem (`optimize.Problem`); interval (`planning.FeasibleInterval`, every
    constraint of eq. 4-8) and tracking_interval (the tracking constraint alone, for comparison);
    candidates {name: `Candidate`} in `CANDIDATES` order; paper (`optimize.PaperProcedureResult`
    of the candidate's reading); paper_readings {reading: {"result", "fitted", "raw"}} every
    reading of the paper's procedure (`PAPER_READINGS`) with its fitted and raw-argmin
    `Candidate`s; descent (`optimize.GradientResult`); monte_carlo {name:
    `reliability.MonteCarloResult`} at the threshold, common draws; matched
    (`reliability.MatchedThreshold`); curve (`Curve`); at_matched {name: (value, ci_low,
    ci_high)}; readings_mc {reading/fitted|raw: MonteCarloResult at [threshold, matched]} on the
    main draws; confirmations {name: `Confirmation`} for every candidate, reading and path beyond
    the paper; the stages beyond the paper when enabled: reliability_objective and point_to_point
    ({result, mc}) and explain ({contributions, sensitivity}); timings_s {stage: seconds};
    compile_s {stage: {"trace", "lower", "compile": seconds}}, the part of each stage's time
    spent tracing, lowering and compiling programs (XLA's backend compile is the one a warm
    persistent cache removes).
    """

    config: Config
    problem: optimize.Problem
    interval: planning.FeasibleInterval
    tracking_interval: planning.FeasibleInterval
    candidates: dict
    paper: optimize.PaperProcedureResult
    paper_readings: dict
    descent: optimize.GradientResult
    monte_carlo: dict
    matched: rel.MatchedThreshold
    curve: Curve
    at_matched: dict
    readings_mc: dict = dataclasses.field(default_factory=dict)
    confirmations: dict = dataclasses.field(default_factory=dict)
    reliability_objective: dict | None = None
    point_to_point: dict | None = None
    explain: dict | None = None
    readings: list | None = None
    optimum: dict | None = None
    failure: dict = dataclasses.field(default_factory=dict)
    timings_s: dict = dataclasses.field(default_factory=dict)
    compile_s: dict = dataclasses.field(default_factory=dict)


# The readings of the paper's procedure reported side by side (docs/paper_reading.md §8): the
# offline argmin as printed and the causal argmin, both over the interval that meets every
# constraint in the configured h_unit; and the paper's own interval +-3e-5 with theta in degrees
# inside h, offline.
PAPER_READINGS = ("offline", "causal", "paper_interval_deg")


# --------------------------------------------------------------------------- the stages


class _Stages:
    """Stage timing and progress: ``with stages("name"):`` times a stage and reports its start
    through the progress protocol; ``stages.sub("name")`` is a progress callable for a loop
    inside it."""

    def __init__(self, names, progress: Progress | None):
        self.names, self.progress, self.timings, self.compile = list(names), progress, {}, {}

    def __call__(self, name):
        return _Stage(self, name)

    def sub(self, name) -> Progress | None:
        if self.progress is None:
            return None
        return lambda done, total, note: self.progress(
            self.names.index(name), len(self.names), f"{name}: {done}/{total} {note}")


class _Stage:
    def __init__(self, stages, name):
        self.stages, self.name = stages, name

    def __enter__(self):
        s = self.stages
        if s.progress is not None:
            s.progress(s.names.index(self.name), len(s.names), self.name)
        self.t0, self.c0 = time.perf_counter(), dict(_COMPILE_S)
        return self

    def __exit__(self, *exc):
        self.stages.timings[self.name] = time.perf_counter() - self.t0
        self.stages.compile[self.name] = {k: _COMPILE_S[k] - self.c0[k] for k in _COMPILE_S}
        return False


# Seconds this process has spent turning Python into programs, from JAX's own monitoring events:
# "trace" (to a jaxpr), "lower" (to MLIR) and "compile" (XLA's backend). Read by `_Stage` for
# the compile time of each stage (`Record.compile_s`); a persistent-cache hit counts as no
# compile.
_COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
                   "/jax/core/compile/backend_compile_duration": "compile"}
_COMPILE_S = dict.fromkeys(_COMPILE_EVENTS.values(), 0.0)


def _on_duration(event: str, duration_secs: float, **_) -> None:
    kind = _COMPILE_EVENTS.get(event)
    if kind is not None:
        _COMPILE_S[kind] += duration_secs


jax.monitoring.register_event_duration_secs_listener(_on_duration)


STAGES = ("problem", "feasible_interval", "paper_procedure", "gradient", "monte_carlo",
          "tracking_optimum", "reliability_objective", "point_to_point", "explain",
          "confirmation", "failure_probability", "readings")


BEYOND_STAGES = ("reliability_objective", "point_to_point", "explain")


def _candidate(problem, name, schedule, ev) -> Candidate:
    return Candidate(name, np.asarray(schedule), ev.path, float(ev.total_z),
                     planning.constraint_report(problem.robot, problem.task, ev.path))


def _paper_readings(cfg: Config, problem, interval) -> dict:
    """Every reading of `PAPER_READINGS`: {reading: {"result", "fitted", "raw"}}."""
    o = cfg.optimizer
    out = {}
    for name in PAPER_READINGS:
        if name == "paper_interval_deg":
            prob = dataclasses.replace(
                problem, settings=dataclasses.replace(problem.settings, h_unit="deg"))
            res = optimize.paper_procedure(prob, PAPER_FEASIBLE_INTERVAL, variant="offline",
                                           n_sweep=o.n_sweep)
        else:
            prob = problem
            res = optimize.paper_procedure(problem, (interval.low, interval.high), variant=name,
                                           n_sweep=o.n_sweep)
        out[name] = {"result": res,
                     "fitted": _candidate(prob, name, res.schedule, res.evaluation),
                     "raw": _candidate(prob, f"{name}_raw", res.w_star, res.raw)}
    return out


def _verdict(test: rel.PairedComparison, level: float = 0.05) -> str:
    if test.p_value >= level:
        return "no difference"
    return "better" if test.only_a > test.only_b else "worse"


def run(config: Config, *, progress: Progress | None = None) -> Record:
    """Run the experiment (module docstring) and return its `Record`.

    progress: ``progress(stage index, number of stages, note)`` at each stage's start and each
    step of the loops inside (see `mrel_jax._types.Progress`).
    """
    cfg, r, o = config, config.reliability, config.optimizer
    # The tracking optimum needs exactly one redundant degree of freedom (a 7-joint arm).
    names = [n for n in STAGES if (cfg.beyond.enabled or n not in BEYOND_STAGES)
             and (cfg.readings.enabled or n != "readings")
             and (cfg.robot.n == 7 or n != "tracking_optimum")]
    st = _Stages(names, progress)

    with st("problem"):
        problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=o.mode,
                                        reduction=o.reduction, h_unit=o.h_unit)
    with st("feasible_interval"):
        # Eq. 13: every constraint of eq. 4-8; the tracking-only interval is reported beside it.
        interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                              theta_tilde=problem.theta_tilde)
        tracking_interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                                       theta_tilde=problem.theta_tilde,
                                                       constraints=("tracking",))
        base = optimize.evaluate(problem, 0.0)
    with st("paper_procedure"):
        readings = _paper_readings(cfg, problem, interval)
        paper = readings[o.paper_variant]["result"]
    with st("gradient"):
        paper_candidate = readings[o.paper_variant]["fitted"]
        # Start from the better (lower total Z, feasible) of the fitted schedule and the best
        # feasible constant w of the sweep, so the result is never worse than either.
        sweep = readings["offline"]["result"]  # the constant-w paths
        totals = np.where(sweep.feasible, sweep.z_grid.sum(axis=1), np.inf)
        k = int(np.argmin(totals))
        if not paper_candidate.violations and paper_candidate.total_z <= totals[k]:
            init = paper.schedule
        else:
            init = np.full(cfg.task.cycles, sweep.ws[k])
        if o.per_joint:
            init = np.broadcast_to(np.asarray(init)[:, None], (cfg.task.cycles, cfg.robot.n))
        descent = optimize.gradient_descent(problem, init, per_joint=o.per_joint,
                                            max_steps=o.max_steps,
                                            interval=(interval.low, interval.high),
                                            progress=st.sub("gradient"))
    candidates = {
        "baseline": _candidate(problem, "baseline", np.zeros(cfg.task.cycles), base),
        "paper_procedure": paper_candidate,
        "gradient": _candidate(problem, "gradient", descent.schedule, descent.evaluation),
    }

    # Common random numbers: run r of every schedule draws from fold_in(key(seed), r), so the
    # differences between schedules are not sampling noise.
    def measure(q_path, thresholds, runs=r.runs, key=r.seed):
        return rel.measure_path(cfg.robot, cfg.error_model, q_path, np.asarray(thresholds),
                                runs=runs, key=key, sampling=r.sampling,
                                confidence=r.confidence)

    with st("monte_carlo"):
        mc = {c: measure(candidates[c].path.q, [r.threshold_m]) for c in CANDIDATES}
        maxima = np.stack([np.asarray(mc[c].max_error) for c in CANDIDATES])
        matched = rel.matched_threshold(maxima[0], r.matched_reliability)
        grid = rel.curve_thresholds(maxima, r.curve_points, r.curve_min_m, r.curve_max_m)
        grid = np.unique(np.concatenate([grid, [r.threshold_m, matched.threshold_m]]))
        curve = Curve(grid, *(np.asarray(x) for x in rel.reliability_curve(maxima, grid,
                                                                             r.confidence)))
        i = int(np.searchsorted(grid, matched.threshold_m))
        at_matched = {c: (curve.reliability[j, i], curve.ci_low[j, i], curve.ci_high[j, i])
                      for j, c in enumerate(CANDIDATES)}
        thresholds = [r.threshold_m, matched.threshold_m]
        readings_mc = {f"{name}/{kind}": measure(readings[name][kind].path.q, thresholds)
                       for name in PAPER_READINGS for kind in ("fitted", "raw")}
    record = Record(cfg, problem, interval, tracking_interval, candidates, paper, readings,
                    descent, mc, matched, curve, at_matched, readings_mc, timings_s=st.timings,
                    compile_s=st.compile)
    if "tracking_optimum" in names:
        with st("tracking_optimum"):
            # The global optimum of white-noise tracking at the matched threshold (exact for
            # white errors; for the other samplings a heuristic path, measured like the rest).
            opt = tracking_optimum.tracking_optimum(cfg.robot, cfg.task, cfg.error_model,
                                                    matched.threshold_m)
            record.optimum = {"result": opt, "mc": measure(opt.q, thresholds)}
    if cfg.beyond.enabled:
        _beyond(record, st, measure)
    with st("confirmation"):
        _confirm(record, measure)
    with st("failure_probability"):
        # At the paper's threshold every schedule "never fails" in plain Monte Carlo: the
        # rare-event estimate (rare_events) says how rarely, with an interval and a method.
        for name, q in _paths(record).items():
            rows = np.asarray(q)[1:]
            std = joint_errors.joint_std_along(cfg.error_model, rows)
            record.failure[name] = rare_events.failure_probability(
                cfg.robot, rows, std, r.threshold_m, sampling=r.sampling, key=r.seed + 2)
    if cfg.readings.enabled:
        with st("readings"):
            record.readings = readings_table(cfg, max_steps=cfg.readings.max_steps,
                                             progress=st.sub("readings"))
    return record


def _paths(record: Record) -> dict:
    """{name: (s+1, n) joint path} of every schedule and path the record compares."""
    paths = {c: record.candidates[c].path.q for c in CANDIDATES}
    for name, v in record.paper_readings.items():
        paths[f"{name}/fitted"] = v["fitted"].path.q
        paths[f"{name}/raw"] = v["raw"].path.q
    if record.optimum is not None:
        paths["tracking_optimum"] = record.optimum["result"].q
    if record.reliability_objective is not None:
        paths["reliability_objective"] = record.reliability_objective["result"].path.q
    if record.point_to_point is not None:
        paths["point_to_point"] = record.point_to_point["result"].q
    return paths


def _main_maxima(record: Record, name: str):
    if name in record.monte_carlo:
        return np.asarray(record.monte_carlo[name].max_error)
    if name in record.readings_mc:
        return np.asarray(record.readings_mc[name].max_error)
    if name == "tracking_optimum":
        return np.asarray(record.optimum["mc"].max_error)
    return np.asarray(getattr(record, name)["mc"].max_error)


def _confirm(record: Record, measure) -> None:
    """Every schedule against the baseline: McNemar on the main draws and on fresh ones."""
    r = record.config.reliability
    mt = record.matched.threshold_m
    base_main = _main_maxima(record, "baseline")
    # Fresh draws: a key no other stage uses (the main runs use key(seed), training seed + 1).
    fresh_key = jax.random.fold_in(jax.random.key(r.seed), 0x5EED)
    fresh = {}
    if r.fresh_runs:
        fresh = {name: measure(q, [r.threshold_m, mt], runs=r.fresh_runs, key=fresh_key)
                 for name, q in _paths(record).items()}
    for name in _paths(record):
        main = rel.mcnemar(_main_maxima(record, name), base_main, mt)
        f = fresh.get(name)
        test = None if f is None else rel.mcnemar(f.max_error, fresh["baseline"].max_error, mt)
        verdict = "-" if name == "baseline" else _verdict(test if test is not None else main)
        record.confirmations[name] = Confirmation(main, f, test, verdict)


def _beyond(record: Record, st: _Stages, measure) -> None:
    """The schedule optimised for reliability itself, the free point-to-point path, and the
    explanations. Both optimisers train on their own draws (seed + 1) at the matched threshold
    and are measured on the main Monte Carlo's draws (common with the candidates, never seen in
    training)."""
    cfg, r, b = record.config, record.config.reliability, record.config.beyond
    problem, mt = record.problem, record.matched.threshold_m
    thresholds = [r.threshold_m, mt]
    width = b.width_fraction * mt
    with st("reliability_objective"):
        ro = soft_reliability.optimize_schedule_reliability(
            problem, mt, runs=b.train_runs, fresh_runs=0, width_m=width, sampling=r.sampling,
            per_joint=cfg.optimizer.per_joint, max_steps=b.max_steps,
            interval=(record.interval.low, record.interval.high), seed=r.seed + 1,
            progress=st.sub("reliability_objective"))
        record.reliability_objective = {"result": ro, "mc": measure(ro.path.q, thresholds)}
    with st("point_to_point"):
        pp = free_path.optimize_point_to_point(
            problem, mt, basis=b.basis, runs=b.train_runs, fresh_runs=0, width_m=width,
            sampling=r.sampling, max_steps=b.max_steps, seed=r.seed + 1,
            bound=r.sampling == "white", progress=st.sub("point_to_point"))
        record.point_to_point = {"result": pp, "mc": measure(pp.q, thresholds)}
    with st("explain"):
        q = record.candidates["baseline"].path.q[1:]
        std = joint_errors.joint_std_along(cfg.error_model, q)
        record.explain = {
            "contributions": explain.error_contributions(cfg.robot, q, std),
            "sensitivity": explain.calibration_sensitivity(cfg.robot, q, std, mt),
        }
