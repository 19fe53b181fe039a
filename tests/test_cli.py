"""`mrel-jax reproduce` end to end at a reduced size, its configuration and its user errors.

One short task (20 cycles of 0.1 s near the paper's start pose), 50 Monte Carlo runs, a 7-value
sweep and 5 gradient steps, run in-process through `mrel_jax.app.cli.main` once for the suite
(conftest.py's `small_experiment`, shared with test_newcomer: compiling the pipeline is most of its
cost); a second run with --force into a copy of its directory checks both the overwrite and that
the same seed reproduces summary.json exactly. Bad inputs are checked to
fail in one line naming the key, before anything is computed or written.
"""

import csv
import json
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mrel_jax import experiment
from mrel_jax.accuracy import joint_errors as errors
from mrel_jax.arm import robots
from mrel_jax.motion import tasks
from mrel_jax.app import cli, config, report
from _oracles import SMALL_CYCLES, SMALL_RUNS  # noqa: E402

RUNS, CYCLES = SMALL_RUNS, SMALL_CYCLES

# The documented top-level keys of summary.json (README, "The main job").
DOCUMENTED_KEYS = {
    "inputs", "feasible_interval", "paper_feasible_interval", "feasible_interval_detail",
    "total_Z", "max_tracking_error_m", "gaussian_fit", "gradient_descent", "reliability",
    "matched_threshold_m", "matched_method", "reliability_at_matched", "paper_reported",
    "evaluations", "constraints", "timings_s", "point_to_point", "reliability_objective",
    "explanations", "feasible_interval_tracking_only", "paper_readings", "confirmations",
    "readings", "tracking_optimum", "failure_probability", "compile_s",
    "feasible_interval_capped", "feasible_interval_search_cap", "max_error_range_m",
    "failure_curve", "skipped",
}
FILES = {"summary.json", "schedule.csv", "reliability.csv", "max_error.csv",
         "fig2_objective_region.png", "fig3_optimal_coefficient.png", "fig4_joint2.png",
         "fig5_reliability.png", "tracking_error.png", "path_3d.png", "constraint_margins.png",
         "fig_failure_probability.png", "fig_beyond_reliability.png", "fig_explanations.png",
         "report.md", "readings.csv"}


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def small_toml(small_experiment):
    """The small run's configuration file (`_oracles.SMALL_TOML`)."""
    return small_experiment.config


@pytest.fixture(scope="module")
def small_run(small_experiment):
    """The suite's small run (conftest.py): (out dir, summary dict)."""
    return small_experiment.out, small_experiment.summary


# ----------------------------------------------------------------------------- end to end


def test_writes_every_documented_file(small_run):
    out, _ = small_run
    names = {p.name for p in out.iterdir()}
    assert FILES == set(report.TABLES) | set(report.FIGURES) | {"report.md", "summary.json"}
    assert names == FILES  # and no temporary files left behind
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]  # no staging directory
    for p in out.iterdir():
        assert p.stat().st_size > 0, p


