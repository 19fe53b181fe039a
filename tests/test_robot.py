"""`DHRobot`: construction from arrays, dicts and TOML, validation, and pytree behaviour.

Expected values are written out here (radians computed with numpy from the degrees the test
supplies, the documented defaults), never read back from the library.
"""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax import DHRobot, forward_kinematics
from mrel_jax.arm import robots
from mrel_jax.arm.robot import Chain

N = 4
A = [0.1, 0.0, 0.5, 0.2]
D = [0.3, 0.1, 0.0, 0.05]
ALPHA_DEG = [90.0, -90.0, 0.0, 45.0]
OFFSET_DEG = [0.0, 90.0, -30.0, 10.0]
QMIN_DEG = [-170.0, -120.0, -150.0, -10.0]
QMAX_DEG = [170.0, 120.0, 150.0, 200.0]
QD_DEG_S = [10.0, 20.0, 30.0, 40.0]
TAU = [100.0, 80.0, 60.0, math.inf]
IR = [1.0, 2.0, 0.5, 0.0]
BASE = [[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
TOOL = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.12], [0.0, 0.0, 0.0, 1.0]]


def reference_robot(convention="modified"):
    """The test arm from keyword arrays in SI units."""
    return DHRobot(
        a=np.array(A), alpha=np.radians(ALPHA_DEG), d=np.array(D), offset=np.radians(OFFSET_DEG),
        convention=convention, q_min=np.radians(QMIN_DEG), q_max=np.radians(QMAX_DEG),
        qd_max=np.radians(QD_DEG_S), tau_rated=np.array(TAU), I_r=np.array(IR),
        base=np.array(BASE), tool=np.array(TOOL), name="test_arm",
    )


def assert_same_robot(r1, r2, atol=1e-15):
    assert (getattr(r1, "convention", None), r1.name) == (getattr(r2, "convention", None),
                                                          r2.name)
    s1, s2 = jax.tree_util.tree_structure(r1), jax.tree_util.tree_structure(r2)
    assert s1 == s2
    for x, y in zip(jax.tree_util.tree_leaves(r1), jax.tree_util.tree_leaves(r2)):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


DEG_DICT = {
    "name": "test_arm", "convention": "modified",
    "a": A, "d": D, "alpha_deg": ALPHA_DEG, "offset_deg": OFFSET_DEG,
    "q_min_deg": QMIN_DEG, "q_max_deg": QMAX_DEG, "qd_max_deg_per_s": QD_DEG_S,
    "tau_rated": TAU, "I_r": IR, "base": BASE, "tool": TOOL,
}

UNITS_DICT = {
    "name": "test_arm", "convention": "modified", "units": {"angles": "deg"},
    "a": A, "d": D, "alpha": ALPHA_DEG, "offset": OFFSET_DEG,
    "q_min": QMIN_DEG, "q_max": QMAX_DEG, "qd_max": QD_DEG_S,
    "tau_rated": TAU, "I_r": IR, "base": BASE, "tool": TOOL,
}


def _toml_list(v):
    return "[" + ", ".join("inf" if x == math.inf else repr(float(x)) for x in v) + "]"


