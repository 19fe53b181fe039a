"""Explanations (`beyond.explain`): the per-joint split of the linearised error variance, and the
sensitivity of path reliability to each joint's error level and to the DH parameters.

Expectations: Jacobian columns from roboticstoolbox, the planar 2-link arm's closed-form
Jacobian, and central finite differences of the reliability estimates with the robot rebuilt
(`robot.replace`) or the error levels rescaled. The paper-arm path is a fixed 20-row joint-space
interpolation (no planner: nothing here depends on how the path was made).
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import roboticstoolbox as rtb

from mrel_jax.accuracy import joint_errors as errors
from mrel_jax.beyond import explain
from mrel_jax.arm import robots
from mrel_jax.motion import tasks
from mrel_jax import reliability as rel
from mrel_jax.beyond import soft_reliability as sr
from mrel_jax.reliability import gaussian_ball
from mrel_jax.arm.robot import DHRobot

CYCLES = 20


@pytest.fixture(scope="module")
def arm_path():
    """Paper arm, a path from the paper's start moving every joint a few degrees, eq. 23 std, and
    a threshold at the path's median maximum error (plain Monte Carlo)."""
    robot = robots.paper_arm()
    q0 = np.asarray(tasks.paper_task().q0)
    u = np.linspace(0.0, 1.0, CYCLES)[:, None]
    q = q0[None, :] + u * np.radians([8.0, -6.0, 10.0, -7.0, 5.0, 4.0, 30.0])[None, :]
    std = np.asarray(errors.joint_std_along(errors.paper_error_model(), jnp.asarray(q)))
    mc = rel.monte_carlo(robot, q, std, [0.01], runs=2000, key=jax.random.key(4),
                         linearised=True)
    threshold = float(np.median(np.asarray(mc.max_error)))
    return robot, q, std, threshold


def rtb_arm(robot):
    return rtb.DHRobot([rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                        for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)])


def planar(l1=1.0, l2=0.6):
    return DHRobot(a=np.array([l1, l2]), alpha=np.zeros(2), d=np.zeros(2), offset=np.zeros(2),
                   name="planar2")


# --------------------------------------------------------------------------- contributions


