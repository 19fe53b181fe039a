"""The run configuration of `mrel-jax reproduce`: the paper preset, TOML files, overrides.

A configuration has the tables ``[robot]``, ``[task]``, ``[error_model]``, ``[reliability]``,
``[optimizer]`` and the optional ``[beyond]`` (the embedded preset ``presets/paper.toml``
documents every key). A user file is read on top of the preset, key by key in every table:

  * ``[task]``: each key replaces the preset's; a key that names the same quantity in another
    unit (``q0`` for ``q0_deg``) replaces the preset's key for it;
  * ``[robot]``: ``preset = NAME`` starts from that preset (``convention`` and any DH or limit
    key then override it); a table with a DH table (``a``, ``alpha``, ...) and no ``preset`` is
    a whole new robot, inheriting nothing from the paper arm; so is ``urdf = "arm.urdf"`` (a
    path relative to the configuration file's directory) with optional ``base_link``,
    ``tip_link`` and per-joint overrides of the limits and ``I_r`` (`URDF_KEYS`);
  * the other tables: each key replaces the preset's.

Command-line overrides (dotted keys, ``"reliability.runs"``) come last. `load` validates
everything before anything is computed. The values are checked once, by the library's
constructors (`DHRobot`, `Task`, `QuadraticErrorModel`, `experiment.Config` and its settings);
this module maps TOML keys onto them and prefixes their messages with the table, so every
problem is a `ConfigError` whose message starts with the offending key (``"task.dt_s: ..."``) or
the command-line flag that set it.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import re
import tomllib
from pathlib import Path
from typing import Any, Mapping, NamedTuple

from .. import experiment
from ..accuracy import joint_errors
from ..arm import robots
from ..motion import tasks
from ..arm import robot as robot_module
from ..arm.robot import Chain, DHRobot
from ..arm.urdf import from_urdf

SETTINGS = experiment.SETTINGS  # one table per settings object
TABLES = ("robot", "task", "error_model", *SETTINGS)
PRESET = "paper.toml"
ERROR_MODEL_KEYS = ("kind", "coeff_per_deg2", "const_deg", "center_deg", "reading",
                    "coeff_per_m2", "const_m", "center_m")
# The error-model keys of prismatic joints (metres; one value per prismatic joint, or one for
# all); the degree keys then list the revolute joints only.
ERROR_MODEL_METRE_KEYS = ("coeff_per_m2", "const_m", "center_m")
# [robot] keys of an arm from a URDF file (`urdf`) or a URDF preset: where the chain is and
# what overrides the file (one value per joint, or one for all; units in the key: a degree key
# lists the revolute joints, a metre key the prismatic ones).
URDF_KEYS = ("urdf", "base_link", "tip_link", "name", "q_min", "q_min_deg", "q_max",
             "q_max_deg", "qd_max", "qd_max_deg_per_s", "tau_rated", "I_r", "qdd_max",
             "qdd_max_deg_per_s2", "base", "tool", "q_min_m", "q_max_m", "qd_max_m_per_s",
             "qdd_max_m_per_s2")


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the key (``"robot.a: ..."``)."""


class LoadedConfig(NamedTuple):
    """A validated `experiment.Config`, the merged tables it came from (plain Python, after
    overrides), where they came from, and notes on what was assumed for the user (a default
    the file did not state, such as a URDF arm's rotor inertia), for the console and the
    report."""

    config: experiment.Config
    tables: dict
    source: str
    notes: tuple = ()


# The preset's keys made for the paper's 12 m arm: an arm of the user's own inherits none of
# them (its start, target, tolerance and threshold are its own; `load`).
PAPER_ARM_KEYS = {"task": ("q0_deg", "target_position_m", "target_angles_rad",
                           "tracking_tolerance_m"),
                  "reliability": ("threshold_m",)}
PAPER_ARM = "paper_arm"


# --------------------------------------------------------------------------- reading


