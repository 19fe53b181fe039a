"""A newcomer's first hour with `mrel-jax` (issue 16): every rough edge they hit, as a test.

The command line fails fast and in one line on bad input (--out, --seed, --config, too few
cycles), an interrupt (SIGINT, SIGTERM) during a --force run leaves the older run byte for
byte and no staging directory, a diverged plan reads as NaN everywhere (never as 0 or
"feasible"), the configuration merges key by key, and the figures of one shared small run are
checked on their matplotlib objects (axis ranges, bands, labels, legends off the curves).

One small end-to-end run (20 cycles, 50 runs) is shared with test_cli (conftest.py's
`small_experiment`); the interrupt tests start their own processes and stop them in the first
stages.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import queue
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

import mrel_jax.experiment
from mrel_jax import experiment
from mrel_jax.accuracy import joint_errors
from mrel_jax.arm import kinematics, robots
from mrel_jax.motion import planning, tasks
from mrel_jax.app import cli, config, report
from mrel_jax.app.files import json_ready
from _oracles import SMALL_TOML, sigint_inside_a_gc_callback  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

NO_BEYOND_TOML = SMALL_TOML.replace("[beyond]\n", "[beyond]\nenabled = false\n")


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
def shared_run(small_experiment):
    """The suite's small run (conftest.py): out dir, stdout, stderr, the `Record`."""
    return small_experiment


# ----------------------------------------------------------------------------- 1. --out first


@pytest.mark.parametrize("make", ["proc", "proc_deep", "under_a_file"])
def test_out_is_checked_before_any_computation(make, tmp_path, capsys, no_pipeline):
    if make.startswith("proc"):
        out = "/proc/x" if make == "proc" else "/proc/mrel_jax_newcomer/x"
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


# ----------------------------------------------------------------------------- 2, 3. interrupts


def _stderr_lines(proc):
    """A queue receiving the process's stderr lines (None at EOF)."""
    q: queue.Queue = queue.Queue()

    def pump():
        for line in proc.stderr:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


OLD_RUN = {"summary.json": b'{"old": true}\n', "report.md": b"# the older run\n",
           "fig2_objective_region.png": bytes(range(256)) * 4}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_during_a_force_run_keeps_the_older_run(sig, tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(NO_BEYOND_TOML)
    parent = tmp_path / "runs"
    out = parent / "DIR"
    out.mkdir(parents=True)
    for name, data in OLD_RUN.items():
        (out / name).write_bytes(data)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mrel_jax", "reproduce", "--config", str(cfg), "--out", str(out),
         "--force", "--no-cache"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = _stderr_lines(proc)
    seen = []
    try:
        deadline = time.monotonic() + 180
        while True:  # wait until the run computes: its first progress line
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.1))
            assert line is not None, "".join(seen)
            seen.append(line)
            if line.startswith("["):
                break
        staging = [p.name for p in parent.iterdir() if p.name.startswith(".DIR.staging-")]
        assert len(staging) == 1  # prepared before computing
        time.sleep(0.5)
        proc.send_signal(sig)
        rc = proc.wait(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while (line := lines.get(timeout=10)) is not None:
        seen.append(line)
    err = "".join(seen)
    assert rc == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    last = err.strip("\n").splitlines()[-1]
    assert last.startswith("mrel-jax: interrupted:"), err
    assert "still holds the previous run" in last and str(out) in last
    assert sum(x.startswith("mrel-jax:") for x in err.splitlines()) == 1, err
    assert proc.stdout.read() == ""
    assert {p.name: p.read_bytes() for p in out.iterdir()} == OLD_RUN  # byte for byte
    assert [p.name for p in parent.iterdir()] == ["DIR"]  # no staging directory left


def test_an_interrupt_inside_a_gc_callback_is_honoured_without_a_traceback(tmp_path, capsys,
                                                                           monkeypatch):
    """A SIGINT handled while a gc callback runs (JAX registers one): an exception raised
    there would be dropped by Python with an "Exception ignored" traceback on stderr. The
    handler only records it there; the run stops at the next progress report, one line, and
    leaves the older run in place."""
    out = tmp_path / "DIR"
    out.mkdir()
    for name, data in OLD_RUN.items():
        (out / name).write_bytes(data)
    cfg = tmp_path / "small.toml"
    cfg.write_text(NO_BEYOND_TOML)

    def run(config, progress=None):
        sigint_inside_a_gc_callback()
        progress(0, 1, "after the interrupt")
        raise AssertionError("the interrupt was lost: the run went on")

    monkeypatch.setattr(mrel_jax.experiment, "run", run)
    dropped = []  # what Python would print as "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    previous = signal.getsignal(signal.SIGINT)
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(out), "--force",
                       "--no-cache", "-q"], capsys)
    assert rc == 130
    assert dropped == [] and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("mrel-jax: interrupted:")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == OLD_RUN
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert signal.getsignal(signal.SIGINT) is previous  # handlers restored