def _toml_body(spec):
    lines = []
    for k, v in spec.items():
        if k == "units":
            lines.append('units = { angles = "deg" }')
        elif isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v[0], list):
            lines.append(f"{k} = [" + ", ".join(_toml_list(r) for r in v) + "]")
        else:
            lines.append(f"{k} = {_toml_list(v)}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ construction
def test_keyword_construction_stores_float64_si_arrays():
    r = reference_robot()
    assert r.n == N
    for f in ("a", "alpha", "d", "offset", "q_min", "q_max", "qd_max", "tau_rated", "I_r"):
        v = getattr(r, f)
        assert isinstance(v, jax.Array) and v.shape == (N,) and v.dtype == jnp.float64, f
    np.testing.assert_allclose(np.asarray(r.alpha), np.array(ALPHA_DEG) * np.pi / 180, rtol=0,
                               atol=1e-15)
    assert r.base.shape == (4, 4) and r.tool.shape == (4, 4)


def test_dict_with_degree_keys_equals_keyword_arrays():
    assert_same_robot(DHRobot.from_dict(DEG_DICT), reference_robot())


def test_dict_with_units_table_equals_keyword_arrays():
    assert_same_robot(DHRobot.from_dict(UNITS_DICT), reference_robot())


def test_dict_in_radians_without_units_equals_keyword_arrays():
    spec = dict(UNITS_DICT)
    del spec["units"]
    for k in ("alpha", "offset", "q_min", "q_max", "qd_max"):
        spec[k] = np.radians(spec[k]).tolist()
    assert_same_robot(DHRobot.from_dict(spec), reference_robot())


@pytest.mark.parametrize("spec", [DEG_DICT, UNITS_DICT], ids=["deg_keys", "units_table"])
def test_toml_file_top_level_and_table_equal_keyword_arrays(tmp_path, spec):
    top = tmp_path / "arm.toml"
    top.write_text(_toml_body(spec))
    assert_same_robot(DHRobot.from_toml(top), reference_robot())
    nested = tmp_path / "study.toml"
    nested.write_text('title = "a study"\n\n[robot]\n' + _toml_body(spec))
    assert_same_robot(DHRobot.from_toml(str(nested), table="robot"), reference_robot())


def test_documented_defaults_fill_what_a_dh_table_leaves_out():
    r = DHRobot(a=A, alpha=np.radians(ALPHA_DEG), d=D, offset=np.zeros(N))
    np.testing.assert_array_equal(np.asarray(r.q_min), np.full(N, -2 * np.pi))
    np.testing.assert_array_equal(np.asarray(r.q_max), np.full(N, 2 * np.pi))
    np.testing.assert_array_equal(np.asarray(r.qd_max), np.full(N, np.inf))
    np.testing.assert_array_equal(np.asarray(r.tau_rated), np.full(N, np.inf))
    np.testing.assert_array_equal(np.asarray(r.I_r), np.ones(N))
    np.testing.assert_array_equal(np.asarray(r.base), np.eye(4))
    np.testing.assert_array_equal(np.asarray(r.tool), np.eye(4))
    assert r.convention == "standard"
    # A scalar limit applies to every joint.
    r = r.replace(q_min=-1.0, qd_max=0.5)
    np.testing.assert_array_equal(np.asarray(r.q_min), np.full(N, -1.0))
    np.testing.assert_array_equal(np.asarray(r.qd_max), np.full(N, 0.5))


@pytest.mark.parametrize("degrees", [True, False])
def test_to_dict_round_trips(degrees):
    r = reference_robot()
    d = r.to_dict(degrees=degrees)
    if degrees:
        assert d["alpha_deg"] == pytest.approx(ALPHA_DEG, abs=1e-12)
        assert d["qd_max_deg_per_s"] == pytest.approx(QD_DEG_S, abs=1e-12)
    else:
        assert "alpha_deg" not in d
    assert_same_robot(DHRobot.from_dict(d), r, atol=1e-14)


def test_limits_in_degrees_written_back_are_the_decimals_given():
    rng = np.random.default_rng(0)
    given = np.round(rng.uniform(-170.0, 170.0, size=7), 2)
    # Values the conversion disturbs (degrees -> radians -> degrees), so the test can fail.
    assert np.any(np.degrees(np.radians(given)) != given)
    arm = robots.paper_arm().to_dict()
    arm["q_min_deg"] = given.tolist()
    arm["q_max_deg"] = (given + 190.0).round(2).tolist()
    back = DHRobot.from_dict(arm).to_dict()
    assert back["q_min_deg"] == arm["q_min_deg"] and back["q_max_deg"] == arm["q_max_deg"]


def test_chain_degrees_written_back_are_the_decimals_given():
    """A chain's rpy and angle limits in degrees come back as the decimals given (they were
    written with the radian round trip's noise, -119.99999999999999 for -120)."""
    rng = np.random.default_rng(1)
    spec = robots.iiwa14().to_dict()
    given = {"origin_rpy_deg": np.round(rng.uniform(-180, 180, (7, 3)), 3).tolist(),
             "q_min_deg": np.round(rng.uniform(-170.0, -10.0, 7), 2).tolist(),
             "q_max_deg": np.round(rng.uniform(10.0, 170.0, 7), 2).tolist(),
             "qd_max_deg_per_s": np.round(rng.uniform(50.0, 150.0, 7), 1).tolist()}
    assert any(np.degrees(np.radians(v)).tolist() != v for v in given.values())
    back = Chain.from_dict({**spec, **given}).to_dict()
    for key, value in given.items():
        assert back[key] == value, key
    radians = Chain.from_dict({**spec, **given}).to_dict(degrees=False)
    np.testing.assert_allclose(radians["origin_rpy"], np.radians(given["origin_rpy_deg"]),
                               rtol=0, atol=1e-15)
    assert "origin_rpy_deg" not in radians


def test_presets_match_table_1_in_radians():
    # Table 1 as printed (degrees), converted here.
    for convention in ("standard", "modified"):
        r = robots.paper_arm(convention)
        assert r.convention == convention and r.n == 7
        np.testing.assert_allclose(np.asarray(r.offset),
                                   np.radians([0, 90, 0, 0, 0, -90, 0]), atol=1e-15)
        np.testing.assert_allclose(np.asarray(r.alpha),
                                   np.radians([90, -90, 0, 0, 90, -90, 0]), atol=1e-15)
        np.testing.assert_allclose(np.asarray(r.d), [0.6, 0.5, 0.5, 0.5, 0.5, 0.5, 0.6])
        np.testing.assert_allclose(np.asarray(r.a), [0, 0, 5, 5, 0, 0, 0])
    assert robots.panda().convention == "modified"


# ------------------------------------------------------------------ validation
def _kw(**changes):
    kw = dict(
        a=np.array(A), alpha=np.radians(ALPHA_DEG), d=np.array(D), offset=np.radians(OFFSET_DEG),
        q_min=np.radians(QMIN_DEG), q_max=np.radians(QMAX_DEG), qd_max=np.radians(QD_DEG_S),
        tau_rated=np.array(TAU), I_r=np.array(IR), base=np.array(BASE), tool=np.array(TOOL),
    )
    kw.update(changes)
    return kw


def _with(field, index, value):
    v = np.array(_kw()[field], dtype=np.float64)
    v[index] = value
    return {field: v}


NOT_ORTHONORMAL = np.eye(4)
NOT_ORTHONORMAL[0, 1] = 0.3
BAD_LAST_ROW = np.eye(4)
BAD_LAST_ROW[3, 0] = 1.0

INVALID = {
    # wrong lengths / shapes
    "alpha_short": ("alpha", {"alpha": np.zeros(N - 1)}),
    "d_long": ("d", {"d": np.zeros(N + 1)}),
    "q_max_long": ("q_max", {"q_max": np.ones(N + 2)}),
    "I_r_short": ("I_r", {"I_r": np.ones(2)}),
    "a_2d": ("a", {"a": np.zeros((2, N))}),
    "a_empty": ("a", {"a": np.zeros(0), "alpha": np.zeros(0), "d": np.zeros(0),
                      "offset": np.zeros(0)}),
    "offset_scalar": ("offset", {"offset": 0.0}),
    # non-finite values
    "a_nan": ("a", _with("a", 1, np.nan)),
    "alpha_inf": ("alpha", _with("alpha", 0, np.inf)),
    "d_inf": ("d", _with("d", 2, -np.inf)),
    "offset_nan": ("offset", _with("offset", 3, np.nan)),
    "q_min_inf": ("q_min", _with("q_min", 0, -np.inf)),
    "q_max_inf": ("q_max", _with("q_max", 1, np.inf)),
    "q_max_nan": ("q_max", _with("q_max", 1, np.nan)),
    "qd_max_nan": ("qd_max", _with("qd_max", 2, np.nan)),
    "tau_rated_nan": ("tau_rated", _with("tau_rated", 0, np.nan)),
    "I_r_inf": ("I_r", _with("I_r", 0, np.inf)),
    "base_nan": ("base", {"base": np.where(np.eye(4) > 0, np.nan, 0.0)}),
    # ordering and sign constraints
    "q_min_above_q_max": ("q_min", _with("q_min", 2, 3.0)),
    "I_r_negative": ("I_r", _with("I_r", 1, -0.1)),
    "qd_max_zero": ("qd_max", _with("qd_max", 0, 0.0)),
    "qd_max_negative": ("qd_max", _with("qd_max", 3, -1.0)),
    "tau_rated_zero": ("tau_rated", _with("tau_rated", 0, 0.0)),
    # transforms
    "base_3x3": ("base", {"base": np.eye(3)}),
    "tool_3x4": ("tool", {"tool": np.eye(4)[:3]}),
    "tool_not_rotation": ("tool", {"tool": NOT_ORTHONORMAL}),
    "base_bad_last_row": ("base", {"base": BAD_LAST_ROW}),
    # static fields
    "convention_unknown": ("convention", {"convention": "craig"}),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_keyword_construction_raises_naming_the_field(case):
    field, changes = INVALID[case]
    with pytest.raises(ValueError, match=rf"^{re.escape(field)}:"):
        DHRobot(**_kw(**changes))


def test_replace_validates_again():
    r = reference_robot()
    with pytest.raises(ValueError, match=r"^q_max:"):
        r.replace(q_max=np.full(N, np.nan))


DICT_INVALID = {
    "unknown_key": ("alpah", {"alpah": [0.0] * N}),
    "unknown_deg_suffix": ("qd_max_deg", {"qd_max_deg": [1.0] * N}),
    "given_twice": ("alpha", {"alpha": [0.0] * N}),
    "missing_required": ("d", {"d": None}),
    "not_numbers": ("a", {"a": ["x"] * N}),
    "ragged": ("q_min_deg", {"q_min_deg": [[1.0], [1.0, 2.0]]}),
    "name_not_string": ("name", {"name": 3}),
    "bad_units_key": ("units.lengths", {"units": {"lengths": "mm"}}),
    "bad_angle_unit": ("units.angles", {"units": {"angles": "grad"}}),
    "units_not_table": ("units", {"units": "deg"}),
    "bad_convention": ("convention", {"convention": "DH"}),
    "bad_tool_shape": ("tool", {"tool": [1.0, 0.0, 0.0]}),
    "length_mismatch": ("offset", {"offset_deg": [0.0] * (N - 1)}),
    "negative_speed": ("qd_max", {"qd_max_deg_per_s": [-1.0] * N}),
}


@pytest.mark.parametrize("case", sorted(DICT_INVALID))
def test_invalid_dict_raises_naming_the_key(case):
    key, changes = DICT_INVALID[case]
    spec = dict(DEG_DICT)
    for k, v in changes.items():
        if v is None:
            del spec[k]
        else:
            spec[k] = v
    with pytest.raises(ValueError, match=rf"^{re.escape(key)}:"):
        DHRobot.from_dict(spec)


def test_toml_errors_name_the_file_or_table(tmp_path):
    with pytest.raises(ValueError, match=r"^robot file:.*does not exist"):
        DHRobot.from_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1, 2\n")
    with pytest.raises(ValueError, match=r"^robot file:.*not valid TOML"):
        DHRobot.from_toml(bad)
    good = tmp_path / "good.toml"
    good.write_text(_toml_body(DEG_DICT))
    with pytest.raises(ValueError, match=r"^robot:"):
        DHRobot.from_toml(good, table="robot")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(_toml_body(DEG_DICT).replace("tau_rated", "tau_rate"))
    with pytest.raises(ValueError, match=r"^tau_rate:"):
        DHRobot.from_toml(wrong)


def test_paper_arm_rejects_unknown_convention():
    with pytest.raises(ValueError, match=r"^convention:"):
        robots.paper_arm("craig")


# ------------------------------------------------------------------ pytree behaviour
def _q():
    return jnp.asarray(np.radians([10.0, -20.0, 30.0, 40.0]))


def _np_fk_modified(robot, q):
    """Modified-DH FK by 4x4 products in numpy: Rx(alpha) Tx(a) Rz(theta) Tz(d) per link."""
    T = np.asarray(robot.base)
    for a, al, d, off, qi in zip(robot.a, robot.alpha, robot.d, robot.offset, np.asarray(q)):
        ca, sa, ct, st = np.cos(al), np.sin(al), np.cos(qi + off), np.sin(qi + off)
        Rx = np.array([[1, 0, 0, a], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1.0]])
        Rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, d], [0, 0, 0, 1.0]])
        T = T @ Rx @ Rz
    return T @ np.asarray(robot.tool)


