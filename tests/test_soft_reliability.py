"""Reliability as a differentiable objective (`beyond.soft_reliability`): the smoothed Monte
Carlo estimate on common draws, the exact Gaussian reliability (white errors, linearised), the
per-cycle covariance, and the optimiser of the weight schedule for reliability.

Expectations come from central finite differences on the same draws, the plain Monte Carlo
estimate (`reliability.monte_carlo`, independent keys), closed forms on a planar arm (where the
probability has a closed form), and Jacobians from roboticstoolbox. The paper-arm task is
short (30 cycles, 3 s at 0.1 s) and its expensive compilations are module-scoped.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import roboticstoolbox as rtb

from mrel_jax.accuracy import joint_errors as errors
from mrel_jax import optimize
from mrel_jax.motion import planning, tasks
from mrel_jax.arm import robots
from mrel_jax import reliability as rel
from mrel_jax.beyond import soft_reliability as sr
from mrel_jax.reliability import gaussian_ball
from mrel_jax.arm.robot import DHRobot
from _oracles import NEARBY_DEG  # noqa: E402

TRAIN_RUNS = 200
FRESH_RUNS = 4000


# --------------------------------------------------------------------------- fixtures


def short_task(robot):
    """30 cycles (3 s, 0.1 s) from the paper's start to the arm's own pose a few degrees away."""
    q0 = np.asarray(tasks.paper_task().q0)
    task = tasks.task_to_configuration(robot, q0, q0 + np.radians(NEARBY_DEG),
                                       duration_s=3.0, accel_time_s=0.75, dt_s=0.1)
    assert task.cycles == 30
    return task


@pytest.fixture(scope="module")
def short():
    robot = robots.paper_arm()
    problem = optimize.make_problem(robot, short_task(robot))
    iv = planning.feasible_interval(robot, problem.task, problem.settings,
                                    theta_tilde=problem.theta_tilde, constraints=("tracking",))
    return problem, (iv.low, iv.high)


@pytest.fixture(scope="module")
def baseline(short):
    """The w = 0 path's rows 1..s, their eq. 23 std, and a threshold at its median max error."""
    problem, _ = short
    q = optimize.evaluate(problem, 0.0).path.q[1:]
    std = errors.joint_std_along(problem.error_model, q)
    mc = rel.monte_carlo(problem.robot, q, std, [0.01], runs=FRESH_RUNS, key=jax.random.key(101))
    threshold = float(np.median(np.asarray(mc.max_error)))
    return q, std, threshold


@pytest.fixture(scope="module")
def draws(short):
    problem, _ = short
    return rel.standard_normal_draws(jax.random.key(11), TRAIN_RUNS, problem.task.cycles,
                                     problem.robot.n)


def _cp_overlap(a, b, i=0):
    """Whether two MonteCarloResults' intervals at threshold index i overlap."""
    return (float(a.ci_low[i]) <= float(b.ci_high[i])) and (float(b.ci_low[i]) <= float(a.ci_high[i]))


def _directions(rng, shape, k=3):
    return [rng.normal(size=shape) for _ in range(k)]


# --------------------------------------------------------------------------- smoothed estimate


def test_smoothed_gradient_matches_central_differences(short, baseline, draws):
    problem, _ = short
    q, std, thr = baseline
    width = 0.2 * thr  # smooth at finite-difference scale
    # One compiled value-and-grad; finite differences use its values (one compile, not two).
    vg = jax.jit(jax.value_and_grad(
        lambda q, s: sr.smoothed_reliability(problem.robot, q, s, draws, thr, width_m=width),
        argnums=(0, 1)))

    def f(q, s):
        return vg(q, s)[0]

    v, (gq, gs) = vg(q, std)
    m = np.asarray(rel.max_position_error(problem.robot, q, std, draws))
    assert float(v) == pytest.approx(float(np.mean(1 / (1 + np.exp(-(thr - m) / width)))),
                                     rel=1e-10)
    assert 0.2 < float(v) < 0.8  # the threshold is near the median: a live gradient
    rng = np.random.default_rng(0)
    h = 1e-6
    for d in _directions(rng, q.shape):
        fd = (float(f(q + h * d, std)) - float(f(q - h * d, std))) / (2 * h)  # rad
        an = float(jnp.sum(gq * d))
        assert an == pytest.approx(fd, rel=1e-5, abs=1e-8), ("q_path", an, fd)
    for d in _directions(rng, q.shape):
        # Relative change of every std: s * (1 +- h d).
        fd = (float(f(q, std * (1 + h * d))) - float(f(q, std * (1 - h * d)))) / (2 * h)
        an = float(jnp.sum(gs * std * d))
        assert an == pytest.approx(fd, rel=1e-5, abs=1e-8), ("joint_std", an, fd)