def preset_tables() -> dict:
    """The embedded paper preset as TOML tables."""
    text = importlib.resources.files("mrel_jax.app").joinpath("presets", PRESET).read_text("utf-8")
    return tomllib.loads(text)


def read_toml(path: str | Path) -> dict:
    """A TOML file's tables; a missing, unreadable or malformed file is a `ConfigError`."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--config: {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"--config: {path} is a directory, not a TOML file") from None
    except PermissionError:
        raise ConfigError(f"--config: {path} cannot be read (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"--config: {path} is not UTF-8 text (byte {exc.start}); TOML files "
                          f"are UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        duplicate = _duplicate_key(path, str(exc))
        if duplicate is not None:
            raise ConfigError(duplicate) from None
        raise ConfigError(f"--config: {path} is not valid TOML ({exc})") from None


def _duplicate_key(path: Path, message: str) -> str | None:
    """tomllib says only "Cannot overwrite a value (at line 3, column 10)" for a key given
    twice: name the key (with its table) and both lines."""
    m = re.match(r"Cannot overwrite a value \(at line (\d+), column \d+\)", message)
    if m is None:
        return None
    lines = path.read_bytes().decode("utf-8").splitlines()
    line = int(m.group(1))
    if not 1 <= line <= len(lines) or "=" not in lines[line - 1]:
        return None
    key = lines[line - 1].split("=", 1)[0].strip().strip("\"'")
    table, first = "", None
    for i, text in enumerate(lines[:line - 1], 1):
        header = re.match(r"\s*\[([^\[\]]+)\]", text)
        if header:
            table, first = header.group(1).strip(), None
        elif "=" in text and text.split("=", 1)[0].strip().strip("\"'") == key:
            first = i
    dotted = f"{table}.{key}" if table else key
    where = f"lines {first} and {line}" if first else f"line {line}"
    return f"{dotted}: given twice in {path} ({where}); TOML allows each key once"


def _merge_task(base: Mapping, user: Mapping) -> dict:
    if "kind" in user and user["kind"] != base.get("kind", "line"):
        # Another kind: only the keys every kind shares carry over (the start, the cycle), and
        # of those only the ones the new kind takes (a point-to-point task has no orientation
        # convention: its target is a configuration).
        allowed = tasks.KIND_KEYS.get(user["kind"], tasks.COMMON_KEYS)
        base = {k: v for k, v in base.items() if k in tasks.COMMON_KEYS and k in allowed}
    keys = {**tasks.Task.keys(), **{k: (k, None) for k in user if k not in tasks.Task.keys()}}
    keys.update({"q0_deg": ("q0", 1.0), "q0": ("q0", 1.0), "angles_rad": ("angles", 1.0),
                 "angles_deg": ("angles", 1.0), "target_q_deg": ("target_q", 1.0),
                 "target_q": ("target_q", 1.0)})
    field_of = {k: keys[k][0] for k in keys}
    replaced = {field_of[k] for k in user if k in field_of}
    out = {k: v for k, v in base.items() if field_of.get(k) not in replaced}
    return {**out, **user}


def _merge_robot(base: Mapping, user: Mapping) -> dict:
    if "preset" in user and user["preset"] != base.get("preset"):
        return dict(user)  # another preset: nothing inherited from the paper arm's keys
    if "preset" in user or set(user) <= {"convention"}:
        return {**base, **user}
    return dict(user)  # a DH table of its own: nothing inherited from the paper arm


def merge(base: Mapping, user: Mapping) -> dict:
    """``user`` on top of ``base`` (see the module docstring). Unknown tables are rejected."""
    out = {k: dict(v) for k, v in base.items()}
    for name, table in user.items():
        if name not in TABLES:
            what = "table" if isinstance(table, Mapping) else "top-level key"
            raise ConfigError(f"{name}: unknown {what} (allowed tables: {', '.join(TABLES)})")
        if not isinstance(table, Mapping):
            raise ConfigError(f"{name}: must be a table ([{name}]), got {type(table).__name__}")
        old = out.get(name, {})
        out[name] = (_merge_task(old, table) if name == "task" else
                     _merge_robot(old, table) if name == "robot" else {**old, **table})
    return out


# The keys that name a file, relative to the configuration file that gives them.
FILE_KEYS = (("task", "file"), ("robot", "urdf"))


def resolve_files(tables: Mapping, directory: Path) -> dict:
    """``[task] file`` and ``[robot] urdf`` relative to ``directory`` (the configuration
    file's) made absolute, so they mean the same wherever the command runs."""
    out = dict(tables)
    for table, key in FILE_KEYS:
        section = out.get(table)
        if isinstance(section, Mapping) and isinstance(section.get(key), str):
            f = Path(section[key]).expanduser()
            out[table] = {**section,
                          key: str(f if f.is_absolute() else (directory / f).resolve())}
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
         flags: Mapping[str, str] | None = None) -> LoadedConfig:
    """Read, merge and validate a configuration (the preset alone when ``path`` is None).

    overrides: dotted keys to set last. flags: dotted key -> the command-line flag that set it,
    so that an error names the flag (``"--runs (reliability.runs): ..."``).
    """
    tables = preset_tables()
    source = f"preset {PRESET}"
    if path is not None:
        tables = on_preset(resolve_files(read_toml(path), Path(path).parent), tables)
        source = f"{path} (on top of preset {PRESET})"
    tables = apply_overrides(tables, overrides or {})
    given = {k for k, v in (overrides or {}).items() if v is not None}
    try:
        return LoadedConfig(build(tables), tables, source, tuple(notes(tables)))
    except ConfigError as exc:
        key, _, rest = str(exc).partition(":")
        if flags and key in flags and key in given:
            raise ConfigError(f"{flags[key]} ({key}):{rest}") from None
        raise