def test_jit_over_a_robot_argument():
    r = reference_robot()
    fk = jax.jit(forward_kinematics)
    np.testing.assert_allclose(np.asarray(fk(r, _q())), _np_fk_modified(r, _q()), atol=1e-12)
    # A robot comes back out of jit as a robot with the same values.
    back = jax.jit(lambda r: r)(r)
    assert isinstance(back, DHRobot)
    assert_same_robot(back, r)


def test_replace_inside_jit_uses_the_traced_values():
    r = reference_robot()
    f = jax.jit(lambda r, q: forward_kinematics(r.replace(a=2.0 * r.a), q))
    ref = _np_fk_modified(r.replace(a=2.0 * np.asarray(r.a)), _q())
    np.testing.assert_allclose(np.asarray(f(r, _q())), ref, atol=1e-12)


def test_building_from_tracers_fills_the_defaults():
    def build(a):
        r = DHRobot(a=a, alpha=a, d=a, offset=a)
        return r.q_min, r.qd_max, r.I_r, r.tool

    q_min, qd_max, I_r, tool = jax.jit(build)(jnp.zeros(N))
    np.testing.assert_array_equal(np.asarray(q_min), np.full(N, -2 * np.pi))
    assert np.all(np.isinf(np.asarray(qd_max))) and np.all(np.asarray(I_r) == 1.0)
    np.testing.assert_array_equal(np.asarray(tool), np.eye(4))