# ----------------------------------------------------------------------------- 4. too few cycles


@pytest.mark.parametrize("cycles", [1, 2])
def test_one_or_two_cycles_rejected_up_front_with_the_minimum(cycles):
    task = tasks.paper_task().replace(duration_s=2.0, accel_time_s=0.5, dt_s=2.0 / cycles)
    assert task.cycles == cycles
    with pytest.raises(ValueError) as exc:
        experiment.Config(robots.paper_arm(), task)
    msg = str(exc.value)
    assert msg.startswith("dt_s: ")
    assert f"at least {experiment.MIN_CYCLES} cycles" in msg and experiment.MIN_CYCLES == 18
    assert "six-Gaussian fit" in msg  # the reason
    assert msg.endswith(f"= {cycles}")


def test_too_few_cycles_through_the_cli(tmp_path, capsys, no_pipeline):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[task]\nduration_s = 2.0\naccel_time_s = 0.5\ndt_s = 1.0\n")
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o"),
                       "--no-cache"], capsys)
    assert rc == 2
    line = _one_error_line(err, "task.dt_s: ")
    assert "at least 18 cycles" in line and "six-Gaussian" in line
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- 5. --seed, --config


@pytest.mark.parametrize("seed", ["99999999999999999999999", "-1", str(2**63)])
def test_seed_out_of_range_is_one_line_naming_the_flag(seed, tmp_path, capsys, no_pipeline):
    rc, _, err = _run(["reproduce", "--seed", seed, "--out", str(tmp_path / "o"), "--no-cache"],
                      capsys)
    assert rc == 2
    line = _one_error_line(err, "--seed")
    assert "2^63" in line or str(2**63 - 1) in line
    assert not (tmp_path / "o").exists()


def test_non_utf8_config_is_one_line_naming_the_flag(tmp_path, capsys, no_pipeline):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes("[task]\n# caf\xe9\n".encode("latin-1"))
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o"),
                       "--no-cache"], capsys)
    assert rc == 2
    line = _one_error_line(err, "--config: ")
    assert str(cfg) in line and "UTF-8" in line


# ----------------------------------------------------------------------------- 6. q shapes


@pytest.mark.parametrize("q", [np.zeros(6), np.zeros(8), 0.0], ids=["6", "8", "scalar"])
@pytest.mark.parametrize("fn", [kinematics.forward_kinematics, kinematics.ee_position,
                                kinematics.geometric_jacobian])
def test_q_of_the_wrong_shape_names_q_and_both_shapes(fn, q):
    arm = robots.paper_arm()
    with pytest.raises(ValueError) as exc:
        fn(arm, q)
    msg = str(exc.value)
    assert msg.startswith("q: ")
    assert "(7,)" in msg and f"got shape {np.shape(q)}" in msg


# ----------------------------------------------------------------------------- 7. divergence


@pytest.fixture(scope="module")
def diverged():
    """The paper task planned with w = 1e6: the null-space term blows the joints up."""
    arm, task = robots.paper_arm(), tasks.paper_task()
    return arm, task, planning.plan_path(arm, task, 1e6)


def test_diverged_path_first_bad_row(diverged):
    _, _, path = diverged
    q = np.asarray(path.q)
    row = planning.first_nonfinite_row(path)
    assert row is not None and 0 < row < q.shape[0]
    assert np.all(np.isfinite(q[:row])) and not np.all(np.isfinite(q[row]))
    # The tracking error of a NaN row is NaN, never 0 (a zero-safe norm must not eat NaN).
    assert np.isnan(np.asarray(path.tracking_error)[row])
    assert planning.first_nonfinite_row(planning.plan_path(*diverged[:2], 0.0)) is None