def on_preset(user: Mapping, preset: Mapping | None = None) -> dict:
    """A user's tables merged on top of the preset (`merge`); for an arm other than the
    paper's, without the preset's keys made for the paper's arm (`PAPER_ARM_KEYS`)."""
    preset = preset_tables() if preset is None else preset
    robot = user.get("robot")
    if not is_paper_arm(merge(preset, {"robot": robot})["robot"] if isinstance(robot, Mapping)
                        else preset["robot"]):
        preset = {name: {k: v for k, v in table.items() if k not in PAPER_ARM_KEYS.get(name, ())}
                  for name, table in preset.items()}
    return merge(preset, user)


def is_paper_arm(robot_table: Mapping) -> bool:
    """Whether a merged ``[robot]`` table is the paper's arm (its preset, in either reading)."""
    return robot_table.get("preset") == PAPER_ARM and "urdf" not in robot_table


def _is_urdf(robot_table: Mapping) -> bool:
    name = robot_table.get("preset")
    return "urdf" in robot_table or (name in robots.PRESETS and name != PAPER_ARM
                                     and isinstance(robots.PRESETS[name](), Chain))


def notes(tables: Mapping) -> list[str]:
    """What the run assumes that the configuration did not say (printed by the command line and
    written in the report): a URDF arm's rotor inertia, which URDF does not describe."""
    robot = tables.get("robot", {})
    out = []
    if _is_urdf(robot) and "I_r" not in robot:
        out.append("robot.I_r: not given, so every joint's rotor inertia is the default "
                   "1 kg m^2 (URDF has no rotor inertia); the torque check tau = I_r qdd and the "
                   "free path's acceleration limit depend on it: set [robot] I_r")
    return out


def _require(section: str, key: str, table: Mapping, why: str) -> None:
    if key not in table:
        raise ConfigError(f"{section}.{key}: required for an arm other than the paper's: {why}")


