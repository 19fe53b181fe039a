"""The accuracy indexes dP, dV, dF along a path (eq. 9-12, 18, 22, read as in docs/paper_reading.md §4).

Each index is rebuilt here from independent parts: the closed-form Jacobian of a planar 2-link
arm, roboticstoolbox-python's ``jacob0`` or ``jax.jacfwd`` of the end-effector position for the
paper arm, backward differences written as loops, and ``numpy.linalg.pinv``.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.accuracy import joint_errors as errors, indexes
from mrel_jax.arm import robots
from mrel_jax.arm.kinematics import ee_position, geometric_jacobian
from mrel_jax.arm.robot import DHRobot

L1, L2 = 1.0, 0.8
DT = 0.05


def _planar(I_r=(2.0, 0.5)):
    return DHRobot(a=np.array([L1, L2]), alpha=np.zeros(2), d=np.zeros(2), offset=np.zeros(2),
                   convention="standard", I_r=np.asarray(I_r))


def _planar_jacobian(q):
    """Closed form, rows [v; w] of a planar 2R arm in the base frame."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([
        [-L1 * s1 - L2 * s12, -L2 * s12],
        [L1 * c1 + L2 * c12, L2 * c12],
        [0.0, 0.0],
        [0.0, 0.0],
        [0.0, 0.0],
        [1.0, 1.0],
    ])


def _backward(err, dt):
    """dthetadot_k = (e_k - e_{k-1}) / dt, k = 1..s; dthetaddot_k with dthetadot_0 = 0."""
    s = err.shape[0] - 1
    qd = np.zeros((s, err.shape[1]))
    qdd = np.zeros_like(qd)
    for k in range(1, s + 1):
        qd[k - 1] = (err[k] - err[k - 1]) / dt
        prev = qd[k - 2] if k >= 2 else np.zeros(err.shape[1])
        qdd[k - 1] = (qd[k - 1] - prev) / dt
    return qd, qdd


def _expected(jac_fn, I_r, q_path, err, dt):
    qd, qdd = _backward(err, dt)
    dP, dV, dF = [], [], []
    for k in range(1, q_path.shape[0]):
        J = jac_fn(q_path[k])
        dP.append(J[:3] @ err[k])
        dV.append(J[:3] @ qd[k - 1])
        dF.append((np.linalg.pinv(J).T @ (I_r * qdd[k - 1]))[:3])
    return np.array(dP), np.array(dV), np.array(dF), qd, qdd


@pytest.fixture(scope="module")
def planar_case():
    rng = np.random.default_rng(1)
    s = 12
    q_path = np.cumsum(rng.normal(0, 0.05, (s + 1, 2)), axis=0) + np.array([0.4, 1.1])
    err = 1e-3 * (1.0 + rng.random((s + 1, 2)))
    return _planar(), q_path, err


def test_planar_indexes_match_closed_form(planar_case):
    robot, q_path, err = planar_case
    out = indexes.indexes(robot, jnp.asarray(q_path), jnp.asarray(err), DT)
    dP, dV, dF, qd, qdd = _expected(_planar_jacobian, np.array([2.0, 0.5]), q_path, err, DT)
    s = q_path.shape[0] - 1
    assert out.dP.shape == out.dV.shape == out.dF.shape == out.magnitudes.shape == (s, 3)
    np.testing.assert_allclose(np.asarray(out.dthetadot), qd, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(out.dthetaddot), qdd, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.dP), dP, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(out.dV), dV, rtol=1e-12, atol=1e-15)
    # The damped pseudo-inverse (lambda = 1e-4) differs from numpy's by O(lambda^2 / sigma^2).
    np.testing.assert_allclose(np.asarray(out.dF), dF, rtol=1e-6, atol=1e-9 * np.abs(dF).max())
    mags = np.stack([np.linalg.norm(x, axis=1) for x in (dP, dV, dF)], axis=1)
    np.testing.assert_allclose(np.asarray(out.magnitudes), mags, rtol=1e-6)


def test_planar_dP_by_hand_one_row():
    # q = (0, pi/2): the links point along x then y. A joint-1 error rotates the tip
    # (1, 0.8) about the base: dP = e1 * (-0.8, 1, 0); a joint-2 error moves it e2 * (-0.8, 0, 0).
    robot = _planar()
    q_path = jnp.asarray([[0.0, 0.0], [0.0, math.pi / 2]])
    e = jnp.asarray([[0.0, 0.0], [1e-3, 2e-3]])
    out = indexes.indexes(robot, q_path, e, DT)
    np.testing.assert_allclose(np.asarray(out.dP[0]), [-0.8e-3 - 1.6e-3, 1e-3, 0.0], atol=1e-15)
    # dV uses the backward difference of the error: (e_1 - e_0) / dt.
    np.testing.assert_allclose(np.asarray(out.dV[0]), np.asarray(out.dP[0]) / DT, rtol=1e-12)


def _rtb_paper_arm():
    import roboticstoolbox as rtb

    t = robots.PAPER_TABLE1
    links = [
        rtb.RevoluteDH(d=t["d"][i], a=t["a"][i], alpha=math.radians(t["alpha_deg"][i]),
                       offset=math.radians(t["offset_deg"][i]))
        for i in range(7)
    ]
    return rtb.DHRobot(links)


