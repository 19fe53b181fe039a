"""Parameter studies: one configuration swept over axes, evaluated in chunks, resumable, on
one process or a Dask cluster (`run`; docs/study.md is the user's guide).

A study is a base configuration (`experiment.Config`, or a `Builder` that makes one from a
point's overrides), a list of axes over its dotted keys (``error_model.const_deg``,
``reliability.sampling``, ``task.target_position_m``, the DH perturbations of `PERTURBATIONS`),
a design (the full grid, random or Latin hypercube points) and the stages to run per point. Each
point yields one row per threshold: reliability with its Clopper-Pearson interval, the matched
threshold, the constraint violations and per-joint variance shares of the planned (w = 0) path,
with the ``"failure_probability"`` stage its failure probability P_f with an interval where the
sampling allows one per point (white errors: exact for the linearised error; otherwise, or
without the stage, empty with the reason in ``p_f_reason``),
and, with the ``"gradient"`` stage, the same reliability for the Z-optimal schedule.

Determinism. Point p's Monte Carlo run r draws from ``fold_in(fold_in(key(seed), p), r)`` with
``seed`` the point's ``reliability.seed`` (``random_numbers = "per_point"``, the default), or
from ``fold_in(key(seed), r)`` for every point (``"common"``: common random numbers across the
study, the draws `mrel-jax reproduce` uses). That is, point p's reliability is
``reliability.measure_path(robot, model, path.q, thresholds, runs=runs, key=point_key(seed, p),
sampling=sampling)`` (`point_key`). Nothing depends on the order points are run in, on how they
are chunked or on which worker runs them: a chunk is evaluated in fixed-size batches of
``batch`` points (padded), so every point goes through the same compiled programs whatever the
chunk size, and the table is identical row for row however the study is cut or resumed.

Compilation. Points whose static settings agree (robot convention and joint count, task
duration / cycle / orientation convention, planner mode and h unit, sampling, runs) form a
group; a group's points go through one vmapped, jitted planner call (`_plan_batch`) and one
vmapped Monte Carlo call per block of runs (`_max_error_batch`, driven by
`reliability.driver.run_chunks`), each compiled once per process. A static key on an axis (``task.duration_s``, ``reliability.runs``,
``reliability.sampling``) makes one group per value, compiled once each. The ``"gradient"``
stage runs `optimize.gradient_descent` point by point (its compiled functions are shared by the
group); ``"free_path"`` is not offered (one point-to-point optimisation per point is minutes).

Layers: `parse` (spec -> `Study`, every check that needs no computation), `Study.validate`
(builds a sample point per axis value), `run_chunk` (pure: a `Chunk` of points -> its
`ChunkResult` rows; what a Dask worker runs), `run` (chunking, resumption from ``out``, local or
Dask execution, the assembled table). The library never imports `mrel_jax.app`; the command line
(`mrel_jax.app.study_cli`) supplies a `Builder` made from TOML tables and draws the figures.
"""

from __future__ import annotations

import collections
import copy
import csv
import dataclasses
import importlib.metadata
import io
import itertools
import json
import math
import os
import shutil
import socket
import time
from functools import cached_property, partial
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import experiment, optimize
from .beyond import explain
from .accuracy import joint_errors
from .motion import planning, tasks
from . import reliability as rel
from .reliability import rare_events
from ._io import (DirectoryBusy, DirectoryLock, atomic_write, json_ready, process_alive,
                  round_written)
from ._types import Progress
from .arm.robot import DHRobot

# The tables a key may name: the fields of `experiment.Config` (robot, task, error_model and the
# settings tables: reliability, optimizer, beyond, ...).
TABLES = tuple(f.name for f in dataclasses.fields(experiment.Config))
SETTINGS_TABLES = tuple(t for t in TABLES if t not in ("robot", "task", "error_model"))
STAGES = ("baseline", "gradient", "failure_probability")
DESIGNS = ("grid", "random", "lhs")
SCALES = ("linear", "log")
RANDOM_NUMBERS = ("per_point", "common")
SPEC_KEYS = ("base", "axis", "design", "stages", "thresholds_m", "chunk_size", "batch",
             "random_numbers")
DEFAULT_CHUNK_SIZE = 16
DEFAULT_BATCH = 8

_DEG = math.pi / 180.0
# Pseudo-keys: a value added to one joint's geometry parameter of the built robot (``joint``
# names the joint, 1-based): a DH table's parameters, or a chain's (URDF) joint placement, one
# component of ``origin_xyz`` or ``origin_rpy`` (calibration studies).
# key -> (robot field, scale to SI, component or None).
PERTURBATIONS = {
    "robot.a_offset_m": ("a", 1.0, None),
    "robot.d_offset_m": ("d", 1.0, None),
    "robot.alpha_offset_deg": ("alpha", _DEG, None),
    "robot.theta_offset_deg": ("offset", _DEG, None),
    "robot.origin_x_offset_m": ("origin_xyz", 1.0, 0),
    "robot.origin_y_offset_m": ("origin_xyz", 1.0, 1),
    "robot.origin_z_offset_m": ("origin_xyz", 1.0, 2),
    "robot.origin_roll_offset_deg": ("origin_rpy", _DEG, 0),
    "robot.origin_pitch_offset_deg": ("origin_rpy", _DEG, 1),
    "robot.origin_yaw_offset_deg": ("origin_rpy", _DEG, 2),
}

FILES = ("spec.json", "study.csv", "study.parquet", "study.json")


class StudyError(ValueError):
    """A bad study spec or output directory; the message starts with the key
    (``"axis[1].values.num: ..."``, ``"design.size: ..."``, ``"out: ..."``)."""


class Builder(Protocol):
    """Makes a point's configuration. ``build(overrides)``: ``{dotted key: value}`` (no
    perturbation keys) -> `experiment.Config`, raising ``ValueError("table.key: reason")``;
    ``describe()``: the base as JSON-ready data (recorded in spec.json, compared on resume).
    Must be picklable when the study runs on Dask (chunks carry it to the workers)."""

    def build(self, overrides: Mapping[str, Any]) -> experiment.Config: ...

    def describe(self) -> Any: ...


