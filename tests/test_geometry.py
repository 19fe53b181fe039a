"""Rotations, SO(3) log/exp and the damped pseudo-inverse.

Oracles are independent of our code: rotations built from elementary matrices in numpy,
spatialmath's ``rpy2r`` / ``trlog``, scipy's matrix exponential, numpy's SVD and pinv, and finite
differences. The autodiff-hazard tests (identity, angle pi, gimbal lock, singular Jacobians) check
that gradients are finite where a naive formula gives NaN.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import roboticstoolbox as rtb
import scipy.linalg
from jax.test_util import check_grads
from spatialmath import SO3
from spatialmath.base import trlog

from mrel_jax.arm import geometry, kinematics, robots


# ------------------------------------------------------------------ independent references
def np_rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def np_ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def np_rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def np_skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def np_exp(w):
    # scipy's Pade matrix exponential: shares nothing with Rodrigues' formula.
    return scipy.linalg.expm(np_skew(np.asarray(w, dtype=np.float64)))


def np_log_closed_form(R):
    """Rotation vector by the textbook formulas; near pi the axis is R's eigenvector for 1."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(c)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return v
    if np.pi - theta < 1e-3:
        evals, evecs = np.linalg.eigh(0.5 * (R + R.T))
        axis = evecs[:, np.argmax(evals)]
        if axis @ v < 0:
            axis = -axis
        return theta * axis
    return theta / np.sin(theta) * v


def random_rotations(rng, n):
    out = []
    for _ in range(n):
        # QR of a Gaussian matrix with a sign fix: uniform on SO(3), independent of our code.
        Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
        Q = Q @ np.diag(np.sign(np.diag(Rr)))
        if np.linalg.det(Q) < 0:
            Q[:, 0] = -Q[:, 0]
        out.append(Q)
    return np.stack(out)


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def assert_finite(tree):
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf))), leaf


@functools.lru_cache(maxsize=None)
def _jitted_jacobians(f):
    # One compile per function for the whole session (op by op is slower for these graphs).
    return jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f))


def jac_all_modes(f, x):
    """Forward- and reverse-mode Jacobians of f at x (both must be finite in hazard tests)."""
    jf, jr = _jitted_jacobians(f)
    return jf(x), jr(x)


def fd_check(f, args, order=1):
    """check_grads with a float64-sized step."""
    check_grads(f, args, order=order, modes=("fwd", "rev"), eps=1e-6, atol=1e-7, rtol=1e-6)



class _Jitted:
    """The geometry functions, each jitted once for the session.

    Op-by-op dispatch compiles every primitive at every shape it meets, which for these small
    graphs costs more than one compile per function; the tests call these.
    """

    def __init__(self):
        for name in ("so3_log", "so3_exp", "rpy_to_matrix", "matrix_to_rpy", "damped_pinv",
                     "damped_pinv_and_chol", "matrix_to_euler_zyx", "euler_zyx_to_matrix",
                     "rotation_error", "skew", "safe_atan2"):
            setattr(self, name, jax.jit(getattr(geometry, name)))
        self.angles_to_matrix = jax.jit(geometry.angles_to_matrix, static_argnums=1)
        self.safe_norm = jax.jit(geometry.safe_norm, static_argnames="axis")


G = _Jitted()


def rtb_model(robot):
    link = rtb.RevoluteDH if robot.convention == "standard" else rtb.RevoluteMDH
    return rtb.DHRobot([link(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                        for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)])


def log_of_exp(w):
    return geometry.so3_log(geometry.so3_exp(w))


def rpy_round_trip(rpy):
    return geometry.matrix_to_rpy(geometry.rpy_to_matrix(rpy))


rpy_to_matrix_b = jax.jit(jax.vmap(G.rpy_to_matrix))
matrix_to_rpy_b = jax.jit(jax.vmap(G.matrix_to_rpy))
so3_exp_b = jax.jit(jax.vmap(G.so3_exp))
so3_log_b = jax.jit(jax.vmap(G.so3_log))