def test_d_fk_d_dh_by_building_the_robot_inside_grad():
    """The README's example: a robot built inside the differentiated function."""
    arm = robots.paper_arm()
    a, alpha, off = arm.a, arm.alpha, arm.offset
    q = jnp.asarray(np.radians([-50, -170, 150, -60, 130, 170, 0]))

    def x_of(d):
        return forward_kinematics(DHRobot(a=a, alpha=alpha, d=d, offset=off), q)[0, 3]

    g = jax.grad(x_of)(arm.d)
    h = 1e-6
    fd = [(x_of(arm.d.at[i].add(h)) - x_of(arm.d.at[i].add(-h))) / (2 * h) for i in range(7)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), atol=1e-8)
    assert np.any(np.abs(np.asarray(g)) > 0.1)


def test_arms_that_differ_only_in_name_stack_and_share_a_compile():
    arm = robots.paper_arm()
    other = arm.replace(name="another")
    assert jax.tree_util.tree_structure(arm) == jax.tree_util.tree_structure(other)
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), arm, other)
    assert batch.a.shape == (2, 7)
    traces = []

    @jax.jit
    def f(r):
        traces.append(1)
        return r.a.sum()

    f(arm), f(other)
    assert len(traces) == 1


def test_grad_wrt_robot_is_a_robot_of_gradients():
    r = reference_robot()

    def f(r):
        return (jnp.sum(r.a**2) + jnp.sum(jnp.sin(r.alpha)) + 3.0 * r.tool[2, 3]
                + jnp.sum(r.d * r.offset))

    g = jax.grad(f)(r)
    assert isinstance(g, DHRobot) and (g.convention, g.name) == (r.convention, r.name)
    np.testing.assert_allclose(np.asarray(g.a), 2.0 * np.array(A))
    np.testing.assert_allclose(np.asarray(g.alpha), np.cos(np.radians(ALPHA_DEG)))
    np.testing.assert_allclose(np.asarray(g.d), np.radians(OFFSET_DEG))
    np.testing.assert_allclose(np.asarray(g.offset), np.array(D))
    expected_tool = np.zeros((4, 4))
    expected_tool[2, 3] = 3.0
    np.testing.assert_array_equal(np.asarray(g.tool), expected_tool)
    np.testing.assert_array_equal(np.asarray(g.q_min), np.zeros(N))