# ============================================================================ the spec


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept key. key: dotted (``table.key``) or a `PERTURBATIONS` pseudo-key, then joint
    (1-based) is set. Either ``values`` (a tuple of levels) or a range ``start``, ``stop``,
    ``num`` (None under random designs), ``scale``; ``integer``: the range's values are rounded
    to integers (start and stop given as integers)."""

    key: str
    joint: int | None = None
    values: tuple | None = None
    start: Any = None
    stop: Any = None
    num: int | None = None
    scale: str = "linear"
    integer: bool = False

    @property
    def name(self) -> str:
        """The column name: the key, ``.j<joint>`` appended for a perturbation."""
        return self.key if self.joint is None else f"{self.key}.j{self.joint}"

    @property
    def perturbation(self) -> bool:
        return self.key in PERTURBATIONS

    def levels(self) -> list:
        """The grid levels: the values, or the range's ``num`` points."""
        if self.values is not None:
            return list(self.values)
        u = np.linspace(0.0, 1.0, self.num) if self.num > 1 else np.zeros(1)
        return [self.at(x) for x in u]

    def at(self, u: float):
        """The value at fraction ``u`` in [0, 1] of the axis (a level for listed values)."""
        if self.values is not None:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        a, b = np.asarray(self.start, dtype=float), np.asarray(self.stop, dtype=float)
        v = a + u * (b - a) if self.scale == "linear" else np.exp(
            np.log(a) + u * (np.log(b) - np.log(a)))
        if u == 1.0:
            v = b  # the end exactly, not exp(log(b))
        if self.integer:
            return int(round(float(v)))
        return round_written(float(v) if v.ndim == 0 else [float(x) for x in v])

    @property
    def width(self) -> int | None:
        """Components of a vector-valued axis (None: scalar)."""
        sample = self.values[0] if self.values is not None else self.start
        return len(sample) if isinstance(sample, (list, tuple)) else None

    @property
    def dtype(self) -> str:
        """``"int"``, ``"float"``, ``"bool"`` or ``"str"`` of the axis' column(s)."""
        if self.values is None:
            return "int" if self.integer else "float"
        vals = self.values
        if all(isinstance(v, str) for v in vals):
            return "str"
        if all(isinstance(v, bool) for v in vals):
            return "bool"
        flat = [x for v in vals for x in (v if isinstance(v, (list, tuple)) else [v])]
        return "int" if all(isinstance(x, int) and not isinstance(x, bool) for x in flat) \
            else "float"

    def columns(self) -> list[str]:
        w = self.width
        return [self.name] if w is None else [f"{self.name}[{k}]" for k in range(w)]

    def describe(self) -> dict:
        out: dict = {"key": self.key}
        if self.joint is not None:
            out["joint"] = self.joint
        if self.values is not None:
            out["values"] = json_ready(list(self.values))
        else:
            out["values"] = {"start": json_ready(self.start), "stop": json_ready(self.stop),
                             "num": self.num, "scale": self.scale}
        return out


