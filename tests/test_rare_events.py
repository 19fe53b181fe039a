"""Rare-event estimators (`mrel_jax.rare_events`) against closed forms and plain Monte Carlo.

Closed forms come from a 2-link planar arm (a = 1.0, 0.8 m):
  * error on joint 2 only: the tool moves on a circle of radius 0.8 m about joint 2, so the
    exact error is ``2 * 0.8 * sin(|e| / 2)`` and the linearised one ``0.8 |e|``; a cycle fails
    iff ``|e| >= e*``, a 1-D Gaussian tail ``erfc(e* / (sigma sqrt 2))`` (white: independent
    cycles; systematic with constant std: one draw, every cycle the same; random walk: a
    Gaussian walk's exit probability, computed below by Gauss-Legendre transfer, an
    independent quadrature).
  * errors on both joints at q2 = acos(-0.8) with stds (sigma / 0.6, sigma / 0.8): the two
    Jacobian columns are orthogonal with lengths 0.6 and 0.8 m, so the linearised position
    error is isotropic in the plane and ``P(|e| >= l) = exp(-l^2 / (2 sigma^2))`` (chi-square, 2
    degrees of freedom): a ring of failure points, the hard case for a design-point proposal.
Closed-form checks use 99.9 % intervals (so 30-odd checks do not fail by chance); the nominal
95 % rate is checked separately by coverage over seeds.

Sizes are fixed across tests (4 planar cycles, 20 paper cycles, 1000 IS draws a chunk, 2000
subset draws a level) so that every jitted piece compiles once.
"""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erfc, erfcinv, ndtr

from mrel_jax.arm import robots
from mrel_jax.reliability import rare_events as rev
from mrel_jax.reliability import gaussian_ball
from mrel_jax.arm.kinematics import geometric_jacobian
from mrel_jax.reliability import max_position_error, monte_carlo
from mrel_jax.arm.robot import DHRobot

C_PLANAR = 4
SIGMA = 1e-3  # rad
TARGETS = [1e-3, 1e-6, 1e-9, 1e-12]
CONF = 0.999
LEVEL_SAMPLES = 2000


@pytest.fixture(scope="module")
def planar():
    return DHRobot(a=[1.0, 0.8], alpha=[0, 0], d=[0, 0], offset=[0, 0], convention="standard")


@pytest.fixture(scope="module")
def path_1d():
    """4 cycles, joint 2 only (constant std): the 1-D closed forms."""
    q = np.stack([np.linspace(0.3, 0.6, C_PLANAR), np.linspace(1.0, 1.3, C_PLANAR)], axis=1)
    s = np.tile([0.0, SIGMA], (C_PLANAR, 1))
    return q, s


@pytest.fixture(scope="module")
def path_iso():
    """4 cycles at the isotropic configuration: linearised error isotropic in the plane."""
    q = np.tile([0.4, math.acos(-0.8)], (C_PLANAR, 1))
    s = np.tile([SIGMA / 0.6, SIGMA / 0.8], (C_PLANAR, 1))
    return q, s


@pytest.fixture(scope="module")
def paper():
    """The paper arm on a 20-cycle smooth path from q0, std from eq. 23 (degrees in, rad out)."""
    robot = robots.paper_arm("standard")
    q0 = np.radians([-50, -170, 150, -60, 130, 170, 0])
    t = np.linspace(0.0, 1.0, 20)[:, None]
    wiggle = np.sin(np.pi * t * np.array([1, 0.5, 0.7, 1.2, 0.3, 0.9, 1.1])[None, :])
    q = q0[None, :] + np.radians(20.0) * wiggle * np.array([1, 1, -1, 1, -1, 0.5, 1])[None, :]
    deg = np.degrees(q)
    s = np.radians(0.03 / 270.0**2 * deg**2 + 0.005)
    return robot, q, s


def per_cycle(P, cycles=C_PLANAR):
    """Per-cycle probability p with 1 - (1 - p)^cycles = P."""
    return -math.expm1(math.log1p(-P) / cycles)