def _position_error_mm(robot, task, table: Mapping) -> float | None:
    """The arm's position error at its start, mm: sqrt(trace(J_v diag(std^2) J_v^T)) with the
    configured joint errors (None where it cannot be computed yet)."""
    import numpy as np

    from ..arm.kinematics import geometric_jacobian

    try:
        model = build_error_model(table, robot)
        q0 = np.asarray(task.q0, dtype=float)
        Jv = np.asarray(geometric_jacobian(robot, q0))[:3]
        std = np.asarray(model.std(q0), dtype=float)
        return 1e3 * float(np.sqrt(np.sum((Jv * std[None, :]) ** 2)))
    except (ConfigError, ValueError):
        return None


# --------------------------------------------------------------------------- building


def _prefixed(section: str, exc: ValueError, rename: Mapping[str, str] | None = None) -> ConfigError:
    """A library ``"field: reason"`` message as ``"section.field: reason"``."""
    msg = str(exc)
    field, sep, rest = msg.partition(":")
    if not sep or " " in field.strip():
        return ConfigError(f"{section}: {msg}")
    field = (rename or {}).get(field.strip(), field.strip())
    return ConfigError(f"{section}.{field}:{rest}")


def _check_keys(section, table, allowed):
    for k in table:
        if k not in allowed:
            raise ConfigError(f"{section}.{k}: unknown key (allowed: {', '.join(allowed)})")


def _unitless(key: str) -> str:
    for suffix in ("_deg_per_s2", "_deg_per_s", "_deg", "_m_per_s2", "_m_per_s", "_m"):
        if key.endswith(suffix):
            return key.removesuffix(suffix)
    return key


def _chain_with_overrides(base: Chain, table: Mapping) -> Chain:
    """A URDF arm with ``table``'s limit, I_r, base, tool and name keys replacing its own. With
    prismatic joints a degree key replaces the revolute joints' values and a metre key the
    prismatic ones' (the other kind keeps the file's); a unitless key replaces every joint's."""
    _check_keys("robot", table, URDF_KEYS)
    if not table:
        return base
    spec = base.to_dict()
    n = base.n
    n_prismatic = sum(base.prismatic)
    for key, value in table.items():
        if key in ("base", "tool", "name"):
            spec[key] = value
            continue
        given = _unitless(key)
        count = n
        if n_prismatic and key != given and given in robot_module.JOINT_VARIABLE_FIELDS:
            count = n_prismatic if key == robot_module.metre_key(given) else n - n_prismatic
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * count
        if n_prismatic and key != given:
            spec = {k: v for k, v in spec.items() if k not in (key, given)}
        else:
            spec = {k: v for k, v in spec.items() if _unitless(k) != given}
        spec[key] = value
    return Chain.from_dict(spec)


CONVENTION_IS_DH = "the DH convention (standard or modified) is for DH tables only"