@dataclasses.dataclass(frozen=True)
class Design:
    """kind: ``"grid"`` (every combination of the axes' levels, the last axis fastest),
    ``"random"`` (``size`` points, each axis uniform on its range or its listed values) or
    ``"lhs"`` (Latin hypercube: each axis' range cut in ``size`` strata, one point in each);
    seed: of the design's numpy generator."""

    kind: str = "grid"
    size: int | None = None
    seed: int = 0

    def describe(self) -> dict:
        return {"kind": self.kind} if self.kind == "grid" else {
            "kind": self.kind, "size": self.size, "seed": self.seed}


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed study (`parse`): base, axes, design, stages, thresholds_m (None: each point's
    ``reliability.threshold_m``), chunk_size (points per chunk file), batch (points per
    compiled call), random_numbers."""

    base: Any
    axes: tuple
    design: Design
    stages: tuple
    thresholds_m: tuple | None
    chunk_size: int
    batch: int
    random_numbers: str

    @property
    def n_points(self) -> int:
        if self.design.kind != "grid":
            return self.design.size
        return math.prod(a.num if a.values is None else len(a.values) for a in self.axes)

    @property
    def n_chunks(self) -> int:
        return -(-self.n_points // self.chunk_size)

    @cached_property
    def _levels(self) -> list:
        return [a.levels() for a in self.axes]

    @cached_property
    def _unit(self) -> np.ndarray:
        """(size, axes) fractions in [0, 1) of a random or LHS design."""
        rng = np.random.default_rng(self.design.seed)
        size, k = self.design.size, len(self.axes)
        if self.design.kind == "random":
            return rng.random((size, k))
        cols = [(rng.permutation(size) + rng.random(size)) / size for _ in range(k)]
        return np.stack(cols, axis=1) if cols else np.zeros((size, 0))

    def point_values(self, index: int) -> dict:
        """``{axis name: value}`` of point ``index`` (grid: mixed radix, the last axis fastest;
        never materialises the grid)."""
        if self.design.kind == "grid":
            out, rest = {}, index
            for axis, levels in reversed(list(zip(self.axes, self._levels))):
                rest, i = divmod(rest, len(levels))
                out[axis.name] = levels[i]
            return {a.name: out[a.name] for a in self.axes}
        return {a.name: a.at(float(u)) for a, u in zip(self.axes, self._unit[index])}

    def chunk(self, index: int) -> "Chunk":
        """Chunk ``index``: points ``[index * chunk_size, ...)``, what `run_chunk` evaluates."""
        first = index * self.chunk_size
        last = min(first + self.chunk_size, self.n_points)
        return Chunk(index, first, tuple(self.point_values(p) for p in range(first, last)),
                     self.base, self.axes, self.stages, self.thresholds_m, self.batch,
                     self.random_numbers)

    def config(self, values: Mapping[str, Any]) -> experiment.Config:
        """The `experiment.Config` of a point with axis values ``values``."""
        return _point_config(self.base, self.axes, values)

    def describe(self) -> dict:
        """The spec as run (JSON-ready): what spec.json holds and resumption compares."""
        return {"base": json_ready(self.base.describe()),
                "axis": [a.describe() for a in self.axes],
                "design": self.design.describe(), "stages": list(self.stages),
                "thresholds_m": None if self.thresholds_m is None else list(self.thresholds_m),
                "chunk_size": self.chunk_size, "batch": self.batch,
                "random_numbers": self.random_numbers}

    def validate(self, memory_gb: float | None = None) -> experiment.Config:
        """Build the base and, for each axis value, a sample point (the base with that value
        alone), so a value outside its key's domain fails now, naming the axis. Grid designs of
        at most `VALIDATE_ALL` points are built whole (catching bad combinations too). With
        ``memory_gb``, `check_memory` first. Returns the base configuration."""
        try:
            base = _point_config(self.base, (), {})
        except ValueError as exc:
            raise StudyError(f"base.{exc}") from None
        if memory_gb is not None:
            check_memory(self, base, memory_gb)
        for i, axis in enumerate(self.axes):
            # Listed values are each checked; a range at its ends and middle (the keys'
            # domains are intervals), never at every level of a long range.
            if axis.values is not None:
                samples = list(axis.values)
            elif axis.num is not None and axis.num <= 16:
                samples = axis.levels()
            else:
                samples = [axis.at(0.0), axis.at(0.5), axis.at(1.0)]
            if axis.perturbation and not 1 <= axis.joint <= base.robot.n:
                raise StudyError(f"axis[{i}].joint: must be in [1, {base.robot.n}] (the "
                                 f"robot's joints), got {axis.joint}")
            for v in samples:
                try:
                    _point_config(self.base, (axis,), {axis.name: v})
                except ValueError as exc:
                    raise StudyError(_axis_message(i, axis, v, exc)) from None
        if self.design.kind == "grid" and 1 < self.n_points <= VALIDATE_ALL:
            for p in range(self.n_points):
                values = self.point_values(p)
                try:
                    self.config(values)
                except ValueError as exc:
                    raise StudyError(f"point {p} {_show(values)}: {exc}") from None
        return base


VALIDATE_ALL = 256  # grid points built up front (a point costs milliseconds)


def _axis_message(i, axis, value, exc) -> str:
    msg = str(exc)
    head = f"axis[{i}] {axis.name} = {value!r}"
    return f"{head}: {msg.partition(':')[2].strip() if msg.startswith(axis.key + ':') else msg}"


def _show(values: Mapping) -> str:
    return "(" + ", ".join(f"{k} = {v!r}" for k, v in values.items()) + ")"


def _check_int(where, v, low, high=None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low or (
            high is not None and v > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise StudyError(f"{where}: must be an integer {allowed}, got {v!r}")
    return int(v)


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _check_value(where, v):
    """A level: a number, a string, a boolean or a non-empty list of numbers."""
    if isinstance(v, (str, bool)) or (_is_number(v) and math.isfinite(float(v))):
        return v.item() if isinstance(v, np.generic) else v
    if isinstance(v, (list, tuple)) and v and all(_is_number(x) and math.isfinite(float(x))
                                                  for x in v):
        return [x.item() if isinstance(x, np.generic) else x for x in v]
    raise StudyError(f"{where}: must be a finite number, a string, true/false or a list of "
                     f"numbers, got {v!r}")


def _parse_axis(i: int, entry, design_kind: str) -> Axis:
    where = f"axis[{i}]"
    if not isinstance(entry, Mapping):
        raise StudyError(f"{where}: must be a table ([[axis]] with key and values)")
    for k in entry:
        if k not in ("key", "values", "joint"):
            raise StudyError(f"{where}.{k}: unknown key (allowed: key, values, joint)")
    key = entry.get("key")
    if not isinstance(key, str) or "." not in key:
        raise StudyError(f"{where}.key: must be a dotted key table.key (e.g. "
                         f"error_model.const_deg), got {key!r}")
    table = key.split(".", 1)[0]
    if table not in TABLES:
        raise StudyError(f"{where}.key: unknown table {table!r} in {key!r} (allowed: "
                         f"{', '.join(TABLES)})")
    joint = entry.get("joint")
    if key in PERTURBATIONS:
        if joint is None:
            raise StudyError(f"{where}.joint: required for {key} (the joint, from 1, whose "
                             f"parameter it offsets)")
        joint = _check_int(f"{where}.joint", joint, 1)
    elif joint is not None:
        raise StudyError(f"{where}.joint: only for the perturbation keys "
                         f"({', '.join(PERTURBATIONS)})")
    if "values" not in entry:
        raise StudyError(f"{where}.values: required (a list, or a range {{start, stop, num, "
                         f"scale}})")
    values = entry["values"]
    if isinstance(values, (list, tuple)):
        if not values:
            raise StudyError(f"{where}.values: must not be empty")
        levels = tuple(_check_value(f"{where}.values[{j}]", v) for j, v in enumerate(values))
        shapes = {len(v) if isinstance(v, list) else None for v in levels}
        if len(shapes) > 1:
            raise StudyError(f"{where}.values: must all be scalars or all lists of one length")
        if key in PERTURBATIONS and not all(_is_number(v) for v in levels):
            raise StudyError(f"{where}.values: {key} takes numbers")
        return Axis(key, joint, values=levels)
    if not isinstance(values, Mapping):
        raise StudyError(f"{where}.values: must be a list or a range {{start, stop, num, "
                         f"scale}}, got {values!r}")
    for k in values:
        if k not in ("start", "stop", "num", "scale"):
            raise StudyError(f"{where}.values.{k}: unknown key (allowed: start, stop, num, "
                             f"scale)")
    ends = {}
    for k in ("start", "stop"):
        if k not in values:
            raise StudyError(f"{where}.values.{k}: required in a range")
        v = _check_value(f"{where}.values.{k}", values[k])
        if isinstance(v, (str, bool)):
            raise StudyError(f"{where}.values.{k}: a range needs numbers, got {v!r}")
        ends[k] = v
    start, stop = ends["start"], ends["stop"]
    if isinstance(start, list) != isinstance(stop, list) or (
            isinstance(start, list) and len(start) != len(stop)):
        raise StudyError(f"{where}.values.stop: must have the shape of start")
    scale = values.get("scale", "linear")
    if scale not in SCALES:
        raise StudyError(f"{where}.values.scale: must be one of {', '.join(SCALES)}; got "
                         f"{scale!r}")
    if scale == "log" and not (np.all(np.asarray(start, float) > 0)
                               and np.all(np.asarray(stop, float) > 0)):
        raise StudyError(f"{where}.values.start: a log range needs start and stop > 0, got "
                         f"{start!r} and {stop!r}")
    num = values.get("num")
    if design_kind == "grid" or num is not None:
        if num is None:
            raise StudyError(f"{where}.values.num: required for a grid design (an integer >= 1)")
        num = _check_int(f"{where}.values.num", num, 1)
    if np.array_equal(np.asarray(start, float), np.asarray(stop, float)) and (num or 2) > 1:
        raise StudyError(f"{where}.values: empty range (start = stop = {start!r} with num = "
                         f"{num}); give one value as values = [{start!r}]")
    integer = all(isinstance(x, int) and not isinstance(x, bool)
                  for x in (start, stop)) and not isinstance(start, list)
    return Axis(key, joint, start=start, stop=stop, num=num, scale=scale, integer=integer)


def _parse_design(d) -> Design:
    if d is None or d == "grid":
        return Design()
    if isinstance(d, str):
        if d in DESIGNS:
            raise StudyError(f"design: {d} needs a size: design = {{kind = \"{d}\", size = N, "
                             f"seed = 0}}")
        raise StudyError(f"design: must be one of {', '.join(DESIGNS)}; got {d!r}")
    if not isinstance(d, Mapping):
        raise StudyError(f"design: must be \"grid\" or a table {{kind, size, seed}}, got {d!r}")
    for k in d:
        if k not in ("kind", "size", "seed"):
            raise StudyError(f"design.{k}: unknown key (allowed: kind, size, seed)")
    kind = d.get("kind", "grid")
    if kind not in DESIGNS:
        raise StudyError(f"design.kind: must be one of {', '.join(DESIGNS)}; got {kind!r}")
    if kind == "grid":
        if "size" in d:
            raise StudyError("design.size: a grid's size is the product of its axes' levels")
        return Design()
    if "size" not in d:
        raise StudyError(f"design.size: required for a {kind} design (an integer >= 1)")
    return Design(kind, _check_int("design.size", d["size"], 1),
                  _check_int("design.seed", d.get("seed", 0), 0, 2**63 - 1))


def parse(spec: Mapping) -> Study:
    """Check a study spec and return its `Study` (docs/study.md has the format).

    spec: ``base`` (an `experiment.Config` or a `Builder`; default `experiment.paper_config`),
    ``axis`` (a list of ``{key, values[, joint]}``), ``design``, ``stages``, ``thresholds_m``,
    ``chunk_size``, ``batch``, ``random_numbers``. Everything that needs no computation is
    checked here; a `StudyError` names the key. Values are checked against their keys'
    domains by `Study.validate` (it builds configurations).
    """
    if not isinstance(spec, Mapping):
        raise StudyError(f"spec: must be a mapping, got {type(spec).__name__}")
    for k in spec:
        if k not in SPEC_KEYS:
            raise StudyError(f"{k}: unknown key (allowed: {', '.join(SPEC_KEYS)})")
    base = spec.get("base")
    if base is None:
        base = experiment.paper_config()
    if isinstance(base, experiment.Config):
        base = ConfigBuilder(base)
    elif isinstance(base, Mapping):
        raise StudyError("base: TOML tables need the application's builder "
                         "(mrel_jax.app.study_cli.TableBuilder); from Python give an "
                         "experiment.Config")
    elif not (callable(getattr(base, "build", None)) and callable(getattr(base, "describe", None))):
        raise StudyError(f"base: must be an experiment.Config or a Builder, got "
                         f"{type(base).__name__}")
    design = _parse_design(spec.get("design"))
    axes_in = spec.get("axis", [])
    if isinstance(axes_in, Mapping) or not isinstance(axes_in, (list, tuple)):
        raise StudyError("axis: must be a list of tables ([[axis]] entries)")
    axes = tuple(_parse_axis(i, a, design.kind) for i, a in enumerate(axes_in))
    names = [a.name for a in axes]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise StudyError(f"axis[{i}].key: {n} is swept twice (axis[{names.index(n)}])")
    stages = spec.get("stages", ["baseline"])
    if isinstance(stages, str):
        stages = [stages]
    if not isinstance(stages, (list, tuple)) or not stages:
        raise StudyError(f"stages: must be a non-empty list from {', '.join(STAGES)}")
    for s in stages:
        if s == "free_path":
            raise StudyError("stages: free_path is not available in a study (a point-to-point "
                             "optimisation per point takes minutes); allowed: "
                             + ", ".join(STAGES))
        if s not in STAGES:
            raise StudyError(f"stages: unknown stage {s!r} (allowed: {', '.join(STAGES)})")
    stages = tuple(s for s in STAGES if s in stages or s == "baseline")
    thr = spec.get("thresholds_m")
    if thr is not None:
        if _is_number(thr):
            thr = [thr]
        if not isinstance(thr, (list, tuple)) or not thr or not all(
                _is_number(t) and math.isfinite(float(t)) and float(t) > 0 for t in thr):
            raise StudyError(f"thresholds_m: must be a non-empty list of thresholds > 0 m, got "
                             f"{thr!r}")
        if "reliability.threshold_m" in names:
            raise StudyError("thresholds_m: given together with an axis on "
                             "reliability.threshold_m; use one or the other")
        thr = tuple(float(t) for t in thr)
    chunk = _check_int("chunk_size", spec.get("chunk_size", DEFAULT_CHUNK_SIZE), 1)
    batch = _check_int("batch", spec.get("batch", DEFAULT_BATCH), 1)
    rn = spec.get("random_numbers", "per_point")
    if rn not in RANDOM_NUMBERS:
        raise StudyError(f"random_numbers: must be one of {', '.join(RANDOM_NUMBERS)}; got {rn!r}")
    return Study(base, axes, design, stages, thr, chunk, batch, rn)


# ============================================================================ configurations


class ConfigBuilder:
    """The `Builder` of an `experiment.Config` base, for Python use: ``reliability.*``,
    ``optimizer.*``, ``beyond.*`` (every settings table, `SETTINGS_TABLES`) and
    ``error_model.*`` (fields of the settings dataclasses and of the error model), ``task.*``
    (`tasks.Task` keys: ``target_position_m``, ``q0_deg``, ...) and ``robot.convention``. Other robot keys (presets, DH tables) need the TOML tables of
    `mrel_jax.app.study_cli`; the perturbation keys work on any base."""

    def __init__(self, config: experiment.Config):
        self.config = config

    def describe(self) -> dict:
        c = self.config
        return {"robot": c.robot.to_dict(), "task": c.task.to_dict(),
                "error_model": c.error_model.to_dict() if hasattr(c.error_model, "to_dict")
                else repr(c.error_model),
                **{k: dataclasses.asdict(getattr(c, k)) for k in SETTINGS_TABLES}}

    def build(self, overrides: Mapping[str, Any]) -> experiment.Config:
        c = self.config
        parts = {name: getattr(c, name) for name in TABLES}
        by_table: dict = collections.defaultdict(dict)
        for dotted, v in overrides.items():
            table, key = dotted.split(".", 1)
            by_table[table][key] = v
        for table, kw in by_table.items():
            obj = parts[table]
            try:
                if table == "robot":
                    bad = [k for k in kw if k != "convention"]
                    if bad:
                        raise ValueError(f"{bad[0]}: a Config base sweeps robot.convention and "
                                         f"the perturbation keys only; sweep robot tables "
                                         f"from a TOML base (mrel-jax study)")
                    parts[table] = obj.replace(**kw)
                elif table == "task" and not isinstance(obj, tasks.Task):
                    spec = obj.to_dict()  # another kind: its own keys (tasks.from_dict)
                    spec.pop("cycles")
                    parts[table] = tasks.from_dict({**spec, **kw}, parts["robot"])
                elif table == "task":
                    spec = obj.to_dict()
                    spec.pop("cycles")
                    keys = tasks.Task.keys()
                    fields = {keys[k][0] for k in kw if k in keys}
                    spec = {k: v for k, v in spec.items() if keys[k][0] not in fields}
                    parts[table] = tasks.Task.from_dict({**spec, **kw})
                else:
                    allowed = [f.name for f in dataclasses.fields(obj)]
                    for k in kw:
                        if k not in allowed:
                            raise ValueError(f"{k}: unknown key (allowed: {', '.join(allowed)})")
                    parts[table] = dataclasses.replace(obj, **kw)
            except ValueError as exc:
                field, sep, rest = str(exc).partition(":")
                raise ValueError(f"{table}.{field.strip()}:{rest}" if sep and " " not in
                                 field.strip() else f"{table}: {exc}") from None
        if "robot" not in by_table and "task" not in by_table:
            # The base's robot-task pair is checked; the new parts were checked by their own
            # constructors: copy rather than re-run the pair's check (milliseconds a point).
            cfg = copy.copy(c)
            for name in by_table:
                object.__setattr__(cfg, name, parts[name])
            return cfg
        try:
            return experiment.Config(**parts)
        except ValueError as exc:
            if str(exc).partition(":")[0] in TABLES:  # Config's own fields: robot, error_model
                raise
            raise ValueError(f"task.{exc}") from None


def perturb(robot: DHRobot, offsets: Mapping[tuple, float]) -> DHRobot:
    """The robot with ``offsets`` ``{(pseudo-key, joint): value}`` added to its geometry
    (`PERTURBATIONS`: metres for a, d and origin x/y/z, degrees for alpha, theta and origin
    roll/pitch/yaw; joint from 1). A key for another kind of arm (a DH key on a chain) raises."""
    if not offsets:
        return robot
    changes = {}
    for (key, joint), value in offsets.items():
        field, scale, col = PERTURBATIONS[key]
        if field not in robot.GEOMETRY_FIELDS:
            mine = [k for k, v in PERTURBATIONS.items() if v[0] in robot.GEOMETRY_FIELDS]
            raise ValueError(f"{key.removeprefix('robot.')}: the arm ({type(robot).__name__}) "
                             f"has no {field}; its perturbation keys are {', '.join(mine)}")
        arr = np.array(changes.get(field, np.asarray(getattr(robot, field))), dtype=np.float64)
        if col is None:
            arr[joint - 1] += float(value) * scale
        else:
            arr[joint - 1, col] += float(value) * scale
        changes[field] = arr
    return robot.replace(**changes)


def _point_config(base, axes: Sequence[Axis], values: Mapping[str, Any]) -> experiment.Config:
    """A point's Config: the base built with the point's ordinary overrides, then the
    perturbations added to the built robot (the task re-checked against it)."""
    overrides, offsets = {}, {}
    for axis in axes:
        v = values[axis.name]
        if axis.perturbation:
            offsets[(axis.key, axis.joint)] = v
        else:
            overrides[axis.key] = v
    cfg = base.build(overrides)
    if offsets:
        try:
            robot = perturb(cfg.robot, offsets)
        except ValueError as exc:
            raise ValueError(f"robot.{exc}") from None
        try:
            cfg = dataclasses.replace(cfg, robot=robot)
        except ValueError as exc:
            raise ValueError(f"task.{exc}") from None
    return cfg


# ============================================================================ keys


def point_key(seed: int, index: int, random_numbers: str = "per_point"):
    """The PRNG key of point ``index``'s Monte Carlo: ``fold_in(key(seed), index)`` per point,
    ``key(seed)`` for common random numbers. Run r then draws from ``fold_in(that key, r)``, as
    `reliability.monte_carlo` does, so ``monte_carlo(..., key=point_key(seed, index))`` is the
    point's estimate."""
    k = jax.random.key(int(seed))
    return k if random_numbers == "common" else jax.random.fold_in(k, int(index))


