"""Point-to-point tasks with a free joint path (`beyond.free_path`): the sine family and its
fit, the Newton polish onto the target, the increment family and its feasible-path builder, the
bound on any free path (`free_path_bound`) and the optimiser.

Expectations come from the sine family's closed form at the ends, exact recovery of parameters in
its span, the target pose from roboticstoolbox, limits checked in numpy from the returned q (the
robot's q_min / q_max / qd_max / tau_rated / qdd_max with I_r * qdd computed here, from rest
and to rest, and the first and last cycles at rest),
the white-noise reliability as a product of per-cycle ball probabilities computed
independently (roboticstoolbox's Jacobian, eq. 23 by hand, `_oracles.np_ball_probability`),
which `gaussian_ball.path_reliability` then stands for in the other tests, brute-force
sampling of the reachable boxes for the bound, and plain Monte Carlo
(`reliability.monte_carlo`) on another key. Tasks are short (30 cycles, 3 s at 0.1 s) so that
every optimisation shares one compilation per arm; besides the paper arm, a made-up 7-joint arm
(`UNSEEN_ARM`, whose torque and acceleration limits bind) that no other test uses.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import roboticstoolbox as rtb
import scipy.stats

from _oracles import NEARBY_DEG, lowered_programs, np_ball_probability, np_rpy_xyz
from mrel_jax.beyond import free_path as fp
from mrel_jax.beyond import free_path_bound as fpb
from mrel_jax.reliability import gaussian_ball
from mrel_jax.accuracy import joint_errors
from mrel_jax import optimize
from mrel_jax.motion import planning, tasks
from mrel_jax.arm import robots
from mrel_jax import reliability as rel
from mrel_jax.arm.robot import DHRobot
from mrel_jax.reliability.gaussian_ball import path_reliability as gaussian_reliability

FRESH_RUNS = 4000
BOUND_STARTS = 16
END_STARTS = 64
_DEG = math.pi / 180.0
MODEL = joint_errors.paper_error_model()

# A made-up 7R arm (standard DH, metre-scale links, offsets so q = 0 is not singular) with its
# own limits: joints 5-7 fast and weak, so that their torque limit binds (2 a / b = 3.3 at
# dt = 0.1 s), and joints 1-2 with an acceleration limit of their own that binds (2 a / b = 3),
# so the increment family's smoothing is exercised by both.
UNSEEN_ARM = DHRobot(
    a=np.array([0.0, 0.0, 0.45, 0.40, 0.0, 0.0, 0.0]),
    alpha=np.array([90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0]) * _DEG,
    d=np.array([0.35, 0.12, 0.10, 0.10, 0.30, 0.12, 0.15]),
    offset=np.array([0.0, 90.0, 0.0, 0.0, 0.0, -90.0, 0.0]) * _DEG,
    convention="standard",
    q_min=np.full(7, -160.0 * _DEG), q_max=np.full(7, 160.0 * _DEG),
    qd_max=np.array([1.2, 1.2, 1.5, 1.5, 2.0, 2.0, 2.0]),
    tau_rated=np.array([30.0, 30.0, 20.0, 20.0, 6.0, 6.0, 6.0]),
    I_r=np.array([1.0, 1.0, 0.8, 0.8, 0.5, 0.5, 0.5]),
    qdd_max=np.array([8.0, 8.0, np.inf, np.inf, np.inf, np.inf, np.inf]),
    name="unseen_7r")


def short_task(robot, duration_s=3.0, accel_time_s=0.75, dt_s=0.1):
    q0 = np.asarray(tasks.paper_task().q0)
    return tasks.task_to_configuration(robot, q0, q0 + np.radians(NEARBY_DEG),
                                       duration_s=duration_s, accel_time_s=accel_time_s, dt_s=dt_s)


def random_task(robot, rng, start_deg=None):
    """A reachable 3 s task from a random start (inside the limits) to a random nearby pose."""
    lo, hi = np.degrees(np.asarray(robot.q_min)), np.degrees(np.asarray(robot.q_max))
    q0 = rng.uniform(0.6 * lo, 0.6 * hi) if start_deg is None else np.asarray(start_deg)
    q0 = q0 + (rng.uniform(-10.0, 10.0, robot.n) if start_deg is not None else 0.0)
    qt = q0 + rng.uniform(-15.0, 15.0, robot.n)
    return tasks.task_to_configuration(robot, np.radians(q0), np.radians(qt), duration_s=3.0,
                                       accel_time_s=0.75, dt_s=0.1)


def np_eq23_std(q):
    """Eq. 23 by hand: std_deg = 0.03 / 270^2 theta_deg^2 + 0.005, in radians."""
    q_deg = np.degrees(np.asarray(q))
    return np.radians(0.03 / 270.0**2 * q_deg**2 + 0.005)


def gauss_R(robot, q, thr):
    """The library's reference white-noise reliability of rows 1..s of q."""
    rows = jnp.asarray(q)[1:]
    return float(gaussian_reliability(robot, rows, jnp.asarray(np_eq23_std(rows)), thr))


