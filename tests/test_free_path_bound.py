"""`free_path_bound`: the reachable boxes against rest-to-rest paths built here under the speed
and acceleration limits (and the exact per-joint reach, by linear programming), the bound
against the predicted reliability of every feasible path tried (planned, random bang-bang and
trapezoid profiles to random ends), the opt-in ramp's boxes against the former closed form, its
multistart check, and its input checks."""

import math

import numpy as np
import pytest
import scipy.optimize

from mrel_jax.accuracy import joint_errors
from mrel_jax.arm import robots
from mrel_jax.beyond import free_path_bound as fpb
from mrel_jax.motion import planning, tasks
from mrel_jax.reliability import gaussian_ball as gb

MODEL = joint_errors.paper_error_model()
ROBOT = robots.paper_arm()
# The same arm with an acceleration limit that binds: a = dt qd_max = 0.0175 rad per cycle,
# b = dt^2 qdd_max = 0.005 rad per cycle per cycle at dt = 0.1 s (3.5 cycles to full speed).
ACC_ROBOT = ROBOT.replace(qdd_max=np.full(7, 0.5))


def _task(duration_s=1.0, dt_s=0.1):
    q0 = np.asarray(tasks.paper_task().q0)
    return tasks.task_to_configuration(ROBOT, q0, q0 + np.radians([4, -3, 2, 3, -2, 4, 1.0]),
                                       duration_s=duration_s, accel_time_s=0.25, dt_s=dt_s)


TASK = _task()


def _np_limits(robot, task):
    """(a, b) (n,) rad per cycle by hand: dt qd_max and dt^2 min(qdd_max, tau_rated / I_r)."""
    dt = task.dt_s
    acc = np.minimum(np.asarray(robot.qdd_max), np.asarray(robot.tau_rated)
                     / np.asarray(robot.I_r))
    return np.asarray(robot.qd_max) * dt, acc * dt * dt


