"""The planned joint path: null-space resolved rate (eq. 20-21), constraints (eq. 4-8) and the
feasible interval of w (section 5.2; docs/paper_reading.md §1-3, §6).

Expectations are derived independently: eq. 21 worked by hand in numpy, numpy SVD null spaces,
forward kinematics of the planned joints, central finite differences. Plans of the 400-cycle paper
task are compiled once per (robot convention, mode) and shared through module fixtures; gradient
checks use a 40-cycle task.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.arm import geometry, robots
from mrel_jax.motion import planning, tasks
from mrel_jax.arm.kinematics import forward_kinematics, geometric_jacobian
from _oracles import lowered_programs, np_rpy_xyz  # noqa: E402

W_SMALL = 1e-3  # a small constant w (radians reading): well inside the feasible interval


# ----------------------------------------------------------------------------- oracles


def np_log(R):
    """Rotation vector of R (numpy, valid away from angle pi)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(v)
    angle = math.atan2(s, c)
    return v * (angle / s) if s > 1e-300 else v


def np_angle(R):
    return float(np.linalg.norm(np_log(R)))


def np_damped_pinv(J, lam):
    return J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(J.shape[0]))


def np_fk(robot, q):
    return np.asarray(forward_kinematics(robot, jnp.asarray(q)))


def tree_np(x):
    return jax.tree_util.tree_map(np.asarray, x)


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def arm():
    return robots.paper_arm()


@pytest.fixture(scope="module")
def arm_mod():
    return robots.paper_arm("modified")


@pytest.fixture(scope="module")
def task():
    return tasks.paper_task()


@pytest.fixture(scope="module")
def short_task(task):
    """40 cycles: 2 s, 0.5 s blends, 50 ms; same start and target as the paper's."""
    return task.replace(duration_s=2.0, accel_time_s=0.5)


@pytest.fixture(scope="module")
def open0(arm, task):
    return tree_np(planning.plan_path(arm, task, 0.0))


@pytest.fixture(scope="module")
def open_w(arm, task):
    return tree_np(planning.plan_path(arm, task, W_SMALL))


@pytest.fixture(scope="module")
def closed0(arm, task):
    return tree_np(planning.plan_path(arm, task, 0.0, mode="closed"))


# ----------------------------------------------------------------------------- Path fields


