"""The report of a run: ``summary.json``, CSV tables and figures (paper Fig. 2-5 and checks).

A run's results are gathered in a *record*, a plain mapping from stage names to what the stage
produced (the keys `mrel_jax.cli.reproduce` fills are listed in `RECORD_KEYS`). Everything
written is derived from the record by pure functions held in three registries:

  `SECTIONS`  top-level keys of summary.json: ``Section(name, build, schema, needs)``;
  `TABLES`    CSV files: ``Table(filename, build, needs)``, ``build(record) -> (header, rows)``;
  `FIGURES`   PNG files: ``Figure(filename, draw, needs)``, ``draw(record, fig)`` onto a
              matplotlib ``Figure`` of `FIG_SIZE_IN` at `FIG_DPI` (800 x 500 pixels).

A later stage (issue 8: ``point_to_point``, ``reliability_objective``) puts its result into the
record under its own key and registers its section, tables and figures with ``needs=(key,)``:
they are built only when the record has that key, and summary.json is validated against the
schemas of the sections built. `write_report` writes each file atomically (a temporary file in
the same directory, then ``os.replace``), summary.json last, so an interrupted run leaves no
half-written file and a summary.json means the run finished.

Candidates are always, in this order, `CANDIDATES`: the w = 0 baseline, the paper's procedure
(sweep, per-cycle argmin, Gaussian fit) and gradient descent over the schedule.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import secrets
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from . import errors as errors_mod
from . import planning
from .optimize import cycle_times
from .reliability import max_error_density

CANDIDATES = ("baseline", "paper_procedure", "gradient")
LABELS = {"baseline": "baseline (w = 0)", "paper_procedure": "paper procedure (fit)",
          "gradient": "gradient descent"}
COLOURS = {"baseline": "black", "paper_procedure": "tab:orange", "gradient": "tab:blue"}

# What the paper reports (section 5.2-5.3), for comparison only: nothing is tuned to it.
PAPER_FEASIBLE_INTERVAL = (-3e-5, 3e-5)
PAPER_REPORTED = {"threshold_m": 0.03, "before": 0.3912, "after": 0.7377}

FIG_SIZE_IN = (8.0, 5.0)
FIG_DPI = 100  # -> 800 x 500 pixels

# The record's keys that the built-in sections, tables and figures read.
RECORD_KEYS = {
    "config": "config.RunConfig: the validated inputs",
    "optimisation": "optimize.OptimisationResult: interval, candidates, sweep, descent",
    "monte_carlo": "{candidate: reliability.MonteCarloResult} at the threshold, common draws",
    "curve": "Curve: reliability against threshold for every candidate",
    "matched": "MatchedThreshold: where the baseline has the paper's 39.12 %",
    "at_matched": "{candidate: (value, ci_low, ci_high)} at the matched threshold",
    "timings_s": "{stage: seconds}",
    "versions": "{package: version}",
    "compilation_cache": "the persistent XLA cache directory, or None",
    "reliability_objective": "{result: soft_reliability.ReliabilityOptimum, mc: MonteCarloResult "
                             "at [threshold, matched]} (issue 8)",
    "point_to_point": "{result: free_path.PointToPointResult, mc: MonteCarloResult at "
                      "[threshold, matched]} (issue 8)",
    "explain": "{contributions: explain.Contributions, sensitivity: explain.Sensitivity}",
}


# --------------------------------------------------------------------------- matched threshold


class MatchedThreshold(NamedTuple):
    """The threshold (m) at which the baseline's empirical reliability is ``successes / runs``,
    the achievable value nearest to ``target``."""

    threshold_m: float
    successes: int
    runs: int
    target: float

    @property
    def reliability(self) -> float:
        return self.successes / self.runs


def matched_threshold(max_error, target: float) -> MatchedThreshold:
    """The threshold where the empirical reliability of ``max_error`` (runs,) is nearest ``target``.

    Reliability at l is ``#{runs: max_error < l} / runs`` (eq. 1, strict). With the maxima
    sorted, ``m_(1) <= ... <= m_(N)``, any l in ``(m_(k), m_(k+1)]`` gives exactly k successes.
    We take ``k = round(target N)`` (the count nearest the target, so the reliability is within
    ``1 / (2N)`` of it) and l the midpoint ``(m_(k) + m_(k+1)) / 2`` of that gap: strictly inside,
    so the count does not hinge on rounding at an order statistic. At the ends (k = 0 or N) l is
    half the smallest maximum or 1.001 times the largest.
    """
    m = np.sort(np.asarray(max_error, dtype=np.float64).ravel())
    n = m.size
    if n < 1:
        raise ValueError("max_error: need at least one run")
    if not 0.0 < target < 1.0:
        raise ValueError(f"target: must be in (0, 1), got {target!r}")
    k = int(np.clip(np.round(target * n), 0, n))
    if k == 0:
        thr = 0.5 * m[0]
    elif k == n:
        thr = 1.001 * m[-1]
    else:
        thr = 0.5 * (m[k - 1] + m[k])
    # Ties (equal maxima) leave no gap: count what the threshold actually gives.
    k = int(np.sum(m < thr))
    return MatchedThreshold(float(thr), k, n, float(target))


class Curve(NamedTuple):
    """Reliability against threshold: thresholds (T,) m; reliability, ci_low, ci_high (C, T)
    for the C = 3 `CANDIDATES` in order."""

    thresholds: np.ndarray
    reliability: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray


def curve_thresholds(max_errors: Sequence, points: int, low: float | None = None,
                     high: float | None = None) -> np.ndarray:
    """(points,) thresholds in metres. Unless given, the range spans every candidate's maxima,
    from 0.9 of the smallest to 1.1 of the largest, so the whole rise from 0 to 1 is shown."""
    m = np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in max_errors])
    lo = 0.9 * float(m.min()) if low is None else float(low)
    hi = 1.1 * float(m.max()) if high is None else float(high)
    lo = max(lo, 1e-12)  # thresholds must be > 0
    if not hi > lo:
        hi = lo * 1.1 + 1e-12
    return np.linspace(lo, hi, points)


# --------------------------------------------------------------------------- schema


@dataclasses.dataclass(frozen=True)
class ArrayOf:
    """Schema: a list (any length, or exactly ``length``) whose items match ``items``."""

    items: Any
    length: int | None = None


@dataclasses.dataclass(frozen=True)
class MapOf:
    """Schema: an object with any keys whose values match ``values``."""

    values: Any


# Leaf types: "number" (int or float, finite), "integer", "string", "boolean", "object" (any
# mapping), "any". A dict is an object with exactly those keys; a list [a, b] a fixed pair.
VALUE_CI = {"value": "number", "ci": ["number", "number"]}
PER_CANDIDATE_NUMBER = {c: "number" for c in CANDIDATES}
PER_CANDIDATE_VALUE_CI = {c: VALUE_CI for c in CANDIDATES}
VIOLATION = {"constraint": "string", "joint": ("integer", None), "cycles": ArrayOf("integer"),
             "max_excess": "number", "unit": "string"}


class SchemaError(ValueError):
    """summary.json does not match the schema; the message gives the JSON path."""


def validate(value, schema, path: str = "summary") -> None:
    """Raise `SchemaError` (naming the path, ``summary.reliability.gradient.ci``) unless
    ``value`` matches ``schema`` (see the leaf types above; a tuple is a union)."""
    if isinstance(schema, tuple):
        errs = []
        for option in schema:
            try:
                validate(value, option, path)
                return
            except SchemaError as exc:
                errs.append(str(exc))
        raise SchemaError(" or ".join(errs))
    if schema is None:
        if value is not None:
            raise SchemaError(f"{path}: expected null, got {type(value).__name__}")
        return
    if isinstance(schema, str):
        ok = {
            "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(v),
            "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
            "string": lambda v: isinstance(v, str),
            "boolean": lambda v: isinstance(v, bool),
            "object": lambda v: isinstance(v, Mapping),
            "any": lambda v: True,
        }[schema](value)
        if not ok:
            raise SchemaError(f"{path}: expected {schema}, got {type(value).__name__} {value!r:.60}")
        return
    if isinstance(schema, ArrayOf):
        if not isinstance(value, list):
            raise SchemaError(f"{path}: expected a list, got {type(value).__name__}")
        if schema.length is not None and len(value) != schema.length:
            raise SchemaError(f"{path}: expected {schema.length} items, got {len(value)}")
        for i, v in enumerate(value):
            validate(v, schema.items, f"{path}[{i}]")
        return
    if isinstance(schema, list):
        if not isinstance(value, list) or len(value) != len(schema):
            raise SchemaError(f"{path}: expected a list of {len(schema)}, got {value!r:.60}")
        for i, (v, s) in enumerate(zip(value, schema)):
            validate(v, s, f"{path}[{i}]")
        return
    if isinstance(schema, MapOf):
        if not isinstance(value, Mapping):
            raise SchemaError(f"{path}: expected an object, got {type(value).__name__}")
        for k, v in value.items():
            validate(v, schema.values, f"{path}.{k}")
        return
    if isinstance(schema, Mapping):
        if not isinstance(value, Mapping):
            raise SchemaError(f"{path}: expected an object, got {type(value).__name__}")
        missing = [k for k in schema if k not in value]
        if missing:
            raise SchemaError(f"{path}.{missing[0]}: missing")
        extra = [k for k in value if k not in schema]
        if extra:
            raise SchemaError(f"{path}.{extra[0]}: not in the schema")
        for k, s in schema.items():
            validate(value[k], s, f"{path}.{k}")
        return
    raise TypeError(f"{path}: bad schema {schema!r}")


# --------------------------------------------------------------------------- registries


@dataclasses.dataclass(frozen=True)
class Section:
    """A top-level key of summary.json: ``build(record) -> value`` matching ``schema``, built
    when the record has every key in ``needs``."""

    name: str
    build: Callable[[Mapping], Any]
    schema: Any
    needs: tuple = ()


@dataclasses.dataclass(frozen=True)
class Table:
    """A CSV file: ``build(record) -> (header, rows)``."""

    filename: str
    build: Callable[[Mapping], tuple]
    needs: tuple = ()


@dataclasses.dataclass(frozen=True)
class Figure:
    """A PNG file: ``draw(record, fig)`` on a fresh `FIG_SIZE_IN` figure; sets its own title."""

    filename: str
    draw: Callable[[Mapping, Any], None]
    needs: tuple = ()


SECTIONS: list[Section] = []
TABLES: list[Table] = []
FIGURES: list[Figure] = []


def section(name: str, schema, needs: tuple = ()):
    """Decorator: register ``build(record)`` as summary.json's ``name`` (replacing one of that
    name, so a stage can refine a section)."""
    def register(fn):
        SECTIONS[:] = [s for s in SECTIONS if s.name != name]
        SECTIONS.append(Section(name, fn, schema, tuple(needs)))
        return fn
    return register


def table(filename: str, needs: tuple = ()):
    """Decorator: register ``build(record) -> (header, rows)`` as the CSV ``filename``."""
    def register(fn):
        TABLES[:] = [t for t in TABLES if t.filename != filename]
        TABLES.append(Table(filename, fn, tuple(needs)))
        return fn
    return register


def figure(filename: str, needs: tuple = ()):
    """Decorator: register ``draw(record, fig)`` as the PNG ``filename``."""
    def register(fn):
        FIGURES[:] = [f for f in FIGURES if f.filename != filename]
        FIGURES.append(Figure(filename, fn, tuple(needs)))
        return fn
    return register


def _applies(item, record) -> bool:
    return all(k in record for k in item.needs)


def schema_for(record: Mapping | None = None) -> dict:
    """The summary.json schema: top-level key -> schema, for the sections the record builds
    (every registered section when ``record`` is None)."""
    return {s.name: s.schema for s in SECTIONS if record is None or _applies(s, record)}


def build_summary(record: Mapping) -> dict:
    """summary.json as plain JSON data (non-finite floats become the strings "inf", "-inf",
    "nan": JSON has no such numbers), validated against `schema_for(record)`."""
    out = {s.name: _plain(s.build(record)) for s in SECTIONS if _applies(s, record)}
    validate(out, schema_for(record))
    return out


def _plain(x):
    """numpy / JAX values to JSON-ready Python."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, str) or x is None:
        return x
    if hasattr(x, "shape") and np.ndim(x) > 0:
        return [_plain(v) for v in np.asarray(x).tolist()]
    v = float(x)
    if math.isfinite(v):
        return v
    return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")