@pytest.mark.parametrize("estimate", ["smoothed", "gaussian"])
def test_schedule_reliability_gradient_matches_central_differences(short, baseline, draws,
                                                                   estimate):
    # d R / d w through the planned path. The compiled value-and-grad is the optimiser's own
    # (`_rel_loss_and_grad`, loss -log schedule_reliability + 0 x penalty here), called with
    # the argument types `optimize_schedule_reliability` uses, so the path's gradient compiles
    # once for this test and the optimiser fixtures (a separate jax.grad of
    # schedule_reliability costs another ~20 s of compile per estimate on this machine).
    problem, _ = short
    _, _, thr = baseline
    s = problem.task.cycles
    width = 0.2 * thr

    def loss_grad(w):
        # Keywords as the optimiser passes them: jit's cache key includes how arguments are
        # passed, so positional ones would compile a second copy.
        (loss, (R, _)), g = sr._rel_loss_and_grad(
            problem, jnp.asarray(w), jnp.asarray(1.0), threshold_m=jnp.asarray(float(thr)),
            width_m=jnp.asarray(width), draws=draws, penalty_weight=jnp.asarray(0.0),
            estimate=estimate, sampling="white", per_joint=False)
        return float(loss), float(R), np.asarray(g)

    w0 = -0.005 + 0.002 * np.sin(np.arange(s) / 3.0)
    loss, R, g = loss_grad(w0)
    # The loss is -log of the public estimate on the same draws.
    public = float(sr.schedule_reliability(problem, np.broadcast_to(w0[:, None], (s, 7)), thr,
                                           draws, estimate=estimate, width_m=width)[0])
    assert R == pytest.approx(public, rel=1e-12)
    assert loss == pytest.approx(-math.log(public), rel=1e-12)
    assert 0.2 < R < 0.8 and np.any(g != 0)
    rng = np.random.default_rng(1)
    h = 1e-6
    for d in _directions(rng, (s,)) + [np.ones(s)]:
        fd = (loss_grad(w0 + h * d)[0] - loss_grad(w0 - h * d)[0]) / (2 * h)
        an = float(g @ d)
        assert an == pytest.approx(fd, rel=1e-5, abs=1e-8), (estimate, an, fd)


def test_smoothed_tends_to_plain_estimate_on_same_draws(short, baseline, draws):
    problem, _ = short
    q, std, thr = baseline
    m = np.asarray(rel.max_position_error(problem.robot, q, std, draws))
    plain = float(np.mean(m < thr))
    # The library's plain estimate on the same draws is the same count.
    mc = rel.monte_carlo(problem.robot, q, std, [thr], draws=draws)
    assert float(mc.reliability[0]) == plain
    gaps = []
    for rel_width in (1e-1, 1e-2, 1e-3, 1e-5, 1e-8):
        w = rel_width * thr
        v = float(sr.smoothed_reliability(problem.robot, q, std, draws, thr, width_m=w))
        # |sigmoid(x / w) - 1[x > 0]| <= exp(-|x| / w): the gap on these draws is bounded.
        bound = float(np.mean(np.exp(-np.abs(thr - m) / w)))
        gaps.append(abs(v - plain))
        assert gaps[-1] <= bound + 1e-15, (rel_width, gaps[-1], bound)
    assert gaps[-1] < 1e-6, gaps
    assert gaps[0] > gaps[-1]


def test_smoothed_agrees_with_monte_carlo_on_fresh_draws(short, baseline):
    problem, _ = short
    q, std, thr = baseline
    s, n = problem.task.cycles, problem.robot.n
    n_a = FRESH_RUNS  # the same shape as the Monte Carlo chunks: one kernel compile
    fresh = rel.standard_normal_draws(jax.random.key(21), n_a, s, n)
    w = 0.01 * thr
    m_a = np.asarray(rel.max_position_error(problem.robot, q, std, fresh))
    sig = 1.0 / (1.0 + np.exp(-(thr - m_a) / w))
    v = float(sr.smoothed_reliability(problem.robot, q, std, fresh, thr, width_m=w))
    assert v == pytest.approx(float(np.mean(sig)), rel=1e-10)
    mc = rel.monte_carlo(problem.robot, q, std, [thr], runs=FRESH_RUNS, key=jax.random.key(22),
                         confidence=0.999)
    # E|sigmoid - indicator| <= E exp(-|l - M| / w), estimated on the independent Monte Carlo.
    bias = 2.0 * float(np.mean(np.exp(-np.abs(thr - np.asarray(mc.max_error)) / w)))
    noise = 3.3 * float(np.std(sig)) / math.sqrt(n_a)  # the smoothed estimate's own spread
    lo, hi = float(mc.ci_low[0]) - bias - noise, float(mc.ci_high[0]) + bias + noise
    assert lo <= v <= hi, (f"smoothed {v:.4f} on {n_a} fresh draws vs Monte Carlo "
                           f"{float(mc.reliability[0]):.4f} [{float(mc.ci_low[0]):.4f}, "
                           f"{float(mc.ci_high[0]):.4f}] (99.9 %), bias bound {bias:.2g}, "
                           f"noise {noise:.2g}")