def _rest_to_rest(rng, robot, task, kind):
    """A rest-to-rest path from q0 built here: per joint, increments d_1..d_s with d_1 = d_s = 0,
    |d| <= a, |d_k - d_{k-1}| <= b. ``kind``: "bang" (random target speeds approached at the
    acceleration limit, then braked in time for the stop), "trapezoid" (the fastest
    rest-to-rest profile of the task, scaled to a random end displacement)."""
    a, b = (x * (1 - 1e-9) for x in _np_limits(robot, task))  # rounding room at the limit
    s, n = task.cycles, robot.n
    i = np.arange(1, s + 1)[:, None]
    # The largest speed from which the arm can still stop by the last cycle: (s - i) b.
    brake = np.minimum(a[None, :], np.minimum((i - 1) * b[None, :], (s - i) * b[None, :]))
    if kind == "trapezoid":
        d = brake * rng.uniform(-1.0, 1.0, n)[None, :]
    else:
        d = np.zeros((s, n))
        goal = rng.uniform(-1.0, 1.0, (s, n)) * a[None, :]
        hold = rng.integers(1, 6)
        for k in range(1, s):
            g = goal[(k // hold) * hold]
            d[k] = np.clip(np.clip(g, d[k - 1] - b, d[k - 1] + b), -brake[k], brake[k])
    q = np.asarray(task.q0)[None, :] + np.concatenate([np.zeros((1, n)), np.cumsum(d, axis=0)])
    return np.clip(q, np.asarray(robot.q_min), np.asarray(robot.q_max))


def _assert_feasible(robot, task, q):
    """Independently: rest in the first and last cycle, and every limit of the planner's own
    check (`planning.motion`'s backward differences)."""
    qd = np.diff(q, axis=0) / task.dt_s
    assert np.all(qd[[0, -1]] == 0.0)
    margins = planning.constraint_margins(robot, planning.motion(robot, q, task.dt_s))
    acc = np.diff(np.concatenate([np.zeros((1, robot.n)), qd]), axis=0) / task.dt_s
    assert np.all(np.abs(acc) <= np.asarray(robot.qdd_max))
    assert planning.violations(margins) == []


def _lp_reach(robot, task, j, k):
    """The largest ``q_k - q0`` of joint j over every rest-to-rest increment sequence, by linear
    programming (scipy): the exact reach, independent of the greedy profiles."""
    a, b = _np_limits(robot, task)
    a, b, s = float(a[j]), float(b[j]), task.cycles
    c = np.zeros(s)
    c[:k] = -1.0  # maximise the sum of the first k increments
    rows, rhs = [], []
    for i in range(s):  # |d_i - d_{i-1}| <= b, d_{-1} = 0
        r = np.zeros(s)
        r[i] = 1.0
        if i:
            r[i - 1] = -1.0
        rows += [r, -r]
        rhs += [b, b]
    bounds = [(0.0, 0.0) if i in (0, s - 1) else (-a, a) for i in range(s)]
    out = scipy.optimize.linprog(c, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds,
                                 method="highs")
    assert out.status == 0
    return -out.fun


@pytest.mark.parametrize("robot", [ROBOT, ACC_ROBOT], ids=["paper_arm", "acceleration_limit"])
def test_boxes_hold_every_rest_to_rest_path_and_are_the_exact_reach(robot):
    lo, hi = fpb.reachable_boxes(robot, TASK)
    assert lo.shape == hi.shape == (TASK.cycles, robot.n)
    rng = np.random.default_rng(0)
    for kind in ("bang", "trapezoid"):
        for _ in range(25):
            q = _rest_to_rest(rng, robot, TASK, kind)
            _assert_feasible(robot, TASK, q)
            assert np.all(q[1:] >= lo - 1e-15) and np.all(q[1:] <= hi + 1e-15)
    # The boxes are the reach, not larger: the linear programme's optimum, cycle by cycle (the
    # joint limits are far on this short task).
    q0 = np.asarray(TASK.q0)
    for j in (0, 4):
        for k in range(1, TASK.cycles + 1):
            np.testing.assert_allclose(hi[k - 1, j] - q0[j], _lp_reach(robot, TASK, j, k),
                                       rtol=0, atol=1e-12)
    np.testing.assert_allclose(hi - q0, q0 - lo, rtol=0, atol=1e-15)  # symmetric here
    assert np.all(lo[1:] <= lo[:-1]) and np.all(hi[1:] >= hi[:-1])  # nested
    np.testing.assert_array_equal(hi[0], q0)  # the first cycle at rest


def test_an_acceleration_limit_tightens_the_boxes_to_the_closed_form():
    # One joint, from rest: the increments grow by b per cycle from d_1 = 0 until the speed
    # cap a, so F_k = b k (k - 1) / 2 while (k - 1) b <= a (the stop at the end is 10 cycles
    # away). With a = 0.01745 and b = 0.005: F_1..F_4 = 0, 0.005, 0.015, 0.030, then +a.
    a, b = math.radians(10.0) * 0.1, 0.5 * 0.01
    lo, hi = fpb.reachable_boxes(ACC_ROBOT, TASK)
    lo0, hi0 = fpb.reachable_boxes(ROBOT, TASK)
    q0 = np.asarray(TASK.q0)
    F = [0.0, b, 3 * b, 6 * b, 6 * b + a]
    np.testing.assert_allclose(hi[:5, 0] - q0[0], F, rtol=0, atol=1e-15)
    # Without it (the paper arm: 100 rad/s^2 from the torque) full speed from the second cycle.
    np.testing.assert_allclose(hi0[:5, 0] - q0[0], [0.0, a, 2 * a, 3 * a, 4 * a], rtol=0,
                               atol=1e-15)
    assert np.all(hi <= hi0) and np.all(lo >= lo0) and np.any(hi < hi0)
    # The last cycles: the arm must brake to rest, so the last increment is 0 and the one
    # before at most b: the boxes stop growing.
    np.testing.assert_allclose(hi[-1] - hi[-2], 0.0, atol=1e-15)
    np.testing.assert_allclose(hi[-2, 0] - hi[-3, 0], b, rtol=1e-12)


def test_the_opt_in_ramp_gives_the_former_boxes():
    # The former closed form: reach sum_{i<k} a min(1, i / r) from rest, r = ramp / dt cycles
    # (the ramp at the start; it held until the arm had to slow down for the end).
    task = _task(duration_s=2.0)
    ramp = 0.5
    r = ramp / task.dt_s
    a = np.asarray(ROBOT.qd_max) * task.dt_s
    k = np.arange(task.cycles)[:, None]
    old = np.cumsum(np.clip(k / r, 0.0, 1.0), axis=0) * a[None, :]
    lo, hi = fpb.reachable_boxes(ROBOT, task, rest_ramp_s=ramp)
    q0 = np.asarray(task.q0)
    first = task.cycles - int(r) - 1  # before the ramp down to the end
    np.testing.assert_allclose(hi[:first] - q0, old[:first], rtol=0, atol=1e-15)
    np.testing.assert_allclose(q0 - lo[:first], old[:first], rtol=0, atol=1e-15)
    assert np.all(hi - q0 <= old + 1e-15)  # the stop at the end now tightens the last ones
    # None and 0 are "no ramp".
    for off in (None, 0.0):
        np.testing.assert_array_equal(fpb.reachable_boxes(ROBOT, task, off)[1],
                                      fpb.reachable_boxes(ROBOT, task)[1])


def test_an_end_box_cuts_the_last_cycles_only_as_far_as_the_way_back():
    # An end box around one end configuration: cycle k can be no further from it than the
    # reach back from rest, sum_{i>k} u_i (here (s - k - 1) a, the paper arm's acceleration
    # being no limit).
    a = np.asarray(ROBOT.qd_max) * TASK.dt_s
    q0 = np.asarray(TASK.q0)
    qe = q0 + 3 * a
    lo, hi = fpb.reachable_boxes(ROBOT, TASK, end_box=(qe, qe))
    s = TASK.cycles
    back = np.maximum(s - np.arange(1, s + 1) - 1, 0)[:, None] * a[None, :]
    lo0, hi0 = fpb.reachable_boxes(ROBOT, TASK)
    np.testing.assert_allclose(lo, np.maximum(lo0, qe - back), rtol=0, atol=1e-15)
    np.testing.assert_allclose(hi, np.minimum(hi0, qe + back), rtol=0, atol=1e-15)
    np.testing.assert_allclose(lo[-2:], np.stack([qe, qe]), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="end_box"):
        fpb.reachable_boxes(ROBOT, TASK, end_box=(q0 + 20 * a, q0 + 20 * a))  # out of reach


@pytest.fixture(scope="module")
def bound_case():
    q_plan = np.asarray(planning.plan_path(ROBOT, TASK, 0.0, mode="closed").q)
    # A threshold where the planned path's predicted reliability is about one half.
    lo, hi = 1e-6, 1.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = ((mid, hi) if gb.predicted_reliability(ROBOT, MODEL, q_plan, mid) < 0.5
                  else (lo, mid))
    thr = math.sqrt(lo * hi)
    return q_plan, thr, fpb.free_path_bound(ROBOT, TASK, MODEL, thr, starts=8, iterations=40,
                                            polish_iterations=0)


def test_the_bound_is_above_every_feasible_path_tried(bound_case):
    q_plan, thr, b = bound_case
    rng = np.random.default_rng(1)
    best = 0.0
    for kind in ("bang", "trapezoid"):
        for _ in range(15):
            q = _rest_to_rest(rng, ROBOT, TASK, kind)
            _assert_feasible(ROBOT, TASK, q)
            best = max(best, gb.predicted_reliability(ROBOT, MODEL, q, thr))
    assert b.reliability >= best
    assert b.reliability >= gb.predicted_reliability(ROBOT, MODEL, q_plan, thr)
    assert b.assumes.startswith("Bounds every path from q0") and "ending anywhere" in b.assumes
    # Per cycle, no sampled configuration of the box beats the bound's term.
    lo, hi = fpb.reachable_boxes(ROBOT, TASK)
    for k in (0, TASK.cycles - 1):
        Q = np.concatenate([rng.uniform(lo[k], hi[k], (400, ROBOT.n)),
                            np.clip(b.maximisers[k] + rng.normal(0, 1e-3, (100, ROBOT.n)),
                                    lo[k], hi[k])])
        assert np.max(gb.node_log_probabilities(ROBOT, MODEL, Q, thr)) <= b.log_terms[k] + 1e-12


def test_the_bound_is_its_terms_at_its_maximisers(bound_case):
    _, thr, b = bound_case
    lo, hi = fpb.reachable_boxes(ROBOT, TASK)
    assert np.all(b.maximisers >= lo) and np.all(b.maximisers <= hi)
    np.testing.assert_allclose(gb.node_log_probabilities(ROBOT, MODEL, b.maximisers, thr),
                               b.log_terms, rtol=1e-12, atol=1e-15)
    assert b.reliability == pytest.approx(math.exp(np.sum(b.log_terms)), rel=1e-12)
    assert np.all(np.diff(b.log_terms) >= 0)  # nested boxes: a running maximum
    np.testing.assert_allclose(b.failure_per_cycle, -np.expm1(b.log_terms))
    # The check from fewer starts is never above the bound from all of them.
    assert b.check_reliability <= b.reliability * (1 + 1e-12)
    assert b.max_log_gap >= 0 and b.converged == (
        abs(math.log(b.reliability) - math.log(b.check_reliability)) <= b.tol)


@pytest.mark.parametrize("kw, message", [
    (dict(threshold_m=0.0), r"threshold_m.*> 0"),
    (dict(threshold_m=-1.0), r"threshold_m.*> 0"),
    (dict(starts=0), r"starts.*>= 1"),
    (dict(starts=4, check_starts=5), r"check_starts.*\[1, 4\]"),
    (dict(iterations=-1), r"iterations.*>= 0"),
    (dict(rest_ramp_s=-1.0), r"rest_ramp_s.*>= 0"),
    (dict(rest_ramp_s=math.inf), r"rest_ramp_s.*finite"),
    (dict(end_box=(np.zeros(3), np.zeros(3))), r"end_box.*shape \(7,\)"),
])
def test_bad_input_names_the_field(kw, message):
    args = dict(threshold_m=0.01)
    args.update(kw)
    with pytest.raises(ValueError, match=message):
        fpb.free_path_bound(ROBOT, TASK, MODEL, **args)