# ------------------------------------------------------------------ roll-pitch-yaw / Euler
def test_rpy_to_matrix_is_rz_ry_rx_built_independently():
    rng = np.random.default_rng(0)
    rpy = rng.uniform(-np.pi, np.pi, size=(200, 3))
    got = np.asarray(rpy_to_matrix_b(rpy))
    ref = np.stack([np_rz(y) @ np_ry(p) @ np_rx(r) for r, p, y in rpy])
    np.testing.assert_allclose(got, ref, atol=1e-14)


def test_rpy_to_matrix_matches_spatialmath_rpy():
    # spatialmath's order="zyx" (its default) is Rz(yaw) Ry(pitch) Rx(roll), i.e. our fixed-axis
    # X-Y-Z roll-pitch-yaw; its order="xyz" is a different rotation (Rx(yaw) Ry(pitch) Rz(roll)).
    rng = np.random.default_rng(1)
    for rpy in rng.uniform(-np.pi, np.pi, size=(20, 3)):
        ref = SO3.RPY(rpy, order="zyx").A
        np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(rpy)), ref, atol=1e-14)


def test_rpy_round_trip_on_random_angles():
    rng = np.random.default_rng(2)
    n = 500
    rpy = np.stack(
        [
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )
    back = np.asarray(matrix_to_rpy_b(rpy_to_matrix_b(rpy)))
    np.testing.assert_allclose(back, rpy, atol=1e-11)
    # And matrix -> angles -> matrix on uniformly random rotations.
    Rs = random_rotations(rng, 200)
    np.testing.assert_allclose(np.asarray(rpy_to_matrix_b(matrix_to_rpy_b(Rs))), Rs, atol=1e-12)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_matrix_to_rpy_at_gimbal_lock_reconstructs_the_rotation(pitch):
    rng = np.random.default_rng(3)
    for r, y in rng.uniform(-np.pi, np.pi, size=(20, 2)):
        R = np_rz(y) @ np_ry(pitch) @ np_rx(r)
        rpy = np.asarray(G.matrix_to_rpy(R))
        assert rpy[1] == pytest.approx(pitch, abs=1e-7)
        np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(rpy)), R, atol=1e-12)
    # Exactly locked (cos(pitch) entries exactly zero), as a hand-built matrix would be.
    Ry = np.array([[0.0, 0.0, np.sign(pitch)], [0.0, 1.0, 0.0], [-np.sign(pitch), 0.0, 0.0]])
    R = np_rz(0.4) @ Ry @ np_rx(-1.1)
    np.testing.assert_allclose(
        np.asarray(G.rpy_to_matrix(G.matrix_to_rpy(R))), R, atol=1e-14
    )


def test_euler_zyx_is_rpy_with_angles_reversed():
    rng = np.random.default_rng(4)
    for z, y, x in rng.uniform(-1.5, 1.5, size=(20, 3)):
        ref = np_rz(z) @ np_ry(y) @ np_rx(x)
        np.testing.assert_allclose(
            np.asarray(G.euler_zyx_to_matrix(jnp.array([z, y, x]))), ref, atol=1e-14
        )
        np.testing.assert_allclose(
            np.asarray(G.angles_to_matrix(jnp.array([z, y, x]), "euler_zyx")), ref,
            atol=1e-14,
        )
        np.testing.assert_allclose(
            np.asarray(G.angles_to_matrix(jnp.array([x, y, z]), "rpy_xyz")), ref,
            atol=1e-14,
        )
        np.testing.assert_allclose(
            np.asarray(G.matrix_to_euler_zyx(ref)), [z, y, x], atol=1e-12
        )


def test_angles_to_matrix_rejects_unknown_convention_naming_the_field():
    with pytest.raises(ValueError, match="orientation_convention"):
        geometry.angles_to_matrix(jnp.zeros(3), "zxz")


def test_skew_is_the_cross_product_matrix():
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(np.asarray(G.skew(jnp.asarray(a)) @ b), np.cross(a, b),
                               atol=1e-15)


# ------------------------------------------------------------------ SO(3) exp / log
def _rotation_vectors(rng):
    axes = np.stack([unit(v) for v in rng.normal(size=(12, 3))])
    # Each side of the small-angle and near-pi branch switches, and well inside each branch.
    angles = [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 9e-5, 1.1e-4, 1e-3, 0.3, 1.0, 2.5, np.pi - 1e-2,
              np.pi - 1.1e-3, np.pi - 9e-4, np.pi - 1e-4, np.pi - 1e-6]
    return np.stack([t * a for t in angles for a in axes])