def l_exact_1d(p):
    """Threshold at which the exact 1-D cycle exceedance is p: e* from the tail, l = 1.6 sin."""
    e_star = SIGMA * math.sqrt(2.0) * erfcinv(p)
    return 1.6 * math.sin(0.5 * e_star), e_star


def rw_exit_probability(b, cycles, nodes=400):
    """P(max_k |S_k| >= b) for a standard Gaussian walk S_k, by first-exit transfer on
    Gauss-Legendre nodes: a sum of positive terms, accurate far into the tail."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    x, w = b * x, b * w

    def phi(t):
        return np.exp(-0.5 * t * t) / math.sqrt(2.0 * math.pi)

    f = phi(x)  # sub-density of the walk still inside after step 1
    P = 2.0 * ndtr(-b)
    for _ in range(1, cycles):
        P += np.sum(w * f * (ndtr(-(b - x)) + ndtr(-(b + x))))
        f = (phi(x[:, None] - x[None, :]) * (w * f)[None, :]).sum(axis=1)
    return P


def inside(est, truth):
    return est.ci_low <= truth <= est.ci_high


# ============================================================================ exact quadrature
@pytest.mark.parametrize("P", TARGETS)
def test_quadrature_matches_closed_forms(planar, path_1d, path_iso, P):
    p = per_cycle(P)
    q, s = path_1d
    l = 0.8 * SIGMA * math.sqrt(2.0) * erfcinv(p)
    est = rev.failure_probability(planar, q, s, l, sampling="white", linearised=True)
    assert est.method == "quadrature" and est.trustworthy
    assert abs(est.p_f / P - 1.0) < 1e-6
    assert inside(est, P)
    q, s = path_iso
    l = SIGMA * math.sqrt(-2.0 * math.log(p))
    est = rev.failure_probability(planar, q, s, l, sampling="white", linearised=True)
    assert abs(est.p_f / P - 1.0) < 1e-6
    assert inside(est, P)


def test_quadrature_is_differentiable(planar, path_1d):
    q, s = path_1d
    l = 0.8 * SIGMA * math.sqrt(2.0) * erfcinv(per_cycle(1e-8))
    x = l / (0.8 * SIGMA * math.sqrt(2.0))
    p = erfc(x)
    dp_dl = -2.0 / math.sqrt(math.pi) * math.exp(-x * x) / (0.8 * SIGMA * math.sqrt(2.0))
    want = C_PLANAR * (1.0 - p) ** (C_PLANAR - 1) * dp_dl
    gs, got = jax.jit(jax.grad(gaussian_ball.path_failure, argnums=(2, 3)))(
        planar, jnp.asarray(q), jnp.asarray(s), l)
    assert abs(float(got) / want - 1.0) < 1e-6
    assert np.all(np.isfinite(gs)) and np.all(np.asarray(gs)[:, 1] > 0)  # more error, more failure


# ================================================================= white, exact: per-cycle IS
@pytest.mark.parametrize("P", TARGETS)
def test_white_is_exact_kinematics_closed_form(planar, path_1d, P):
    q, s = path_1d
    l, _ = l_exact_1d(per_cycle(P))
    est = rev.failure_probability(planar, q, s, l, sampling="white", key=11, confidence=CONF)
    assert est.method == "is" and est.info["control_variate"]
    assert est.trustworthy and inside(est, P)
    assert abs(est.p_f / P - 1.0) < 1e-3  # the control variate leaves only the thin shell


def test_white_is_far_below_the_smallest_float_warns_of_nothing(planar, path_1d):
    # A threshold 41 standard deviations out: each cycle's FORM probability is about
    # exp(-840), below the smallest double, so the scaled linearised exceedance must be formed
    # in logs (as a product it overflowed to inf, with a RuntimeWarning, and 0 * inf was nan).
    q, s = path_1d
    l = 1.6 * math.sin(0.5 * 41.0 * SIGMA)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = rev.failure_probability(planar, q, s, l, sampling="white", method="is", key=3,
                                      skip_negligible=False)  # the bound would answer first
    assert est.method == "is"
    assert math.isfinite(est.p_f) and 0.0 <= est.p_f < 1e-300
    assert math.isfinite(est.ci_high) and est.ci_low <= est.p_f <= est.ci_high


@pytest.mark.parametrize("P", [1e-3, 1e-9])
def test_white_is_without_control_variate_on_a_ring(planar, path_iso, P):
    """Linearised, the per-cycle IS runs without the control variate: the mixture alone,
    on the isotropic (ring) case."""
    q, s = path_iso
    l = SIGMA * math.sqrt(-2.0 * math.log(per_cycle(P)))
    est = rev.failure_probability(planar, q, s, l, sampling="white", linearised=True,
                                  method="is", key=5, confidence=CONF)
    assert not est.info["control_variate"]
    assert inside(est, P) and est.diagnostic < 0.3


# =================================================================== systematic / random walk
@pytest.mark.parametrize("P", TARGETS)
def test_path_is_systematic_closed_form(planar, path_1d, P):
    q, s = path_1d
    l, _ = l_exact_1d(P)  # every cycle sees the same error: the path fails like one cycle
    est = rev.failure_probability(planar, q, s, l, sampling="systematic", method="is", key=3,
                                  confidence=CONF)
    assert est.trustworthy and inside(est, P)
    assert est.diagnostic <= 0.1 + 1e-12 or est.evaluations >= 20_000_000
    form = rev.form_estimate(planar, q, s, l, sampling="systematic")
    assert abs(form.p_f / P - 1.0) < 1e-8  # FORM is exact for a 1-D limit state


@pytest.mark.parametrize("P", [1e-3, 1e-6, 1e-12])
def test_subset_systematic_closed_form(planar, path_1d, P):
    q, s = path_1d
    l, _ = l_exact_1d(P)
    est = rev.failure_probability(planar, q, s, l, sampling="systematic", method="subset",
                                  key=4, level_samples=LEVEL_SAMPLES, confidence=CONF)
    assert est.method == "subset" and est.info["reached"]
    assert inside(est, P)
    # One intermediate level per decade below p0 = 0.1 (give or take the last one).
    assert abs(len(est.info["thresholds"]) - (-math.log10(P) - 1.0)) <= 1.0


@pytest.mark.parametrize("b", [4.0, 7.0])
def test_random_walk_closed_form(planar, path_1d, b):
    """b: exit level in increment stds; the last cycle's std is 2 sigma, so P ~ 1e-2, 1e-6."""
    q, s = path_1d
    P = rw_exit_probability(b, C_PLANAR)
    l = 1.6 * math.sin(0.5 * b * SIGMA)
    # Path IS only: subset simulation's random-walk model is the systematic one's algorithm
    # on another draw shape (checked on the paper arm against MC would add compile time only).
    est = rev.failure_probability(planar, q, s, l, sampling="random_walk", method="is", key=6,
                                  confidence=CONF)
    assert est.trustworthy and inside(est, P), (est.p_f, P)
    dp = rev.design_point(planar, q, s, l, sampling="random_walk")
    assert dp.cycle == C_PLANAR - 1  # the walk is widest at the end
    assert dp.beta == pytest.approx(b / math.sqrt(C_PLANAR), rel=1e-9)
    assert np.sqrt(np.sum(dp.z ** 2)) == pytest.approx(dp.beta, rel=1e-12)
    e_end = np.cumsum(s * dp.z, axis=0)[-1]  # the lifted draw reproduces the cycle's error
    assert np.allclose(e_end, dp.joint_error, rtol=0, atol=1e-15)