def test_path_fields_against_their_definitions(arm, task, open0, open_w):
    dt, s, n = task.dt_s, task.cycles, arm.n
    np.testing.assert_allclose(open0.t, np.arange(s + 1) * dt, rtol=0, atol=1e-12)
    # The W schedule used: the constant w on every joint of every cycle.
    np.testing.assert_array_equal(open0.weights, np.zeros((s, n)))
    np.testing.assert_array_equal(open_w.weights, np.full((s, n), W_SMALL))
    np.testing.assert_allclose(open0.q[0], np.asarray(task.q0), atol=0)
    np.testing.assert_allclose(open0.qd, np.diff(open0.q, axis=0) / dt, atol=1e-12)
    # Backward difference of qd starting from rest (eq. 18 corrected).
    qd_prev = np.vstack([np.zeros((1, n)), open0.qd[:-1]])
    np.testing.assert_allclose(open0.qdd, (open0.qd - qd_prev) / dt, atol=1e-10)
    np.testing.assert_allclose(open0.tau, np.asarray(arm.I_r)[None, :] * open0.qdd, atol=1e-12)
    # Actual pose and the errors, from forward kinematics of the planned joints.
    assert open0.position.shape == (s + 1, 3) and open0.rotation.shape == (s + 1, 3, 3)
    assert open0.tracking_error.shape == open0.orientation_error.shape == (s + 1,)
    for k in range(0, s + 1, 40):
        T = np_fk(arm, open0.q[k])
        np.testing.assert_allclose(open0.position[k], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(open0.rotation[k], T[:3, :3], atol=1e-12)
        e = np.linalg.norm(T[:3, 3] - open0.desired.position[k])
        np.testing.assert_allclose(open0.tracking_error[k], e, atol=1e-12)
        eo = np_angle(open0.desired.rotation[k] @ T[:3, :3].T)
        np.testing.assert_allclose(open0.orientation_error[k], eo, atol=1e-9)
    assert open0.tracking_error[0] < 1e-12  # the start pose, up to rounding


def test_null_space_is_one_dimensional_along_the_path(arm, open0):
    # 6 x 7 Jacobian of full rank: the projector I - J+ J has trace n - 6 = 1 in every cycle.
    s = open0.qd.shape[0]
    np.testing.assert_allclose(open0.null_space_trace, np.ones(s), atol=1e-6)
    assert open0.manipulability.shape == (s,)
    for k in range(0, 400, 50):
        J = np.asarray(geometric_jacobian(arm, jnp.asarray(open0.q[k])))
        sv = np.linalg.svd(J, compute_uv=False)
        assert sv.shape == (6,) and sv.min() > 0.1  # rank 6, far from singular
        lam = 1e-4
        manip = math.sqrt(np.linalg.det(J @ J.T + lam**2 * np.eye(6)))
        np.testing.assert_allclose(open0.manipulability[k], manip, rtol=1e-9)


# ----------------------------------------------------------------------------- eq. 21 by hand


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_two_steps_of_eq21_by_hand(arm, short_task, mode):
    rng = np.random.default_rng(0)
    W = rng.uniform(0.0, 0.05, size=(short_task.cycles, 7))
    tt = rng.uniform(-1.0, 1.0, size=7)
    lam, gain = 1e-3, 0.7
    path = tree_np(planning.plan_path(arm, short_task, W, mode=mode, theta_tilde=tt,
                                      damping=lam, gain=gain))
    des = path.desired
    q = np.asarray(short_task.q0)
    for k in range(2):
        T = np_fk(arm, q)
        J = np.asarray(geometric_jacobian(arm, jnp.asarray(q)))
        Jp = np_damped_pinv(J, lam)
        dx = np.concatenate([des.position[k + 1] - des.position[k],
                             np_log(des.rotation[k + 1] @ des.rotation[k].T)])
        if mode == "closed":
            err = np.concatenate([des.position[k] - T[:3, 3],
                                  np_log(des.rotation[k] @ T[:3, :3].T)])
            dx = dx + gain * err
        h = -W[k] * (q - tt)
        q = q + Jp @ dx + (np.eye(7) - Jp @ J) @ h
        np.testing.assert_allclose(path.q[k + 1], q, atol=1e-11)


# ----------------------------------------------------------------------------- tracking


def test_closed_loop_reaches_the_target(arm, task, closed0):
    T = np_fk(arm, closed0.q[-1])
    assert np.linalg.norm(T[:3, 3] - np.array([9.6, 0.0, 3.0])) < 1e-6
    assert np_angle(np_rpy_xyz(-1.0, -0.5, -2.0) @ T[:3, :3].T) < 1e-6
    assert closed0.tracking_error.max() < 1e-3
    assert closed0.orientation_error.max() < 1e-3


def test_open_loop_drift_is_reported_and_exceeds_closed_loop(arm, open0, closed0):
    T = np_fk(arm, open0.q[-1])
    drift = np.linalg.norm(T[:3, 3] - np.array([9.6, 0.0, 3.0]))
    np.testing.assert_allclose(open0.tracking_error[-1], drift, rtol=1e-12)
    assert drift > 1e-4  # the open loop does drift (discretisation, docs/paper_reading.md §6) ...
    assert drift < 0.05  # ... but stays inside the paper's tracking threshold at w = 0
    assert open0.tracking_error.max() > 10 * closed0.tracking_error.max()
    assert open0.tracking_error[-1] > 100 * closed0.tracking_error[-1]


def test_open_loop_drift_is_first_order_in_the_cycle(arm, short_task):
    # Forward-Euler integration of the resolved rate: halving dt halves the final drift.
    e = [float(planning.plan_path(arm, short_task.replace(dt_s=dt), 0.0).tracking_error[-1])
         for dt in (0.05, 0.025)]
    assert 1.7 < e[0] / e[1] < 2.3, e


# ----------------------------------------------------------------------------- null-space term


def test_zero_weight_ignores_theta_tilde(arm, task, open0):
    tt = np.random.default_rng(1).uniform(-2, 2, size=7)
    p = tree_np(planning.plan_path(arm, task, 0.0, theta_tilde=tt))
    np.testing.assert_allclose(p.q, open0.q, rtol=0, atol=1e-14)


def test_weight_has_no_effect_at_theta_tilde(arm, short_task):
    # Hold task: the target is the start pose, so dx = 0 and q stays at q0; with theta_tilde = q0
    # the null-space term is -w (q - q0) = 0 for every w.
    q0 = short_task.q0
    T0 = np_fk(arm, q0)
    hold = short_task.replace(target_position=T0[:3, 3],
                              target_angles=np.asarray(geometry.matrix_to_rpy(T0[:3, :3])))
    a = tree_np(planning.plan_path(arm, hold, 0.0, theta_tilde=q0))
    b = tree_np(planning.plan_path(arm, hold, 0.3, theta_tilde=q0))
    np.testing.assert_allclose(a.q, np.broadcast_to(np.asarray(q0), a.q.shape), atol=1e-12)
    np.testing.assert_allclose(b.q, a.q, atol=1e-12)
    # With theta_tilde elsewhere the arm self-moves in its null space. The projected step leaves
    # the pose unchanged to first order, so (closed loop removing each cycle's residual) the pose
    # error is second order in the step: halving w quarters it, while the joints move a lot.
    errs = []
    for w in (0.005, 0.0025):
        c = tree_np(planning.plan_path(arm, hold, w, theta_tilde=np.zeros(7), mode="closed"))
        assert np.abs(c.q[-1] - c.q[0]).max() > 0.04
        errs.append((c.tracking_error.max(), c.orientation_error.max()))
    (p1, o1), (p2, o2) = errs
    assert p1 < 1e-4 and o1 < 1e-4
    assert 3.5 < p1 / p2 < 4.5 and 3.5 < o1 / o2 < 4.5, errs


def test_null_space_part_does_not_move_the_end_effector(arm, task, open_w):
    """dq(w) - dq(0) at the same q_k is (I - J+ J) h_k, and J times it vanishes (eq. 21)."""
    des = open_w.desired
    lam = 1e-4
    for k in range(0, 400, 25):
        q = open_w.q[k]
        J = np.asarray(geometric_jacobian(arm, jnp.asarray(q)))
        Jp = np.asarray(geometry.damped_pinv(jnp.asarray(J), lam))
        dx = np.concatenate([des.position[k + 1] - des.position[k],
                             np_log(des.rotation[k + 1] @ des.rotation[k].T)])
        d = (open_w.q[k + 1] - q) - Jp @ dx  # the increment with w minus the one without
        h = -W_SMALL * q  # theta_tilde = 0
        np.testing.assert_allclose(d, (np.eye(7) - Jp @ J) @ h, atol=1e-13)
        assert np.linalg.norm(d) > 1e-6
        # J (I - J+ J) h = lambda^2 (J J^T + lambda^2 I)^-1 J h for the damped J+: zero but for
        # the damping, |.| <= lambda^2 sigma_max / sigma_min^2 |h| (~1e-10 here, |d| ~ 1e-4).
        _, sv, Vt = np.linalg.svd(J)
        h_norm = np.linalg.norm(h)
        assert np.linalg.norm(J @ d) <= lam**2 * sv.max() / sv.min() ** 2 * h_norm + 1e-15
        # Independently of the library's pinv: d lies along J's SVD null vector, up to the damped
        # projector's leak into the range space, at most lambda^2 / sigma_min^2 of |h|.
        v = Vt[-1]
        np.testing.assert_allclose(d, (v @ d) * v, atol=2 * lam**2 / sv.min() ** 2 * h_norm)
        # The null-space step descends the cost |q - theta_tilde|^2 / 2 (gradient projection).
        assert q @ d < 0


def test_open_loop_error_changes_by_order_w(arm, task, open0):
    e0 = open0.tracking_error.max()
    de = [float(planning.plan_path(arm, task, w).tracking_error.max()) - e0 for w in (1e-5, 2e-5)]
    assert 0 < abs(de[0]) < 0.01 * e0  # small ...
    np.testing.assert_allclose(de[1] / de[0], 2.0, rtol=0.02)  # linear in w near 0


def test_standard_reading_moves_joint_2_toward_zero(open0, open_w, arm, task):
    # theta_tilde = 0: a small positive w pulls joint 2 (-170 deg at the start) toward 0.
    # (Only at the end: the projected step descends |q|^2 as a whole, and joint 2 first moves
    # away from 0 on this path.)
    assert abs(open_w.q[-1, 1]) < abs(open0.q[-1, 1]) - 1e-3
    neg = np.asarray(planning.plan_path(arm, task, -W_SMALL).q)
    assert abs(neg[-1, 1]) > abs(open0.q[-1, 1]) + 1e-3


def test_modified_reading_moves_only_joints_6_and_7(arm_mod, task):
    # Modified DH: axes 6 and 7 coaxial, null space [0,0,0,0,0,-1,1] / sqrt(2) (docs/paper_reading.md §1).
    # With the exact projector (damping 0) joints 1-5 cannot move.
    p0 = tree_np(planning.plan_path(arm_mod, task, 0.0, damping=0.0))
    p1 = tree_np(planning.plan_path(arm_mod, task, 0.01, damping=0.0))
    d = p1.q - p0.q
    np.testing.assert_allclose(d[:, :5], 0.0, atol=1e-9)
    np.testing.assert_allclose(d[:, 5], -d[:, 6], atol=1e-9)
    assert np.abs(d[:, 5]).max() > 0.1
    np.testing.assert_allclose(p1.null_space_trace, 1.0, atol=1e-9)
    # The default damped projector leaks lambda^2 / sigma^2 ~ 1e-8 of h into the range space.
    pd = tree_np(planning.plan_path(arm_mod, task, 0.01))
    np.testing.assert_allclose(pd.q[:, :5], p0.q[:, :5], atol=1e-6)


# ----------------------------------------------------------------------------- weight shapes


def test_weight_schedule_shapes(arm, short_task):
    s, n = short_task.cycles, 7
    w = np.linspace(0.0, 0.02, s)
    np.testing.assert_array_equal(np.asarray(planning.weight_schedule(w, s, n)),
                                  np.broadcast_to(w[:, None], (s, n)))
    np.testing.assert_array_equal(np.asarray(planning.weight_schedule(0.01, s, n)),
                                  np.full((s, n), 0.01))
    for bad in (np.zeros(s + 1), np.zeros(n), np.zeros((s, n + 1)), np.zeros((s, n, 1))):
        with pytest.raises(ValueError, match="weights"):
            planning.weight_schedule(bad, s, n)
        with pytest.raises(ValueError, match="weights"):
            planning.plan_path(arm, short_task, bad)
    with pytest.raises(ValueError, match="weights"):
        planning.plan_path(arm, short_task, np.full(s, np.nan))


def test_diagonal_W_equal_columns_is_scalar_per_cycle(arm, short_task):
    s = short_task.cycles
    w = np.linspace(0.0, 0.02, s)
    a = np.asarray(planning.plan_path(arm, short_task, w).q)
    b = np.asarray(planning.plan_path(arm, short_task, np.tile(w[:, None], (1, 7))).q)
    c = np.asarray(planning.plan_path(arm, short_task, np.full(s, 0.01)).q)
    d = np.asarray(planning.plan_path(arm, short_task, 0.01).q)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c, d)
    # A genuinely diagonal W differs from w I.
    Wd = np.tile(w[:, None], (1, 7))
    Wd[:, 1] *= 3.0
    e = np.asarray(planning.plan_path(arm, short_task, Wd).q)
    assert np.abs(e - a).max() > 1e-6


