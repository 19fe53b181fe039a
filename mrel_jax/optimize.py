"""Weight optimisation: the paper's sweep-argmin-fit procedure and gradient descent (section 5.2).

Everything runs through one differentiable chain,
``schedule -> planning.plan -> joint errors -> indexes -> Z``, bundled with its settings in a
`Problem` (a pytree). ``evaluate(problem, weights)`` scores one schedule; the optimisers are:

1. `paper_procedure`: sweep constant w over the feasible interval, take the per-cycle argmin of
   Z (Fig. 2-3), fit six Gaussians to w(t) (eq. 24), replay the path with the fitted w(t).
2. `gradient_descent`: the whole schedule ``w_1..w_s`` (scalar per cycle or a diagonal W per
   cycle) minimising the total Z with the constraints as penalties, stepped by any
   ``optax.GradientTransformation`` (Adam by default), through `minimize`, the optimiser loop
   every gradient-based search of the package shares.

`mrel_jax.experiment` runs them side by side on one task.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache, partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .arm import geometry
from .accuracy import joint_errors, objective
from ._numerics import norm3
from ._pytree import pytree_dataclass, static_field
from ._types import Progress
from .accuracy.indexes import Indexes, indexes
from .arm.kinematics import fk_and_jacobian
from .motion.planning import (
    PlannedPath,
    PlanSettings,
    constraint_penalty,
    path_margins,
    plan,
    plan_step,
    task_increments,
    weight_schedule,
)
from .arm.robot import Arm
from .motion.tasks import Task, check_task, desired_path



@pytree_dataclass
class Problem:
    """Everything needed to score a weight schedule. Build it with `make_problem`.

    robot, task, error_model, theta_tilde (n,) rad, reference (an `objective.Reference`) and
    settings (a `planning.PlanSettings`) are pytrees; reduction and self_reference (score each
    path on its own means and covariance, eq. 14-16 literally, instead of ``reference``) static.
    """

    robot: Arm
    task: Task
    error_model: Any
    theta_tilde: jax.Array
    reference: Any
    settings: PlanSettings = PlanSettings()
    reduction: str = static_field(default=objective.DEFAULT_REDUCTION)
    self_reference: bool = static_field(default=False)


class Evaluation(NamedTuple):
    """A scored schedule: the path, its indexes, Z per cycle (s,) and the total (scalar)."""

    path: PlannedPath
    indexes: Indexes
    z: jax.Array
    total_z: jax.Array


def _evaluate(problem: Problem, W) -> Evaluation:
    p = problem
    path = plan(p.robot, p.task, W, p.theta_tilde, p.settings)
    err = joint_errors.joint_std_along(p.error_model, path.q)
    idx = indexes(p.robot, path.q, err, p.task.dt_s, jacobian=path.jacobian,
                  damping=p.settings.damping)
    z = objective.z_per_cycle(idx.magnitudes, p.reduction,
                              None if p.self_reference else p.reference)
    return Evaluation(path, idx, z, jnp.sum(z))


@jax.jit
def evaluate_weights(problem: Problem, W) -> Evaluation:
    """`evaluate` for a full (cycles, n) weight array W, jitted: the one program every
    evaluation of a problem's schedules goes through (`evaluate` broadcasts its weights to W)."""
    return _evaluate(problem, W)


def make_problem(
    robot: Arm,
    task: Task,
    error_model=None,
    *,
    mode: str = "open",
    reduction: str = objective.DEFAULT_REDUCTION,
    h_unit: str = "rad",
    reference: str = "baseline",
    damping: float = 1e-4,
    gain: float = 1.0,
) -> Problem:
    """Bundle the settings; computes ``theta_tilde`` from the error model and, with
    ``reference="baseline"``, the scaling means and covariance from the w = 0 path (see
    `objective`). ``reference="self"`` keeps eq. 14-16's literal per-path scaling."""
    check_task(robot, task)
    if reduction not in objective.REDUCTIONS:
        raise ValueError(f"reduction: must be one of {objective.REDUCTIONS}, got {reduction!r}")
    if reference not in ("baseline", "self"):
        raise ValueError(f"reference: must be 'baseline' or 'self', got {reference!r}")
    settings = PlanSettings(mode, h_unit, gain, damping)
    em = joint_errors.paper_error_model() if error_model is None else error_model
    tt = joint_errors.theta_tilde(em, robot)
    # The baseline's magnitudes do not depend on the reference: a placeholder of the same
    # structure (and the same static fields) makes this evaluation compile the very function
    # every later evaluation reuses.
    placeholder = objective.Reference(jnp.ones(3), jnp.eye(3), jnp.ones(3), jnp.eye(3))
    prob = Problem(robot, task, em, tt, placeholder, settings, reduction)
    base = evaluate(prob, 0.0)
    ref = objective.reference_from(base.indexes.magnitudes)
    return dataclasses.replace(prob, reference=ref, self_reference=(reference == "self"))