def test_unflattening_skips_validation_so_batched_robots_vmap():
    rs = [reference_robot().replace(a=np.array(A) * s) for s in (1.0, 1.5, 2.0)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *rs)
    assert isinstance(stacked, DHRobot) and stacked.a.shape == (3, N)
    # Direct construction with those (3, n) arrays is rejected, so the check is real ...
    with pytest.raises(ValueError, match=r"^a:"):
        DHRobot(a=stacked.a, alpha=stacked.alpha, d=stacked.d, offset=stacked.offset)
    # ... and unflattening (inside vmap, jit, tree_map) does not run it.
    out = jax.jit(jax.vmap(lambda r: jnp.sum(r.a) + r.base[0, 3] + r.n))(stacked)
    np.testing.assert_allclose(np.asarray(out), [sum(A) * s + 0.5 + N for s in (1.0, 1.5, 2.0)])
    T = jax.vmap(forward_kinematics, in_axes=(0, None))(stacked, _q())
    for i, r in enumerate(rs):
        np.testing.assert_allclose(np.asarray(T[i]), _np_fk_modified(r, _q()), atol=1e-12)
    # Leaves that are not arrays at all (as in some JAX internals) unflatten too.
    treedef = jax.tree_util.tree_structure(rs[0])
    odd = jax.tree_util.tree_unflatten(treedef, [object()] * treedef.num_leaves)
    assert isinstance(odd, DHRobot)