def matched(robot, q, target=0.5):
    """The threshold at which the path q has predicted reliability ``target`` (bisection)."""
    lo, hi = 1e-7, 1.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if fpb.predicted_reliability(robot, MODEL, q, mid) < target else (lo, mid)
    return math.sqrt(lo * hi)


def rtb_arm(robot):
    return rtb.DHRobot([rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                        for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)])


def np_limit_excess(robot, q, dt):
    """Worst relative excess of each limit, by hand: angles, first-difference speeds, the
    torque I_r qdd and the acceleration qdd against qdd_max, qdd from rest at the start and to
    rest after the last cycle, and the rest itself (the speed of the first and last cycle, in
    units of the speed limit: <= 1e-12 counts as at rest)."""
    q_min, q_max = np.asarray(robot.q_min), np.asarray(robot.q_max)
    qd_max, tau, I_r = (np.asarray(robot.qd_max), np.asarray(robot.tau_rated),
                        np.asarray(robot.I_r))
    qd = np.diff(q, axis=0) / dt
    qd_full = np.concatenate([np.zeros((1, robot.n)), qd, np.zeros((1, robot.n))])
    qdd = np.diff(qd_full, axis=0) / dt
    return {"angle": max(np.max(q_min - q), np.max(q - q_max)),
            "speed": np.max(np.abs(qd) / qd_max) - 1.0,
            "torque": np.max(np.abs(I_r * qdd) / tau) - 1.0,
            "acceleration": np.max(np.abs(qdd) / np.asarray(robot.qdd_max)) - 1.0,
            "rest": np.max(np.abs(qd[[0, -1]])) - 1e-12}


def np_pose_error(robot, task, q_end):
    T = rtb_arm(robot).fkine(np.asarray(q_end)).A
    R_target = np_rpy_xyz(*np.asarray(task.target_angles))
    e_p = np.linalg.norm(T[:3, 3] - np.asarray(task.target_position))
    e_r = np.linalg.norm(R_target @ T[:3, :3].T - np.eye(3)) / math.sqrt(2)  # ~ the angle
    return e_p, e_r


def random_params(rng, n, K, scale=0.1):
    return fp.FreePath(jnp.asarray(rng.normal(0, scale, n)), jnp.asarray(rng.normal(0, scale, (K, n))))


# --------------------------------------------------------------------------- the sine family


@pytest.mark.parametrize("seed", [0, 1])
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
    q_goal = np.asarray(task.q0) + np.radians([5.0, -4.0, 6.0, -5.0, 4.0, 3.0, 2.0])
    rng = np.random.default_rng(3)
    for k in range(2):
        start = q_goal + rng.normal(0, 0.02, robot.n)
        with lowered_programs() as lowered:
            q_end = np.asarray(fp.polish_end(robot, task, jnp.asarray(start)))
        if k:  # called eagerly again: its Newton loop is not compiled again
            assert lowered() == 0
        e_p, e_r = np_pose_error(robot, task, q_end)
        assert e_p < 1e-9 and e_r < 1e-9, (e_p, e_r)
        ep_lib, er_lib = (float(x) for x in fp.target_error(robot, task, jnp.asarray(q_end)))
        assert ep_lib < 1e-9 and er_lib < 1e-9
        # Minimum-norm corrections: the polish moves about as far as the start is off, no more.
        assert np.linalg.norm(q_end - start) < 2 * np.linalg.norm(start - q_goal)


# --------------------------------------------------------------------------- building blocks