def test_h_unit_deg_is_rad_with_w_scaled(arm, short_task):
    # Module docstring: q in degrees inside h, the result applied as radians, so a weight w_deg
    # under h_unit="deg" acts as w_rad = w_deg * 180 / pi (w_deg = w_rad * pi / 180).
    w_deg = 1e-4
    a = np.asarray(planning.plan_path(arm, short_task, w_deg, h_unit="deg").q)
    b = np.asarray(planning.plan_path(arm, short_task, w_deg * 180.0 / math.pi).q)
    np.testing.assert_allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError, match="h_unit"):
        planning.plan_path(arm, short_task, 0.0, h_unit="grad")


def test_plan_path_validates(arm, short_task):
    with pytest.raises(ValueError, match="mode"):
        planning.plan_path(arm, short_task, 0.0, mode="ajar")
    with pytest.raises(ValueError, match="gain"):
        planning.plan_path(arm, short_task, 0.0, mode="closed", gain=2.5)
    with pytest.raises(ValueError, match="damping"):
        planning.plan_path(arm, short_task, 0.0, damping=-1.0)
    with pytest.raises(ValueError, match="theta_tilde"):
        planning.plan_path(arm, short_task, 0.0, theta_tilde=np.zeros(6))
    with pytest.raises(ValueError, match="q0"):
        planning.plan_path(arm, short_task.replace(q0=np.zeros(6)), 0.0)
    with pytest.raises(ValueError, match="target_position"):
        planning.plan_path(arm, short_task.replace(target_position=np.array([30.0, 0, 0])), 0.0)


