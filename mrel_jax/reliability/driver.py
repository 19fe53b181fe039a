"""The chunked Monte Carlo driver and the estimators built on it: path reliability of the
position index (`monte_carlo`, `measure_path`), over a batch (`study`), and of the three indexes
(`multi_index`), with Clopper-Pearson intervals.

A run draws one joint-error history ``e`` (cycles, joints) radians around the nominal path
``q_path`` (cycles, joints) (`draws`) and records the largest position error over the cycles
(`kernels`); the path reliability at a threshold ``l`` is the fraction of runs whose maximum
stays under ``l`` (eq. 1). The exact estimate always reports the linearised one from the same
draws too, and their difference.

`run_chunks` is the one driver of every chunked Monte Carlo in the package (these estimators
and `mrel_jax.study`'s batched points): fixed-size chunks of runs, the last moved back to end at
``runs`` rather than padded, one compiled program for all chunks, memory independent of the run
count. Every argument is validated before any computation.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ..accuracy import joint_errors
from .._pytree import pytree_dataclass, static_field
from .._types import Progress, as_key
from .._validate import (boolean, callable_or_none, choice, finite_array, integer, joint_range,
                         joint_speed, number, probability)
from ..arm.robot import Arm
from . import kernels
from .draws import SAMPLINGS, chunk_normals, draw_shape
from .kernels import INDEX_NAMES, INDEX_UNITS
from .statistics import clopper_pearson_bounds, counts_below, summary

# Elements of (runs, cycles, joints) one chunk may hold: 2^20 float64 = 8 MiB per array, so that a
# chunk's draws and what the kernel makes of them stay in a last-level cache (larger chunks run
# slower per run; docs/performance.md §4.1). Memory does not grow with the run count.
CHUNK_ELEMENTS = 2**20


# ============================================================================ results
@pytree_dataclass
class MonteCarloResult:
    """Path reliability (eq. 1) per threshold. A pytree.

    thresholds (T,) m.
    reliability (T,): fraction of runs whose maximum position error is under the threshold.
    ci_low, ci_high (T,): its Clopper-Pearson interval at ``confidence``.
    successes (T,) int: the counts behind ``reliability``.
    max_error (runs,) m: per-run maximum over cycles of the position error (exact FK, or
      linearised when ``linearised``).
    linearised_max_error (runs,) m or None: the linearised ``|J_v e|`` maximum from the same
      draws when ``max_error`` is exact; None when ``linearised`` (it would be ``max_error``).
    linearised_reliability (T,) or None: the reliability from ``linearised_max_error``.
    runs, sampling, linearised, confidence: static.
    From `study`, every array carries a leading batch axis: (B, T), (B, runs).
    """

    thresholds: Any
    reliability: Any
    ci_low: Any
    ci_high: Any
    successes: Any
    max_error: Any
    linearised_max_error: Any
    linearised_reliability: Any
    runs: int = static_field()
    sampling: str = static_field()
    linearised: bool = static_field()
    confidence: float = static_field()

    @property
    def linearisation_difference(self):
        """Exact minus linearised reliability (T,), or None when not computed."""
        if self.linearised_reliability is None:
            return None
        return self.reliability - self.linearised_reliability


@pytree_dataclass
class MultiIndexResult:
    """Multi-index reliability (eq. 2-3). A pytree.

    names: the indexes, in the order of every (K,) axis (a subset of ``INDEX_NAMES``).
    thresholds (K,): per index, in m, m/s, N.
    reliability, ci_low, ci_high (K,), successes (K,) int: per index, eq. 1 with its interval.
    product (): the paper's eq. 2, the product of the per-index reliabilities (assumes the
      indexes independent; no interval).
    joint (), joint_ci_low, joint_ci_high, joint_successes: the probability that every index
      stays under its threshold in every cycle, from the same runs, with its interval (eq. 3 read
      as an intersection; it equals ``product`` only under independence).
    max_errors (runs, K): per-run maxima over cycles, in the indexes' units.
    """

    thresholds: Any
    reliability: Any
    ci_low: Any
    ci_high: Any
    successes: Any
    product: Any
    joint: Any
    joint_ci_low: Any
    joint_ci_high: Any
    joint_successes: Any
    max_errors: Any
    names: tuple = static_field()
    runs: int = static_field()
    sampling: str = static_field()
    linearised: bool = static_field()
    confidence: float = static_field()
    dt_s: float = static_field()

    def index(self, name: str) -> dict:
        """``{"threshold", "reliability", "ci_low", "ci_high"}`` of one index by name."""
        i = self.names.index(name)
        return {"threshold": self.thresholds[i], "reliability": self.reliability[i],
                "ci_low": self.ci_low[i], "ci_high": self.ci_high[i]}


# ============================================================================ validation
def _robot_batch(robot):
    """Batch size of a robot's leaves (None for one robot), checking they agree."""
    if not isinstance(robot, Arm):
        raise ValueError(f"robot: must be an arm (DHRobot or Chain), got {type(robot).__name__}")
    leaves = jax.tree_util.tree_leaves(robot)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError("robot: must be concrete here (use max_position_error under jit/grad)")
    # Built by tree_map/unflatten (a batch, a cast), a robot skips its constructor's validation.
    try:
        robot.check_finite()
    except ValueError as exc:
        raise ValueError(f"robot.{exc}") from None
    batch = robot.batch_shape
    if not batch:
        return None
    if len(batch) != 1:
        raise ValueError(f"robot: leaves must be (n,) or (batch, n), got q_min of shape "
                         f"{robot.q_min.shape}")
    B = batch[0]
    if any(np.ndim(x) < 1 or np.shape(x)[0] != B for x in leaves):
        raise ValueError(f"robot: every leaf of a batched robot needs the leading batch axis {B}")
    return B