def test_so3_exp_matches_matrix_exponential():
    w = _rotation_vectors(np.random.default_rng(6))
    got = np.asarray(so3_exp_b(w))
    ref = np.stack([np_exp(x) for x in w])
    np.testing.assert_allclose(got, ref, atol=1e-14)


def test_so3_log_inverts_exp_for_angles_below_pi():
    w = _rotation_vectors(np.random.default_rng(7))
    back = np.asarray(so3_log_b(so3_exp_b(w)))
    # Near pi the angle is ill-conditioned in the matrix entries (d theta / d tr R ~ 1/sin).
    np.testing.assert_allclose(back, w, atol=2e-8)
    far_from_pi = np.linalg.norm(w, axis=1) < np.pi - 1e-3
    np.testing.assert_allclose(back[far_from_pi], w[far_from_pi], atol=1e-13)
    # Small angles to full relative precision (a truncated series near 0 would show here).
    small = (np.linalg.norm(w, axis=1) > 0) & (np.linalg.norm(w, axis=1) < 1e-3)
    rel = np.linalg.norm(back[small] - w[small], axis=1) / np.linalg.norm(w[small], axis=1)
    assert rel.max() < 1e-13


def test_so3_log_agrees_with_spatialmath_trlog_and_closed_form():
    rng = np.random.default_rng(8)
    Rs = np.concatenate([random_rotations(rng, 100), np.stack([np_exp(x) for x in
                                                                _rotation_vectors(rng)])])
    got = np.asarray(so3_log_b(Rs))
    ref_closed = np.stack([np_log_closed_form(R) for R in Rs])
    np.testing.assert_allclose(got, ref_closed, atol=2e-8)
    for R, g in zip(Rs[:100], got[:100]):
        np.testing.assert_allclose(g, trlog(R, twist=True), atol=1e-10)


def test_so3_log_exactly_zero_angle_is_zero():
    np.testing.assert_array_equal(np.asarray(G.so3_log(jnp.eye(3))), np.zeros(3))


@pytest.mark.parametrize(
    "axis", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 2.0, 3.0], [-1.0, 1.0, 0.5]]
)
def test_so3_log_exactly_pi_recovers_axis_up_to_sign(axis):
    a = unit(axis)
    R = 2.0 * np.outer(a, a) - np.eye(3)  # rotation by exactly pi: R - R^T is exactly zero
    w = np.asarray(G.so3_log(R))
    assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-12)
    assert abs(unit(w) @ a) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(np.asarray(G.so3_exp(w)), R, atol=1e-13)


def test_rotation_error_takes_actual_to_desired():
    rng = np.random.default_rng(9)
    Ra, Rd = random_rotations(rng, 2)
    e = G.rotation_error(Rd, Ra)
    np.testing.assert_allclose(np_exp(np.asarray(e)) @ Ra, Rd, atol=1e-12)


# ------------------------------------------------------------------ gradient hazards
def test_so3_log_gradient_finite_and_correct_at_identity():
    jf, jr = jac_all_modes(G.so3_log, jnp.eye(3))
    assert_finite((jf, jr))
    # At the identity d log = vee(dR - dR^T) / 2, exactly.
    ref = np.zeros((3, 3, 3))
    for k, (i, j) in enumerate([(2, 1), (0, 2), (1, 0)]):
        ref[k, i, j], ref[k, j, i] = 0.5, -0.5
    np.testing.assert_allclose(np.asarray(jf), ref, atol=1e-15)
    np.testing.assert_allclose(np.asarray(jr), ref, atol=1e-15)


def test_so3_exp_gradient_finite_and_correct_at_zero():
    jf, jr = jac_all_modes(G.so3_exp, jnp.zeros(3))
    assert_finite((jf, jr))
    ref = np.stack([np_skew(e) for e in np.eye(3)], axis=-1)  # d exp(w)/dw at 0 = skew(e_k)
    np.testing.assert_allclose(np.asarray(jf), ref, atol=1e-15)
    np.testing.assert_allclose(np.asarray(jr), ref, atol=1e-15)
    # Second derivatives too: planners differentiate through exp of a small update.
    h = jax.jit(jax.hessian(lambda w: jnp.sum(geometry.so3_exp(w) * np.arange(9.0).reshape(3, 3))))
    assert_finite(h(jnp.zeros(3)))