def test_summary_matches_schema_and_invariants(small_run):
    _, s = small_run
    assert set(s) == DOCUMENTED_KEYS
    lo, hi = s["feasible_interval"]
    assert lo <= 0.0 <= hi
    assert s["paper_feasible_interval"] == [-3e-5, 3e-5]
    assert s["paper_reported"] == {"threshold_m": 0.03, "before": 0.3912, "after": 0.7377}
    assert s["reliability"]["threshold_m"] == 0.03
    for section in ("reliability", "reliability_at_matched"):
        for c in experiment.CANDIDATES:
            v = s[section][c]
            assert 0.0 <= v["ci"][0] <= v["value"] <= v["ci"][1] <= 1.0, (section, c, v)
    for c in experiment.CANDIDATES:
        assert math.isfinite(s["total_Z"][c]) and s["total_Z"][c] > 0
        assert isinstance(s["constraints"][c], list)
    assert len(s["gaussian_fit"]["a"]) == 6
    inp = s["inputs"]
    assert inp["runs"] == RUNS and inp["seed"] == 0 and inp["sampling"] == "white"
    assert inp["mode"] == "open" and inp["task"]["cycles"] == CYCLES
    assert inp["robot"]["name"] == "paper_arm_standard"
    assert inp["compilation_cache"] is None  # --no-cache
    assert {"jax", "mrel_jax", "numpy"} <= set(inp["versions"])
    for stage in ("problem", "feasible_interval", "paper_procedure", "gradient",
                  "monte_carlo", "report"):
        assert s["timings_s"][stage] >= 0.0
    # Compile time per stage: never more than the stage's wall time, and attributed to the stage
    # that compiled: each of these builds programs no earlier stage has (theta~ and the
    # evaluation; the sweep; the gradient; the free path), so each traced and lowered some.
    assert set(s["compile_s"]) == set(s["timings_s"]) - {"report"}
    for stage, parts in s["compile_s"].items():
        assert set(parts) == {"trace", "lower", "compile"}
        assert all(v >= 0.0 for v in parts.values())
        assert sum(parts.values()) <= s["timings_s"][stage] * (1 + 1e-9) + 1e-3, stage
    for stage in ("problem", "paper_procedure", "gradient", "point_to_point"):
        assert s["compile_s"][stage]["trace"] > 0.0 and s["compile_s"][stage]["lower"] > 0.0, stage


