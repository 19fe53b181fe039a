"""`mrel-jax reproduce` end to end at a reduced size and its user errors.

One short task (20 cycles of 0.1 s near the paper's start pose), 50 Monte Carlo runs, a 7-value
sweep and 5 gradient steps, run in-process through `mrel_jax.app.cli.main` once for the suite
(conftest.py's `small_experiment`: compiling the pipeline is most of its cost); a second run
with --force into a copy of its directory checks both the overwrite and that the same seed
reproduces summary.json exactly. Expected file names, keys and values come from their single
sources: the report's registry of files (`report.outputs`), the stored reference run's schema
(docs/results/summary.json), the documentation (docs/usage.md, docs/study.md) and the run's own
configuration. Bad inputs are checked to fail in one line naming the key or the flag, before
anything is computed or written. (The configuration's merging and messages are test_config's;
the figures' contents test_report's; interrupts test_interrupts'.)
"""

import csv
import importlib.metadata
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

import mrel_jax.experiment
from mrel_jax import experiment
from mrel_jax.arm import robots
from mrel_jax.app import cli, config, figures, report
from mrel_jax.app.files import MANIFEST
from _oracles import SMALL_TASK_TOML  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# The default run's stored summary: its top-level keys are the schema every run writes.
REFERENCE = json.loads((ROOT / "docs" / "results" / "summary.json").read_text())


def _documented_files() -> set:
    """The file names of docs/usage.md's table of a run's files; a row ``A`` ... ``B`` names
    the figures from A to B in the report's order."""
    text = (ROOT / "docs" / "usage.md").read_text()
    table = text.split("| file | contents |\n", 1)[1].split("\n\n", 1)[0]
    names = set()
    for row in re.findall(r"^\| (`[^|]+)\|", table, re.M):
        cell = re.findall(r"`([^`]+)`", row)
        if "..." in row:
            order = list(figures.FIGURES)
            cell = order[order.index(cell[0]):order.index(cell[1]) + 1]
        names.update(cell)
    return names


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(err: str, prefix: str) -> str:
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mrel-jax: error: {prefix}"), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def no_pipeline(monkeypatch):
    """`experiment.run` that fails the test if called: the error must come before it."""
    def refuse(*args, **kwargs):
        raise AssertionError("the pipeline ran before the error was reported")
    monkeypatch.setattr(mrel_jax.experiment, "run", refuse)


@pytest.fixture(scope="module")
def small(small_experiment):
    """The suite's small run (conftest.py) with its configuration as `reproduce` loaded it
    (``cfg``) and the files the report says a run of its record writes (``files``)."""
    return types.SimpleNamespace(**vars(small_experiment),
                                 cfg=config.load(small_experiment.config).config,
                                 files=set(report.outputs(small_experiment.record)))


def _run_files(out: Path) -> set:
    """The names of the run's files in ``out``: every entry but the manifest, which names the
    program and lists exactly the entries, itself included."""
    names = {p.name for p in out.iterdir()}
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["program"] == "mrel-jax" and sorted(manifest["files"]) == sorted(names), (
        manifest, names)
    return names - {MANIFEST}


# ----------------------------------------------------------------------------- end to end


def test_writes_every_documented_file(small):
    out = small.out
    assert _run_files(out) == small.files  # and no temporary files left behind
    assert small.files == _documented_files()  # every file in docs/usage.md's table, no other
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]  # no staging directory
    for p in out.iterdir():
        assert p.stat().st_size > 0, p


