"""Parameter studies (`mrel_jax.study`, `mrel_jax.app.study_run`, `mrel-jax study`): determinism,
oracles, resumption, scale-out and user errors.

One small study throughout (the 20-cycle task of test_cli's SMALL_TOML, 50 runs, 2 error levels
x 2 samplings, two thresholds), so every test after the first reuses its compiled programs. The
subprocess runs (SIGINT, resume) and the Dask workers read the run's persistent compilation
cache (conftest.py).

What is checked: a row equals an independent `reliability.measure_path` of its point with the
key the study documents (`study.point_key`); tables are identical (every column, bit for bit)
whatever the chunk size, in-process or on a 2-worker Dask cluster, with a worker killed mid-study,
and after an interrupted (SIGINT) and resumed command; nothing recompiles per point; bad specs
fail in one line naming the key, exit status 2.
"""

import copy
import json
import logging
import os
import signal
import struct
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

from mrel_jax import experiment, optimize, study
from mrel_jax.beyond import explain
from mrel_jax.accuracy import joint_errors
from mrel_jax.motion import planning, tasks
from mrel_jax.arm import robots
from mrel_jax import reliability as rel
from mrel_jax.app import study_cli, study_run
from mrel_jax.study import evaluate
from _oracles import SMALL_TASK_TOML, sigint_inside_a_gc_callback  # noqa: E402

SMALL_SPEC = """
thresholds_m = [0.01, 0.03]
chunk_size = 3
stages = ["baseline", "failure_probability"]

{task}
[base.reliability]
runs = 50

[[axis]]
key = "error_model.const_deg"
values = [0.005, 0.02]

[[axis]]
key = "reliability.sampling"
values = ["white", "systematic"]
""".replace("{task}", SMALL_TASK_TOML.replace("[task]", "[base.task]"))
RUNS = 50
THRESHOLDS = [0.01, 0.03]


def doc(**changes):
    """The small spec's TOML document with top-level keys replaced."""
    d = tomllib.loads(SMALL_SPEC)
    d.update(changes)
    return d


def spec(**changes):
    return study_cli.spec_from_tables(doc(**changes))