def test_matched_threshold_gives_the_paper_reliability(small_run):
    out, s = small_run
    with (out / "max_error.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == RUNS
    base = np.array([float(r["baseline_m"]) for r in rows])
    thr = s["matched_threshold_m"]
    measured = float(np.mean(base < thr))  # eq. 1, strict, computed here independently
    assert abs(measured - 0.3912) <= 1.0 / RUNS
    assert measured == pytest.approx(s["reliability_at_matched"]["baseline"]["value"], abs=1e-15)
    # And the other candidates' values at the matched threshold come from the same maxima.
    for c in ("paper_procedure", "gradient"):
        m = np.array([float(r[f"{c}_m"]) for r in rows])
        assert float(np.mean(m < thr)) == pytest.approx(
            s["reliability_at_matched"][c]["value"], abs=1e-15)
    # The 0.03 m reliability agrees with the per-run maxima too.
    assert float(np.mean(base < 0.03)) == pytest.approx(s["reliability"]["baseline"]["value"])


def test_csv_tables(small_run):
    out, s = small_run
    with (out / "schedule.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t_s", "w_baseline", "w_paper_procedure", "w_gradient", "w_star"]
    body = np.array(rows[1:], dtype=float)
    assert body.shape == (CYCLES, 5)
    np.testing.assert_allclose(body[:, 0], 0.1 * np.arange(1, CYCLES + 1))
    assert np.all(body[:, 1] == 0.0)
    lo, hi = s["feasible_interval"]
    assert np.all((body[:, 4] >= lo - 1e-15) & (body[:, 4] <= hi + 1e-15))
    with (out / "reliability.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0][0] == "threshold_m" and len(rows[0]) == 1 + 3 * 3
    body = np.array(rows[1:], dtype=float)
    assert np.all(np.diff(body[:, 0]) > 0)
    for i in range(3):
        r, l, h = body[:, 1 + 3 * i], body[:, 2 + 3 * i], body[:, 3 + 3 * i]
        assert np.all(np.diff(r) >= 0) and np.all((l <= r) & (r <= h))
    # The threshold and the matched threshold are rows of the table.
    assert np.any(body[:, 0] == 0.03) and np.any(body[:, 0] == s["matched_threshold_m"])


def _png_size(path: Path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_figures_are_pngs_of_the_documented_size(small_run):
    out, _ = small_run
    want = (int(report.FIG_SIZE_IN[0] * report.FIG_DPI), int(report.FIG_SIZE_IN[1] * report.FIG_DPI))
    assert want == (800, 500)
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == len([f for f in FILES if f.endswith(".png")])
    for p in pngs:
        assert p.stat().st_size > 10_000, p  # drawn, not blank
        assert _png_size(p) == want, p


def test_refuses_non_empty_out_then_force_overwrites_and_reproduces(small_run, small_toml,
                                                                   tmp_path, capsys):
    shared, first = small_run
    out = tmp_path / "out"
    shutil.copytree(shared, out)  # the shared run's directory stays as it was
    before = (out / "summary.json").read_bytes()
    rc, _, err = _run(["reproduce", "--config", str(small_toml), "--out", str(out), "--no-cache",
                       "-q"], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("mrel-jax: error: --out: ")
    assert str(out) in err and "--force" in err
    assert (out / "summary.json").read_bytes() == before
    rc, stdout, _ = _run(["reproduce", "--config", str(small_toml), "--out", str(out),
                          "--no-cache", "-q", "--force"], capsys)
    assert rc == 0
    assert "total Z" in stdout and "matched" in stdout  # the summary table
    second = json.loads((out / "summary.json").read_text())
    assert second["timings_s"] != first["timings_s"]  # rewritten, not left alone
    clock = ("timings_s", "compile_s")
    first = {k: v for k, v in first.items() if k not in clock}
    second = {k: v for k, v in second.items() if k not in clock}
    assert second == first  # same seed: the same numbers, exactly
    assert {p.name for p in out.iterdir()} == FILES


def test_python_m_entry_point_help():
    proc = subprocess.run([sys.executable, "-m", "mrel_jax", "reproduce", "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for flag in ("--out", "--runs", "--seed", "--config", "--convention", "--sampling",
                 "--mode", "--force", "--no-cache"):
        assert flag in proc.stdout


# ----------------------------------------------------------------------------- bad input


def _bad(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


TASK_OK = """
[task]
q0_deg = [-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0]
target_position_m = [6.89, 4.04, 4.81]
target_angles_rad = [-2.3, -0.4, -0.94]
duration_s = 2.0
accel_time_s = 0.5
dt_s = 0.1
"""

BAD_CONFIGS = {
    "wrong_type_task_key": ('[task]\ntarget_position_m = "far"\n', "task.target_position_m"),
    "task_key_twice": ("[task]\nq0 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n"
                       "q0_deg = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n", "task.q0"),
    "missing_robot_key": ("[robot]\na = [0.0, 1.0]\nd = [0.0, 0.0]\noffset = [0.0, 0.0]\n",
                          "robot.alpha"),
    "wrong_type_dt": (TASK_OK.replace("dt_s = 0.1", 'dt_s = "fast"'), "task.dt_s"),
    "wrong_type_runs": ('[reliability]\nruns = "many"\n', "reliability.runs"),
    "bool_is_not_a_number": ("[reliability]\nthreshold_m = true\n", "reliability.threshold_m"),
    "wrong_type_robot_a": ('[robot]\na = "long"\nalpha = [0.0]\nd = [0.0]\noffset = [0.0]\n',
                           "robot.a"),
    "unknown_key": ("[optimizer]\nn_sweeps = 3\n", "optimizer.n_sweeps"),
    "unknown_task_key": (TASK_OK + "speed = 3\n", "task.speed"),
    "unknown_robot_key": ("[robot]\npreset = \"paper_arm\"\nlinks = 7\n", "robot.links"),
    "unknown_table": ("[plots]\ndpi = 300\n", "plots"),
    "unknown_preset": ('[robot]\npreset = "ur5"\n', "robot.preset"),
    "bad_choice": ('[reliability]\nsampling = "pink"\n', "reliability.sampling"),
    "dt_does_not_divide": (TASK_OK.replace("dt_s = 0.1", "dt_s = 0.3"), "task.dt_s"),
    "unreachable_target": (TASK_OK.replace("[6.89, 4.04, 4.81]", "[30.0, 0.0, 3.0]"),
                           "task.target_position_m"),
    "q0_wrong_length": (TASK_OK.replace("170.0, 0.0]", "170.0]"), "task.q0_deg"),
    "negative_const_deg": ("[error_model]\nconst_deg = -0.005\n", "error_model.const_deg"),
    "negative_coeff": ("[error_model]\ncoeff_per_deg2 = -1e-7\n", "error_model.coeff_per_deg2"),
    "error_model_wrong_length": ("[error_model]\ncenter_deg = [0.0, 1.0]\n",
                                 "error_model.center_deg"),
    "matched_out_of_range": ("[reliability]\nmatched_reliability = 1.5\n",
                             "reliability.matched_reliability"),
    "too_few_runs": ("[reliability]\nruns = 1\n", "reliability.runs"),
    "panda_standard": ('[robot]\npreset = "panda"\nconvention = "standard"\n',
                       "robot.convention"),
    "invalid_toml": ("[task\nq0 = 1\n", "--config"),
}


@pytest.mark.parametrize("name", sorted(BAD_CONFIGS))
def test_bad_config_fails_in_one_line_naming_the_key_and_writes_nothing(name, tmp_path, capsys):
    text, key = BAD_CONFIGS[name]
    out = tmp_path / "out"
    rc, stdout, err = _run(["reproduce", "--config", str(_bad(tmp_path, text)), "--out",
                            str(out), "--no-cache", "-q"], capsys)
    assert rc == 2
    assert err.count("\n") == 1, err  # one line, no traceback
    assert err.startswith(f"mrel-jax: error: {key}"), err
    assert stdout == ""
    assert not out.exists()


def test_bad_config_leaves_an_existing_empty_out_dir_empty(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    rc, _, err = _run(["reproduce", "--config",
                       str(_bad(tmp_path, "[error_model]\nconst_deg = -1.0\n")),
                       "--out", str(out), "--no-cache", "-q"], capsys)
    assert rc == 2 and "error_model.const_deg" in err
    assert list(out.iterdir()) == []


def test_missing_config_file(tmp_path, capsys):
    rc, _, err = _run(["reproduce", "--config", str(tmp_path / "nope.toml"), "--out",
                       str(tmp_path / "out"), "--no-cache"], capsys)
    assert rc == 2 and err.startswith("mrel-jax: error: --config: ") and "nope.toml" in err
    assert err.count("\n") == 1


@pytest.mark.parametrize("argv, needle", [
    (["--runs", "1"], "--runs"),
    (["--runs", "ten"], "--runs"),
    (["--sampling", "pink"], "--sampling"),
    (["--mode", "half"], "--mode"),
    (["--frobnicate"], "--frobnicate"),
])
def test_bad_flags_fail_in_one_line(argv, needle, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = _run(["reproduce", "--out", str(out), "--no-cache", *argv], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("mrel-jax: error: ") and needle in err, err
    assert not out.exists()


def test_out_path_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = _run(["reproduce", "--out", str(f), "--no-cache"], capsys)
    assert rc == 2 and "not a directory" in err and str(f) in err


def test_no_command_prints_help_and_fails(capsys):
    rc, _, err = _run([], capsys)
    assert rc == 2 and "reproduce" in err


# ----------------------------------------------------------------------------- config


def test_preset_is_the_paper_experiment():
    cfg = config.load().config
    assert cfg.robot.to_dict() == robots.paper_arm().to_dict()
    assert cfg.task.to_dict() == tasks.paper_task().to_dict()
    assert cfg.task.cycles == 400
    assert cfg.error_model.to_dict() == errors.paper_error_model().to_dict()
    assert cfg.reliability.threshold_m == 0.03
    assert cfg.reliability.matched_reliability == 0.3912
    assert cfg.reliability.runs == 500 and cfg.reliability.seed == 0
    assert cfg.optimizer.mode == "open"


def test_flags_override_config(small_toml):
    cfg = config.load(small_toml, {"reliability.runs": 7, "reliability.seed": 3,
                                   "optimizer.mode": "closed", "robot.convention": "modified",
                                   "reliability.sampling": "systematic"}).config
    assert cfg.reliability.runs == 7 and cfg.reliability.seed == 3
    assert cfg.optimizer.mode == "closed" and cfg.reliability.sampling == "systematic"
    assert cfg.robot.convention == "modified"
    # Keys the file does not give keep the preset's.
    assert cfg.optimizer.n_sweep == 7 and cfg.optimizer.reduction == "l1_decoupled"
    assert cfg.task.cycles == CYCLES and cfg.task.tracking_tolerance_m == 0.05


def test_full_dh_table_robot(tmp_path):
    arm = robots.paper_arm()
    d = arm.to_dict()
    table = "\n".join(f"{k} = {json.dumps(d[k])}" for k in ("a", "d", "alpha_deg", "offset_deg",
                                                             "q_min_deg", "q_max_deg"))
    p = _bad(tmp_path, "[robot]\n" + table + '\nconvention = "standard"\nname = "mine"\n' + TASK_OK)
    cfg = config.load(p).config
    assert cfg.robot.name == "mine"
    np.testing.assert_allclose(np.asarray(cfg.robot.a), np.asarray(arm.a))
    np.testing.assert_allclose(np.asarray(cfg.robot.alpha), np.asarray(arm.alpha))


def test_flag_errors_name_the_flag():
    with pytest.raises(config.ConfigError, match=r"^--runs \(reliability.runs\): must be an integer >= 2"):
        config.load(None, {"reliability.runs": 1}, flags={"reliability.runs": "--runs"})


# ----------------------------------------------------------------------------- bench, cache


def test_bench_dispatches_to_the_bench_harness(monkeypatch):
    from mrel_jax.app import bench

    seen = []
    monkeypatch.setattr(bench, "main", lambda argv: seen.append(argv) or 0)
    assert cli.main(["bench", "--quick", "x"]) == 0
    assert seen == [["--quick", "x"]]


def test_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv(cli.CACHE_ENV, str(tmp_path / "c"))
    assert cli.cache_dir() == tmp_path / "c"
    monkeypatch.delenv(cli.CACHE_ENV)
    assert cli.cache_dir() == Path.home() / ".cache" / "mrel_jax" / "xla"


def test_progress_lines_in_a_log():
    import io

    from mrel_jax.app.progress import ConsoleProgress

    buf = io.StringIO()
    p = ConsoleProgress(buf)
    p(0, 3, "problem")
    for i in range(1, 101):
        p(1, 3, f"gradient: {i}/100 total_z 1")
    p(2, 3, "monte_carlo")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[1/3] problem") and lines[-1].startswith("[3/3] monte_carlo")
    # One line per stage, not one per step of its loop.
    assert len([x for x in lines if "gradient" in x]) == 1 and len(lines) == 3
    assert "\r" not in buf.getvalue()  # not a terminal: plain lines for logs
    quiet = io.StringIO()
    ConsoleProgress(quiet, enabled=False)(0, 3, "x")
    assert quiet.getvalue() == ""


@pytest.mark.slow
def test_flags_reach_the_run_and_per_joint_schedules_get_a_column_per_joint(tmp_path, capsys):
    """Closed loop, systematic errors, a diagonal W per cycle: a second compile of the pipeline,
    so the smallest sizes and no stages beyond the paper (their files are then not written)."""
    p = _bad(tmp_path, TASK_OK + "[reliability]\nruns = 20\nfresh_runs = 200\n"
             "[optimizer]\nn_sweep = 5\nmax_steps = 3\nper_joint = true\n"
             "[beyond]\nenabled = false\n[readings]\nenabled = false\n")
    out = tmp_path / "out"
    rc, _, err = _run(["reproduce", "--config", str(p), "--out", str(out), "--no-cache", "-q",
                       "--mode", "closed", "--sampling", "systematic", "--seed", "4"], capsys)
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    inp = s["inputs"]
    assert (inp["mode"], inp["sampling"], inp["seed"], inp["per_joint"], inp["runs"]) == (
        "closed", "systematic", 4, True, 20)
    with (out / "schedule.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header == (["t_s", "w_baseline", "w_paper_procedure"]
                      + [f"w_gradient_j{j}" for j in range(1, 8)] + ["w_star"])
    assert {q.name for q in out.iterdir()} == FILES - {
        "readings.csv", "fig_beyond_reliability.png", "fig_explanations.png"}
    # Closed loop (CLIK) feeds the pose error back: far below the open-loop drift.
    assert s["max_tracking_error_m"]["baseline"] < 1e-3


# ----------------------------------------------------------------------------- degenerate input

SIX_JOINT_ARM = """
[robot]
a = [0.0, -0.425, -0.392, 0.0, 0.0, 0.0]
alpha_deg = [90.0, 0.0, 0.0, 90.0, -90.0, 0.0]
d = [0.089, 0.0, 0.0, 0.109, 0.095, 0.082]
offset_deg = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
[task]
q0_deg = [0.0, -90.0, 90.0, -90.0, -90.0, 0.0]
target_position_m = [0.3, 0.2, 0.4]
"""

DEGENERATE = {
    # Every std zero: Z vanishes on every path and the first gradient step is 0/0.
    "no_joint_error": ("[error_model]\nconst_deg = 0.0\ncoeff_per_deg2 = 0.0\n",
                       "error_model: const_deg and coeff_per_deg2 are both 0"),
    "no_joint_error_per_joint": ("[error_model]\nconst_deg = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "
                                 "0.0]\ncoeff_per_deg2 = 0.0\n", "error_model: "),
    # Six joints for a 6-D task: no null space for w.
    "no_redundancy": (SIX_JOINT_ARM, "robot: has 6 joints"),
    "zero_threshold": ("[reliability]\nthreshold_m = 0.0\n", "reliability.threshold_m: must be >"),
    "zero_runs": ("[reliability]\nruns = 0\n", "reliability.runs: must be an integer >= 2"),
    "target_out_of_reach": (TASK_OK.replace("[6.89, 4.04, 4.81]", "[30.0, 0.0, 3.0]"),
                            "task.target_position_m: "),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_inputs_are_refused_when_the_config_is_read(name, tmp_path):
    text, message = DEGENERATE[name]
    with pytest.raises(config.ConfigError) as info:
        config.load(_bad(tmp_path, text))
    assert str(info.value).startswith(message), info.value
    assert "\n" not in str(info.value)


def test_degenerate_inputs_are_refused_by_the_library_config():
    task = tasks.Task.from_dict(tomllib_loads(TASK_OK)["task"])
    with pytest.raises(ValueError, match="^error_model: "):
        experiment.Config(robots.paper_arm(), task,
                          errors.QuadraticErrorModel(coeff_per_deg2=0.0, const_deg=0.0))
    with pytest.raises(ValueError, match="^error_model: std"):
        experiment.Config(robots.paper_arm(), task,
                          errors.FunctionErrorModel(lambda q, p: 0.0 * q, {}))
    six = config.build_robot(tomllib_loads(SIX_JOINT_ARM)["robot"])
    six_task = tasks.Task.from_dict({**tomllib_loads(TASK_OK)["task"],
                                     **tomllib_loads(SIX_JOINT_ARM)["task"]})
    with pytest.raises(ValueError, match="^robot: has 6 joints.*at least 7"):
        experiment.Config(six, six_task)
    # One joint without error is a model like any other (the other joints carry the error).
    experiment.Config(robots.paper_arm(), task, errors.QuadraticErrorModel(
        coeff_per_deg2=0.0, const_deg=[0.0, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0]))


def tomllib_loads(text):
    import tomllib

    return tomllib.loads(text)


# ----------------------------------------------------------------------------- config messages


DH_DEG = ("[robot]\na = [0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0]\nd = [0.6, 0.5, 0.5, 0.5, 0.5, 0.5, "
          "0.6]\n")


@pytest.mark.parametrize("text, key", [
    # Angles in degrees (the reference's spelling): the missing key is offset_deg.
    (DH_DEG + "alpha_deg = [90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0]\n", "robot.offset_deg: "),
    (DH_DEG + "offset_deg = [0.0, 90.0, 0.0, 0.0, 0.0, -90.0, 0.0]\n", "robot.alpha_deg: "),
    # A table that writes its angles in radians is told the radian key.
    (DH_DEG + "alpha = [1.5, -1.5, 0.0, 0.0, 1.5, -1.5, 0.0]\n", "robot.offset: "),
    (DH_DEG + "units = {angles = \"deg\"}\nalpha = [90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0]\n",
     "robot.offset: "),
    ("[robot]\nd = [0.6]\nalpha_deg = [90.0]\noffset_deg = [0.0]\n", "robot.a: "),
])
def test_missing_dh_key_is_named_as_the_user_writes_it(text, key, tmp_path):
    with pytest.raises(config.ConfigError) as info:
        config.load(_bad(tmp_path, text))
    assert str(info.value).startswith(key + "required key missing"), info.value


def test_duplicate_key_is_named_with_its_table_and_lines(tmp_path):
    p = _bad(tmp_path, "[reliability]\nruns = 10\nseed = 1\n\n[optimizer]\nmax_steps = 3\n"
                       "max_steps = 4\n")
    with pytest.raises(config.ConfigError) as info:
        config.load(p)
    assert str(info.value).startswith("optimizer.max_steps: given twice"), info.value
    assert "lines 6 and 7" in str(info.value)
    # A table given twice: tomllib's own message names it.
    with pytest.raises(config.ConfigError, match="reliability"):
        config.load(_bad(tmp_path, "[reliability]\nruns = 10\n[reliability]\nseed = 2\n"))


def test_written_values_are_the_decimals_given():
    rng = np.random.default_rng(0)
    given = np.round(rng.uniform(-170.0, 170.0, size=(200, 7)), 2)
    # The values the conversion disturbs (degrees -> radians -> degrees), so the test can fail.
    noisy = np.degrees(np.radians(given)) != given
    assert noisy.sum() > 20
    base = tomllib_loads(TASK_OK)["task"]
    for q in given:
        task = tasks.Task.from_dict({**base, "q0_deg": q.tolist()})
        assert task.to_dict()["q0_deg"] == q.tolist()
    arm = robots.paper_arm().to_dict()
    arm["q_min_deg"] = given[0].tolist()
    arm["q_max_deg"] = (given[0] + 190.0).round(2).tolist()
    from mrel_jax.arm.robot import DHRobot

    back = DHRobot.from_dict(arm).to_dict()
    assert back["q_min_deg"] == arm["q_min_deg"] and back["q_max_deg"] == arm["q_max_deg"]


def test_python_snippet_of_the_usage_guide(small_experiment, tmp_path, monkeypatch):
    """docs/usage.md's own-Config snippet, run as written: its Config is the one `reproduce`
    builds from the small run's TOML (so the record is the suite's small run, not recomputed),
    and its files are the command's files."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "usage.md").read_text()
    code = re.search(r"<!-- python-run:begin -->\n```python\n(.*?)```\n<!-- python-run:end -->",
                     text, re.S).group(1)
    expected = config.load(small_experiment.config).config
    seen = {}

    def run(cfg, **kwargs):
        seen["config"] = cfg
        return small_experiment.record

    monkeypatch.setattr(experiment, "run", run)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "usage.md", "exec"), {})
    cfg = seen["config"]
    assert cfg.robot.to_dict() == expected.robot.to_dict()
    assert cfg.task.to_dict() == expected.task.to_dict()
    assert cfg.error_model.to_dict() == expected.error_model.to_dict()
    for name in ("reliability", "optimizer", "beyond", "readings"):
        assert getattr(cfg, name) == getattr(expected, name), name
    assert {p.name for p in (tmp_path / "my_run").iterdir()} == FILES
    assert sorted(p.name for p in tmp_path.iterdir()) == ["my_run"]  # no staging, no lock