def evaluate(problem: Problem, weights) -> Evaluation:
    """Score a schedule: scalar, (cycles,) or (cycles, n) weights (see `planning.plan_path`)."""
    W = weight_schedule(weights, problem.task.cycles, problem.robot.n)
    return evaluate_weights(problem, jnp.asarray(W, dtype=float))


def penalty(problem: Problem, path: PlannedPath, which=None):
    """`planning.constraint_penalty` of a path planned for ``problem`` (every constraint, or
    those named in ``which``)."""
    kw = {} if which is None else {"which": which}
    return constraint_penalty(problem.robot, path_margins(problem.robot, problem.task, path),
                              problem.task.tracking_tolerance_m, **kw)


# --------------------------------------------------------------------------- Gaussian fit


class GaussianFit(NamedTuple):
    """``w(t) = sum_i a_i exp(-((t - b_i) / c_i)^2)`` (eq. 24, t in seconds); rmse in w's unit."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    rmse: float

    def __call__(self, t):
        return gaussian_sum(jnp.asarray(self.a), jnp.asarray(self.b), jnp.asarray(self.c), t)


def gaussian_sum(a, b, c, t):
    """Eq. 24 evaluated at times ``t`` (any shape). Eq. 24 prints ``exp(-(x - b)/c)^2``; we read
    the square inside the exponent, the usual Gaussian."""
    t = jnp.asarray(t)
    # The (k,) coefficients are given explicit leading axes to match t[..., None]: implicit
    # rank promotion fails under jax_numpy_rank_promotion="raise" (the test suite's setting).
    lead = (1,) * t.ndim
    a, b, c = (jnp.reshape(jnp.asarray(v), lead + (-1,)) for v in (a, b, c))
    x = (t[..., None] - b) / c
    return jnp.sum(a * jnp.exp(-x * x), axis=-1)


def _design(b, c, t):
    x = (t[:, None] - b[None, :]) / c[None, :]
    return jnp.exp(-x * x)


def _solve_amplitudes(b, c, t, y):
    # Variable projection: for fixed centres and widths, the amplitudes are linear least squares.
    Phi = _design(b, c, t)
    A = Phi.T @ Phi
    ridge = 1e-10 * (jnp.trace(A) / A.shape[0] + 1e-300)
    return jnp.linalg.solve(A + ridge * jnp.eye(A.shape[0], dtype=A.dtype), Phi.T @ y)


@partial(jax.jit, static_argnames=("steps",))
def _fit_one(b0, logc0, t, y, *, steps):
    def loss(theta):
        b, logc = theta
        c = jnp.exp(logc)
        a = _solve_amplitudes(b, c, t, y)
        r = _design(b, c, t) @ a - y
        return jnp.mean(r * r)

    opt = optax.adam(optax.cosine_decay_schedule(0.05, steps, alpha=0.02))
    theta = (b0, logc0)

    def body(carry, _):
        theta, state = carry
        v, g = jax.value_and_grad(loss)(theta)
        upd, state = opt.update(g, state, theta)
        return (optax.apply_updates(theta, upd), state), v

    (theta, _), _ = jax.lax.scan(body, (theta, opt.init(theta)), None, length=steps)
    b, logc = theta
    c = jnp.exp(logc)
    return b, c, _solve_amplitudes(b, c, t, y), loss(theta)


def fit_gaussians(t, y, k: int = 6, *, restarts: int = 8, steps: int = 1500, seed: int = 0
                  ) -> GaussianFit:
    """Least-squares fit of a sum of ``k`` Gaussians to samples ``y`` at times ``t`` (eq. 24).

    Amplitudes are solved exactly for each trial of centres/widths (variable projection);
    centres and log-widths are fitted by Adam from ``restarts`` starting points (evenly spread
    centres plus jitter), the best kept. Scipy-free.
    """
    t = jnp.asarray(t, dtype=float)
    y = jnp.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.shape[0] < 3 * k:
        raise ValueError(f"t, y: need two equal 1-D arrays with at least {3 * k} samples")
    span = float(t[-1] - t[0])
    rng = np.random.default_rng(seed)
    best = None
    for r in range(restarts):
        centres = np.linspace(float(t[0]), float(t[-1]), k)
        width = np.full(k, span / k)
        if r:
            centres = centres + rng.normal(0, 0.15 * span / k, k)
            width = width * np.exp(rng.normal(0, 0.4, k))
        b, c, a, mse = _fit_one(jnp.asarray(centres), jnp.log(jnp.asarray(width)), t, y, steps=steps)
        if best is None or float(mse) < best[3]:
            best = (np.asarray(a), np.asarray(b), np.asarray(c), float(mse))
    a, b, c, mse = best
    order = np.argsort(b)
    return GaussianFit(a[order], b[order], np.abs(c[order]), math.sqrt(mse))


# --------------------------------------------------------------------------- paper procedure


VARIANTS = ("offline", "causal")


@jax.jit
def _sweep(problem, ws):
    """Constant weights ws (m,): Z per cycle (m, s), max tracking error (m,), and whether each
    path meets every constraint of eq. 4-8 (m,)."""
    def one(w):
        W = jnp.full((problem.task.cycles, problem.robot.n), w)
        ev = _evaluate(problem, W)
        margins = path_margins(problem.robot, problem.task, ev.path)
        ok = jnp.all(jnp.stack([jnp.all(m >= 0) for m in margins.values()]))
        return ev.z, jnp.max(ev.path.tracking_error), ok
    return jax.vmap(one)(ws)


@jax.jit
def _causal_argmin(problem, ws):
    """At each cycle, from the state the earlier choices reached, the candidate w of ws (m,)
    with the smallest Z at the cycle's end among those that keep every constraint of eq. 4-8
    (w = 0 when none does). Returns (w* (s,), Z of every candidate (s, m), feasible (s, m))."""
    p = problem
    robot, task, st = p.robot, p.task, p.settings
    dt = task.dt_s
    desired = desired_path(robot, task)
    zero = jnp.argmin(jnp.abs(ws))

    def step(carry, inputs):
        q, e_prev, edot_prev, qd_prev = carry
        dx, p_now, R_now, p_next = inputs

        def candidate(w):
            q_next = plan_step(robot, st, p.theta_tilde, q, dx, w, p_now, R_now)[0]
            T, J = fk_and_jacobian(robot, q_next)
            # The indexes of this one cycle, as `indexes.indexes` computes them along a path.
            e = p.error_model.std(q_next)
            edot = (e - e_prev) / dt
            eddot = (edot - edot_prev) / dt
            Jv = J[:3]
            dF = (geometry.damped_pinv(J, st.damping).T @ (robot.I_r * eddot))[:3]
            mags = jnp.stack([norm3(Jv @ e), norm3(Jv @ edot), norm3(dF)])[None, :]
            z = objective.z_per_cycle(mags, p.reduction, p.reference)[0]
            qd = (q_next - q) / dt
            tau = robot.I_r * (qd - qd_prev) / dt
            ok = (jnp.all((q_next >= robot.q_min) & (q_next <= robot.q_max))
                  & jnp.all(jnp.abs(qd) <= robot.qd_max)
                  & jnp.all(jnp.abs(tau) <= robot.tau_rated)
                  & jnp.all(jnp.abs((qd - qd_prev) / dt) <= robot.qdd_max)
                  & (norm3(T[:3, 3] - p_next) <= task.tracking_tolerance_m))
            return z, ok, q_next, e, edot, qd

        z, ok, q_next, e, edot, qd = jax.vmap(candidate)(ws)
        k = jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, z, jnp.inf)), zero)
        return (q_next[k], e[k], edot[k], qd[k]), (ws[k], z, ok)

    e0 = p.error_model.std(task.q0)
    init = (task.q0, e0, jnp.zeros_like(e0), jnp.zeros_like(e0))
    inputs = (task_increments(desired), desired.position[:-1], desired.rotation[:-1],
              desired.position[1:])
    _, (w_star, z, ok) = jax.lax.scan(step, init, inputs)
    return w_star, z, ok


class PaperProcedureResult(NamedTuple):
    """The paper's procedure (section 5.2) in one of its readings.

    variant: ``"offline"`` (the whole path planned for each constant w, the per-cycle argmin of
      Z among the paths that meet every constraint; as printed) or ``"causal"`` (at each cycle
      the w of smallest Z from the state the earlier choices reached, rejecting candidates that
      break a constraint).
    ws (m,) the candidate constants; z_grid (m, s) Z per cycle per w (offline: of each constant
    path, Fig. 2; causal: of each candidate at each cycle); max_tracking (m,) and feasible (m,)
    of each constant path (every constraint of eq. 4-8); w_star (s,) the per-cycle choice
    (Fig. 3); raw: the `Evaluation` of w_star replayed as it is; fit (eq. 24) and schedule (s,)
    the fitted w(t); evaluation of that replay; evaluations: path evaluations used.
    """

    variant: str
    ws: np.ndarray
    z_grid: np.ndarray
    max_tracking: np.ndarray
    feasible: np.ndarray
    w_star: np.ndarray
    raw: Evaluation
    fit: GaussianFit
    schedule: np.ndarray
    evaluation: Evaluation
    evaluations: int


def cycle_times(task: Task) -> np.ndarray:
    """(s,) seconds: the time at the end of each cycle, where its Z is measured (row k + 1)."""
    return (np.arange(task.cycles) + 1.0) * task.dt_s


class Sweep(NamedTuple):
    """Constant weights over an interval, each planned as a whole path (Fig. 2): ws (m,) the
    constants (``n_sweep`` evenly spaced and 0); z_grid (m, s) Z per cycle of each constant
    path; max_tracking (m,) m; feasible (m,) whether the path meets every constraint of
    eq. 4-8."""

    ws: np.ndarray
    z_grid: np.ndarray
    max_tracking: np.ndarray
    feasible: np.ndarray


def _sweep_weights(interval, n_sweep) -> np.ndarray:
    lo, hi = float(interval[0]), float(interval[1])
    if not (lo <= 0.0 <= hi) or not n_sweep >= 3:
        raise ValueError(f"interval: must contain 0 and n_sweep >= 3, got {interval}, {n_sweep}")
    return np.unique(np.concatenate([np.linspace(lo, hi, n_sweep), [0.0]]))


def constant_sweep(problem: Problem, interval: tuple[float, float], n_sweep: int = 41) -> Sweep:
    """The `Sweep` of ``n_sweep`` constants over ``interval`` (and 0): the planning every
    reading of the paper's procedure starts from (`paper_procedure` takes it as ``sweep=``)."""
    ws = _sweep_weights(interval, n_sweep)
    # n_sweep or n_sweep + 1 constants (0 may be on the grid already): padded to n_sweep + 1
    # with the last one, so that every interval shares one compiled sweep.
    padded = np.concatenate([ws, np.full(n_sweep + 1 - len(ws), ws[-1])])
    return Sweep(ws, *(np.asarray(x)[:len(ws)] for x in _sweep(problem, jnp.asarray(padded))))