def test_summary_matches_schema_and_invariants(small):
    s, cfg = small.summary, small.cfg
    assert set(s) == set(REFERENCE)  # the stored default run's keys, no more, no fewer
    lo, hi = s["feasible_interval"]
    assert lo <= 0.0 <= hi
    # The paper's own numbers (section 5.2-5.3), whatever the run's setting.
    assert s["paper_feasible_interval"] == [-3e-5, 3e-5]
    assert s["paper_reported"] == {"threshold_m": 0.03, "before": 0.3912, "after": 0.7377}
    assert s["reliability"]["threshold_m"] == cfg.reliability.threshold_m
    for section in ("reliability", "reliability_at_matched"):
        for c in experiment.CANDIDATES:
            v = s[section][c]
            assert 0.0 <= v["ci"][0] <= v["value"] <= v["ci"][1] <= 1.0, (section, c, v)
    for c in experiment.CANDIDATES:
        assert math.isfinite(s["total_Z"][c]) and s["total_Z"][c] > 0
        assert isinstance(s["constraints"][c], list)
    assert len(s["gaussian_fit"]["a"]) == 6  # eq. 24: six Gaussians
    # The inputs are the configuration the run was given.
    inp, r = s["inputs"], cfg.reliability
    assert (inp["runs"], inp["seed"], inp["sampling"]) == (r.runs, r.seed, r.sampling)
    assert inp["mode"] == cfg.optimizer.mode and inp["task"]["cycles"] == cfg.task.cycles
    assert inp["robot"]["name"] == cfg.robot.name
    assert inp["compilation_cache"] is None  # --no-cache
    assert {"jax", "mrel_jax", "numpy"} <= set(inp["versions"])
    assert set(s["timings_s"]) == set(experiment.STAGES) | {"report"}  # nothing skipped here
    assert all(v >= 0.0 for v in s["timings_s"].values())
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


def test_matched_threshold_gives_the_configured_reliability(small):
    out, s, r = small.out, small.summary, small.cfg.reliability
    with (out / "max_error.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == r.runs
    base = np.array([float(row["baseline_m"]) for row in rows])
    thr = s["matched_threshold_m"]
    measured = float(np.mean(base < thr))  # eq. 1, strict, computed here independently
    assert abs(measured - r.matched_reliability) <= 1.0 / r.runs
    assert measured == pytest.approx(s["reliability_at_matched"]["baseline"]["value"], abs=1e-15)
    # And the other candidates' values at the matched threshold come from the same maxima.
    for c in ("paper_procedure", "gradient"):
        m = np.array([float(row[f"{c}_m"]) for row in rows])
        assert float(np.mean(m < thr)) == pytest.approx(
            s["reliability_at_matched"][c]["value"], abs=1e-15)
    # The threshold's reliability agrees with the per-run maxima too.
    assert float(np.mean(base < r.threshold_m)) == pytest.approx(
        s["reliability"]["baseline"]["value"])


def test_csv_tables(small):
    out, s, task = small.out, small.summary, small.cfg.task
    with (out / "schedule.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t_s", *(f"w_{c}" for c in experiment.CANDIDATES), "w_star"]
    body = np.array(rows[1:], dtype=float)
    assert body.shape == (task.cycles, len(experiment.CANDIDATES) + 2)
    np.testing.assert_allclose(body[:, 0], task.dt_s * np.arange(1, task.cycles + 1))
    assert np.all(body[:, 1] == 0.0)  # the baseline: w = 0
    lo, hi = s["feasible_interval"]
    assert np.all((body[:, -1] >= lo - 1e-15) & (body[:, -1] <= hi + 1e-15))
    with (out / "reliability.csv").open() as fh:
        rows = list(csv.reader(fh))
    n = len(experiment.CANDIDATES)
    assert rows[0][0] == "threshold_m" and len(rows[0]) == 1 + 3 * n  # R, low, high each
    body = np.array(rows[1:], dtype=float)
    assert np.all(np.diff(body[:, 0]) > 0)
    for i in range(n):
        r, l, h = body[:, 1 + 3 * i], body[:, 2 + 3 * i], body[:, 3 + 3 * i]
        assert np.all(np.diff(r) >= 0) and np.all((l <= r) & (r <= h))
    # The threshold and the matched threshold are rows of the table.
    assert np.any(body[:, 0] == small.cfg.reliability.threshold_m)
    assert np.any(body[:, 0] == s["matched_threshold_m"])


def test_end_of_run_lists_every_file_with_a_note_and_the_matched_threshold(small):
    out, stdout = small.out, small.stdout
    names = sorted(_run_files(out))
    assert f"Files in {out}:" in stdout  # named even with -q
    listed = {}
    for line in stdout.splitlines():
        m = re.match(r"^  (\S+)\s+(.*)$", line)
        if m and m.group(1) in names:
            listed[m.group(1)] = m.group(2).strip()
    assert sorted(listed) == names
    assert all(listed.values()), listed  # a note for each
    target = f"{100 * small.cfg.reliability.matched_reliability:.2f} %"
    sentence = [x for x in stdout.split(". ") if "matched threshold" in x and target in x]
    assert len(sentence) == 1 and f"{small.summary['matched_threshold_m'] * 1e3:.4g} mm" in \
        sentence[0]
    assert small.stderr == ""  # -q: no progress


def test_refuses_non_empty_out_then_force_overwrites_and_reproduces(small, tmp_path, capsys):
    first = small.summary
    out = tmp_path / "out"
    shutil.copytree(small.out, out)  # the shared run's directory stays as it was
    before = (out / "summary.json").read_bytes()
    argv = ["reproduce", "--config", str(small.config), "--out", str(out), "--no-cache", "-q"]
    rc, _, err = _run(argv, capsys)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("mrel-jax: error: --out: ")
    assert str(out) in err and "--force" in err
    assert (out / "summary.json").read_bytes() == before
    # --force replaces a previous run and nothing else: a user's file beside it, or the
    # configuration being run, is refused by name and left byte for byte.
    for name, data in (("notes.txt", b"my notes\n"), ("small.toml", small.config.read_bytes())):
        (out / name).write_bytes(data)
        rc, _, err = _run(argv + ["--force"], capsys)
        assert rc == 2 and err.count("\n") == 1, err
        assert err.startswith(f"mrel-jax: error: --out: {out} holds {name}, which no mrel-jax "
                              f"run wrote"), err
        assert (out / name).read_bytes() == data
        assert (out / "summary.json").read_bytes() == before
        (out / name).unlink()
    rc, stdout, _ = _run(argv + ["--force"], capsys)
    assert rc == 0
    assert "total Z" in stdout and "matched" in stdout  # the summary table
    second = json.loads((out / "summary.json").read_text())
    assert second["timings_s"] != first["timings_s"]  # rewritten, not left alone
    clock = ("timings_s", "compile_s")
    first = {k: v for k, v in first.items() if k not in clock}
    second = {k: v for k, v in second.items() if k not in clock}
    assert second == first  # same seed: the same numbers, exactly
    assert _run_files(out) == small.files


def _reproduce_parser():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.choices and "reproduce" in a.choices)
    return sub.choices["reproduce"]