def arm_dtype(robot) -> np.dtype:
    """The float dtype the arm computes in: float64, or what ``robot.astype`` cast it to. The
    Monte Carlo casts the path, the std and the draws to it: inside the kinematics' scan a
    float64 path against float32 link constants changes the carry's type, which JAX refuses."""
    floats = {np.dtype(x.dtype) for x in jax.tree_util.tree_leaves(robot)
              if hasattr(x, "dtype") and np.issubdtype(x.dtype, np.floating)}
    if len(floats) > 1:
        raise ValueError(f"robot: leaves of several float dtypes {sorted(map(str, floats))}; "
                         f"cast the whole arm with robot.astype(dtype)")
    return floats.pop() if floats else np.dtype(np.float64)


def _check_path(robot_n, q_path, joint_std, batched_ok):
    """Validate q_path and joint_std ([batch,] cycles, n); return them as float64 arrays."""
    q = finite_array("q_path", q_path)
    s = finite_array("joint_std", joint_std)
    allowed = (2, 3) if batched_ok else (2,)
    for name, arr in (("q_path", q), ("joint_std", s)):
        if arr.ndim not in allowed or arr.shape[-1] != robot_n or arr.shape[-2] < 1:
            lead = "[batch, ]" if batched_ok else ""
            raise ValueError(f"{name}: expected shape ({lead}cycles, {robot_n}) rad with cycles >= 1, "
                             f"got {arr.shape}")
    if q.shape[-2:] != s.shape[-2:]:
        raise ValueError(f"joint_std: expected (cycles, joints) = {q.shape[-2:]} as q_path, "
                         f"got {s.shape[-2:]}")
    if np.any(s < 0):
        raise ValueError(f"joint_std: standard deviations must be >= 0 rad, got min {s.min():.6g}")
    return q, s


def _check_thresholds(thresholds, batched_ok):
    t = finite_array("thresholds", thresholds)
    if t.ndim == 0:
        t = t[None]
    if t.ndim not in ((1, 2) if batched_ok else (1,)) or t.shape[-1] < 1:
        raise ValueError(f"thresholds: must be a positive scalar or a non-empty 1-D array (m), "
                         f"got shape {t.shape}")
    if np.any(t <= 0):
        raise ValueError(f"thresholds: must be > 0 m, got min {t.min():.6g}")
    return t


@jax.jit
def _all_finite(x):
    """One fused pass on the device: copying the draws to the host to check them would cost
    more than a linearised Monte Carlo on them."""
    return jnp.all(jnp.isfinite(x))