def paper_procedure(problem: Problem, interval: tuple[float, float], *, variant: str = "offline",
                    n_sweep: int = 41, gaussians: int = 6,
                    sweep: Sweep | None = None) -> PaperProcedureResult:
    """The paper's procedure over the constant-w interval ``(low, high)`` (section 5.2): the
    per-cycle argmin of Z over ``n_sweep`` constants in the interval (and 0), in the reading
    ``variant`` (see `PaperProcedureResult`), fitted by ``gaussians`` Gaussians (eq. 24) and
    replayed. docs/paper_reading.md §8 explains why the offline replay is not the path scored.
    sweep: the `constant_sweep` of the same problem, interval and n_sweep when it is already
    planned (every reading starts from it); None plans it here.
    """
    ws = _sweep_weights(interval, n_sweep)
    if variant not in VARIANTS:
        raise ValueError(f"variant: must be one of {VARIANTS}, got {variant!r}")
    if variant == "causal" and problem.self_reference:
        raise ValueError("variant: the causal argmin scores each cycle on the baseline's "
                         "reference; it needs reference='baseline'")
    if sweep is None:
        sweep = constant_sweep(problem, interval, n_sweep)
    elif not np.array_equal(np.asarray(sweep.ws), ws):
        raise ValueError(f"sweep: its weights are not the {n_sweep} constants over {interval} "
                         f"and 0")
    z_grid, max_tr, feasible = (np.asarray(x) for x in sweep[1:])
    evaluations = len(ws)
    if variant == "offline":
        masked = np.where(feasible[:, None], z_grid, np.inf)
        w_star = ws[np.argmin(masked, axis=0)] if feasible.any() else np.zeros(z_grid.shape[1])
    else:
        w_star, z_causal, _ = (np.asarray(x) for x in _causal_argmin(problem, jnp.asarray(ws)))
        z_grid = z_causal.T
        evaluations += 1  # one planned path, every candidate stepped once per cycle
    raw = evaluate(problem, w_star)
    t = cycle_times(problem.task)
    fit = fit_gaussians(t, w_star, gaussians)
    schedule = np.asarray(fit(t))
    ev = evaluate(problem, schedule)
    return PaperProcedureResult(variant, ws, z_grid, max_tr, feasible, w_star, raw, fit,
                                schedule, ev, evaluations + 2)