def test_predicted_reliability_is_the_product_of_independent_ball_probabilities():
    # Per cycle, S_k = J_v diag(std^2) J_v^T with roboticstoolbox's Jacobian and eq. 23 by
    # hand, and P(|e_k| < l) by conditioning (`_oracles.np_ball_probability`, itself checked on
    # the chi_3 closed form here): the product over rows 1..s is the predicted reliability, and
    # the reference the other tests of this file measure paths by.
    for t in (0.5, 2.0, 4.0):
        assert np_ball_probability(4e-6 * np.eye(3), t * 2e-3) == pytest.approx(
            scipy.stats.chi.cdf(t, 3), rel=1e-13)
    robot = robots.paper_arm()
    task = short_task(robot)
    q = np.asarray(planning.plan_path(robot, task, 0.0, mode="closed").q)
    arm = rtb_arm(robot)
    covs = []
    for row, s in zip(q[1:], np_eq23_std(q[1:])):
        Jv = arm.jacob0(row)[:3]
        covs.append(Jv @ np.diag(s**2) @ Jv.T)
    sigma = math.sqrt(max(np.linalg.eigvalsh(S)[-1] for S in covs))  # the largest std
    for thr in (2.0 * sigma, 3.0 * sigma):
        want = math.prod(np_ball_probability(S, thr) for S in covs)
        assert 0.05 < want < 0.95, want  # neither end of the range
        assert fpb.predicted_reliability(robot, MODEL, q, thr) == pytest.approx(want, rel=1e-9)
        assert gauss_R(robot, q, thr) == pytest.approx(want, rel=1e-9)


def test_feasible_path_meets_every_limit_and_ends_exactly():
    # Wild targets (far outside the reachable boxes, the limits, and jumping) still give a path
    # within every limit ending at q_end: the construction guarantees it, torque included on
    # the arm whose torque limit binds (moving-average widths > 1).
    rng = np.random.default_rng(5)
    for robot in (robots.paper_arm(), UNSEEN_ARM):
        task = random_task(robot, rng)
        q_end = np.asarray(fp.polish_end(robot, task, jnp.asarray(
            planning.plan_path(robot, task, 0.0, mode="closed").q[-1])))
        targets = np.asarray(task.q0) + rng.normal(0.0, 2.0, (task.cycles, robot.n))
        q = fp.feasible_path(robot, task, targets, q_end)
        assert q.shape == (task.cycles + 1, robot.n)
        np.testing.assert_array_equal(q[0], np.asarray(task.q0))
        np.testing.assert_array_equal(q[-1], q_end)
        ex = np_limit_excess(robot, q, task.dt_s)
        assert max(ex.values()) <= 0.0, ex
        assert planning.violations(planning.constraint_margins(
            robot, planning.motion(robot, jnp.asarray(q), task.dt_s))) == []
        # The increment family reproduces such a path from its pre-smoothing increments (below
        # the optimiser's start speed, 0.995 a, where the squash is inverted exactly).
        q99, p = fp._feasible(robot, task, targets, q_end, 0.99)
        v = fp._start_from_pre(robot, task, p)
        q2 = np.asarray(fp.increment_path(robot, task, fp.IncrementPath(v, jnp.asarray(q_end))))
        np.testing.assert_allclose(q2, q99, rtol=0, atol=1e-12)
    assert max(fp.smoothing_windows(UNSEEN_ARM, task)) > 1
    assert max(fp.smoothing_windows(robots.paper_arm(), short_task(robots.paper_arm()))) == 1


def test_bound_terms_are_not_below_sampled_configurations():
    # Brute force: no configuration sampled in a reachable box (uniformly, and around the
    # returned maximiser) has a higher per-cycle log P than the bound's term for that cycle.
    robot = UNSEEN_ARM
    task = random_task(robot, np.random.default_rng(21))
    thr = matched(robot, np.asarray(planning.plan_path(robot, task, 0.0, mode="closed").q))
    b = fpb.free_path_bound(robot, task, MODEL, thr, starts=BOUND_STARTS)
    lo, hi = fpb.reachable_boxes(robot, task)
    rng = np.random.default_rng(0)
    for k in (0, 9, task.cycles - 1):
        Q = np.concatenate([rng.uniform(lo[k], hi[k], (1200, robot.n)),
                            np.clip(b.maximisers[k] + rng.normal(0, 1e-3, (300, robot.n)),
                                    lo[k], hi[k])])
        terms = gaussian_ball.node_log_probabilities(robot, MODEL, Q, thr)
        assert np.max(terms) <= b.log_terms[k] + 1e-12, (k, np.max(terms), b.log_terms[k])
        assert np.all(b.maximisers[k] >= lo[k]) and np.all(b.maximisers[k] <= hi[k])
    assert np.all(np.diff(b.log_terms) >= 0)  # nested boxes
    assert b.reliability == pytest.approx(math.exp(np.sum(b.log_terms)), rel=1e-12)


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
    res = fp.optimize_point_to_point(problem, threshold, fresh_runs=FRESH_RUNS, max_steps=40,
                                     seed=0, bound=True, bound_starts=BOUND_STARTS,
                                     end_starts=END_STARTS)
    return problem, threshold, res