def test_same_structure_for_same_convention_and_name():
    r1 = reference_robot()
    r2 = r1.replace(a=np.array(A) + 0.1)
    assert jax.tree_util.tree_structure(r1) == jax.tree_util.tree_structure(r2)
    assert jax.tree_util.tree_structure(r1) != jax.tree_util.tree_structure(
        reference_robot("standard"))


def test_astype_float32_leaves_and_fk_within_1e4_relative_of_float64():
    # float32 costs accuracy: FK agrees with float64 to ~1e-4 of the arm's size, no better
    # promised (here it is ~1e-6).
    r64 = robots.paper_arm()
    r32 = r64.astype(jnp.float32)
    assert isinstance(r32, DHRobot) and (r32.convention, r32.name) == (r64.convention, r64.name)
    for leaf in jax.tree_util.tree_leaves(r32):
        assert leaf.dtype == jnp.float32
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, size=(20, 7))
    fk = jax.jit(jax.vmap(forward_kinematics, in_axes=(None, 0)))
    T32 = fk(r32, jnp.asarray(qs, dtype=jnp.float32))
    T64 = fk(r64, jnp.asarray(qs))
    assert T32.dtype == jnp.float32  # no silent promotion back to float64
    size = float(np.sum(np.abs(np.asarray(r64.a))) + np.sum(np.abs(np.asarray(r64.d))))
    err = np.abs(np.asarray(T32, dtype=np.float64) - np.asarray(T64)).max()
    assert err < 1e-4 * size
    # And the cast really happened (float32 rounding is visible).
    assert err > 1e-9