# --------------------------------------------------------------------------- gradient descent


class GradientResult(NamedTuple):
    """schedule (s,) or (s, n); evaluation of it; history: per step ``total_z``, ``penalty``,
    ``loss``, ``step_size`` (max |change of w|); steps taken; converged (the stopping rule fired,
    not the step limit); feasible (the returned schedule has zero penalty); evaluations:
    value-and-gradient evaluations used."""

    schedule: np.ndarray
    evaluation: Evaluation
    history: dict
    steps: int
    converged: bool
    feasible: bool
    evaluations: int


def _penalised(problem: Problem, W, z_scale, penalty_weight, which):
    ev = _evaluate(problem, W)
    pen = penalty(problem, ev.path, which)
    return ev.total_z / z_scale + penalty_weight * pen, (ev.total_z, pen)


@partial(jax.jit, static_argnames=("which", "per_joint"))
def loss_and_grad(problem, u, scale, z_scale, penalty_weight, *, which, per_joint):
    """``((loss, (total_z, penalty)), d loss / d u)``: the penalised objective that
    `gradient_descent` steps on, ``total_z(w) / z_scale + penalty_weight * penalty(w, which)``
    at ``w = u * scale`` ((cycles,) for one weight per cycle, (cycles, n) with ``per_joint``),
    and its gradient with respect to ``u`` through the whole planned path. Jitted; ``which``
    names the constraints penalised."""
    def f(u):
        w = u * scale
        W = w if per_joint else jnp.broadcast_to(w[:, None], (w.shape[0], problem.robot.n))
        return _penalised(problem, W, z_scale, penalty_weight, which)
    return jax.value_and_grad(f, has_aux=True)(u)