def _check_common(sampling, runs, draws, key, chunk_size, progress, confidence, cycles, joints):
    """Validate the shared keywords; return (runs, draws normalised or None, key or None)."""
    choice("sampling", sampling, SAMPLINGS)
    if chunk_size is not None:
        integer("chunk_size", chunk_size, low=1)
    callable_or_none("progress", progress, "progress(done, total, note)")
    probability("confidence", confidence)
    if draws is not None:
        if key is not None:
            raise ValueError("key: give key or draws, not both (draws replace the key)")
        on_device = isinstance(draws, jax.Array) and jnp.issubdtype(draws.dtype, jnp.floating)
        d = draws if on_device else finite_array("draws", draws)
        full = (cycles, joints)
        if not ((sampling == "systematic" and d.ndim == 2 and d.shape[1:] == (joints,))
                or (d.ndim == 3 and d.shape[1:] == full)):
            allowed = f"(runs, {cycles}, {joints})"
            if sampling == "systematic":
                allowed += f" or (runs, {joints})"
            raise ValueError(f"draws: expected standard normals of shape {allowed}, got {d.shape}")
        # Already on the device: checked in place instead of copied through numpy.
        if on_device and not bool(_all_finite(d)):
            raise ValueError("draws: must be finite (no NaN or inf)")
        if d.shape[0] < 1:
            raise ValueError("draws: need at least one run (runs >= 1)")
        if runs is None:
            runs = d.shape[0]
        integer("runs", runs, low=1)
        if runs != d.shape[0]:
            raise ValueError(f"runs: {runs} does not match draws' {d.shape[0]} runs")
        d = jnp.asarray(d)
        return runs, (d[:, 0] if sampling == "systematic" and d.ndim == 3 else d), None
    if runs is None:
        raise ValueError("runs: required (an integer >= 1) unless draws are given")
    integer("runs", runs, low=1)
    return runs, None, as_key(key)