@pytest.mark.parametrize("axis", [[1.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
def test_so3_log_gradient_finite_at_exactly_pi(axis):
    a = unit(axis)
    for R in (2.0 * np.outer(a, a) - np.eye(3), np_exp(np.pi * a)):
        assert_finite(jac_all_modes(G.so3_log, jnp.asarray(R)))
        assert_finite(jax.grad(lambda R: jnp.sum(G.so3_log(R) ** 2))(jnp.asarray(R)))
    # Through the exponential as well (a rotation-vector parametrisation hitting angle pi).
    assert_finite(jac_all_modes(log_of_exp, jnp.asarray(np.pi * a)))


@pytest.mark.parametrize("angle", [1e-10, 1e-6, 1e-3, 0.7, 2.0, np.pi - 1e-2, np.pi - 1e-5])
def test_log_of_exp_has_identity_jacobian_below_pi(angle):
    # log(exp(w)) = w for |w| < pi, so its Jacobian is I on every branch of so3_log.
    w = angle * unit([0.3, -1.0, 0.6])
    jf, jr = jac_all_modes(log_of_exp, jnp.asarray(w))
    tol = 1e-6 if angle > np.pi - 1e-3 else 1e-10
    np.testing.assert_allclose(np.asarray(jf), np.eye(3), atol=tol)
    np.testing.assert_allclose(np.asarray(jr), np.eye(3), atol=tol)


def test_so3_log_orientation_derivative_matches_finite_differences_near_pi():
    # Tangent directions R exp(h e_k) around a rotation within the near-pi branch.
    R0 = np_exp((np.pi - 2e-4) * unit([1.0, -2.0, 0.5]))
    for k in range(3):
        e = np.eye(3)[k]
        h = 1e-7
        fd = (np.asarray(G.so3_log(R0 @ np_exp(h * e)))
              - np.asarray(G.so3_log(R0 @ np_exp(-h * e)))) / (2 * h)
        jvp = jax.jvp(G.so3_log, (jnp.asarray(R0),), (jnp.asarray(R0 @ np_skew(e)),))[1]
        np.testing.assert_allclose(np.asarray(jvp), fd, atol=1e-5)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_matrix_to_rpy_gradient_finite_at_gimbal_lock(pitch):
    Ry_exact = np.array([[0.0, 0.0, np.sign(pitch)], [0.0, 1.0, 0.0],
                         [-np.sign(pitch), 0.0, 0.0]])
    for R in (np_rz(0.4) @ np_ry(pitch) @ np_rx(-1.1), np_rz(0.4) @ Ry_exact @ np_rx(-1.1)):
        assert_finite(jac_all_modes(G.matrix_to_rpy, jnp.asarray(R)))
    assert_finite(jac_all_modes(rpy_round_trip, jnp.array([-1.1, pitch, 0.4])))


def test_safe_helpers_have_zero_gradient_at_the_origin():
    g = jax.grad(lambda yx: G.safe_atan2(yx[0], yx[1]))(jnp.zeros(2))
    np.testing.assert_array_equal(np.asarray(g), np.zeros(2))
    g = jax.grad(G.safe_norm)(jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(g), np.zeros(3))
    # Tiny but non-zero inputs (squares underflow): the true value and a finite gradient.
    v = jnp.array([3e-200, 4e-200, 0.0])
    assert float(G.safe_norm(v)) == pytest.approx(5e-200, rel=1e-14)
    np.testing.assert_allclose(np.asarray(jax.grad(G.safe_norm)(v)), [0.6, 0.8, 0.0],
                               rtol=1e-14)
    yx = jnp.array([3e-200, 4e-200])
    assert float(G.safe_atan2(yx[0], yx[1])) == pytest.approx(np.arctan2(3.0, 4.0),
                                                                      rel=1e-14)
    g = jax.grad(lambda yx: G.safe_atan2(yx[0], yx[1]))(yx)
    np.testing.assert_allclose(np.asarray(g) * 25e-200, [4.0, -3.0], rtol=1e-12)
    # ... and an outer where that discards it (as matrix_to_rpy does at gimbal lock) gives 0.
    g = jax.grad(lambda yx: jnp.where(True, 0.0, G.safe_atan2(yx[0], yx[1])))(yx)
    np.testing.assert_array_equal(np.asarray(g), np.zeros(2))
    # Batched norm along an axis keeps the per-row semantics.
    M = jnp.array([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(G.safe_norm(M, axis=1)), [5.0, 0.0])
    np.testing.assert_allclose(np.asarray(G.safe_norm(M, axis=0)), [3.0, 4.0])


# ------------------------------------------------------------------ finite-difference checks
def test_rotation_gradients_match_finite_differences_at_generic_points():
    rng = np.random.default_rng(10)
    fd_check(G.rpy_to_matrix, (jnp.array([0.3, -0.4, 1.2]),))
    fd_check(G.so3_exp, (jnp.array([0.3, -0.4, 1.2]),))
    fd_check(G.so3_exp, (jnp.array([2e-3, -1e-3, 5e-4]),))
    R = random_rotations(rng, 1)[0]
    fd_check(G.matrix_to_rpy, (jnp.asarray(R),))
    fd_check(G.so3_log, (jnp.asarray(R),))
    fd_check(G.so3_log, (jnp.asarray(np_exp([0.02, 0.01, -0.03])),))


# ------------------------------------------------------------------ damped pseudo-inverse
def _wide(rng, m=6, n=7):
    return rng.normal(size=(m, n))


def test_damped_pinv_equals_svd_formula():
    rng = np.random.default_rng(11)
    J = _wide(rng)
    for lam in (1e-3, 0.3, 2.0):
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
        ref = Vt.T @ np.diag(s / (s**2 + lam**2)) @ U.T
        np.testing.assert_allclose(np.asarray(G.damped_pinv(J, lam)), ref, atol=1e-12)


def test_damped_pinv_right_inverse_error_is_damping_squared_over_sigma_squared():
    rng = np.random.default_rng(12)
    J = _wide(rng)
    smin = np.linalg.svd(J, compute_uv=False)[-1]
    for lam in (1e-4, 1e-2, 1e-1):
        err = np.abs(J @ np.asarray(G.damped_pinv(J, lam)) - np.eye(6)).max()
        bound = lam**2 / smin**2
        assert err <= bound
        # The damping really is applied: the error is of the size of the bound, not far below.
        assert err >= 1e-3 * bound


def test_damped_pinv_tends_to_moore_penrose_pinv():
    rng = np.random.default_rng(13)
    for J in (_wide(rng), _wide(rng, 3, 7), _wide(rng, 6, 6)):
        np.testing.assert_allclose(
            np.asarray(G.damped_pinv(J, 1e-8)), np.linalg.pinv(J), rtol=1e-9, atol=1e-11
        )


def test_null_space_projector_is_annihilated_by_J():
    rng = np.random.default_rng(14)
    J = _wide(rng)
    smin = np.linalg.svd(J, compute_uv=False)[-1]
    lam = 1e-4
    P = np.eye(7) - np.asarray(G.damped_pinv(J, lam)) @ J
    assert np.abs(J @ P).max() <= 10 * lam**2 / smin
    # And it is not trivially zero: it keeps the one null direction of J.
    n = np.linalg.svd(J)[2][-1]
    np.testing.assert_allclose(P @ n, n, atol=1e-7)


def test_damped_pinv_and_chol_factor_gives_manipulability():
    rng = np.random.default_rng(15)
    J = _wide(rng)
    lam = 1e-3
    Jp, L = G.damped_pinv_and_chol(J, lam)
    np.testing.assert_allclose(np.asarray(L @ L.T), J @ J.T + lam**2 * np.eye(6), atol=1e-12)
    np.testing.assert_allclose(float(jnp.prod(jnp.diagonal(L))),
                               np.sqrt(np.linalg.det(J @ J.T + lam**2 * np.eye(6))), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(Jp), np.asarray(G.damped_pinv(J, lam)))


def test_damped_pinv_gradient_finite_at_singular_matrices():
    rng = np.random.default_rng(16)
    B = rng.normal(size=(6, 4))
    C = rng.normal(size=(4, 7))
    J_rank4 = B @ C
    J_zero = np.zeros((6, 7))
    arm = robots.paper_arm("standard")
    q_sing = -np.asarray(arm.offset)  # all DH joint angles zero: the arm is stretched out
    # The arm's Jacobians from roboticstoolbox (kinematics has its own tests).
    J_arm = rtb_model(arm).jacob0(q_sing)
    assert np.linalg.svd(J_arm, compute_uv=False)[-1] < 1e-12  # the premise: J_arm singular
    J_mod = rtb_model(robots.paper_arm("modified")).jacob0(np.zeros(7))
    assert np.linalg.svd(J_mod, compute_uv=False)[-1] < 1e-12
    # The log-manipulability through the Cholesky factor, as a planner would differentiate it.
    grad_logdet = jax.jit(jax.grad(
        lambda J: jnp.sum(jnp.log(jnp.diagonal(geometry.damped_pinv_and_chol(J)[1])))))
    for J in (J_rank4, J_zero, J_arm, J_mod):
        assert_finite(jac_all_modes(G.damped_pinv, jnp.asarray(J)))
        assert_finite(grad_logdet(jnp.asarray(J)))
    # Through the kinematics: d/dq of the damped inverse at the singular arm configuration.
    w_q = rng.normal(size=(7, 6))

    def f(q):
        return jnp.sum(w_q * geometry.damped_pinv(kinematics.geometric_jacobian(arm, q)))

    assert_finite(jax.grad(f)(jnp.asarray(q_sing)))


def test_damped_pinv_gradient_matches_finite_differences():
    rng = np.random.default_rng(17)
    fd_check(lambda J: G.damped_pinv(J, 1e-2), (jnp.asarray(_wide(rng)),))
    # At a singular matrix with a damping large enough for finite differences to resolve.
    J = rng.normal(size=(6, 3)) @ rng.normal(size=(3, 7))
    fd_check(lambda J: G.damped_pinv(J, 0.3), (jnp.asarray(J),))


def test_damped_least_squares_is_the_minimum_norm_solution_and_the_pinv_step():
    from mrel_jax.arm import geometry as g

    rng = np.random.default_rng(8)
    J = rng.normal(size=(6, 7))
    e = rng.normal(size=6)
    dq, L = g.damped_least_squares(jnp.asarray(J), jnp.asarray(e), 0.0)
    np.testing.assert_allclose(np.asarray(dq), np.linalg.pinv(J) @ e, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(L @ L.T), J @ J.T, rtol=1e-12, atol=1e-12)
    dq_d, _ = g.damped_least_squares(jnp.asarray(J), jnp.asarray(e), 0.3)
    np.testing.assert_allclose(np.asarray(dq_d),
                               np.asarray(g.damped_pinv(jnp.asarray(J), 0.3)) @ e, rtol=1e-12)
    # Damped: the minimiser of |J dq - e|^2 + l^2 |dq|^2 (normal equations).
    np.testing.assert_allclose((J.T @ J + 0.09 * np.eye(7)) @ np.asarray(dq_d), J.T @ e,
                               rtol=1e-10, atol=1e-12)


def test_null_direction_spans_the_null_space_with_a_continuous_sign():
    from mrel_jax.arm import geometry as g

    rng = np.random.default_rng(9)
    J0, dJ = rng.normal(size=(6, 7)), rng.normal(size=(6, 7))
    prev = None
    for t in np.linspace(0.0, 1.0, 21):
        J = J0 + t * dJ
        v = np.asarray(g.null_direction(jnp.asarray(J)))
        np.testing.assert_allclose(J @ v, 0.0, atol=1e-12 * np.linalg.norm(v))
        assert np.linalg.norm(v) == pytest.approx(math.sqrt(np.linalg.det(J @ J.T)), rel=1e-10)
        if prev is not None:
            assert np.dot(v, prev) > 0  # no flip between neighbouring Jacobians
        prev = v
    with pytest.raises(ValueError, match=r"J: null_direction needs one redundant column"):
        g.null_direction(jnp.zeros((3, 7)))
