"""The paper's experiment as one function: ``run(config) -> Record``.

A `Config` holds the inputs (robot, task, error model and the settings of each stage); `run`
executes the stages in the paper's order and returns a `Record`: frozen, built once from the
stages' results (small named types: `Candidate`, `PaperReading`, `Curve`, `FailureCurve`,
`TrackingOptimumStage`, ...), holding everything the report shows, so that the report only
reads it. Each expensive step runs once and is passed on: the constant-w sweep to both readings
of the paper's procedure over the interval, the configured combination's problem, interval and
paper procedure into the readings table.

  1. problem        theta~ from the error model, the w = 0 reference path (eq. 14-16)
  2. feasible       the feasible interval of constant w under every constraint of eq. 4-8
                    (eq. 13), and the tracking-only one beside it; a side with no infeasible
                    weight up to |w| = `INTERVAL_SEARCH_CAP` ends there (not a constraint)
  3. candidates     the w = 0 planned path (the "baseline" candidate), the paper's procedure
                    (one sweep of constant w, argmin, eq. 24 fit) in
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
                    rare-event estimators of `rare_events` (plain Monte Carlo cannot resolve it),
                    and against threshold (`FAILURE_CURVE_FRACTIONS` of it) for the candidates
                    and the tracking optimum
  8. readings       (``config.readings.enabled``) the readings table

Progress: `run(config, progress=...)` prints nothing unless asked: ``progress="text"`` prints
one line per stage on stderr (with an estimate of the time left once a stage has finished, and
the total at the end); a callable receives the `mrel_jax._types.Progress` calls (the command
line draws them with `mrel_jax.app.progress.ConsoleProgress`). Stages that do not apply (the
tracking optimum on an arm without exactly one redundant joint, the stages a setting turns
off) are skipped and named with the reason in `Record.skipped`.

`paper_config()` is the paper's setting (the same values as the application's embedded TOML
preset). The command line (`mrel_jax.app.cli`) parses arguments, calls `run` and hands the record
to the report writer; notebook 01 calls the same function.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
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
from ._validate import boolean, choice, integer, number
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
        integer("fresh_runs", self.fresh_runs, low=0)
        number("threshold_m", self.threshold_m, low=0.0, low_open=True, unit="m")
        number("matched_reliability", self.matched_reliability, low=0.0, high=1.0,
                low_open=True, high_open=True)
        integer("runs", self.runs, low=2)  # the density of the maximum error needs a spread
        integer("seed", self.seed, low=0, high=2**63 - 1)
        choice("sampling", self.sampling, rel.SAMPLINGS)
        number("confidence", self.confidence, low=0.0, high=1.0, low_open=True, high_open=True)
        integer("curve_points", self.curve_points, low=2)
        for name in ("curve_min_m", "curve_max_m"):
            if getattr(self, name) is not None:
                number(name, getattr(self, name), low=0.0, low_open=True, unit="m")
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
        choice("paper_variant", self.paper_variant, optimize.VARIANTS)
        choice("mode", self.mode, planning.MODES)
        choice("reduction", self.reduction, objective.REDUCTIONS)
        choice("h_unit", self.h_unit, tuple(planning.H_UNITS))
        integer("n_sweep", self.n_sweep, low=3)
        integer("max_steps", self.max_steps, low=1)
        boolean("per_joint", self.per_joint)


@dataclasses.dataclass(frozen=True)
class BeyondSettings:
    """The stages beyond the paper (`soft_reliability`, `free_path`, `explain`): whether to run
    them, their training draws, optimiser steps, the free path's sine terms per joint and the
    smoothed indicator's width as a fraction of the threshold. rest_ramp_s >= 0: a speed limit
    that rises from 0 over this time at both ends of the free path (and its bound), a limit the
    robot does not have; 0 (the default) keeps the robot's own limits only."""

    enabled: bool = True
    train_runs: int = 128
    max_steps: int = 60
    basis: int = 6
    width_fraction: float = 0.1
    rest_ramp_s: float = 0.0

    def __post_init__(self):
        boolean("enabled", self.enabled)
        integer("train_runs", self.train_runs, low=1)
        integer("max_steps", self.max_steps, low=1)
        integer("basis", self.basis, low=1)
        number("width_fraction", self.width_fraction, low=0.0, low_open=True)
        number("rest_ramp_s", self.rest_ramp_s, low=0.0, unit="s")


@dataclasses.dataclass(frozen=True)
class ReadingsSettings:
    """The readings table (`readings_table`): whether `run` makes it, and the gradient steps
    each reading's descent gets (fewer than the main run's: the table has 8 problems)."""

    enabled: bool = True
    max_steps: int = 60

    def __post_init__(self):
        boolean("enabled", self.enabled)
        integer("max_steps", self.max_steps, low=1)


# The Config's settings fields and their types (what `Config.with_parts` may replace beside the
# error model; the application's TOML tables of the same names).
SETTINGS = {"reliability": ReliabilitySettings, "optimizer": OptimizerSettings,
            "beyond": BeyondSettings, "readings": ReadingsSettings}