# ============================================================================ chunk driver
def default_chunk(runs: int, cycles: int, joints: int, batch: int | None = None) -> int:
    """Runs per chunk: at most `CHUNK_ELEMENTS` draws across a batch of ``batch`` members, and
    the runs split evenly over the fewest chunks that allow (500 runs over a 374-run limit: two
    chunks of 250, not two of 374 with the last moved back, which would compute 748 runs for
    500). A function of its arguments only, so results never depend on the machine."""
    most = max(1, min(runs, CHUNK_ELEMENTS // (cycles * joints * max(batch or 1, 1))))
    n_chunks = -(-runs // most)
    return -(-runs // n_chunks)


def run_chunks(chunk: Callable[[jax.Array], Any], runs: int, chunk_size: int,
               progress: Progress | None = None, label: str = "monte_carlo"):
    """``chunk(start)`` over fixed-size chunks of runs covering ``runs``; the outputs (a pytree
    whose leaves have the run axis last, of length ``chunk_size``) joined along that axis.

    ``start`` is a traced int64 scalar, the first run of the chunk: every call has the same
    shapes, so the jitted work inside ``chunk`` compiles once for all chunks. The last chunk is
    moved back to end at ``runs`` (overlapping the one before) and the overlap dropped, instead
    of padding: run r's draws depend on r only, so the result does not depend on the chunking.
    ``progress(done, total, note)`` after each chunk, once its work is done.
    """
    n_chunks = -(-runs // chunk_size)
    pieces = []
    for i in range(n_chunks):
        begin = i * chunk_size
        start = min(begin, runs - chunk_size)
        out = chunk(jnp.asarray(start, dtype=jnp.int64))
        pieces.append((begin - start, out))
        if progress is not None:
            jax.block_until_ready(out)  # report work done, not work dispatched
            progress(i + 1, n_chunks, f"{label} chunks")
    if len(pieces) == 1:
        return pieces[0][1]
    # Joined on the host in numpy: no compiled slice/concatenate per shape.
    return jax.tree_util.tree_map(
        lambda *xs: np.concatenate([np.asarray(x)[..., skip:] for (skip, _), x in zip(pieces, xs)],
                                   axis=-1),
        *[out for _, out in pieces])


def _draws_of(source, from_key, shape, runs, chunk_size, dtype=np.float64):
    """``draws(start)``: a chunk's standard normals (chunk_size,) + shape, made from the key
    ``source`` or cut from the given draws ``source`` by one small jitted function. ``dtype``:
    the arm's; the normals are made in float64 and rounded, so a float32 run sees the float64
    run's draws (given draws arrive already cast)."""
    if from_key:
        if np.dtype(dtype) != np.float64:
            return lambda start: chunk_normals(source, start, chunk_size, shape).astype(dtype)
        return lambda start: chunk_normals(source, start, chunk_size, shape)
    if chunk_size == runs:
        return lambda start: source
    return lambda start: _chunk_slice(source, start, chunk_size)


@functools.partial(jax.jit, static_argnums=2)
def _chunk_slice(draws, start, chunk_size):
    return jax.lax.dynamic_slice_in_dim(draws, start, chunk_size, axis=0)


# ============================================================================ estimators
def monte_carlo(robot: Arm, q_path, joint_std, thresholds, *, runs=None, key=None,
                sampling: str = "white", draws=None, linearised: bool = False,
                chunk_size=None, progress: Progress | None = None,
                confidence: float = 0.95) -> MonteCarloResult:
    """Monte Carlo path reliability of the position index (eq. 1), with intervals.

    robot: one arm (`Arm`). q_path (cycles, n) rad: nominal path. joint_std (cycles, n) rad:
    per-cycle, per-joint error std. thresholds: metres, scalar or (T,), each > 0.
    runs: number of runs (>= 1); may be omitted when ``draws`` are given.
    key: a ``jax.random.key`` or int seed (None: key 0); run r draws from ``fold_in(key, r)``.
    draws: standard normals (runs, cycles, n), or (runs, n) for ``"systematic"`` (which uses
      ``draws[:, 0]`` of a 3-D array); replaces ``key`` (common random numbers across calls).
    sampling: ``"systematic"``, ``"white"`` or ``"random_walk"`` (module docstring).
    linearised: use ``|J_v e|`` instead of exact forward kinematics. With exact kinematics the
      linearised estimate from the same draws is reported too (``linearised_max_error``,
      ``linearised_reliability``, ``linearisation_difference``); it costs little
      (`_position_rows`).
    chunk_size: runs per jitted chunk (default: about 2^20 draws per chunk); results do not
      depend on it. progress: ``progress(done, total, note)`` after each chunk. confidence: of the Clopper-Pearson interval.
    Every argument is validated before any computation; errors are ``ValueError`` naming it.
    """
    B = _robot_batch(robot)
    if B is not None:
        raise ValueError("robot: a batched robot (leaves with a batch axis) goes to study(), "
                         "monte_carlo takes one")
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=False)
    t = _check_thresholds(thresholds, batched_ok=False)
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape)
    return estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
                     confidence, axes=None, batch=None)


def estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
              confidence, axes, batch):
    cycles, joints = q.shape[-2:]
    if chunk_size is None:
        chunk_size = default_chunk(runs, cycles, joints, batch)
    chunk_size = min(chunk_size, runs)
    from_key = d is None
    dtype = arm_dtype(robot)
    qj, sj = jnp.asarray(q, dtype), jnp.asarray(s, dtype)
    if d is not None and d.dtype != dtype:
        d = d.astype(dtype)
    nominal = kernels.nominal_of(robot, qj, axes=axes)  # once per call, not per chunk
    if sampling == "random_walk" and (axes is None or axes[2] is None):
        def kernel(z):  # accumulate in its own program (see kernels.accumulate)
            return kernels.mc_kernel(robot, qj, jnp.ones_like(sj), nominal, kernels.accumulate(sj, z),
                              sampling="white", linearised=bool(linearised), axes=axes)
    else:
        kernel = functools.partial(kernels.mc_kernel, robot, qj, sj, nominal, sampling=sampling,
                                   linearised=bool(linearised), axes=axes)
    draws = _draws_of(k if from_key else d, from_key, draw_shape(sampling, cycles, joints), runs,
                      chunk_size, dtype)
    rows = np.asarray(run_chunks(lambda start: kernel(draws(start)), runs, chunk_size, progress,
                                 "monte_carlo"))  # (..., k, runs)
    lin = None if linearised else rows[..., 1, :]
    return _result(rows[..., 0, :], lin, t, runs, sampling, linearised, confidence)


def _result(main, lin, t, runs, sampling, linearised, confidence):
    thr, rel, lo, hi, kk = summary(main, t, confidence)
    lin_rel = None if lin is None else counts_below(lin, thr)[0] / runs
    arrays = [None if a is None else jnp.asarray(a)
              for a in (thr, rel, lo, hi, kk, main, lin, lin_rel)]
    return MonteCarloResult(*arrays, runs, sampling, bool(linearised), float(confidence))


def study(robot: Arm, q_path, joint_std, thresholds, *, runs=None, key=None,
          sampling: str = "white", draws=None, linearised: bool = False, chunk_size=None,
          progress: Progress | None = None, confidence: float = 0.95) -> MonteCarloResult:
    """`monte_carlo` over a batch of robots, paths, error levels and thresholds, in one call.

    Any of these may carry a leading batch axis B (all that do share B); the others are shared:
      robot: an arm (`Arm`) whose every leaf has a leading axis (e.g. ``jax.tree.map(lambda *x:
        jnp.stack(x), r1, r2, ...)``; the convention is shared);
      q_path, joint_std: (B, cycles, n) rad;  thresholds: (B, T) m (or (T,) / scalar, shared).
    Every member uses the same draws (common random numbers, made from ``key`` as in
    `monte_carlo` or given as ``draws``), so differences across the batch are not sampling noise.
    Returns a `MonteCarloResult` whose arrays have a leading B: reliability (B, T), max_error
    (B, runs), ... . The batch is one ``jax.vmap`` of the same kernel (in_axes set by which
    arguments are batched).
    """
    B_r = _robot_batch(robot)
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=True)
    t = _check_thresholds(thresholds, batched_ok=True)
    sizes = {"robot": B_r, "q_path": q.shape[0] if q.ndim == 3 else None,
             "joint_std": s.shape[0] if s.ndim == 3 else None,
             "thresholds": t.shape[0] if t.ndim == 2 else None}
    given = {k: v for k, v in sizes.items() if v is not None}
    if not given:
        raise ValueError("study: nothing is batched (give robot, q_path, joint_std or thresholds "
                         "a leading batch axis), or call monte_carlo")
    if len(set(given.values())) != 1:
        raise ValueError(f"study: batched arguments disagree on the batch size: {given}")
    B = next(iter(given.values()))
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape[-2:])
    axes = (0 if B_r is not None else None, 0 if q.ndim == 3 else None,
            0 if s.ndim == 3 else None)
    if all(a is None for a in axes):
        # Only thresholds vary: one estimate, summarised per member's thresholds.
        res = estimate(robot, q, s, t[0] if t.ndim == 2 else t, runs, d, k, sampling,
                        linearised, chunk_size, progress, confidence, axes=None, batch=None)

        def tile(x):
            return None if x is None else np.broadcast_to(np.asarray(x), (B,) + x.shape)

        return _result(tile(res.max_error), tile(res.linearised_max_error), t, runs, sampling,
                       linearised, confidence)
    return estimate(robot, q, s, t, runs, d, k, sampling, linearised, chunk_size, progress,
                     confidence, axes=axes, batch=B)