def _value_ci(value, low, high) -> dict:
    return {"value": float(value), "ci": [float(low), float(high)]}


# --------------------------------------------------------------------------- sections


_INPUTS_SCHEMA = {
    "source": "string",
    "robot": "object",
    "task": "object",
    "error_model": "object",
    "sampling": "string",
    "mode": "string",
    "reduction": "string",
    "h_unit": "string",
    "per_joint": "boolean",
    "n_sweep": "integer",
    "max_steps": "integer",
    "runs": "integer",
    "seed": "integer",
    "confidence": "number",
    "threshold_m": "number",
    "matched_reliability": "number",
    "units": MapOf("string"),
    "versions": MapOf("string"),
    "compilation_cache": ("string", None),
}

UNITS = {
    "length": "m (tracking and position errors, thresholds)",
    "angle": "rad, except keys ending _deg (degrees)",
    "time": "s",
    "w": "dimensionless per cycle: h = -w (theta - theta~) with theta in h_unit (eq. 20)",
    "Z": "dimensionless (indexes scaled by the baseline path's means, eq. 14-17)",
    "reliability": "probability in [0, 1]; ci is Clopper-Pearson at inputs.confidence",
    "error_model": "theta and std in degrees (eq. 23)",
}


@section("inputs", _INPUTS_SCHEMA, needs=("config",))
def _inputs(record):
    cfg = record["config"]
    rel, opt = cfg.reliability, cfg.optimiser
    return {
        "source": cfg.source,
        "robot": cfg.robot.to_dict(),
        "task": cfg.task.to_dict(),
        "error_model": cfg.error_model.to_dict(),
        "sampling": rel.sampling,
        "mode": opt.mode,
        "reduction": opt.reduction,
        "h_unit": opt.h_unit,
        "per_joint": opt.per_joint,
        "n_sweep": opt.n_sweep,
        "max_steps": opt.max_steps,
        "runs": rel.runs,
        "seed": rel.seed,
        "confidence": rel.confidence,
        "threshold_m": rel.threshold_m,
        "matched_reliability": rel.matched_reliability,
        "units": UNITS,
        "versions": dict(record.get("versions", {})),
        "compilation_cache": record.get("compilation_cache"),
    }