def build_robot(table: Mapping) -> DHRobot | Chain:
    """``[robot]``: ``preset`` (+ ``convention`` and overrides), a DH table
    (`DHRobot.from_dict`) or ``urdf`` (`urdf.from_urdf`, + `URDF_KEYS` overrides)."""
    table = dict(table)
    try:
        if "urdf" in table:
            if "preset" in table:
                raise ConfigError("robot.urdf: give either preset or urdf, not both")
            path = table.pop("urdf")
            if not isinstance(path, str):
                raise ConfigError(f"robot.urdf: must be a file path, got {path!r}")
            if "convention" in table:
                raise ConfigError(f"robot.convention: {CONVENTION_IS_DH}; a URDF file's arm is "
                                  f"a chain of joint placements, which has one reading")
            _check_keys("robot", table, URDF_KEYS)
            try:
                arm = from_urdf(path, table.pop("base_link", None), table.pop("tip_link", None))
            except ValueError as exc:
                raise ConfigError(f"robot.urdf: {exc}") from None
            return _chain_with_overrides(arm, table)
        if "preset" in table:
            name = table.pop("preset")
            if name not in robots.PRESETS:
                raise ConfigError(f"robot.preset: must be one of {', '.join(robots.PRESETS)}; "
                                  f"got {name!r}")
            conv = table.pop("convention", None)
            if name != "paper_arm" and isinstance(robots.PRESETS[name](), Chain):
                if conv is not None:
                    raise ConfigError(f"robot.convention: {CONVENTION_IS_DH}; the {name} preset "
                                      f"is a URDF arm (a chain of joint placements, one reading)")
                for k in ("base_link", "tip_link"):
                    if k in table:
                        raise ConfigError(f"robot.{k}: only with urdf (the {name} preset "
                                          f"fixes its chain)")
                return _chain_with_overrides(robots.PRESETS[name](), table)
            if name == "paper_arm":
                base = robots.paper_arm(conv or "standard")
            else:
                base = robots.PRESETS[name]()
                if conv not in (None, base.convention):
                    raise ConfigError(f"robot.convention: the {name} preset is {base.convention} "
                                      f"DH only, got {conv!r}")
            if not table:
                return base
            # A key in degrees replaces the preset's value in radians (and vice versa).
            given = {_unitless(k) for k in table}
            spec = {k: v for k, v in base.to_dict().items() if _unitless(k) not in given}
            return DHRobot.from_dict({**spec, **table})
        if not table:
            raise ConfigError("robot.preset: required key missing (or give a full DH table)")
        return DHRobot.from_dict(table)
    except ConfigError:
        raise
    except ValueError as exc:
        # The library names the field (q_min); name the key the user wrote (q_min_deg).
        rename = {_unitless(k): k for k in table if _unitless(k) != k}
        field, _, rest = str(exc).partition(":")
        if rest.strip() == "required robot key missing" and field not in rename:
            raise _missing_robot_key(field, table) from None
        raise _prefixed("robot", exc, rename) from None


def _missing_robot_key(field: str, table: Mapping) -> ConfigError:
    """A missing DH column, named as the configuration reference spells it: angles in
    degrees (``offset_deg``) unless the table reads unsuffixed angles as degrees already."""
    units = table.get("units") if isinstance(table.get("units"), Mapping) else {}
    angles = ("alpha", "offset", "q_min", "q_max", "qd_max")
    unsuffixed = units.get("angles") == "deg" or (  # the table writes its angles unsuffixed
        any(k in table for k in angles) and not any(k.endswith("_deg") for k in table))
    if field in ("alpha", "offset") and not unsuffixed:
        return ConfigError(f"robot.{field}_deg: required key missing (one angle per joint in "
                           f"degrees; or {field} in radians)")
    unit = ("metres" if field not in angles else
            "degrees" if units.get("angles") == "deg" else "radians")
    return ConfigError(f"robot.{field}: required key missing (one value per joint, in {unit})")


def build_task(table: Mapping, robot: DHRobot):
    """``[task]``: ``kind`` (`tasks.KINDS`, default ``"line"``: `Task.from_dict` keys) and its
    keys (`tasks.from_dict`), checked against the robot (`tasks.check_task`)."""
    table = dict(table)
    kind = table.get("kind", "line")
    if getattr(robot, "has_prismatic", False):
        for key in ("q0_deg", "target_q_deg"):
            if key in table:
                j = robot.prismatic.index(True)
                raise ConfigError(
                    f"task.{key}: the arm has a prismatic joint ({experiment.joint_label(robot, j)}"
                    f", metres), which degrees cannot describe: give {key.removesuffix('_deg')} "
                    f"in SI (radians for the revolute joints, metres for the prismatic ones)")
    if kind == "line":
        table.pop("kind", None)
        for key, v in table.items():
            scale = tasks.Task.keys().get(key, (None, 1.0))[1]
            if scale is not None and isinstance(v, (str, bool)):
                raise ConfigError(f"task.{key}: must be numbers, got {v!r}")
    # The library names the fields it builds (q0, target_position); name the key the user wrote.
    rename = {field: key for key, (field, _) in tasks.Task.keys().items() if key in table}
    try:
        if kind == "line":
            if not any(k.startswith("target_angles") for k in table):
                table["target_angles_rad"] = _start_angles(robot, table)
            task = tasks.Task.from_dict(table)
            tasks.check_task(robot, task)
        else:
            task = tasks.from_dict(table, robot)
    except ValueError as exc:
        raise _prefixed("task", exc, rename if kind == "line" else None) from None
    return task