@pytest.fixture(scope="module")
def random_runs():
    """Two random tasks on the paper arm and two on the unseen arm, each optimised from a robot
    and a task alone (`optimize_point_to_point_task`), the bound computed alongside."""
    rng = np.random.default_rng(2024)
    out = []
    for robot, start, count in (
            (robots.paper_arm(), np.degrees(np.asarray(tasks.paper_task().q0)), 2),
            (UNSEEN_ARM, None, 2)):
        for _ in range(count):
            task = random_task(robot, rng, start)
            base = np.asarray(planning.plan_path(robot, task, 0.0, mode="closed").q)
            thr = matched(robot, base)
            res = fp.optimize_point_to_point_task(robot, task, thr, fresh_runs=0, max_steps=20,
                                                  bound_starts=BOUND_STARTS, end_starts=END_STARTS,
                                                  lbfgs_starts=1)
            out.append((robot, task, thr, res))
    return out


def test_bound_is_never_below_an_achieved_path(random_runs, p2p):
    problem, thr0, res0 = p2p
    runs = random_runs + [(problem.robot, problem.task, thr0, res0)]
    for robot, task, thr, res in runs:
        R_opt, R_track = gauss_R(robot, res.q, thr), gauss_R(robot, res.baseline_q, thr)
        B = res.bound.reliability
        msg = f"{robot.name}: bound {B:.6f}, optimised {R_opt:.6f}, tracking {R_track:.6f}"
        assert B >= R_opt and B >= R_track, msg
        assert res.predicted_reliability == pytest.approx(R_opt, rel=1e-10)
        assert res.predicted_gap_points == pytest.approx(100 * (B - R_opt), abs=1e-8)
        assert res.bound.check_starts == BOUND_STARTS // 4 and res.bound.starts == BOUND_STARTS
        print(msg, f"check {res.bound.check_reliability:.6f}")


def test_optimised_path_beats_tracking(random_runs, p2p):
    problem, thr0, res0 = p2p
    for robot, task, thr, res in random_runs + [(problem.robot, problem.task, thr0, res0)]:
        R_opt, R_track = gauss_R(robot, res.q, thr), gauss_R(robot, res.baseline_q, thr)
        assert R_opt >= R_track, (robot.name, R_opt, R_track)
        assert res.baseline_predicted_reliability == pytest.approx(R_track, rel=1e-10)
    # Clearly better on the paper arm's short task (the tracking path sits at R = 0.5; in 3 s
    # at 10 deg/s, from rest and back to rest, the arm cannot get far from the
    # start, where the failure is highest).
    assert gauss_R(problem.robot, res0.q, thr0) > 0.6


def test_free_path_limits_and_end_on_an_unseen_arm(random_runs):
    for robot, task, thr, res in random_runs:
        if robot is not UNSEEN_ARM:
            continue
        q = res.q
        assert q.shape == (task.cycles + 1, robot.n)
        np.testing.assert_array_equal(q[0], np.asarray(task.q0))
        ex = np_limit_excess(robot, q, task.dt_s)
        assert max(ex.values()) <= 0.0, ex
        assert res.violations == []
        e_p, e_r = np_pose_error(robot, task, q[-1])
        assert e_p < 1e-9 and e_r < 1e-9, (e_p, e_r)
        assert res.target_error_m < 1e-9 and res.target_error_rad < 1e-9
        np.testing.assert_allclose(
            np.asarray(fp.increment_path(robot, task, res.params)), q, rtol=0, atol=1e-12)
        # The torque and acceleration limits bind on this arm: the optimum uses more than
        # half of each.
        assert ex["torque"] > -0.5 and ex["acceleration"] > -0.5, ex
        assert "acceleration" in planning.constraint_margins(
            robot, planning.motion(robot, jnp.asarray(q), task.dt_s))