# ----------------------------------------------------------------------------- gradients


def test_gradients_match_finite_differences(arm, short_task):
    """Reverse-mode derivatives of three scalars of the path (the final joint-2 angle, the sum of
    tracking errors, the constraint penalty) with respect to the weight schedule, the start
    configuration and the DH lengths ``a``, against central differences in random directions.
    One compiled jacrev for all of them (compiles dominate this file's run time)."""
    s = short_task.cycles
    rng = np.random.default_rng(2)
    # Tight speed limits so the penalty is active; unlimited joints (inf margins) must not
    # poison the gradient. Planning itself ignores qd_max.
    tight = arm.replace(qd_max=np.array([0.02, np.inf, 0.02, 0.02, np.inf, 0.02, 0.02]))

    def f(w, q0, a):
        # The DHRobot is rebuilt around a traced `a` (a pytree leaf). Differentiating with respect
        # to every leaf of the robot works too but triples the compile time of this test.
        robot = tight.replace(a=a)
        t = short_task.replace(q0=q0)
        p = planning.plan_path(robot, t, w, check=False)
        pen = planning.constraint_penalty(robot, planning.path_margins(robot, t, p),
                                          t.tracking_tolerance_m)
        return jnp.stack([p.q[-1, 1], jnp.sum(p.tracking_error), pen])

    w0 = jnp.asarray(0.01 + 0.005 * rng.standard_normal(s))
    q00 = jnp.asarray(short_task.q0)
    a = np.asarray(tight.a)
    jac = jax.jit(jax.jacrev(f, argnums=(0, 1, 2)))(w0, q00, jnp.asarray(a))
    jw, jq, jr = (np.asarray(g) for g in jac)
    assert jw.shape == (3, s) and jq.shape == (3, 7) and jr.shape == (3, 7)
    for g in jax.tree_util.tree_leaves(jac):
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(f(w0, q00, a)[2]) > 0  # the penalty is active
    assert np.abs(jw).min(axis=1).max() > 0

    def fd(perturb, eps=1e-6):
        # f un-jitted: plan_path's own compiled scan is reused, nothing new to compile.
        return (np.asarray(f(*perturb(eps))) - np.asarray(f(*perturb(-eps)))) / (2 * eps)

    for _ in range(3):
        v = rng.standard_normal(s)
        np.testing.assert_allclose(jw @ v, fd(lambda e: (w0 + e * v, q00, a)),
                                   rtol=1e-5, atol=1e-8)
        u = rng.standard_normal(7)
        np.testing.assert_allclose(jq @ u, fd(lambda e: (w0, q00 + e * u, a)),
                                   rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(jr @ u, fd(lambda e: (w0, q00, a + e * u)),
                                   rtol=1e-5, atol=1e-8)


def test_plan_path_differentiates_with_default_check(arm, short_task):
    # The optimiser differentiates plan_path(robot, task, w) with check left on: the
    # (concrete-only) input checks must neither trip over the tracer nor cut the gradient.
    def f(w):
        return planning.plan_path(arm, short_task, w).q[-1, 1]

    g = float(jax.grad(f)(0.01))
    eps = 1e-6
    fd = (float(f(0.01 + eps)) - float(f(0.01 - eps))) / (2 * eps)
    assert np.isfinite(g) and g != 0.0
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9)