def gradient_descent(
    problem: Problem,
    init=0.0,
    *,
    per_joint: bool = False,
    optimizer: optax.GradientTransformation | None = None,
    max_steps: int = 200,
    tol: float = 1e-4,
    patience: int = 40,
    penalty_weight: float = 100.0,
    constraints: tuple = ("tracking", "angle", "velocity", "torque"),
    scale: float | None = None,
    interval: tuple[float, float] | None = None,
    progress: Progress | None = None,
) -> GradientResult:
    """Minimise the total Z over the whole schedule by gradient descent through the path.

    init: starting schedule (scalar, (s,), or (s, n) with ``per_joint``).
    per_joint: optimise a diagonal W per cycle, (s, n), instead of one w per cycle, (s,).
    optimizer: any optax transformation, on the scaled parameters ``u = w / scale``; default
      `default_optimizer` (Adam, cosine-decayed). Transformations that take extra arguments (``optax.lbfgs``) get
      ``value``, ``grad`` and ``value_fn``.
    tol, patience: stop when the best loss has improved by less than ``tol`` (relative) over
      the last ``patience`` steps.
    penalty_weight: weight of `planning.constraint_penalty` against Z / Z(init).
    scale: parameter scale (w units). Default: ``Z(init) / (sqrt(m) |dZ/dw|)`` for m
      parameters: Adam's first step (0.05 in every scaled parameter at its default rate) then
      changes Z by at most 5 % to first order (Cauchy-Schwarz). Z is stiff in w (a schedule that
      jumps between cycles makes the velocity and force indexes jump), so a scale taken from
      the feasible interval's width overshoots by orders of magnitude. With ``interval`` (the
      constant-w feasible interval) the default is capped by `cap_scale`.
    Returns the best feasible iterate (the last one if none is feasible).
    """
    s, n = problem.task.cycles, problem.robot.n
    w0 = np.asarray(init, dtype=float)
    if per_joint:
        w0 = np.asarray(weight_schedule(w0, s, n))
    else:
        w0 = np.broadcast_to(w0, (s,)).copy() if w0.ndim == 0 else w0
        if w0.shape != (s,):
            raise ValueError(f"init: must be a scalar or shape ({s},), got {w0.shape}")
    if not np.all(np.isfinite(w0)):
        raise ValueError("init: must be finite")
    if max_steps < 1:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")
    opt = default_optimizer(max_steps) if optimizer is None else optimizer
    which = tuple(constraints)
    z_scale = float(evaluate(problem, w0).total_z)
    if scale is None:
        # Same argument types as the loop's calls, so this compiles the function only once.
        (_, (z0, _)), g0 = loss_and_grad(problem, jnp.asarray(w0), jnp.asarray(1.0),
                                          jnp.asarray(z_scale), jnp.asarray(0.0),
                                          which=which, per_joint=per_joint)
        gnorm = float(jnp.linalg.norm(g0)) * z_scale  # |dZ/dw|, Z units
        scale = float(z0) / (math.sqrt(g0.size) * gnorm) if gnorm > 0 else 1.0
        scale = cap_scale(scale, interval)
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale: must be finite and > 0, got {scale!r}")
    args = (jnp.asarray(scale), jnp.asarray(z_scale), jnp.asarray(float(penalty_weight)))

    out = minimize(
        lambda u: loss_and_grad(problem, u, *args, which=which, per_joint=per_joint),
        jnp.asarray(w0 / scale), optimizer=opt, max_steps=max_steps, tol=tol,
        patience=patience, scale=scale, history_names=("total_z", "penalty"),
        progress=progress)
    schedule = np.asarray(out.params) * scale
    ev = evaluate(problem, schedule)
    return GradientResult(schedule, ev, out.history, out.steps, out.converged, out.feasible,
                          out.steps)