def test_interval_coverage_over_seeds(planar, path_1d):
    """95 % IS intervals (one estimation chunk each) cover the closed form at the nominal
    rate: 60 seeds, binomial(60, 0.95) has sd 1.7 hits, so >= 52 is a 3-sd tolerance."""
    q, s = path_1d
    P = 1e-4
    l, _ = l_exact_1d(P)
    hits = 0
    covs = []
    for seed in range(60):
        est = rev.failure_probability(planar, q, s, l, sampling="systematic", method="is",
                                      key=100 + seed, ce_iterations=1, target_cov=1.0)
        hits += inside(est, P)
        covs.append(est.diagnostic)
    assert hits >= 52, hits
    # ...and not by being vacuous: the stated CoV is that of the spread across seeds.
    assert 0.02 < np.mean(covs) < 0.15


# ============================================================================ design point / FORM
def test_design_point_closed_form(planar, path_1d, path_iso):
    q, s = path_1d
    l = 0.004
    lin = rev.design_point(planar, q, s, l, sampling="white", linearised=True)
    assert lin.beta == pytest.approx(l / (0.8 * SIGMA), rel=1e-12)
    ex = rev.design_point(planar, q, s, l, sampling="systematic")
    e_star = 2.0 * math.asin(l / 1.6)
    assert ex.beta == pytest.approx(e_star / SIGMA, rel=1e-10) and ex.converged
    assert np.allclose(np.abs(ex.z), [0.0, e_star / SIGMA], atol=1e-9)
    assert np.allclose(ex.joint_shares, [0.0, 1.0], atol=1e-12)
    assert np.allclose(ex.cycle_p_form, erfc(e_star / (SIGMA * math.sqrt(2.0))), rtol=1e-8)
    white = rev.form_estimate(planar, q, s, l, sampling="white")
    p = erfc(e_star / (SIGMA * math.sqrt(2.0)))
    assert white.p_f == pytest.approx(-math.expm1(C_PLANAR * math.log1p(-p)), rel=1e-8)
    q, s = path_iso
    ring = rev.design_point(planar, q, s, l, sampling="white", linearised=True)
    assert ring.beta == pytest.approx(l / SIGMA, rel=1e-10)


