"""Joint error models (eq. 19, 23) and theta_tilde, the least-error angle inside the limits.

Expectations are worked out by hand from eq. 23 in degrees, or are the closed-form argmin of the
model clipped to the joint limits.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.accuracy import joint_errors as errors
from mrel_jax.arm import robots
from mrel_jax.arm.robot import DHRobot

DEG = math.pi / 180.0


def _limits_robot(q_min, q_max):
    """A robot that only carries joint limits (theta_tilde reads nothing else)."""
    n = len(q_min)
    z = np.zeros(n)
    return DHRobot(a=z, alpha=z, d=z, offset=z, q_min=np.asarray(q_min), q_max=np.asarray(q_max))


# --------------------------------------------------------------------------- eq. 23 by hand


@pytest.mark.parametrize(
    "theta_deg, std_deg",
    [
        (270.0, 0.035),  # 0.03 / 270^2 * 270^2 + 0.005
        (-270.0, 0.035),
        (0.0, 0.005),
        (135.0, 0.0125),  # 0.03 / 4 + 0.005
        (90.0, 0.03 / 9.0 + 0.005),
        (-27.0, 0.0003 + 0.005),  # 0.03 / 100 + 0.005
    ],
)
def test_paper_model_matches_eq23_by_hand(theta_deg, std_deg):
    m = errors.paper_error_model()
    got = float(m.std(jnp.asarray(theta_deg * DEG)))
    assert got == pytest.approx(std_deg * DEG, rel=1e-12), (theta_deg, got / DEG)


def test_quadratic_model_per_joint_fields_and_along_path():
    # Per-joint coefficients: joint i's std is its own quadratic in its own angle (separable).
    coeff = np.array([1e-6, 2e-6, 0.0])
    const = np.array([0.01, 0.0, 0.2])
    center = np.array([10.0, -20.0, 5.0])
    m = errors.QuadraticErrorModel(coeff, const, center)
    q_deg = np.array([[10.0, 0.0, 100.0], [40.0, -20.0, -100.0]])
    want_deg = coeff[None, :] * (q_deg - center[None, :]) ** 2 + const[None, :]
    got = np.asarray(errors.joint_std_along(m, jnp.asarray(q_deg * DEG)))
    # atol: compiled, q / DEG is q times 1 / DEG, so a std of exactly 0 comes out near 1e-39 rad.
    np.testing.assert_allclose(got, want_deg * DEG, rtol=1e-12, atol=1e-30)
    # Row 0 by hand: joint 1 at its centre -> 0.01 deg, joint 2 20 deg away -> 2e-6 * 400 deg.
    np.testing.assert_allclose(got[0] / DEG, [0.01, 8e-4, 0.2], rtol=1e-12)


# --------------------------------------------------------------------------- theta_tilde


def test_theta_tilde_quadratic_is_clipped_centre_paper_arm():
    robot = robots.paper_arm()  # limits +-270 deg
    centre_deg = np.array([10.0, -300.0, 300.0, 0.0, 269.0, -1000.0, -45.5])
    m = errors.QuadraticErrorModel(center_deg=centre_deg)
    tt = np.asarray(errors.theta_tilde(m, robot))
    want = np.clip(centre_deg, -270.0, 270.0) * DEG
    np.testing.assert_allclose(tt, want, rtol=0, atol=1e-6)
    # A centre outside the limits lands exactly on the limit (the grid end is kept).
    assert tt[1] == pytest.approx(-270.0 * DEG, abs=1e-12)
    assert tt[2] == pytest.approx(270.0 * DEG, abs=1e-12)


def test_theta_tilde_paper_model_is_zero():
    tt = np.asarray(errors.theta_tilde(errors.paper_error_model(), robots.paper_arm()))
    np.testing.assert_allclose(tt, np.zeros(7), atol=1e-6)


def test_theta_tilde_asymmetric_limits():
    # Limits not containing 0: eq. 23's minimum (0) is outside, the nearer limit wins.
    robot = _limits_robot([0.3, -2.0, -1.0], [1.5, -0.4, 2.5])
    tt = np.asarray(errors.theta_tilde(errors.paper_error_model(), robot))
    np.testing.assert_allclose(tt, [0.3, -0.4, 0.0], atol=1e-6)


def test_theta_tilde_function_model_sin_squared():
    # v(q) = 1 + sin(q - c)^2 is unimodal on (c - pi/2, c + pi/2); closed-form argmin c, clipped.
    c = np.array([0.2, -1.0, 2.0, 0.7])
    lo = np.array([c[0] - 1.0, c[1] + 0.3, c[2] - 1.3, c[3] - 0.5])
    hi = np.array([c[0] + 1.2, c[1] + 1.2, c[2] - 0.2, c[3] + 0.5])
    robot = _limits_robot(lo, hi)
    m = errors.FunctionErrorModel(lambda q, p: 1.0 + jnp.sin(q - p["c"]) ** 2, {"c": jnp.asarray(c)})
    tt = np.asarray(errors.theta_tilde(m, robot))
    np.testing.assert_allclose(tt, np.clip(c, lo, hi), atol=1e-6)
    # Joints 2 and 3 have their minimum at a limit.
    assert tt[1] == pytest.approx(lo[1], abs=1e-12)
    assert tt[2] == pytest.approx(hi[2], abs=1e-12)


def test_theta_tilde_function_model_piecewise_kink():
    # Non-smooth unimodal v: |q - c| + 0.1 (a V with its minimum at a kink, off the grid).
    c = np.array([0.123456789, -0.987654321, 3.0])
    robot = _limits_robot([-1.0, -2.0, -1.0], [1.0, 0.0, 1.0])
    m = errors.FunctionErrorModel(lambda q, p: jnp.abs(q - p) + 0.1, jnp.asarray(c))
    tt = np.asarray(errors.theta_tilde(m, robot))
    np.testing.assert_allclose(tt, [c[0], c[1], 1.0], atol=1e-9)


def test_theta_tilde_piecewise_minimum_at_limit():
    # Decreasing then flat beyond the upper limit: minimum at q_max for every joint.
    robot = _limits_robot([-1.0, 0.0], [0.5, 2.0])
    fn = lambda q, p: jnp.where(q < 3.0, 3.0 - q, 0.0) + 0.01  # noqa: E731
    tt = np.asarray(errors.theta_tilde(errors.FunctionErrorModel(fn), robot))
    np.testing.assert_allclose(tt, [0.5, 2.0], atol=1e-12)


# --------------------------------------------------------------------------- batching


def test_variance_reading_by_hand_and_one_compiled_program_for_both_readings():
    """eq. 23 read as a variance: std_deg = sqrt(v). The reading is a label (the leaf
    ``variance`` carries it), so one traced program serves both readings; its derivative is
    finite at v = 0 (sqrt0)."""
    q = jnp.asarray(np.array([270.0, 135.0, 0.0]) * DEG)
    std = errors.QuadraticErrorModel()
    var = errors.QuadraticErrorModel(reading="variance")
    np.testing.assert_allclose(np.asarray(var.std(q)),
                               np.sqrt([0.035, 0.0125, 0.005]) * DEG, rtol=1e-12)
    traces = []

    @jax.jit
    def f(m, q):
        traces.append(None)
        return m.std(q)

    np.testing.assert_allclose(np.asarray(f(std, q)), [0.035 * DEG, 0.0125 * DEG, 0.005 * DEG],
                               rtol=1e-12)
    np.testing.assert_allclose(np.asarray(f(var, q)), np.asarray(var.std(q)), rtol=1e-15)
    assert len(traces) == 1
    zero = errors.QuadraticErrorModel(1e-6, 0.0, 0.0, reading="variance")
    g = jax.grad(lambda c: zero.std(jnp.asarray([c]))[0])(0.0)
    assert np.isfinite(float(g))
    assert zero.to_dict()["reading"] == "variance" and "variance" not in zero.to_dict()


def test_batch_of_quadratic_models_vmaps():
    models = [
        errors.QuadraticErrorModel(1e-6, 0.005, 0.0),
        errors.QuadraticErrorModel(2e-6, 0.010, 30.0),
        errors.QuadraticErrorModel(5e-7, 0.001, -400.0),
    ]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)
    assert batch.const_deg.shape == (3,)
    q = jnp.asarray(np.array([0.1, -0.5, 1.0, 2.0, -3.0, 0.0, 4.0]))
    got = np.asarray(jax.vmap(lambda m: m.std(q))(batch))
    for i, (cf, k, c) in enumerate([(1e-6, 0.005, 0.0), (2e-6, 0.010, 30.0), (5e-7, 0.001, -400.0)]):
        want_deg = cf * (np.asarray(q) / DEG - c) ** 2 + k
        np.testing.assert_allclose(got[i], want_deg * DEG, rtol=1e-12)
    # theta_tilde over the batch: centres 0, 30 deg inside the limits; -400 deg clipped to -270.
    tt = np.asarray(jax.vmap(lambda m: errors.theta_tilde(m, robots.paper_arm()))(batch))
    np.testing.assert_allclose(tt, np.outer([0.0, 30.0, -270.0], np.ones(7)) * DEG, atol=1e-6)


def test_model_built_from_traced_coefficient():
    # A sensitivity study that builds the model inside vmap/grad from a traced coefficient.
    q = jnp.asarray(np.array([90.0, 0.0]) * DEG)

    def std0(const_deg):
        return errors.QuadraticErrorModel(1e-6, const_deg, 0.0).std(q)[0]

    ks = jnp.asarray([0.0, 0.005, 0.01])
    np.testing.assert_allclose(np.asarray(jax.vmap(std0)(ks)), (1e-6 * 8100 + np.asarray(ks)) * DEG,
                               rtol=1e-12)
    assert float(jax.grad(std0)(0.005)) == pytest.approx(DEG, rel=1e-12)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"const_deg": -0.001}, "const_deg"),
        ({"coeff_per_deg2": -1e-7}, "coeff_per_deg2"),
        ({"const_deg": [0.005, -1.0, 0.0]}, "const_deg"),
        ({"const_deg": float("inf")}, "const_deg"),
        ({"center_deg": float("nan")}, "center_deg"),
        ({"coeff_per_deg2": [1e-7, float("nan")]}, "coeff_per_deg2"),
        ({"center_deg": [[0.0, 1.0]]}, "center_deg"),
    ],
)
def test_quadratic_model_rejects_invalid(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field}:"):
        errors.QuadraticErrorModel(**kwargs)


def test_function_model_rejects_non_callable():
    with pytest.raises(ValueError, match=r"^fn:"):
        errors.FunctionErrorModel(0.005)