def cap_scale(scale: float, interval: tuple[float, float] | None, fraction: float = 0.02,
              first_step: float = 0.05) -> float:
    """Cap a parameter scale so Adam's first step (``first_step`` per scaled parameter) moves w
    by at most ``fraction`` of the feasible interval's narrower side: an objective that is flat
    next to a constraint (reliability, near the tracking limit) otherwise steps far outside."""
    if interval is None:
        return scale
    side = min(abs(float(interval[0])), abs(float(interval[1])))
    if side > 0:
        scale = min(scale, fraction * side / first_step)
    return scale


@lru_cache(maxsize=64)
def default_optimizer(max_steps: int) -> optax.GradientTransformation:
    """Adam at 0.05 per scaled parameter, cosine-decayed to 5 % of that over ``max_steps``: on
    the stiff Z(w) a constant rate stalls in oscillation (docs/performance.md §3 has the paper
    task's figures). The same object for the same ``max_steps``, so `minimize` reuses its
    compiled update."""
    return optax.adam(optax.cosine_decay_schedule(0.05, max(int(max_steps), 1), alpha=0.05))


@lru_cache(maxsize=64)
def _jitted_update(opt: optax.GradientTransformation):
    """``update(g, state, u, value)`` for ``opt``, jitted once per optimizer object: a jit made
    inside `minimize` is a new function on every call and compiles again. Extra-args
    transformations also get ``value`` and ``grad``; the others ignore ``value``."""
    if isinstance(opt, optax.GradientTransformationExtraArgs):
        return jax.jit(lambda g, state, u, value: opt.update(g, state, u, value=value, grad=g))
    return jax.jit(lambda g, state, u, value: opt.update(g, state, u))


def _calls_value_fn(opt: optax.GradientTransformationExtraArgs, u, state) -> bool:
    """Whether ``opt.update`` calls its ``value_fn`` (a line search, as optax.lbfgs's): found by
    tracing one update abstractly (nothing is compiled or run)."""
    called = []

    def probe(v):
        called.append(True)
        return sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(v)) * 0.0

    jax.eval_shape(lambda g, state, u: opt.update(g, state, u, value=jnp.zeros(()), grad=g,
                                                  value_fn=probe), u, state, u)
    return bool(called)


class MinimizeResult(NamedTuple):
    """params: the best feasible iterate (the last if none was feasible); history: per step
    the two aux values named by ``history_names``, ``loss`` and ``step_size`` (max |change|
    of the parameters times ``scale``)."""

    params: jax.Array
    history: dict
    steps: int
    converged: bool
    feasible: bool


