"""The white-noise tracking optimum (`mrel_jax.tracking_optimum`).

Oracles: brute-force enumeration for the DP kernel; for the pipeline, a planar 3-link arm with a
2-D position task, whose self-motion manifold is known in closed form (the last link's angle phi
parametrises it: the wrist point ``p - a3 (cos phi, sin phi)`` is reached by the 2-link inverse
kinematics, elbow up or down), and plain Monte Carlo of the linearised error. The 7-DOF paper
arm is checked on the first 20 cycles of the paper task, where the speed limit binds.
"""

import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mrel_jax.arm import geometry, robots
from mrel_jax.arm.kinematics import fk_and_jacobian, forward_kinematics
from mrel_jax.arm.robot import DHRobot
from mrel_jax.motion.tasks import desired_path, paper_task, task_to_configuration
from mrel_jax.reliability.gaussian_ball import node_log_probabilities, predicted_reliability
from mrel_jax.beyond.tracking_optimum import (
    PLANAR_ROWS,
    NoFeasiblePath,
    dp_over_grid,
    tracking_optimum,
    tracking_optimum_path,
)


class Eq23(NamedTuple):
    """Eq. 23: std_deg = 0.03 / 270^2 theta_deg^2 + 0.005 (theta in degrees)."""

    coeff: float = 0.03 / 270.0**2
    const: float = 0.005

    def std(self, q):
        th = jnp.degrees(q)
        return jnp.radians(self.coeff * th**2 + self.const)


LINKS = np.array([1.0, 0.8, 0.6])
PLANAR_THRESHOLD = 5e-4  # m: R about 0.44 on the planar task


@pytest.fixture(scope="module")
def planar():
    """Planar 3R arm near the edge of its workspace: each cycle's manifold is a closed loop of
    about 5.8 rad (elbow up, then elbow down), traced whole (reach_cone=False)."""
    robot = DHRobot(a=LINKS, alpha=np.zeros(3), d=np.zeros(3), offset=np.zeros(3),
                    qd_max=np.full(3, 1.0), name="planar3")
    task = task_to_configuration(robot, np.array([0.3, 0.4, 0.5]), np.array([0.6, 0.2, 0.7]),
                                 duration_s=1.0, accel_time_s=0.25, dt_s=0.05)
    res = tracking_optimum(robot, task, Eq23(), PLANAR_THRESHOLD, rows=PLANAR_ROWS,
                           arc_step_rad=math.radians(1.0), max_refinements=2,
                           reach_cone=False, max_arc_rad=7.0)
    return robot, task, res


# Jitted once here: eager calls compile every primitive separately (slow on a busy machine).
_desired = jax.jit(desired_path)
_fk_rows = jax.jit(jax.vmap(forward_kinematics, in_axes=(None, 0)))


def _speeds_ok(robot, q, dt):
    return np.all(np.abs(np.diff(q, axis=0)) <= np.asarray(robot.qd_max)[None, :] * dt + 1e-12)


# ------------------------------------------------------------------------------ DP kernel
def _brute_force(costs, pos, limit, start, band):
    s1, m = costs.shape
    best, best_path = math.inf, None
    for tail in itertools.product(range(m), repeat=s1 - 1):
        path = (start,) + tail
        if band is not None and any(abs(a - b) > band for a, b in zip(path, path[1:])):
            continue
        if any(np.any(np.abs(pos[k + 1, path[k + 1]] - pos[k, path[k]]) > limit)
               for k in range(s1 - 1)):
            continue
        total = sum(costs[k, path[k]] for k in range(1, s1))
        if total < best:
            best, best_path = total, path
    return best, best_path