def test_design_point_paper_arm_is_nearest_failure(paper):
    robot, q, s = paper
    l = 0.014
    dp = rev.design_point(robot, q, s, l, sampling="systematic")
    assert dp.converged and dp.residual < 1e-6
    # Nearest: points just inside the sphere |z| < beta around z* do not fail.
    rng = np.random.default_rng(0)
    near = dp.z[None] + 0.3 * rng.standard_normal((500, 7))
    near *= (0.999 * dp.beta / np.linalg.norm(near, axis=1))[:, None]
    err = np.asarray(max_position_error(robot, q, s, jnp.asarray(np.vstack([dp.z, near])),
                                        "systematic"))
    assert err[0] == pytest.approx(l, rel=1e-8)  # z* is on the limit state
    assert np.max(err[1:]) < l
    assert np.isclose(np.sum(dp.joint_shares), 1.0) and 0 <= dp.cycle < q.shape[0]
    # beta near the linearised l / sigma_1 (the kinematics is nearly linear at these errors).
    J = np.asarray(jax.jit(jax.vmap(geometric_jacobian, in_axes=(None, 0)))(robot, q))[:, :3]
    sigma_1 = [np.linalg.svd(Jk * sk[None, :], compute_uv=False)[0] for Jk, sk in zip(J, s)]
    assert dp.beta == pytest.approx(l / max(sigma_1), rel=0.02)


# ============================================================================ paper arm vs plain MC
@pytest.mark.parametrize("sampling,l", [("white", 0.0085), ("systematic", 0.0075),
                                        ("random_walk", 0.027)])