# ----------------------------------------------------------------------------- acceleration limit

QDD_DEG_S2 = [50.0, math.inf, 200.0, 30.0]


@pytest.mark.parametrize("kind", ["dh", "chain"])
def test_qdd_max_round_trips_in_degrees_and_defaults_to_unlimited(kind):
    base = reference_robot() if kind == "dh" else reference_robot().to_chain()
    cls = DHRobot if kind == "dh" else Chain
    # Default: no acceleration limit of its own.
    np.testing.assert_array_equal(np.asarray(base.qdd_max), np.full(N, np.inf))
    d = base.to_dict()
    # Not written while every joint is unlimited: described as before the field existed.
    assert "qdd_max_deg_per_s2" not in d and "qdd_max" not in d
    assert "qdd_max" not in base.to_dict(degrees=False)
    assert_same_robot(cls.from_dict(d), base)
    d["qdd_max_deg_per_s2"] = QDD_DEG_S2
    r = cls.from_dict(d)
    np.testing.assert_allclose(np.asarray(r.qdd_max), np.array(QDD_DEG_S2) * math.pi / 180.0,
                               rtol=1e-15)
    back = r.to_dict()
    assert back["qdd_max_deg_per_s2"] == QDD_DEG_S2  # the decimals given, no radian noise
    rad = r.to_dict(degrees=False)
    assert "qdd_max_deg_per_s2" not in rad
    np.testing.assert_allclose(rad["qdd_max"], np.radians(QDD_DEG_S2), rtol=1e-15)
    assert_same_robot(cls.from_dict(rad), r)
    assert_same_robot(cls.from_dict(back), r, atol=1e-15)
    # Given twice (radians and degrees): named.
    with pytest.raises(ValueError, match="qdd_max: given twice"):
        cls.from_dict({**back, "qdd_max": [1.0] * N})


def test_qdd_max_travels_to_the_chain_and_through_replace():
    r = reference_robot().replace(qdd_max=np.radians(QDD_DEG_S2))
    np.testing.assert_array_equal(np.asarray(r.to_chain().qdd_max), np.radians(QDD_DEG_S2))
    np.testing.assert_array_equal(np.asarray(r.replace(qdd_max=2.0).qdd_max), np.full(N, 2.0))


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_invalid_qdd_max_names_the_field(bad):
    v = np.full(N, 1.0)
    v[2] = bad
    with pytest.raises(ValueError, match=r"^qdd_max: "):
        reference_robot().replace(qdd_max=v)
    spec = {**DEG_DICT, "qdd_max_deg_per_s2": v.tolist()}
    with pytest.raises(ValueError, match=r"^qdd_max: "):
        DHRobot.from_dict(spec)


def test_acceleration_limit_is_the_smaller_of_qdd_max_and_torque_over_inertia():
    # TAU / IR by hand: 100 / 1, 80 / 2, 60 / 0.5, inf / 0 (no torque limit, no inertia).
    by_torque = np.array([100.0, 40.0, 120.0, np.inf])
    r = reference_robot()
    np.testing.assert_array_equal(np.asarray(r.acceleration_limit()), by_torque)
    qdd = np.radians(QDD_DEG_S2)  # 0.87, inf, 3.49, 0.52 rad/s^2
    r = r.replace(qdd_max=qdd)
    np.testing.assert_allclose(np.asarray(r.acceleration_limit()),
                               [qdd[0], 40.0, qdd[2], qdd[3]], rtol=1e-15)
    # An inertia of 0 with a finite torque limit: the torque never limits the acceleration.
    z = r.replace(I_r=np.zeros(N), qdd_max=np.inf)
    np.testing.assert_array_equal(np.asarray(z.acceleration_limit()), np.full(N, np.inf))