@dataclasses.dataclass(frozen=True)
class Config:
    """The experiment's inputs. The task is checked against the robot (`tasks.check_task`) and
    must have at least `MIN_CYCLES` cycles; a `ValueError` names the field."""

    robot: Arm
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
        check_redundancy(self.robot)
        if not tasks.is_task(self.task):
            raise ValueError(f"task: must be a task ({', '.join(tasks.KINDS)}), got "
                             f"{type(self.task).__name__}")
        tasks.check_task(self.robot, self.task)
        _check_error_model(self.error_model, self.task.q0)
        check_threshold(self.robot, self.reliability.threshold_m)
        if self.task.cycles < MIN_CYCLES:
            raise ValueError(
                f"dt_s: the experiment needs at least {MIN_CYCLES} cycles (the six-Gaussian fit of "
                f"eq. 24 has 18 parameters); {_task_length(self.task)} = {self.task.cycles}")

    def with_parts(self, **parts) -> Config:
        """A copy with another ``error_model`` or settings (``reliability``, ``optimizer``,
        ``beyond``, ``readings``), checking only what involves them: for many points on one
        robot and task (a study), the pair's checks (`tasks.check_task`, milliseconds) are not
        run again. Each settings object must be of its type (its constructor validated it);
        the error model is checked against the task's start as in the constructor."""
        for name, value in parts.items():
            if name != "error_model" and name not in SETTINGS:
                fields = [f.name for f in dataclasses.fields(self)]
                raise ValueError(f"{name}: with_parts replaces error_model, "
                                 f"{', '.join(SETTINGS)}; build a new Config for {name}"
                                 if name in fields else f"{name}: not a Config field")
            if name in SETTINGS and not isinstance(value, SETTINGS[name]):
                raise ValueError(f"{name}: must be a {SETTINGS[name].__name__}, got "
                                 f"{type(value).__name__}")
        if "error_model" in parts:
            _check_error_model(parts["error_model"], self.task.q0)
        if "reliability" in parts:
            check_threshold(self.robot, parts["reliability"].threshold_m)
        cfg = copy.copy(self)
        for name, value in parts.items():
            object.__setattr__(cfg, name, value)  # the fields' checks were made above
        return cfg


def _task_length(task) -> str:
    """How a task's cycle count comes about, in the keys of its kind (for a message)."""
    kind = getattr(task, "kind", "line")
    seconds = task.cycles * task.dt_s
    if kind == "trajectory":
        return (f"the table of timed poses spans {seconds:g} s (t_s from its first row to its "
                f"last), and {seconds:g} s / dt_s = {task.dt_s:g} s")
    if kind == "waypoints":
        return (f"the legs and dwells last {seconds:g} s, and {seconds:g} s / dt_s = "
                f"{task.dt_s:g} s")
    return "duration_s / dt_s"


def check_threshold(robot: Arm, threshold_m: float) -> None:
    """Refuse a threshold beyond the largest position error the arm can make
    (`reliability.max_possible_error_m`, twice its reach): every path has reliability 1 there,
    and nothing would be measured."""
    top = rel.max_possible_error_m(robot)
    if threshold_m > top:
        raise ValueError(
            f"threshold_m: {threshold_m:g} m is beyond the largest position error this arm can "
            f"make ({top:.4g} m, twice its reach): every path has reliability 1 there; give a "
            f"threshold in (0, {top:.4g}] m, of the order of the arm's position error")


def check_redundancy(robot: Arm) -> None:
    """Refuse an arm with no joint beyond the task's `TASK_DIMENSION` coordinates."""
    if robot.n <= TASK_DIMENSION:
        raise ValueError(
            f"robot: has {robot.n} joints, and the task prescribes all {TASK_DIMENSION} "
            f"end-effector coordinates (position and orientation), so no null space is left "
            f"for the weight w to move; the experiment needs at least {TASK_DIMENSION + 1} "
            f"joints")


def _check_error_model(model, q0) -> None:
    """Refuse an object without a ``std(q)`` method, an error model with no error at all
    (every std zero: Z is 0 along every path, so there is nothing to optimise, and the
    gradient of its normalised form is 0/0) and one whose std is not finite or negative at the
    start configuration."""
    if not callable(getattr(model, "std", None)):
        raise ValueError("error_model: must have a std(q) method (see mrel_jax.joint_errors)")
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


class MainCombination(NamedTuple):
    """What `run` already computed for the configured combination of the readings: its problem,
    its all-constraint interval and its paper procedure (``config.optimizer.paper_variant``).
    `readings_table` takes it instead of planning that combination again."""

    problem: optimize.Problem
    interval: planning.FeasibleInterval
    paper: optimize.PaperProcedureResult


# Why a non-DH arm has no convention axis (the readings table and the report say so).
NO_CONVENTION_READING = ("the DH-convention reading applies to DH tables only: this arm is a "
                         "chain of joint placements (URDF), which has one reading")


def convention_readings(robot: Arm) -> tuple:
    """The DH conventions the readings table reads ``robot`` in: both for a DH table, none
    (``(None,)``: the arm as it is) for a `Chain`, whose placements have one reading."""
    return READING_AXES["convention"] if isinstance(robot, DHRobot) else (None,)


def _is_main(config: Config, conv, h_unit: str, eq23: str) -> bool:
    reading = getattr(config.error_model, "reading", eq23)
    return (conv == getattr(config.robot, "convention", None)
            and h_unit == config.optimizer.h_unit and eq23 == reading)


def readings_table(config: Config, *, max_steps: int = 60, progress: Progress | None = None,
                   main: MainCombination | None = None, skipped: dict | None = None
                   ) -> list[dict]:
    """Baseline, paper procedure and gradient reliability for every combination of the open
    readings (`READING_AXES`: the DH convention the robot's table is read in, the units of theta
    inside h, eq. 23 as a std or a variance, the sampling of joint errors), at the threshold and
    at that combination's own matched threshold (where its baseline has the configured matched
    reliability). A `Chain` has no DH convention to read: its rows have ``convention`` None
    (`convention_readings`, `NO_CONVENTION_READING`). A reading in which the arm cannot do the
    task (the other DH convention puts the start elsewhere, and a path given from the start
    pose then starts away from the arm) has no rows; ``skipped`` (a dict) receives
    ``{"readings: <what>": why}`` for it and for the convention a `Chain` lacks.

    Per (convention, h_unit, eq23) one problem, its all-constraint interval, the paper's
    procedure (``config.optimizer.paper_variant``) and ``max_steps`` of gradient descent from
    w = 0; the three paths are then measured for every sampling on the same draws
    (``reliability.runs``, key ``seed``). main: the configured combination's problem, interval
    and paper procedure when already computed (`MainCombination`); they are used as they are.
    Nothing is tuned to the paper: the rows say which reading comes nearest. Returns one dict
    per combination.
    """
    cfg, r, o = config, config.reliability, config.optimizer
    combos = [(c, h, e) for c in convention_readings(cfg.robot) for h in READING_AXES["h_unit"]
              for e in READING_AXES["eq23"]]
    skipped = {} if skipped is None else skipped
    if not isinstance(cfg.robot, DHRobot):
        skipped["readings: DH convention"] = NO_CONVENTION_READING
    rows = []
    for i, (conv, h_unit, eq23) in enumerate(combos):
        if f"readings: {conv} DH" in skipped:
            continue
        if progress is not None:
            head = "" if conv is None else f"{conv}, "
            progress(i, len(combos), f"readings: {head}h in {h_unit}, eq. 23 as {eq23}")
        robot = cfg.robot if conv is None else cfg.robot.replace(convention=conv)
        model = dataclasses.replace(cfg.error_model, reading=eq23) \
            if hasattr(cfg.error_model, "reading") else cfg.error_model
        if main is not None and _is_main(cfg, conv, h_unit, eq23):
            problem, iv, paper = main
        else:
            try:
                tasks.check_task(robot, cfg.task)
            except ValueError as exc:
                skipped[f"readings: {conv} DH"] = (f"the arm read in the {conv} DH convention "
                                                  f"cannot do this task: {exc}")
                continue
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
            # check_limits off: a path that breaks a limit is measured and counted above.
            mc = {k: rel.measure_path(robot, model, p.q, [r.threshold_m], runs=r.runs,
                                      key=r.seed, sampling=sampling, check_limits=False)
                  for k, p in paths.items()}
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