def test_agreement_with_plain_monte_carlo(paper, sampling, l):
    robot, q, s = paper
    runs = 40_000
    mc = monte_carlo(robot, q, s, l, runs=runs, key=21, sampling=sampling)
    p_mc = 1.0 - float(mc.reliability[0])
    se_mc = math.sqrt(p_mc * (1.0 - p_mc) / runs)
    est = rev.failure_probability(robot, q, s, l, sampling=sampling, method="is", key=22)
    assert 1e-3 <= p_mc <= 2e-2 and est.trustworthy
    assert abs(est.p_f - p_mc) <= 3.3 * math.hypot(est.std_error, se_mc), (est.p_f, p_mc)
    assert est.evaluations < runs * q.shape[0]  # and cheaper than the MC it agrees with


def test_default_method_is_mc_when_not_rare(paper):
    robot, q, s = paper
    est = rev.failure_probability(robot, q, s, 0.01, sampling="random_walk", key=21,
                                  runs=40_000)
    assert est.method == "mc" and est.p_form > 0.02
    mc = monte_carlo(robot, q, s, 0.01, runs=40_000, key=21, sampling="random_walk")
    assert est.p_f == pytest.approx(1.0 - float(mc.reliability[0]), abs=1e-15)


def test_is_and_subset_agree_at_small_probability(paper):
    robot, q, s = paper
    l = 0.014  # P_f ~ 1e-8: beyond plain MC, two independent sampled methods
    a = rev.failure_probability(robot, q, s, l, sampling="systematic", method="is", key=31)
    b = rev.failure_probability(robot, q, s, l, sampling="systematic", method="subset", key=32,
                                level_samples=LEVEL_SAMPLES)
    assert a.trustworthy and 1e-10 < a.p_f < 1e-6
    assert b.info["reached"] and len(b.info["thresholds"]) >= 6
    # Subset simulation's interval is the conservative (fully correlated levels) one: Au-Beck's
    # CoV alone understates its spread over seeds (checked: |log ratio| / Au-Beck reached 4 sd).
    assert abs(math.log(a.p_f / b.p_f)) <= 3.3 * math.hypot(a.diagnostic, b.info["cov_upper"])
    assert a.ci_low <= b.ci_high and b.ci_low <= a.ci_high
    assert b.info["cov_upper"] >= b.diagnostic
    assert b.p_form == pytest.approx(a.p_form) and a.p_form < a.p_f  # FORM: one cycle only


# ============================================================================ flags and validation
def test_untrustworthy_estimates_are_flagged(planar, path_1d):
    q, s = path_1d
    l, _ = l_exact_1d(1e-9)
    est = rev.failure_probability(planar, q, s, l, sampling="systematic", method="subset",
                                  key=4, level_samples=LEVEL_SAMPLES, max_levels=2)
    assert not est.info["reached"] and not est.trustworthy
    assert est.ci_low <= 1e-9 <= est.ci_high  # the bound it returns still holds
    form = rev.form_estimate(planar, q, s, l, sampling="systematic")
    # FORM has no error estimate: its interval is the whole [0, 1], which holds its estimate.
    assert not form.trustworthy and (form.ci_low, form.ci_high) == (0.0, 1.0)


def test_validation(planar, path_1d):
    q, s = path_1d
    with pytest.raises(ValueError, match="method"):
        rev.failure_probability(planar, q, s, 0.004, method="nope")
    with pytest.raises(ValueError, match="quadrature"):
        rev.failure_probability(planar, q, s, 0.004, sampling="systematic", method="quadrature")
    with pytest.raises(ValueError, match="sampling"):
        rev.failure_probability(planar, q, s, 0.004, sampling="pink")
    with pytest.raises(ValueError, match="threshold_m"):
        rev.failure_probability(planar, q, s, -1.0)
    with pytest.raises(ValueError, match="joint_std"):
        rev.failure_probability(planar, q, s[:2], 0.004)
    for bad in ("abc", 1.5, True, np.zeros(3)):
        with pytest.raises(ValueError, match="key: must be a jax PRNG key"):
            rev.failure_probability(planar, q, s, 0.004, key=bad)