# --------------------------------------------------------------------------- Gaussian estimate


# Jitted once: the planar cases below share one shape (5 cycles, 2 joints).
_gaussian = jax.jit(gaussian_ball.path_reliability)


def planar(l1=1.0, l2=0.6):
    return DHRobot(a=np.array([l1, l2]), alpha=np.zeros(2), d=np.zeros(2), offset=np.zeros(2),
                   name="planar2")


@pytest.mark.parametrize("ratio", [0.3, 1.0, 2.5])
def test_gaussian_exact_for_rank_one_covariance(ratio):
    # Only joint 1 errs: e = sigma J_1 z, |e|^2 = sigma^2 |J_1|^2 chi2_1 exactly, so
    # P(|e| < l) = erf(l / (sqrt(2) sigma |J_1|)), |J_1|^2 = l1^2 + l2^2 + 2 l1 l2 cos q2.
    l1, l2, sigma = 1.0, 0.6, 1e-3
    robot = planar(l1, l2)
    q2 = np.array([0.2, 0.9, 1.7, 2.4, 0.9])
    q = np.stack([np.linspace(-1.0, 1.0, q2.size), q2], axis=1)
    std = np.stack([np.full(q2.size, sigma), np.zeros(q2.size)], axis=1)
    col = np.sqrt(l1**2 + l2**2 + 2 * l1 * l2 * np.cos(q2))
    l = ratio * sigma * col[1]
    p = np.array([math.erf(l / (math.sqrt(2) * sigma * c)) for c in col])
    # A singular covariance is the quadrature's hardest case (gaussian_ball's docstring: 1e-7
    # relative per cycle for a rank-one S whose radius is a fraction of its std).
    got = float(_gaussian(robot, q, std, l))
    assert got == pytest.approx(float(np.prod(p)), rel=1e-7, abs=1e-300)
    # s identical cycles under white sampling: R = p^s.
    same = np.repeat(q[1:2], 5, axis=0)
    got = float(_gaussian(robot, same, np.repeat(std[1:2], 5, axis=0), l))
    assert got == pytest.approx(p[1] ** 5, rel=1e-7, abs=1e-300)


def test_gaussian_exact_for_isotropic_rank_two_covariance():
    # J_1 perpendicular to J_2 (cos q2 = -l2 / l1) and sigma_2 |J_2| = sigma_1 |J_1|: the
    # covariance is c I on the plane, |e|^2 = c chi2_2, P(|e| < l) = 1 - exp(-l^2 / (2 c)).
    l1, l2, s1 = 1.0, 0.6, 1e-3
    robot = planar(l1, l2)
    q = np.array([[0.4, math.acos(-l2 / l1)]] * 5)
    col1 = math.sqrt(l1**2 - l2**2)
    std = np.array([[s1, s1 * col1 / l2]] * 5)
    c = (s1 * col1) ** 2
    for l in (0.5e-3, 1e-3, 2e-3):
        expect = (1.0 - math.exp(-l * l / (2 * c))) ** 5
        got = float(_gaussian(robot, q, std, l))
        # Rank two with the radius below the std is the quadrature's hardest case (gaussian_ball's
        # docstring: 3e-6 relative on the exceedance at 0.5 std, 1e-4 on a 0.18 probability).
        assert got == pytest.approx(expect, rel=1e-3), l


def test_gaussian_is_exact_against_linearised_monte_carlo_on_paper_arm(short, baseline):
    # With white sampling the cycles are independent, so linearised Monte Carlo is an exact
    # (sampled) reference for the same model, and the exact per-cycle ball probability must
    # land inside its interval. (The two-moment chi-square fit used before was 0.008 above it
    # here, and about 0.1 above on the paper task, where the covariance is more anisotropic.)
    problem, _ = short
    q, std, thr = baseline
    g = float(gaussian_ball.path_reliability(problem.robot, q, std, thr))
    mc = rel.monte_carlo(problem.robot, q, std, [thr], runs=100_000, key=jax.random.key(31),
                         linearised=True)
    r = float(mc.reliability[0])
    gap = g - r
    msg = (f"Gaussian {g:.4f} vs linearised Monte Carlo {r:.4f} "
           f"[{float(mc.ci_low[0]):.4f}, {float(mc.ci_high[0]):.4f}] at {thr * 1e3:.3f} mm: "
           f"gap {gap:+.4f} ({gap / r:+.1%})")
    assert float(mc.ci_low[0]) <= g <= float(mc.ci_high[0]), msg
    print(msg)