def test_python_m_entry_point_help_lists_every_flag_with_the_preset_value():
    proc = subprocess.run([sys.executable, "-m", "mrel_jax", "reproduce", "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    actions = [a for a in _reproduce_parser()._actions if a.option_strings]
    for action in actions:
        assert action.option_strings[-1] in proc.stdout, action.option_strings
    # "(preset: V)" in a flag's help is the embedded preset's value of the key the flag sets.
    preset = config.load().config
    helps = {a.dest: a.help for a in actions}
    for dest, (key, _) in cli.FLAG_KEYS.items():
        m = re.search(r"\(preset: ([^)]+)\)", helps[dest])
        assert m, (dest, helps[dest])
        section, name = key.split(".")
        assert m.group(1) == str(getattr(getattr(preset, section), name)), (dest, m.group(1))


def test_version(capsys):
    rc, out, err = _run(["--version"], capsys)
    assert rc == 0 and err == ""
    assert out.strip() == f"mrel-jax {importlib.metadata.version('mrel_jax')}"


# ----------------------------------------------------------------------------- bad input


def _bad(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


TASK_OK = SMALL_TASK_TOML  # the small run's task: a reachable line of 20 cycles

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


def test_non_utf8_config_is_one_line_naming_the_flag(tmp_path, capsys, no_pipeline):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes("[task]\n# caf\xe9\n".encode("latin-1"))
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o"),
                       "--no-cache"], capsys)
    assert rc == 2
    line = _one_error_line(err, "--config: ")
    assert str(cfg) in line and "UTF-8" in line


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


@pytest.mark.parametrize("seed", ["99999999999999999999999", "-1", str(2**63)])
def test_seed_out_of_range_is_one_line_naming_the_flag(seed, tmp_path, capsys, no_pipeline):
    rc, _, err = _run(["reproduce", "--seed", seed, "--out", str(tmp_path / "o"), "--no-cache"],
                      capsys)
    assert rc == 2
    line = _one_error_line(err, "--seed")
    assert "2^63" in line or str(2**63 - 1) in line
    assert not (tmp_path / "o").exists()


def test_too_few_cycles_through_the_cli(tmp_path, capsys, no_pipeline):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[task]\nduration_s = 2.0\naccel_time_s = 0.5\ndt_s = 1.0\n")
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o"),
                       "--no-cache"], capsys)
    assert rc == 2
    line = _one_error_line(err, "task.dt_s: ")
    assert f"at least {experiment.MIN_CYCLES} cycles" in line and "six-Gaussian" in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("make", ["proc", "proc_deep", "under_a_file"])