@pytest.mark.parametrize("band", [None, 2])
def test_dp_over_grid_matches_brute_force(band):
    """6 cycles x 6 nodes (all 6^5 paths from the fixed start), random costs with invalid
    nodes, positions ordered along the index, a speed limit that forbids about half of the
    transitions."""
    rng = np.random.default_rng(1)
    s1, m, n = 6, 6, 2
    for _ in range(3):
        pos = (np.cumsum(rng.uniform(0.05, 0.3, (s1, m, n)), axis=1)
               + rng.normal(0, 0.15, (s1, 1, n)))
        costs = rng.uniform(0.1, 1.0, (s1, m))
        costs[rng.random((s1, m)) < 0.15] = np.inf
        limit = np.array([0.45, 0.45])
        steps = np.abs(pos[1:, None, :, :] - pos[:-1, :, None, :]).max(-1)  # (s, m, m)
        assert 0.2 < np.mean(steps <= 0.45) < 0.8  # the limit matters
        want, want_path = _brute_force(costs, pos, limit, 2, band)
        got = dp_over_grid(costs, pos, limit, start_index=2, band=band)
        assert math.isfinite(want)
        assert got.total_cost == pytest.approx(want, abs=1e-12)
        assert tuple(int(i) for i in got.path) == want_path


def test_dp_over_grid_reports_no_path():
    pos = np.zeros((3, 4, 2))
    pos[1] += 1.0  # every transition from cycle 0 exceeds the limit
    res = dp_over_grid(np.ones((3, 4)), pos, np.array([0.5, 0.5]))
    assert res.path is None and res.total_cost == math.inf


def test_a_task_faster_than_the_joints_is_refused_naming_the_cycle():
    # The planar arm's joints turn at most 1 rad/s; the move between its two configurations
    # (0.3 rad on joint 1 ... ) in 0.2 s asks for several times that. The refusal is a
    # ValueError subclass with the first cycle out of reach, which `experiment.run` turns into
    # a skipped stage with that reason.
    robot = DHRobot(a=LINKS, alpha=np.zeros(3), d=np.zeros(3), offset=np.zeros(3),
                    qd_max=np.full(3, 1.0), name="planar3")
    task = task_to_configuration(robot, np.array([0.3, 0.4, 0.5]), np.array([0.6, 0.2, 0.7]),
                                 duration_s=0.2, accel_time_s=0.05, dt_s=0.05)
    with pytest.raises(NoFeasiblePath, match=r"no speed-feasible tracking path .* cycle \d+ "
                       r"\(t = [0-9.]+ s\) can be reached .* times the speed limit"):
        tracking_optimum(robot, task, Eq23(), PLANAR_THRESHOLD, rows=PLANAR_ROWS,
                         arc_step_rad=math.radians(1.0), max_refinements=0, reach_cone=False,
                         max_arc_rad=7.0)
    assert issubclass(NoFeasiblePath, ValueError)


# ------------------------------------------------------------------------------ exact costs
def _sphere_log_inside(S, radius, n_polar=300, n_azimuth=600):
    """log P(|e| < radius), e ~ N(0, S), independently of the package: the average over the
    whole sphere (no principal frame, no symmetry) of the chi_3 tail (scipy's gammaincc), by
    a much finer Gauss-Legendre x trapezoid rule than the package's."""
    from scipy import special

    x, w = np.polynomial.legendre.leggauss(n_polar)  # cos(polar) in (-1, 1)
    phi = 2 * np.pi * np.arange(n_azimuth) / n_azimuth
    st = np.sqrt(1 - x**2)
    u = np.stack([st[:, None] * np.cos(phi)[None, :], st[:, None] * np.sin(phi)[None, :],
                  np.broadcast_to(x[:, None], (n_polar, n_azimuth))], axis=-1)
    t = radius / np.sqrt(np.einsum("...i,ij,...j->...", u, S, u))
    out = np.sum(w[:, None] * special.gammaincc(1.5, 0.5 * t * t)) / (2 * n_azimuth)
    return math.log1p(-out) if out < 0.5 else math.log(1.0 - out)