@partial(jax.jit, static_argnames=("common",))
def _point_keys(seeds, indices, *, common):
    def one(seed, index):
        k = jax.random.key(seed)
        return k if common else jax.random.fold_in(k, index)
    return jax.vmap(one)(seeds, indices)


# ============================================================================ kernels


@jax.jit
def _plan_batch(robots, tasks_, models, settings):
    """The w = 0 paths of a batch of B points and what is measured on them.

    robots, tasks_, models: pytrees whose leaves have a leading axis B. Returns q (B, s+1, n)
    rad, margins {constraint: (B, ...)} (`planning.path_margins`) and mean_share (B, n): each
    joint's share of the path's linearised position-error variance (`explain`).
    """

    def one(robot, task, model):
        W = jnp.zeros((task.cycles, robot.n))
        path = planning.plan(robot, task, W, jnp.zeros(robot.n), settings)
        rows = path.q[1:]  # eq. 22: the cycles whose errors count
        std = joint_errors.joint_std_along(model, rows)
        share = explain.contributions(robot, rows, std)[2]
        return path.q, planning.path_margins(robot, task, path), share

    return jax.vmap(one)(robots, tasks_, models)


@partial(jax.jit, static_argnames=("sampling", "block"))
def _max_error_batch(robots, models, q_rows, keys, start, *, sampling, block):
    """Per-run maximum position errors (B, block) m of runs ``start .. start + block`` for a
    batch of B points: point b's run r draws from ``fold_in(keys[b], r)`` exactly as
    `reliability.monte_carlo` with ``key=keys[b]`` (the same draw function), so the result does
    not depend on the batch, the block or the start. q_rows (B, s, n) rad."""
    s, n = q_rows.shape[1:]
    shape = (n,) if sampling == "systematic" else (s, n)

    def one(robot, model, q, key):
        std = joint_errors.joint_std_along(model, q)
        z = rel.draws.chunk_normals(key, start, block, shape)
        return rel.max_position_error(robot, q, std, z, sampling)

    return jax.vmap(one)(robots, models, q_rows, keys)


