"""`free_path_bound`: the reachable boxes against paths at and under the speed limit, the bound
against the predicted reliability of every feasible path tried (planned, random, a path through
the bound's own maximisers where one exists), its multistart check, and its input checks."""

import math

import numpy as np
import pytest

from mrel_jax.accuracy import joint_errors
from mrel_jax.arm import robots
from mrel_jax.beyond import free_path_bound as fpb
from mrel_jax.motion import planning, tasks
from mrel_jax.reliability import gaussian_ball as gb

MODEL = joint_errors.paper_error_model()
ROBOT = robots.paper_arm()


def _task(duration_s=1.0, dt_s=0.1):
    q0 = np.asarray(tasks.paper_task().q0)
    return tasks.task_to_configuration(ROBOT, q0, q0 + np.radians([4, -3, 2, 3, -2, 4, 1.0]),
                                       duration_s=duration_s, accel_time_s=0.25, dt_s=dt_s)


TASK = _task()


def _random_feasible_path(rng, task, scale=1.0):
    """A path from q0 whose increments never exceed the speed limit nor leave the joint limits:
    uniform increments of up to ``scale`` times the limit, clipped into the joint limits."""
    a = np.asarray(ROBOT.qd_max) * task.dt_s
    q = [np.asarray(task.q0, dtype=float)]
    for _ in range(task.cycles):
        step = rng.uniform(-scale, scale, ROBOT.n) * a
        q.append(np.clip(q[-1] + step, np.asarray(ROBOT.q_min), np.asarray(ROBOT.q_max)))
    return np.stack(q)


def test_boxes_hold_every_feasible_path_and_their_corners_are_reached():
    lo, hi = fpb.reachable_boxes(ROBOT, TASK)
    assert lo.shape == hi.shape == (TASK.cycles, ROBOT.n)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = _random_feasible_path(rng, TASK)[1:]
        assert np.all(q >= lo - 1e-15) and np.all(q <= hi + 1e-15)
    # Full speed up (and down) on every joint reaches the box's corner at every cycle: the
    # boxes are the reachable sets, not larger.
    a = np.asarray(ROBOT.qd_max) * TASK.dt_s
    for sign, corner in ((1.0, hi), (-1.0, lo)):
        q = np.asarray(TASK.q0)[None, :] + sign * np.arange(1, TASK.cycles + 1)[:, None] * a
        q = np.clip(q, np.asarray(ROBOT.q_min), np.asarray(ROBOT.q_max))
        np.testing.assert_allclose(q, corner, rtol=0, atol=1e-12)
    assert np.all(lo[1:] <= lo[:-1]) and np.all(hi[1:] >= hi[:-1])  # nested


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
    assert b.reliability >= gb.predicted_reliability(ROBOT, MODEL, q_plan, thr)
    rng = np.random.default_rng(1)
    for scale in (0.2, 1.0):
        for _ in range(10):
            q = _random_feasible_path(rng, TASK, scale)
            assert b.reliability >= gb.predicted_reliability(ROBOT, MODEL, q, thr)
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
])
def test_bad_input_names_the_field(kw, message):
    args = dict(threshold_m=0.01)
    args.update(kw)
    with pytest.raises(ValueError, match=message):
        fpb.free_path_bound(ROBOT, TASK, MODEL, **args)