def test_gaussian_gradient_matches_central_differences(short, baseline):
    problem, _ = short
    q, std, thr = baseline
    vg = jax.jit(jax.value_and_grad(
        lambda q, s, t: gaussian_ball.path_reliability(problem.robot, q, s, t), argnums=(0, 1, 2)))

    def f(q, s, t=thr):
        return float(vg(q, s, t)[0])

    v, (gq, gs, gt) = vg(q, std, thr)
    assert 0.2 < float(v) < 0.8
    rng = np.random.default_rng(2)
    h = 1e-6
    for d in _directions(rng, q.shape):
        fd = (f(q + h * d, std) - f(q - h * d, std)) / (2 * h)
        assert float(jnp.sum(gq * d)) == pytest.approx(fd, rel=1e-6, abs=1e-9)
    for d in _directions(rng, q.shape):
        fd = (f(q, std * (1 + h * d)) - f(q, std * (1 - h * d))) / (2 * h)
        assert float(jnp.sum(gs * std * d)) == pytest.approx(fd, rel=1e-6, abs=1e-9)
    # The threshold too (the density of the path maximum there, > 0).
    fd = (f(q, std, thr * (1 + h)) - f(q, std, thr * (1 - h))) / (2 * h * thr)
    assert float(gt) > 0 and float(gt) == pytest.approx(fd, rel=1e-6)


def test_path_covariances_matches_roboticstoolbox(short, baseline):
    problem, _ = short
    q, std, _ = baseline
    robot = problem.robot
    model = rtb.DHRobot([rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                         for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)])
    rng = np.random.default_rng(3)
    std_r = np.asarray(std) * rng.uniform(0.5, 2.0, size=std.shape)  # unequal per joint
    S = np.asarray(gaussian_ball.path_covariances(robot, q, std_r))
    assert S.shape == (q.shape[0], 3, 3)
    for k in (0, 7, 18, 29):
        Jv = model.jacob0(np.asarray(q[k]))[:3]
        expect = Jv @ np.diag(std_r[k] ** 2) @ Jv.T
        np.testing.assert_allclose(S[k], expect, rtol=1e-10, atol=1e-20)


def test_path_covariances_checks_shapes(short, baseline):
    problem, _ = short
    q, std, thr = baseline
    with pytest.raises(ValueError, match="joint_std"):
        gaussian_ball.path_covariances(problem.robot, q, std[:1])
    with pytest.raises(ValueError, match="joint_std"):
        gaussian_ball.path_reliability(problem.robot, q, std[:-1], thr)
    with pytest.raises(ValueError, match="q_path"):
        gaussian_ball.path_covariances(problem.robot, q[:, :3], std[:, :3])


# --------------------------------------------------------------------------- the optimiser


@pytest.fixture(scope="module")
def optimised(short, baseline):
    problem, interval = short
    _, _, thr = baseline
    return sr.optimize_schedule_reliability(problem, thr, runs=TRAIN_RUNS, fresh_runs=FRESH_RUNS,
                                            max_steps=30, interval=interval, seed=0)


@pytest.fixture(scope="module")
def optimised_gaussian(short, baseline):
    problem, interval = short
    _, _, thr = baseline
    return sr.optimize_schedule_reliability(problem, thr, estimate="gaussian",
                                            fresh_runs=FRESH_RUNS, max_steps=20,
                                            interval=interval, seed=0)


def _paired_gain(res_a, res_b, thr):
    """Mean and standard error of 1[a < l] - 1[b < l] over common draws."""
    d = ((np.asarray(res_a.max_error) < thr).astype(float)
         - (np.asarray(res_b.max_error) < thr).astype(float))
    return float(d.mean()), float(d.std()) / math.sqrt(d.size)