@section("feasible_interval", ["number", "number"], needs=("optimisation",))
def _feasible(record):
    iv = record["optimisation"].interval
    return [iv.low, iv.high]


@section("paper_feasible_interval", ["number", "number"])
def _paper_feasible(record):
    return list(PAPER_FEASIBLE_INTERVAL)


@section("feasible_interval_detail", {"threshold_m": "number", "baseline_max_tracking_error_m":
                                      "number", "evaluations": "integer"},
         needs=("optimisation",))
def _feasible_detail(record):
    iv = record["optimisation"].interval
    return {"threshold_m": iv.threshold_m, "baseline_max_tracking_error_m": iv.baseline_error_m,
            "evaluations": iv.evaluations}


@section("total_Z", PER_CANDIDATE_NUMBER, needs=("optimisation",))
def _total_z(record):
    res = record["optimisation"]
    return {c: getattr(res, c).total_z for c in CANDIDATES}


@section("max_tracking_error_m", PER_CANDIDATE_NUMBER, needs=("optimisation",))
def _max_tracking(record):
    res = record["optimisation"]
    return {c: float(np.max(np.asarray(getattr(res, c).path.tracking_error))) for c in CANDIDATES}


@section("gaussian_fit", {"a": ArrayOf("number"), "b": ArrayOf("number"), "c": ArrayOf("number"),
                          "rmse": "number"}, needs=("optimisation",))
def _gaussian_fit(record):
    fit = record["optimisation"].paper.fit
    return {"a": fit.a, "b": fit.b, "c": fit.c, "rmse": fit.rmse}


@section("gradient_descent", {"steps": "integer", "converged": "boolean", "feasible": "boolean",
                              "initial_total_Z": "number", "history_total_Z": ArrayOf("number"),
                              "history_penalty": ArrayOf("number")}, needs=("optimisation",))
def _gradient_descent(record):
    # The per-step history shows whether descent moved at all (its result is the best
    # *feasible* iterate, which may be its start).
    d = record["optimisation"].descent
    return {"steps": d.steps, "converged": d.converged, "feasible": d.feasible,
            "initial_total_Z": float(d.history["total_z"][0]),
            "history_total_Z": d.history["total_z"], "history_penalty": d.history["penalty"]}


