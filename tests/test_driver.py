"""The Monte Carlo estimators (`mrel_jax.reliability.driver`, eq. 1-3): closed forms, interval
coverage, the linearised twin, validation, chunking, progress, studies, the multi-index summary,
curves and the result type.

Expectations come from first principles (a planar two-link arm whose error on joint 2 moves the
tip by exactly 2 L2 |sin(e/2)|), from scipy (test-only) and from brute-force loops. The kernels
under the estimators are in test_kernels.py.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.special
import scipy.stats

from mrel_jax import reliability as rel

from _arms import L2, planar, spatial3
from _oracles import lowered_programs

def planar_path(cycles, std2):
    """q (cycles, 2) arbitrary (the error does not depend on it) and std on joint 2 only."""
    k = np.arange(cycles)
    q = np.stack([0.3 + 0.1 * k, -0.5 + 0.2 * np.sin(k)], axis=1)
    std = np.zeros((cycles, 2))
    std[:, 1] = std2
    return q, std


def p_cycle(l, sigma):
    """P(2 L2 |sin(e/2)| < l) for e ~ N(0, sigma^2): |e| < x0 = 2 arcsin(l / (2 L2))."""
    x0 = 2 * np.arcsin(l / (2 * L2))
    return scipy.special.erf(x0 / (sigma * math.sqrt(2)))


CYCLES = 6  # one path length for the planar tests, so they share compiled kernels


SIGMA = 0.05 * (1 + 0.5 * np.sin(np.arange(CYCLES)))  # rad, joint 2, varying over the cycles


@pytest.fixture(scope="module")
def systematic_1e5():
    q, std = planar_path(CYCLES, SIGMA)
    return rel.monte_carlo(planar(), q, std, [0.02, 0.04, 0.07], runs=100_000, key=1,
                           sampling="systematic", confidence=0.999)


def assert_inside(res, truth):
    truth = np.asarray(truth)
    lo, hi = np.asarray(res.ci_low), np.asarray(res.ci_high)
    assert np.all(lo <= truth) and np.all(truth <= hi), (lo, np.asarray(res.reliability), hi, truth)


# ============================================================================ draws
@pytest.mark.parametrize("sampling", rel.SAMPLINGS)
def test_key_equals_its_draws_and_same_key_same_result(sampling):
    robot = spatial3()
    q = np.random.default_rng(0).uniform(-1, 1, (5, 3))
    std = np.full((5, 3), 0.05)
    a = rel.monte_carlo(robot, q, std, 0.1, runs=300, key=jax.random.key(5), sampling=sampling)
    b = rel.monte_carlo(robot, q, std, 0.1, runs=300, key=jax.random.key(5), sampling=sampling)
    c = rel.monte_carlo(robot, q, std, 0.1, runs=300, key=jax.random.key(6), sampling=sampling)
    z = rel.standard_normal_draws(jax.random.key(5), 300, 1 if sampling == "systematic" else 5, 3)
    d = rel.monte_carlo(robot, q, std, 0.1, draws=z[:, 0] if sampling == "systematic" else z,
                        sampling=sampling)
    np.testing.assert_array_equal(np.asarray(a.max_error), np.asarray(b.max_error))
    assert not np.allclose(np.asarray(a.max_error), np.asarray(c.max_error))
    np.testing.assert_allclose(np.asarray(a.max_error), np.asarray(d.max_error), rtol=0, atol=1e-12)


# ============================================================================ closed forms
def test_closed_forms_systematic_and_white(systematic_1e5):
    cycles, runs, sigma = CYCLES, 100_000, SIGMA
    q, std = planar_path(cycles, sigma)
    l = np.array([0.02, 0.04, 0.07])
    # Systematic: e_k = sigma_k z, so the worst cycle is the largest sigma: R = p(sigma_max).
    sy = systematic_1e5
    assert_inside(sy, p_cycle(l, sigma.max()))
    # Its linearised twin: L2 |e| < l, R = erf(l / (L2 sigma_max sqrt 2)).
    lin_truth = scipy.special.erf(l / (L2 * sigma.max() * math.sqrt(2)))
    k = np.round(np.asarray(sy.linearised_reliability) * runs).astype(int)
    lo, hi = rel.clopper_pearson(k, runs, 0.999)
    assert np.all(np.asarray(lo) <= lin_truth) and np.all(lin_truth <= np.asarray(hi))
    # White: independent cycles, R = prod_k p(sigma_k); identical cycles give p^s.
    wh = rel.monte_carlo(planar(), q, std, l, runs=runs, key=2, sampling="white", confidence=0.999)
    assert_inside(wh, np.prod([p_cycle(l, s) for s in sigma], axis=0))
    q, std = planar_path(cycles, np.full(cycles, 0.04))
    wh = rel.monte_carlo(planar(), q, std, l, runs=runs, key=3, sampling="white", confidence=0.999)
    assert_inside(wh, p_cycle(l, 0.04) ** cycles)


def test_closed_form_random_walk_two_cycles():
    s0, s1 = 0.04, 0.03
    q, std = planar_path(2, np.array([s0, s1]))
    l = np.array([0.03, 0.05])
    res = rel.monte_carlo(planar(), q, std, l, runs=100_000, key=4, sampling="random_walk",
                          confidence=0.999)
    truth = []
    for li in l:
        x0 = 2 * np.arcsin(li / (2 * L2))
        # e0 = s0 z0, e1 = e0 + s1 z1: P(|e0| < x0, |e1| < x0) by one quadrature over e0.
        f = lambda a: (scipy.stats.norm.pdf(a, scale=s0)
                       * (scipy.stats.norm.cdf((x0 - a) / s1) - scipy.stats.norm.cdf((-x0 - a) / s1)))
        truth.append(scipy.integrate.quad(f, -x0, x0, epsabs=1e-13)[0])
    assert_inside(res, truth)


# ============================================================================ intervals
def test_interval_coverage_has_power():
    cycles, sigma, runs, seeds = CYCLES, 0.05, 200, 400
    q, std = planar_path(cycles, np.full(cycles, sigma))
    x0 = sigma * math.sqrt(2) * scipy.special.erfinv(0.9 ** (1 / cycles))
    l = 2 * L2 * math.sin(x0 / 2)
    truth = p_cycle(l, sigma) ** cycles  # 0.9
    covered, successes = 0, []
    for seed in range(seeds):
        res = rel.monte_carlo(planar(), q, std, l, runs=runs, key=seed)
        covered += int(res.ci_low[0] <= truth <= res.ci_high[0])
        successes.append(int(res.successes[0]))
    bound = 0.95 * seeds - 3 * math.sqrt(seeds * 0.05 * 0.95)
    assert covered >= bound
    # A 50% interval in the same check must fail: the check can tell a wrong interval apart.
    lo, hi = map(np.asarray, rel.clopper_pearson(np.array(successes), runs, confidence=0.5))
    assert np.sum((lo <= truth) & (truth <= hi)) < bound


# ============================================================================ linearisation
def test_linearised_vs_exact_two_link():
    q, std = planar_path(CYCLES, np.full(CYCLES, 1e-6))
    tiny = rel.monte_carlo(planar(), q, std, 1e-6, runs=1000, key=0)
    np.testing.assert_allclose(np.asarray(tiny.max_error), np.asarray(tiny.linearised_max_error),
                               rtol=1e-9)
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.5))
    big = rel.monte_carlo(planar(), q, std, [0.2, 0.5, 1.0], runs=1000, key=0)
    exact, lin = np.asarray(big.max_error), np.asarray(big.linearised_max_error)
    # 2 L2 |sin(e/2)| < L2 |e|: the chord is shorter than the arc, run by run.
    assert np.all(exact < lin)
    diff = np.asarray(big.linearisation_difference)
    assert np.all(diff >= 0) and diff.max() > 0.01
    # And the linearised flag gives the linearised maxima themselves.
    flagged = rel.monte_carlo(planar(), q, std, 0.5, runs=1000, key=0, linearised=True)
    np.testing.assert_allclose(np.asarray(flagged.max_error), lin, rtol=1e-12)
    assert flagged.linearised_max_error is None


# ============================================================================ validation
def _good():
    q, std = planar_path(4, np.full(4, 0.05))
    return dict(robot=planar(), q_path=q, joint_std=std, thresholds=0.05, runs=10)


def _bad_cases():
    q, std = planar_path(4, np.full(4, 0.05))
    neg = std.copy()
    neg[2, 1] = -0.01
    nan_q = q.copy()
    nan_q[1, 0] = np.nan
    inf_std = std.copy()
    inf_std[0, 1] = np.inf
    z = np.zeros((10, 4, 2))
    z_nan = z.copy()
    z_nan[3, 2, 1] = np.nan
    return [
        (dict(q_path=q[:, :1]), r"q_path.*\(cycles, 2\)"),
        (dict(q_path=q[0]), r"q_path.*\(cycles, 2\)"),
        (dict(joint_std=std[:-1]), r"joint_std.*as q_path"),
        (dict(joint_std=neg), r"joint_std.*>= 0"),
        (dict(q_path=nan_q), r"q_path.*finite"),
        (dict(joint_std=inf_std), r"joint_std.*finite"),
        (dict(thresholds=0.0), r"thresholds.*> 0"),
        (dict(thresholds=[0.1, -1.0]), r"thresholds.*> 0"),
        (dict(thresholds=[]), r"thresholds.*non-empty"),
        (dict(thresholds=np.nan), r"thresholds.*finite"),
        (dict(runs=0), r"runs.*>= 1"),
        (dict(runs=2.5), r"runs.*integer >= 1"),
        (dict(runs=True), r"runs.*integer >= 1"),
        (dict(runs=None), r"runs.*>= 1"),
        (dict(sampling="pink"), r"sampling.*one of.*systematic.*white.*random_walk"),
        (dict(runs=None, draws=np.zeros((10, 3, 2))), r"draws.*\(runs, 4, 2\)"),
        (dict(runs=None, draws=np.zeros((10, 2))), r"draws.*\(runs, 4, 2\)"),
        (dict(runs=None, draws=z_nan), r"draws.*finite"),
        (dict(runs=11, draws=z), r"runs.*match"),
        (dict(runs=None, draws=z, key=1), r"key.*not both"),
        (dict(chunk_size=0), r"chunk_size.*>= 1"),
        (dict(confidence=1.5), r"confidence.*\(0, 1\)"),
        (dict(key="seed"), r"key.*PRNG key"),
        (dict(progress="yes"), r"progress"),
    ]


@pytest.mark.parametrize("change,message", _bad_cases())
def test_bad_input_raises_before_computing(change, message):
    kw = _good()
    kw.update(change)
    args = (kw.pop("robot"), kw.pop("q_path"), kw.pop("joint_std"), kw.pop("thresholds"))
    with lowered_programs() as lowered, pytest.raises(ValueError, match=message):
        rel.monte_carlo(*args, **kw)
    assert lowered() == 0  # nothing traced, let alone run


def test_bad_input_other_entry_points():
    g = _good()
    args = (g["robot"], g["q_path"], g["joint_std"])
    for thr, msg in [({"torque": 1.0}, r"thresholds.*unknown.*'torque'"),
                     ({"position": -1.0}, r"thresholds\['position'\].*> 0 m"),
                     ({}, r"thresholds.*non-empty")]:
        with pytest.raises(ValueError, match=msg):
            rel.multi_index(*args, thr, dt_s=0.05, runs=10)
    with pytest.raises(ValueError, match=r"dt_s.*> 0"):
        rel.multi_index(*args, {"position": 0.1}, dt_s=0.0, runs=10)
    with pytest.raises(ValueError, match=r"draws.*\(runs, 2\)"):
        rel.monte_carlo(*args, 0.1, draws=np.zeros((10, 3)), sampling="systematic")
    q3 = np.stack([g["q_path"]] * 3)
    s2 = np.stack([g["joint_std"]] * 2)
    with pytest.raises(ValueError, match=r"batch size"):
        rel.study(g["robot"], q3, s2, 0.1, runs=10)
    with pytest.raises(ValueError, match=r"nothing is batched"):
        rel.study(*args, 0.1, runs=10)
    with pytest.raises(ValueError, match=r"successes.*\[0, trials\]"):
        rel.clopper_pearson(np.array([11]), 10)
    with pytest.raises(ValueError, match=r"draws.*\(runs, 3\)"):
        rel.max_position_error(spatial3(), np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((5, 4)),
                               "systematic")


# ============================================================================ chunking
def test_chunking_changes_nothing_and_never_recompiles():
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.05))
    args = (planar(), q, std, [0.03, 0.06])
    whole = rel.monte_carlo(*args, runs=1000, key=9)
    kernel = rel.kernels.mc_kernel
    before = kernel._cache_size()
    parts = rel.monte_carlo(*args, runs=1000, key=9, chunk_size=300)  # 4 chunks, the last moved back
    assert kernel._cache_size() == before + 1  # one compiled kernel for all four chunks
    with lowered_programs() as lowered:
        rel.monte_carlo(*args, runs=1000, key=10, chunk_size=300)
    assert lowered() == 0  # new key, the same compiled programs
    np.testing.assert_allclose(np.asarray(parts.max_error), np.asarray(whole.max_error), atol=1e-12)
    np.testing.assert_allclose(np.asarray(parts.linearised_max_error),
                               np.asarray(whole.linearised_max_error), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(parts.successes), np.asarray(whole.successes))
    z = rel.standard_normal_draws(9, 1000, CYCLES, 2)
    given = rel.monte_carlo(*args, draws=z, chunk_size=300)
    np.testing.assert_allclose(np.asarray(given.max_error), np.asarray(whole.max_error), atol=1e-12)
    mi_whole = rel.multi_index(*args[:3], {"position": 0.05, "force": 1.0}, dt_s=0.05, runs=1000, key=2)
    mi_parts = rel.multi_index(*args[:3], {"position": 0.05, "force": 1.0}, dt_s=0.05, runs=1000, key=2,
                               chunk_size=256)
    np.testing.assert_allclose(np.asarray(mi_parts.max_errors), np.asarray(mi_whole.max_errors), atol=1e-12)


@pytest.mark.parametrize("runs, cycles", [(500, 400), (500, 800), (10_000, 400), (1, 3200),
                                          (749, 400), (10**6, 400)])
def test_default_chunks_are_balanced_and_within_the_draw_budget(runs, cycles):
    """The default chunk: at most the draw budget, the fewest chunks that allows, and the runs
    spread over them so that the moved-back last chunk recomputes fewer runs than there are
    chunks (not up to a whole chunk)."""
    c = rel.driver.default_chunk(runs, cycles, 7)
    n = math.ceil(runs / c)
    assert 1 <= c <= runs
    assert c * cycles * 7 <= rel.driver.CHUNK_ELEMENTS or c == 1  # within the draw budget
    # the fewest chunks: n - 1 chunks of the largest budget-sized chunk cannot hold the runs
    assert (n - 1) * max(1, rel.driver.CHUNK_ELEMENTS // (cycles * 7)) < runs
    assert 0 <= n * c - runs < n  # balanced: the moved-back last chunk repeats < n runs


def test_progress_reports_every_chunk_and_prints_nothing(capsys):
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.05))
    seen = []
    rel.monte_carlo(planar(), q, std, [0.03, 0.06], runs=1000, key=9, chunk_size=300,
                    progress=lambda done, total, note: seen.append((done, total)))
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert capsys.readouterr().err == ""  # the library never prints


# ============================================================================ studies
def test_study_over_robots_error_levels_and_thresholds():
    lengths = [0.6, 0.8, 1.0]
    robots = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[planar(l2=l) for l in lengths])
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.05))
    thr = np.array([0.03, 0.06])
    z = rel.standard_normal_draws(9, 1000, CYCLES, 2)
    res = rel.study(robots, q, std, thr, draws=z)
    assert res.reliability.shape == (3, 2) and res.max_error.shape == (3, 1000)
    for i, l in enumerate(lengths):
        one = rel.monte_carlo(planar(l2=l), q, std, thr, runs=1000, key=9)  # the same draws
        np.testing.assert_allclose(np.asarray(res.max_error[i]), np.asarray(one.max_error), atol=1e-12)
        np.testing.assert_array_equal(np.asarray(res.successes[i]), np.asarray(one.successes))
        np.testing.assert_allclose(np.asarray(res.linearised_reliability[i]),
                                   np.asarray(one.linearised_reliability))
    # Longer links, same joint errors: the error scales with L2 exactly (error on joint 2 only).
    np.testing.assert_allclose(np.asarray(res.max_error[2]) / np.asarray(res.max_error[0]), 1 / 0.6)
    # Error levels batched, thresholds per member: the same as one call each.
    levels = np.stack([planar_path(CYCLES, np.full(CYCLES, s))[1] for s in (0.02, 0.05)])
    thr_b = np.array([[0.01, 0.02], [0.03, 0.06]])
    res = rel.study(planar(), q, levels, thr_b, runs=1000, key=9)
    one = rel.monte_carlo(planar(), q, levels[1], thr_b[1], runs=1000, key=9)
    np.testing.assert_allclose(np.asarray(res.max_error[1]), np.asarray(one.max_error), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(res.successes[1]), np.asarray(one.successes))
    # Robots and error levels together; a larger error never helps under common draws.
    res = rel.study(jax.tree_util.tree_map(lambda x: x[:2], robots), q, levels, 0.03, runs=1000, key=9)
    assert res.reliability.shape == (2, 1)
    assert np.all(np.asarray(res.max_error[1]) >= np.asarray(res.max_error[0]))
    # Thresholds alone batched: one estimate, summarised per member.
    res = rel.study(planar(), q, std, thr_b, runs=1000, key=9)
    np.testing.assert_array_equal(np.asarray(res.max_error[0]), np.asarray(res.max_error[1]))
    np.testing.assert_allclose(np.asarray(res.reliability[1]), np.asarray(one.reliability))


# ============================================================================ multi-index
def test_multi_index_summary():
    q, std = planar_path(CYCLES, 0.02 + 0.01 * np.arange(CYCLES) / CYCLES)
    thr = {"position": 0.03, "velocity": 0.4, "force": 8.0}
    mi = rel.multi_index(planar(), q, std, thr, dt_s=0.05, runs=1000, key=5)
    assert mi.names == rel.INDEX_NAMES and mi.max_errors.shape == (1000, 3)
    m = np.asarray(mi.max_errors)
    under = m < np.array([0.03, 0.4, 8.0])
    np.testing.assert_allclose(np.asarray(mi.reliability), under.mean(axis=0))
    np.testing.assert_allclose(float(mi.joint), np.all(under, axis=1).mean())
    np.testing.assert_allclose(float(mi.product), np.prod(under.mean(axis=0)))
    assert float(mi.joint) <= float(np.min(mi.reliability))
    assert mi.joint_ci_low <= mi.joint <= mi.joint_ci_high
    assert np.all(np.asarray(mi.ci_low) <= np.asarray(mi.reliability))
    # The position index is monte_carlo's, draw for draw.
    mc = rel.monte_carlo(planar(), q, std, 0.03, runs=1000, key=5)
    np.testing.assert_allclose(m[:, 0], np.asarray(mc.max_error), atol=1e-12)
    assert mi.index("position")["reliability"] == mc.reliability[0]
    # A subset of indexes; systematic errors with constant std have no velocity or force error.
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.02))
    mi = rel.multi_index(planar(), q, std, {"velocity": 1e-9, "force": 1e-9}, dt_s=0.05, runs=100,
                         key=1, sampling="systematic")
    assert mi.names == ("velocity", "force")
    # Zero up to FMA rounding of e_k - e_{k-1} (about 1e-18 rad here).
    assert np.all(np.asarray(mi.max_errors) < 1e-12) and float(mi.joint) == 1.0


# ============================================================================ summaries
def test_reliability_curve_and_density(systematic_1e5):
    # Systematic errors: the maximum is at the largest sigma, so it has the one-cycle law there.
    sigma, res = SIGMA.max(), systematic_1e5
    grid = np.linspace(0.001, 0.15, 40)
    r, lo, hi = rel.reliability_curve(res.max_error, grid)
    assert r.shape == lo.shape == hi.shape == (40,)
    assert np.all(np.diff(r) >= 0) and np.all(lo <= r) and np.all(r <= hi)
    r2, lo2, hi2 = rel.reliability_curve(res.max_error, [0.02, 0.04, 0.07], confidence=0.999)
    np.testing.assert_allclose(r2, np.asarray(res.reliability))
    np.testing.assert_allclose(lo2, np.asarray(res.ci_low))
    # One cycle: max error m = 2 L2 |sin(e/2)|, density 2 phi(x/sigma)/sigma * dx/dm at x(m).
    m = np.linspace(0.01, 0.12, 12)
    x = 2 * np.arcsin(m / (2 * L2))
    truth = 2 * scipy.stats.norm.pdf(x, scale=sigma) / (L2 * np.sqrt(1 - (m / (2 * L2)) ** 2))
    for method, pts in (("kde", m), ("histogram", np.linspace(0, 0.2, 51))):
        centres, density = rel.max_error_density(res.max_error, pts, method=method)
        at = np.interp(m, centres, density)
        assert np.max(np.abs(at - truth)) < 0.05 * truth.max(), method
    centres, density = rel.max_error_density(res.max_error)
    assert abs(np.trapezoid(density, centres) - 1) < 0.02


def test_result_is_a_pytree():
    q, std = planar_path(CYCLES, np.full(CYCLES, 0.05))
    res = rel.monte_carlo(planar(), q, std, [0.03, 0.06], runs=200, key=0)
    leaves, tree = jax.tree_util.tree_flatten(res)
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert back.runs == 200 and back.sampling == "white" and back.confidence == 0.95
    doubled = jax.tree_util.tree_map(lambda x: 2 * x, res)
    np.testing.assert_allclose(np.asarray(doubled.max_error), 2 * np.asarray(res.max_error))



# ============================================================================ measure_path's limits
def _limited_arm(qd_max=1.0):
    from mrel_jax import DHRobot
    return DHRobot(a=np.array([1.0, 0.8]), alpha=np.zeros(2), d=np.zeros(2),
                   offset=np.zeros(2), q_min=np.radians([-170.0, -120.0]),
                   q_max=np.radians([170.0, 120.0]), qd_max=np.full(2, qd_max))


def _model():
    from mrel_jax.accuracy import joint_errors
    return joint_errors.paper_error_model()


def test_measure_path_refuses_a_path_outside_the_joint_range_naming_row_and_joint():
    robot = _limited_arm()
    q = np.stack([np.linspace(0.0, 0.5, 6), np.linspace(0.0, -0.4, 6)], axis=1)
    degrees = np.degrees(q)  # a path given in degrees: 0.5 rad = 28.6 "rad"
    with pytest.raises(ValueError, match=r"^q_path: row 1, joint 1 = 5\.72958 rad "
                                         r"\(328\.281 deg\) is above q_max 2\.96706 rad "
                                         r"\(170 deg\)"):
        rel.measure_path(robot, _model(), degrees, [0.01], runs=4, key=0)
    beyond = q.copy()
    beyond[4, 1] = np.radians(-121.0)
    with pytest.raises(ValueError, match=r"row 4, joint 2 = -2\.11185 rad \(-121 deg\) is below "
                                         r"q_min -2\.0944 rad \(-120 deg\)"):
        rel.measure_path(robot, _model(), beyond, [0.01], runs=4, key=0)
    # Exactly at a limit passes (the slack is rounding, 1e-9 rad); a path measured on purpose
    # beyond its limits passes with check_limits=False.
    at = q.copy()
    at[3, 0] = np.radians(170.0)
    rel.measure_path(robot, _model(), at, [0.01], runs=4, key=0)
    at[3, 0] += 1e-7
    with pytest.raises(ValueError, match="row 3, joint 1"):
        rel.measure_path(robot, _model(), at, [0.01], runs=4, key=0)
    res = rel.measure_path(robot, _model(), beyond, [0.01], runs=4, key=0, check_limits=False)
    assert res.runs == 4
    with pytest.raises(ValueError, match="check_limits: must be true or false"):
        rel.measure_path(robot, _model(), q, [0.01], runs=4, check_limits=1)


def test_measure_path_refuses_a_path_faster_than_the_speed_limit_when_dt_is_known():
    robot = _limited_arm(qd_max=math.radians(60.0))
    q = np.zeros((5, 2))
    q[:, 0] = np.radians([0.0, 5.0, 10.0, 15.0, 20.0])  # 50 deg/s at dt 0.1 s: allowed
    rel.measure_path(robot, _model(), q, [0.01], runs=4, key=0, dt_s=0.1)
    q[:, 0] = np.radians([0.0, 6.0, 12.0, 18.0, 24.0])  # 60 deg/s: exactly at the limit
    rel.measure_path(robot, _model(), q, [0.01], runs=4, key=0, dt_s=0.1)
    jump = np.zeros((5, 2))
    jump[3:, 1] = np.radians(100.0)  # 100 deg in 0.1 s = 1000 deg/s
    with pytest.raises(ValueError, match=r"^q_path: joint 2 moves 1\.74533 rad \(100 deg\) from "
                                         r"row 2 to row 3 in 0\.1 s: 17\.4533 rad/s \(1000 "
                                         r"deg/s\), above qd_max 1\.0472 rad/s \(60 deg/s\)$"):
        rel.measure_path(robot, _model(), jump, [0.01], runs=4, key=0, dt_s=0.1)
    rel.measure_path(robot, _model(), jump, [0.01], runs=4, key=0)  # no dt: no speed to check
    rel.measure_path(robot, _model(), jump, [0.01], runs=4, key=0, dt_s=0.1, check_limits=False)
    with pytest.raises(ValueError, match=r"dt_s: must be a finite number > 0 s"):
        rel.measure_path(robot, _model(), jump, [0.01], runs=4, dt_s=0.0)


def test_measure_path_refuses_a_malformed_path_before_computing():
    robot = _limited_arm()
    for bad, message in ((np.zeros((1, 2)), r"q_path: expected shape \(s\+1, 2\) rad with "
                                            r"axis 0 >= 2, got \(1, 2\)"),
                         (np.zeros((4, 3)), r"q_path: expected shape \(s\+1, 2\) rad"),
                         (np.zeros(4), r"q_path: expected shape"),
                         (np.array([[0.0, 0.0], [np.nan, 0.0]]),
                          r"q_path: must be finite \(no NaN or inf\) \(first at index \(1, 0\)\)")):
        with pytest.raises(ValueError, match=message):
            rel.measure_path(robot, _model(), bad, [0.01], runs=4)


# ============================================================================ float32
@pytest.fixture(scope="module")
def paper_path():
    import mrel_jax as mj
    from mrel_jax import robots
    from mrel_jax.motion import tasks
    robot = robots.paper_arm()
    task = tasks.paper_task()
    short = type(task)(**{**{f: getattr(task, f) for f in task.__dataclass_fields__},
                          "duration_s": 2.0, "accel_time_s": 0.5})  # 40 cycles
    return robot, np.asarray(mj.plan_path(robot, short, 0.0).q)


def test_float32_measure_path_agrees_with_float64_on_the_paper_arm(paper_path):
    """README: cast the robot and pass float32 arrays. The float32 run draws the float64 run's
    normals rounded, so per run the maxima differ by float32 rounding only: the exact error
    p(q + e) - p(q) loses up to ~|p| eps32 / |e| ~ 10 m 6e-8 / 5e-3 m ~ 1e-4 relative to the
    cancellation (3.6e-4 seen on 400 runs; stated tolerance 2e-3 on every run), the linearised
    one no more than a few float32 ulps (4e-7 seen; tolerance 1e-5). The reliability at a
    threshold between two float64 maxima differs by at most a few runs."""
    robot, q = paper_path
    r32 = robot.astype(jnp.float32)
    runs = 400
    a = rel.measure_path(robot, _model(), q, [0.01], runs=runs, key=7)
    m64 = np.sort(np.asarray(a.max_error))
    thr = 0.5 * (m64[runs // 2] + m64[runs // 2 + 1])  # the median, not at any maximum
    a = rel.measure_path(robot, _model(), q, [thr], runs=runs, key=7)
    b = rel.measure_path(r32, _model(), jnp.asarray(q, jnp.float32), [thr], runs=runs, key=7)
    assert b.max_error.dtype == jnp.float32 and b.linearised_max_error.dtype == jnp.float32
    assert a.max_error.dtype == jnp.float64
    e64, e32 = np.asarray(a.max_error), np.asarray(b.max_error, dtype=np.float64)
    assert np.max(np.abs(e32 / e64 - 1.0)) < 2e-3
    l64, l32 = (np.asarray(x.linearised_max_error, dtype=np.float64) for x in (a, b))
    assert np.max(np.abs(l32 / l64 - 1.0)) < 1e-5
    assert abs(int(a.successes[0]) - int(b.successes[0])) <= 3
    # A float64 path with the float32 arm computes in float32 too (the arm's dtype governs).
    c = rel.measure_path(r32, _model(), q, [thr], runs=runs, key=7)
    np.testing.assert_array_equal(np.asarray(c.max_error), np.asarray(b.max_error))
    # Systematic and random-walk readings, and given float32 draws, run as well.
    for sampling in ("systematic", "random_walk"):
        d = rel.measure_path(r32, _model(), q, [thr], runs=50, key=7, sampling=sampling)
        e = rel.measure_path(robot, _model(), q, [thr], runs=50, key=7, sampling=sampling)
        assert d.max_error.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(d.max_error, np.float64), np.asarray(e.max_error),
                                   rtol=2e-3)
    z = rel.standard_normal_draws(7, runs, q.shape[0] - 1, 7)
    f = rel.measure_path(r32, _model(), q, [thr], draws=z.astype(jnp.float32))
    np.testing.assert_array_equal(np.asarray(f.max_error), np.asarray(b.max_error))


def test_float32_gradients_through_the_kernel_and_the_gaussian_ball(paper_path):
    """jax.grad in float32 of the Monte Carlo kernel and of the white linearised reliability
    (its log floor was 1e-300, which is 0 in float32): finite, float32, and within float32
    rounding of the float64 gradients."""
    from mrel_jax.reliability import gaussian_ball, kernels
    robot, q = paper_path
    rows = q[1:11]
    std = np.full(rows.shape, 1e-3)
    z = np.asarray(rel.standard_normal_draws(3, 64, rows.shape[0], 7))
    g = {}
    for dtype in (jnp.float64, jnp.float32):
        r = robot.astype(dtype)
        args = [jnp.asarray(x, dtype) for x in (rows, std, z)]

        def mean_max(qp):
            return jnp.mean(kernels.max_position_error(r, qp, args[1], args[2]))

        def rel_(s):
            return gaussian_ball.path_reliability(r, args[0], s, 0.005)

        g[dtype] = (jax.grad(mean_max)(args[0]), jax.grad(rel_)(args[1]))
    for a64, a32 in zip(g[jnp.float64], g[jnp.float32]):
        assert a32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(a32)))
        scale = np.max(np.abs(np.asarray(a64)))
        assert scale > 0
        assert np.max(np.abs(np.asarray(a32, np.float64) - np.asarray(a64))) < 2e-2 * scale


def test_a_robot_of_mixed_dtypes_is_refused():
    robot = _limited_arm()
    leaves, tree = jax.tree_util.tree_flatten(robot)
    mixed = jax.tree_util.tree_unflatten(tree, [jnp.asarray(leaves[0], jnp.float32)] + leaves[1:])
    with pytest.raises(ValueError, match=r"robot: leaves of several float dtypes"):
        rel.measure_path(mixed, _model(), np.zeros((3, 2)), [0.01], runs=4)


def test_float32_multi_index_and_study_run_in_the_arms_dtype(paper_path):
    """The other estimators on the driver take a float32 arm too (their dt_s and damping were
    float64 scalars, which promoted the kernel): maxima float32, within float32 rounding of
    float64 on the same draws (the position index's cancellation as in measure_path). The
    force index on the 7-joint paper arm: J J^T + damping^2 I is full rank there; on an arm of
    fewer than 6 joints the float32 damping 1e-8 is lost beside J J^T's entries and the
    Cholesky factor in arm.geometry.damped_pinv is NaN (not this module's; reported)."""
    robot, q_full = paper_path
    q = q_full[1:9]
    s = np.full(q.shape, 2e-3)
    thr = {"position": 0.01, "velocity": 0.1, "force": 1.0}
    a = rel.multi_index(robot, q, s, thr, dt_s=0.05, runs=64, key=1)
    b = rel.multi_index(robot.astype(jnp.float32), q, s, thr, dt_s=0.05, runs=64, key=1)
    assert b.max_errors.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(b.max_errors, np.float64), np.asarray(a.max_errors),
                               rtol=2e-3)
    arm = spatial3()
    q3 = np.stack([np.linspace(0.1, 0.6, 8), np.linspace(-0.4, 0.2, 8),
                   np.linspace(0.3, 0.9, 8)], axis=1)
    s3 = np.full(q3.shape, 2e-3)
    c = rel.study(arm.astype(jnp.float32), np.stack([q3, q3]), s3, [0.01], runs=32, key=1)
    d = rel.monte_carlo(arm, q3, s3, [0.01], runs=32, key=1)
    assert c.max_error.dtype == jnp.float32 and c.max_error.shape == (2, 32)
    np.testing.assert_allclose(np.asarray(c.max_error[1], np.float64), np.asarray(d.max_error),
                               rtol=2e-3)