def test_node_log_probabilities_exact():
    """On the paper arm's covariances (anisotropy up to ~230): the usual regime (exceedance
    ~1e-3 .. 3e-2, the log1p branch) to 1e-9, and a large exceedance (~0.6 .. 0.75, the
    direct-probability branch) to the package's sphere rule accuracy there (~3e-6)."""
    robot = robots.paper_arm("standard")
    q = np.asarray(paper_task().q0)[None, :] + np.array([[0.0], [0.3], [-0.5]])
    model = Eq23()
    cov = jax.jit(jax.vmap(lambda qq: (lambda Jv, sd: (Jv * (sd * sd)[None, :]) @ Jv.T)(
        fk_and_jacobian(robot, qq)[1][:3], model.std(qq))))
    S = np.asarray(cov(jnp.asarray(q)))
    for radius, rtol in ((7.155e-3, 1e-9), (2e-3, 1e-5)):
        got = node_log_probabilities(robot, model, q, radius)
        want = np.array([_sphere_log_inside(Si, radius) for Si in S])
        np.testing.assert_allclose(got, want, rtol=rtol)


# ------------------------------------------------------------------------------ planar arm
def _analytic_loop(p, m=20000):
    """Nodes (M, 3) of the planar self-motion loop at end-effector position p (2,), in order
    around the loop (elbow up with phi rising, elbow down with phi falling), unwrapped; m
    samples of phi over the circle."""
    phi = np.linspace(-np.pi, np.pi, m, endpoint=False)
    w = p[None, :2] - LINKS[2] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    c2 = (np.sum(w**2, axis=1) - LINKS[0] ** 2 - LINKS[1] ** 2) / (2 * LINKS[0] * LINKS[1])
    ok = np.abs(c2) <= 1.0
    # The reachable phi form one arc of the circle; start it after the gap.
    gap = np.nonzero(~ok)[0]
    order = np.roll(np.arange(m), -(gap[-1] + 1))
    order = order[ok[order]]
    branches = []
    for sign in (1.0, -1.0):
        q2 = sign * np.arccos(np.clip(c2[order], -1, 1))
        q1 = np.arctan2(w[order, 1], w[order, 0]) - np.arctan2(LINKS[1] * np.sin(q2),
                                                              LINKS[0] + LINKS[1] * np.cos(q2))
        branches.append(np.stack([q1, q2, phi[order] - q1 - q2], axis=1))
    return np.unwrap(np.concatenate([branches[0], branches[1][::-1]]), axis=0)


