"""`_validate`: every check accepts what is in range, refuses what is not, and names the field
and the allowed range in its message."""

import math

import numpy as np
import pytest

from mrel_jax import _validate as v


@pytest.mark.parametrize("value, kw, message", [
    (0.0, dict(low=0.0, low_open=True), r"^x: must be a finite number > 0 m, got 0\.0$"),
    (2.0, dict(high=1.0), r"^x: must be a finite number <= 1 m, got 2\.0$"),
    (1.0, dict(low=0.0, high=1.0, high_open=True), r"in \[0, 1\) m"),
    (math.nan, {}, r"finite"),
    (math.inf, dict(low=0.0), r"finite number >= 0"),
    (True, {}, r"got bool"),
    ("1.5", {}, r"got str"),
    (np.array([1.0, 2.0]), {}, r"got ndarray"),
    (None, {}, r"got NoneType"),
])
def test_number_refuses_with_field_and_range(value, kw, message):
    with pytest.raises(ValueError, match=message):
        v.number("x", value, unit="m", **kw)


def test_number_accepts_plain_numpy_and_zero_d_values():
    assert v.number("x", 1) == 1.0 and isinstance(v.number("x", 1), float)
    assert v.number("x", np.float32(0.5), low=0.0, high=1.0) == 0.5
    assert v.number("x", np.array(2.0), low=2.0) == 2.0  # closed end
    assert v.number("x", np.int64(3)) == 3.0


@pytest.mark.parametrize("value, message", [
    (0, r"^n: must be an integer in \[1, 5\], got 0$"),
    (6, r"in \[1, 5\], got 6"),
    (2.0, r"got float"),
    (True, r"got bool"),
])
def test_integer_refuses_with_field_and_range(value, message):
    with pytest.raises(ValueError, match=message):
        v.integer("n", value, low=1, high=5)


def test_integer_choice_boolean_probability_accept():
    assert v.integer("n", np.int32(4), low=1) == 4 and type(v.integer("n", 4, low=1)) is int
    with pytest.raises(ValueError, match=r"n: must be an integer >= 1, got -2"):
        v.integer("n", -2, low=1)
    assert v.choice("s", "white", ("white", "systematic")) == "white"
    with pytest.raises(ValueError,
                       match=r"s: must be one of \('white', 'systematic'\), got 'pink'"):
        v.choice("s", "pink", ("white", "systematic"))
    assert v.boolean("b", np.bool_(True)) is True
    with pytest.raises(ValueError, match=r"b: must be true or false, got 1"):
        v.boolean("b", 1)
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match=r"confidence: must be a finite number in \(0, 1\)"):
            v.probability("confidence", bad)
    assert v.probability("confidence", 0.95) == 0.95


def test_finite_array_and_callable():
    np.testing.assert_array_equal(v.finite_array("a", [1, 2]), [1.0, 2.0])
    with pytest.raises(ValueError, match=r"a: must be finite"):
        v.finite_array("a", [1.0, np.nan])
    with pytest.raises(ValueError, match=r"a: must be an array of numbers"):
        v.finite_array("a", {"x": 1})
    with pytest.raises(ValueError, match=r"progress: must be None or a callable f\(\)"):
        v.callable_or_none("progress", "yes", "f()")
    assert v.callable_or_none("progress", None, "f()") is None