@section("reliability", {"threshold_m": "number", **PER_CANDIDATE_VALUE_CI},
         needs=("config", "monte_carlo"))
def _reliability(record):
    out = {"threshold_m": record["config"].reliability.threshold_m}
    for c in CANDIDATES:
        r = record["monte_carlo"][c]
        out[c] = _value_ci(r.reliability[0], r.ci_low[0], r.ci_high[0])
    return out


@section("matched_threshold_m", "number", needs=("matched",))
def _matched(record):
    return record["matched"].threshold_m


@section("matched_method", "string", needs=("matched",))
def _matched_method(record):
    m = record["matched"]
    return (f"midpoint between order statistics {m.successes} and {m.successes + 1} (1-based) "
            f"of the baseline's {m.runs} per-run maximum errors: the baseline's empirical "
            f"reliability there is {m.successes}/{m.runs}, the count nearest "
            f"{m.target:g} x {m.runs}")


@section("reliability_at_matched", PER_CANDIDATE_VALUE_CI, needs=("at_matched",))
def _at_matched(record):
    return {c: _value_ci(*record["at_matched"][c]) for c in CANDIDATES}


@section("paper_reported", {"threshold_m": "number", "before": "number", "after": "number"})
def _paper_reported(record):
    return dict(PAPER_REPORTED)


@section("evaluations", {"feasible_interval": "integer", "paper_procedure": "integer",
                         "gradient": "integer"}, needs=("optimisation",))
def _evaluations(record):
    res = record["optimisation"]
    # Path evaluations of the objective: the sweep's constant weights plus the fitted replay;
    # gradient descent's value-and-gradient evaluations (each about 3-4 forward passes).
    return {"feasible_interval": res.interval.evaluations,
            "paper_procedure": res.paper.evaluations, "gradient": res.descent.evaluations}


@section("constraints", {c: ArrayOf(VIOLATION) for c in CANDIDATES}, needs=("optimisation",))
def _constraints(record):
    res = record["optimisation"]
    return {c: [v.as_dict() for v in getattr(res, c).violations] for c in CANDIDATES}


@section("timings_s", MapOf("number"), needs=("timings_s",))
def _timings(record):
    return dict(record["timings_s"])


# --------------------------------------------------------------------------- tables


def _schedule_columns(sched, name, n):
    w = np.asarray(sched, dtype=np.float64)
    if w.ndim == 1:
        return [f"w_{name}"], [w]
    return [f"w_{name}_j{j + 1}" for j in range(n)], [w[:, j] for j in range(w.shape[1])]


@table("schedule.csv", needs=("optimisation",))
def schedule_table(record):
    """One row per cycle: ``t_s`` (the end of the cycle, where its Z is measured and the fit is
    evaluated), then each candidate's weight for that cycle and the sweep's per-cycle argmin
    ``w_star``. A per-joint schedule has one column per joint (``w_gradient_j1``...)."""
    res = record["optimisation"]
    task, n = res.problem.task, res.problem.robot.n
    header, cols = ["t_s"], [cycle_times(task)]
    for c in CANDIDATES:
        h, v = _schedule_columns(getattr(res, c).schedule, c, n)
        header += h
        cols += v
    header.append("w_star")
    cols.append(np.asarray(res.paper.w_star))
    return header, np.stack(cols, axis=1).tolist()


@table("reliability.csv", needs=("curve",))
def reliability_table(record):
    """One row per threshold (m): the curve grid with the threshold and the matched threshold
    merged in; per candidate the reliability and its interval."""
    cur = record["curve"]
    header = ["threshold_m"]
    for c in CANDIDATES:
        header += [f"{c}_reliability", f"{c}_ci_low", f"{c}_ci_high"]
    cols = [cur.thresholds]
    for i in range(len(CANDIDATES)):
        cols += [cur.reliability[i], cur.ci_low[i], cur.ci_high[i]]
    return header, np.stack(cols, axis=1).tolist()


@table("max_error.csv", needs=("monte_carlo",))
def max_error_table(record):
    """One row per Monte Carlo run: its maximum position error over the path (m) for each
    candidate. Run r used the same draws for every candidate (common random numbers), so any
    threshold's reliability can be recomputed from this file."""
    mc = record["monte_carlo"]
    cols = [np.asarray(mc[c].max_error, dtype=np.float64) for c in CANDIDATES]
    header = ["run"] + [f"{c}_m" for c in CANDIDATES]
    rows = [[r] + [float(col[r]) for col in cols] for r in range(cols[0].size)]
    return header, rows