def test_diverged_path_is_a_violation_of_every_constraint_shown_as_nan(diverged):
    arm, task, path = diverged
    row = planning.first_nonfinite_row(path)
    report_ = planning.constraint_report(arm, task, path)
    assert report_  # never feasible
    for name in planning.CONSTRAINTS:
        mine = [v for v in report_ if v.constraint == name]
        assert mine, name
        rows = {c for v in mine for c in v.cycles}
        # margins of the velocity and torque constraints are per cycle (row - 1)
        assert row in rows or row - 1 in rows, name
        assert any(math.isnan(v.max_excess) for v in mine), name
    # The experiment's candidate lists the same violations; summary.json writes NaN as "nan".
    problem = types.SimpleNamespace(robot=arm, task=task,
                                    error_model=joint_errors.paper_error_model())
    ev = types.SimpleNamespace(path=path, total_z=float("nan"))
    cand = experiment._candidate(problem, "w=1e6", np.full(task.cycles, 1e6), ev)
    assert [v.as_dict() for v in cand.violations] == [v.as_dict() for v in report_]
    data = json_ready({"constraints": [v.as_dict() for v in cand.violations],
                       "total_Z": cand.total_z})
    text = json.dumps(data, allow_nan=False)
    assert data["total_Z"] == "nan" and '"max_excess": "nan"' in text
    assert '"max_excess": null' not in text and '"total_Z": null' not in text


# ----------------------------------------------------------------------------- 8. closing lines


def test_end_of_run_lists_every_file_with_a_note_and_the_matched_threshold(shared_run):
    out, stdout = shared_run.out, shared_run.stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(report.outputs(shared_run.record))
    assert f"Files in {out}:" in stdout  # named even with -q
    listed = {}
    for line in stdout.splitlines():
        m = re.match(r"^  (\S+)\s+(.*)$", line)
        if m and m.group(1) in names:
            listed[m.group(1)] = m.group(2).strip()
    assert sorted(listed) == names
    assert all(listed.values()), listed  # a note for each
    mt = json.loads((out / "summary.json").read_text())["matched_threshold_m"]
    sentence = [s for s in stdout.split(". ") if "matched threshold" in s and "39.12 %" in s]
    assert len(sentence) == 1 and f"{mt * 1e3:.4g} mm" in sentence[0]
    assert shared_run.stderr == ""  # -q: no progress


# ----------------------------------------------------------------------------- 9. merging


def _load_text(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return config.load(p)


def test_task_with_one_key_overrides_the_preset_key_by_key(tmp_path):
    loaded = _load_text(tmp_path, '[task]\norientation_convention = "euler_zyx"\n')
    task, paper = loaded.config.task, tasks.paper_task()
    assert task.orientation_convention == "euler_zyx"
    assert task.cycles == paper.cycles and task.duration_s == paper.duration_s
    np.testing.assert_allclose(np.asarray(task.q0), np.asarray(paper.q0))
    np.testing.assert_allclose(np.asarray(task.target_angles), np.asarray(paper.target_angles))


def test_robot_preset_panda_starts_from_that_preset(tmp_path):
    panda = robots.panda()
    merged = config.merge(config.preset_tables(), {"robot": {"preset": "panda"}})
    assert merged["robot"] == {"preset": "panda"}  # not the paper arm's convention
    q0 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
    t = tasks.task_to_configuration(panda, q0, q0 + 0.1, duration_s=2.0, accel_time_s=0.5,
                                    dt_s=0.1)
    loaded = _load_text(tmp_path, (
        '[robot]\npreset = "panda"\n[task]\n'
        f"q0 = {q0.tolist()}\ntarget_position_m = {np.asarray(t.target_position).tolist()}\n"
        f"target_angles_rad = {np.asarray(t.target_angles).tolist()}\n"
        "duration_s = 2.0\naccel_time_s = 0.5\ndt_s = 0.1\n"))
    robot = loaded.config.robot
    assert robot.name == "panda" and robot.convention == "modified"
    np.testing.assert_allclose(np.asarray(robot.d), np.asarray(panda.d))


def test_full_dh_table_without_preset_replaces_the_arm():
    user = {"a": [0.0, 1.0, 1.0], "alpha_deg": [90.0, 0.0, 0.0], "d": [0.1, 0.0, 0.0],
            "offset": [0.0, 0.0, 0.0]}
    merged = config.merge(config.preset_tables(), {"robot": user})
    assert merged["robot"] == user  # nothing inherited
    robot = config.build_robot(merged["robot"])
    assert robot.n == 3 and robot.convention == "standard"


# ----------------------------------------------------------------------------- 10. --version


def test_version(capsys):
    rc, out, err = _run(["--version"], capsys)
    assert rc == 0 and err == ""
    assert out.strip() == f"mrel-jax {importlib.metadata.version('mrel_jax')}"


# ----------------------------------------------------------------------------- 11. limits' units


def test_reversed_limits_message_shows_the_degrees_given(tmp_path):
    lo = [-170.0, 37.5, -170.0, -170.0, -170.0, -170.0, -170.0]
    hi = [170.0, 12.25, 170.0, 170.0, 170.0, 170.0, 170.0]
    with pytest.raises(config.ConfigError) as exc:
        _load_text(tmp_path, f'[robot]\npreset = "paper_arm"\nq_min_deg = {lo}\n'
                             f"q_max_deg = {hi}\n")
    msg = str(exc.value)
    assert msg.startswith("robot.q_min_deg: ")  # the key the user wrote
    assert "joint 2" in msg and "37.5 > 12.25 deg" in msg


# ----------------------------------------------------------------------------- figures


def _png_size(data: bytes):
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def _draw(record, fn):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=report.FIG_SIZE_IN, dpi=report.FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fn(record, fig)
    fig.canvas.draw()
    return fig


def _texts(fig) -> str:
    """Every text of a drawn figure: titles, labels, texts, legend entries."""
    out = []
    for t in fig.findobj(lambda a: hasattr(a, "get_text")):
        out.append(t.get_text())
    return "\n".join(out)


def test_every_figure_is_800x500_and_not_blank(shared_run):
    from matplotlib.image import imread

    pngs = sorted(shared_run.out.glob("*.png"))
    assert {p.name for p in pngs} == set(report.figure_names(shared_run.record))
    for p in pngs:
        assert _png_size(p.read_bytes()) == (800, 500), p
        img = imread(p)[..., :3]
        ink = np.any(img < 0.9, axis=-1).mean()  # share of pixels that are not white
        colours = len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0))
        assert ink > 0.03 and colours > 50, (p, ink, colours)