class Estimate(NamedTuple):
    """A probability and its two-sided interval (Clopper-Pearson at the configured
    confidence)."""

    value: float
    ci_low: float
    ci_high: float


class Candidate(NamedTuple):
    """One planned schedule: its weights (s,) or (s, n), path, total Z, the margins of every
    constraint along the path (`planning.path_margins`: {constraint: (s,) or (s, n)}, below 0
    a violation), its violations (`planning.violations` of those margins) and the per-joint
    error std along the path (s+1, n) rad (eq. 22)."""

    name: str
    schedule: np.ndarray
    path: planning.PlannedPath
    total_z: float
    violations: list
    margins: dict
    joint_std: np.ndarray


class Curve(NamedTuple):
    """Reliability against threshold on the main draws: names (C,) of the schedules in row
    order; thresholds (T,) m; reliability, ci_low, ci_high (C, T), the intervals at the
    configured confidence."""

    names: tuple
    thresholds: np.ndarray
    reliability: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray

    def at(self, name: str, threshold_m: float) -> Estimate:
        """The row ``name`` at a threshold of the grid (exactly)."""
        i = int(np.searchsorted(self.thresholds, threshold_m))
        if i == self.thresholds.size or self.thresholds[i] != threshold_m:
            raise ValueError(f"threshold_m: {threshold_m!r} is not on the curve's grid")
        j = self.names.index(name)
        return Estimate(float(self.reliability[j, i]), float(self.ci_low[j, i]),
                        float(self.ci_high[j, i]))


class FailureCurve(NamedTuple):
    """Failure probability against threshold (`rare_events.failure_probability`, each
    estimate's own method and interval): names (S,) of the schedules in row order; thresholds
    (T,) m; estimates, S rows of T `rare_events.FailureEstimate`s."""

    names: tuple
    thresholds: np.ndarray
    estimates: tuple

    def column(self, field: str) -> np.ndarray:
        """(S, T) array of one field of the estimates (``"p_f"``, ``"ci_low"``, ...)."""
        return np.array([[getattr(e, field) for e in row] for row in self.estimates],
                        dtype=np.float64)


class PaperReading(NamedTuple):
    """One reading of the paper's procedure (`PAPER_READINGS`): its result, the fitted w(t) and
    the raw per-cycle argmin as `Candidate`s, and both measured on the main draws at
    [threshold, matched] (`reliability.MonteCarloResult`)."""

    result: optimize.PaperProcedureResult
    fitted: Candidate
    raw: Candidate
    fitted_mc: rel.MonteCarloResult
    raw_mc: rel.MonteCarloResult


class TrackingOptimumStage(NamedTuple):
    """The tracking optimum (`tracking_optimum.TrackingOptimum`), its per-joint error std along
    the path (s+1, n) rad, and its Monte Carlo on the main draws at [threshold, matched]."""

    result: tracking_optimum.TrackingOptimum
    joint_std: np.ndarray
    mc: rel.MonteCarloResult


class ReliabilityObjectiveStage(NamedTuple):
    """The schedule optimised for reliability itself (`soft_reliability.ReliabilityOptimum`) and
    its Monte Carlo on the main draws at [threshold, matched]."""

    result: soft_reliability.ReliabilityOptimum
    mc: rel.MonteCarloResult


class PointToPointStage(NamedTuple):
    """The free point-to-point path (`free_path.PointToPointResult`) and its Monte Carlo on the
    main draws at [threshold, matched]."""

    result: free_path.PointToPointResult
    mc: rel.MonteCarloResult


class Explanations(NamedTuple):
    """Along the w = 0 path: which joint drives the error (`explain.Contributions`) and which to
    calibrate first at the matched threshold (`explain.Sensitivity`)."""

    contributions: explain.Contributions
    sensitivity: explain.Sensitivity


class Confirmation(NamedTuple):
    """One schedule against the w = 0 path at the matched threshold: ``main``, the exact McNemar
    test on the main Monte Carlo's draws; ``fresh``, the same schedule on `fresh_runs` fresh
    draws (a `reliability.MonteCarloResult` at [threshold, matched]) and its McNemar test
    against the w = 0 path on those draws (None when fresh_runs = 0); ``verdict``: "better",
    "worse" or "no difference" — from the fresh test at the 5 % level when there is one (a
    difference the confirmation does not support is reported as no difference), else from the
    main one — or "infeasible" for a path that breaks a limit, whatever its tests say."""

    main: rel.PairedComparison
    fresh: rel.MonteCarloResult | None
    fresh_test: rel.PairedComparison | None
    verdict: str