def toml_text(d) -> str:
    """A TOML rendering of the simple documents used here (top-level scalars and lists,
    [base.*] tables, [[axis]] entries)."""
    def val(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        return json.dumps(v)

    lines = [f"{k} = {val(v)}" for k, v in d.items() if k not in ("base", "axis")]
    for name, table in d.get("base", {}).items():
        lines += [f"[base.{name}]", *(f"{k} = {val(v)}" for k, v in table.items())]
    for a in d.get("axis", []):
        lines += ["[[axis]]", *(f"{k} = {val(v)}" for k, v in a.items())]
    return "\n".join(lines) + "\n"


def assert_tables_equal(a, b):
    assert list(a) == list(b)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def small_task():
    return tasks.Task(q0=np.radians([-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0]),
                      target_position=np.array([6.89, 4.04, 4.81]),
                      target_angles=np.array([-2.3, -0.4, -0.94]), duration_s=2.0,
                      accel_time_s=0.5, dt_s=0.1)


@pytest.fixture(scope="module")
def reference():
    """The small study in-process, chunks of 3 (the last one of 1)."""
    return study.run(spec())


# ----------------------------------------------------------------------------- the table


def test_table_shape_and_invariants(reference):
    t = reference
    assert len(t["point"]) == 4 * len(THRESHOLDS)
    np.testing.assert_array_equal(t["point"], np.repeat(np.arange(4), 2))
    # The grid's last axis runs fastest.
    np.testing.assert_array_equal(t["error_model.const_deg"], np.repeat([0.005, 0.02], 4))
    assert list(t["reliability.sampling"]) == ["white"] * 2 + ["systematic"] * 2 + \
        ["white"] * 2 + ["systematic"] * 2
    np.testing.assert_array_equal(t["threshold_m"], np.tile(THRESHOLDS, 4))
    assert np.all(t["runs"] == RUNS)
    np.testing.assert_array_equal(t["reliability"], t["successes"] / RUNS)
    assert np.all((t["ci_low"] <= t["reliability"]) & (t["reliability"] <= t["ci_high"]))
    shares = np.stack([t[f"share_j{j}"] for j in range(1, 8)], axis=1)
    np.testing.assert_allclose(shares.sum(axis=1), 1.0, rtol=1e-12)
    # A larger error level lowers reliability at the tight threshold (both samplings).
    tight = t["threshold_m"] == 0.01
    small, large = (tight & (t["error_model.const_deg"] == c) for c in (0.005, 0.02))
    assert np.all(t["reliability"][large] < t["reliability"][small])


def test_row_equals_an_independent_monte_carlo(reference):
    """The oracle: each point's rows from measure_path on plan_path's w = 0 path with the key
    the study documents, and the shares, violations and matched threshold from the library."""
    parsed = study.parse(spec())
    for p in range(parsed.n_points):
        cfg = parsed.config(parsed.point_values(p))
        path = planning.plan_path(cfg.robot, cfg.task, 0.0, mode=cfg.optimizer.mode)
        mc = rel.measure_path(cfg.robot, cfg.error_model, path.q, THRESHOLDS, runs=RUNS,
                              key=study.point_key(cfg.reliability.seed, p),
                              sampling=cfg.reliability.sampling)
        rows = reference["point"] == p
        np.testing.assert_array_equal(reference["successes"][rows], np.asarray(mc.successes))
        np.testing.assert_array_equal(reference["reliability"][rows], np.asarray(mc.reliability))
        np.testing.assert_allclose(reference["ci_low"][rows], np.asarray(mc.ci_low), rtol=1e-12)
        np.testing.assert_allclose(reference["ci_high"][rows], np.asarray(mc.ci_high), rtol=1e-12)
        matched = rel.matched_threshold(mc.max_error, cfg.reliability.matched_reliability)
        np.testing.assert_allclose(reference["matched_threshold_m"][rows], matched.threshold_m,
                                   rtol=1e-9)
        std = joint_errors.joint_std_along(cfg.error_model, path.q[1:])
        share = explain.error_contributions(cfg.robot, path.q[1:], std).mean_share
        for j in range(7):
            np.testing.assert_allclose(reference[f"share_j{j + 1}"][rows], share[j], rtol=1e-9,
                                       atol=1e-30)
        assert np.all(reference["violations"][rows] ==
                      len(planning.constraint_report(cfg.robot, cfg.task, path)))
    # Points differ in their keys: the same error level and sampling under another index
    # would draw other numbers.
    other = rel.measure_path(cfg.robot, cfg.error_model, path.q, THRESHOLDS, runs=RUNS,
                             key=study.point_key(cfg.reliability.seed, p + 1),
                             sampling=cfg.reliability.sampling)
    assert not np.array_equal(np.asarray(other.max_error), np.asarray(mc.max_error))


def test_failure_probability_column_against_plain_monte_carlo(reference):
    """P_f of the white points against an independent plain Monte Carlo of the linearised
    error written here in NumPy (e_k = J_v(q_k) (s_k * z_k), 40 000 runs), and against the
    study's own exact-kinematics Monte Carlo (1 - its Clopper-Pearson interval); the systematic
    points have no estimate and say why."""
    from scipy import stats
    from mrel_jax.arm import kinematics

    parsed = study.parse(spec())
    rng = np.random.default_rng(1)
    checked = 0
    for p in range(parsed.n_points):
        cfg = parsed.config(parsed.point_values(p))
        rows = reference["point"] == p
        if cfg.reliability.sampling != "white":
            assert np.all(np.isnan(reference["p_f"][rows]))
            assert all(r.startswith("sampling systematic:") for r in reference["p_f_reason"][rows])
            continue
        assert list(reference["p_f_method"][rows]) == ["linearised_quadrature"] * 2
        p_f = reference["p_f"][rows]
        lo, hi = reference["p_f_ci_low"][rows], reference["p_f_ci_high"][rows]
        assert np.all((lo <= p_f) & (p_f <= hi))
        # The study's exact-kinematics runs: their failure interval covers the linearised P_f.
        assert np.all((1 - reference["ci_high"][rows] <= p_f) & (p_f <= 1 - reference["ci_low"][rows]))
        path = planning.plan_path(cfg.robot, cfg.task, 0.0, mode=cfg.optimizer.mode)
        q = np.asarray(path.q[1:])
        std = np.asarray(joint_errors.joint_std_along(cfg.error_model, path.q[1:]))
        Jv = np.stack([np.asarray(kinematics.geometric_jacobian(cfg.robot, qk))[:3] for qk in q])
        runs = 40_000
        worst = np.zeros(runs)
        for k in range(len(q)):
            e = rng.standard_normal((runs, q.shape[1])) * std[k]
            worst = np.maximum(worst, np.linalg.norm(e @ Jv[k].T, axis=1))
        for t, pf in zip(THRESHOLDS, p_f):
            fails = int(np.sum(worst >= t))
            # Two-sided 99.9 % Clopper-Pearson interval of the plain estimate.
            a = stats.beta.ppf(0.0005, fails, runs - fails + 1) if fails else 0.0
            b = stats.beta.ppf(0.9995, fails + 1, runs - fails) if fails < runs else 1.0
            assert a <= pf <= b, (p, t, pf, fails / runs, a, b)
            checked += fails > 0
    assert checked >= 2  # at least two (point, threshold) pairs where the runs saw failures


def test_failure_probability_that_underflows_is_written_as_a_bound():
    from mrel_jax.reliability import rare_events

    parsed = study.parse(spec())
    cfg = parsed.config(parsed.point_values(0))
    path = planning.plan_path(cfg.robot, cfg.task, 0.0, mode=cfg.optimizer.mode)
    model = evaluate._normal_model(cfg.error_model, cfg.robot.n)
    robots_, models = evaluate._stack([cfg.robot]), evaluate._stack([model])
    thr = np.array([[0.02, 0.5]])  # 0.5 m: hundreds of standard deviations
    p, low, high, method, reason = evaluate._failure_columns(robots_, models, path.q[1:][None],
                                                             thr, "white")
    skipped = evaluate._failure_columns(robots_, models, path.q[1:][None], thr, "white", False)
    assert np.all(np.isnan(skipped[0])) and skipped[4][0][0].startswith(
        "stage failure_probability not requested")
    exact = rare_events.failure_probability(
        cfg.robot, path.q[1:], joint_errors.joint_std_along(cfg.error_model, path.q[1:]), 0.02,
        linearised=True)
    assert p[0, 0] == pytest.approx(exact.p_f, rel=1e-12) and reason[0][0] == ""
    assert p[0, 1] == 0.0 and (low[0, 1], high[0, 1]) == (0.0, evaluate.P_F_FLOOR)
    assert reason[0][1].startswith("below 1e-300") and method[0] == ["linearised_quadrature"] * 2


def test_common_random_numbers_are_reproduces_draws():
    """random_numbers = "common": every point draws from key(seed), as mrel-jax reproduce."""
    t = study.run(spec(random_numbers="common", axis=[doc()["axis"][0]]))
    cfg = study.parse(spec()).config({"error_model.const_deg": 0.02,
                                      "reliability.sampling": "white"})
    path = planning.plan_path(cfg.robot, cfg.task, 0.0)
    mc = rel.measure_path(cfg.robot, cfg.error_model, path.q, THRESHOLDS, runs=RUNS,
                          key=cfg.reliability.seed, sampling="white")
    np.testing.assert_array_equal(t["successes"][t["point"] == 1], np.asarray(mc.successes))


def test_chunk_size_does_not_change_the_table_nor_recompile(reference):
    sizes = (evaluate._plan_batch._cache_size(), evaluate._max_error_batch._cache_size())
    assert_tables_equal(study.run(spec(chunk_size=1)), reference)
    # New error levels, six points: the same compiled programs, no trace at all.
    d = doc(chunk_size=4)
    d["axis"][0]["values"] = {"start": 0.004, "stop": 0.03, "num": 3, "scale": "log"}
    t = study.run(study_cli.spec_from_tables(d))
    assert len(t["point"]) == 12
    assert (evaluate._plan_batch._cache_size(), evaluate._max_error_batch._cache_size()) == sizes


def test_config_base_and_perturbation_axis(reference):
    """From Python: an experiment.Config base gives the TOML base's table; a perturbation
    axis offsets one joint's DH parameter of the point's robot."""
    base = experiment.Config(robots.paper_arm(), small_task(),
                             reliability=experiment.ReliabilitySettings(runs=RUNS))
    py = {"base": base, "axis": doc()["axis"], "thresholds_m": THRESHOLDS,
          "stages": doc()["stages"]}
    assert_tables_equal(study.run(py), reference)
    pert = {"base": base, "thresholds_m": THRESHOLDS,
            "axis": [{"key": "robot.d_offset_m", "joint": 2, "values": [0.0, 0.05]}]}
    t = study.run(pert)
    cfg = study.parse(pert).config({"robot.d_offset_m.j2": 0.05})
    assert float(cfg.robot.d[1]) == pytest.approx(float(base.robot.d[1]) + 0.05, abs=1e-15)
    np.testing.assert_array_equal(np.asarray(cfg.robot.d)[[0, 2, 3, 4, 5, 6]],
                                  np.asarray(base.robot.d)[[0, 2, 3, 4, 5, 6]])
    path = planning.plan_path(cfg.robot, cfg.task, 0.0)
    mc = rel.measure_path(cfg.robot, cfg.error_model, path.q, THRESHOLDS, runs=RUNS,
                          key=study.point_key(0, 1))
    np.testing.assert_array_equal(t["successes"][t["point"] == 1], np.asarray(mc.successes))


@pytest.mark.parametrize("python_base", [True, False])
def test_a_point_without_joint_error_is_refused_as_reproduce_refuses_it(python_base):
    """The points that change only the error model or settings skip the robot-task pair's
    check (`Config.with_parts`), not the error model's: a point with no joint error is refused
    with its coordinates and reproduce's message, before any point runs (it ran, at R = 1)."""
    zero = [{"key": "error_model.const_deg", "values": [0.005, 0.0]},
            {"key": "error_model.coeff_per_deg2", "values": [0.0]}]
    if python_base:
        given = {"base": experiment.Config(robots.paper_arm(), small_task()), "axis": zero}
    else:
        given = spec(axis=zero)
    with pytest.raises(study.StudyError, match=r"point 1 \(error_model.const_deg = 0.0, "
                       r"error_model.coeff_per_deg2 = 0.0\): error_model: const_deg and "
                       r"coeff_per_deg2 are both 0"):
        study.run(given)


def test_bad_execution_arguments_are_named_before_anything_runs(tmp_path):
    out = tmp_path / "study"
    for kwargs, message in (({"workers": 0}, "workers: must be an integer >= 1, got 0"),
                            ({"workers": 1.5}, "workers: must be an integer >= 1, got float"),
                            ({"workers": 2, "scheduler": "tcp://127.0.0.1:1"},
                             "workers: give workers or scheduler, not both"),
                            ({"scheduler_timeout_s": 0}, "scheduler_timeout_s: must be a finite "
                             "number > 0 s")):
        with pytest.raises(study.StudyError, match=message):
            study_run.run(spec(), out=out, **kwargs)
    assert not out.exists()


def test_designs():
    d = doc()
    d["axis"] = [{"key": "error_model.const_deg", "values": {"start": 0.001, "stop": 0.1,
                                                             "scale": "log"}},
                 {"key": "reliability.sampling", "values": ["white", "systematic"]}]
    d["design"] = {"kind": "lhs", "size": 10, "seed": 3}
    s = study.parse(study_cli.spec_from_tables(d))
    v = np.array([s.point_values(p)["error_model.const_deg"] for p in range(10)])
    # One point per stratum of the log axis.
    strata = np.floor((np.log(v) - np.log(0.001)) / (np.log(0.1) - np.log(0.001)) * 10)
    assert sorted(strata.astype(int)) == list(range(10))
    assert {s.point_values(p)["reliability.sampling"] for p in range(10)} == {"white",
                                                                              "systematic"}
    d["design"] = {"kind": "random", "size": 5, "seed": 3}
    r = study.parse(study_cli.spec_from_tables(d))
    again = study.parse(study_cli.spec_from_tables(copy.deepcopy(d)))
    assert r.n_points == 5
    assert [r.point_values(p) for p in range(5)] == [again.point_values(p) for p in range(5)]
    g = study.parse(spec(design="grid"))
    assert g.n_points == 4 and g.point_values(3) == {"error_model.const_deg": 0.02,
                                                     "reliability.sampling": "systematic"}


def test_table_builder_keys_like_a_user_file():
    """A point's keys are set as a user file sets them: task.q0 replaces q0_deg, a robot key
    in other units replaces the preset's, a robot.preset level takes its own convention."""
    b = spec()["base"]
    t = b.point_tables({"task.q0": [0.0] * 7, "robot.alpha": [0.0] * 7,
                        "error_model.const_deg": 0.01})
    assert "q0_deg" not in t["task"] and t["task"]["q0"] == [0.0] * 7
    assert t["robot"]["alpha"] == [0.0] * 7 and "alpha_deg" not in t["robot"]
    assert t["error_model"]["const_deg"] == 0.01
    from mrel_jax.app import config

    panda = config.build_robot(b.point_tables({"robot.preset": "panda"})["robot"])
    arm = config.build_robot(b.point_tables({})["robot"])
    assert (panda.name, panda.convention) == ("panda", "modified")
    assert (arm.name, arm.convention) == ("paper_arm_standard", "standard")
    # Cached parts give the configuration config.build gives.
    fresh = config.build(b.point_tables({"error_model.const_deg": 0.01}))
    for o in ({}, {"error_model.const_deg": 0.01}):
        b.build(o)
    cached = b.build({"error_model.const_deg": 0.01})
    assert cached.error_model.to_dict() == fresh.error_model.to_dict()
    assert cached.reliability == fresh.reliability and cached.task.cycles == fresh.task.cycles


def test_the_library_study_imports_neither_the_application_nor_dask():
    """`mrel_jax.study` is the library (spec, points, evaluation): no module of it imports
    `mrel_jax.app`, Dask or pyarrow, at the top or inside a function; files and scheduling are
    `mrel_jax.app.study_run`'s."""
    import ast
    import pathlib

    import mrel_jax

    root = pathlib.Path(study.__file__).parent
    modules = sorted(root.glob("*.py"))
    assert {m.name for m in modules} >= {"__init__.py", "spec.py", "points.py", "evaluate.py"}
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                # Resolve the relative import against mrel_jax.study.
                parts = ["mrel_jax", "study"][:max(0, 3 - node.level)] if node.level else []
                mod = ".".join(parts + ([node.module] if node.module else []))
                names = [mod] + [f"{mod}.{a.name}" for a in node.names]
            else:
                continue
            for name in names:
                assert not name.startswith(("mrel_jax.app", "distributed", "dask", "pyarrow")), \
                    (path.name, node.lineno, name)
    assert pathlib.Path(mrel_jax.__file__).parent / "study" == root


# ----------------------------------------------------------------------------- command line


def _cli(argv, capsys):
    rc = study_cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


BAD = [
    ({"axis": [{"key": "error_model.foo", "values": [1.0]}]}, "error_model.foo"),
    ({"axis": [{"key": "foo.bar", "values": [1.0]}]}, "axis[0].key"),
    ({"axis": [{"key": "error_model.const_deg", "values": []}]}, "axis[0].values"),
    ({"axis": [{"key": "error_model.const_deg",
                "values": {"start": 0.1, "stop": 0.2, "num": 0}}]}, "axis[0].values.num"),
    ({"axis": [{"key": "error_model.const_deg",
                "values": {"start": 0.1, "stop": 0.1, "num": 3}}]}, "axis[0].values"),
    ({"axis": [{"key": "error_model.const_deg", "values": [0.01, -1.0]}]},
     "axis[0] error_model.const_deg = -1.0"),
    ({"axis": [{"key": "reliability.sampling", "values": ["white", "pink"]}]},
     "axis[0] reliability.sampling = 'pink'"),
    ({"axis": [{"key": "robot.d_offset_m", "values": [0.0]}]}, "axis[0].joint"),
    ({"axis": [{"key": "error_model.const_deg",
                "values": {"start": 0.001, "stop": 0.1, "num": 10**9}}]},
     "axis[0] error_model.const_deg: the grid"),
    ({"design": {"kind": "sobol", "size": 4}}, "design.kind"),
    ({"stages": ["baseline", "free_path"]}, "stages: free_path"),
    ({"thresholds_m": [0.01, -0.02]}, "thresholds_m"),
    ({"colour": "red"}, "colour: unknown key"),
]


@pytest.mark.parametrize("change, key", BAD, ids=[k for _, k in BAD])
def test_bad_spec_is_one_line_naming_the_key(change, key, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(toml_text(doc(**change)))
    rc, out, err = _cli([str(path), "--out", str(tmp_path / "out"), "--no-cache", "-q"], capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrel-jax: error: "), err
    assert key in lines[0], lines[0]
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_bad_base_value_and_missing_dask(tmp_path, capsys, monkeypatch):
    d = doc()
    d["base"]["task"]["dt_s"] = 0.3
    path = tmp_path / "bad.toml"
    path.write_text(toml_text(d))
    rc, _, err = _cli([str(path), "--out", str(tmp_path / "o"), "-q", "--no-cache"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "base.task.dt_s" in err, err
    path.write_text(SMALL_SPEC)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    rc, _, err = _cli([str(path), "--out", str(tmp_path / "o"), "--workers", "2", "-q",
                       "--no-cache"], capsys)
    assert rc == 2
    assert err.strip() == ("mrel-jax: error: --workers: needs the optional extra "
                           "mrel_jax[distributed]")


def test_changed_spec_is_refused_unless_force(reference, tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(SMALL_SPEC)
    out = tmp_path / "out"
    rc, _, err = _cli([str(path), "--out", str(out), "--no-cache", "-q"], capsys)
    assert rc == 0, err
    d = doc()
    d["base"]["reliability"]["seed"] = 7
    path.write_text(toml_text(d))
    rc, _, err = _cli([str(path), "--out", str(out), "--no-cache", "-q"], capsys)
    assert rc == 2 and err.count("\n") == 1, err
    assert "spec: base.reliability.seed differs" in err and "--force" in err, err
    path.write_text(SMALL_SPEC)  # the same spec again: continued, nothing recomputed
    rc, _, err = _cli([str(path), "--out", str(out), "--no-cache", "-q"], capsys)
    assert rc == 0 and json.loads((out / "study.json").read_text())["resumed_chunks"] == 2
    assert (out / "study.csv").read_bytes() == study_run.csv_bytes(reference)
    path.write_text(toml_text(d))
    rc, _, err = _cli([str(path), "--out", str(out), "--no-cache", "-q", "--force"], capsys)
    assert rc == 0, err
    assert json.loads((out / "study.json").read_text())["resumed_chunks"] == 0
    assert json.loads((out / "spec.json").read_text())["base"]["reliability"]["seed"] == 7


def test_a_study_directory_in_use_is_refused_at_once(tmp_path):
    from mrel_jax._io import DirectoryLock

    out = tmp_path / "out"
    holder = DirectoryLock(out).acquire()  # what a running study holds
    try:
        t0 = time.perf_counter()
        with pytest.raises(study.StudyError, match=f"^out: .* in use by another study \\(pid "
                                                   f"{os.getpid()}"):
            study_run.run(spec(), out=out)
        assert time.perf_counter() - t0 < 30 and not out.exists()
    finally:
        holder.release()


def test_progress_estimates_after_the_first_chunk_and_paces_a_log(reference):
    import io

    from mrel_jax.app.progress import LoopProgress

    notes = []
    study.run(spec(chunk_size=1), progress=lambda d, n, note: notes.append(note))
    assert notes[0] == "study: 0/4 points"
    assert notes[1].startswith("study: 1/4 points, first chunk in ") and "at most about" in \
        notes[1], notes[1]
    assert all("points/s" in n and n.endswith(" left") for n in notes[2:]) and len(notes) == 5
    # A log file and a long study: the console alone prints a line per tenth of the points.
    log = io.StringIO()
    paced = study_cli._LogPace(LoopProgress(stream=log), interval_s=0.2)
    total = 10**6
    paced(0, total, f"study: 0/{total} points")
    paced(16, total, f"study: 16/{total} points, first chunk in 9s (compilation included), "
                     f"at most about 6d left")
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and "first chunk in 9s" in lines[1], lines
    for done in range(32, 32 + 16 * 6, 16):
        time.sleep(0.05)
        paced(done, total, f"study: {done}/{total} points, 1.0 points/s, 3h00m left")
    lines = log.getvalue().splitlines()
    assert 2 < len(lines) <= 4, lines  # about one line per 0.2 s, not one per call
    assert all(line.endswith(" s") for line in lines)


def test_grid_levels_are_the_decimals_of_the_range():
    log_axis = study.Axis("error_model.const_deg", start=0.002, stop=0.02, num=8, scale="log")
    lin_axis = study.Axis("error_model.const_deg", start=0.001, stop=0.01, num=10)
    assert log_axis.levels()[0] == 0.002 and log_axis.levels()[-1] == 0.02
    np.testing.assert_allclose(log_axis.levels(), np.geomspace(0.002, 0.02, 8), rtol=1e-14)
    assert lin_axis.levels() == [round(0.001 * k, 3) for k in range(1, 11)]
    for v in log_axis.levels():
        assert float(f"{v:.15g}") == v, v  # no digits beyond what the range determines


def _png_size(data: bytes):
    return struct.unpack(">II", data[16:24])


def test_sigint_inside_a_gc_callback_still_stops_the_study(tmp_path, capsys, monkeypatch):
    """A SIGINT handled while a gc callback runs (JAX registers one): Python's default handler
    raises there and Python drops the exception, so the study ran on to the end. It must stop
    at the next chunk's progress report, exit 130 with one line and no traceback."""
    path = tmp_path / "s.toml"
    path.write_text(toml_text(doc()))
    chunks_seen = []

    def run(spec, *, progress=None, **kw):
        sigint_inside_a_gc_callback()
        for i in range(3):
            progress(i + 1, 3, "chunk")
            chunks_seen.append(i)
        raise AssertionError("the interrupt was lost: the study went on")

    monkeypatch.setattr(study_run, "run", run)
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    previous = signal.getsignal(signal.SIGINT)
    rc, _, err = _cli([str(path), "--out", str(tmp_path / "o"), "-q", "--no-cache"], capsys)
    assert rc == 130, err
    assert chunks_seen == [] and dropped == [] and "Traceback" not in err
    assert err.strip().startswith("mrel-jax: interrupted: ") and err.count("\n") == 1
    assert signal.getsignal(signal.SIGINT) is previous  # handlers restored


def test_sigint_then_resume_gives_the_uninterrupted_table(tmp_path):
    """A real SIGINT to the command (a child process) after its first chunk file: exit 130 and
    one line; the same command again completes, the table identical to an uninterrupted run's."""
    # One sampling (one Monte Carlo program) and 200 points of one chunk each: once compiled, a
    # chunk takes milliseconds and 40 of them could all finish before the signal landed.
    n = 200
    d = doc(chunk_size=1)
    d["axis"] = [{"key": "error_model.const_deg",
                  "values": {"start": 0.004, "stop": 0.03, "num": n}}]
    path = tmp_path / "s.toml"
    path.write_text(toml_text(d))
    out = tmp_path / "out"
    code = ("from mrel_jax.app.study_cli import main; raise SystemExit(main(["
            f"{str(path)!r}, '--out', {str(out)!r}, '-q']))")
    env = dict(os.environ)  # with the run's compilation cache (conftest.py)
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    first = out / "chunks" / "chunk_00000.json"
    deadline = time.monotonic() + 240
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert first.exists(), proc.communicate()
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrel-jax: interrupted: "), stderr
    saved = len(list((out / "chunks").glob("chunk_*.json")))
    assert 1 <= saved < n and f"{saved} of {n} chunks" in lines[0]
    assert not (out / "study.csv").exists()
    # The same command again, here (the interrupted one needed a process of its own).
    assert study_cli.main([str(path), "--out", str(out), "-q"]) == 0
    meta = json.loads((out / "study.json").read_text())
    assert meta["resumed_chunks"] == saved and meta["rows"] == 2 * n
    uninterrupted = study.run(study_cli.spec_from_tables(d))
    assert (out / "study.csv").read_bytes() == study_run.csv_bytes(uninterrupted)
    pyarrow = pytest.importorskip("pyarrow.parquet")
    back = pyarrow.read_table(out / "study.parquet").to_pydict()
    for k, v in uninterrupted.items():
        np.testing.assert_array_equal(np.asarray(back[k]), v, err_msg=k)
    assert _png_size((out / "study_reliability.png").read_bytes()) == (800, 500)


# ----------------------------------------------------------------------------- Dask


@pytest.fixture(scope="module")
def cluster():
    """One local cluster of 2 worker processes for the module (they inherit the environment,
    so they read the run's compilation cache: conftest.py)."""
    distributed = pytest.importorskip("distributed")
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                 dashboard_address=None, silence_logs=logging.ERROR)
    client = distributed.Client(c)
    yield c, client
    client.close()
    c.close()


def test_dask_cluster_gives_the_in_process_table(reference, cluster, tmp_path):
    c, _ = cluster
    t = study_run.run(spec(), scheduler=c.scheduler_address, out=tmp_path / "out")
    assert_tables_equal(t, reference)
    meta = json.loads((tmp_path / "out" / "study.json").read_text())
    assert meta["execution"]["scheduler"] == c.scheduler_address


def test_killed_worker_costs_only_its_chunk(reference, cluster):
    """SIGKILL a worker process once the first chunk has completed (one running a chunk if
    any is; with warm programs every chunk may already be done, and then the killed worker's
    results are lost instead): Dask reschedules what it held and the table has every row,
    identical to the in-process one."""
    c, client = cluster
    killed = []

    def progress(done, total, note):
        if done > 0 and not killed:  # after the first chunk completes
            pids = client.run(os.getpid)
            busy = [addr for addr, keys in client.processing().items() if keys]
            victim = busy[0] if busy else sorted(pids)[0]
            os.kill(pids[victim], signal.SIGKILL)
            killed.append(victim)

    t = study_run.run(spec(chunk_size=1), scheduler=c.scheduler_address, progress=progress)
    assert killed
    assert_tables_equal(t, reference)


# ----------------------------------------------------------------------------- gradient


@pytest.mark.slow
def test_gradient_stage_equals_its_definition():
    """stages = ["baseline", "gradient"]: gradient descent on Z from w = 0 inside the tracking
    interval, then its path measured on the point's draws (common with its baseline). Slow: the
    gradient through the planner compiles for tens of seconds (most of this test)."""
    d = doc(stages=["baseline", "gradient"], axis=[doc()["axis"][0]])
    d["base"]["optimizer"] = {"max_steps": 3}
    t = study.run(study_cli.spec_from_tables(d))
    parsed = study.parse(study_cli.spec_from_tables(d))
    p = 1
    cfg = parsed.config(parsed.point_values(p))
    o = cfg.optimizer
    problem = optimize.make_problem(cfg.robot, cfg.task, cfg.error_model, mode=o.mode,
                                    reduction=o.reduction, h_unit=o.h_unit)
    iv = planning.feasible_interval(cfg.robot, cfg.task, problem.settings,
                                    theta_tilde=problem.theta_tilde, constraints=("tracking",))
    descent = optimize.gradient_descent(problem, 0.0, max_steps=3, interval=(iv.low, iv.high))
    mc = rel.measure_path(cfg.robot, cfg.error_model, descent.evaluation.path.q, THRESHOLDS,
                          runs=RUNS, key=study.point_key(cfg.reliability.seed, p))
    rows = t["point"] == p
    np.testing.assert_array_equal(t["gradient_successes"][rows], np.asarray(mc.successes))
    np.testing.assert_allclose(t["gradient_total_z"][rows], float(descent.evaluation.total_z),
                               rtol=1e-12)
    assert np.all(t["gradient_steps"][rows] == descent.steps)
    assert np.all(t["gradient_violations"][rows] == len(planning.constraint_report(
        cfg.robot, cfg.task, descent.evaluation.path)))


def test_study_json_names_the_share_columns_by_the_base_arms_joints():
    """study.json's share_columns: joint K's name as the base arm gives it (the iiwa's URDF
    joint names; ``joint K`` for a DH table), read here from the arm itself."""
    from mrel_jax.arm import robots
    from mrel_jax.study import parse

    d = doc()
    assert study_run.share_column_names(parse(study_cli.spec_from_tables(d))) == {
        f"share_j{k}": f"joint {k}" for k in range(1, 8)}
    d["base"]["robot"] = {"preset": "iiwa14"}
    d["base"]["task"] = {"q0_deg": [0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0],
                         "target_position_m": [0.60, 0.05, 0.40], "duration_s": 2.0,
                         "accel_time_s": 0.5, "dt_s": 0.1, "tracking_tolerance_m": 0.005}
    d["base"]["reliability"] = {"runs": 50, "threshold_m": 0.0002}
    names = study_run.share_column_names(parse(study_cli.spec_from_tables(d)))
    assert list(names.values()) == list(robots.iiwa14().joint_names)
