"""One closed form, every reliability estimator (the property each must have, checked on all).

The case: a planar two-link arm whose only error is on joint 2, white across cycles. That error
``e`` moves the tip by exactly ``2 L2 |sin(e/2)|`` whatever the configuration (first order:
``L2 |e|``), so with ``e_k ~ N(0, s_k^2)`` the path reliability at a threshold ``l`` is

    exact kinematics:  R = prod_k erf(a / (s_k sqrt 2)),  a = 2 arcsin(l / (2 L2)),
    linearised:        R = prod_k erf(l / (L2 s_k sqrt 2)),

and the failure probability is 1 - R. Every estimator is held to its own statement: a sampling
estimate's interval (at 99.9 %, on fixed keys) must contain the closed form, a deterministic
one must match it to its stated accuracy.
"""

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from mrel_jax import DHRobot
from mrel_jax import reliability as rel
from mrel_jax.beyond import soft_reliability as sr
from mrel_jax.reliability import gaussian_ball as gb
from mrel_jax.reliability import rare_events as rev

L2 = 0.8
THRESHOLD = 0.06  # m: per-cycle failure about 1e-2, path failure about 5e-2
CONFIDENCE = 0.999
ROBOT = DHRobot(a=np.array([1.0, L2]), alpha=np.zeros(2), d=np.zeros(2), offset=np.zeros(2))
Q_PATH = np.stack([np.linspace(0.1, 1.2, 5), np.linspace(0.4, -0.9, 5)], axis=1)  # (s+1, 2)
ROWS = Q_PATH[1:]


class Joint2Only(NamedTuple):
    """An error model: joint 1 exact, joint 2 with std b + c q2^2 rad."""

    b: float = 0.022
    c: float = 0.01

    def std(self, q):
        return jnp.stack([0.0 * q[0], self.b + self.c * q[1] ** 2])


MODEL = Joint2Only()
STD = np.stack([np.zeros(4), MODEL.b + MODEL.c * ROWS[:, 1] ** 2], axis=1)  # (4, 2) rad


def closed_form(linearised: bool, threshold=THRESHOLD) -> float:
    a = threshold / L2 if linearised else 2.0 * math.asin(threshold / (2.0 * L2))
    return float(np.prod(special.erf(a / (STD[:, 1] * math.sqrt(2.0)))))


def test_the_two_closed_forms_differ_less_than_any_interval_here():
    # The case is only meaningful if exact and linearised are told apart by the deterministic
    # estimators (1e-9) and need not be by the sampling ones.
    diff = abs(closed_form(True) - closed_form(False))
    assert 1e-9 < diff < 2e-3


def _mc(linearised):
    r = rel.monte_carlo(ROBOT, ROWS, STD, THRESHOLD, runs=4000, key=3, linearised=linearised,
                        confidence=CONFIDENCE)
    return float(r.ci_low[0]), float(r.ci_high[0])


def _mc_linearised_beside_exact():
    r = rel.monte_carlo(ROBOT, ROWS, STD, THRESHOLD, runs=4000, key=4, confidence=CONFIDENCE)
    k = int(round(float(r.linearised_reliability[0]) * r.runs))
    lo, hi = rel.clopper_pearson(np.array([k]), r.runs, CONFIDENCE)
    return float(lo[0]), float(hi[0])


def _measure_path():
    r = rel.measure_path(ROBOT, MODEL, Q_PATH, THRESHOLD, runs=4000, key=5,
                         confidence=CONFIDENCE)
    return float(r.ci_low[0]), float(r.ci_high[0])


def _smoothed():
    # A sigmoid far narrower than the spread of the maxima: the plain estimate on those draws.
    z = rel.standard_normal_draws(6, 4000, 4, 2)
    R = float(sr.smoothed_reliability(ROBOT, ROWS, STD, z, THRESHOLD, width_m=1e-9))
    lo, hi = rel.clopper_pearson(np.array([int(round(R * 4000))]), 4000, CONFIDENCE)
    return float(lo[0]), float(hi[0])


def _failure(method, linearised, **kw):
    def interval():
        f = rev.failure_probability(ROBOT, ROWS, STD, THRESHOLD, method=method, key=7,
                                    linearised=linearised, confidence=CONFIDENCE, **kw)
        return 1.0 - f.ci_high, 1.0 - f.ci_low  # a failure interval, as a reliability one
    return interval


# (name, linearised, interval of the reliability) for the sampling estimators.
SAMPLED = [
    ("monte_carlo", False, lambda: _mc(False)),
    ("monte_carlo linearised", True, lambda: _mc(True)),
    ("monte_carlo's linearised comparison", True, _mc_linearised_beside_exact),
    ("measure_path", False, _measure_path),
    ("smoothed_reliability", False, _smoothed),
    ("rare_events is", False, _failure("is", False, max_evaluations=200_000)),
    ("rare_events is linearised", True, _failure("is", True, max_evaluations=200_000)),
    ("rare_events subset", False, _failure("subset", False, level_samples=1000)),
    ("rare_events mc", False, _failure("mc", False, runs=4000)),
    ("rare_events is, settings object", False,
     _failure(rev.ImportanceSampling(samples=512, max_evaluations=200_000), False)),
]


@pytest.mark.parametrize("name, linearised, interval", SAMPLED, ids=[s[0] for s in SAMPLED])
def test_every_sampling_estimate_holds_the_closed_form_in_its_interval(name, linearised,
                                                                        interval):
    lo, hi = interval()
    R = closed_form(linearised)
    assert lo <= R <= hi, (name, lo, R, hi)
    assert hi - lo < 0.05  # an interval that says something


# (name, linearised, value of the reliability, relative tolerance) for the deterministic ones.
EXACT = [
    ("gaussian_ball.path_reliability", True,
     lambda: float(gb.path_reliability(ROBOT, ROWS, STD, THRESHOLD)), 1e-9),
    ("gaussian_ball.path_reliability, search rule", True,
     lambda: float(gb.path_reliability(ROBOT, ROWS, STD, THRESHOLD, rule=gb.SEARCH_RULE)), 1e-3),
    ("gaussian_ball.path_failure", True,
     lambda: 1.0 - float(gb.path_failure(ROBOT, ROWS, STD, THRESHOLD)), 1e-9),
    ("gaussian_ball.predicted_reliability", True,
     lambda: gb.predicted_reliability(ROBOT, MODEL, Q_PATH, THRESHOLD), 1e-9),
    ("gaussian_ball.path_reliability", True,
     lambda: float(gb.path_reliability(ROBOT, ROWS, STD, THRESHOLD)), 1e-9),
    ("rare_events quadrature", True, lambda: 1.0 - rev.failure_probability(
        ROBOT, ROWS, STD, THRESHOLD, method="quadrature", linearised=True).p_f, 1e-9),
    # One joint error: a 1-D limit state per cycle, where FORM is exact.
    ("rare_events form", False, lambda: 1.0 - rev.failure_probability(
        ROBOT, ROWS, STD, THRESHOLD, method="form").p_f, 1e-9),
    ("rare_events form linearised", True, lambda: 1.0 - rev.failure_probability(
        ROBOT, ROWS, STD, THRESHOLD, method="form", linearised=True).p_f, 1e-9),
]


@pytest.mark.parametrize("name, linearised, value, tol", EXACT, ids=[e[0] for e in EXACT])
def test_every_deterministic_estimate_is_the_closed_form(name, linearised, value, tol):
    assert value() == pytest.approx(closed_form(linearised), rel=tol), name