@dataclasses.dataclass(frozen=True)
class Record:
    """Everything one run produced, built once from the stages' results (frozen).

    config; problem (`optimize.Problem`); interval (`planning.FeasibleInterval`, every
    constraint of eq. 4-8; a side with no infeasible weight up to the search's cap ``w_max``
    ends at the cap: `interval_capped`) and tracking_interval (the tracking constraint alone,
    for comparison); sweep (`optimize.Sweep`, the constant-w paths every reading of the paper's
    procedure starts from); candidates {name: `Candidate`} in `CANDIDATES` order (``baseline``
    is the w = 0 planned path); paper (`optimize.PaperProcedureResult` of the candidate's
    reading); paper_readings {reading: `PaperReading`} for every `PAPER_READINGS`; descent
    (`optimize.GradientResult`); monte_carlo {candidate: `reliability.MonteCarloResult`} at the
    threshold, common draws; matched (`reliability.MatchedThreshold`); curve (`Curve` of the
    candidates, the threshold and the matched threshold on its grid); at_matched {candidate:
    `Estimate`} (the curve at the matched threshold); optimum (`TrackingOptimumStage`, None
    when skipped); reliability_objective, point_to_point, explain and beyond_curve (every
    schedule's `Curve` on common draws) when the stages beyond the paper ran, else None;
    confirmations {name: `Confirmation`} for every candidate, reading and path beyond the
    paper; failure {name: `rare_events.FailureEstimate`} at the threshold; failure_curve
    (`FailureCurve` of the candidates and the tracking optimum from `FAILURE_CURVE_FRACTIONS`
    of the threshold); readings (rows of `readings_table`, None when disabled); skipped
    {stage: why}; timings_s {stage: seconds}; compile_s {stage: {"trace", "lower", "compile":
    seconds}}, the part of each stage's time spent tracing, lowering and compiling programs
    (XLA's backend compile is the one a warm persistent cache removes); feasible: whether the
    w = 0 planned path meets every constraint (False only under ``run(...,
    allow_infeasible=True)``), infeasibility: its first violation in words (`first_violation`),
    else None.
    """

    config: Config
    problem: optimize.Problem
    interval: planning.FeasibleInterval
    tracking_interval: planning.FeasibleInterval
    sweep: optimize.Sweep
    candidates: dict
    paper: optimize.PaperProcedureResult
    paper_readings: dict
    descent: optimize.GradientResult
    monte_carlo: dict
    matched: rel.MatchedThreshold
    curve: Curve
    at_matched: dict
    optimum: TrackingOptimumStage | None
    reliability_objective: ReliabilityObjectiveStage | None
    point_to_point: PointToPointStage | None
    explain: Explanations | None
    beyond_curve: Curve | None
    confirmations: dict
    failure: dict
    failure_curve: FailureCurve
    readings: list | None
    skipped: dict
    timings_s: dict
    compile_s: dict
    feasible: bool = True
    infeasibility: str | None = None

    @property
    def interval_capped(self) -> tuple[bool, bool]:
        """Whether each side of ``interval`` is the search's cap (no constraint found there)."""
        cap = INTERVAL_SEARCH_CAP
        return (self.interval.low <= -cap, self.interval.high >= cap)

    def paths(self) -> dict:
        """{name: (s+1, n) joint path} of every schedule and path the record compares."""
        return _paths(self.candidates, self.paper_readings, self.optimum,
                      self.reliability_objective, self.point_to_point)


# The readings of the paper's procedure reported side by side (docs/paper_reading.md §8): the
# offline argmin as printed and the causal argmin, both over the interval that meets every
# constraint in the configured h_unit; and the paper's own interval +-3e-5 with theta in degrees
# inside h, offline.
PAPER_READINGS = ("offline", "causal", "paper_interval_deg")

# `planning.feasible_interval`'s search cap on |w|: a side that reaches it is not a constraint.
INTERVAL_SEARCH_CAP = 1.0

# The failure-probability curve's thresholds as fractions of the configured threshold (at the
# paper's 0.03 m: 5 to 50 mm); the threshold itself is one of them, so its estimate is the
# failure stage's.
FAILURE_CURVE_FRACTIONS = (1 / 6, 1 / 3, 2 / 3, 1.0, 5 / 3)


# --------------------------------------------------------------------------- feasibility


class InfeasiblePath(ValueError):
    """The planned w = 0 path breaks a limit of the arm or the task (`first_violation` says
    which, where and by how much): the run stops before any Monte Carlo unless
    ``run(..., allow_infeasible=True)``."""


# What each constraint of `planning.CONSTRAINTS` is called in a message.
CONSTRAINT_NAMES = {"angle": "joint range", "velocity": "speed limit", "torque": "torque limit",
                    "acceleration": "acceleration limit", "tracking": "tracking tolerance"}


def first_violation(robot: Arm, task, path: planning.PlannedPath) -> str | None:
    """The earliest violated constraint of a planned path in words (cycle, time, joint, value,
    limit), or None when the path meets every constraint (`planning.path_margins`)."""
    margins = {k: np.asarray(v) for k, v in planning.path_margins(robot, task, path).items()}
    found = []  # (cycle, order, constraint, joint or None, row)
    for order, (name, m) in enumerate(margins.items()):
        cols = [(None, m)] if m.ndim == 1 else [(j, m[:, j]) for j in range(m.shape[1])]
        for j, col in cols:
            bad = np.nonzero(~(col >= 0) & ~np.isposinf(col))[0]
            if bad.size:
                row = int(bad[0])
                # The speed and torque rows are the cycles 1..s; angle and tracking rows 0..s.
                cycle = row + 1 if m.shape[0] == task.cycles else row
                found.append((cycle, order, name, j, row))
    if not found:
        return None
    cycle, _, name, j, row = min(found)
    where = f"at cycle {cycle} (t = {cycle * task.dt_s:g} s)"
    if name == "tracking":
        err, tol = float(np.asarray(path.tracking_error)[row]), task.tracking_tolerance_m
        what = f"the tracking error is {err * 1e3:.4g} mm, tolerance {tol * 1e3:.4g} mm"
    else:
        # A prismatic joint's variable is in m (its torque a force in N; `Arm.joint_unit`).
        base = robot.joint_unit(j) if hasattr(robot, "joint_unit") else "rad"
        value, unit, limit = {
            "angle": lambda: (np.asarray(path.q)[row, j], base,
                              robot.q_min[j] if np.asarray(path.q)[row, j] < robot.q_min[j]
                              else robot.q_max[j]),
            "velocity": lambda: (np.asarray(path.qd)[row, j], f"{base}/s", robot.qd_max[j]),
            "acceleration": lambda: (np.asarray(path.qdd)[row, j], f"{base}/s^2",
                                     robot.qdd_max[j]),
            "torque": lambda: (np.asarray(path.tau)[row, j], "N m" if base == "rad" else "N",
                               robot.tau_rated[j]),
        }[name]()
        value, limit = float(value), float(limit)
        deg = (f" ({math.degrees(value):.4g} deg)" if unit == "rad" else
               f" ({math.degrees(value):.4g} deg/s)" if unit == "rad/s" else "")
        lim_deg = (f" ({math.degrees(limit):.4g} deg)" if unit == "rad" else
                   f" ({math.degrees(abs(limit)):.4g} deg/s)" if unit == "rad/s" else "")
        sign = "" if name == "angle" else "+-"
        what = (f"{joint_label(robot, j)} "
                f"{('angle' if base == 'rad' else 'position') if name == 'angle' else name} = "
                f"{value:.4g} {unit}{deg}, limit {sign}{abs(limit) if sign else limit:.4g} "
                f"{unit}{lim_deg}")
    more = len(found) - 1
    return (f"{CONSTRAINT_NAMES[name]} broken {where}: {what}"
            + (f"; {more} other joint or constraint broken too" if more == 1 else
               f"; {more} other joints or constraints broken too" if more else ""))