@jax.jit
def _failure_batch(robots, models, q_rows, thresholds):
    """White-noise path failure probabilities (B, T) of the linearised error (exact for it:
    `rare_events.white_linearised_failure`, the Gaussian-ball quadrature per cycle) at each
    point's thresholds (B, T) m. q_rows (B, s, n) rad."""

    def one(robot, model, q, thr):
        std = joint_errors.joint_std_along(model, q)
        return jax.vmap(lambda t: rare_events.white_linearised_failure(robot, q, std, t))(thr)

    return jax.vmap(one)(robots, models, q_rows, thresholds)


# What the P_f columns hold per sampling (`_failure_columns`).
P_F_METHOD = "linearised_quadrature"
# Below this the white quadrature's float64 sum underflows to 0: P_f is then written as the
# bound ``0 <= P_f < P_F_FLOOR`` (every cycle's exceedance is below the smallest normal
# float64, about 2.2e-308, and a path has far fewer than 1e7 cycles).
P_F_FLOOR = 1e-300
# The quadrature's relative accuracy, worst case (a singular covariance: gaussian_ball).
P_F_QUADRATURE_REL = 1e-5


def _failure_columns(robots, models, q_rows, thr, sampling, requested=True):
    """The P_f columns of a batch: (p_f, ci_low, ci_high, method, reason), each (B, T) or a
    list of B lists of T strings; empty with the reason unless ``requested`` (the
    ``"failure_probability"`` stage). White errors: the exact failure probability of the
    linearised position error (one quadrature per cycle; cycles are independent), its interval
    the quadrature's accuracy; plain Monte Carlo cannot reach these tails (its interval at 0
    failures is ``[0, 3.7 / runs]``). Other samplings: empty (NaN) with the reason."""
    B, T = thr.shape
    if not requested:
        reason = ('stage failure_probability not requested: add it to stages (about 2.5x the '
                  'baseline\'s Monte Carlo time per point, docs/performance.md)')
        nan = np.full((B, T), math.nan)
        return nan, nan, nan, [[""] * T] * B, [[reason] * T] * B
    if sampling != "white":
        reason = (f"sampling {sampling}: the cycles' errors are correlated, so no per-point "
                  f"closed form; rare_events.failure_probability estimates it (importance "
                  f"sampling, seconds per point)")
        nan = np.full((B, T), math.nan)
        return nan, nan, nan, [[""] * T] * B, [[reason] * T] * B
    p = np.asarray(_failure_batch(robots, models, q_rows, jnp.asarray(thr)), dtype=np.float64)
    low = p * (1.0 - P_F_QUADRATURE_REL)
    high = np.minimum(p * (1.0 + P_F_QUADRATURE_REL), 1.0)
    under = p < P_F_FLOOR
    low[under], high[under] = 0.0, P_F_FLOOR
    reason = [[f"below {P_F_FLOOR:g}: underflows float64, written as the bound [0, "
               f"{P_F_FLOOR:g}]" if u else "" for u in row] for row in under]
    return p, low, high, [[P_F_METHOD] * T] * B, reason


