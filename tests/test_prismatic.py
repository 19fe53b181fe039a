"""Prismatic joints (issue 33): the kernels against roboticstoolbox-python, the units at the
edges, the error model and planner in metres, an all-revolute arm unchanged, and the whole
pipeline on the shipped UR5-on-a-track arm.

Oracles: rtb's ETS (a ``tx`` joint then the UR5's DH links, from Universal Robots' published
table written here, not read from the package) and rtb's ``PrismaticDH`` / ``PrismaticMDH``
rows; closed forms (a track moves the tool by its own displacement; eq. 23 by hand); finite
differences; hashes of the committed code's outputs before joint kinds existed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.accuracy import joint_errors as E
from mrel_jax.arm import kinematics as K
from mrel_jax.arm import robots
from mrel_jax.arm.robot import Chain, DHRobot
from mrel_jax.arm.urdf import from_urdf
from mrel_jax.motion import planning

rtb = pytest.importorskip("roboticstoolbox")

ROOT = Path(__file__).resolve().parent.parent
TOL = 1e-12

# Universal Robots' published standard DH table of the UR5 (d, a in m; alpha in rad).
UR5_D = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
UR5_A = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
UR5_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def _rtb_rail_ets():
    """The track (x) and the arm's base 0.2 m up, then the UR5's links Rz(q) Tz(d) Tx(a) Rx(al)."""
    ET = rtb.ET
    ets = [ET.tx(), ET.tz(0.2)]
    for d, a, al in zip(UR5_D, UR5_A, UR5_ALPHA):
        ets.append(ET.Rz())
        ets += [e for e, v in ((ET.tz(d), d), (ET.tx(a), a), (ET.Rx(al), al)) if v != 0.0]
    return rtb.ETS(ets)


def _configs(arm, count, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(arm.q_min), np.asarray(arm.q_max)
    return lo + rng.uniform(size=(count, arm.n)) * (hi - lo)


_fk_jit = jax.jit(K.forward_kinematics)
_jac_jit = jax.jit(K.geometric_jacobian)
_pos_jit = jax.jit(K.ee_position)


def test_rail_arm_fk_and_jacobian_match_rtb_ets():
    arm = robots.ur5_on_rail()
    assert arm.n == 7 and arm.joint_types[0] == "prismatic" and not any(arm.prismatic[1:])
    ets = _rtb_rail_ets()
    for q in _configs(arm, 6, 0):
        T, J = ets.fkine(q).A, ets.jacob0(q)
        for got in (K.forward_kinematics(arm, q), _fk_jit(arm, jnp.asarray(q))):
            np.testing.assert_allclose(np.asarray(got), T, atol=TOL, rtol=0)
        for got in (K.geometric_jacobian(arm, q), _jac_jit(arm, jnp.asarray(q))):
            np.testing.assert_allclose(np.asarray(got), J, atol=TOL, rtol=0)
        for got in (K.ee_position(arm, q), _pos_jit(arm, jnp.asarray(q))):
            np.testing.assert_allclose(np.asarray(got), T[:3, 3], atol=TOL, rtol=0)
        frames = np.asarray(K.link_frames(arm, q))
        np.testing.assert_allclose(frames[-1] @ np.asarray(arm.tool), T, atol=TOL, rtol=0)
        # The carriage's frame is the track's displacement along x (the plate is folded later).
        np.testing.assert_allclose(frames[1][:3, 3], [q[0], 0.0, 0.0], atol=TOL, rtol=0)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_sigma_matches_rtb_prismatic_rows_and_the_chain(convention):
    rng = np.random.default_rng(1 if convention == "standard" else 2)
    n = 5
    sigma = [1, 0, 0, 1, 0]
    a, d = rng.normal(size=n) * 0.3, rng.normal(size=n) * 0.3
    alpha, offset = rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)
    links = []
    for i in range(n):
        if convention == "standard":
            cls = rtb.PrismaticDH if sigma[i] else rtb.RevoluteDH
        else:
            cls = rtb.PrismaticMDH if sigma[i] else rtb.RevoluteMDH
        # rtb: a prismatic row's constant angle is `theta` and its d at q = 0 is `offset`.
        links.append(cls(theta=offset[i], a=a[i], alpha=alpha[i], offset=d[i]) if sigma[i]
                     else cls(d=d[i], a=a[i], alpha=alpha[i], offset=offset[i]))
    ref = rtb.DHRobot(links)
    arm = DHRobot.from_dict({"a": a.tolist(), "d": d.tolist(), "alpha": alpha.tolist(),
                             "offset": offset.tolist(), "convention": convention,
                             "sigma": sigma, "q_min": [-1.0] * n, "q_max": [1.0] * n})
    assert arm.prismatic == (True, False, False, True, False)
    chain = arm.to_chain()
    assert chain.joint_types == arm.joint_types
    for q in rng.uniform(-1, 1, (4, n)):
        T, J = ref.fkine(q).A, ref.jacob0(q)
        for robot in (arm, chain):
            np.testing.assert_allclose(np.asarray(K.forward_kinematics(robot, q)), T,
                                       atol=TOL, rtol=0)
            np.testing.assert_allclose(np.asarray(_fk_jit(robot, jnp.asarray(q))), T,
                                       atol=TOL, rtol=0)
            np.testing.assert_allclose(np.asarray(K.geometric_jacobian(robot, q)), J,
                                       atol=TOL, rtol=0)
            np.testing.assert_allclose(np.asarray(_pos_jit(robot, jnp.asarray(q))), T[:3, 3],
                                       atol=TOL, rtol=0)


def test_position_gradient_in_the_track_is_its_axis_and_matches_finite_differences():
    arm = robots.ur5_on_rail()
    q = jnp.asarray(_configs(arm, 1, 3)[0])
    D = np.asarray(jax.jacfwd(K.ee_position, argnums=1)(arm, q))
    assert np.all(np.isfinite(D))
    # Moving the track by dq moves every point of the arm by dq along the world x axis.
    np.testing.assert_allclose(D[:, 0], [1.0, 0.0, 0.0], atol=1e-12, rtol=0)
    h = 1e-6
    for j in range(arm.n):
        e = jnp.zeros(arm.n).at[j].set(h)
        fd = (np.asarray(K.ee_position(arm, q + e)) - np.asarray(K.ee_position(arm, q - e))) / (2 * h)
        np.testing.assert_allclose(D[:, j], fd, atol=1e-8, rtol=0)
    g = jax.grad(lambda q: jnp.sum(K.ee_position(arm, q) ** 2))(q)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(float(g[0]), 2 * float(K.ee_position(arm, q)[0]), atol=1e-12)


TOY = """<robot name="slide">
  <link name="base"/><link name="l1"/><link name="l2"/>
  <joint name="lift" type="prismatic"><parent link="base"/><child link="l1"/>
    <origin xyz="0.1 0 0.3" rpy="0 0 0.5"/><axis xyz="0 0 1"/>
    <limit lower="-0.1" upper="0.3" velocity="0.5" effort="200"/></joint>
  <joint name="turn" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.2 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="2" effort="10"/></joint>
  <link name="tip"/>
  <joint name="tool" type="fixed"><parent link="l2"/><child link="tip"/>
    <origin xyz="0.1 0 0"/></joint>