def multi_index(robot: Arm, q_path, joint_std, thresholds: Mapping[str, float], *, dt_s,
                runs=None, key=None, draws=None, sampling: str = "white",
                linearised: bool = False, damping: float = 1e-4, chunk_size=None,
                progress: Progress | None = None, confidence: float = 0.95) -> MultiIndexResult:
    """Multi-index path reliability (eq. 2-3): per index, their product, and the joint estimate.

    thresholds: a mapping from a non-empty subset of ``("position", "velocity", "force")`` to a
      positive threshold in m, m/s, N. dt_s: control cycle, seconds (> 0).
    Index definitions, the first-cycle convention and the rotational inertia ``robot.I_r``: see
    `max_index_errors`. Other arguments as in `monte_carlo` (same draws for the same key).
    """
    if _robot_batch(robot) is not None:
        raise ValueError("robot: multi_index takes one robot, not a batch")
    q, s = _check_path(robot.n, q_path, joint_std, batched_ok=False)
    if not isinstance(thresholds, Mapping) or not thresholds:
        raise ValueError(f"thresholds: must be a non-empty mapping with keys from {INDEX_NAMES}")
    names = tuple(n for n in INDEX_NAMES if n in thresholds)
    unknown = sorted(set(thresholds) - set(INDEX_NAMES))
    if unknown:
        raise ValueError(f"thresholds: unknown index {unknown[0]!r} (allowed: {INDEX_NAMES})")
    thr = []
    for n in names:
        thr.append(number(f"thresholds[{n!r}]", thresholds[n], low=0.0, low_open=True,
                          unit=INDEX_UNITS[n]))
    dt_s = number("dt_s", dt_s, low=0.0, low_open=True, unit="s")
    damping = number("damping", damping, low=0.0)
    runs, d, k = _check_common(sampling, runs, draws, key, chunk_size, progress, confidence,
                               *q.shape)
    cycles, joints = q.shape
    chunk_size = min(chunk_size or default_chunk(runs, cycles, joints, None), runs)
    from_key = d is None
    dtype = arm_dtype(robot)
    qj, sj = jnp.asarray(q, dtype), jnp.asarray(s, dtype)
    if d is not None and d.dtype != dtype:
        d = d.astype(dtype)
    nominal = kernels.nominal_of(robot, qj, jnp.asarray(damping, dtype), need_force=True)

    def kernel(z):
        std_k, z_k, sampling_k = kernels.split_random_walk(sj, z, sampling)
        return kernels.mi_kernel(robot, qj, std_k, nominal, z_k, jnp.asarray(dt_s, dtype),
                                 sampling=sampling_k, linearised=bool(linearised))
    draws = _draws_of(k if from_key else d, from_key, draw_shape(sampling, cycles, joints), runs,
                      chunk_size, dtype)
    maxima = run_chunks(lambda start: kernel(draws(start)), runs, chunk_size, progress,
                        "multi_index")
    maxima = np.asarray(maxima)[[INDEX_NAMES.index(n) for n in names]]  # (K, runs)
    thr_arr = np.asarray(thr)
    _, rel, lo, hi, kk = (x[:, 0] for x in summary(maxima, thr_arr[:, None], confidence))
    kj = np.int64(np.sum(np.all(maxima < thr_arr[:, None], axis=0)))
    jlo, jhi = clopper_pearson_bounds(kj, runs, confidence)
    arrays = [jnp.asarray(a) for a in (thr_arr, rel, lo, hi, kk, np.prod(rel), kj / runs, jlo, jhi,
                                       kj, maxima.T)]
    return MultiIndexResult(*arrays, names, runs, sampling, bool(linearised), float(confidence),
                            float(dt_s))


