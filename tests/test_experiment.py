"""`experiment.run` and its `Record`, on a run of the user's own kind: the Panda preset, a task
of its own, a 0.5 mm threshold (nothing of the paper's setting), the stages beyond the paper
off. The record is checked against direct calls of the stages' functions (the Monte Carlo on
the record's paths with the same key, scipy's Clopper-Pearson intervals), the expensive steps
are counted from outside (each runs once), and the report of this run is checked to speak of
it: its threshold, its arm, no paper figures. The configuration's checks (too few cycles, no
error, no redundancy), a diverged candidate and the beyond curve's grid are checked without a
run."""

import contextlib
import dataclasses
import inspect
import io
import json
import math
import tomllib
import types

import numpy as np
import pytest
import scipy.stats

from mrel_jax import experiment, optimize
from mrel_jax.accuracy import joint_errors
from mrel_jax.app import config, report
from mrel_jax.app.files import json_ready
from mrel_jax.arm import robots
from mrel_jax.motion import planning, tasks
from mrel_jax import reliability as rel
from mrel_jax.reliability import rare_events
from _oracles import SIX_JOINT_ARM, SMALL_TASK_TOML

THRESHOLD_M = 0.0005
RUNS = 50


def panda_config(**reliability) -> experiment.Config:
    panda = robots.panda()
    q0 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
    task = tasks.task_to_configuration(panda, q0, q0 + 0.1, duration_s=2.0, accel_time_s=0.5,
                                       dt_s=0.1)
    settings = dict(threshold_m=THRESHOLD_M, runs=RUNS, fresh_runs=0, matched_reliability=0.5)
    settings.update(reliability)
    # The sizes of the suite's small run (tests/_oracles.SMALL_TOML): its programs are reused.
    return experiment.Config(panda, task,
                             reliability=experiment.ReliabilitySettings(**settings),
                             optimizer=experiment.OptimizerSettings(n_sweep=7, max_steps=5),
                             beyond=experiment.BeyondSettings(enabled=False),
                             readings=experiment.ReadingsSettings(max_steps=2))


@pytest.fixture(scope="module")
def counted_run():
    """One run of `panda_config`, counting from outside the constant-w sweeps planned, the
    feasible-interval searches and the problems built; and its text progress."""
    counts = {"sweep": 0, "feasible_interval": 0, "make_problem": 0}

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)
        return wrapped

    stream, out, err = io.StringIO(), io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(optimize, "_sweep", counting("sweep", optimize._sweep))
        mp.setattr(planning, "feasible_interval",
                   counting("feasible_interval", planning.feasible_interval))
        mp.setattr(optimize, "make_problem", counting("make_problem", optimize.make_problem))
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            record = experiment.run(panda_config(), progress=experiment.TextProgress(stream))
    counts["printed"] = out.getvalue() + err.getvalue()
    return record, counts, stream.getvalue()