# ----------------------------------------------------------------------------- no retracing


def test_plan_path_does_not_retrace(arm, task, open0, monkeypatch):
    traces = []
    real = planning.desired_path

    def counting(*args, **kwargs):  # called only while plan is being traced
        traces.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(planning, "desired_path", counting)
    size = planning.plan._cache_size() if hasattr(planning.plan, "_cache_size") else None
    rng = np.random.default_rng(3)
    for w in (rng.uniform(0, 1e-3, size=(400, 7)), rng.uniform(0, 1e-3, size=(400, 7)),
              rng.uniform(0, 1e-3, size=400), 2e-4):
        planning.plan_path(arm, task, w)
    planning.plan_path(arm, task, 1e-4, theta_tilde=np.ones(7), damping=1e-3)
    # Other input dtypes are cast, not traced anew.
    planning.plan_path(arm, task, np.float32(1e-4))
    planning.plan_path(arm, task, 1e-4, theta_tilde=[0] * 7)
    planning.plan_path(arm, task, np.zeros(400, dtype=np.float32),
                       theta_tilde=np.zeros(7, np.float32))
    assert traces == []
    if size is not None:
        assert planning.plan._cache_size() == size


# ----------------------------------------------------------------------------- divergence


@pytest.fixture(scope="module")
def diverged(arm, task):
    """The paper task planned with w = 1e6: the null-space term blows the joints up."""
    return planning.plan_path(arm, task, 1e6)