def joint_label(robot: Arm, j: int) -> str:
    """Joint ``j`` (0-based) by the arm's own name (a URDF chain's), else ``joint j+1``."""
    names = getattr(robot, "joint_names", None)
    return str(names[j]) if names is not None and len(names) == robot.n else f"joint {j + 1}"


# --------------------------------------------------------------------------- the stages


class _Stages:
    """Stage timing and progress: ``with stages("name"):`` times a stage and reports its start
    through the progress protocol, with the time left once a stage has finished (`left_s`);
    ``stages.sub("name")`` is a progress callable for a loop inside it; ``stages.done()``
    reports the total."""

    def __init__(self, names, progress: Progress | None):
        _count_compile_seconds()
        self.names, self.progress, self.timings, self.compile = list(names), progress, {}, {}
        self.t0 = time.perf_counter()

    def __call__(self, name):
        return _Stage(self, name)

    def left_s(self, name) -> float | None:
        """Estimated seconds left when stage ``name`` starts (None before any stage ended).

        A stage's time is its compiling (tracing, lowering, XLA) and its running, and the two
        scale differently: compiling with the state of the compilation cache (a warm cache
        makes it near zero), running with the problem's sizes. Each part of the stages left is
        the reference run's (`STAGE_COMPILE_S`, `STAGE_RUN_S`) scaled by what the stages done
        took against what they took there."""
        done = [n for n in self.names if n in self.timings]
        if not done:
            return None
        left = self.names[self.names.index(name):]
        compiled = sum(sum(self.compile[n].values()) for n in done)
        ran = max(sum(self.timings[n] for n in done) - compiled, 0.0)
        # Each ratio starts from 1 with ESTIMATE_PRIOR_S seconds of weight, so that the first
        # short stage (the problem's 0.1 s of running) does not set it alone.
        k_c = (compiled + ESTIMATE_PRIOR_S) / (
            sum(STAGE_COMPILE_S.get(n, 1.0) for n in done) + ESTIMATE_PRIOR_S)
        k_r = (ran + ESTIMATE_PRIOR_S) / (
            sum(STAGE_RUN_S.get(n, 1.0) for n in done) + ESTIMATE_PRIOR_S)
        return sum(k_c * STAGE_COMPILE_S.get(n, 1.0) + k_r * STAGE_RUN_S.get(n, 1.0)
                   for n in left)

    def sub(self, name) -> Progress | None:
        if self.progress is None:
            return None
        return lambda done, total, note: self.progress(
            self.names.index(name), len(self.names), f"{name}: {done}/{total} {note}")

    def done(self) -> None:
        if self.progress is not None:
            self.progress(len(self.names), len(self.names),
                          f"done in {time.perf_counter() - self.t0:.1f} s")


class _Stage:
    def __init__(self, stages, name):
        self.stages, self.name = stages, name

    def __enter__(self):
        s = self.stages
        if s.progress is not None:
            left = s.left_s(self.name)
            note = self.name if left is None else f"{self.name} (about {left:.0f} s left)"
            s.progress(s.names.index(self.name), len(s.names), note)
        self.t0, self.c0 = time.perf_counter(), dict(_COMPILE_S)
        return self

    def __exit__(self, *exc):
        self.stages.timings[self.name] = time.perf_counter() - self.t0
        self.stages.compile[self.name] = {k: _COMPILE_S[k] - self.c0[k] for k in _COMPILE_S}
        return False


class TextProgress:
    """A progress printer for `run` from Python (``progress="text"``): one line per stage on
    ``stream`` (stderr by default) with the elapsed time and the estimate of what is left, and
    the total at the end; the steps of the loops inside a stage print nothing."""

    def __init__(self, stream=None):
        self.stream, self.t0, self.last = stream, time.perf_counter(), None

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if done == self.last:
            return  # a step of a loop inside the stage already printed
        self.last = done
        import sys

        stream = sys.stderr if self.stream is None else self.stream
        head = "" if done >= total else f"[{done + 1}/{total}] "  # the last call: the total
        stream.write(f"{head}{note}  ({time.perf_counter() - self.t0:.1f} s)\n")
        stream.flush()


# Seconds this process has spent turning Python into programs, from JAX's own monitoring events:
# "trace" (to a jaxpr), "lower" (to MLIR) and "compile" (XLA's backend). Read by `_Stage` for
# the compile time of each stage (`Record.compile_s`); a persistent-cache hit counts as no
# compile. Only seconds after the first `_Stages` (that is, the first `run`) are counted.
_COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
                   "/jax/core/compile/backend_compile_duration": "compile"}
_COMPILE_S = dict.fromkeys(_COMPILE_EVENTS.values(), 0.0)