def test_methods_are_settings_objects_behind_one_protocol(planar, path_1d):
    q, s = path_1d
    with pytest.raises(ValueError, match=r"samples: not a setting of method 'subset'.*p0"):
        rev.failure_probability(planar, q, s, 0.004, method="subset", samples=10)
    with pytest.raises(ValueError, match=r"give settings in the method object"):
        rev.failure_probability(planar, q, s, 0.004, method=rev.Form(), runs=3)
    with pytest.raises(ValueError, match=r"p0: must be a finite number in \(0, 0\.5\]"):
        rev.SubsetSimulation(p0=0.7)
    with pytest.raises(ValueError, match=r"defensive: must be a finite number in \(0, 1\)"):
        rev.ImportanceSampling(defensive=1.5)
    with pytest.raises(ValueError, match=r"runs: must be an integer >= 1"):
        rev.PlainMonteCarlo(runs=0)
    assert rev.METHODS == ("quadrature", "is", "subset", "mc", "form")

    class Halves:
        """A method of one's own: anything with a name and estimate(problem, key)."""

        name = "halves"

        def estimate(self, problem, key):
            self.seen = problem
            return rev.FailureEstimate(0.5, 0.25, 0.75, self.name, 0, "cov", 0.0, False)

    m = Halves()
    est = rev.failure_probability(planar, q, s, 0.004, method=m, sampling="systematic",
                                  confidence=0.9)
    assert (est.p_f, est.method) == (0.5, "halves") and est.wall_s >= 0
    assert m.seen.sampling == "systematic" and m.seen.confidence == 0.9 and m.seen.l == 0.004
    np.testing.assert_array_equal(np.asarray(m.seen.q), q)


# ============================================================================ negligible P_f
def test_a_threshold_far_beyond_reach_answers_at_once_with_an_agreeing_interval(paper):
    """1e9 m once searched for 344 s and printed `< 1e-300 [-0, 0]`: now no method runs."""
    robot, q, s = paper
    for sampling in rev.SAMPLINGS:
        for linearised in (False, True):
            est = rev.failure_probability(robot, q, s, 1e9, sampling=sampling,
                                          linearised=linearised)
            assert est.method == "negligible" and est.evaluations == 0 and est.trustworthy
            assert est.p_f == 0.0 and not math.copysign(1.0, est.p_f) < 0  # no -0
            assert not math.copysign(1.0, est.ci_low) < 0
            assert 0.0 <= est.ci_low <= est.p_f <= est.ci_high < np.finfo(np.float64).tiny
            assert est.ci_high == math.exp(est.diagnostic)  # the top is the bound used
            assert rev.negligible(robot, q, s, 1e9, sampling=sampling, linearised=linearised)
    # Exact kinematics: beyond the workspace's diameter the failure is impossible, bound 0.
    exact = rev.failure_probability(robot, q, s, 1e9)
    assert exact.diagnostic == -math.inf and exact.ci_high == 0.0
    # The paper's threshold is not negligible: the bound leaves it to the estimators.
    assert not rev.negligible(robot, q, s, 0.03)


def test_the_failure_bound_bounds_the_exact_probability(paper, planar, path_1d):
    """exp(failure_bound) >= P_f where P_f is known: the quadrature (white, linearised; exact)
    on the paper arm over five decades, and the 1-D closed form on the planar arm."""
    robot, q, s = paper
    for l in (0.002, 0.005, 0.01, 0.02, 0.03):
        exact = float(gaussian_ball.path_failure(robot, jnp.asarray(q), jnp.asarray(s), l))
        bound = rev.failure_bound(robot, q, s, l, linearised=True)
        assert exact <= math.exp(bound) * (1 + 1e-9), (l, exact, bound)
    qp, sp = path_1d
    for P in (1e-3, 1e-9):
        l, _ = l_exact_1d(per_cycle(P))
        assert P <= math.exp(rev.failure_bound(planar, qp, sp, l)) * (1 + 1e-6)
        assert not rev.negligible(planar, qp, sp, l)


