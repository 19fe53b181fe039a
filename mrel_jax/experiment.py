"""The paper's experiment as one function: ``run(config) -> Record``.

A `Config` holds the inputs (robot, task, error model and the settings of each stage); `run`
executes the stages in the paper's order and returns a `Record`, a typed result with everything
the report needs:

  1. problem        theta~ from the error model, the w = 0 reference path (eq. 14-16)
  2. feasible       the feasible interval of constant w (section 5.2)
  3. candidates     the w = 0 baseline, the paper's procedure (sweep, argmin, eq. 24 fit) and
                    gradient descent on Z, each with its path, total Z and constraint report
  4. monte carlo    every candidate's path on common random numbers (one key), eq. 1
  5. matched        the threshold where the baseline has the paper's before-reliability, and
                    the reliability curve of every candidate
  6. beyond         (``config.beyond.enabled``) the schedule optimised for reliability itself,
                    the free point-to-point path, and the per-joint explanations

`paper_config()` is the paper's setting (the same values as the application's embedded TOML
preset). The command line (`mrel_jax.app.cli`) parses arguments, calls `run` and hands the record
to the report writer; notebook 01 calls the same function.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple

import numpy as np

from . import explain, free_path, joint_errors, objective, optimize, planning
from . import reliability as rel
from . import robots, soft_reliability, tasks
from ._types import Progress
from .robot import DHRobot

CANDIDATES = ("baseline", "paper_procedure", "gradient")

# What the paper reports (section 5.2-5.3), for comparison only: nothing is tuned to it.
PAPER_FEASIBLE_INTERVAL = (-3e-5, 3e-5)
PAPER_REPORTED = {"threshold_m": 0.03, "before": 0.3912, "after": 0.7377}

# The six-Gaussian fit of eq. 24 has 18 parameters: it needs at least that many cycles.
MIN_CYCLES = 18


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

    def __post_init__(self):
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
    per cycle instead of one w."""

    mode: str = "open"
    reduction: str = objective.DEFAULT_REDUCTION
    h_unit: str = "rad"
    n_sweep: int = 41
    max_steps: int = 200
    per_joint: bool = False

    def __post_init__(self):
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
class Config:
    """The experiment's inputs. The task is checked against the robot (`tasks.check_task`) and
    must have at least `MIN_CYCLES` cycles; a `ValueError` names the field."""

    robot: DHRobot
    task: tasks.Task
    error_model: Any = dataclasses.field(default_factory=joint_errors.paper_error_model)
    reliability: ReliabilitySettings = ReliabilitySettings()
    optimizer: OptimizerSettings = OptimizerSettings()
    beyond: BeyondSettings = BeyondSettings()

    def __post_init__(self):
        if not isinstance(self.robot, DHRobot):
            raise ValueError(f"robot: must be a DHRobot, got {type(self.robot).__name__}")
        if not isinstance(self.task, tasks.Task):
            raise ValueError(f"task: must be a Task, got {type(self.task).__name__}")
        if not callable(getattr(self.error_model, "std", None)):
            raise ValueError("error_model: must have a std(q) method (see mrel_jax.joint_errors)")
        tasks.check_task(self.robot, self.task)
        if self.task.cycles < MIN_CYCLES:
            raise ValueError(
                f"dt_s: the experiment needs at least {MIN_CYCLES} cycles (the six-Gaussian fit of "
                f"eq. 24 has 18 parameters); duration_s / dt_s = {self.task.cycles}")


def paper_config(convention: str = "standard") -> Config:
    """The paper's experiment (section 5): Table 1 in the given DH reading, the section 5.2 task,
    eq. 23, 500 runs at 0.03 m with white errors, the defaults of every setting."""
    return Config(robots.paper_arm(convention), tasks.paper_task())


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