def _stack(trees):
    """Trees with identical structure stacked leaf by leaf, (B, ...) numpy. Points of a sweep
    share most leaves (one robot object, one task): each distinct leaf is copied to the host
    once."""
    host: dict = {}

    def to_host(x):
        key = id(x)
        if key not in host:
            host[key] = (x, np.asarray(x))  # keep x alive so its id is not reused
        return host[key][1]

    return jax.tree_util.tree_map(lambda *xs: np.stack([to_host(x) for x in xs]), *trees)


def _normal_model(model, n):
    """The error model with every leaf (n,) float64, so models given as scalars and as
    per-joint lists stack into one batch."""
    leaves, treedef = jax.tree_util.tree_flatten(model)
    if isinstance(model, joint_errors.QuadraticErrorModel):
        leaves = [np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)) for x in leaves]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _signature(cfg: experiment.Config, model) -> tuple:
    """What must agree for points to share compiled programs: tree structures (the static
    fields: convention, duration, cycle, orientation convention), leaf shapes, the planner's
    static settings, sampling and runs."""
    trees = (cfg.robot, cfg.task, model)
    shapes = tuple(np.shape(x) for x in jax.tree_util.tree_leaves(trees))
    return (jax.tree_util.tree_structure(trees), shapes, cfg.optimizer.mode,
            cfg.optimizer.h_unit, cfg.reliability.sampling, cfg.reliability.runs)


def _max_errors(robots, models, q_rows, keys, sampling, runs, batch) -> np.ndarray:
    """(B, runs) per-run maxima, by the Monte Carlo's own chunk driver: blocks of at most
    `reliability.driver.CHUNK_ELEMENTS` draws across the batch (memory does not grow with
    runs), one compiled program for every block."""
    cycles, joints = q_rows.shape[1:]
    block = rel.driver.default_chunk(runs, cycles, joints, batch)
    return np.asarray(rel.driver.run_chunks(
        lambda start: _max_error_batch(robots, models, q_rows, keys, start, sampling=sampling,
                                       block=block), runs, block))


class _Measured(NamedTuple):
    successes: np.ndarray  # (B, T) int
    ci_low: np.ndarray     # (B, T)
    ci_high: np.ndarray    # (B, T)
    matched: np.ndarray    # (B,) m


def _measure(maxima, thresholds, cfgs) -> _Measured:
    """Counts under each threshold (strict, eq. 1), Clopper-Pearson intervals and matched
    thresholds of a batch's maxima (B, runs); thresholds (B, T). The intervals are computed on
    the whole (B, T) batch, padding included, so their compiled shape never depends on how
    many points are real."""
    runs = maxima.shape[1]
    srt = np.sort(maxima, axis=1)
    k = np.stack([np.searchsorted(m, t, side="left") for m, t in zip(srt, thresholds)])
    low = np.empty(k.shape)
    high = np.empty(k.shape)
    confs = np.array([c.reliability.confidence for c in cfgs])
    for conf in np.unique(confs):
        lo, hi = rel.clopper_pearson(k, runs, float(conf))
        sel = confs == conf
        low[sel], high[sel] = np.asarray(lo)[sel], np.asarray(hi)[sel]
    matched = np.array([rel.matched_threshold(m, c.reliability.matched_reliability).threshold_m
                        for m, c in zip(maxima, cfgs)])
    return _Measured(k.astype(np.int64), low, high, matched)