def minimize(loss_and_grad, u0, *, optimizer=None, max_steps: int = 200, tol: float = 1e-4,
             patience: int = 15, scale: float = 1.0, history_names=("value", "penalty"),
             maximize: bool = False, progress: Progress | None = None) -> MinimizeResult:
    """The optimiser loop shared by every gradient-based search in the project.

    ``loss_and_grad(u) -> ((loss, (value, penalty)), grad)``. An iterate is feasible when its
    penalty is 0; the best feasible one is kept by ``value`` (lowest, or highest with
    ``maximize``). Stops when the best loss has improved by less than ``tol`` (relative)
    over the last ``patience`` steps, or after ``max_steps``. ``optimizer``: any optax
    transformation (default `default_optimizer`); those taking extra arguments
    (``optax.lbfgs``) get ``value``, ``grad`` and ``value_fn``.
    """
    opt = default_optimizer(max_steps) if optimizer is None else optimizer
    u = jax.tree_util.tree_map(jnp.asarray, u0)  # an array or any pytree of arrays
    # Strip weak types from the initial state (lbfgs's line-search info starts as Python
    # scalars): the state after one update is strongly typed, so the jitted update would
    # otherwise compile twice.
    state = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype),
                                   opt.init(u))
    # optax.chain makes every chain an extra-args transformation (Adam included), but only a
    # line search calls value_fn; every other optimizer's update is one cached program.
    if isinstance(opt, optax.GradientTransformationExtraArgs) and _calls_value_fn(opt, u, state):
        # Line searches (optax.lbfgs's zoom) call jax.value_and_grad(value_fn). Built as
        # ``loss_and_grad(v)[0][0]`` it would differentiate a value-and-grad: reverse over
        # reverse through the whole path, which exhausts memory even on a 40-cycle task. Here
        # value_fn is first order: a custom_jvp whose tangent uses the gradient loss_and_grad
        # already returns. The update is jitted once per call (it inlines the line search's
        # loss_and_grad, so it compiles the path's gradient again); a host callback into the
        # compiled loss_and_grad would avoid that compile but runs JAX inside a callback,
        # which can deadlock (GPU, CPU async dispatch).
        @jax.custom_jvp
        def value_fn(v):
            return loss_and_grad(v)[0][0]

        @value_fn.defjvp
        def _value_fn_jvp(primals, tangents):
            (v,), (dv,) = primals, tangents
            (loss_v, _), g = loss_and_grad(v)
            dots = jax.tree_util.tree_map(lambda a, b: jnp.sum(a * b), g, dv)
            return loss_v, sum(jax.tree_util.tree_leaves(dots))

        update = jax.jit(lambda g, state, u, value: opt.update(
            g, state, u, value=value, grad=g, value_fn=value_fn))
    else:
        update = _jitted_update(opt)
    name_v, name_p = history_names
    hist = {name_v: [], name_p: [], "loss": [], "step_size": []}
    sign = -1.0 if maximize else 1.0
    best_value, best_u = math.inf, None
    best_loss: list[float] = []
    converged = False
    steps = 0
    for steps in range(1, max_steps + 1):
        (loss, (value, pen)), g = loss_and_grad(u)
        loss, value, pen = float(loss), float(value), float(pen)
        if not math.isfinite(loss):
            raise FloatingPointError(f"minimize: non-finite loss at step {steps}")
        if pen == 0.0 and sign * value < best_value:
            best_value, best_u = sign * value, u
        upd, state = update(g, state, u, jnp.asarray(loss))
        u_new = optax.apply_updates(u, upd)
        hist[name_v].append(value)
        hist[name_p].append(pen)
        hist["loss"].append(loss)
        moves = jax.tree_util.tree_map(lambda a, b: jnp.max(jnp.abs(a - b)), u_new, u)
        hist["step_size"].append(max(float(m) for m in jax.tree_util.tree_leaves(moves)) * scale)
        u = u_new
        best_loss.append(min(loss, best_loss[-1]) if best_loss else loss)
        if progress is not None:
            progress(steps, max_steps, f"{name_v} {value:.6g}")
        if steps > patience and best_loss[-patience - 1] - best_loss[-1] < tol * abs(best_loss[-1]):
            converged = True
            break
    feasible = best_u is not None
    return MinimizeResult(best_u if feasible else u, {k: np.asarray(v) for k, v in hist.items()},
                          steps, converged, feasible)