def _points_inside(ax, bbox):
    """How many plotted data points of the axes' lines fall inside a display bbox."""
    n = 0
    for line in ax.get_lines():
        xy = np.column_stack(line.get_data()).astype(float)
        if xy.size == 0 or line.get_transform() != ax.transData:
            continue
        d = ax.transData.transform(xy)
        inside = ((d[:, 0] > bbox.x0) & (d[:, 0] < bbox.x1) & (d[:, 1] > bbox.y0)
                  & (d[:, 1] < bbox.y1))
        n += int(inside.sum())
    return n


def _legends(fig):
    """Every legend of a figure: its axes', its own and its subfigures'."""
    out = [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    stack = [fig]
    while stack:
        f = stack.pop()
        out += list(f.legends)
        stack += list(f.subfigs)
    return out


def _covers_no_axes(legend, fig):
    box = legend.get_window_extent()
    return not any(box.overlaps(a.get_window_extent()) for a in fig.axes)


def test_beyond_reliability_starts_where_the_first_curve_leaves_zero(shared_run):
    rec = shared_run.record
    fig = _draw(rec, report.fig_beyond_reliability)
    ax, axq = fig.axes
    maxima = np.concatenate([np.asarray(rec.monte_carlo[c].max_error)
                             for c in experiment.CANDIDATES]
                            + [np.asarray(rec.reliability_objective.mc.max_error),
                               np.asarray(rec.point_to_point.mc.max_error)])
    lo, hi = ax.get_xlim()
    assert 0.0 < lo <= maxima.min() * 1e3  # not from 0, and no curve cut off on the left
    assert lo >= maxima.min() * 1e3 - 0.1 * (hi - lo)  # and not far below where it leaves 0
    assert hi >= np.quantile(maxima, 0.99) * 1e3
    legends = _legends(fig)
    assert len(legends) == 2
    labels = [t.get_text() for lg in legends for t in lg.get_texts()]
    assert "baseline (w = 0)" in labels and "joint 1" in labels
    for lg in legends:  # off every panel, so over no curve; readable
        assert _covers_no_axes(lg, fig)
        assert all(t.get_fontsize() >= 7 for t in lg.get_texts())
        box = lg.get_window_extent()
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0  # not cut off
    assert "paper's before, 39.12 %" in _texts(fig)  # the 0.39 line is labelled


def test_beyond_reliability_axis_on_fabricated_maxima():
    """The axis follows the data: maxima all above 5 mm start the axis above 0."""
    rng = np.random.default_rng(0)
    maxima = np.stack([lo + 1e-3 * rng.random(50) for lo in (5.5e-3, 5.5e-3, 5.5e-3, 5.6e-3,
                                                              5.4e-3)])
    grid = experiment._beyond_grid_curve(maxima, 0.95)[0]
    assert 5e-3 < grid[0] <= maxima.min()  # not 0: no 5 mm of flat zero
    assert grid[-1] >= np.quantile(maxima, 0.99)


def test_explanations_legend_beside_and_small_shares_visible(shared_run):
    rec = shared_run.record
    fig = _draw(rec, report.fig_explanations)
    share = np.asarray(rec.explain.contributions.mean_share)
    n = share.size
    legends = _legends(fig)
    labels = [t.get_text() for lg in legends for t in lg.get_texts()]
    for j in range(n):  # every joint named with its share in %
        mine = [s for s in labels if s.startswith(f"joint {j + 1} (")]
        assert len(mine) == 1 and mine[0].endswith("%)"), labels
    assert report._share_pct(share.max()) in " ".join(labels)
    for lg in legends:  # beside the panels, not over the stacked areas
        assert _covers_no_axes(lg, fig)
        assert all(t.get_fontsize() >= 7 for t in lg.get_texts())
        box = lg.get_window_extent()
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0
    # the small shares have a panel of their own (log scale): each joint's curve is drawn there
    logs = [a for a in fig.axes if a.get_yscale() == "log"]
    assert len(logs) == 1 and len(logs[0].get_lines()) == n
    lo, hi = logs[0].get_ylim()
    visible = np.asarray(rec.explain.contributions.share).max(axis=0) > lo
    assert visible.sum() >= n - 1  # a joint whose share is numerically 0 may stay below


def test_fig3_draws_the_feasible_interval_as_a_band(shared_run):
    rec = shared_run.record
    fig = _draw(rec, report.fig3_optimal_coefficient)
    ax = fig.axes[0]
    iv, tr = rec.interval, rec.tracking_interval
    bands = [p for p in ax.patches if "every constraint" in p.get_label()]
    assert len(bands) == 1
    ys = ax.transData.inverted().transform(
        [[0, bands[0].get_window_extent().y0], [0, bands[0].get_window_extent().y1]])[:, 1]
    np.testing.assert_allclose(ys, (iv.low, iv.high), rtol=1e-3,
                               atol=1e-3 * (iv.high - iv.low))
    labels = ax.get_legend_handles_labels()[1]
    tracking = [s for s in labels if s.startswith("tracking only")]
    assert len(tracking) == 1 and f"{tr.low:.3g}" in tracking[0] and f"{tr.high:.3g}" in tracking[0]
    lo, hi = ax.get_ylim()  # the band and every w* are in view
    assert lo < iv.low and hi > iv.high
    w = np.asarray(rec.paper.w_star)
    assert lo <= w.min() and w.max() <= hi
    for a in fig.axes:
        assert "\n" not in a.get_ylabel()  # no awkward wrap


def test_fig5_labels_the_matched_reliability_and_the_text_box_is_opaque(shared_run):
    rec = shared_run.record
    fig = _draw(rec, report.fig5_reliability)
    assert "paper's before, 39.12 %" in _texts(fig)
    ax2 = fig.axes[1]
    boxed = [t for t in ax2.texts if t.get_bbox_patch() is not None]
    # the small run's errors are millimetres: the 30 mm threshold is off the axes, in a box
    assert len(boxed) == 1 and "off the axes" in boxed[0].get_text()
    for t in boxed:
        box = t.get_bbox_patch()
        if box is not None:
            assert box.get_alpha() in (None, 1.0)
            assert box.get_facecolor()[3] == 1.0
            assert t.get_zorder() > max(gl.get_zorder() for gl in ax2.get_xgridlines())
            assert t.get_zorder() > max(line.get_zorder() for line in ax2.get_lines())


def test_fig2_band_visible_and_acceleration_phases_marked(shared_run):
    rec = shared_run.record
    task = rec.problem.task
    fig = _draw(rec, report.fig2_objective_region)
    ax = fig.axes[0]
    xs = {round(float(line.get_xdata()[0]), 9) for line in ax.get_lines()
          if len(set(np.atleast_1d(line.get_xdata()))) == 1}
    assert round(task.accel_time_s, 9) in xs
    assert round(task.duration_s - task.accel_time_s, 9) in xs
    text = _texts(fig)
    assert "acceleration" in text and "deceleration" in text
    band = [c for c in ax.collections if "sweep" in c.get_label()]
    assert len(band) == 1 and band[0].get_alpha() >= 0.5
    # the band's upper edge is drawn as a line, so a thin band still shows
    assert any("sweep max" in line.get_label() for line in ax.get_lines())