# ============================================================================ chunks


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Points ``first .. first + len(values) - 1`` of a study, with everything `run_chunk`
    needs (picklable: it is what a Dask task carries)."""

    index: int
    first: int
    values: tuple
    base: Any
    axes: tuple
    stages: tuple
    thresholds_m: tuple | None
    batch: int
    random_numbers: str


class ChunkResult(NamedTuple):
    """A chunk's rows as columns ``{name: list}`` (`columns` order), its compute time in
    seconds and the worker (``host:pid``) that ran it."""

    index: int
    columns: dict
    seconds: float
    worker: str


def columns(axes: Sequence[Axis], stages: Sequence[str], n: int) -> dict[str, str]:
    """The table's columns ``{name: dtype}`` for ``n`` joints, in order: point, the axis
    values, threshold_m, reliability, ci_low, ci_high, successes, runs, matched_threshold_m,
    violations, the failure probability p_f with p_f_ci_low, p_f_ci_high, p_f_method and
    p_f_reason (`_failure_columns`: the failure_probability stage and white errors; empty with
    the reason otherwise),
    share_j1..share_jn, and with the gradient stage gradient_reliability,
    gradient_ci_low, gradient_ci_high, gradient_successes, gradient_violations,
    gradient_total_z, gradient_steps."""
    out = {"point": "int"}
    for a in axes:
        for c in a.columns():
            out[c] = a.dtype
    out.update({"threshold_m": "float", "reliability": "float", "ci_low": "float",
                "ci_high": "float", "successes": "int", "runs": "int",
                "matched_threshold_m": "float", "violations": "int"})
    out.update({"p_f": "float", "p_f_ci_low": "float", "p_f_ci_high": "float",
                "p_f_method": "str", "p_f_reason": "str"})
    out.update({f"share_j{j + 1}": "float" for j in range(n)})
    if "gradient" in stages:
        out.update({"gradient_reliability": "float", "gradient_ci_low": "float",
                    "gradient_ci_high": "float", "gradient_successes": "int",
                    "gradient_violations": "int", "gradient_total_z": "float",
                    "gradient_steps": "int"})
    return out


def _gradient(cfg: experiment.Config):
    """The ``"gradient"`` stage of one point: gradient descent on Z from w = 0 inside the
    tracking-feasible interval (experiment's stage 3 without the paper procedure's start).
    Returns (path, total Z, steps)."""
    o = cfg.optimizer
    problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=o.mode,
                                    reduction=o.reduction, h_unit=o.h_unit)
    interval = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                          theta_tilde=problem.theta_tilde,
                                          constraints=("tracking",))
    descent = optimize.gradient_descent(problem, 0.0, per_joint=o.per_joint,
                                        max_steps=o.max_steps,
                                        interval=(interval.low, interval.high))
    return descent.evaluation.path, float(descent.evaluation.total_z), int(descent.steps)


def run_chunk(chunk: Chunk) -> ChunkResult:
    """Evaluate a chunk's points (module docstring): pure, deterministic per point.

    Points are grouped by `_signature`; each group is cut into batches of ``chunk.batch``
    points (the last padded with copies of its last point), planned and measured by the
    jitted batch kernels.
    """
    t0 = time.perf_counter()
    n_pts = len(chunk.values)
    cfgs = []
    for i, v in enumerate(chunk.values):
        try:
            cfgs.append(_point_config(chunk.base, chunk.axes, v))
        except ValueError as exc:  # a combination of valid axis values that is not
            raise StudyError(f"point {chunk.first + i} {_show(v)}: {exc}") from None
    models = [_normal_model(c.error_model, c.robot.n) for c in cfgs]
    groups: dict = {}
    for i, (c, m) in enumerate(zip(cfgs, models)):
        groups.setdefault(_signature(c, m), []).append(i)
    per_point: list = [None] * n_pts
    B = chunk.batch
    for members in groups.values():
        for lo in range(0, len(members), B):
            real = members[lo:lo + B]
            lanes = real + [real[-1]] * (B - len(real))
            per_real = _run_batch(chunk, [cfgs[i] for i in lanes], [models[i] for i in lanes],
                                  [chunk.first + i for i in lanes], len(real))
            for i, result in zip(real, per_real):
                per_point[i] = result
    n_max = max(c.robot.n for c in cfgs)
    cols = {name: [] for name in columns(chunk.axes, chunk.stages, n_max)}
    for i, (values, res) in enumerate(zip(chunk.values, per_point)):
        thr = res["threshold_m"]
        for t in range(len(thr)):
            cols["point"].append(chunk.first + i)
            for a in chunk.axes:
                v = values[a.name]
                if a.width is None:
                    cols[a.name].append(v)
                else:
                    for k, x in enumerate(v):
                        cols[f"{a.name}[{k}]"].append(x)
            for name in ("threshold_m", "reliability", "ci_low", "ci_high", "successes",
                         "p_f", "p_f_ci_low", "p_f_ci_high", "p_f_method", "p_f_reason"):
                cols[name].append(res[name][t])
            for name in ("runs", "matched_threshold_m", "violations"):
                cols[name].append(res[name])
            share = res["share"]
            for j in range(n_max):
                cols[f"share_j{j + 1}"].append(float(share[j]) if j < len(share) else math.nan)
            if "gradient" in chunk.stages:
                for name in ("reliability", "ci_low", "ci_high", "successes"):
                    cols[f"gradient_{name}"].append(res[f"gradient_{name}"][t])
                for name in ("violations", "total_z", "steps"):
                    cols[f"gradient_{name}"].append(res[f"gradient_{name}"])
    return ChunkResult(chunk.index, cols, time.perf_counter() - t0,
                       f"{socket.gethostname()}:{os.getpid()}")


def _run_batch(chunk: Chunk, cfgs, models, indices, n_real) -> list[dict]:
    """One batch of B points (padded): plan, measure, summarise; the real points' results."""
    c0 = cfgs[0]
    robots = _stack([c.robot for c in cfgs])
    task_batch = _stack([c.task for c in cfgs])
    model_batch = _stack(models)
    settings = planning.PlanSettings(c0.optimizer.mode, c0.optimizer.h_unit)
    q, margins, share = _plan_batch(robots, task_batch, model_batch, settings)
    q = np.asarray(q)
    margins = {k: np.asarray(v) for k, v in margins.items()}
    share = np.asarray(share)
    seeds = np.array([c.reliability.seed for c in cfgs], dtype=np.int64)
    keys = _point_keys(seeds, np.asarray(indices, dtype=np.int64),
                       common=chunk.random_numbers == "common")
    if chunk.thresholds_m is not None:
        thr = np.tile(np.asarray(chunk.thresholds_m), (len(cfgs), 1))
    else:
        thr = np.array([[c.reliability.threshold_m] for c in cfgs])
    sampling, runs = c0.reliability.sampling, c0.reliability.runs
    maxima = _max_errors(robots, model_batch, jnp.asarray(q[:, 1:]), keys, sampling, runs,
                         chunk.batch)
    m = _measure(maxima, thr, cfgs)
    p_f, p_low, p_high, p_method, p_reason = _failure_columns(
        robots, model_batch, jnp.asarray(q[:, 1:]), thr, sampling,
        "failure_probability" in chunk.stages)
    out = []
    for b in range(n_real):
        v = planning.violations({k: x[b] for k, x in margins.items()})
        out.append({"threshold_m": thr[b].tolist(), "successes": m.successes[b].tolist(),
                    "reliability": (m.successes[b] / runs).tolist(),
                    "ci_low": m.ci_low[b].tolist(), "ci_high": m.ci_high[b].tolist(),
                    "p_f": p_f[b].tolist(), "p_f_ci_low": p_low[b].tolist(),
                    "p_f_ci_high": p_high[b].tolist(), "p_f_method": list(p_method[b]),
                    "p_f_reason": list(p_reason[b]),
                    "runs": int(runs), "matched_threshold_m": float(m.matched[b]),
                    "violations": len(v), "share": share[b].tolist()})
    if "gradient" in chunk.stages:
        found = [_gradient(c) for c in cfgs[:n_real]]
        paths = [f[0] for f in found]
        q_grad = np.stack([np.asarray(p.q[1:]) for p in paths]
                          + [np.asarray(paths[-1].q[1:])] * (len(cfgs) - n_real))
        gmax = _max_errors(robots, model_batch, jnp.asarray(q_grad), keys, sampling, runs,
                           chunk.batch)
        g = _measure(gmax, thr, cfgs)
        for b, (path, total_z, steps) in enumerate(found):
            cfg = cfgs[b]
            out[b].update({
                "gradient_successes": g.successes[b].tolist(),
                "gradient_reliability": (g.successes[b] / runs).tolist(),
                "gradient_ci_low": g.ci_low[b].tolist(), "gradient_ci_high": g.ci_high[b].tolist(),
                "gradient_violations": len(planning.constraint_report(cfg.robot, cfg.task, path)),
                "gradient_total_z": total_z, "gradient_steps": steps})
    return out


# ============================================================================ memory


def memory_estimate(study: Study, base: experiment.Config) -> dict:
    """Bytes a study needs, roughly: ``chunk`` (one batch's paths, draws and maxima on one
    process) and ``table`` (the assembled table on the client, with its CSV text)."""
    B, n, s = study.batch, base.robot.n, base.task.cycles
    runs = max([base.reliability.runs] + [int(v) for a in study.axes
                                          if a.key == "reliability.runs" for v in a.levels()])
    T = 1 if study.thresholds_m is None else len(study.thresholds_m)
    block = rel.driver.default_chunk(runs, s, n, B)
    chunk = (8 * B * (s + 1) * (12 * n + 40)      # paths, Jacobians, margins
             + 8 * 6 * B * block * s * n          # a block's draws and sines
             + 8 * 4 * B * runs                    # the maxima, sorted copies
             + 64 * study.chunk_size * T * (len(study.axes) + n + 20))
    ncols = len(columns(study.axes, study.stages, n))
    table = study.n_points * T * ncols * (8 + 24)  # arrays + CSV text
    return {"chunk": int(chunk), "table": int(table)}