def _even_in_arc(Q, count):
    """count nodes of the closed loop Q (M, n) (dense), about evenly spaced in arc length: the
    dense nodes nearest to even arc positions (exact manifold points, no interpolation)."""
    seg = np.linalg.norm(np.diff(np.concatenate([Q, Q[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    targets = np.linspace(0.0, arc[-1] + seg[-1], count, endpoint=False)
    return Q[np.clip(np.searchsorted(arc, targets), 0, len(Q) - 1)]


def _lift(Q, ref):
    """Shift the loop Q (M, n) by whole turns per joint so that it passes through ref (n,)."""
    i = np.argmin(np.linalg.norm(np.angle(np.exp(1j * (Q - ref[None, :]))), axis=1))
    return Q + 2 * np.pi * np.round((ref - Q[i]) / (2 * np.pi))[None, :]


def test_planar_optimum_tracks_exactly_and_meets_limits(planar):
    robot, task, res = planar
    q = np.asarray(res.q)
    s = task.cycles
    assert q.shape == (s + 1, 3)
    np.testing.assert_array_equal(q[0], np.asarray(task.q0))
    P = np.asarray(_desired(robot, task).position)
    ee = np.asarray(_fk_rows(robot, jnp.asarray(q)))[:, :2, 3]
    assert np.max(np.abs(ee - P[:, :2])) < 1e-9
    assert _speeds_ok(robot, q, task.dt_s)
    assert res.violations["max_speed_ratio"] > 0.95  # the speed limit binds somewhere
    assert res.feasible


def test_planar_optimum_between_baseline_and_bound(planar):
    robot, task, res = planar
    R = res.predicted_reliability
    assert R == pytest.approx(predicted_reliability(robot, Eq23(), res.q, PLANAR_THRESHOLD),
                              rel=1e-12)
    assert res.min_norm_reliability == pytest.approx(
        predicted_reliability(robot, Eq23(), res.min_norm_q, PLANAR_THRESHOLD), rel=1e-12)
    assert R > res.min_norm_reliability + 1e-3  # a real gain over the minimum-norm path
    assert R <= res.upper_bound
    # Per cycle, up to the cost interpolation behind the bound (~1e-7 here, reported per level).
    tol = 3 * max(lv["max_interp_cost_error"] for lv in res.levels)
    assert tol < 1e-6
    assert np.all(np.asarray(res.log_terms) <= np.asarray(res.upper_bound_log_terms) + tol)


def test_planar_seeded_from_a_given_path(planar):
    """q_init: the same component seeded from the optimum itself gives the same optimum."""
    robot, task, res = planar
    again = tracking_optimum(robot, task, Eq23(), PLANAR_THRESHOLD, rows=PLANAR_ROWS,
                             q_init=res.q, arc_step_rad=math.radians(1.0), max_refinements=2,
                             reach_cone=False, max_arc_rad=7.0)
    assert again.predicted_reliability == pytest.approx(res.predicted_reliability, abs=2e-6)
    assert again.min_norm_reliability == res.min_norm_reliability


def test_pruning_and_reach_keep_the_optimum(planar, monkeypatch):
    """The exact pruning (DP windows of the nodes that can beat the best known path, here the
    w = 0 path) and the speed-reach cone (each cycle traced only as far as q0 can reach) give
    the optimum of the unpruned DP on the whole loop (the fixture's first level, same grid),
    with windows well inside the grid and without the guard's fall-back to the whole grid."""
    import mrel_jax.beyond.tracking_optimum as module

    robot, task, res = planar
    monkeypatch.setattr(module, "_MIN_WIDTH", 64)  # the floor would hide the windows here
    pruned = tracking_optimum(robot, task, Eq23(), PLANAR_THRESHOLD, rows=PLANAR_ROWS,
                              arc_step_rad=math.radians(1.0), max_refinements=0)
    (lv,) = pruned.levels
    assert lv["dp_window"] < lv["nodes_per_cycle"] / 2 and not lv["pruning_fallback"]
    assert res.levels[0]["dp_window"] >= res.levels[0]["nodes_per_cycle"]  # not pruned
    assert pruned.predicted_reliability == pytest.approx(res.convergence[0][1], abs=1e-12)


def test_trace_in_blocks_gives_the_one_block_result_takes_no_step_twice_and_compiles_once(
        planar, monkeypatch):
    """The skeleton's trace runs in blocks of a fixed size, the loop's state carried on: on the
    closed loops (every curve runs to its reach) in blocks of 8 steps, the result is the
    fixture's (one block) to the bit, each block starts where the last one stopped, the blocks
    end when the longest curve does, and all of them share one compiled program."""
    import mrel_jax.beyond.tracking_optimum as module

    robot, task, res = planar
    calls = []
    trace = module._trace

    def recording(robot, rows, state, *args, **kwargs):
        out = trace(robot, rows, state, *args, **kwargs)
        calls.append((int(state["j"]), int(out[0]["j"]), args[4], int(np.max(out[0]["n_traced"])),
                      bool(np.any(np.asarray(out[0]["active"])))))
        return out

    monkeypatch.setattr(module, "_trace", recording)
    monkeypatch.setattr(module, "_TRACE_BLOCK_STEPS", 8)
    compiled = trace._cache_size()
    again = tracking_optimum(robot, task, Eq23(), PLANAR_THRESHOLD, rows=PLANAR_ROWS,
                             arc_step_rad=math.radians(1.0), max_refinements=2,
                             reach_cone=False, max_arc_rad=7.0)
    block = calls[0][2]
    assert len(calls) >= 4 and block < 16
    assert [c[0] for c in calls] == [0] + [c[1] for c in calls[:-1]]  # no step taken twice
    assert all(c[1] - c[0] == block for c in calls[:-1]) and 0 < calls[-1][1] - calls[-1][0] <= block
    assert [c[4] for c in calls] == [True] * (len(calls) - 1) + [False]
    assert calls[-1][1] == calls[-1][3] - 1  # the last block ends with the longest curve
    assert trace._cache_size() == compiled + 1  # one program for every block
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(res.q))
    assert again.predicted_reliability == res.predicted_reliability
    assert again.upper_bound == res.upper_bound and again.branches == res.branches


def test_planar_grid_convergence(planar):
    _, _, res = planar
    steps = [h for h, _ in res.convergence]
    Rs = np.array([R for _, R in res.convergence])
    assert len(Rs) == 3 and np.allclose(np.diff(np.log2(steps)), -1.0)
    # Nested grids: every halving keeps the previous optimum on the grid, so R never drops
    # (to the interpolation noise of the DP's costs, ~1e-8 relative), and the steps shrink.
    assert np.all(np.diff(Rs) >= -1e-9)
    d = np.diff(Rs)
    assert d[-1] < d[0] and d[-1] < 1e-4


def test_planar_manifold_is_a_closed_loop_and_bound_is_the_analytic_best(planar):
    """The traced loop closes at the analytic loop length, and the per-cycle bound is the best
    node over the analytic loop (dense in phi), at every cycle."""
    robot, task, res = planar
    P = np.asarray(_desired(robot, task).position)
    loops = {(b.cycle, b.direction): b.arc_rad for b in res.branches if b.kind == "closed_loop"}
    assert len(loops) == 2 * (task.cycles + 1)
    for k in (0, 10, 20):
        Q = _analytic_loop(P[k])
        length = np.sum(np.linalg.norm(np.diff(np.concatenate([Q, Q[:1]]), axis=0), axis=1))
        assert loops[(k, 1)] == pytest.approx(length, abs=0.02)  # one skeleton step
        assert loops[(k, -1)] == pytest.approx(length, abs=0.02)
    ks = np.arange(1, task.cycles + 1, 3)
    Qs = [_lift(_analytic_loop(P[k], 4000), np.asarray(res.min_norm_q[k])) for k in ks]
    lp = np.split(node_log_probabilities(robot, Eq23(), np.concatenate(Qs), PLANAR_THRESHOLD),
                  np.cumsum([len(Q) for Q in Qs])[:-1])
    for k, l in zip(ks, lp):
        # The bound (grid with parabolic refinement) and the dense analytic sampling agree.
        assert res.upper_bound_log_terms[k - 1] == pytest.approx(l.max(), abs=1e-9, rel=1e-5)


def test_planar_optimum_against_independent_dp(planar):
    """The same problem discretised independently: nodes evenly spaced in arc on the analytic
    loop, every transition allowed if within the speed limit (no band, no pruning, no
    continuation, exact costs at every node). Its optimum agrees with the pipeline's to the
    grid resolution."""
    robot, task, res = planar
    P = np.asarray(_desired(robot, task).position)
    m = 1000  # ~0.33 deg of arc per node
    pos = np.stack([_even_in_arc(_lift(_analytic_loop(P[k], 200000),
                                       np.asarray(res.min_norm_q[k])), m)
                    for k in range(task.cycles + 1)])  # (s+1, m, 3)
    start = int(np.argmin(np.linalg.norm(pos[0] - np.asarray(task.q0)[None, :], axis=1)))
    pos[0, start] = np.asarray(task.q0)
    costs = -node_log_probabilities(robot, Eq23(), pos.reshape(-1, 3),
                                    PLANAR_THRESHOLD).reshape(pos.shape[:2])
    limit = np.asarray(robot.qd_max) * task.dt_s
    got = dp_over_grid(costs, pos, limit, start_index=start)
    R_oracle = math.exp(-got.total_cost)
    assert R_oracle == pytest.approx(res.predicted_reliability, abs=3e-5)
    assert R_oracle <= res.upper_bound


def test_planar_prediction_matches_monte_carlo(planar):
    """Plain Monte Carlo of the linearised white-noise error on the optimal path: the exact
    predicted reliability lies in the 99.9 % Clopper-Pearson interval of 20000 runs."""
    robot, task, res = planar
    q = jnp.asarray(res.q[1:])
    Jv = np.asarray(jax.vmap(lambda qk: fk_and_jacobian(robot, qk)[1][:3])(q))  # (s, 3, n)
    sd = np.asarray(jax.vmap(Eq23().std)(q))  # (s, n)
    runs = 20000
    z = np.random.default_rng(7).standard_normal((runs, q.shape[0], 3))
    e = np.einsum("kij,rkj->rki", Jv, sd[None, :, :] * z)
    ok = np.all(np.linalg.norm(e, axis=2) < PLANAR_THRESHOLD, axis=1)
    k = int(ok.sum())
    lo = stats.beta.ppf(0.0005, k, runs - k + 1)
    hi = stats.beta.ppf(0.9995, k + 1, runs - k)
    assert lo <= res.predicted_reliability <= hi


# ------------------------------------------------------------------------------ 7-DOF arm
def test_paper_arm_first_cycles():
    """The paper arm over the first 20 cycles of the paper task (6-D pose, one redundant DOF):
    exact tracking, speed limits met, better than the w = 0 path, below the bound; the optimum
    moves along the manifold at the speed limit (the paper task's only binding stretch)."""
    robot = robots.paper_arm("standard")
    task = paper_task()
    dp = _desired(robot, task)
    C = 21
    res = tracking_optimum_path(robot, task.q0, dp.position[:C], dp.rotation[:C], task.dt_s,
                                Eq23(), 7.155e-3, max_refinements=1)
    q = np.asarray(res.q)
    T = _fk_rows(robot, jnp.asarray(q))
    rot_err = jax.jit(jax.vmap(geometry.rotation_error))(dp.rotation[:C], T[:, :3, :3])
    assert np.max(np.abs(np.asarray(T[:, :3, 3] - dp.position[:C]))) < 1e-9
    assert np.max(np.abs(np.asarray(rot_err))) < 1e-9
    assert _speeds_ok(robot, q, task.dt_s)
    assert res.violations["max_speed_ratio"] > 0.99
    assert res.violations["torque_violations"] == 0
    assert res.min_norm_reliability < res.predicted_reliability <= res.upper_bound
    assert np.all(np.diff(res.arc_rad) >= 0)  # monotone self-motion towards the better region
    assert res.arc_rad[-1] > math.radians(8.0)


def test_an_explicit_acceleration_limit_is_checked_on_the_result(planar):
    """The planar optimum with qdd_max at half of what its path uses: the result check counts
    the cycles over it (by hand: backward differences from rest) and calls it infeasible."""
    from mrel_jax.beyond import tracking_optimum as to

    robot, task, res = planar
    q = np.asarray(res.q)
    dt = task.dt_s
    qd = np.vstack([np.zeros((1, 3)), np.diff(q, axis=0) / dt])
    qdd = np.abs(np.diff(qd, axis=0) / dt)
    limit = 0.5 * qdd.max(axis=0)
    slow = robot.replace(qdd_max=limit)
    d = _desired(robot, task)
    viol, feasible = to._result_checks(slow, PLANAR_ROWS, q, d.position, d.rotation, dt, 3,
                                       1e-9, [{"band_saturated": False}])
    assert viol["acceleration_violations"] == int(np.sum(np.any(qdd > limit, axis=1)))
    assert viol["acceleration_violations"] > 0 and not feasible
    viol, feasible = to._result_checks(robot, PLANAR_ROWS, q, d.position, d.rotation, dt, 3,
                                       1e-9, [{"band_saturated": False}])
    assert viol["acceleration_violations"] == 0 and feasible == res.feasible