# ============================================================================ a planned path
def measure_path(robot: Arm, error_model, q_path, thresholds, *, dt_s=None,
                 check_limits: bool = True, **kwargs) -> MonteCarloResult:
    """`monte_carlo` of a planned path with an error model: rows 1..s of ``q_path`` (s+1, n)
    rad, the cycles whose errors count (eq. 22), with ``joint_errors.joint_std_along(model,
    rows)``. ``kwargs``: those of `monte_carlo` (runs, key or draws, sampling, ...).

    check_limits: refuse, before any computation, a path outside the robot's joint range
      ``[q_min, q_max]`` (a path in degrees, a path past a limit), and with ``dt_s`` (the time
      step between rows, seconds) one whose step ``|q_k - q_{k-1}| / dt_s`` exceeds ``qd_max``
      on some joint; the message names the first offending row and joint. False for a path
      measured on purpose although it breaks the limits (an infeasible plan, reported as such).
    Computes in the arm's dtype (`arm_dtype`: ``robot.astype(jnp.float32)`` for float32).
    """
    if _robot_batch(robot) is not None:
        raise ValueError("robot: measure_path takes one robot, not a batch (see study)")
    n = robot.n
    q = finite_array("q_path", q_path, shape=(None, n), min_shape=(2, None), dims=f"s+1, {n}",
                     unit="rad")
    check_limits = boolean("check_limits", check_limits)
    if dt_s is not None:
        dt_s = number("dt_s", dt_s, low=0.0, low_open=True, unit="s")
    dtype = arm_dtype(robot)
    if check_limits:
        given = np.dtype(getattr(q_path, "dtype", np.float64))
        # The slack follows the coarser of the path's and the arm's precision: a float32 limit
        # is the float64 one rounded.
        coarse = max((dtype, given), key=lambda d: np.finfo(d).eps
                     if np.issubdtype(d, np.floating) else 0.0)
        joint_range("q_path", q, robot.q_min, robot.q_max, dtype=coarse)
        if dt_s is not None:
            joint_speed("q_path", q, robot.qd_max, dt_s, dtype=coarse)
    rows = jnp.asarray(q[1:], dtype)
    std = joint_errors.joint_std_along(error_model, rows)
    return monte_carlo(robot, rows, std, thresholds, **kwargs)