def check_memory(study: Study, base: experiment.Config, memory_gb: float) -> None:
    """Refuse a study whose chunk or table would not fit in ``memory_gb`` GiB, naming the key
    to change (`StudyError`)."""
    est = memory_estimate(study, base)
    limit = float(memory_gb) * 2**30
    gib = {k: v / 2**30 for k, v in est.items()}
    if est["chunk"] > limit:
        runs_axis = [i for i, a in enumerate(study.axes) if a.key == "reliability.runs"]
        key = f"axis[{runs_axis[0]}] reliability.runs" if runs_axis else "base.reliability.runs"
        raise StudyError(f"{key}: a chunk of {study.batch} points needs about "
                         f"{gib['chunk']:.3g} GiB > memory_gb {memory_gb:g}; lower the runs or "
                         f"batch")
    if est["table"] > limit:
        if study.design.kind == "grid":
            sizes = [a.num if a.values is None else len(a.values) for a in study.axes]
            i = int(np.argmax(sizes))
            raise StudyError(f"axis[{i}] {study.axes[i].name}: the grid ("
                             f"{' x '.join(map(str, sizes))} = {study.n_points:,} points) needs "
                             f"about {gib['table']:.3g} GiB for its table > memory_gb "
                             f"{memory_gb:g}; use fewer levels or a random/lhs design")
        raise StudyError(f"design.size: {study.n_points:,} points need about "
                         f"{gib['table']:.3g} GiB for the table > memory_gb {memory_gb:g}")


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
        elif self.out.is_dir() and any(self.out.iterdir()) and not force:
            raise StudyError(f"out: {self.out} is not empty and holds no study (no spec.json); "
                             f"use force to start over there")
        if force and self.out.is_dir():
            shutil.rmtree(self.chunks, ignore_errors=True)
            for p in [*(self.out / f for f in FILES), *self.out.glob("study_*.png")]:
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


# ============================================================================ the table


def assemble(results: Sequence[ChunkResult], schema: Mapping[str, str]) -> dict:
    """The table ``{column: numpy array}`` from chunk results in chunk order (ints int64,
    floats float64, strings str, booleans bool)."""
    table = {}
    for name, kind in schema.items():
        vals = [v for r in results for v in r.columns[name]]
        if kind == "float":
            table[name] = np.array([float(v) for v in vals], dtype=np.float64)
        elif kind == "int":
            table[name] = np.array(vals, dtype=np.int64)
        elif kind == "bool":
            table[name] = np.array(vals, dtype=bool)
        else:
            table[name] = np.array(vals, dtype=str)
    return table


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


# ============================================================================ execution


def _in_process(chunks, on_result):
    for chunk in chunks:
        on_result(run_chunk(chunk))


# Seconds to wait for a Dask scheduler given by address before saying it is unreachable.
SCHEDULER_TIMEOUT_S = 10.0


def _connect(workers, scheduler):
    """A Dask client: on a new local cluster of ``workers`` processes, or on the scheduler at
    ``scheduler`` (refused with `StudyError` naming the address when it does not answer within
    `SCHEDULER_TIMEOUT_S`). Returns (client, cluster or None)."""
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
        return distributed.Client(scheduler, timeout=SCHEDULER_TIMEOUT_S), None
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


def _eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def run(spec: Mapping, *, workers: int | None = None, scheduler: str | None = None,
        out=None, progress: Progress | None = None, force: bool = False,
        memory_gb: float = 8.0, write: Callable[[Path, bytes], None] | None = None) -> dict:
    """Run a study and return its table ``{column: numpy array}``, one row per (point,
    threshold), points in index order (`columns` lists them).

    spec: see `parse` and docs/study.md. workers: a local Dask cluster of that many worker
    processes; scheduler: the address of a running one; neither: in this process (no Dask).
    out: a directory for spec.json, chunks/ and the final study.csv, study.parquet (pyarrow)
    and study.json; an existing one with the same spec is continued (finished chunks are read
    back, not recomputed), one with another spec refused unless ``force``. progress:
    ``progress(points done, points, note)`` after each chunk. memory_gb: refuse a study that
    would not fit (`check_memory`). write: ``write(path, bytes)``, atomic (default: the
    library's own). Errors in the spec or ``out`` raise `StudyError` before anything runs.
    """
    t0 = time.perf_counter()
    study = parse(spec)
    if workers is not None and scheduler is not None:
        raise StudyError("workers: give workers or scheduler, not both")
    if workers is not None:
        _check_int("workers", workers, 1)
    study.validate(memory_gb)
    client = cluster = None
    if workers is not None or scheduler is not None:
        # Before any file: an unreachable scheduler leaves nothing behind.
        client, cluster = _connect(workers, scheduler)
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
    results: dict[int, ChunkResult] = {}
    if store is not None:
        store.prepare(described, force)
        for i in sorted(store.finished()):
            r = store.load(i) if i < study.n_chunks else None
            if r is not None:
                results[i] = r
    resumed = len(results)
    total = study.n_points
    size = study.chunk_size

    def points_in(i):
        return min(size, total - i * size)

    state = {"done": sum(points_in(i) for i in results), "new": 0, "t": time.perf_counter()}

    def on_result(r: ChunkResult):
        if store is not None:
            store.save(r)
        results[r.index] = r
        state["done"] += points_in(r.index)
        state["new"] += points_in(r.index)
        if progress is None:
            return
        now = time.perf_counter()
        if "first" not in state:
            # The first chunk pays the compilation: its pace makes an upper bound.
            state["first"] = (now, state["new"])
            elapsed = now - state["t"]
            rate = state["new"] / elapsed if elapsed > 0 else math.inf
            left = (total - state["done"]) / rate if rate > 0 else math.inf
            progress(state["done"], total, f"study: {state['done']}/{total} points, first "
                     f"chunk in {_eta(elapsed)} (compilation included), at most about "
                     f"{_eta(left)} left")
            return
        t_first, n_first = state["first"]
        elapsed = now - t_first
        rate = (state["new"] - n_first) / elapsed if elapsed > 0 else math.inf
        left = (total - state["done"]) / rate if rate > 0 else math.inf
        progress(state["done"], total, f"study: {state['done']}/{total} points, "
                 f"{rate:.3g} points/s, {_eta(left)} left")

    todo = (study.chunk(i) for i in range(study.n_chunks) if i not in results)
    if progress is not None:
        progress(state["done"], total, f"study: {state['done']}/{total} points"
                 + (f" ({resumed} chunks resumed)" if resumed else ""))
    if state["done"] < total:
        if client is None:
            _in_process(todo, on_result)
        else:
            _on_dask(todo, on_result, client, workers)
    ordered = [results[i] for i in range(study.n_chunks)]
    n_max = max(len([c for c in r.columns if c.startswith("share_j")]) for r in ordered)
    schema = columns(study.axes, study.stages, n_max)
    table = assemble(ordered, schema)
    if store is not None:
        w = store.write
        w(store.out / "study.csv", csv_bytes(table))
        pq = parquet_bytes(table)
        if pq is not None:
            w(store.out / "study.parquet", pq)
        meta = {"spec": described, "points": total, "rows": int(len(table["point"])),
                "chunks": study.n_chunks, "resumed_chunks": resumed,
                "columns": schema, "versions": versions(),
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


__all__ = ["run", "parse", "run_chunk", "point_key", "perturb", "columns", "assemble",
           "memory_estimate", "check_memory", "first_difference", "csv_bytes",
           "parquet_bytes", "Study", "Axis", "Design", "Chunk", "ChunkResult", "ChunkStore",
           "ConfigBuilder", "Builder", "StudyError", "PERTURBATIONS", "STAGES", "DESIGNS"]