def _start_angles(robot, table: Mapping) -> list[float]:
    """A line without target angles holds the start orientation: the start pose's angles in
    the task's orientation convention."""
    import numpy as np

    from ..arm import geometry

    start = tasks.Task.from_dict({**table, "target_angles_rad": [0.0, 0.0, 0.0]})
    convention = start.orientation_convention
    _, R = tasks.start_pose(robot, start.q0)
    return [float(x) for x in np.asarray(geometry.ORIENTATION_CONVENTIONS[convention][1](R))]


def build_error_model(table: Mapping, robot: DHRobot) -> joint_errors.QuadraticErrorModel:
    """``[error_model]``: eq. 23's quadratic, each coefficient a scalar or one per joint. With
    prismatic joints the degree keys list the revolute joints and the metre keys
    (`ERROR_MODEL_METRE_KEYS`: the std in metres, ``const_m`` required) the prismatic ones."""
    table = dict(table)
    _check_keys("error_model", table, ERROR_MODEL_KEYS)
    kind = table.pop("kind", "quadratic")
    if kind != "quadratic":
        raise ConfigError(f"error_model.kind: must be quadratic; got {kind!r}")
    if robot.has_prismatic:
        return _mixed_error_model(table, robot)
    for key in ERROR_MODEL_METRE_KEYS:
        if key in table:
            raise ConfigError(f"error_model.{key}: for prismatic joints (a std in metres); "
                              f"this arm has none")
    for key, v in table.items():
        if key == "reading":
            continue
        if isinstance(v, list) and len(v) != robot.n:
            raise ConfigError(f"error_model.{key}: expected a number or {robot.n} values (one per "
                              f"joint), got {len(v)}")
        if any(isinstance(x, (str, bool)) for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(f"error_model.{key}: must be numbers, got {v!r}")
    try:
        return joint_errors.QuadraticErrorModel(**table)
    except ValueError as exc:
        raise _prefixed("error_model", exc) from None


def _mixed_error_model(table: dict, robot) -> joint_errors.QuadraticErrorModel:
    """`build_error_model` for an arm with prismatic joints: each key's list has one value per
    joint of its unit's kind, widened to (n,) with 0.0 where the model does not read it."""
    import numpy as np

    mask = np.asarray(robot.prismatic)
    names = getattr(robot, "joint_names", ()) or tuple(f"joint{i + 1}" for i in range(robot.n))
    if "const_m" not in table:
        which = ", ".join(repr(names[j]) for j in np.nonzero(mask)[0])
        raise ConfigError(f"error_model.const_m: required for the prismatic joint(s) {which}: "
                          f"their error std in metres (const_deg is a revolute joint's, eq. 23)")
    kw = {}
    for key, v in table.items():
        if key == "reading":
            kw[key] = v
            continue
        metre = key in ERROR_MODEL_METRE_KEYS
        kind_mask = mask if metre else ~mask
        count = int(kind_mask.sum())
        kind = "prismatic" if metre else "revolute"
        if any(isinstance(x, (str, bool)) for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(f"error_model.{key}: must be numbers, got {v!r}")
        if isinstance(v, list):
            if len(v) != count:
                hint = ""
                if len(v) == robot.n:
                    j = int(np.nonzero(~kind_mask)[0][0])
                    other = ("the metre keys (const_m, coeff_per_m2, center_m)" if not metre
                             else "the degree keys")
                    hint = (f": joint {j + 1} ({names[j]!r}) is "
                            f"{'revolute' if metre else 'prismatic'}; its value goes in {other}")
                raise ConfigError(f"error_model.{key}: expected a number or {count} values (one "
                                  f"per {kind} joint), got {len(v)}{hint}")
            full = np.zeros(robot.n)
            full[kind_mask] = v
            v = full
        kw[key] = v
    try:
        return joint_errors.QuadraticErrorModel.for_robot(robot, **kw)
    except ValueError as exc:
        raise _prefixed("error_model", exc) from None


def build_settings(section: str, table: Mapping):
    """``[reliability]``, ``[optimizer]`` or ``[beyond]`` as its `experiment` settings."""
    cls = SETTINGS[section]
    if not isinstance(table, Mapping):
        raise ConfigError(f"{section}: must be a table ([{section}])")
    _check_keys(section, table, [f.name for f in dataclasses.fields(cls)])
    try:
        return cls(**table)
    except ValueError as exc:
        raise _prefixed(section, exc) from None


def build(tables: Mapping) -> experiment.Config:
    """Validate merged tables into an `experiment.Config` (see the module docstring)."""
    for name in tables:
        if name not in TABLES:
            raise ConfigError(f"{name}: unknown table (allowed: {', '.join(TABLES)})")
    for name in ("robot", "task"):
        if not isinstance(tables.get(name), Mapping):
            raise ConfigError(f"{name}: table missing")
    robot = build_robot(tables["robot"])
    try:
        experiment.check_redundancy(robot)  # before the task's keys: the arm alone decides it
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    paper_arm = is_paper_arm(tables["robot"])
    if not paper_arm:
        _require("task", "tracking_tolerance_m", tables["task"],
                 "the largest tracking error |p - p_desired| (eq. 7) in metres that a path may "
                 "have, e.g. 0.005 for an arm of about 1 m (the preset's 0.05 m was chosen for "
                 "the paper's 12 m arm)")
    task = build_task(tables["task"], robot)
    if not paper_arm:
        level = _position_error_mm(robot, task, tables.get("error_model", {}))
        _require("reliability", "threshold_m", tables.get("reliability", {}),
                 "the position error in metres the path must stay under (the preset's 0.03 m "
                 "was chosen for the paper's 12 m arm)"
                 + ("" if level is None else
                    f"; this arm's position error at q0 has a standard deviation of about "
                    f"{level:.3g} mm (the joint errors through the Jacobian), so a threshold of "
                    f"a few times that separates schedules"))
    model = build_error_model(tables.get("error_model", {}), robot)
    settings = {k: build_settings(k, tables.get(k, {})) for k in SETTINGS}
    try:
        return experiment.Config(robot, task, model, **settings)
    except ValueError as exc:
        # Config names its own fields (robot, error_model) or a task field (dt_s, q0).
        if str(exc).partition(":")[0] in TABLES:
            raise ConfigError(str(exc)) from None
        if str(exc).startswith("threshold_m:"):
            raise _prefixed("reliability", exc) from None
        raise _prefixed("task", exc) from None


_TASK_KINDS_DOC = (
    "Keys every kind shares: `q0_deg` or `q0`, `dt_s`, `tracking_tolerance_m`, "
    "`orientation_convention`; changing `kind` drops the preset's other keys. "
    "`kind = \"point_to_point\"`: the line to the pose at `target_q_deg` (or `target_q`), with "
    "`duration_s`, `accel_time_s`. "
    "`kind = \"waypoints\"`: via points `positions_m` (k rows of [x, y, z] m, from the arm's "
    "start pose), optional `angles_rad` or `angles_deg` (k rows; absent: orientation held; "
    "slerp between them by arc length), `positionK_m` replacing row K (from 1: a study axis "
    "over one via point), `arcs = [{leg = K, via_m = [x, y, z]}]` (leg K an arc through via_m), "
    "`timing` (`per_segment`, the default: `durations_s` one per leg and `dwell_s` at each via "
    "point, the arm at rest there; `whole`: one law over `duration_s`, corners blended by "
    "`blend_radius_m`), `time_law` (`trapezoid` with `accel_time_s`, or `quintic`), optional "
    "limits `max_speed_m_per_s`, `max_accel_m_per_s2` (checked before planning). "
    "`kind = \"trajectory\"`: `file` (a CSV with the header "
    "`t_s,x_m,y_m,z_m,angle1_rad,angle2_rad,angle3_rad`, angles in `orientation_convention`; "
    "a relative path is read against the configuration file's folder) or `t_s`, "
    "`positions_m`, `angles_rad`; resampled to `dt_s` by a cubic spline in position "
    "(not-a-knot) and slerp in orientation; the table must span whole cycles.")


def reference_markdown() -> str:
    """The configuration reference (every table and key, its default and meaning), generated
    from the settings' dataclasses and the preset, for the README."""
    preset = preset_tables()
    lines = ["| table.key | preset value | meaning |", "| --- | --- | --- |"]
    docs = {
        "robot": "`preset` (`paper_arm`, `panda`; the URDF arms `panda_urdf`, `iiwa14`, "
                 "`ur5_on_rail`, a UR5 on a 2 m track) with "
                 "`convention` and any DH/limit key overriding it, or a full DH table (`a`, "
                 "`alpha_deg`, `d`, `offset_deg`, `q_min_deg`, `q_max_deg`, "
                 "`qd_max_deg_per_s`, `tau_rated`, `I_r`, `qdd_max_deg_per_s2`, `base`, "
                 "`tool`, `name`; "
                 "`units = {angles = \"deg\"}`; `sigma`, one 0 (revolute) or 1 (prismatic: q "
                 "adds to d) per joint), or `urdf` (a file, relative to the config "
                 "file) with `base_link`, `tip_link` and overrides `q_min_deg`, `q_max_deg`, "
                 "`qd_max_deg_per_s`, `tau_rated`, `I_r`, `qdd_max_deg_per_s2`, `base`, "
                 "`tool`, `name` (one value "
                 "per joint or one for all). With prismatic joints a degree key lists the "
                 "revolute joints only and a metre key the prismatic ones (`q_min_m`, "
                 "`q_max_m`, `qd_max_m_per_s`, `qdd_max_m_per_s2`); an unsuffixed key lists "
                 "every joint in SI; a prismatic joint's `tau_rated` is a force (N), its `I_r` "
                 "a mass (kg), and it has no default travel",
        "task": "`kind` (`line`, the default, with "
                + ", ".join(f"`{k}`" for k in tasks.Task.keys()) + "). " + _TASK_KINDS_DOC,
        "error_model": "eq. 23: std_deg = coeff_per_deg2 (theta_deg - center_deg)^2 + const_deg"
                       "; with prismatic joints those keys list the revolute joints (a number "
                       "or one value each) and `const_m` (required), `coeff_per_m2`, `center_m` "
                       "the prismatic ones: std_m = coeff_per_m2 (q_m - center_m)^2 + const_m",
    }
    for name in ("robot", "task", "error_model"):
        for key, value in preset.get(name, {}).items():
            lines.append(f"| {name}.{key} | `{value!r}` | |")
        lines.append(f"| {name} | | {docs[name]} |")
    for name, cls in SETTINGS.items():
        doc = " ".join((cls.__doc__ or "").split())
        defaults = cls()
        for f in dataclasses.fields(cls):
            value = preset.get(name, {}).get(f.name, getattr(defaults, f.name))
            lines.append(f"| {name}.{f.name} | `{value!r}` | |")
        lines.append(f"| {name} | | {doc} |")
    return "\n".join(lines) + "\n"


__all__ = ["ConfigError", "LoadedConfig", "load", "build", "merge", "read_toml",
           "preset_tables", "reference_markdown"]