def test_free_paths_start_and_end_at_rest_and_lie_in_the_bound_boxes(p2p, random_runs):
    # No speed ramp by default: the first and last cycles at rest (qd = 0 to 1e-12), every
    # other cycle free up to the robot's own limits, and every row inside the bound's boxes.
    problem, _, res = p2p
    runs = [(problem.robot, problem.task, res)] + [(r, t, x) for r, t, _, x in random_runs]
    for robot, task, res in runs:
        q, dt = np.asarray(res.q), task.dt_s
        qd = np.diff(q, axis=0) / dt
        np.testing.assert_allclose(qd[[0, -1]], 0.0, rtol=0, atol=1e-12)
        ex = np_limit_excess(robot, q, dt)
        assert max(ex.values()) <= 0.0, ex
        lo, hi = fpb.reachable_boxes(robot, task)
        assert np.all(q[1:] >= lo - 1e-12) and np.all(q[1:] <= hi + 1e-12)
    # The paper arm is not held back by a ramp the robot does not have: it moves at (nearly)
    # full speed in its second cycle (its acceleration limit, 100 rad/s^2, allows it at once).
    qd = np.diff(np.asarray(res.q), axis=0) / problem.task.dt_s
    assert np.max(np.abs(qd[1]) / np.asarray(problem.robot.qd_max)) > 0.9


@pytest.mark.parametrize("robot", [robots.paper_arm(), UNSEEN_ARM], ids=["paper", "unseen"])
def test_the_opt_in_ramp_keeps_the_speed_under_the_former_envelope(robot):
    # With rest_ramp_s the family's speed keeps under qd_max min(1, k / r, (h - 1 - k) / r) in
    # cycle k (r = ramp / dt, h the joint's horizon s - w + 1, averaged over the smoothing
    # window): the former default envelope, by hand.
    rng = np.random.default_rng(8)
    task = random_task(robot, rng)
    ramp = 0.75
    r, dt, s = ramp / task.dt_s, task.dt_s, task.cycles
    q_end = np.asarray(fp.polish_end(robot, task, jnp.asarray(
        planning.plan_path(robot, task, 0.0, mode="closed").q[-1])))
    targets = np.asarray(task.q0) + rng.normal(0.0, 2.0, (s, robot.n))
    q = fp.feasible_path(robot, task, targets, q_end, ramp_cycles=fp.rest_ramp_cycles(task, ramp))
    qd = np.diff(q, axis=0) / dt
    h = s - np.asarray(fp.smoothing_windows(robot, task)) + 1
    k = np.arange(s)[:, None]
    env = np.clip(np.minimum(k / r, (h[None, :] - 1 - k) / r), 0.0, 1.0)
    w = s - h + 1
    padded = np.concatenate([np.zeros((int(w.max()), robot.n)), env])
    C = np.concatenate([np.zeros((1, robot.n)), np.cumsum(padded, axis=0)])
    rows = k + int(w.max()) + 1
    cap = (np.take_along_axis(C, rows.repeat(robot.n, 1), 0)
           - np.take_along_axis(C, rows - w[None, :], 0)) / w[None, :]
    assert np.all(np.abs(qd) <= cap * np.asarray(robot.qd_max)[None, :] + 1e-12)
    assert max(np_limit_excess(robot, q, dt).values()) <= 0.0
    np.testing.assert_array_equal(q[-1], q_end)
    # ... and inside the bound's boxes under the same ramp.
    lo, hi = fpb.reachable_boxes(robot, task, rest_ramp_s=ramp)
    assert np.all(q[1:] >= lo - 1e-12) and np.all(q[1:] <= hi + 1e-12)


def test_point_to_point_reaches_the_target(p2p):
    problem, _, res = p2p
    robot, task = problem.robot, problem.task
    q = res.q
    assert res.method == "increments"
    assert q.shape == (task.cycles + 1, robot.n)
    np.testing.assert_allclose(q[0], np.asarray(task.q0), rtol=0, atol=1e-15)
    e_p, e_r = np_pose_error(robot, task, q[-1])
    assert e_p < 1e-9 and e_r < 1e-9, (e_p, e_r)
    assert res.target_error_m < 1e-9 and res.target_error_rad < 1e-9
    # The path is the family's member for the returned parameters.
    np.testing.assert_allclose(np.asarray(fp.increment_path(robot, task, res.params)), q,
                               rtol=0, atol=1e-12)


