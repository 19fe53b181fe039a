"""The run configuration of `mrel-jax reproduce`: the paper preset, TOML files, overrides.

A configuration has five tables: ``[robot]``, ``[task]``, ``[error_model]``, ``[reliability]``
and ``[optimiser]`` (the embedded preset ``mrel_jax/presets/paper.toml`` documents every key). A
user file is read on top of the preset: its ``[robot]`` and ``[task]``, when present, replace the
preset's as a whole (a robot or a task is one thing: a new DH table must not inherit the paper
arm's limits); in the other tables each key given replaces the preset's. Command-line overrides
(dotted keys, ``"reliability.runs"``) come last.

`load` validates everything, including that the task fits the robot (`tasks.check_task`), before
anything is computed: every problem is a `ConfigError` (a ``ValueError``) whose message starts with
the offending key, ``"task.dt_s: ..."``, or the command-line flag that set it.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import errors, objective, planning, reliability, robots, tasks
from .robot import DHRobot

SECTIONS = ("robot", "task", "error_model", "reliability", "optimiser")
OPTIONAL_SECTIONS = ("beyond",)
# Tables a user file replaces whole; the others merge key by key.
WHOLE_TABLES = ("robot", "task")
PRESET = "paper.toml"


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the key (``"robot.a: ..."``)."""


@dataclasses.dataclass(frozen=True)
class ReliabilitySettings:
    """Monte Carlo settings (eq. 1). threshold_m, curve_min_m, curve_max_m in metres (the curve
    bounds None: span the runs' maximum errors); matched_reliability and confidence in (0, 1)."""

    threshold_m: float
    matched_reliability: float
    runs: int
    seed: int
    sampling: str
    confidence: float
    curve_points: int
    curve_min_m: float | None = None
    curve_max_m: float | None = None


@dataclasses.dataclass(frozen=True)
class OptimiserSettings:
    """`optimize.make_problem` / `optimize.optimise` settings."""

    mode: str
    reduction: str
    h_unit: str
    n_sweep: int
    max_steps: int
    per_joint: bool


@dataclasses.dataclass(frozen=True)
class BeyondSettings:
    """Issue 8's stages (`soft_reliability`, `free_path`): whether to run them and their sizes."""

    enabled: bool = True
    train_runs: int = 128
    max_steps: int = 60
    basis: int = 6
    width_fraction: float = 0.1


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A validated configuration. ``tables`` is the merged TOML-level mapping (plain Python,
    after overrides), kept for the record; ``source`` says where it came from."""

    robot: DHRobot
    task: tasks.Task
    error_model: errors.QuadraticErrorModel
    reliability: ReliabilitySettings
    optimiser: OptimiserSettings
    tables: dict
    source: str
    beyond: BeyondSettings = BeyondSettings()


# --------------------------------------------------------------------------- reading


def preset_tables() -> dict:
    """The embedded paper preset as TOML tables (read with importlib.resources)."""
    text = importlib.resources.files("mrel_jax").joinpath("presets", PRESET).read_text("utf-8")
    return tomllib.loads(text)


def read_toml(path: str | Path) -> dict:
    """A TOML file's tables; a missing or malformed file is a `ConfigError` naming it."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"--config: {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"--config: {path} is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {path} is not valid TOML ({exc})") from None


def merge(base: Mapping, user: Mapping) -> dict:
    """``user`` on top of ``base`` (see the module docstring). Unknown tables are rejected."""
    out = {k: dict(v) for k, v in base.items()}
    for name, table in user.items():
        if name not in SECTIONS + OPTIONAL_SECTIONS:
            what = "table" if isinstance(table, Mapping) else "top-level key"
            raise ConfigError(f"{name}: unknown {what} (allowed tables: "
                              f"{', '.join(SECTIONS + OPTIONAL_SECTIONS)})")
        if not isinstance(table, Mapping):
            raise ConfigError(f"{name}: must be a table ([{name}]), got {type(table).__name__}")
        out[name] = dict(table) if name in WHOLE_TABLES else {**out.get(name, {}), **table}
    return out