def test_out_is_checked_before_any_computation(make, tmp_path, capsys, no_pipeline):
    if make.startswith("proc"):
        out = "/proc/x" if make == "proc" else "/proc/mrel_jax_test_cli/x"
    else:
        (tmp_path / "existing_file").write_text("x")
        out = str(tmp_path / "existing_file" / "sub")
    t0 = time.perf_counter()
    rc, stdout, err = _run(["reproduce", "--out", out, "--no-cache", "-q"], capsys)
    assert time.perf_counter() - t0 < 5.0
    assert rc == 2 and stdout == ""
    line = _one_error_line(err, "--out: ")
    assert out in line
    if make == "under_a_file":
        # Not mkdir's "File exists": the message says what is wrong on the way.
        assert "existing_file is a file, not a directory" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == (
        [] if make.startswith("proc") else ["existing_file"])  # no staging directory left either


def test_out_path_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = _run(["reproduce", "--out", str(f), "--no-cache"], capsys)
    assert rc == 2 and "not a directory" in err and str(f) in err


def test_no_command_prints_help_and_fails(capsys):
    rc, _, err = _run([], capsys)
    assert rc == 2 and "reproduce" in err


# ----------------------------------------------------------------------------- bench, cache


def test_bench_dispatches_to_the_bench_harness(monkeypatch):
    from mrel_jax.app import bench

    seen = []
    monkeypatch.setattr(bench, "main", lambda argv: seen.append(argv) or 0)
    assert cli.main(["bench", "--quick", "x"]) == 0
    assert seen == [["--quick", "x"]]


def test_the_cache_keeps_programs_that_compile_in_milliseconds(tmp_path):
    """A warm run read its programs back but compiled again every one that had compiled in under
    the cache's floor (267 of the default job's, 14-19 s): in a fresh process, the CLI's cache
    must keep a tiny program (it compiles in milliseconds, under the old 0.5 s floor), and a
    second process must read it back (JAX's cache-hit event), not compile it."""
    code = ("import sys; from pathlib import Path; import jax; "
            "from mrel_jax.app import cli; cli.enable_compilation_cache(Path(sys.argv[1])); "
            "hits = []; jax.monitoring.register_event_listener("
            "lambda name, **kw: hits.append(name == '/jax/compilation_cache/cache_hits')); "
            "jax.jit(lambda x: 3.0 * x + 1.0)(2.0).block_until_ready(); print(any(hits))")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    cache = tmp_path / "cache"
    first = subprocess.run([sys.executable, "-c", code, str(cache)], capture_output=True,
                           text=True, timeout=300, env=env, cwd=ROOT)
    assert first.returncode == 0, first.stderr[-2000:]
    entries = sorted(p.name for p in cache.iterdir())
    assert entries and first.stdout.split() == ["False"]
    again = subprocess.run([sys.executable, "-c", code, str(cache)], capture_output=True,
                           text=True, timeout=300, env=env, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.split() == ["True"]  # read back, not compiled again
    assert sorted(p.name for p in cache.iterdir()) == entries


def test_cache_dir_is_the_environment_else_the_documented_default(monkeypatch, tmp_path):
    monkeypatch.setenv(cli.CACHE_ENV, str(tmp_path / "c"))
    assert cli.cache_dir() == tmp_path / "c"
    monkeypatch.delenv(cli.CACHE_ENV)
    study_md = (ROOT / "docs" / "study.md").read_text()
    default = re.search(rf"`\${cli.CACHE_ENV}`, default `([^`]+)`", study_md).group(1)
    assert cli.cache_dir() == Path(default).expanduser()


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
                      + [f"w_gradient_j{j}" for j in range(1, robots.paper_arm().n + 1)]
                      + ["w_star"])
    every = {*report.TABLES, *figures.FIGURES, "report.md", "summary.json"}
    assert _run_files(out) == every - {
        "readings.csv", "fig_beyond_reliability.png", "fig_explanations.png"}
    # Closed loop (CLIK) feeds the pose error back: far below the open-loop drift.
    assert s["max_tracking_error_m"]["baseline"] < 1e-3