def test_record_is_frozen_and_typed(counted_run):
    record = counted_run[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.failure = {}
    assert isinstance(record.optimum, experiment.TrackingOptimumStage)
    assert all(isinstance(v, experiment.PaperReading) for v in record.paper_readings.values())
    assert record.reliability_objective is None and record.readings is not None
    assert set(record.skipped) == set(experiment.BEYOND_STAGES)


def test_reliability_is_a_direct_monte_carlo_on_the_record_paths(counted_run):
    record = counted_run[0]
    cfg, r = record.config, record.config.reliability
    for name, q in [*((c, record.candidates[c].path.q) for c in experiment.CANDIDATES),
                    ("tracking_optimum", record.optimum.result.q)]:
        rows = np.asarray(q)[1:]
        thresholds = [r.threshold_m] if name in record.monte_carlo else \
            [r.threshold_m, record.matched.threshold_m]
        direct = rel.monte_carlo(cfg.robot, rows, joint_errors.joint_std_along(cfg.error_model,
                                                                              rows),
                                 np.asarray(thresholds), runs=r.runs, key=r.seed,
                                 sampling=r.sampling)
        got = record.monte_carlo.get(name) or record.optimum.mc
        np.testing.assert_array_equal(np.asarray(got.max_error), np.asarray(direct.max_error))
        np.testing.assert_array_equal(np.asarray(got.reliability), np.asarray(direct.reliability))
    # The joint std and margins the report draws are those of the path.
    c = record.candidates["gradient"]
    np.testing.assert_allclose(c.joint_std, np.asarray(
        joint_errors.joint_std_along(cfg.error_model, c.path.q)), rtol=1e-15)
    margins = planning.path_margins(cfg.robot, cfg.task, c.path)
    assert set(c.margins) == set(margins)
    for k in margins:
        np.testing.assert_array_equal(c.margins[k], np.asarray(margins[k]))


def _clopper_pearson(k, n, confidence):
    a = 1 - confidence
    lo = np.where(k == 0, 0.0, scipy.stats.beta.ppf(a / 2, k, n - k + 1))
    hi = np.where(k == n, 1.0, scipy.stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def test_curves_hold_intervals_at_the_configured_confidence(counted_run):
    record = counted_run[0]
    cur = record.curve
    maxima = np.stack([np.asarray(record.monte_carlo[c].max_error) for c in cur.names])
    k = (maxima[:, :, None] < cur.thresholds[None, None, :]).sum(axis=1)
    lo, hi = _clopper_pearson(k, RUNS, record.config.reliability.confidence)
    np.testing.assert_allclose(cur.reliability, k / RUNS, rtol=0, atol=1e-15)
    np.testing.assert_allclose(cur.ci_low, lo, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cur.ci_high, hi, rtol=1e-9, atol=1e-12)
    assert record.config.reliability.threshold_m in cur.thresholds
    # Another confidence gives its own intervals (the curve is not drawn at a fixed 95 %).
    narrow = experiment._curve(cur.names, maxima,
                               experiment.ReliabilitySettings(confidence=0.5), ())
    k = (maxima[:, :, None] < narrow.thresholds[None, None, :]).sum(axis=1)
    lo, hi = _clopper_pearson(k, RUNS, 0.5)
    np.testing.assert_allclose(narrow.ci_low, lo, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(narrow.ci_high, hi, rtol=1e-9, atol=1e-12)


def test_expensive_steps_run_once(counted_run):
    record, counts, _ = counted_run
    combos = 2 * 2 * 2  # conventions x h units x eq. 23 readings; the main one is reused
    # One sweep over the interval for both readings there, one for the paper's own interval;
    # the readings table plans every other combination once.
    assert counts["sweep"] == 2 + (combos - 1)
    assert counts["feasible_interval"] == 2 + (combos - 1)  # every constraint, tracking only
    assert counts["make_problem"] == 1 + (combos - 1)
    # The main combination's rows are the main run's paths on the same draws.
    r = record.config.reliability
    main = [row for row in record.readings if row["convention"] == record.config.robot.convention
            and row["h_unit"] == "rad" and row["eq23"] == "std" and row["sampling"] == r.sampling]
    assert len(main) == 1
    assert main[0]["interval_low"] == record.interval.low
    for c in ("baseline", "paper_procedure"):
        assert main[0][f"{c}_R_threshold"] == float(record.monte_carlo[c].reliability[0])


def test_text_progress_one_line_per_stage_with_an_estimate(counted_run):
    record, _, text = counted_run
    lines = text.splitlines()
    stages = [n for n in experiment.STAGES if n not in record.skipped]
    assert len(lines) == len(stages) + 1  # and the total; no line per loop step
    for line, name in zip(lines, stages):
        assert name in line
    assert all("s left)" in line for line in lines[1:-1])
    assert "done in" in lines[-1]


def test_the_library_prints_nothing_unless_asked(counted_run, capfd):
    assert counted_run[1]["printed"] == ""  # the progress went to its own stream only
    with pytest.raises(ValueError, match="progress: must be None"):
        experiment.run(panda_config(), progress="loud")  # refused before any stage
    assert capfd.readouterr() == ("", "")


def test_report_speaks_of_this_run(counted_run):
    record = counted_run[0]
    summary = json.loads(json.dumps(report.build_summary(record)))
    md = report.report_markdown(summary, report.figure_names(record))
    console = report.summary_text(summary)
    assert not report.is_paper_setting(summary)
    # The results, in words and the table (the readings of the paper's procedure below them
    # include its own interval +-3e-5 by name: that is a reading, not a comparison).
    results = md.split("## The paper's procedure in its readings")[0]
    for text in (md, console):
        assert "30 mm" not in text and "0.03 m" not in text and "paper's 39" not in text
        for paper_number in ("39.12", "73.77"):
            assert paper_number not in text, paper_number
        assert "0.5 mm" in text and "panda" in text and "50 %" in text
    for text in (results, console):
        assert "3e-5" not in text and "3e-05" not in text and "paper reported" not in text
    assert "| quantity | this run |" in results
    assert "R at 0.5 mm" in console and "tracking optimum" in console


def test_failure_curve_at_fractions_of_the_threshold(counted_run):
    record = counted_run[0]
    fc = record.failure_curve
    np.testing.assert_allclose(fc.thresholds,
                               np.array(experiment.FAILURE_CURVE_FRACTIONS) * THRESHOLD_M)
    assert fc.names == (*experiment.CANDIDATES, "tracking_optimum")
    i = list(experiment.FAILURE_CURVE_FRACTIONS).index(1.0)
    for j, name in enumerate(fc.names):
        assert fc.estimates[j][i] == record.failure[name]  # the threshold's own estimate
    p = fc.column("p_f")
    assert np.all(np.diff(p, axis=1) <= 1e-12)  # P_f falls with the threshold
    # Plain Monte Carlo on the record's draws agrees where it resolves P_f.
    for j, name in enumerate(experiment.CANDIDATES):
        m = np.asarray(record.monte_carlo[name].max_error)
        for t, est in zip(fc.thresholds, fc.estimates[j]):
            mc = np.mean(m >= t)
            assert abs(mc - est.p_f) <= 4 * np.sqrt(max(est.p_f * (1 - est.p_f), 1e-4) / RUNS)


def test_underflowing_failure_probability_is_reported_as_a_bound(counted_run):
    record = counted_run[0]
    cfg = record.config
    rows = np.asarray(record.candidates["baseline"].path.q)[1:]
    std = 1e-3 * np.asarray(joint_errors.joint_std_along(cfg.error_model, rows))
    # A thousandth of the errors: P(max error >= 0.5 mm) is below every float.
    tiny = rare_events.failure_probability(cfg.robot, rows, std, THRESHOLD_M, key=0)
    assert tiny.p_f == 0.0 or not np.isfinite(tiny.p_f)
    rec = dataclasses.replace(record, failure={**record.failure, "baseline": tiny})
    summary = json.loads(json.dumps(report.build_summary(rec)))
    table = report.failure_table(summary)
    line = next(x for x in table.splitlines() if x.startswith("| baseline |"))
    assert "| < " in line
    report.report_markdown(summary, [])
    assert "0.5 mm" in table and "CoV:" in table and "FORM:" in table


def test_a_task_too_fast_for_the_tracking_optimum_skips_that_stage_with_the_reason(
        counted_run, monkeypatch):
    # The tracking optimum finds on its grid that the task asks more speed than the joints
    # have (tracking_optimum.NoFeasiblePath): the run goes on without that stage and says why;
    # every other stage's result is the one the same configuration gives with the stage.
    from mrel_jax.beyond import tracking_optimum

    reason = "no speed-feasible tracking path on the grid: no node of cycle 3 (t = 0.3 s)"

    def refuse(*args, **kwargs):
        raise tracking_optimum.NoFeasiblePath(f"tracking_optimum: {reason}")

    monkeypatch.setattr(tracking_optimum, "tracking_optimum", refuse)
    record = experiment.run(panda_config())
    full = counted_run[0]
    assert record.optimum is None and record.skipped["tracking_optimum"] == reason
    assert "tracking_optimum" not in record.failure and "tracking_optimum" in full.failure
    for name in experiment.CANDIDATES:
        np.testing.assert_array_equal(record.monte_carlo[name].max_error,
                                      full.monte_carlo[name].max_error)
    summary = json.loads(json.dumps(report.build_summary(record)))
    assert summary["skipped"]["tracking_optimum"] == reason
    assert f"Skipped: tracking_optimum ({reason})." in report.report_markdown(summary, [])


def test_compile_seconds_fill_every_stage_of_the_record(counted_run):
    record = counted_run[0]
    assert set(record.compile_s) == set(record.timings_s)
    for stage, parts in record.compile_s.items():
        assert set(parts) == {"trace", "lower", "compile"}
        assert all(v >= 0.0 for v in parts.values()), stage
        assert sum(parts.values()) <= record.timings_s[stage] * (1 + 1e-9) + 1e-3, stage


# In a fresh interpreter: importing every module of the package adds no JAX monitoring listener
# and changes no JAX setting but float64 (README) nor any environment variable; the stage clock
# registers its listener once, at the first run's stages, and attributes a program it did not
# see before to the stage that traced it.
_IMPORT_CHECK = """
import importlib, os, pkgutil, sys
import jax, jax.numpy as jnp
from jax._src import monitoring

LISTS = ("_event_listeners", "_event_duration_secs_listeners", "_event_time_span_listeners",
         "_scalar_listeners")
counts = lambda: {k: len(getattr(monitoring, k)) for k in LISTS}
before, config, env = counts(), dict(jax.config.values), dict(os.environ)
import mrel_jax
for info in pkgutil.walk_packages(mrel_jax.__path__, "mrel_jax."):
    importlib.import_module(info.name)
assert counts() == before, (before, counts())
changed = {k for k, v in jax.config.values.items() if config.get(k) != v}
assert changed == {"jax_enable_x64"}, changed
assert dict(os.environ) == env

from mrel_jax import experiment
stages = experiment._Stages(["fresh", "idle"], None)
experiment._Stages(["again"], None)
with stages("fresh"):
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.25)(jnp.arange(5.0)).block_until_ready()
with stages("idle"):
    pass
after = counts()
assert after["_event_duration_secs_listeners"] == before["_event_duration_secs_listeners"] + 1
assert stages.compile["fresh"]["trace"] > 0.0 and stages.compile["fresh"]["lower"] > 0.0
assert stages.compile["idle"] == {"trace": 0.0, "lower": 0.0, "compile": 0.0}
print("ok")
"""


def test_import_has_no_side_effects_beyond_float64():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _IMPORT_CHECK], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


# ----------------------------------------------------------------------------- the configuration


def _cycles_task(cycles):
    return tasks.paper_task().replace(duration_s=2.0, accel_time_s=0.5, dt_s=2.0 / cycles)


@pytest.mark.parametrize("cycles", [1, 2, experiment.MIN_CYCLES - 1])
def test_too_few_cycles_rejected_up_front_with_the_minimum(cycles):
    task = _cycles_task(cycles)
    assert task.cycles == cycles
    with pytest.raises(ValueError) as exc:
        experiment.Config(robots.paper_arm(), task)
    msg = str(exc.value)
    assert msg.startswith("dt_s: ")
    assert f"at least {experiment.MIN_CYCLES} cycles" in msg
    assert "six-Gaussian fit" in msg  # the reason
    assert msg.endswith(f"= {cycles}")


def test_the_minimum_is_the_fit_s_parameter_count_and_is_accepted():
    # a, b, c per Gaussian (eq. 24), as many Gaussians as the paper procedure fits by default.
    gaussians = inspect.signature(optimize.paper_procedure).parameters["gaussians"].default
    assert experiment.MIN_CYCLES == 3 * gaussians
    task = _cycles_task(experiment.MIN_CYCLES)
    assert experiment.Config(robots.paper_arm(), task).task.cycles == experiment.MIN_CYCLES


TASK_OK = SMALL_TASK_TOML  # the small run's task: a reachable line of 20 cycles



def test_degenerate_inputs_are_refused_by_the_library_config():
    task = tasks.Task.from_dict(tomllib.loads(TASK_OK)["task"])
    with pytest.raises(ValueError, match="^error_model: "):
        experiment.Config(robots.paper_arm(), task,
                          joint_errors.QuadraticErrorModel(coeff_per_deg2=0.0, const_deg=0.0))
    with pytest.raises(ValueError, match="^error_model: std"):
        experiment.Config(robots.paper_arm(), task,
                          joint_errors.FunctionErrorModel(lambda q, p: 0.0 * q, {}))
    six = config.build_robot(tomllib.loads(SIX_JOINT_ARM)["robot"])
    six_task = tasks.Task.from_dict({**tomllib.loads(TASK_OK)["task"],
                                     **tomllib.loads(SIX_JOINT_ARM)["task"]})
    with pytest.raises(ValueError, match="^robot: has 6 joints.*at least 7"):
        experiment.Config(six, six_task)
    # One joint without error is a model like any other (the other joints carry the error).
    cfg = experiment.Config(robots.paper_arm(), task, joint_errors.QuadraticErrorModel(
        coeff_per_deg2=0.0, const_deg=[0.0, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert np.count_nonzero(np.asarray(cfg.error_model.std(task.q0))) == 1


def test_with_parts_checks_the_new_parts_and_keeps_the_pair(monkeypatch):
    """`Config.with_parts` (a study's many points on one robot and task) gives the full
    constructor's Config, refuses what the constructor refuses about the new parts, and does
    not run the robot-task pair's check again."""
    task = tasks.Task.from_dict(tomllib.loads(TASK_OK)["task"])
    cfg = experiment.Config(robots.paper_arm(), task)
    model = joint_errors.QuadraticErrorModel(const_deg=0.02)
    rel_settings = experiment.ReliabilitySettings(runs=40, threshold_m=0.01)
    full = experiment.Config(cfg.robot, cfg.task, model, reliability=rel_settings)

    def no_pair_check(*args, **kwargs):
        raise AssertionError("the robot-task pair was checked again")

    monkeypatch.setattr(tasks, "check_task", no_pair_check)
    got = cfg.with_parts(error_model=model, reliability=rel_settings)
    assert (got.robot, got.task) == (cfg.robot, cfg.task) == (full.robot, full.task)
    assert got.error_model is model and got.reliability is rel_settings
    assert (got.optimizer, got.beyond, got.readings) == (full.optimizer, full.beyond,
                                                         full.readings)
    assert cfg.error_model is not model and cfg.reliability is not rel_settings  # untouched
    with pytest.raises(ValueError, match="^error_model: const_deg and coeff_per_deg2 are both 0"):
        cfg.with_parts(error_model=joint_errors.QuadraticErrorModel(coeff_per_deg2=0.0,
                                                                    const_deg=0.0))
    with pytest.raises(ValueError, match="^error_model: std"):
        cfg.with_parts(error_model=joint_errors.FunctionErrorModel(lambda q, p: 0.0 * q, {}))
    with pytest.raises(ValueError, match="^reliability: must be a ReliabilitySettings"):
        cfg.with_parts(reliability={"runs": 40})
    with pytest.raises(ValueError, match="^robot: with_parts replaces error_model"):
        cfg.with_parts(robot=robots.panda())
    with pytest.raises(ValueError, match="^runs: not a Config field"):
        cfg.with_parts(runs=40)


# ----------------------------------------------------------------------------- without a run


def test_a_diverged_candidate_lists_every_violation_and_writes_nan():
    """The paper task planned with w = 1e6 (the null-space term blows the joints up): the
    experiment's candidate lists the planner's violations, and summary.json writes NaN as
    "nan", never null or 0."""
    arm, task = robots.paper_arm(), tasks.paper_task()
    path = planning.plan_path(arm, task, 1e6)
    assert planning.first_nonfinite_row(path) is not None
    problem = types.SimpleNamespace(robot=arm, task=task,
                                    error_model=joint_errors.paper_error_model())
    ev = types.SimpleNamespace(path=path, total_z=float("nan"))
    cand = experiment._candidate(problem, "w=1e6", np.full(task.cycles, 1e6), ev)
    want = [v.as_dict() for v in planning.constraint_report(arm, task, path)]
    assert want and [v.as_dict() for v in cand.violations] == want
    data = json_ready({"constraints": [v.as_dict() for v in cand.violations],
                       "total_Z": cand.total_z})
    text = json.dumps(data, allow_nan=False)
    assert math.isnan(cand.total_z) and data["total_Z"] == "nan"
    assert '"max_excess": "nan"' in text
    assert '"max_excess": null' not in text and '"total_Z": null' not in text


def test_beyond_curve_grid_follows_the_maxima():
    """Maxima all above 5 mm start the grid above 0 (no 5 mm of flat zero), just below the
    smallest maximum, and the grid reaches past the 99th percentile."""
    rng = np.random.default_rng(0)
    maxima = np.stack([lo + 1e-3 * rng.random(50) for lo in (5.5e-3, 5.5e-3, 5.5e-3, 5.6e-3,
                                                              5.4e-3)])
    grid, r, lo, hi = experiment._beyond_grid_curve(maxima, 0.95)
    assert 5e-3 < grid[0] <= maxima.min()
    assert grid[-1] >= np.quantile(maxima, 0.99)
    # The curve on that grid is the empirical reliability of each row (eq. 1, strict).
    np.testing.assert_array_equal(r, np.mean(maxima[:, :, None] < grid[None, None, :], axis=1))
    assert np.all((lo <= r) & (r <= hi))


# --------------------------------------------------------------------------- the time left


def _stages_done(done):
    """A `_Stages` over every stage with ``done`` {name: (compile s, run s)} finished."""
    st = experiment._Stages(list(experiment.STAGES), None)
    for name, (c, r) in done.items():
        st.compile[name] = {"trace": 0.0, "lower": 0.0, "compile": c}
        st.timings[name] = c + r
    return st


def test_time_left_from_the_compiling_and_the_running_of_the_stages_done():
    C, R, P = experiment.STAGE_COMPILE_S, experiment.STAGE_RUN_S, experiment.ESTIMATE_PRIOR_S
    first = ("problem", "feasible_interval", "paper_procedure")
    rest = experiment.STAGES[3:]
    assert _stages_done({}).left_s("problem") is None
    # Stages that took what they took in the reference run: the reference's time left.
    st = _stages_done({n: (C[n], R[n]) for n in first})
    assert st.left_s("gradient") == pytest.approx(sum(C[n] + R[n] for n in rest), rel=1e-12)
    # A warm cache (nothing compiled) and runs three times as long: the compiling left shrinks
    # to its prior share, the running left triples (up to the prior), as a closed form.
    st = _stages_done({n: (0.0, 3 * R[n]) for n in first})
    rc, rr = sum(C[n] for n in first), sum(R[n] for n in first)
    k_c, k_r = P / (rc + P), (3 * rr + P) / (rr + P)
    want = sum(k_c * C[n] + k_r * R[n] for n in rest)
    assert st.left_s("gradient") == pytest.approx(want, rel=1e-12)
    # The estimate at a later stage counts only the stages from there on.
    assert st.left_s("readings") == pytest.approx(k_c * C["readings"] + k_r * R["readings"])


# ----------------------------------------------------------------------------- feasibility first


def _slow_panda_config():
    """`panda_config` with joint 4's speed limit a fifth of what its w = 0 path needs."""
    cfg = panda_config()
    path = planning.plan_path(cfg.robot, cfg.task, 0.0, mode=cfg.optimizer.mode)
    need = np.max(np.abs(np.diff(np.asarray(path.q), axis=0)), axis=0) / cfg.task.dt_s
    qd_max = np.asarray(cfg.robot.qd_max, dtype=float).copy()
    qd_max[3] = need[3] / 5
    return dataclasses.replace(cfg, robot=cfg.robot.replace(qd_max=qd_max)), path, qd_max[3]


def test_a_path_the_arm_cannot_follow_stops_before_any_monte_carlo(monkeypatch):
    cfg, path, limit = _slow_panda_config()

    def no_monte_carlo(*args, **kwargs):
        raise AssertionError("a Monte Carlo ran on an infeasible path")

    monkeypatch.setattr(rel, "measure_path", no_monte_carlo)
    with pytest.raises(experiment.InfeasiblePath) as e:
        experiment.run(cfg)
    # The first violation, found here by hand: the first cycle whose joint-4 speed (forward
    # difference of the planned joint path) passes the limit.
    speed = np.abs(np.diff(np.asarray(path.q)[:, 3])) / cfg.task.dt_s
    k = int(np.argmax(speed > limit)) + 1
    msg = str(e.value)
    assert msg.startswith("task: the planned path (w = 0) cannot be followed: speed limit "
                          f"broken at cycle {k} (t = {k * cfg.task.dt_s:g} s): joint 4 velocity = ")
    assert f"limit +-{limit:.4g} rad/s" in msg


def test_an_unmet_limit_is_never_better_whatever_the_test_says():
    """Two paths ten times under the threshold in every run against a baseline over it in
    every run: the one that breaks a limit is "infeasible", the other "better"."""
    r = experiment.ReliabilitySettings(fresh_runs=0)
    matched = types.SimpleNamespace(threshold_m=1.0)
    maxima = {"baseline": np.full(50, 2.0), "kept": np.full(50, 0.1), "broken": np.full(50, 0.1)}
    paths = dict.fromkeys(maxima)
    out = experiment._confirm(r, matched, paths, maxima, None,
                              {"baseline": False, "kept": False, "broken": True})
    assert out["kept"].verdict == "better" and out["broken"].verdict == "infeasible"
    assert out["broken"].main.p_value == out["kept"].main.p_value < 1e-10  # the test is kept


def test_a_short_table_of_poses_is_refused_by_its_span_not_a_duration_it_lacks():
    from mrel_jax.arm import geometry

    arm = robots.paper_arm()
    q0 = np.radians([-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0])
    T = np.asarray(mj_fk(arm, q0))
    angles = [np.asarray(geometry.matrix_to_rpy(T[:3, :3]))] * 3
    p = T[:3, 3]
    task = tasks.trajectory_task(arm, q0, [0.0, 0.5, 1.0], [p, p + [0.05, 0, 0],
                                                           p + [0.1, 0, 0]], angles, dt_s=0.1)
    with pytest.raises(ValueError) as e:
        experiment.Config(arm, task)
    msg = str(e.value)
    assert "duration_s" not in msg and "the table of timed poses spans 1 s" in msg
    assert msg.endswith("= 10")


def mj_fk(arm, q):
    import mrel_jax as mj

    return mj.forward_kinematics(arm, q)


def test_a_threshold_beyond_any_error_the_arm_can_make_is_refused_up_front(tmp_path):
    arm, task = robots.paper_arm(), tasks.paper_task()
    top = rel.max_possible_error_m(arm)
    # Independently: no two configurations are farther apart than the bound (a spot check of
    # what `max_possible_error_m` promises), so a threshold past it can never be exceeded.
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(arm.q_min), np.asarray(arm.q_max)
    qs = lo + (np.clip(hi, -7, 7) - np.clip(lo, -7, 7)) * rng.random((200, 7))
    qs = np.clip(qs, np.clip(lo, -7, 7), np.clip(hi, -7, 7))
    import mrel_jax as mj

    p = np.stack([np.asarray(mj.ee_position(arm, q)) for q in qs])
    assert np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)) <= top
    with pytest.raises(ValueError, match=r"^threshold_m: 1e\+09 m is beyond the largest "):
        experiment.Config(arm, task, reliability=experiment.ReliabilitySettings(threshold_m=1e9))
    experiment.Config(arm, task, reliability=experiment.ReliabilitySettings(
        threshold_m=0.99 * top))
    cfg = tmp_path / "huge.toml"
    cfg.write_text("[reliability]\nthreshold_m = 1e9\n")
    with pytest.raises(config.ConfigError, match=r"^reliability\.threshold_m: 1e\+09 m is "):
        config.load(cfg)


def test_a_failure_probability_below_every_double_is_its_bound_without_a_search():
    """At 20 m on the paper's 400-cycle path (errors of millimetres) the rare-event stage
    reports the Gaussian-ball bound, an interval that holds its estimate, and no search."""
    cfg = experiment.paper_config()
    path = planning.plan_path(cfg.robot, cfg.task, 0.0, mode=cfg.optimizer.mode)
    f = experiment._failure(cfg, np.asarray(path.q), 20.0)
    assert f.method == "negligible"
    assert 0.0 <= f.ci_low <= f.p_f <= f.ci_high < rare_events.NEGLIGIBLE_BELOW
    assert math.copysign(1.0, f.p_f) == 1.0  # no -0