def csv_text(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([repr(float(x)) if isinstance(x, (float, np.floating)) else x for x in r])
    return buf.getvalue()


# --------------------------------------------------------------------------- figures


def _style(c, lw=1.2):
    """Line style per candidate: the baseline dashed and on top, so a candidate that equals it
    shows through the gaps instead of hiding it."""
    if c == "baseline":
        return dict(color=COLOURS[c], lw=lw, ls="--", label=LABELS[c], zorder=3)
    return dict(color=COLOURS[c], lw=lw, ls="-", label=LABELS[c], zorder=2)


def _candidate_paths(record):
    res = record["optimisation"]
    return {c: getattr(res, c).path for c in CANDIDATES}


@figure("fig2_objective_region.png", needs=("optimisation",))
def fig2_objective_region(record, fig):
    """Z per cycle over the feasible interval (Fig. 2): the band min..max over the constant-w
    sweep, its per-cycle minimum in red, and the baseline's and gradient schedule's Z."""
    res = record["optimisation"]
    t = cycle_times(res.problem.task)
    z = np.asarray(res.paper.z_grid)
    ax = fig.add_subplot()
    lo, hi = z.min(axis=0), z.max(axis=0)
    ax.fill_between(t, lo, hi, color="tab:gray", alpha=0.35, lw=0,
                    label=f"Z over the sweep, w in [{res.interval.low:.3g}, {res.interval.high:.3g}]"
                          f" ({len(res.paper.ws)} values)")
    ax.plot(t, _z_of(res, "baseline"), **_style("baseline", lw=1.0))
    ax.plot(t, _z_of(res, "gradient"), **_style("gradient", lw=1.0))
    ax.plot(t, lo, color="red", lw=1.4, label="per-cycle minimum over the sweep")
    ax.set_yscale("log")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("Z per cycle (dimensionless, log scale)")
    ax.set_title("Fig. 2: objective Z per cycle over the feasible interval of constant w")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")


def _z_of(res, name):
    ev = res.paper.evaluation if name == "paper_procedure" else (
        res.descent.evaluation if name == "gradient" else None)
    if ev is None:
        # The baseline's Z per cycle is the sweep's row at w = 0 (the sweep always includes it).
        i = int(np.argmin(np.abs(np.asarray(res.paper.ws))))
        return np.asarray(res.paper.z_grid)[i]
    return np.asarray(ev.z)


@figure("fig3_optimal_coefficient.png", needs=("optimisation",))
def fig3_optimal_coefficient(record, fig):
    """w* per cycle (the sweep's argmin, Fig. 3), the six-Gaussian fit (eq. 24) and the gradient
    schedule; below, the gradient schedule on its own scale (it is usually far smaller than the
    sweep's range, and flat on the top panel's)."""
    res = record["optimisation"]
    t = cycle_times(res.problem.task)
    ax, zoom = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    ax.plot(t, res.paper.w_star, ".", ms=3, color="red", label="w* per cycle (sweep argmin)")
    ax.plot(t, res.paper.schedule, color=COLOURS["paper_procedure"], lw=1.5,
            label=f"six-Gaussian fit (eq. 24), rmse {res.paper.fit.rmse:.3g}")
    g = np.asarray(res.gradient.schedule)
    lines = [g] if g.ndim == 1 else [g[:, j] for j in range(g.shape[1])]
    for target in (ax, zoom):
        for j, w in enumerate(lines):
            label = LABELS["gradient"] + ("" if g.ndim == 1 else " (per joint)")
            target.plot(t, w, color=COLOURS["gradient"], lw=1.5 if g.ndim == 1 else 0.8,
                        alpha=1.0 if g.ndim == 1 else 0.3 + 0.1 * j,
                        label=label if j == 0 else None)
        target.axhline(0.0, color="black", lw=0.6)
        target.grid(alpha=0.3)
    ax.set_ylabel(f"weight w (per cycle,\nh in {res.problem.h_unit})")
    ax.set_title(f"Fig. 3: optimal coefficient per cycle; feasible interval "
                 f"[{res.interval.low:.3g}, {res.interval.high:.3g}]")
    ax.legend(loc="best", fontsize=8)
    zoom.set_xlabel("time t (s)")
    zoom.set_ylabel("gradient w\n(own scale)")
    zoom.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))


@figure("fig4_joint2.png", needs=("optimisation",))
def fig4_joint2(record, fig):
    """Joint 2's variable and its error std, in degrees, for each candidate (Fig. 4 a, b)."""
    res = record["optimisation"]
    model = res.problem.error_model
    ax1, ax2 = fig.subplots(1, 2)
    for c, path in _candidate_paths(record).items():
        t = np.asarray(path.t)
        q = np.asarray(path.q)
        std = np.asarray(errors_mod.joint_std_along(model, path.q))
        kw = _style(c)
        ax1.plot(t, np.degrees(q[:, 1]), **kw)
        ax2.plot(t, np.degrees(std[:, 1]), **kw)
    ax1.set_xlabel("time t (s)")
    ax1.set_ylabel("joint 2 variable q2 (deg)")
    ax1.set_title("(a) joint 2 angle")
    ax2.set_xlabel("time t (s)")
    ax2.set_ylabel("joint 2 error std (deg, eq. 23)")
    ax2.set_title("(b) joint 2 error std")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle("Fig. 4: joint 2 before and after optimisation")