def _on_duration(event: str, duration_secs: float, **_) -> None:
    kind = _COMPILE_EVENTS.get(event)
    if kind is not None:
        _COMPILE_S[kind] += duration_secs


@functools.cache
def _count_compile_seconds() -> None:
    """Register `_on_duration` with JAX's monitoring, once per process (the cache makes later
    calls no-ops). Called when a run starts, not at import: importing the library must not add
    a listener to every program a user's own code compiles."""
    jax.monitoring.register_event_duration_secs_listener(_on_duration)


STAGES = ("problem", "feasible_interval", "paper_procedure", "gradient", "monte_carlo",
          "tracking_optimum", "reliability_objective", "point_to_point", "explain",
          "confirmation", "failure_probability", "readings")

# Each stage's seconds in the reference run of the paper preset (docs/results/summary.json:
# compile_s summed over tracing, lowering and compiling, and the rest of timings_s), rounded:
# the shapes of a run for the estimate of the time left (`_Stages.left_s`).
STAGE_COMPILE_S = {"problem": 6.5, "feasible_interval": 6.4, "paper_procedure": 14.5,
                   "gradient": 8.7, "monte_carlo": 3.0, "tracking_optimum": 4.3,
                   "reliability_objective": 13.1, "point_to_point": 37.0, "explain": 4.0,
                   "confirmation": 1.7, "failure_probability": 9.4, "readings": 27.4}
STAGE_RUN_S = {"problem": 0.1, "feasible_interval": 0.9, "paper_procedure": 2.9,
               "gradient": 6.2, "monte_carlo": 0.6, "tracking_optimum": 6.6,
               "reliability_objective": 4.2, "point_to_point": 23.8, "explain": 0.05,
               "confirmation": 7.8, "failure_probability": 4.6, "readings": 20.2}
ESTIMATE_PRIOR_S = 5.0


BEYOND_STAGES = ("reliability_objective", "point_to_point", "explain")


def _candidate(problem, name, schedule, ev) -> Candidate:
    margins = {k: np.asarray(v) for k, v in
               planning.path_margins(problem.robot, problem.task, ev.path).items()}
    return Candidate(name, np.asarray(schedule), ev.path, float(ev.total_z),
                     planning.violations(margins), margins,
                     np.asarray(joint_errors.joint_std_along(problem.error_model, ev.path.q)))


def _paper_readings(cfg: Config, problem, interval, sweep) -> dict:
    """Every reading of `PAPER_READINGS`: {reading: (result, fitted, raw)}; the readings over
    the configured interval share ``sweep``."""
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
                                           n_sweep=o.n_sweep, sweep=sweep)
        out[name] = (res, _candidate(prob, name, res.schedule, res.evaluation),
                     _candidate(prob, f"{name}_raw", res.w_star, res.raw))
    return out


def _verdict(test: rel.PairedComparison, level: float = 0.05) -> str:
    if test.p_value >= level:
        return "no difference"
    return "better" if test.only_a > test.only_b else "worse"


def _progress(progress) -> Progress | None:
    if progress is None or callable(progress):
        return progress
    if progress == "text":
        return TextProgress()
    raise ValueError(f"progress: must be None, \"text\" or a callable progress(done, total, "
                     f"note), got {progress!r}")


