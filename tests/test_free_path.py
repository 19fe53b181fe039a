"""Point-to-point tasks with a free joint path (issue 8): the smooth path family, its least-squares
fit, the Newton polish onto the target, and the optimiser of the path for reliability.

Expectations come from the path family's closed form at the ends, exact recovery of parameters in
its span, the target pose from roboticstoolbox, limits checked in numpy from the returned q (the
robot's q_min / q_max / qd_max / tau_rated with I_r * qdd computed here), and plain Monte Carlo
(`reliability.monte_carlo`) on another key. The task is short (30 cycles, 3 s at 0.1 s, closed
loop) and the optimisation runs once per module.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import roboticstoolbox as rtb

from _oracles import np_rpy_xyz
from mrel_jax import free_path as fp
from mrel_jax import optimize, robots, tasks
from mrel_jax import reliability as rel
from _oracles import NEARBY_DEG  # noqa: E402

FRESH_RUNS = 4000
_DEG = math.pi / 180.0


def short_task(robot, duration_s=3.0, accel_time_s=0.75, dt_s=0.1):
    q0 = np.asarray(tasks.paper_task().q0)
    return tasks.task_to_configuration(robot, q0, q0 + np.radians(NEARBY_DEG),
                                       duration_s=duration_s, accel_time_s=accel_time_s, dt_s=dt_s)


def np_eq23_std(q):
    """Eq. 23 by hand: std_deg = 0.03 / 270^2 theta_deg^2 + 0.005, in radians."""
    q_deg = np.degrees(np.asarray(q))
    return np.radians(0.03 / 270.0**2 * q_deg**2 + 0.005)


def rtb_arm(robot):
    return rtb.DHRobot([rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                        for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)])


def random_params(rng, n, K, scale=0.1):
    return fp.FreePath(jnp.asarray(rng.normal(0, scale, n)), jnp.asarray(rng.normal(0, scale, (K, n))))


# --------------------------------------------------------------------------- the path family


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_path_starts_and_ends_at_rest(seed):
    robot = robots.paper_arm()
    rng = np.random.default_rng(seed)
    K = 6
    p = random_params(rng, robot.n, K)
    lead = []
    for dt in (0.1, 0.05):
        task = short_task(robot, dt_s=dt)
        q = np.asarray(fp.joint_path(task, p))
        assert q.shape == (task.cycles + 1, robot.n)
        np.testing.assert_allclose(q[0], np.asarray(task.q0), rtol=0, atol=1e-15)
        np.testing.assert_allclose(q[-1], np.asarray(task.q0) + np.asarray(p.dq), rtol=0,
                                   atol=1e-14)
        # The trapezoid starts and ends with sigma = 1/2 a t^2, a = 1 / (t_a (T - t_a)), so the
        # first and last cycle move by O(dt^2) (zero velocity at both ends to first order):
        #   q_1 - q_0 ~= eps (dq + pi sum_j j c_j),  q_s - q_{s-1} ~= eps (dq + pi sum_j (-1)^j j c_j)
        # with eps = dt^2 / (2 t_a (T - t_a)) (sin(j pi eps) ~= j pi eps; sin(j pi) = 0).
        eps = dt**2 / (2 * task.accel_time_s * (task.duration_s - task.accel_time_s))
        j = np.arange(1, K + 1)[:, None]
        c = np.asarray(p.c)
        first = eps * (np.asarray(p.dq) + math.pi * np.sum(j * c, axis=0))
        last = eps * (np.asarray(p.dq) + math.pi * np.sum((-1.0) ** j * j * c, axis=0))
        tol = (math.pi * K * eps) ** 2  # the next term of sin(j pi eps), relative
        np.testing.assert_allclose(q[1] - q[0], first, rtol=tol, atol=1e-15)
        np.testing.assert_allclose(q[-1] - q[-2], last, rtol=tol, atol=1e-15)
        lead.append(np.max(np.abs(q[1] - q[0])) / dt)  # first-difference speed, rad/s
    # Halving dt halves the end speed: it is O(dt), not O(1).
    assert lead[1] == pytest.approx(lead[0] / 2, rel=0.01)


def test_fit_params_recovers_params_in_the_span():
    robot = robots.paper_arm()
    task = short_task(robot)
    rng = np.random.default_rng(7)
    p = random_params(rng, robot.n, 4)
    q = fp.joint_path(task, p)
    fit = fp.fit_params(task, q, 4)
    np.testing.assert_allclose(np.asarray(fit.dq), np.asarray(p.dq), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(fit.c), np.asarray(p.c), rtol=0, atol=1e-12)
    # A larger basis finds the extra coefficients to be zero.
    fit6 = fp.fit_params(task, q, 6)
    np.testing.assert_allclose(np.asarray(fit6.c[:4]), np.asarray(p.c), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(fit6.c[4:]), 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(fp.joint_path(task, fit6)), np.asarray(q), rtol=0,
                               atol=1e-12)


def test_polish_end_reaches_the_target():
    robot = robots.paper_arm()
    task = short_task(robot)
    model = rtb_arm(robot)
    R_target = np_rpy_xyz(*np.asarray(task.target_angles))
    q_goal = np.asarray(task.q0) + np.radians([5.0, -4.0, 6.0, -5.0, 4.0, 3.0, 2.0])
    rng = np.random.default_rng(3)
    for _ in range(2):
        start = q_goal + rng.normal(0, 0.02, robot.n)
        q_end = np.asarray(fp.polish_end(robot, task, jnp.asarray(start)))
        T = model.fkine(q_end).A
        e_p = np.linalg.norm(T[:3, 3] - np.asarray(task.target_position))
        e_r = np.linalg.norm(R_target @ T[:3, :3].T - np.eye(3)) / math.sqrt(2)  # ~ the angle
        assert e_p < 1e-9 and e_r < 1e-9, (e_p, e_r)
        ep_lib, er_lib = (float(x) for x in fp.target_error(robot, task, jnp.asarray(q_end)))
        assert ep_lib < 1e-9 and er_lib < 1e-9
        # Minimum-norm corrections: the polish moves about as far as the start is off, no more.
        assert np.linalg.norm(q_end - start) < 2 * np.linalg.norm(start - q_goal)


# --------------------------------------------------------------------------- the optimiser


@pytest.fixture(scope="module")
def p2p():
    robot = robots.paper_arm()
    task = short_task(robot)
    problem = optimize.make_problem(robot, task, mode="closed")
    qb = np.asarray(optimize.evaluate(problem, 0.0).path.q)
    mc = rel.monte_carlo(robot, qb[1:], np_eq23_std(qb[1:]), [0.01], runs=FRESH_RUNS,
                         key=jax.random.key(5))
    threshold = float(np.median(np.asarray(mc.max_error)))  # the baseline's median max error
    res = fp.optimize_point_to_point(problem, threshold, runs=200, fresh_runs=FRESH_RUNS,
                                     max_steps=40, seed=0)
    return problem, threshold, res


def test_point_to_point_reaches_the_target(p2p):
    problem, _, res = p2p
    robot, task = problem.robot, problem.task
    q = res.q
    assert q.shape == (task.cycles + 1, robot.n)
    np.testing.assert_allclose(q[0], np.asarray(task.q0), rtol=0, atol=1e-15)
    T = rtb_arm(robot).fkine(q[-1]).A
    e_p = np.linalg.norm(T[:3, 3] - np.asarray(task.target_position))
    R_target = np_rpy_xyz(*np.asarray(task.target_angles))
    e_r = np.linalg.norm(R_target @ T[:3, :3].T - np.eye(3)) / math.sqrt(2)
    assert e_p < 1e-6 and e_r < 1e-6, (e_p, e_r)
    assert res.target_error_m < 1e-6 and res.target_error_rad < 1e-6
    # The path is the family's member for the returned parameters.
    np.testing.assert_allclose(np.asarray(fp.joint_path(task, res.params)), q, rtol=0, atol=1e-12)


def test_point_to_point_respects_every_limit(p2p):
    problem, _, res = p2p
    robot, task = problem.robot, problem.task
    q, dt = res.q, task.dt_s
    q_min, q_max = np.asarray(robot.q_min), np.asarray(robot.q_max)
    qd_max, tau_rated, I_r = (np.asarray(robot.qd_max), np.asarray(robot.tau_rated),
                              np.asarray(robot.I_r))
    assert np.all(q >= q_min) and np.all(q <= q_max)
    qd = np.diff(q, axis=0) / dt
    assert np.all(np.abs(qd) <= qd_max), np.max(np.abs(qd) / qd_max)
    # From rest, through the path, and stopping after the last cycle.
    qd_full = np.concatenate([np.zeros((1, robot.n)), qd, np.zeros((1, robot.n))])
    tau = I_r * np.diff(qd_full, axis=0) / dt
    assert np.all(np.abs(tau) <= tau_rated), np.max(np.abs(tau) / tau_rated)
    assert res.violations == []


def test_point_to_point_fresh_reliability_is_re_measured(p2p):
    problem, thr, res = p2p
    again = rel.monte_carlo(problem.robot, res.q[1:], np_eq23_std(res.q[1:]), [thr],
                            runs=FRESH_RUNS, key=jax.random.key(77))
    f, b = res.fresh, res.baseline_fresh
    d = ((np.asarray(f.max_error) < thr).astype(float)
         - (np.asarray(b.max_error) < thr).astype(float))
    gain, se = float(d.mean()), float(d.std()) / math.sqrt(d.size)
    h = res.history
    msg = (f"training {h['reliability'][0]:.4f} -> {h['reliability'][h['penalty'] == 0].max():.4f}"
           f" in {res.steps} steps; fresh {float(f.reliability[0]):.4f} "
           f"[{float(f.ci_low[0]):.4f}, {float(f.ci_high[0]):.4f}], baseline on the same draws "
           f"{float(b.reliability[0]):.4f} (paired gain {gain:+.4f} +- {se:.4f}); re-measured "
           f"{float(again.reliability[0]):.4f} [{float(again.ci_low[0]):.4f}, "
           f"{float(again.ci_high[0]):.4f}] at {thr * 1e3:.3f} mm")
    assert f.runs == FRESH_RUNS and f.thresholds[0] == pytest.approx(thr), msg
    assert float(f.ci_low[0]) <= float(again.ci_high[0]), msg
    assert float(again.ci_low[0]) <= float(f.ci_high[0]), msg
    # Not worse than the tracking baseline on common draws, beyond noise.
    assert gain > -3 * se, msg
    # The baseline is the closed-loop w = 0 plan.
    np.testing.assert_allclose(res.baseline_q, np.asarray(optimize.evaluate(problem, 0.0).path.q),
                               rtol=0, atol=1e-12)
    print(msg)


def test_point_to_point_optimises_its_objective(p2p):
    # The loss must go down from the start (the tracking baseline's fit), not only the reported
    # best iterate: with the target pose as a penalty only, the first Adam step moved the end by
    # centimetres, the loss rose from 0.7 to 1e5 and the stopping rule fired on the start.
    _, _, res = p2p
    h = res.history
    assert np.all(np.isfinite(h["loss"]))
    assert h["loss"][1:].min() < h["loss"][0] - 0.01, h["loss"]
    feasible = h["penalty"] == 0
    assert h["reliability"][feasible].max() > h["reliability"][0] + 0.01, h["reliability"]


@pytest.mark.parametrize("kwargs, field", [
    (dict(threshold_m=0.0), "threshold_m"),
    (dict(basis=0), "basis"),
    (dict(runs=0), "runs"),
])
def test_point_to_point_bad_inputs_raise(p2p, kwargs, field):
    problem, thr, _ = p2p
    kw = dict(threshold_m=thr, max_steps=1)
    kw.update(kwargs)
    with pytest.raises(ValueError, match=field):
        fp.optimize_point_to_point(problem, kw.pop("threshold_m"), **kw)