@figure("fig5_reliability.png", needs=("monte_carlo", "curve", "matched", "config"))
def fig5_reliability(record, fig):
    """Density of the path's maximum position error (left) and reliability against threshold
    with Clopper-Pearson bands (right), per candidate (Fig. 5)."""
    cur, matched = record["curve"], record["matched"]
    rel = record["config"].reliability
    ax1, ax2 = fig.subplots(1, 2)
    xmin, xmax = math.inf, -math.inf
    for i, c in enumerate(CANDIDATES):
        m = np.asarray(record["monte_carlo"][c].max_error)
        x, d = max_error_density(m)
        xmin, xmax = min(xmin, x[0] * 1e3), max(xmax, x[-1] * 1e3)
        ax1.plot(x * 1e3, d * 1e-3, **_style(c))
        ax2.fill_between(cur.thresholds * 1e3, cur.ci_low[i], cur.ci_high[i], color=COLOURS[c],
                         alpha=0.15, lw=0)
        ax2.plot(cur.thresholds * 1e3, cur.reliability[i], **_style(c))
    # Both panels span the runs' maxima: the threshold (merged into the curve's grid for
    # reliability.csv) can lie far beyond them and would squash the rise into a sliver.
    shown = xmin <= rel.threshold_m * 1e3 <= xmax
    for ax in (ax1, ax2):
        ax.set_xlim(xmin, xmax)
        ax.axvline(matched.threshold_m * 1e3, color="tab:green", lw=1.0, ls=":",
                   label=f"matched threshold {matched.threshold_m * 1e3:.3g} mm")
        if shown:
            ax.axvline(rel.threshold_m * 1e3, color="tab:red", lw=1.0, ls=":",
                       label=f"threshold {rel.threshold_m * 1e3:.3g} mm")
        ax.set_xlabel("maximum position error over the path (mm)")
        ax.grid(alpha=0.3)
    ax2.axhline(rel.matched_reliability, color="tab:green", lw=0.6, alpha=0.6)
    ax1.set_ylabel("probability density (1/mm)")
    ax1.set_title("(a) density of the path's maximum error")
    ax2.set_ylabel("reliability P(max error < threshold)")
    ax2.set_title(f"(b) reliability, {int(100 * rel.confidence)}% CI bands")
    ax2.set_ylim(-0.02, 1.02)
    ax1.legend(loc="best", fontsize=7)
    ax2.legend(loc="lower right", fontsize=7)
    runs = record["monte_carlo"][CANDIDATES[0]].runs
    if not shown:
        # Off the axes: say what the reliability is there, in the empty upper left.
        short = {"baseline": "baseline", "paper_procedure": "paper", "gradient": "gradient"}
        text = "\n".join([f"at {rel.threshold_m * 1e3:g} mm (off the axes):"] + [
            f"  {short[c]} {float(record['monte_carlo'][c].reliability[0]):.3f}"
            for c in CANDIDATES])
        ax2.text(0.03, 0.97, text, transform=ax2.transAxes, va="top", ha="left", fontsize=7,
                 bbox=dict(facecolor="white", alpha=0.8, lw=0))
    fig.suptitle(f"Fig. 5: motion reliability, {runs} runs, {rel.sampling} errors")


@figure("tracking_error.png", needs=("optimisation",))
def tracking_error_figure(record, fig):
    """Tracking error |p - p_desired| per candidate against the tolerance (h1, eq. 7)."""
    res = record["optimisation"]
    tol = res.problem.task.tracking_tolerance_m
    ax = fig.add_subplot()
    floor = None
    for c, path in _candidate_paths(record).items():
        t = np.asarray(path.t)[1:]
        e = np.asarray(path.tracking_error)[1:] * 1e3
        pos = e[e > 0]
        if pos.size:
            floor = pos.min() if floor is None else min(floor, pos.min())
        ax.plot(t, np.where(e > 0, e, np.nan), **_style(c))
    ax.axhline(tol * 1e3, color="red", lw=1.0, ls=":", label=f"tolerance {tol * 1e3:g} mm")
    ax.set_yscale("log")
    if floor is not None:
        ax.set_ylim(bottom=max(floor * 0.5, 1e-12))
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("tracking error |p - p_desired| (mm, log scale)")
    ax.set_title(f"Tracking error per candidate ({res.problem.mode}-loop), tolerance "
                 f"{tol * 1e3:g} mm")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")


_MARGIN_UNITS = {"angle": ("deg", 180 / math.pi), "velocity": ("deg/s", 180 / math.pi),
                 "torque": ("N m", 1.0), "tracking": ("mm", 1e3)}