</robot>"""


def test_urdf_reads_a_prismatic_joint_with_limits_in_metres():
    arm = from_urdf(TOY)
    assert arm.joint_types == ("prismatic", "revolute")
    np.testing.assert_array_equal(np.asarray(arm.q_min), [-0.1, -1.0])
    np.testing.assert_array_equal(np.asarray(arm.q_max), [0.3, 1.0])
    np.testing.assert_array_equal(np.asarray(arm.qd_max), [0.5, 2.0])
    np.testing.assert_array_equal(np.asarray(arm.tau_rated), [200.0, 10.0])
    # By hand: the lift raises everything by q0 from 0.3 m; the turn joint sits 0.2 m out
    # along the lift frame's x (yawed 0.5 rad), the tool 0.1 m further along 0.5 + q1.
    q = np.array([0.25, 0.4])
    p = np.asarray(K.ee_position(arm, q))
    np.testing.assert_allclose(p, [0.1 + 0.2 * math.cos(0.5) + 0.1 * math.cos(0.9),
                                   0.2 * math.sin(0.5) + 0.1 * math.sin(0.9), 0.55],
                               atol=1e-15)
    with pytest.raises(ValueError, match="prismatic joint needs <limit"):
        from_urdf(TOY.replace('<limit lower="-0.1" upper="0.3" velocity="0.5" effort="200"/>',
                              ""))


def test_limit_keys_by_unit_round_trip_and_a_degree_key_on_the_track_is_refused():
    arm = robots.ur5_on_rail()
    spec = arm.to_dict()
    assert spec["joint_types"][0] == "prismatic"
    assert spec["q_min_m"] == [0.0] and spec["q_max_m"] == [2.0] and len(spec["q_min_deg"]) == 6
    back = Chain.from_dict(spec)
    assert back.joint_types == arm.joint_types
    for f in ("q_min", "q_max", "qd_max", "qdd_max", "tau_rated", "origin_xyz"):
        np.testing.assert_allclose(np.asarray(getattr(back, f)), np.asarray(getattr(arm, f)),
                                   rtol=1e-14, atol=1e-15)
    bad = dict(spec, q_min_deg=[0.0] + spec["q_min_deg"])  # 7 values: the track's in degrees
    with pytest.raises(ValueError, match=r"q_min_deg: .*joint 1 \('rail'\) is prismatic.*q_min_m"):
        Chain.from_dict(bad)
    spec.pop("q_max_m")
    with pytest.raises(ValueError, match=r"q_max: required for prismatic joint 1 \('rail'\)"):
        Chain.from_dict(spec)
    with pytest.raises(ValueError, match="q_min_m: this arm has no prismatic joint"):
        Chain.from_dict(dict(robots.iiwa14().to_dict(), q_min_m=[0.0]))
    with pytest.raises(ValueError, match="lower limit above upper at joint 1, prismatic"):
        arm.replace(q_min=np.r_[3.0, np.asarray(arm.q_min)[1:]])


def test_config_keys_by_unit_for_the_track():
    from mrel_jax.app import config

    arm = config.build_robot({"preset": "ur5_on_rail", "qd_max_m_per_s": 0.5,
                              "qd_max_deg_per_s": 90.0})
    np.testing.assert_allclose(np.asarray(arm.qd_max), [0.5] + [math.pi / 2] * 6, rtol=1e-15)
    with pytest.raises(config.ConfigError, match=r"robot.q_min_deg: .*'rail'.*q_min_m"):
        config.build_robot({"preset": "ur5_on_rail", "q_min_deg": [0.0] * 7})
    with pytest.raises(config.ConfigError, match=r"error_model.const_m: required .*'rail'"):
        config.build_error_model({"const_deg": 0.005}, arm)
    with pytest.raises(config.ConfigError, match=r"error_model.const_deg: .*'rail'.*metre keys"):
        config.build_error_model({"const_deg": [0.005] * 7, "const_m": 1e-5}, arm)
    with pytest.raises(config.ConfigError, match="error_model.const_m: for prismatic joints"):
        config.build_error_model({"const_m": 1e-5}, robots.iiwa14())


def test_error_model_std_of_the_track_is_in_metres():
    arm = robots.ur5_on_rail()
    model = E.QuadraticErrorModel.for_robot(arm, coeff_per_deg2=1e-6, const_deg=0.01,
                                            const_m=5e-5, coeff_per_m2=1e-5, center_m=1.0)
    q = np.array([1.5, 0.3, -0.2, 1.0, 0.0, -2.0, 3.0])
    std = np.asarray(model.std(jnp.asarray(q)))
    assert std[0] == pytest.approx(1e-5 * 0.5 ** 2 + 5e-5, rel=1e-15)
    deg = np.degrees(q[1:])
    np.testing.assert_allclose(std[1:], np.radians(1e-6 * deg ** 2 + 0.01), rtol=1e-14)
    var = E.QuadraticErrorModel.for_robot(arm, const_m=4e-10, coeff_per_m2=0.0,
                                          reading="variance")
    assert float(var.std(jnp.asarray(q))[0]) == pytest.approx(2e-5, rel=1e-12)
    # The least-error track position is the model's centre (inside [0, 2] m); the angles' is 0.
    tt = np.asarray(E.theta_tilde(model, arm))
    assert tt[0] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(tt[1:], 0.0, atol=1e-6)
    with pytest.raises(ValueError, match=r"error_model: the robot's prismatic joints \('rail'\)"):
        E.theta_tilde(E.paper_error_model(), arm)
    with pytest.raises(ValueError, match="const_m: required with prismatic joints"):
        E.QuadraticErrorModel.for_robot(arm)
    # A model for an all-revolute arm is eq. 23's: the same leaves (none added).
    plain = E.QuadraticErrorModel.for_robot(robots.iiwa14())
    assert plain.prismatic == () and len(jax.tree_util.tree_leaves(plain)) == 4
    assert plain.to_dict() == E.paper_error_model().to_dict()


def test_h_unit_deg_scales_the_revolute_joints_only():
    arm = robots.ur5_on_rail()
    q = jnp.asarray([1.0, 1.5708, -1.2217, 1.9199, -2.2689, -1.5708, 0.0])
    tt = q + 0.1
    dx = jnp.zeros(6)

    def step(unit, w):
        s = planning.PlanSettings(h_unit=unit)
        q1 = planning.plan_step(arm, s, tt, q, dx, w, jnp.zeros(3), jnp.eye(3))[0]
        return np.asarray(q1 - q)

    track_only = jnp.zeros(7).at[0].set(0.01)
    np.testing.assert_array_equal(step("deg", track_only), step("rad", track_only))
    joint_only = jnp.zeros(7).at[2].set(0.01)
    rad = step("rad", joint_only)
    np.testing.assert_allclose(step("deg", joint_only), rad * 180 / math.pi, rtol=0,
                               atol=1e-11 * np.abs(rad).max() * 180 / math.pi)
    assert np.abs(step("rad", joint_only)).max() > 1e-6  # the null-space term moves the arm


def test_reach_bound_covers_the_track():
    arm = robots.ur5_on_rail()
    bound = float(K.reach_bound(arm))
    qs = _configs(arm, 200, 4)
    qs[:, 0] = np.where(np.arange(200) % 2, 2.0, 0.0)  # the track at either end
    dist = np.linalg.norm([np.asarray(K.ee_position(arm, q)) for q in qs], axis=1)
    assert dist.max() <= bound and bound < dist.max() + 2.0


def _digest(*arrays) -> str:
    return hashlib.sha256(b"".join(np.asarray(a, dtype=np.float64).tobytes()
                                   for a in arrays)).hexdigest()[:16]


# The committed code's outputs before joint kinds existed (785f4b7, XLA:CPU under the suite's
# flags, conftest.TEST_XLA_FLAGS, on the development machine), at Q: (FK, J, ee_position)
# eager, then (FK, J, ee_position) jitted and link_frames; then eq. 23's std along two rows and
# theta_tilde on the iiwa. Equal digests mean equal bits: an all-revolute arm runs the
# arithmetic it ran before. (Another CPU's XLA may round differently: then regenerate them
# from that commit, as the digests' comment in the commit message says.)
Q = np.array([0.1, 0.5, -0.3, -1.2, 0.4, 0.9, -0.2])
BEFORE = {"iiwa14": ("e91ec2c239a69f67", "e04d6644a852a713"),
          "paper_arm": ("e56d7425ebd73d26", "41841b7756238e20")}
BEFORE_STD = ("17d0f0ed75793b8f", "d4817aa5497628e7")


@pytest.mark.parametrize("name", sorted(BEFORE))
def test_an_all_revolute_arm_is_bit_identical_to_the_code_before_joint_kinds(name):
    arm = robots.PRESETS[name]()
    assert not arm.has_prismatic and "joint_types" not in arm.to_dict()
    assert "sigma" not in arm.to_dict()
    eager = (K.forward_kinematics(arm, Q), K.geometric_jacobian(arm, Q), K.ee_position(arm, Q))
    traced = (_fk_jit(arm, jnp.asarray(Q)), _jac_jit(arm, jnp.asarray(Q)),
              _pos_jit(arm, jnp.asarray(Q)), K.link_frames(arm, Q))
    assert (_digest(*eager), _digest(*traced)) == BEFORE[name]
    model = E.paper_error_model()
    std = E.joint_std_along(model, jnp.stack([jnp.asarray(Q), 2 * jnp.asarray(Q)]))
    assert (_digest(std), _digest(E.theta_tilde(model, robots.iiwa14()))) == BEFORE_STD


def test_the_track_arm_runs_every_default_stage_end_to_end(tmp_path):
    """The shipped example at the workflow suite's small sizes through the command line."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import test_workflows

    cfg = test_workflows._small_example(ROOT / "docs" / "examples" / "ur5_rail.toml", tmp_path)
    out = tmp_path / "out"
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-m", "mrel_jax", "reproduce", "--config", str(cfg),
                           "--out", str(out)], capture_output=True, text=True, timeout=900,
                          env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    inputs = summary["inputs"]
    assert inputs["robot"]["joint_types"][0] == "prismatic"
    assert inputs["error_model"]["prismatic"][0] is True
    assert "prismatic" in inputs["units"]["angle"]
    text = json.dumps(summary)
    assert "NaN" not in text