def apply_overrides(tables: Mapping, overrides: Mapping[str, Any]) -> dict:
    """Set dotted keys (``{"reliability.runs": 50}``); values of None are skipped."""
    out = {k: dict(v) for k, v in tables.items()}
    for dotted, value in overrides.items():
        if value is None:
            continue
        section, key = dotted.split(".", 1)
        out.setdefault(section, {})[key] = value
    return out


def load(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None, *,
         flags: Mapping[str, str] | None = None) -> RunConfig:
    """Read, merge and validate a configuration (the preset alone when ``path`` is None).

    overrides: dotted keys to set last. flags: dotted key -> the command-line flag that set it,
    so that an error names the flag (``"--runs (reliability.runs): ..."``).
    """
    tables = preset_tables()
    source = f"preset {PRESET}"
    if path is not None:
        tables = merge(tables, read_toml(path))
        source = f"{path} (on top of preset {PRESET})"
    tables = apply_overrides(tables, overrides or {})
    given = {k for k, v in (overrides or {}).items() if v is not None}
    try:
        return build(tables, source)
    except ConfigError as exc:
        msg = str(exc)
        key = msg.split(":", 1)[0]
        if flags and key in flags and key in given:
            msg = f"{flags[key]} ({key}):{msg.split(':', 1)[1]}"
            raise ConfigError(msg) from None
        raise


# --------------------------------------------------------------------------- validation


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(section, key, v, *, low=None, high=None, low_open=False, high_open=False):
    name = f"{section}.{key}"
    if not _is_number(v):
        raise ConfigError(f"{name}: must be a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{name}: must be finite, got {v!r}")
    if low is not None and (v <= low if low_open else v < low):
        raise ConfigError(f"{name}: must be {'>' if low_open else '>='} {low:g}, got {v:g}")
    if high is not None and (v >= high if high_open else v > high):
        raise ConfigError(f"{name}: must be {'<' if high_open else '<='} {high:g}, got {v:g}")
    return v


def _integer(section, key, v, *, low):
    name = f"{section}.{key}"
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{name}: must be an integer, got {type(v).__name__} {v!r}")
    if v < low:
        raise ConfigError(f"{name}: must be >= {low}, got {v}")
    return int(v)


def _choice(section, key, v, allowed):
    name = f"{section}.{key}"
    if not isinstance(v, str):
        raise ConfigError(f"{name}: must be a string, one of {', '.join(allowed)}; got {v!r}")
    if v not in allowed:
        raise ConfigError(f"{name}: must be one of {', '.join(allowed)}; got {v!r}")
    return v