@figure("constraint_margins.png", needs=("optimisation",))
def constraint_margins_figure(record, fig):
    """Per constraint (eq. 4-7), the smallest margin over joints at each cycle, per candidate;
    below 0 is a violation."""
    res = record["optimisation"]
    robot, task = res.problem.robot, res.problem.task
    axes = fig.subplots(2, 2).ravel()
    for ax, name in zip(axes, _MARGIN_UNITS):
        unit, scale = _MARGIN_UNITS[name]
        finite_any = False
        for c, path in _candidate_paths(record).items():
            m = np.asarray(planning.constraint_margins(robot, task, path)[name])
            m = m if m.ndim == 1 else m.min(axis=1)
            t = np.asarray(path.t)[-m.size:]
            if np.all(np.isinf(m)):
                continue
            finite_any = True
            ax.plot(t, m * scale, **_style(c, lw=1.0))
        if not finite_any:
            ax.text(0.5, 0.5, "no limit set", ha="center", va="center", transform=ax.transAxes)
        ax.axhline(0.0, color="red", lw=0.8, ls=":")
        over = "" if name == "tracking" else " (min over joints)"
        ax.set_title(f"{name} margin{over}", fontsize=9)
        ax.set_xlabel("time t (s)", fontsize=8)
        ax.set_ylabel(f"margin ({unit})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=7)
    fig.suptitle("Constraint margins (eq. 4-7); below the red line is a violation")


# --------------------------------------------------------------------------- writing


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and
    ``os.replace``: readers see the old file or the whole new one, never a part."""
    path = Path(path)
    # Opened with "x" (exclusive create) rather than mkstemp, so the file gets the usual
    # permissions (0666 less the umask), not mkstemp's private 0600.
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    try:
        with open(tmp, "xb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def render_figure(record: Mapping, item: Figure) -> bytes:
    """One figure as PNG bytes, `FIG_SIZE_IN` at `FIG_DPI` (no tight bbox: the size is fixed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)  # Agg canvas on this figure only: no pyplot, no global backend
    item.draw(record, fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI)
    return buf.getvalue()


def outputs(record: Mapping | None = None) -> list[str]:
    """The filenames `write_report` writes for ``record`` (all registered when None)."""
    items = [t.filename for t in TABLES if record is None or _applies(t, record)]
    items += [f.filename for f in FIGURES if record is None or _applies(f, record)]
    return items + ["summary.json"]


def write_report(out_dir: str | Path, record: Mapping, *, on_file=None,
                 t_start: float | None = None) -> list[Path]:
    """Write the CSV tables, the figures, then summary.json into ``out_dir`` (created if needed).

    ``record["timings_s"]`` gains ``"report"`` (tables and figures) before summary.json is built.
    on_file: optional callback ``(index, total, filename)`` after each file (a progress bar).
    t_start: a ``time.perf_counter()`` value; when given, ``timings_s["total"]`` is the time
    from it to the summary.
    Returns the paths written.
    """
    import time

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tables = [t for t in TABLES if _applies(t, record)]
    figures = [f for f in FIGURES if _applies(f, record)]
    total = len(tables) + len(figures) + 1
    written = []
    for item in tables:
        atomic_write(out / item.filename, csv_text(*item.build(record)).encode())
        written.append(out / item.filename)
        if on_file:
            on_file(len(written), total, item.filename)
    for item in figures:
        atomic_write(out / item.filename, render_figure(record, item))
        written.append(out / item.filename)
        if on_file:
            on_file(len(written), total, item.filename)
    if "timings_s" in record:
        record["timings_s"]["report"] = time.perf_counter() - t0
        if t_start is not None:
            record["timings_s"]["total"] = time.perf_counter() - t_start
    summary = build_summary(record)
    text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    atomic_write(out / "summary.json", text.encode())
    written.append(out / "summary.json")
    if on_file:
        on_file(len(written), total, "summary.json")
    return written


# --------------------------------------------------------------------------- beyond the paper


_BEFORE_AFTER = {"threshold_m": "number", "baseline": VALUE_CI, "optimised": VALUE_CI}


def _before_after(record, key, i):
    # The stage's path was measured on the main Monte Carlo's draws at [threshold, matched];
    # the baseline's figures there are the main ones (same draws, same counts).
    mc, b = record[key]["mc"], record["monte_carlo"]["baseline"]
    base = (b.reliability[0], b.ci_low[0], b.ci_high[0]) if i == 0 \
        else record["at_matched"]["baseline"]
    return {"threshold_m": float(mc.thresholds[i]), "baseline": _value_ci(*base),
            "optimised": _value_ci(mc.reliability[i], mc.ci_low[i], mc.ci_high[i])}


@section("point_to_point", {"target_error_m": "number", "target_error_rad": "number",
                            "reliability": _BEFORE_AFTER, "reliability_at_matched": _BEFORE_AFTER,
                            "violations": ArrayOf(VIOLATION), "steps": "integer",
                            "training_reliability": ["number", "number"]},
         needs=("point_to_point", "monte_carlo", "at_matched"))
def _point_to_point(record):
    # Only the target pose is fixed: the free joint path (free_path) optimised for the smoothed
    # reliability at the matched threshold, measured on the main Monte Carlo's draws.
    r = record["point_to_point"]["result"]
    h = r.history["reliability"]
    return {"target_error_m": r.target_error_m, "target_error_rad": r.target_error_rad,
            "reliability": _before_after(record, "point_to_point", 0),
            "reliability_at_matched": _before_after(record, "point_to_point", 1),
            "violations": [v.as_dict() for v in r.violations], "steps": r.steps,
            "training_reliability": [float(h[0]), float(h.max())]}


@section("reliability_objective", {"reliability": _BEFORE_AFTER,
                                   "reliability_at_matched": _BEFORE_AFTER, "steps": "integer",
                                   "training_reliability": ["number", "number"]},
         needs=("reliability_objective", "monte_carlo", "at_matched"))
def _reliability_objective(record):
    # The fixed-path schedule optimised for the smoothed reliability at the matched threshold.
    r = record["reliability_objective"]["result"]
    h = r.history["reliability"]
    return {"reliability": _before_after(record, "reliability_objective", 0),
            "reliability_at_matched": _before_after(record, "reliability_objective", 1),
            "steps": r.steps, "training_reliability": [float(h[0]), float(h.max())]}


@section("explanations", {"variance_share_by_joint": ArrayOf("number"),
                          "dR_dlog_std": ArrayOf("number"), "dR_da_per_m": ArrayOf("number"),
                          "dR_dd_per_m": ArrayOf("number"), "dR_dalpha_per_rad": ArrayOf("number"),
                          "dR_doffset_per_rad": ArrayOf("number"),
                          "gaussian_reliability_at_matched": "number"},
         needs=("explain",))
def _explanations(record):
    c, g = record["explain"]["contributions"], record["explain"]["sensitivity"]
    return {"variance_share_by_joint": c.mean_share, "dR_dlog_std": g.d_log_std,
            "dR_da_per_m": g.d_a, "dR_dd_per_m": g.d_d, "dR_dalpha_per_rad": g.d_alpha,
            "dR_doffset_per_rad": g.d_offset, "gaussian_reliability_at_matched": g.reliability}


@figure("fig_beyond_reliability.png", needs=("point_to_point", "reliability_objective",
                                             "matched"))
def fig_beyond_reliability(record, fig):
    """Reliability against threshold for every optimiser on common draws, the two issue-8
    stages beside the paper procedure and the Z optimisation; right, the free path's joints."""
    from .reliability import reliability_curve

    ax, axq = fig.subplots(1, 2, width_ratios=[3, 2])
    maxima = {c: np.asarray(record["monte_carlo"][c].max_error) for c in CANDIDATES}
    maxima["reliability_objective"] = np.asarray(record["reliability_objective"]["mc"].max_error)
    maxima["point_to_point"] = np.asarray(record["point_to_point"]["mc"].max_error)
    allm = np.concatenate(list(maxima.values()))
    grid = np.linspace(0.0, float(np.quantile(allm, 0.999)) * 1.05, 200)
    extra = {"reliability_objective": ("reliability objective (fixed path)", "tab:green"),
             "point_to_point": ("point to point (free path)", "tab:purple")}
    for name, m in maxima.items():
        r, lo, hi = (np.asarray(x) for x in reliability_curve(m, grid))
        if name in extra:
            label, colour = extra[name]
            ax.plot(grid * 1e3, r, color=colour, lw=1.5, label=label)
            ax.fill_between(grid * 1e3, lo, hi, color=colour, alpha=0.15, lw=0)
        else:
            ax.plot(grid * 1e3, r, **_style(name))
    mt = record["matched"].threshold_m
    ax.axvline(mt * 1e3, color="gray", ls=":", lw=1.0, label=f"matched threshold {mt * 1e3:.3g} mm")
    ax.axhline(PAPER_REPORTED["before"], color="gray", lw=0.6)
    ax.set_xlabel("position threshold l (mm)")
    ax.set_ylabel("path reliability P(max error < l)")
    ax.set_title("Beyond the paper: reliability on common draws")
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(alpha=0.3)
    res = record["optimisation"]
    t = np.arange(res.problem.task.cycles + 1) * res.problem.task.dt_s
    qb = np.degrees(np.asarray(res.baseline.path.q))
    qp = np.degrees(np.asarray(record["point_to_point"]["result"].q))
    for j in range(qb.shape[1]):
        colour = f"C{j}"
        axq.plot(t, qb[:, j], color=colour, lw=0.8, ls="--")
        axq.plot(t, qp[:, j], color=colour, lw=1.3, label=f"joint {j + 1}")
    axq.set_xlabel("time t (s)")
    axq.set_ylabel("joint angle (deg)")
    axq.set_title("free path (solid) vs tracking path (dashed)", fontsize=9)
    axq.legend(fontsize=6, ncol=2)
    axq.grid(alpha=0.3)


@figure("fig_explanations.png", needs=("explain",))
def fig_explanations(record, fig):
    """Which joint drives the error (variance split along the baseline path) and which to
    calibrate first (d reliability / d log std per joint at the matched threshold)."""
    c, g = record["explain"]["contributions"], record["explain"]["sensitivity"]
    res = record["optimisation"]
    t = cycle_times(res.problem.task)
    ax, axb = fig.subplots(1, 2, width_ratios=[3, 2])
    n = c.share.shape[1]
    ax.stackplot(t, c.share.T, labels=[f"joint {j + 1}" for j in range(n)],
                 colors=[f"C{j}" for j in range(n)], alpha=0.85)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("share of position-error variance")
    ax.set_ylim(0, 1)
    ax.set_title("Per-joint share of the linearised error variance (baseline)", fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="upper right")
    joints = np.arange(1, n + 1)
    axb.bar(joints, -np.asarray(g.d_log_std), color=[f"C{j}" for j in range(n)])
    axb.set_xticks(joints)
    axb.set_xlabel("joint")
    axb.set_ylabel("gain in R per unit reduction of log std")
    axb.set_title(f"Calibrate first: -dR/d log std\n({g.estimate} estimate, matched threshold)",
                  fontsize=9)
    axb.grid(alpha=0.3, axis="y")


# --------------------------------------------------------------------------- console


def summary_text(summary: Mapping) -> str:
    """The table printed at the end of a run, from summary.json's data."""
    inp = summary["inputs"]
    task = inp["task"]
    cols = CANDIDATES
    w0 = 26
    w = 24

    def row(name, values):
        return f"{name:<{w0}}" + "".join(f"{v:>{w}}" for v in values)

    def vci(d):
        return f"{d['value']:.4f} [{d['ci'][0]:.3f}, {d['ci'][1]:.3f}]"

    lines = [
        f"{inp['robot']['name']}, {task['cycles']} cycles of {task['dt_s']:g} s, "
        f"{inp['mode']}-loop, reduction {inp['reduction']}, {inp['runs']} runs "
        f"({inp['sampling']} errors), seed {inp['seed']}",
        f"feasible interval of w: [{summary['feasible_interval'][0]:.4g}, "
        f"{summary['feasible_interval'][1]:.4g}] (paper: [{PAPER_FEASIBLE_INTERVAL[0]:g}, "
        f"{PAPER_FEASIBLE_INTERVAL[1]:g}])",
        row("", cols),
        row("total Z", [f"{summary['total_Z'][c]:.6g}" for c in cols]),
        row("max tracking error (mm)",
            [f"{summary['max_tracking_error_m'][c] * 1e3:.4g}" for c in cols]),
        row("constraint violations", [str(len(summary["constraints"][c])) for c in cols]),
        row(f"R at {summary['reliability']['threshold_m'] * 1e3:g} mm",
            [vci(summary["reliability"][c]) for c in cols]),
        row(f"R at matched {summary['matched_threshold_m'] * 1e3:.4g} mm",
            [vci(summary["reliability_at_matched"][c]) for c in cols]),
        *_beyond_lines(summary),
        f"paper reported: {PAPER_REPORTED['before']:.2%} -> {PAPER_REPORTED['after']:.2%} at "
        f"{PAPER_REPORTED['threshold_m'] * 1e3:g} mm",
        "timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in summary["timings_s"].items()),
    ]
    return "\n".join(lines)


def _beyond_lines(summary: Mapping) -> list[str]:
    lines = []
    for key, label in (("reliability_objective", "reliability objective (fixed path)"),
                       ("point_to_point", "point to point (free path)")):
        if key in summary:
            d = summary[key]
            parts = []
            for sub in ("reliability", "reliability_at_matched"):
                b, o = d[sub]["baseline"], d[sub]["optimised"]
                parts.append(f"at {d[sub]['threshold_m'] * 1e3:.4g} mm {b['value']:.4f} -> "
                             f"{o['value']:.4f} [{o['ci'][0]:.3f}, {o['ci'][1]:.3f}]")
            lines.append(f"{label}: " + "; ".join(parts))
    return lines