def test_contributions_sum_and_match_covariance_trace(arm_path):
    robot, q, std, _ = arm_path
    c = explain.error_contributions(robot, q, std)
    assert c.variance.shape == (CYCLES,) and c.share.shape == (CYCLES, robot.n)
    np.testing.assert_allclose(c.share.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all(c.share >= 0)
    S = np.asarray(gaussian_ball.path_covariances(robot, q, std))
    np.testing.assert_allclose(c.variance, np.trace(S, axis1=1, axis2=2), rtol=1e-12)
    # Independently: sum_j s_j^2 |J_v[:, j]|^2 from roboticstoolbox's jacob0.
    model = rtb_arm(robot)
    per_joint = np.stack([std[k] ** 2 * np.sum(model.jacob0(q[k])[:3] ** 2, axis=0)
                          for k in range(CYCLES)])
    np.testing.assert_allclose(c.variance, per_joint.sum(axis=1), rtol=1e-10)
    np.testing.assert_allclose(c.share, per_joint / per_joint.sum(axis=1, keepdims=True),
                               rtol=1e-10, atol=1e-14)
    # (Joint 7 turns about the tool point: it moves the orientation only, a zero share.)
    np.testing.assert_allclose(c.mean_share, per_joint.sum(axis=0) / per_joint.sum(), rtol=1e-10,
                               atol=1e-14)


def test_planar_single_erring_joint_has_the_whole_share():
    robot = planar()
    q = np.array([[0.1, 0.5], [0.7, 1.3], [-0.4, 2.0]])
    std = np.array([[1e-3, 0.0]] * 3)
    c = explain.error_contributions(robot, q, std)
    np.testing.assert_allclose(c.share[:, 0], 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.share[:, 1], 0.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.mean_share, [1.0, 0.0], rtol=0, atol=1e-15)


def test_planar_equal_std_share_ratio_is_column_norm_ratio():
    # Planar 2-link: |J_1|^2 = l1^2 + l2^2 + 2 l1 l2 cos q2, |J_2|^2 = l2^2.
    l1, l2 = 1.0, 0.6
    robot = planar(l1, l2)
    q = np.array([[0.1, 0.5], [0.7, 1.3], [-0.4, 2.0], [1.0, -2.6]])
    std = np.full(q.shape, 2e-3)
    c = explain.error_contributions(robot, q, std)
    col1 = l1**2 + l2**2 + 2 * l1 * l2 * np.cos(q[:, 1])
    np.testing.assert_allclose(c.share[:, 0] / c.share[:, 1], col1 / l2**2, rtol=1e-12)
    np.testing.assert_allclose(c.variance, 4e-6 * (col1 + l2**2), rtol=1e-12)


def test_contributions_zero_std_and_bad_shapes():
    robot = planar()
    q = np.array([[0.1, 0.5], [0.7, 1.3]])
    c = explain.error_contributions(robot, q, np.zeros_like(q))
    assert np.all(c.variance == 0) and np.all(np.isfinite(c.share))
    assert np.all(np.isfinite(c.mean_share))
    with pytest.raises(ValueError, match="q_path, joint_std"):
        explain.error_contributions(robot, q, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="q_path, joint_std"):
        explain.error_contributions(robot, q[0], np.zeros(2))


# --------------------------------------------------------------------------- sensitivity


def _fd_dh(R_of_robot, robot, field, j, h):
    """Central difference of R w.r.t. robot.<field>[j], rebuilding the robot each side."""
    base = np.asarray(getattr(robot, field), dtype=float)
    plus, minus = base.copy(), base.copy()
    plus[j] += h
    minus[j] -= h
    return (R_of_robot(robot.replace(**{field: plus}))
            - R_of_robot(robot.replace(**{field: minus}))) / (2 * h)


def _check_sensitivity(sens, robot, R_of, h, rtol, atol):
    """d_log_std and every DH gradient against central differences of R_of(robot, std_scale)."""
    n = robot.n
    for j in range(n):
        up, dn = np.zeros(n), np.zeros(n)
        up[j], dn[j] = h, -h
        fd = (R_of(robot, np.exp(up)) - R_of(robot, np.exp(dn))) / (2 * h)
        assert sens.d_log_std[j] == pytest.approx(fd, rel=rtol, abs=atol), ("log_std", j)
    ones = np.ones(n)
    for field, got in (("a", sens.d_a), ("d", sens.d_d), ("alpha", sens.d_alpha),
                       ("offset", sens.d_offset)):
        for j in range(n):
            fd = _fd_dh(lambda r: R_of(r, ones), robot, field, j, h)
            assert got[j] == pytest.approx(fd, rel=rtol, abs=atol), (field, j, got[j], fd)


def test_calibration_sensitivity_gaussian_matches_finite_differences(arm_path):
    robot, q, std, thr = arm_path
    sens = explain.calibration_sensitivity(robot, q, std, thr)
    R_jit = jax.jit(lambda r, scale: gaussian_ball.path_reliability(r, q, std * scale[None, :], thr))

    def R_of(r, scale):
        return float(R_jit(r, jnp.asarray(scale)))

    assert sens.estimate == "gaussian"
    assert sens.reliability == pytest.approx(R_of(robot, np.ones(robot.n)), rel=1e-12)
    assert 0.1 < sens.reliability < 0.9
    # Larger errors lower the reliability; d_log_std sums to the response to scaling all.
    assert np.all(sens.d_log_std <= 0) and sens.d_log_std.sum() < 0
    _check_sensitivity(sens, robot, R_of, 1e-6, 1e-6, 1e-9)


def test_calibration_sensitivity_smoothed_with_given_draws(arm_path):
    robot, q, std, thr = arm_path
    draws = rel.standard_normal_draws(jax.random.key(9), 200, CYCLES, robot.n)
    width = 0.2 * thr
    sens = explain.calibration_sensitivity(robot, q, std, thr, estimate="smoothed", draws=draws,
                                           width_m=width)
    R_jit = jax.jit(lambda r, scale: sr.smoothed_reliability(
        r, q, std * scale[None, :], draws, thr, width_m=width))

    def R_of(r, scale):
        return float(R_jit(r, jnp.asarray(scale)))

    assert sens.estimate == "smoothed"
    assert sens.reliability == pytest.approx(R_of(robot, np.ones(robot.n)), rel=1e-12)
    # The default width is a tenth of the threshold.
    default = explain.calibration_sensitivity(robot, q, std, thr, estimate="smoothed",
                                              draws=draws)
    m = np.asarray(rel.max_position_error(robot, q, std, draws))
    assert default.reliability == pytest.approx(
        float(np.mean(1 / (1 + np.exp(-(thr - m) / (0.1 * thr))))), rel=1e-10)
    _check_sensitivity(sens, robot, R_of, 1e-6, 1e-5, 1e-8)


@pytest.mark.parametrize("kwargs, field", [
    (dict(estimate="exact"), "estimate"),
    (dict(threshold_m=0.0), "threshold_m"),
    (dict(threshold_m=-1e-3), "threshold_m"),
    (dict(estimate="smoothed"), "draws"),
    (dict(estimate="gaussian", sampling="systematic"), "sampling"),
    (dict(width_m=0.0), "width_m"),
    (dict(width_m=-1e-3), "width_m"),
    (dict(joint_std="short"), "q_path, joint_std"),
])
def test_calibration_sensitivity_bad_inputs_raise(arm_path, kwargs, field):
    robot, q, std, thr = arm_path
    kw = dict(threshold_m=thr)
    kw.update(kwargs)
    s = std[:-1] if kw.pop("joint_std", None) == "short" else std
    with pytest.raises(ValueError, match=field):
        explain.calibration_sensitivity(robot, q, s, kw.pop("threshold_m"), **kw)
