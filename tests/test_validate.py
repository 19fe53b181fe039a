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


def test_finite_array_checks_shape_and_names_the_first_bad_entry():
    assert v.finite_array("q", [[1, 2], [3, 4]], shape=(None, 2)).dtype == np.float64
    with pytest.raises(ValueError, match=r"^q: expected shape \(rows, 2\) rad, got \(2, 3\)$"):
        v.finite_array("q", np.zeros((2, 3)), shape=(None, 2), dims="rows, 2", unit="rad")
    with pytest.raises(ValueError, match=r"^q: expected shape \(\?, 2\) with axis 0 >= 2, "
                                         r"got \(1, 2\)$"):
        v.finite_array("q", np.zeros((1, 2)), shape=(None, 2), min_shape=(2, None))
    with pytest.raises(ValueError, match=r"^t: expected shape \(3,\), got \(2,\)$"):
        v.finite_array("t", [0.0, 1.0], shape=(3,))
    with pytest.raises(ValueError, match=r"^q: must be finite \(no NaN or inf\) \(first at "
                                         r"index \(1, 0\)\)$"):
        v.finite_array("q", [[0.0, 1.0], [math.inf, 0.0]])


def test_joint_range_and_speed_name_row_joint_value_and_limit_in_rad_and_deg():
    lo, hi = np.radians([-90.0, -45.0]), np.radians([90.0, 45.0])
    q = np.radians([[0.0, 0.0], [10.0, 20.0], [20.0, 40.0]])
    v.joint_range("q", q, lo, hi)
    v.joint_range("q", np.array([lo, hi]), lo, hi)  # exactly at both limits
    bad = q.copy()
    bad[2, 1] = math.radians(46.0)
    with pytest.raises(ValueError, match=r"^q: row 2, joint 2 = 0\.802851 rad \(46 deg\) is "
                                         r"above q_max 0\.785398 rad \(45 deg\)"):
        v.joint_range("q", bad, lo, hi)
    with pytest.raises(ValueError, match=r"^f: line 7, joint 1 = -1\.5708 rad \(-90 deg\) is "
                                         r"below q_min -1\.5708 rad \(-90 deg\)"):
        v.joint_range("f", np.array([[lo[0] - 2e-9, 0.0]]), lo, hi,
                      row_names=lambda k: f"line {k + 7}")
    v.joint_range("f", np.array([[lo[0] - 0.5e-9, 0.0]]), lo, hi)  # within the 1e-9 rad slack
    # float32 precision: a float32 row at its float32 limit passes, whatever the float64 limit.
    v.joint_range("q", np.float32(hi)[None].astype(np.float64), lo, hi, dtype=np.float32)
    qd = np.radians([30.0, 30.0])
    v.joint_speed("q", q, qd, 1.0)  # 20 deg per 1 s at most: under 30 deg/s
    with pytest.raises(ValueError, match=r"^q: joint 2 moves 0\.349066 rad \(20 deg\) from "
                                         r"row 0 to row 1 in 0\.5 s: 0\.698132 rad/s \(40 deg/s\), "
                                         r"above qd_max 0\.523599 rad/s \(30 deg/s\)$"):
        v.joint_speed("q", q, qd, 0.5)
    v.joint_speed("q", q, qd, [1.0, 20.0 / 30.0])  # per-step times; 30 deg/s exactly passes
    v.joint_speed("q", q, np.full(2, np.inf), 1e-6)  # no limit