def test_optimiser_increases_training_estimate(short, baseline, optimised):
    problem, _ = short
    q, std, thr = baseline
    h = optimised.history
    # The first entry is the training estimate at w = 0: the smoothed estimate at the default
    # width (a tenth of the threshold) on the draws of seed 0.
    train = rel.standard_normal_draws(jax.random.key(0), TRAIN_RUNS, problem.task.cycles,
                                      problem.robot.n)
    r0 = float(sr.smoothed_reliability(problem.robot, q, std, train, thr, width_m=0.1 * thr))
    assert h["reliability"][0] == pytest.approx(r0, rel=1e-10)
    # The returned schedule is feasible, and its training estimate beats the start.
    assert planning.constraint_report(problem.robot, problem.task, optimised.path) == []
    q_opt = optimised.path.q[1:]
    r_opt = float(sr.smoothed_reliability(problem.robot, q_opt,
                                          errors.joint_std_along(problem.error_model, q_opt),
                                          train, thr, width_m=0.1 * thr))
    feasible = h["penalty"] == 0
    assert r_opt == pytest.approx(float(h["reliability"][feasible].max()), rel=1e-9)
    assert r_opt > r0 + 0.005, (r0, r_opt)
    assert optimised.schedule.shape == (problem.task.cycles,)


def test_optimiser_fresh_reliability_is_re_measured(short, baseline, optimised):
    problem, _ = short
    _, _, thr = baseline
    q_opt = optimised.path.q[1:]
    std = errors.joint_std_along(problem.error_model, q_opt)
    again = rel.monte_carlo(problem.robot, q_opt, std, [thr], runs=FRESH_RUNS,
                            key=jax.random.key(999))
    f, b = optimised.fresh, optimised.baseline_fresh
    gain, se = _paired_gain(f, b, thr)
    msg = (f"training {optimised.history['reliability'][0]:.4f} -> "
           f"{optimised.history['reliability'].max():.4f}; fresh {float(f.reliability[0]):.4f} "
           f"[{float(f.ci_low[0]):.4f}, {float(f.ci_high[0]):.4f}], baseline on the same draws "
           f"{float(b.reliability[0]):.4f} (paired gain {gain:+.4f} +- {se:.4f}); re-measured "
           f"{float(again.reliability[0]):.4f} [{float(again.ci_low[0]):.4f}, "
           f"{float(again.ci_high[0]):.4f}]")
    assert f.runs == FRESH_RUNS and f.thresholds[0] == pytest.approx(thr), msg
    assert _cp_overlap(f, again), msg
    # Not worse than the baseline on common draws, beyond noise.
    assert gain > -3 * se, msg
    print(msg)


def test_optimiser_gaussian_estimate(short, baseline, optimised_gaussian):
    problem, _ = short
    q, std, thr = baseline
    res = optimised_gaussian
    h = res.history
    assert h["reliability"][0] == pytest.approx(
        float(gaussian_ball.path_reliability(problem.robot, q, std, thr)), rel=1e-10)
    q_opt = res.path.q[1:]
    std_opt = errors.joint_std_along(problem.error_model, q_opt)
    g_opt = float(gaussian_ball.path_reliability(problem.robot, q_opt, std_opt, thr))
    assert planning.constraint_report(problem.robot, problem.task, res.path) == []
    assert g_opt == pytest.approx(float(h["reliability"][h["penalty"] == 0].max()), rel=1e-9)
    assert g_opt > h["reliability"][0] + 0.005, (h["reliability"][0], g_opt)
    again = rel.monte_carlo(problem.robot, q_opt, std_opt, [thr], runs=FRESH_RUNS,
                            key=jax.random.key(998))
    gain, se = _paired_gain(res.fresh, res.baseline_fresh, thr)
    msg = (f"gaussian {h['reliability'][0]:.4f} -> {g_opt:.4f}; fresh "
           f"{float(res.fresh.reliability[0]):.4f}, baseline {float(res.baseline_fresh.reliability[0]):.4f}"
           f" (paired gain {gain:+.4f} +- {se:.4f}); re-measured {float(again.reliability[0]):.4f}")
    assert _cp_overlap(res.fresh, again), msg
    assert gain > -3 * se, msg
    print(msg)


@pytest.mark.parametrize("kwargs, field", [
    (dict(threshold_m=0.0), "threshold_m"),
    (dict(threshold_m=-0.01), "threshold_m"),
    (dict(estimate="exact"), "estimate"),
    (dict(estimate="gaussian", sampling="systematic"), "sampling"),
    (dict(estimate="gaussian", sampling="random_walk"), "sampling"),
    (dict(runs=0), "runs"),
    (dict(width_m=0.0), "width_m"),
])
def test_optimiser_bad_inputs_raise(short, baseline, kwargs, field):
    problem, _ = short
    kw = dict(threshold_m=baseline[2], max_steps=1)
    kw.update(kwargs)
    thr = kw.pop("threshold_m")
    with pytest.raises(ValueError, match=field):
        sr.optimize_schedule_reliability(problem, thr, **kw)