def test_form_and_is_at_a_huge_threshold_give_zero_not_one(paper):
    """The design-point ray diverged at 1e9 m (NaN points, beta 0, FORM P_f = 1 beside R = 1);
    run without the bound, each method must say 0, inside its interval."""
    robot, q, s = paper
    for method in ("form", "is", "quadrature"):
        est = rev.failure_probability(robot, q, s, 1e9, method=method, skip_negligible=False,
                                      linearised=method == "quadrature")
        assert est.method == method
        assert est.p_f == 0.0 and not math.copysign(1.0, est.p_f) < 0, est
        assert 0.0 <= est.ci_low <= est.p_f <= est.ci_high <= 1.0, est
        assert est.beta >= 1e3 - 1e-9 or method == "quadrature", est.beta
    form = rev.form_estimate(robot, q, s, 1e9)
    assert form.p_f == 0.0 and form.beta >= 1e3 - 1e-9
    dp = rev.design_point(robot, q, s, 1e9)
    assert dp.beta >= 1e3 - 1e-9 and dp.p_form == 0.0


def test_a_method_returning_nan_or_an_estimate_outside_its_interval_is_refused(planar, path_1d):
    q, s = path_1d

    class Fixed:
        name = "fixed"

        def __init__(self, p, lo, hi):
            self.values = (p, lo, hi)

        def estimate(self, problem, key):
            return rev.FailureEstimate(*self.values, self.name, 0, "cov", 0.0, False)

    for values in ((0.5, 0.6, 0.7), (0.5, 0.1, 0.4), (math.nan, 0.0, 1.0), (0.1, 0.0, 1.5)):
        with pytest.raises(FloatingPointError, match="method 'fixed'"):
            rev.failure_probability(planar, q, s, 0.004, method=Fixed(*values))
    est = rev.failure_probability(planar, q, s, 0.004, method=Fixed(-0.0, -0.0, 0.0))
    assert math.copysign(1.0, est.p_f) > 0 and math.copysign(1.0, est.ci_low) > 0


def test_max_possible_error_bounds_every_pair_of_configurations():
    """No two configurations' end points are farther apart than max_possible_error_m (random
    pairs within the joint ranges, DH and chain arms), the bound is attained by a planar arm
    (stretched out, turned half a circle: 2 (L1 + L2)), and the lever arms bound every
    perturbation |p(q + e) - p(q)| <= sum_j R_j |e_j|."""
    from mrel_jax.arm.kinematics import ee_position
    from mrel_jax.reliability import bounds, max_possible_error_m

    rng = np.random.default_rng(0)
    for robot in (robots.paper_arm(), robots.paper_arm("modified"), robots.panda(),
                  robots.iiwa14()):
        lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
        Q = rng.uniform(lo, hi, size=(2000, robot.n))
        P = np.asarray(jax.vmap(lambda x: ee_position(robot, x))(jnp.asarray(Q)))
        D = max_possible_error_m(robot)
        far = np.max(np.linalg.norm(P[:1000] - P[1000:], axis=1))
        assert far <= D, (robot.name, far, D)
        E = rng.normal(scale=0.3, size=Q.shape)
        Pe = np.asarray(jax.vmap(lambda x: ee_position(robot, x))(jnp.asarray(Q + E)))
        moved = np.linalg.norm(Pe - P, axis=1)
        assert np.all(moved <= np.abs(E) @ bounds.lever_arms_m(robot) + 1e-12), robot.name
    planar = DHRobot(a=[1.0, 0.8], alpha=[0, 0], d=[0, 0], offset=[0, 0])
    assert max_possible_error_m(planar) == pytest.approx(3.6)
    pa = np.asarray(ee_position(planar, jnp.asarray([0.0, 0.0])))
    pb = np.asarray(ee_position(planar, jnp.asarray([math.pi, 0.0])))
    assert np.linalg.norm(pa - pb) == pytest.approx(3.6)
    with pytest.raises(ValueError, match="robot"):
        max_possible_error_m("arm")
