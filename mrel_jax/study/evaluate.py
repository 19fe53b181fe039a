"""A study's evaluation: the batched kernels, `run_chunk` (pure: a `Chunk` of points -> its
`ChunkResult` rows; what a Dask worker runs), `evaluate_chunks` (the chunks of a study in
order, run by a pluggable executor, with progress) and `run` (a whole study in this process:
the table, no files).

Points whose static settings agree (`_signature`) form a group; a group's points go through
one vmapped, jitted planner call (`_plan_batch`) and one vmapped Monte Carlo call per block of
runs (`_max_error_batch`, driven by `reliability.driver.run_chunks`), each compiled once per
process, in fixed-size batches of ``batch`` points (padded): every point goes through the same
compiled programs whatever the chunk size, so the table is identical row for row however the
study is cut, distributed or resumed.
"""

from __future__ import annotations

import math
import os
import socket
import time
from functools import partial
from typing import Callable, Iterable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import experiment, optimize
from .. import reliability as rel
from .._types import Progress
from ..accuracy import joint_errors
from ..beyond import explain
from ..motion import planning
from ..reliability import gaussian_ball
from .points import point_config, point_keys
from .spec import Chunk, Study, StudyError, columns, parse, point_label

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
    `gaussian_ball.path_failure`, the Gaussian-ball quadrature per cycle) at each
    point's thresholds (B, T) m. q_rows (B, s, n) rad."""

    def one(robot, model, q, thr):
        std = joint_errors.joint_std_along(model, q)
        return jax.vmap(lambda t: gaussian_ball.path_failure(robot, q, std, t))(thr)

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


class ChunkResult(NamedTuple):
    """A chunk's rows as columns ``{name: list}`` (`columns` order), its compute time in
    seconds and the worker (``host:pid``) that ran it."""

    index: int
    columns: dict
    seconds: float
    worker: str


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
            cfgs.append(point_config(chunk.base, chunk.axes, v))
        except ValueError as exc:  # a combination of valid axis values that is not
            raise StudyError(f"point {chunk.first + i} {point_label(v)}: {exc}") from None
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
    keys = point_keys(seeds, np.asarray(indices, dtype=np.int64),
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


def table_columns(study: Study, results: Sequence[ChunkResult]) -> dict[str, str]:
    """The columns ``{name: dtype}`` of the table of a study's chunk results: `columns` for the
    most joints any point has (a ``robot.preset`` axis may mix arms)."""
    n_max = max(len([c for c in r.columns if c.startswith("share_j")]) for r in results)
    return columns(study.axes, study.stages, n_max)


# ============================================================================ execution

# An executor: ``execute(chunks, report)`` evaluates every chunk of the iterable (`run_chunk`)
# and calls ``report(result)`` on this process as each completes, in any order.
Executor = Callable[[Iterable[Chunk], Callable[[ChunkResult], None]], None]


def in_process(chunks: Iterable[Chunk], report: Callable[[ChunkResult], None]) -> None:
    """The `Executor` of this process: the chunks one after the other."""
    for chunk in chunks:
        report(run_chunk(chunk))


def _eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def evaluate_chunks(study: Study, done: Mapping[int, ChunkResult] | None = None, *,
                    execute: Executor | None = None,
                    on_result: Callable[[ChunkResult], None] | None = None,
                    progress: Progress | None = None) -> list[ChunkResult]:
    """Every chunk's result of ``study``, in chunk order.

    done: results already at hand (``{chunk index: result}``, a resumed study's), not
    recomputed. execute: evaluates the others (an `Executor`; default `in_process`).
    on_result: called with each new result as it arrives, before its progress line (the
    application saves the chunk there). progress: ``progress(points done, points, note)``
    once before the first chunk and after each: an estimate of the time left after the first
    (an upper bound: that chunk paid the compilation), then the pace of the later ones.
    """
    results = dict(done or {})
    resumed = len(results)
    total = study.n_points
    size = study.chunk_size

    def points_in(i):
        return min(size, total - i * size)

    state = {"done": sum(points_in(i) for i in results), "new": 0, "t": time.perf_counter()}

    def report(r: ChunkResult):
        if on_result is not None:
            on_result(r)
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
        (execute or in_process)(todo, report)
    return [results[i] for i in range(study.n_chunks)]


def run(spec: Mapping, *, progress: Progress | None = None, memory_gb: float = 8.0) -> dict:
    """Run a study in this process and return its table ``{column: numpy array}``, one row per
    (point, threshold), points in index order (`columns` lists them).

    spec: see `parse` and docs/study.md. progress: ``progress(points done, points, note)``
    before the first chunk and after each (`evaluate_chunks`). memory_gb: refuse a study that
    would not fit (`check_memory`). Errors in the spec raise `StudyError` before anything
    runs. Files (spec.json, chunks, resumption, study.csv) and Dask are the application's:
    `mrel_jax.app.study_run.run` takes the same spec and gives the same table.
    """
    study = parse(spec)
    study.validate(memory_gb)
    results = evaluate_chunks(study, progress=progress)
    return assemble(results, table_columns(study, results))


__all__ = ["run", "run_chunk", "evaluate_chunks", "in_process", "assemble", "table_columns",
           "ChunkResult", "Executor"]
