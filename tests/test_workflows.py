"""Every documented workflow through the command line, every default stage, at small sizes.

The arm-by-task matrix of `_matrix` (a DH preset, a URDF preset, a user's URDF picked out of a
tree; a line, waypoints with one law and blended corners, waypoints per segment with a dwell,
an arc, a CSV of timed poses, point to point) and every configuration in docs/examples run
through ``mrel-jax reproduce`` in a child process per arm (`_workflow_driver`; a timeout, so a
hang fails the test), then the Python API's ``report.render`` on the same record. Each cell must
write every file of the report, say what it ran (the arm's name and joint count, its joints'
names) and claim nothing of the paper's for an arm that is not the paper's.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import _matrix

ROOT = Path(__file__).resolve().parent.parent
# Every shipped example, by name (a test below fails when docs/examples gains one not listed).
EXAMPLE_FILES = ("docs/examples/iiwa14.toml", "docs/examples/ur5_rail.toml")
EXAMPLES = [ROOT / f for f in EXAMPLE_FILES]
DRIVER = Path(__file__).resolve().parent / "_workflow_driver.py"
# Seconds for one arm's cells in one child (each cell 20-60 s on the 2-core machine).
TIMEOUT_S = 900


def _small_example(path: Path, directory: Path) -> Path:
    """A docs/examples configuration as it is, with the suite's small stage sizes and its task
    shortened to `_matrix.CYCLES` cycles (same arm, task kind and keys otherwise)."""
    tables = tomllib.loads(path.read_text())
    small = tomllib.loads(_matrix.SMALL_STAGES.format(
        threshold=tables["reliability"]["threshold_m"]))
    task = dict(tables["task"])
    if "duration_s" in task:
        task.update(duration_s=_matrix.CYCLES * _matrix.DT_S, dt_s=_matrix.DT_S,
                    accel_time_s=min(task.get("accel_time_s", 0.5), 0.5))
    tables["task"] = task
    for name, table in small.items():
        tables[name] = {**tables.get(name, {}), **table}
    if "urdf" in tables.get("robot", {}):
        tables["robot"]["urdf"] = str((path.parent / tables["robot"]["urdf"]).resolve())
    out = directory / f"example__{path.stem}.toml"
    out.write_text(_toml(tables))
    return out


def _toml(tables: dict) -> str:
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)

    return "".join(f"[{name}]\n" + "".join(f"{k} = {value(v)}\n" for k, v in t.items()) + "\n"
                   for name, t in tables.items())


def _group(arm: str) -> list[str]:
    """The cells run in one child: the arm's row of the matrix, and the examples of its kind
    (the infeasible path with the paper arm)."""
    cells = [f"{arm}__{task}" for task in _matrix.TASKS]
    if arm == "urdf_preset":
        cells += [f"example__{p.stem}" for p in EXAMPLES]
    if arm == "dh_preset":
        cells.append("infeasible_allowed")
    return cells


def _config(cell: str, directory: Path) -> str:
    if cell.startswith("example__"):
        return str(_small_example(ROOT / "docs" / "examples" / f"{cell[9:]}.toml", directory))
    if cell == "infeasible_allowed":
        # The paper arm allowed 0.5 deg/s, which its planned line needs more than.
        path = Path(_matrix.cell_toml("dh_preset", "line", directory))
        text = path.read_text().replace('preset = "paper_arm"',
                                        'preset = "paper_arm"\nqd_max_deg_per_s = 0.5')
        slow = directory / "infeasible_allowed.toml"
        slow.write_text(text)
        return f"{slow}::--allow-infeasible"
    return str(_matrix.cell_toml(*cell.split("__"), directory))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``runs(cell)`` -> the cell's result; each arm's row runs in one child process, the
    first time one of its cells is asked for."""
    cfg_dir = tmp_path_factory.mktemp("workflow_cfg")
    out_dir = tmp_path_factory.mktemp("workflow_out")
    results, done_arms = {}, set()

    def get(cell):
        arm = arm_of(cell)
        if arm not in done_arms:
            done_arms.add(arm)
            cells = _group(arm)
            configs = [_config(c, cfg_dir) for c in cells]
            result_file = out_dir / f"{arm}.json"
            argv = [x for c, f in zip(cells, configs) for x in (str(f), str(out_dir / c))]
            try:
                subprocess.run([sys.executable, str(DRIVER), str(result_file), *argv],
                               timeout=TIMEOUT_S, check=False, capture_output=True)
            except subprocess.TimeoutExpired:
                pass  # the cells that finished are in the file; the others fail below
            finished = json.loads(result_file.read_text()) if result_file.exists() else []
            results.update(zip(cells, finished))
        return results.get(cell)

    return get


CELLS = [f"{a}__{t}" for a in _matrix.ARMS for t in _matrix.TASKS] + [
    f"example__{p.stem}" for p in EXAMPLES]