def test_diverged_path_first_bad_row(arm, task, diverged):
    q = np.asarray(diverged.q)
    row = planning.first_nonfinite_row(diverged)
    assert row is not None and 0 < row < q.shape[0]
    assert np.all(np.isfinite(q[:row])) and not np.all(np.isfinite(q[row]))
    # The tracking error of a NaN row is NaN, never 0 (a zero-safe norm must not eat NaN).
    assert np.isnan(np.asarray(diverged.tracking_error)[row])
    assert planning.first_nonfinite_row(planning.plan_path(arm, task, 0.0)) is None


def test_diverged_path_is_a_violation_of_every_constraint_shown_as_nan(arm, task, diverged):
    row = planning.first_nonfinite_row(diverged)
    # With an acceleration limit, so that every constraint of CONSTRAINTS has its margin.
    arm = arm.replace(qdd_max=np.full(7, 50.0))
    report = planning.constraint_report(arm, task, diverged)
    assert report  # never feasible
    for name in planning.CONSTRAINTS:
        mine = [v for v in report if v.constraint == name]
        assert mine, name
        rows = {c for v in mine for c in v.cycles}
        # margins of the velocity and torque constraints are per cycle (row - 1)
        assert row in rows or row - 1 in rows, name
        assert any(math.isnan(v.max_excess) for v in mine), name


# ----------------------------------------------------------------------------- constraints


def test_feasible_path_has_no_violations(arm, task, open0):
    assert planning.constraint_report(arm, task, open0) == []
    m = planning.path_margins(arm, task, open0)
    assert float(planning.constraint_penalty(arm, m, task.tracking_tolerance_m)) == 0.0
    assert m["angle"].shape == (401, 7) and m["velocity"].shape == (400, 7)
    assert m["torque"].shape == (400, 7) and m["tracking"].shape == (401,)


def test_velocity_violation_reported_with_joint_cycles_and_excess(arm, task, open0):
    speed = np.abs(open0.qd)
    peak = speed.max(axis=0)
    # One tight joint: joint 4 limited to half its peak speed, the others unlimited.
    qd_max = np.full(7, np.inf)
    qd_max[3] = 0.5 * peak[3]
    tight = arm.replace(qd_max=qd_max)
    report = planning.constraint_report(tight, task, open0)
    assert len(report) == 1
    v = report[0]
    assert (v.constraint, v.joint, v.unit) == ("velocity", 4, "rad/s")
    assert v.cycles == np.nonzero(speed[:, 3] > qd_max[3])[0].tolist()
    np.testing.assert_allclose(v.max_excess, peak[3] - qd_max[3], rtol=1e-12)
    # A uniform tiny limit: every joint faster than it, each with its own excess.
    lim = 0.05
    tiny = arm.replace(qd_max=np.full(7, lim))
    report = {r.joint: r for r in planning.constraint_report(tiny, task, open0)}
    assert sorted(report) == [j + 1 for j in range(7) if peak[j] > lim]
    for j, r in report.items():
        np.testing.assert_allclose(r.max_excess, peak[j - 1] - lim, rtol=1e-12)
        assert r.cycles == np.nonzero(speed[:, j - 1] > lim)[0].tolist()
    # The penalty is the scaled squared excess, summed (closed form from path.qd).
    expect = np.sum(np.maximum(speed - lim, 0.0) ** 2) / lim**2
    np.testing.assert_allclose(float(planning.constraint_penalty(
        tiny, planning.path_margins(tiny, task, open0), task.tracking_tolerance_m)), expect,
                               rtol=1e-10)