def run(config: Config, *, progress: Progress | str | None = None,
        allow_infeasible: bool = False) -> Record:
    """Run the experiment (module docstring) and return its `Record`.

    progress: None (the default: nothing is printed), ``"text"`` (`TextProgress`: one line per
    stage on stderr, with the time left once a stage has finished and the total at the end), or
    a callable ``progress(stage index, number of stages, note)`` called at each stage's start
    and each step of the loops inside (see `mrel_jax._types.Progress`).
    allow_infeasible: a w = 0 planned path that breaks a limit (the joint range, the speed or
    torque limit, the tracking tolerance) raises `InfeasiblePath` after the first stage, before
    any Monte Carlo, naming the first violation (`first_violation`); True runs it anyway and
    the record says so (``Record.feasible`` False, ``Record.infeasibility`` the reason).
    """
    boolean("allow_infeasible", allow_infeasible)
    cfg, r, o = config, config.reliability, config.optimizer
    progress = _progress(progress)
    skipped = {}
    if not cfg.beyond.enabled:
        skipped.update(dict.fromkeys(BEYOND_STAGES, "beyond.enabled = false"))
    if not cfg.readings.enabled:
        skipped["readings"] = "readings.enabled = false"
    if cfg.robot.n - TASK_DIMENSION != 1:
        # The tracking optimum's DP walks a one-dimensional self-motion manifold.
        skipped["tracking_optimum"] = (
            f"needs exactly one redundant joint ({TASK_DIMENSION + 1} joints for the task's "
            f"{TASK_DIMENSION} coordinates); {cfg.robot.name} has {cfg.robot.n}")
    names = [n for n in STAGES if n not in skipped]
    st = _Stages(names, progress)

    with st("problem"):
        problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=o.mode,
                                        reduction=o.reduction, h_unit=o.h_unit)
        base = optimize.evaluate(problem, 0.0)
        # Feasibility first: a path the arm cannot follow gets no reliability unless asked.
        infeasibility = first_violation(cfg.robot, cfg.task, base.path)
        if infeasibility is not None and not allow_infeasible:
            raise InfeasiblePath(f"task: the planned path (w = 0) cannot be followed: "
                                 f"{infeasibility}")
    with st("feasible_interval"):
        # Eq. 13: every constraint of eq. 4-8; the tracking-only interval is reported beside it.
        interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                              theta_tilde=problem.theta_tilde,
                                              w_max=INTERVAL_SEARCH_CAP)
        tracking_interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                                       theta_tilde=problem.theta_tilde,
                                                       constraints=("tracking",),
                                                       w_max=INTERVAL_SEARCH_CAP)
    with st("paper_procedure"):
        # One sweep of constant weights over the interval, shared by both readings over it.
        sweep = optimize.constant_sweep(problem, (interval.low, interval.high), o.n_sweep)
        procedures = _paper_readings(cfg, problem, interval, sweep)
        paper, paper_candidate, _ = procedures[o.paper_variant]
    with st("gradient"):
        # Start from the better (lower total Z, feasible) of the fitted schedule and the best
        # feasible constant w of the sweep, so the result is never worse than either.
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
    # differences between schedules are not sampling noise. The limits are not checked here: a
    # path that breaks one is measured and marked (feasibility first, `_broken_limits`).
    def measure(q_path, thresholds, runs=r.runs, key=r.seed):
        return rel.measure_path(cfg.robot, cfg.error_model, q_path, np.asarray(thresholds),
                                runs=runs, key=key, sampling=r.sampling,
                                confidence=r.confidence, check_limits=False)

    with st("monte_carlo"):
        mc = {c: measure(candidates[c].path.q, [r.threshold_m]) for c in CANDIDATES}
        maxima = np.stack([np.asarray(mc[c].max_error) for c in CANDIDATES])
        matched = rel.matched_threshold(maxima[0], r.matched_reliability)
        curve = _curve(CANDIDATES, maxima, r, extra=[r.threshold_m, matched.threshold_m])
        at_matched = {c: curve.at(c, matched.threshold_m) for c in CANDIDATES}
        thresholds = [r.threshold_m, matched.threshold_m]
        paper_readings = {
            name: PaperReading(res, fitted, raw, measure(fitted.path.q, thresholds),
                               measure(raw.path.q, thresholds))
            for name, (res, fitted, raw) in procedures.items()}
    optimum = None
    if "tracking_optimum" in names:
        with st("tracking_optimum"):
            # The global optimum of white-noise tracking at the matched threshold (exact for
            # white errors; for the other samplings a heuristic path, measured like the rest).
            try:
                opt = tracking_optimum.tracking_optimum(cfg.robot, cfg.task, cfg.error_model,
                                                        matched.threshold_m)
            except tracking_optimum.NoFeasiblePath as exc:
                # A property of the task found only on the grid (the task asks for more speed
                # than the joints have): the stage is skipped with the reason, the rest runs.
                skipped["tracking_optimum"] = str(exc).removeprefix("tracking_optimum: ")
            else:
                optimum = TrackingOptimumStage(
                    opt, np.asarray(joint_errors.joint_std_along(cfg.error_model, opt.q)),
                    measure(opt.q, thresholds))
    beyond = (None, None, None, None)
    if cfg.beyond.enabled:
        beyond = _beyond(cfg, problem, interval, matched, candidates, mc, st, measure)
    ro, pp, explanations, beyond_curve = beyond
    paths = _paths(candidates, paper_readings, optimum, ro, pp)
    with st("confirmation"):
        main_maxima = {c: mc[c].max_error for c in CANDIDATES}
        for name, v in paper_readings.items():
            main_maxima[f"{name}/fitted"] = v.fitted_mc.max_error
            main_maxima[f"{name}/raw"] = v.raw_mc.max_error
        for name, stage in (("tracking_optimum", optimum), ("reliability_objective", ro),
                            ("point_to_point", pp)):
            if stage is not None:
                main_maxima[name] = stage.mc.max_error
        confirmations = _confirm(r, matched, paths, main_maxima, measure,
                                 _broken_limits(cfg, candidates, paper_readings, optimum, ro,
                                                paths))
    with st("failure_probability"):
        # At the paper's threshold every schedule "never fails" in plain Monte Carlo: the
        # rare-event estimate (rare_events) says how rarely, with an interval and a method;
        # the curve over thresholds for the candidates and the tracking optimum.
        failure = {name: _failure(cfg, q, r.threshold_m) for name, q in paths.items()}
        if all(f.method == "negligible" for f in failure.values()):
            # R is 1 to double precision on every path: each estimate is its bound, no search.
            skipped["failure_probability: search"] = (
                f"every path's failure probability at {r.threshold_m:g} m is below the "
                f"smallest normal double ({rare_events.NEGLIGIBLE_BELOW:.3g}) by the "
                f"Gaussian-ball bound, so no rare-event search ran")
        failure_curve = _failure_curve(cfg, paths, failure)
    readings = None
    if cfg.readings.enabled:
        with st("readings"):
            readings = readings_table(cfg, max_steps=cfg.readings.max_steps,
                                      progress=st.sub("readings"),
                                      main=MainCombination(problem, interval, paper),
                                      skipped=skipped)
    st.done()
    return Record(cfg, problem, interval, tracking_interval, sweep, candidates, paper,
                  paper_readings, descent, mc, matched, curve, at_matched, optimum, ro, pp,
                  explanations, beyond_curve, confirmations, failure, failure_curve, readings,
                  skipped, st.timings, st.compile, feasible=infeasibility is None,
                  infeasibility=infeasibility)


def _curve(names, maxima, r: ReliabilitySettings, extra=()) -> Curve:
    """The reliability curve of per-run maxima (C, runs) on the configured grid, ``extra``
    thresholds merged in, intervals at the configured confidence."""
    grid = rel.curve_thresholds(maxima, r.curve_points, r.curve_min_m, r.curve_max_m)
    grid = np.unique(np.concatenate([grid, np.asarray(extra, dtype=np.float64)]))
    return Curve(tuple(names), grid, *(np.asarray(x) for x in
                                      rel.reliability_curve(maxima, grid, r.confidence)))


def _failure(cfg: Config, q, threshold_m):
    rows = np.asarray(q)[1:]
    std = joint_errors.joint_std_along(cfg.error_model, rows)
    return rare_events.failure_probability(cfg.robot, rows, std, threshold_m,
                                           sampling=cfg.reliability.sampling,
                                           key=cfg.reliability.seed + 2,
                                           confidence=cfg.reliability.confidence)


def _failure_curve(cfg: Config, paths: dict, at_threshold: dict) -> FailureCurve:
    thr = cfg.reliability.threshold_m
    grid = np.array([f * thr for f in FAILURE_CURVE_FRACTIONS])
    names = tuple(n for n in (*CANDIDATES, "tracking_optimum") if n in paths)
    rows = tuple(tuple(at_threshold[n] if f == 1.0 else _failure(cfg, paths[n], l)
                       for f, l in zip(FAILURE_CURVE_FRACTIONS, grid)) for n in names)
    return FailureCurve(names, grid, rows)