def arm_of(cell: str) -> str:
    if cell == "infeasible_allowed":
        return "dh_preset"
    return "urdf_preset" if cell.startswith("example__") else cell.split("__")[0]


@pytest.mark.parametrize("cell", CELLS)
def test_every_documented_workflow_runs_to_a_report(runs, cell):
    from mrel_jax import experiment
    from mrel_jax.app import cli

    r = runs(cell)
    assert r is not None, f"{cell}: did not finish within {TIMEOUT_S} s (a hang or a crash)"
    assert r["rc"] == 0, f"{cell}: exit {r['rc']}: {r['stderr']}"
    out = Path(r["out"])
    summary = json.loads((out / "summary.json").read_text())
    # Every stage a default run has ran: none skipped but the DH convention a chain lacks.
    assert set(summary["timings_s"]) == set(experiment.STAGES) | {"report"}
    assert all(k.startswith("readings: ") for k in summary["skipped"]), summary["skipped"]
    # Every file the report documents is there, and the Python API renders the same files.
    written = {f for f in r["files"] if not f.startswith(".")}
    assert written == set(r["rendered"]), (written, r["rendered"])
    assert written <= set(cli.FILE_NOTES) | {"summary.json"}
    assert {"report.md", "summary.json", "fig5_reliability.png"} <= written
    assert summary["feasible"] is True


@pytest.mark.parametrize("cell", [c for c in CELLS if not c.startswith("dh_preset")])
def test_a_users_arm_is_named_by_its_own_joints_and_claims_nothing_of_the_paper(runs, cell):
    from mrel_jax import experiment
    from mrel_jax.app import config as app_config
    from mrel_jax.arm.robot import Chain

    r = runs(cell)
    assert r is not None and r["rc"] == 0, r
    out = Path(r["out"])
    summary = json.loads((out / "summary.json").read_text())
    inp = summary["inputs"]
    table = tomllib.loads(Path(r["config"]).read_text())["robot"]
    arm = app_config.build_robot(table)
    assert isinstance(arm, Chain)
    assert inp["joints"] == arm.n == 7
    assert inp["joint_names"] == list(arm.joint_names)
    text = (out / "report.md").read_text()
    first = [line for line in text.splitlines() if line and not line.startswith("#")][0]
    assert first.startswith(f"{arm.name} (7 joints), a 2 s ")
    # No paper figure beside a user's arm: the paper's column and reported numbers.
    assert "73.77" not in text and "| paper |" not in text
    # The readings a chain has (no DH convention), and the reason the table says so.
    assert summary["skipped"]["readings: DH convention"] == experiment.NO_CONVENTION_READING
    assert {row["convention"] for row in summary["readings"]} == {None}


def test_an_infeasible_path_run_anyway_says_so_first_everywhere(runs):
    r = runs("infeasible_allowed")
    assert r is not None and r["rc"] == 0, r
    out = Path(r["out"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["feasible"] is False
    assert summary["infeasibility"].startswith("speed limit broken at cycle ")
    text = (out / "report.md").read_text()
    first = [line for line in text.splitlines() if line and not line.startswith("#")][0]
    assert first.startswith("**INFEASIBLE**: ") and summary["infeasibility"] in first
    # A path called better keeps every limit (by the constraint reports summary.json holds).
    conf = summary["confirmations"]
    broken = {c: bool(v) for c, v in summary["constraints"].items()}
    for name, reading in summary["paper_readings"].items():
        for kind in ("fitted", "raw"):
            broken[f"{name}/{kind}"] = bool(reading[kind]["violations"])
    if "tracking_optimum" in summary:
        broken["tracking_optimum"] = not summary["tracking_optimum"]["feasible"]
    if "point_to_point" in summary:
        broken["point_to_point"] = bool(summary["point_to_point"]["violations"])
    assert broken["baseline"]
    for name, c in conf.items():
        if name in broken and broken[name]:
            assert c["verdict"] in ("infeasible", "-"), (name, c["verdict"])
    assert conf["paper_procedure"]["verdict"] == "infeasible"


def test_every_shipped_example_is_listed_here():
    shipped = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs" / "examples").glob("*.toml"))
    assert shipped == sorted(EXAMPLE_FILES)


@pytest.mark.parametrize("name", EXAMPLE_FILES)
def test_each_example_as_shipped_is_a_valid_full_size_configuration(name):
    """The file itself, unshrunk, through the command line's loader: every key is taken, the
    arm and the task are the file's (the run above shrinks only the stage sizes and the task's
    length), and its relative paths resolve against the file."""
    from mrel_jax.app import config

    loaded = config.load(ROOT / name)
    tables = tomllib.loads((ROOT / name).read_text())
    cfg = loaded.config
    assert cfg.reliability.threshold_m == tables["reliability"]["threshold_m"]
    assert cfg.task.tracking_tolerance_m == tables["task"]["tracking_tolerance_m"]
    assert cfg.robot.n == 7 and cfg.task.cycles >= 18