@pytest.fixture(scope="module")
def paper_case():
    robot = robots.paper_arm().replace(I_r=np.array([1.0, 2.0, 3.0, 0.5, 1.5, 0.7, 1.2]))
    rng = np.random.default_rng(2)
    s = 8
    q0 = np.radians([-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0])
    q_path = q0[None, :] + np.cumsum(rng.normal(0, 0.01, (s + 1, 7)), axis=0)
    err = np.asarray(errors.joint_std_along(errors.paper_error_model(), jnp.asarray(q_path)))
    return robot, q_path, err


def test_paper_arm_indexes_match_rtb(paper_case):
    pytest.importorskip("roboticstoolbox")
    robot, q_path, err = paper_case
    rtb_arm = _rtb_paper_arm()
    out = indexes.indexes(robot, jnp.asarray(q_path), jnp.asarray(err), DT)
    dP, dV, dF, _, _ = _expected(rtb_arm.jacob0, np.asarray(robot.I_r), q_path, err, DT)
    np.testing.assert_allclose(np.asarray(out.dP), dP, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out.dV), dV, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(np.asarray(out.dF), dF, rtol=1e-6, atol=1e-9 * np.abs(dF).max())
    np.testing.assert_allclose(np.asarray(out.magnitudes[:, 0]), np.linalg.norm(dP, axis=1),
                               rtol=1e-9)


def test_paper_arm_dP_matches_jacfwd_of_ee_position(paper_case):
    robot, q_path, err = paper_case
    out = indexes.indexes(robot, jnp.asarray(q_path), jnp.asarray(err), DT)
    Jv = jax.vmap(jax.jacfwd(lambda q: ee_position(robot, q)))(jnp.asarray(q_path[1:]))
    want = np.einsum("kij,kj->ki", np.asarray(Jv), err[1:])
    np.testing.assert_allclose(np.asarray(out.dP), want, rtol=1e-9, atol=1e-14)
    # First-order check against the kinematics itself: p(q + e) - p(q) ~ J_v e.
    k = 3
    q, e = jnp.asarray(q_path[k]), jnp.asarray(err[k])
    dp_fd = (ee_position(robot, q + 1e-3 * e) - ee_position(robot, q - 1e-3 * e)) / 2e-3
    np.testing.assert_allclose(np.asarray(out.dP[k - 1]), np.asarray(dp_fd), rtol=1e-5)


def test_passing_jacobian_is_the_same(paper_case):
    robot, q_path, err = paper_case
    q = jnp.asarray(q_path)
    J = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, q)
    a = indexes.indexes(robot, q, jnp.asarray(err), DT)
    b = indexes.indexes(robot, q, jnp.asarray(err), DT, jacobian=J)
    for name in ("dP", "dV", "dF", "magnitudes", "dthetadot", "dthetaddot"):
        np.testing.assert_allclose(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)),
                                   rtol=1e-12, atol=1e-300, err_msg=name)


def test_jacobian_shape_checked(paper_case):
    robot, q_path, err = paper_case
    q = jnp.asarray(q_path)
    J = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, q)
    with pytest.raises(ValueError, match="jacobian"):
        indexes.indexes(robot, q, jnp.asarray(err), DT, jacobian=J[1:])
    with pytest.raises(ValueError, match="joint_error"):
        indexes.indexes(robot, q, jnp.asarray(err[1:]), DT)


def test_indexes_gradient_matches_finite_differences(paper_case):
    # On the 7-joint arm (6 x 7 J, full rank): the planar arm's J is 6 x 2, tall, where the damped
    # pseudo-inverse's derivative is O(1 / lambda^2) in the missing directions. The force index
    # divides by dt^2, so the function is strongly curved: a small central-difference step.
    robot, q_path, err = paper_case
    wts = jnp.asarray([[1.0, 0.3, 0.01]])

    def f(q, e):
        return jnp.sum(indexes.indexes(robot, q, e, DT).magnitudes * wts)

    q, e = jnp.asarray(q_path), jnp.asarray(err)
    gq, ge = jax.grad(f, argnums=(0, 1))(q, e)
    rng = np.random.default_rng(5)
    for _ in range(3):
        dq = jnp.asarray(rng.normal(size=q.shape))
        de = jnp.asarray(1e-3 * rng.normal(size=e.shape))  # errors are ~1e-3 of the angles
        h = 1e-7
        fd = (f(q + h * dq, e + h * de) - f(q - h * dq, e - h * de)) / (2 * h)
        ad = jnp.sum(gq * dq) + jnp.sum(ge * de)
        assert float(ad) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)


def test_zero_error_gives_zero_indexes_and_finite_gradient(planar_case):
    robot, q_path, _ = planar_case
    e0 = jnp.zeros_like(jnp.asarray(q_path))
    out = indexes.indexes(robot, jnp.asarray(q_path), e0, DT)
    assert np.all(np.asarray(out.magnitudes) == 0.0)
    g = jax.grad(lambda e: jnp.sum(indexes.indexes(robot, jnp.asarray(q_path), e, DT).magnitudes))(e0)
    assert np.all(np.isfinite(np.asarray(g)))