def test_point_to_point_respects_every_limit(p2p):
    problem, _, res = p2p
    ex = np_limit_excess(problem.robot, res.q, problem.task.dt_s)
    assert max(ex.values()) <= 0.0, ex
    assert res.violations == []
    # The speed limit is used: the arm leaves q0 at (nearly) full speed.
    assert ex["speed"] > -0.01, ex


def test_point_to_point_fresh_reliability_is_re_measured(p2p):
    problem, thr, res = p2p
    again = rel.monte_carlo(problem.robot, res.q[1:], np_eq23_std(res.q[1:]), [thr],
                            runs=FRESH_RUNS, key=jax.random.key(77))
    f, b = res.fresh, res.baseline_fresh
    d = ((np.asarray(f.max_error) < thr).astype(float)
         - (np.asarray(b.max_error) < thr).astype(float))
    gain, se = float(d.mean()), float(d.std()) / math.sqrt(d.size)
    msg = (f"predicted {res.predicted_reliability:.4f} (bound {res.bound.reliability:.4f}); "
           f"fresh {float(f.reliability[0]):.4f} [{float(f.ci_low[0]):.4f}, "
           f"{float(f.ci_high[0]):.4f}], baseline on the same draws {float(b.reliability[0]):.4f} "
           f"(paired gain {gain:+.4f} +- {se:.4f}); re-measured {float(again.reliability[0]):.4f}"
           f" at {thr * 1e3:.3f} mm; gap {res.gap_points:.2f} points")
    assert f.runs == FRESH_RUNS and f.thresholds[0] == pytest.approx(thr), msg
    assert float(f.ci_low[0]) <= float(again.ci_high[0]), msg
    assert float(again.ci_low[0]) <= float(f.ci_high[0]), msg
    assert res.fresh_reliability == (float(f.reliability[0]), float(f.ci_low[0]),
                                     float(f.ci_high[0]))
    # Far better than the tracking baseline on common draws (over 15 standard errors), and the
    # predicted value holds.
    assert gain > 0.1 and gain > 15 * se, msg
    assert abs(float(f.reliability[0]) - res.predicted_reliability) < 5 * math.sqrt(
        0.25 / FRESH_RUNS), msg
    assert res.gap_points == pytest.approx(100 * (res.bound.reliability - float(f.reliability[0])))
    # The baseline is the closed-loop w = 0 plan.
    np.testing.assert_allclose(res.baseline_q, np.asarray(optimize.evaluate(problem, 0.0).path.q),
                               rtol=0, atol=1e-12)
    print(msg)


def test_point_to_point_optimises_its_objective(p2p):
    # The loss goes down from the start and the history is the accepted iterates.
    _, _, res = p2p
    h = res.history
    assert np.all(np.isfinite(h["loss"]))
    assert len(h["loss"]) == res.steps + 1
    # Monotone (L-BFGS's line search), up to re-centring the end's self-motion coordinate.
    assert np.all(np.diff(h["loss"]) <= 1e-7 * np.abs(h["loss"][1:])), h["loss"]
    assert h["reliability"][-1] >= h["reliability"][0]
    assert res.starts["best"] in res.starts
    assert res.starts[res.starts["best"]]["predicted_reliability"] == pytest.approx(
        res.predicted_reliability)
    for key in ("compile_s", "optimise_s", "bound_s", "total_s"):
        assert res.timings[key] >= 0.0


@pytest.mark.parametrize("kwargs, field", [
    (dict(threshold_m=0.0), "threshold_m"),
    (dict(basis=0), "basis"),
    (dict(runs=0), "runs"),
    (dict(method="spline"), "method"),
    (dict(method="increments", sampling="systematic"), "method"),
    (dict(bound="yes"), "bound"),
])
def test_point_to_point_bad_inputs_raise(p2p, kwargs, field):
    problem, thr, _ = p2p
    kw = dict(threshold_m=thr, max_steps=1, fresh_runs=0)
    kw.update(kwargs)
    with pytest.raises(ValueError, match=field):
        fp.optimize_point_to_point(problem, kw.pop("threshold_m"), **kw)