def test_acceleration_margin_only_with_an_acceleration_limit(arm, task, open0):
    # The paper arm states none: no acceleration margin (its torque margin still bounds qdd).
    assert "acceleration" not in planning.path_margins(arm, task, open0)
    # qdd by hand from q: backward differences of the per-cycle speed, from rest.
    q = np.asarray(open0.q)
    qd = np.diff(q, axis=0) / task.dt_s
    qdd = np.diff(np.concatenate([np.zeros((1, 7)), qd]), axis=0) / task.dt_s
    peak = np.abs(qdd).max(axis=0)
    lim = np.full(7, np.inf)
    lim[2] = 0.5 * peak[2]  # joint 3 limited to half its peak acceleration, the others free
    tight = arm.replace(qdd_max=lim)
    m = planning.path_margins(tight, task, open0)
    assert m["acceleration"].shape == (400, 7)
    assert np.all(np.isposinf(np.asarray(m["acceleration"])[:, [0, 1, 3, 4, 5, 6]]))
    report = planning.constraint_report(tight, task, open0)
    assert len(report) == 1
    v = report[0]
    assert (v.constraint, v.joint, v.unit) == ("acceleration", 3, "rad/s^2")
    assert v.cycles == np.nonzero(np.abs(qdd[:, 2]) > lim[2])[0].tolist()
    np.testing.assert_allclose(v.max_excess, peak[2] - lim[2], rtol=1e-9)
    # The penalty: the squared excess in units of the limit (the torque margin is met).
    expect = np.sum(np.maximum(np.abs(qdd[:, 2]) - lim[2], 0.0) ** 2) / lim[2] ** 2
    np.testing.assert_allclose(float(planning.constraint_penalty(tight, m, task.tracking_tolerance_m)),
                               expect, rtol=1e-8)
    # The all-constraint feasible interval includes it: w = 0 is now infeasible.
    iv = planning.feasible_interval(tight, task.replace(duration_s=2.0, accel_time_s=0.5))
    assert iv.low == iv.high == 0.0


# ----------------------------------------------------------------------------- feasible interval


@pytest.fixture(scope="module")
def interval(arm, task):
    return planning.feasible_interval(arm, task, constraints=("tracking",))


def _max_err(arm, task, w, **kw):
    return float(np.max(np.asarray(planning.plan_path(arm, task, w, **kw).tracking_error)))


def test_feasible_interval_brackets_the_threshold(arm, task, open0, interval):
    # The paper quotes w in [-3e-5, 3e-5]; that constant appears nowhere in the code: the interval
    # is searched for the 0.05 m threshold, and here checked by re-planning at its ends.
    thr = 0.05
    assert interval.threshold_m == thr
    assert interval.low < 0 < interval.high
    np.testing.assert_allclose(interval.baseline_error_m, open0.tracking_error.max(), rtol=1e-12)
    for end in (interval.low, interval.high):
        assert _max_err(arm, task, end) < thr
        assert _max_err(arm, task, end * (1 + 1e-3)) > thr


def test_feasible_interval_depends_on_the_threshold(arm, task, interval):
    tighter = planning.feasible_interval(arm, task, constraints=("tracking",), threshold_m=0.03)
    assert interval.low < tighter.low < 0 < tighter.high < interval.high
    assert _max_err(arm, task, tighter.high * (1 + 1e-3)) > 0.03


def test_feasible_interval_in_degrees_is_scaled(arm, task, interval):
    deg = planning.feasible_interval(arm, task, planning.PlanSettings(h_unit="deg"),
                                     constraints=("tracking",))
    # w_deg = w_rad * pi / 180 (module docstring), up to the search's relative tolerance.
    np.testing.assert_allclose(deg.low, interval.low * math.pi / 180, rtol=1e-3)
    np.testing.assert_allclose(deg.high, interval.high * math.pi / 180, rtol=1e-3)


def test_every_choice_of_constraints_shares_the_interval_search_program(arm, task, interval):
    # The tracking-only search (the fixture) compiled the batched planner; the all-constraint
    # search must reuse it, not compile a second vmapped planner.
    with lowered_programs() as lowered:
        every = planning.feasible_interval(arm, task)
    assert lowered() == 0
    # And it is the all-constraint interval: inside the tracking-only one, every constraint met
    # at its ends when re-planned, and some constraint broken just past an end that is not the
    # tracking one's.
    assert interval.low <= every.low < 0 < every.high <= interval.high
    for end in (every.low, every.high):
        assert planning.constraint_report(arm, task, planning.plan_path(arm, task, end)) == []
    inner = [e for e, t in ((every.low, interval.low), (every.high, interval.high)) if e != t]
    assert inner
    for end in inner:
        past = planning.plan_path(arm, task, end * (1 + 1e-3))
        assert planning.constraint_report(arm, task, past)