def _paths(candidates, paper_readings, optimum, ro, pp) -> dict:
    """{name: (s+1, n) joint path} of every schedule and path the run compares
    (`Record.paths`)."""
    paths = {c: candidates[c].path.q for c in CANDIDATES}
    for name, v in paper_readings.items():
        paths[f"{name}/fitted"] = v.fitted.path.q
        paths[f"{name}/raw"] = v.raw.path.q
    if optimum is not None:
        paths["tracking_optimum"] = optimum.result.q
    if ro is not None:
        paths["reliability_objective"] = ro.result.path.q
    if pp is not None:
        paths["point_to_point"] = pp.result.q
    return paths


def _broken_limits(cfg: Config, candidates, paper_readings, optimum, ro, paths) -> dict:
    """{name: whether the path breaks a limit} for every path the run compares: the joint
    range, speed and torque of its joint motion (`planning.constraint_margins`), and for the
    planned schedules the tracking tolerance too; the tracking optimum's own check beside."""
    tracked = {c: candidates[c] for c in CANDIDATES}
    for name, v in paper_readings.items():
        tracked[f"{name}/fitted"], tracked[f"{name}/raw"] = v.fitted, v.raw
    out = {}
    for name, q in paths.items():
        motion = planning.motion(cfg.robot, jax.numpy.asarray(q), cfg.task.dt_s)
        broken = bool(planning.violations(planning.constraint_margins(cfg.robot, motion)))
        if name in tracked:
            broken = broken or bool(tracked[name].violations)
        if name == "reliability_objective":
            broken = broken or bool(planning.constraint_report(cfg.robot, cfg.task,
                                                               ro.result.path))
        if name == "tracking_optimum":
            broken = broken or not optimum.result.feasible
        out[name] = broken
    return out


def _confirm(r: ReliabilitySettings, matched, paths: dict, main_maxima: dict, measure,
             broken: dict) -> dict:
    """Every path against the w = 0 path: McNemar on the main draws and on fresh ones. A path
    that breaks a limit (``broken``) is never called better: its verdict is "infeasible",
    whatever the test says (the tests are kept)."""
    mt = matched.threshold_m
    base_main = main_maxima["baseline"]
    # Fresh draws: a key no other stage uses (the main runs use key(seed), training seed + 1).
    fresh_key = jax.random.fold_in(jax.random.key(r.seed), 0x5EED)
    fresh = {}
    if r.fresh_runs:
        fresh = {name: measure(q, [r.threshold_m, mt], runs=r.fresh_runs, key=fresh_key)
                 for name, q in paths.items()}
    out = {}
    for name in paths:
        main = rel.mcnemar(main_maxima[name], base_main, mt)
        f = fresh.get(name)
        test = None if f is None else rel.mcnemar(f.max_error, fresh["baseline"].max_error, mt)
        verdict = ("-" if name == "baseline" else "infeasible" if broken[name]
                   else _verdict(test if test is not None else main))
        out[name] = Confirmation(main, f, test, verdict)
    return out


def _beyond(cfg: Config, problem, interval, matched, candidates, mc, st: _Stages, measure):
    """The schedule optimised for reliability itself, the free point-to-point path, the
    explanations, and every schedule's reliability curve on the main draws. Both optimisers
    train on their own draws (seed + 1) at the matched threshold and are measured on the main
    Monte Carlo's draws (common with the candidates, never seen in training)."""
    r, b = cfg.reliability, cfg.beyond
    mt = matched.threshold_m
    thresholds = [r.threshold_m, mt]
    width = b.width_fraction * mt
    with st("reliability_objective"):
        ro = soft_reliability.optimize_schedule_reliability(
            problem, mt, runs=b.train_runs, fresh_runs=0, width_m=width, sampling=r.sampling,
            per_joint=cfg.optimizer.per_joint, max_steps=b.max_steps,
            interval=(interval.low, interval.high), seed=r.seed + 1,
            progress=st.sub("reliability_objective"))
        ro = ReliabilityObjectiveStage(ro, measure(ro.path.q, thresholds))
    with st("point_to_point"):
        pp = free_path.optimize_point_to_point(
            problem, mt, basis=b.basis, runs=b.train_runs, fresh_runs=0, width_m=width,
            sampling=r.sampling, max_steps=b.max_steps, seed=r.seed + 1,
            bound=r.sampling == "white", rest_ramp_s=b.rest_ramp_s or None,
            progress=st.sub("point_to_point"))
        pp = PointToPointStage(pp, measure(pp.q, thresholds))
    with st("explain"):
        q = candidates["baseline"].path.q[1:]
        std = joint_errors.joint_std_along(cfg.error_model, q)
        explanations = Explanations(explain.error_contributions(cfg.robot, q, std),
                                    explain.calibration_sensitivity(cfg.robot, q, std, mt))
    names = (*CANDIDATES, "reliability_objective", "point_to_point")
    maxima = np.stack([np.asarray(mc[c].max_error) for c in CANDIDATES]
                      + [np.asarray(ro.mc.max_error), np.asarray(pp.mc.max_error)])
    beyond_curve = Curve(names, *_beyond_grid_curve(maxima, r.confidence))
    return ro, pp, explanations, beyond_curve


def _beyond_grid_curve(maxima, confidence):
    """(grid, reliability, ci_low, ci_high) of per-run maxima (C, runs) on 200 thresholds from
    just below the smallest maximum (where the first curve leaves 0) to just past the 99.9 %
    quantile (where every curve has reached about 1)."""
    m = np.asarray(maxima, dtype=float)
    m = m[np.isfinite(m)]
    mn, top = float(m.min()), float(np.quantile(m, 0.999))
    span = top - mn if top > mn else max(abs(top), 1e-12)
    grid = np.linspace(max(mn - 0.03 * span, 0.0), top + 0.05 * span, 200)
    return (grid, *(np.asarray(x) for x in rel.reliability_curve(maxima, grid, confidence)))