def test_reach_bounds_hold_with_a_track():
    """`max_possible_error_m` and `lever_arms_m` on the UR5 on its track: no two random
    configurations are farther apart, and every joint's Jacobian column (rad or m) is no longer
    than its lever (1 for the track: its error moves the tool by itself)."""
    import mrel_jax as mj
    from mrel_jax import reliability as rel
    from mrel_jax.reliability import bounds

    arm = mj.robots.ur5_on_rail()
    rng = np.random.default_rng(3)
    lo = np.clip(np.asarray(arm.q_min), -7, 7)
    hi = np.clip(np.asarray(arm.q_max), -7, 7)
    qs = lo + (hi - lo) * rng.random((300, arm.n))
    qs[0], qs[1] = lo, hi  # the track at both ends
    p = np.stack([np.asarray(mj.ee_position(arm, q)) for q in qs])
    assert np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)) <= rel.max_possible_error_m(arm)
    lever = bounds.lever_arms_m(arm)
    assert lever[0] == 1.0
    for q in qs[:50]:
        Jv = np.asarray(mj.geometric_jacobian(arm, q))[:3]
        assert np.all(np.linalg.norm(Jv, axis=0) <= lever + 1e-12)


def test_degrees_for_a_task_on_a_track_are_refused_naming_the_key(tmp_path):
    from mrel_jax.app import config

    cfg = tmp_path / "c.toml"
    cfg.write_text('[robot]\npreset = "ur5_on_rail"\nI_r = 1.0\n[task]\n'
                   'q0_deg = [0, 0, 0, 0, 0, 0, 0]\ntarget_position_m = [0.5, 0.2, 0.4]\n'
                   'tracking_tolerance_m = 0.005\n[reliability]\nthreshold_m = 0.0003\n')
    with pytest.raises(config.ConfigError, match=r"^task\.q0_deg: the arm has a prismatic joint "
                                                 r"\(rail, metres\).*give q0 in SI"):
        config.load(cfg)