@dataclasses.dataclass
class Record:
    """Everything one run produced.

    config; problem (`optimize.Problem`); interval (`planning.FeasibleInterval`); candidates
    {name: `Candidate`} in `CANDIDATES` order; paper (`optimize.PaperProcedureResult`); descent
    (`optimize.GradientResult`); monte_carlo {name: `reliability.MonteCarloResult`} at the
    threshold, common draws; matched (`reliability.MatchedThreshold`); curve (`Curve`);
    at_matched {name: (value, ci_low, ci_high)}; the stages beyond the paper when enabled:
    reliability_objective and point_to_point ({result, mc}: the optimiser's result and its path
    on the main draws at [threshold, matched]) and explain ({contributions, sensitivity});
    timings_s {stage: seconds}.
    """

    config: Config
    problem: optimize.Problem
    interval: planning.FeasibleInterval
    candidates: dict
    paper: optimize.PaperProcedureResult
    descent: optimize.GradientResult
    monte_carlo: dict
    matched: rel.MatchedThreshold
    curve: Curve
    at_matched: dict
    reliability_objective: dict | None = None
    point_to_point: dict | None = None
    explain: dict | None = None
    timings_s: dict = dataclasses.field(default_factory=dict)


# --------------------------------------------------------------------------- the stages


class _Stages:
    """Stage timing and progress: ``with stages("name"):`` times a stage and reports its start
    through the progress protocol; ``stages.sub("name")`` is a progress callable for a loop
    inside it."""

    def __init__(self, names, progress: Progress | None):
        self.names, self.progress, self.timings = list(names), progress, {}

    def __call__(self, name):
        return _Stage(self, name)

    def sub(self, name) -> Callable[[int, int, str], None] | None:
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
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.stages.timings[self.name] = time.perf_counter() - self.t0
        return False


STAGES = ("problem", "feasible_interval", "paper_procedure", "gradient", "monte_carlo",
          "reliability_objective", "point_to_point", "explain")


def _candidate(problem, name, schedule, ev) -> Candidate:
    return Candidate(name, np.asarray(schedule), ev.path, float(ev.total_z),
                     planning.constraint_report(problem.robot, problem.task, ev.path))


def run(config: Config, *, progress: Progress | None = None) -> Record:
    """Run the experiment (module docstring) and return its `Record`.

    progress: ``progress(stage index, number of stages, note)`` at each stage's start and each
    step of the loops inside (see `mrel_jax._types.Progress`).
    """
    cfg, r, o = config, config.reliability, config.optimizer
    names = STAGES if cfg.beyond.enabled else STAGES[:5]
    st = _Stages(names, progress)

    with st("problem"):
        problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=o.mode,
                                        reduction=o.reduction, h_unit=o.h_unit)
    with st("feasible_interval"):
        interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                              theta_tilde=problem.theta_tilde,
                                              constraints=("tracking",))
        base = optimize.evaluate(problem, 0.0)
    with st("paper_procedure"):
        paper = optimize.paper_procedure(problem, (interval.low, interval.high),
                                         n_sweep=o.n_sweep)
    with st("gradient"):
        paper_candidate = _candidate(problem, "paper_procedure", paper.schedule, paper.evaluation)
        # Start from the better (lower total Z, feasible) of the fitted schedule and the best
        # feasible constant w of the sweep, so the result is never worse than either.
        totals = paper.z_grid.sum(axis=1)
        feasible_ws = paper.max_tracking < cfg.task.tracking_tolerance_m
        k = int(np.argmin(np.where(feasible_ws, totals, np.inf)))
        if not paper_candidate.violations and float(paper.evaluation.total_z) <= totals[k]:
            init = paper.schedule
        else:
            init = np.full(cfg.task.cycles, paper.ws[k])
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

    # Common random numbers: run r of every candidate draws from fold_in(key(seed), r), so the
    # candidates' differences are not sampling noise.
    def measure(q_path, thresholds):
        return rel.measure_path(cfg.robot, cfg.error_model, q_path, np.asarray(thresholds),
                                runs=r.runs, key=r.seed, sampling=r.sampling,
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
    record = Record(cfg, problem, interval, candidates, paper, descent, mc, matched, curve,
                    at_matched, timings_s=st.timings)
    if cfg.beyond.enabled:
        _beyond(record, st, measure)
    return record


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
            progress=st.sub("point_to_point"))
        record.point_to_point = {"result": pp, "mc": measure(pp.q, thresholds)}
    with st("explain"):
        q = record.candidates["baseline"].path.q[1:]
        std = joint_errors.joint_std_along(cfg.error_model, q)
        record.explain = {
            "contributions": explain.error_contributions(cfg.robot, q, std),
            "sensitivity": explain.calibration_sensitivity(cfg.robot, q, std, mt),
        }