def _boolean(section, key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{section}.{key}: must be true or false, got {v!r}")
    return v


def _check_keys(section, table, allowed, required=()):
    for k in table:
        if k not in allowed:
            raise ConfigError(f"{section}.{k}: unknown key (allowed: {', '.join(allowed)})")
    for k in required:
        if k not in table:
            raise ConfigError(f"{section}.{k}: required key missing")


def _prefixed(section: str, exc: ValueError, rename: Mapping[str, str] | None = None) -> ConfigError:
    """A library ``"field: reason"`` message as ``"section.field: reason"``."""
    msg = str(exc)
    field, sep, rest = msg.partition(":")
    if not sep or " " in field.strip():
        return ConfigError(f"{section}: {msg}")
    field = field.strip()
    field = (rename or {}).get(field, field)
    return ConfigError(f"{section}.{field}:{rest}")


def build_robot(table: Mapping) -> DHRobot:
    """``[robot]``: ``preset`` (+ ``convention``) or a DH table for `DHRobot.from_dict`."""
    table = dict(table)
    if "preset" in table:
        preset = table["preset"]
        _choice("robot", "preset", preset, tuple(robots.PRESETS))
        extra = sorted(set(table) - {"preset", "convention"})
        if extra:
            raise ConfigError(f"robot.{extra[0]}: unknown key with robot.preset (a preset takes "
                              f"only convention; give a preset or a full DH table, not both)")
        if preset == "paper_arm":
            conv = _choice("robot", "convention", table.get("convention", "standard"),
                           ("standard", "modified"))
            return robots.paper_arm(conv)
        if table.get("convention", "modified") != "modified":
            raise ConfigError(f"robot.convention: the panda preset is modified DH only, got "
                              f"{table['convention']!r}")
        return robots.PRESETS[preset]()
    if not table:
        raise ConfigError("robot.preset: required key missing (or give a full DH table)")
    try:
        return DHRobot.from_dict(table)
    except ValueError as exc:
        raise _prefixed("robot", exc) from None


_TASK_KEYS = ("q0_deg", "q0", "target_position_m", "target_angles_rad", "target_angles_deg",
              "duration_s", "accel_time_s", "dt_s", "orientation_convention",
              "tracking_tolerance_m", "cycles")


def build_task(table: Mapping, robot: DHRobot) -> tasks.Task:
    """``[task]`` (`Task.from_dict` keys), checked against the robot (`tasks.check_task`)."""
    table = dict(table)
    _check_keys("task", table, _TASK_KEYS)
    for k in ("duration_s", "accel_time_s", "dt_s", "tracking_tolerance_m"):
        if k in table:
            _number("task", k, table[k], low=0.0, low_open=True)
    if "orientation_convention" in table and not isinstance(table["orientation_convention"], str):
        raise ConfigError(f"task.orientation_convention: must be a string, got "
                          f"{table['orientation_convention']!r}")
    # The library names the fields it builds (q0, target_position); name the key the user wrote.
    rename = {"q0": "q0_deg" if "q0_deg" in table else "q0",
              "target_position": "target_position_m",
              "target_angles": "target_angles_deg" if "target_angles_deg" in table
              else "target_angles_rad"}
    for key in ("q0_deg", "q0", "target_position_m", "target_angles_rad", "target_angles_deg"):
        if key in table:
            v = table[key]
            if not isinstance(v, list) or not all(_is_number(x) for x in v):
                raise ConfigError(f"task.{key}: must be a list of numbers, got {v!r}")
    try:
        task = tasks.Task.from_dict(table)
    except ValueError as exc:
        raise _prefixed("task", exc, rename) from None
    try:
        tasks.check_task(robot, task)
    except ValueError as exc:
        raise _prefixed("task", exc, rename) from None
    return task


_ERROR_KEYS = ("kind", "coeff_per_deg2", "const_deg", "center_deg")


def build_error_model(table: Mapping, robot: DHRobot) -> errors.QuadraticErrorModel:
    """``[error_model]``: eq. 23's quadratic, each coefficient a scalar or one per joint.
    ``coeff_per_deg2`` and ``const_deg`` must be >= 0, so the std is never negative."""
    table = dict(table)
    _check_keys("error_model", table, _ERROR_KEYS, required=("coeff_per_deg2", "const_deg"))
    _choice("error_model", "kind", table.get("kind", "quadratic"), ("quadratic",))
    kw = {}
    for key in ("coeff_per_deg2", "const_deg", "center_deg"):
        if key not in table:
            continue
        v = table[key]
        name = f"error_model.{key}"
        values = v if isinstance(v, list) else [v]
        if isinstance(v, list) and len(v) != robot.n:
            raise ConfigError(f"{name}: expected a number or {robot.n} values (one per joint), "
                              f"got {len(v)}")
        for x in values:
            _number("error_model", key, x)
        arr = np.asarray(values if isinstance(v, list) else v, dtype=np.float64)
        if key != "center_deg" and np.any(arr < 0):
            what = "a standard deviation" if key == "const_deg" else "the std's curvature"
            raise ConfigError(f"{name}: must be >= 0 ({what} in degrees; a negative value gives "
                              f"a negative std), got {np.min(arr):g}")
        kw[key] = arr
    try:
        model = errors.QuadraticErrorModel(**kw)
    except ValueError as exc:
        raise _prefixed("error_model", exc) from None
    # Belt and braces: the std over every joint's range must be >= 0 (it is, given the checks).
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    grid = lo[None, :] + np.linspace(0.0, 1.0, 65)[:, None] * (hi - lo)[None, :]
    std = np.asarray(errors.joint_std_along(model, grid))
    if not np.all(std >= 0):
        raise ConfigError("error_model.const_deg: the std is negative somewhere in the joint range")
    return model


_RELIABILITY_KEYS = ("threshold_m", "matched_reliability", "runs", "seed", "sampling",
                     "confidence", "curve_points", "curve_min_m", "curve_max_m")


def build_reliability(table: Mapping) -> ReliabilitySettings:
    s = "reliability"
    table = dict(table)
    _check_keys(s, table, _RELIABILITY_KEYS,
                required=("threshold_m", "matched_reliability", "runs", "seed", "sampling",
                          "confidence", "curve_points"))
    lo = _number(s, "curve_min_m", table["curve_min_m"], low=0.0, low_open=True) \
        if "curve_min_m" in table else None
    hi = _number(s, "curve_max_m", table["curve_max_m"], low=0.0, low_open=True) \
        if "curve_max_m" in table else None
    if lo is not None and hi is not None and not hi > lo:
        raise ConfigError(f"{s}.curve_max_m: must be > curve_min_m = {lo:g}, got {hi:g}")
    return ReliabilitySettings(
        threshold_m=_number(s, "threshold_m", table["threshold_m"], low=0.0, low_open=True),
        matched_reliability=_number(s, "matched_reliability", table["matched_reliability"],
                                    low=0.0, high=1.0, low_open=True, high_open=True),
        # At least 2 runs: the density of the maximum error needs a spread.
        runs=_integer(s, "runs", table["runs"], low=2),
        seed=_integer(s, "seed", table["seed"], low=0),
        sampling=_choice(s, "sampling", table["sampling"], reliability.SAMPLINGS),
        confidence=_number(s, "confidence", table["confidence"], low=0.0, high=1.0,
                           low_open=True, high_open=True),
        curve_points=_integer(s, "curve_points", table["curve_points"], low=2),
        curve_min_m=lo, curve_max_m=hi,
    )


_OPTIMISER_KEYS = ("mode", "reduction", "h_unit", "n_sweep", "max_steps", "per_joint")


def build_optimiser(table: Mapping) -> OptimiserSettings:
    s = "optimiser"
    table = dict(table)
    _check_keys(s, table, _OPTIMISER_KEYS, required=_OPTIMISER_KEYS)
    return OptimiserSettings(
        mode=_choice(s, "mode", table["mode"], planning.MODES),
        reduction=_choice(s, "reduction", table["reduction"], objective.REDUCTIONS),
        h_unit=_choice(s, "h_unit", table["h_unit"], tuple(planning.H_UNITS)),
        n_sweep=_integer(s, "n_sweep", table["n_sweep"], low=3),
        max_steps=_integer(s, "max_steps", table["max_steps"], low=1),
        per_joint=_boolean(s, "per_joint", table["per_joint"]),
    )


def build(tables: Mapping, source: str = "") -> RunConfig:
    """Validate merged tables into a `RunConfig` (see the module docstring)."""
    for name in tables:
        if name not in SECTIONS + OPTIONAL_SECTIONS:
            raise ConfigError(
                f"{name}: unknown table (allowed: {', '.join(SECTIONS + OPTIONAL_SECTIONS)})")
    for name in SECTIONS:
        if name not in tables:
            raise ConfigError(f"{name}: table missing")
        if not isinstance(tables[name], Mapping):
            raise ConfigError(f"{name}: must be a table ([{name}])")
    robot = build_robot(tables["robot"])
    task = build_task(tables["task"], robot)
    model = build_error_model(tables["error_model"], robot)
    rel = build_reliability(tables["reliability"])
    opt = build_optimiser(tables["optimiser"])
    beyond = build_beyond(tables.get("beyond", {}))
    return RunConfig(robot, task, model, rel, opt, {k: dict(v) for k, v in tables.items()}, source,
                     beyond)


_BEYOND_KEYS = ("enabled", "train_runs", "max_steps", "basis", "width_fraction")


def build_beyond(table: Mapping) -> BeyondSettings:
    s = "beyond"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{s}: must be a table ([{s}])")
    table = dict(table)
    _check_keys(s, table, _BEYOND_KEYS, required=())
    d = BeyondSettings()
    return BeyondSettings(
        enabled=_boolean(s, "enabled", table.get("enabled", d.enabled)),
        train_runs=_integer(s, "train_runs", table.get("train_runs", d.train_runs), low=1),
        max_steps=_integer(s, "max_steps", table.get("max_steps", d.max_steps), low=1),
        basis=_integer(s, "basis", table.get("basis", d.basis), low=1),
        width_fraction=_number(s, "width_fraction", table.get("width_fraction", d.width_fraction),
                               low=0.0, low_open=True),
    )