# ----------------------------------------------------------------------------- the usage guide


def test_python_snippet_of_the_usage_guide(small, tmp_path, monkeypatch):
    """docs/usage.md's own-Config snippet, run as written: its Config is the one `reproduce`
    builds from the small run's TOML (so the record is the suite's small run, not recomputed),
    and its files are the command's files."""
    text = (ROOT / "docs" / "usage.md").read_text()
    code = re.search(r"<!-- python-run:begin -->\n```python\n(.*?)```\n<!-- python-run:end -->",
                     text, re.S).group(1)
    expected = small.cfg
    seen = {}

    def run(cfg, **kwargs):
        seen["config"] = cfg
        return small.record

    monkeypatch.setattr(experiment, "run", run)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "usage.md", "exec"), {})
    cfg = seen["config"]
    assert cfg.robot.to_dict() == expected.robot.to_dict()
    assert cfg.task.to_dict() == expected.task.to_dict()
    assert cfg.error_model.to_dict() == expected.error_model.to_dict()
    for name in ("reliability", "optimizer", "beyond", "readings"):
        assert getattr(cfg, name) == getattr(expected, name), name
    assert _run_files(tmp_path / "my_run") == small.files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["my_run"]  # no staging, no lock


# A paper-arm line whose joints are allowed 0.5 deg/s: the planned path needs more.
TOO_SLOW_TOML = SMALL_TASK_TOML.replace("[task]", '[robot]\npreset = "paper_arm"\n'
                                        "qd_max_deg_per_s = 0.5\n\n[task]")


def test_a_path_the_arm_cannot_follow_exits_in_one_line_and_writes_nothing(tmp_path, capsys,
                                                                           monkeypatch):
    from mrel_jax import reliability

    def no_monte_carlo(*args, **kwargs):
        raise AssertionError("a Monte Carlo ran on an infeasible path")

    monkeypatch.setattr(reliability, "measure_path", no_monte_carlo)
    cfg = tmp_path / "slow.toml"
    cfg.write_text(TOO_SLOW_TOML)
    out = tmp_path / "out"
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(out), "-q",
                       "--no-cache"], capsys)
    assert rc == 2
    line = _one_error_line(err, "task: the planned path (w = 0) cannot be followed: speed limit "
                                "broken at cycle ")
    assert "limit +-0.008727 rad/s (0.5 deg/s)" in line and line.endswith(
        "--allow-infeasible measures it anyway, marked INFEASIBLE")
    assert not out.exists()


def test_notebooks_and_scripts_get_the_command_lines_cache(tmp_path, monkeypatch):
    """`mrel_jax.enable_compilation_cache()`: the command line's directory and floor, by
    default `$MREL_JAX_CACHE`; a program compiled in one process is read back in another."""
    import subprocess
    import sys

    import mrel_jax as mj

    assert cli.enable_compilation_cache is mj.enable_compilation_cache
    code = ("import mrel_jax as mj, jax, jax.numpy as jnp; print(mj.enable_compilation_cache());"
            "hits = []; jax.monitoring.register_event_listener("
            "lambda e, **k: hits.append(e) if e == '/jax/compilation_cache/cache_hits' else None);"
            "jax.jit(lambda x: jnp.sin(x) * 3.0 + x ** 2)(jnp.arange(3.0)).block_until_ready();"
            "print(len(hits))")
    env = {**__import__("os").environ, "MREL_JAX_CACHE": str(tmp_path / "nb_cache"),
           "JAX_COMPILATION_CACHE_DIR": "", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "10"}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    assert runs[0].stdout.split() == [str(tmp_path / "nb_cache"), "0"]
    path, hits = runs[1].stdout.split()
    assert path == str(tmp_path / "nb_cache") and int(hits) >= 1  # read back
