"""URDF arms (`arm.urdf.from_urdf`, `robot.Chain`) against roboticstoolbox-python's URDF models,
DH tables rewritten as chains against the DH kernels, gradients against finite differences,
every malformed input's message, and the pipeline end to end on a URDF arm."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mrel_jax  # noqa: F401  (float64)
from mrel_jax.arm import kinematics as K
from mrel_jax.arm import robots
from mrel_jax.arm.robot import Chain
from mrel_jax.arm.urdf import from_urdf

rtb = pytest.importorskip("roboticstoolbox")
ROOT = Path(__file__).resolve().parents[1]


def _expand(relpath, extra=None):
    """URDF text of an rtb-data xacro file, expanded as roboticstoolbox-python expands it."""
    import rtbdata
    from xacrodoc import XacroDoc, packages

    root = Path(rtbdata.__file__).parent / "xacro"
    packages.update_package_cache({d.name: str(d) for d in root.iterdir() if d.is_dir()})
    packages.update_package_cache({k: str(root / v) for k, v in (extra or {}).items()})
    return XacroDoc.from_file(root / relpath).to_urdf_string()


@pytest.fixture(scope="module")
def rtb_panda():
    return rtb.models.URDF.Panda()


@pytest.fixture(scope="module")
def rtb_lbr():
    return rtb.models.URDF.LBR()


def _random_q(arm, rng, count=12):
    lo, hi = np.asarray(arm.q_min), np.asarray(arm.q_max)
    return rng.uniform(lo, hi, size=(count, arm.n))


def _compare(arm, model, end, rng, tol=1e-12):
    for q in _random_q(arm, rng):
        T_ref = model.fkine(q, end=end).A
        J_ref = model.jacob0(q, end=end)
        T = np.asarray(K.forward_kinematics(arm, jnp.asarray(q)))
        T_traced = np.asarray(jax.jit(K.forward_kinematics)(arm, jnp.asarray(q)))
        J = np.asarray(K.geometric_jacobian(arm, jnp.asarray(q)))
        p = np.asarray(K.ee_position(arm, jnp.asarray(q)))
        np.testing.assert_allclose(T, T_ref, atol=tol, rtol=0)
        np.testing.assert_allclose(T_traced, T_ref, atol=tol, rtol=0)
        np.testing.assert_allclose(J, J_ref, atol=tol, rtol=0)
        np.testing.assert_allclose(p, T_ref[:3, 3], atol=tol, rtol=0)


def test_panda_from_xacro_text_matches_rtb(rtb_panda):
    # The same expanded file feeds both: the arm with its hand, the chain picked to the flange.
    text = _expand("qut_frankie_description/robots/panda_arm_hand.urdf.xacro")
    arm = from_urdf(text, "panda_link0", "panda_link8")
    assert arm.n == 7 and arm.joint_names[0] == "panda_joint1"
    _compare(arm, rtb_panda, "panda_link8", np.random.default_rng(0))
    # The hand's fingers (prismatic) make the default tip ambiguous: the user must name it.
    with pytest.raises(ValueError, match="leaf links .* name tip_link"):
        from_urdf(text)
    # The hand frame as tip: the fixed joint link8 -> hand folds into the tool.
    hand = from_urdf(text, tip_link="panda_hand")
    _compare(hand, rtb_panda, "panda_hand", np.random.default_rng(1))


def test_shipped_presets_match_rtb(rtb_panda, rtb_lbr):
    _compare(robots.panda_urdf(), rtb_panda, "panda_link8", np.random.default_rng(2))
    _compare(robots.iiwa14(), rtb_lbr, "tool0", np.random.default_rng(3))
    # Limits come from the file (rtb reads the same file).
    np.testing.assert_allclose(np.asarray(robots.iiwa14().q_max), rtb_lbr.qlim[1], atol=0)


def test_lbr_xacro_text_matches_rtb(rtb_lbr):
    text = _expand("kuka_description/kuka_lbr_iiwa/urdf/lbr_iiwa_14_r820.xacro",
                   {"kuka_lbr_iiwa_support": "kuka_description/kuka_lbr_iiwa"})
    arm = from_urdf(text)  # the one leaf: tool0
    _compare(arm, rtb_lbr, "tool0", np.random.default_rng(4))


def test_kinova_gen3_matches_rtb():
    try:
        model = rtb.models.URDF.KinovaGen3()
    except Exception as exc:  # its description comes from robot_descriptions (a download)
        pytest.skip(f"KinovaGen3 model not available here (the Gen3 file below is checked "
                    f"offline against rtb's reader): {exc}")
    path = getattr(model, "_urdf_filepath", "")
    if not path.endswith(".urdf"):
        pytest.skip("KinovaGen3's URDF file path is not exposed")
    arm = from_urdf(path, model.base_link.name, model.ee_links[0].name)
    _compare(arm, model, model.ee_links[0].name, np.random.default_rng(5))


KINOVA = Path(__file__).resolve().parent / "data" / "kinova_gen3_2f85.urdf"


@pytest.fixture(scope="module")
def rtb_kinova():
    """roboticstoolbox-python's own URDF reader on the Kinova Gen3 file (no download: the
    KinovaGen3 model above fetches its description from GitHub)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # Robot.URDF, kept for its reader
        return rtb.Robot.URDF(str(KINOVA))


@pytest.mark.parametrize("tip", ["gen3_end_effector_link", "gen3_bracelet_link",
                                 "wrist_mounted_camera_color_optical_frame"])
def test_kinova_gen3_file_matches_rtbs_reader(rtb_kinova, tip):
    """An arm no other test names, read by both: continuous joints (no limits in the file,
    +-2 pi by our policy), a world link and fixed joints before the arm, a gripper with mimic
    joints and a camera beside the chain, the tip behind fixed joints folded into the tool."""
    arm = from_urdf(KINOVA, tip_link=tip)
    assert arm.n == 7 and arm.joint_names == tuple(f"gen3_joint_{i}" for i in range(1, 8))
    np.testing.assert_allclose(np.asarray(arm.qd_max), [1.3963] * 4 + [1.2218] * 3, atol=0)
    np.testing.assert_allclose(np.asarray(arm.tau_rated), [39.0] * 4 + [9.0] * 3, atol=0)
    ets = rtb_kinova.ets(start="world", end=tip)
    assert ets.n == 7
    # The revolute joints' limits as rtb reads them; the continuous ones by our stated policy.
    lo, hi = np.asarray(arm.q_min), np.asarray(arm.q_max)
    np.testing.assert_allclose([lo[[1, 3, 5]], hi[[1, 3, 5]]], ets.qlim[:, [1, 3, 5]], atol=0)
    np.testing.assert_allclose(hi[[0, 2, 4, 6]], 2 * np.pi, atol=0)
    np.testing.assert_allclose(lo[[0, 2, 4, 6]], -2 * np.pi, atol=0)
    for q in _random_q(arm, np.random.default_rng(7)):
        T = np.asarray(K.forward_kinematics(arm, jnp.asarray(q)))
        np.testing.assert_allclose(T, ets.fkine(q).A, atol=1e-12, rtol=0)
        J = np.asarray(jax.jit(K.geometric_jacobian)(arm, jnp.asarray(q)))
        np.testing.assert_allclose(J, ets.jacob0(q), atol=1e-12, rtol=0)


def test_kinova_gripper_tip_is_refused_at_its_mimic_joint():
    with pytest.raises(ValueError, match="gen3_robotiq_85_right_knuckle_joint.*mimic"):
        from_urdf(KINOVA, tip_link="gen3_robotiq_85_right_knuckle_link")


@pytest.mark.parametrize("make", [lambda: robots.paper_arm("standard"),
                                  lambda: robots.paper_arm("modified"), robots.panda])
def test_dh_as_chain_equals_dh_kernels(make):
    rng = np.random.default_rng(6)
    base = np.asarray(K._frame_to_transform(K._frame_from_transform(
        np.asarray(robots.panda_urdf().placements()[3]))))
    dh = make()
    dh = dh.replace(offset=rng.uniform(-1, 1, dh.n), base=base,
                    tool=np.asarray(robots.iiwa14().placements()[1]))
    chain = dh.to_chain()
    scale = float(K.reach_bound(dh))
    for q in _random_q(dh, rng, 10):
        q = jnp.asarray(q)
        for f in (K.forward_kinematics, K.geometric_jacobian, K.ee_position):
            np.testing.assert_allclose(np.asarray(f(chain, q)), np.asarray(f(dh, q)),
                                       atol=1e-14 * max(1.0, scale), rtol=0)
        np.testing.assert_allclose(np.asarray(jax.jit(K.forward_kinematics)(chain, q)),
                                   np.asarray(jax.jit(K.forward_kinematics)(dh, q)),
                                   atol=1e-14 * max(1.0, scale), rtol=0)


EAGER_FNS = (K.forward_kinematics, K.geometric_jacobian, K.ee_position, K.fk_and_jacobian)


def test_eager_chain_calls_equal_traced_calls_and_follow_new_arms():
    """An eager call on a concrete Chain reuses the arm's constants (computed once per Chain
    object): it must give the traced program's numbers, and a new arm (new placements) or a
    Chain whose leaves can change in place (NumPy arrays) must never see stale constants."""
    rng = np.random.default_rng(21)
    arm = robots.iiwa14()
    moved = arm.replace(origin_xyz=np.asarray(arm.origin_xyz) + rng.normal(0, 0.02, (7, 3)))
    for q in _random_q(arm, rng, 3):
        q = jnp.asarray(q)
        for a in (arm, moved, arm):  # alternating: each arm keeps its own constants
            for f in EAGER_FNS:
                jax.tree.map(lambda e, t: np.testing.assert_allclose(
                    np.asarray(e), np.asarray(t), atol=1e-15, rtol=0), f(a, q), jax.jit(f)(a, q))
        assert float(jnp.max(jnp.abs(K.ee_position(arm, q) - K.ee_position(moved, q)))) > 1e-3
    mutable = jax.tree.map(np.array, arm)  # rebuilt without validation: NumPy leaves
    q = jnp.asarray(_random_q(arm, rng, 1)[0])
    before = np.asarray(K.ee_position(mutable, q))
    mutable.origin_xyz[6, 2] += 0.25
    after = np.asarray(K.ee_position(mutable, q))
    np.testing.assert_allclose(after, np.asarray(jax.jit(K.ee_position)(mutable, q)), atol=1e-15)
    assert np.abs(after - before).max() > 0.01


def test_eager_chain_constants_are_released_with_their_arm_and_compile_once():
    import gc

    from _oracles import lowered_programs

    rng = np.random.default_rng(22)
    q = jnp.asarray(_random_q(robots.iiwa14(), rng, 1)[0])
    held = len(K._EAGER_CONSTANTS)
    arms = [robots.iiwa14().replace(origin_xyz=np.asarray(robots.iiwa14().origin_xyz) + d)
            for d in rng.normal(0, 0.01, (3, 7, 3))]
    for f in EAGER_FNS:
        f(arms[0], q)
    with lowered_programs() as again:  # new arms of the same shape: no new program
        for a in arms[1:]:
            for f in EAGER_FNS:
                f(a, q)
    assert again() == 0
    assert len(K._EAGER_CONSTANTS) == held + 3
    del arms, a
    gc.collect()
    assert len(K._EAGER_CONSTANTS) == held


def test_gradient_wrt_placements_matches_finite_differences():
    arm = robots.iiwa14()
    q = jnp.asarray(np.radians([10.0, 40.0, -20.0, -70.0, 30.0, 60.0, -15.0]))

    def out(xyz, rpy):  # a position row and the Jacobian (the scan kernel) in one scalar
        a = arm.replace(origin_xyz=xyz, origin_rpy=rpy)
        return (K.ee_position(a, q) @ jnp.array([1.0, -0.5, 2.0])
                + jnp.sum(K.geometric_jacobian(a, q) ** 2))

    xyz0, rpy0 = jnp.asarray(arm.origin_xyz), jnp.asarray(arm.origin_rpy)
    gx, gr = jax.jit(jax.grad(out, argnums=(0, 1)))(xyz0, rpy0)
    h = 1e-6
    E = jnp.eye(21).reshape(21, 7, 3) * h
    f = jax.jit(jax.vmap(out))
    fdx = (f(xyz0[None] + E, jnp.broadcast_to(rpy0, E.shape))
           - f(xyz0[None] - E, jnp.broadcast_to(rpy0, E.shape))) / (2 * h)
    fdr = (f(jnp.broadcast_to(xyz0, E.shape), rpy0[None] + E)
           - f(jnp.broadcast_to(xyz0, E.shape), rpy0[None] - E)) / (2 * h)
    np.testing.assert_allclose(np.asarray(gx).ravel(), np.asarray(fdx), atol=1e-7)
    np.testing.assert_allclose(np.asarray(gr).ravel(), np.asarray(fdr), atol=1e-7)
    assert float(jnp.max(jnp.abs(gx))) > 0.1 and float(jnp.max(jnp.abs(gr))) > 0.1


def test_chain_built_inside_grad_and_batched():
    arm = robots.panda_urdf()
    q = jnp.asarray(np.radians([0.0, -20.0, 0.0, -120.0, 0.0, 100.0, 45.0]))

    def f(z):
        xyz = jnp.asarray(arm.origin_xyz).at[2, 1].set(z)
        c = Chain(origin_xyz=xyz, origin_rpy=arm.origin_rpy, axis=arm.axis, tool=arm.tool)
        return K.ee_position(c, q)[2]

    z0 = float(arm.origin_xyz[2, 1])
    g = jax.grad(f)(z0)
    fd = (f(z0 + 1e-6) - f(z0 - 1e-6)) / 2e-6
    assert abs(float(g) - float(fd)) < 1e-8
    batch = jax.tree.map(lambda *x: jnp.stack(x), arm, arm.replace(
        origin_xyz=np.asarray(arm.origin_xyz) + 0.01))
    p = jax.vmap(K.ee_position, in_axes=(0, None))(batch, q)
    np.testing.assert_allclose(p[0], K.ee_position(arm, q), atol=1e-15)
    assert float(jnp.max(jnp.abs(p[1] - p[0]))) > 1e-3


ARM = """<robot name="toy">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
  <joint name="j1" type="{t1}"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>{lim1}</joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.4 0 0" rpy="0 1.2 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" velocity="2" effort="10"/>{mimic}</joint>
  <joint name="jt" type="fixed"><parent link="l2"/><child link="tip"/>
    <origin xyz="0.1 0 0"/></joint>
</robot>"""


def toy(t1="revolute", lim1='<limit lower="-2" upper="2" velocity="0" effort="0"/>', mimic=""):
    return ARM.format(t1=t1, lim1=lim1, mimic=mimic)


def test_toy_arm_rules():
    arm = from_urdf(toy())
    assert arm.n == 2 and arm.joint_names == ("j1", "j2")
    np.testing.assert_allclose(np.asarray(arm.tool)[:3, 3], [0.1, 0, 0])
    assert np.isinf(np.asarray(arm.qd_max)[0]) and np.isinf(np.asarray(arm.tau_rated)[0])
    assert float(arm.qd_max[1]) == 2.0 and float(arm.tau_rated[1]) == 10.0
    cont = from_urdf(toy("continuous", ""))
    np.testing.assert_allclose(np.asarray(cont.q_min)[0], -2 * np.pi)
    np.testing.assert_allclose(np.asarray(cont.q_max)[0], 2 * np.pi)


@pytest.mark.parametrize("text, base, tip, message", [
    ("<robot><link name='a'>", None, None, "URDF text: not XML"),
    ("<html/>", None, None, "root element is <html>"),
    (toy(), None, "nowhere", "tip_link 'nowhere' not found"),
    (toy(), "nowhere", None, "base_link 'nowhere' not found"),
    (toy(), "l2", "l1", "not on one chain"),
    (toy("prismatic", ""), None, None, "joint 'j1': a prismatic joint needs <limit"),
    (toy("prismatic", '<limit lower="0.5" upper="0.5"/>'), None, None,
     "joint 'j1': limit lower 0.5 must be below upper 0.5 m"),
    (toy("floating"), None, None, "joint 'j1': type floating is not supported"),
    (toy("planar"), None, None, "joint 'j1': type planar is not supported"),
    (toy("hinge"), None, None, "joint 'j1': unknown joint type 'hinge'"),
    (toy(mimic='<mimic joint="j1"/>'), None, None, "joint 'j2': mimic joints are not supported"),
    (toy(lim1=""), None, None, "joint 'j1': a revolute joint needs <limit"),
    (toy(lim1='<limit lower="1" upper="1"/>'), None, None, "joint 'j1': limit lower 1.0 must be"),
    (toy().replace('xyz="0 1 0"', 'xyz="0 0 0"'), None, None, "joint 'j2': axis xyz is the zero"),
    (toy().replace('xyz="0.4 0 0"', 'xyz="0.4 0"'), None, None,
     "joint 'j2': origin xyz: must be 3 finite numbers"),
    (toy().replace('<child link="tip"/>', '<child link="tap"/>'), None, None,
     "joint 'jt': child link 'tap' is not declared"),
    (toy().replace('<link name="tip"/>', '<link name="tip"/><link name="x"/>'), None, None,
     "the links form 2 trees"),
    (toy(), "l2", "tip", "no revolute, continuous or prismatic joint between 'l2' and 'tip'"),
])
def test_malformed_input_messages(text, base, tip, message):
    with pytest.raises(ValueError, match=message):
        from_urdf(text, base, tip)


def test_malformed_files(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.urdf: URDF file does not exist"):
        from_urdf(tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'/>")
    with pytest.raises(ValueError, match=r"bad\.urdf: not XML"):
        from_urdf(bad)


# The toy arm written as xacro: j2's placement through a property, the fixed tip through a macro.
XACRO = """<robot name="toy" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:property name="reach" value="0.4"/>
  <xacro:macro name="tip_of" params="parent">
    <link name="tip"/>
    <joint name="jt" type="fixed"><parent link="${parent}"/><child link="tip"/>
      <origin xyz="0.1 0 0"/></joint>
  </xacro:macro>
  <link name="base"/><link name="l1"/><link name="l2"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" velocity="0" effort="0"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="${reach} 0 0" rpy="0 1.2 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" velocity="2" effort="10"/></joint>
  <xacro:tip_of parent="l2"/>
</robot>"""


def test_xacro_is_refused_with_a_command_that_expands_it(tmp_path):
    """A xacro file (by its name or by its xacro elements) names the expander and the command;
    run as written, that command gives a URDF file this reader takes. (The message once sent
    users to a roboticstoolbox tool that no longer exists, and a xacro file with a .urdf name
    failed on its first ${...} as "origin xyz: must be 3 numbers".)"""
    import shlex

    exe = Path(sys.executable).parent / "xacrodoc"
    for name, urdf in (("toy.urdf.xacro", "toy.urdf"), ("toy.xacro", "toy.urdf"),
                       ("toy.urdf", "toy.expanded.urdf")):
        src = tmp_path / name
        src.write_text(XACRO)
        with pytest.raises(ValueError) as exc:
            from_urdf(src)
        msg = str(exc.value)
        assert msg.startswith(f"{src}: ") and "not URDF" in msg, msg
        assert "pip install xacrodoc" in msg and "ROS's `xacro " in msg, msg
        assert "roboticstoolbox" not in msg
        command = msg.split("`")[1]
        assert command == f"xacrodoc {src} -o {tmp_path / urdf}", msg
        if exe.exists():  # the command works as written, and does not overwrite its source
            subprocess.run([str(exe), *shlex.split(command)[1:]], check=True,
                           capture_output=True, timeout=120)
            assert src.read_text() == XACRO
            np.testing.assert_allclose(K.ee_position(from_urdf(tmp_path / urdf), np.zeros(2)),
                                       K.ee_position(from_urdf(toy()), np.zeros(2)))
            (tmp_path / urdf).unlink()
    # Text: the Python call that expands it. Also without the xmlns declaration, which does not
    # even parse as XML ("unbound prefix").
    for text in (XACRO, XACRO.replace(' xmlns:xacro="http://www.ros.org/wiki/xacro"', "")):
        with pytest.raises(ValueError, match=r"^URDF text: xacro source .*not URDF; .*"
                           r"XacroDoc\.from_string\(text\)\.to_urdf_string\(\)"):
            from_urdf(text)


def test_pipeline_needs_seven_joints():
    from mrel_jax import experiment

    with pytest.raises(ValueError, match="^robot: has 2 joints.*needs at least 7 joints"):
        experiment.Config(from_urdf(toy()), experiment.paper_config().task)


SMALL_IIWA = """
[robot]
preset = "iiwa14"
[task]
q0_deg = [0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0]
target_position_m = [0.62, 0.04, 0.40]
target_angles_rad = [3.141592653589793, 0.17453292519943295, 3.141592653589793]
duration_s = 2.0
accel_time_s = 0.5
dt_s = 0.1
tracking_tolerance_m = 0.005
[reliability]
threshold_m = 0.0005
runs = 50
fresh_runs = 400
[optimizer]
n_sweep = 7
max_steps = 5
[beyond]
train_runs = 16
max_steps = 3
[readings]
enabled = false
"""


@pytest.mark.slow
def test_reproduce_end_to_end_on_iiwa14(tmp_path):
    """`mrel-jax reproduce` on the shipped iiwa at a small size (20 cycles, 50 runs): planning,
    Monte Carlo, gradient tuning, the tracking optimum, the free path and P_f, in a subprocess
    (every program compiles afresh for a new arm: minutes of CPU)."""
    cfg = tmp_path / "iiwa.toml"
    cfg.write_text(SMALL_IIWA)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "mrel_jax", "reproduce", "--config", str(cfg),
                           "--out", str(out), "-q"], capture_output=True, text=True,
                          timeout=1200, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    text = json.dumps(summary)
    assert "iiwa14" in text and "NaN" not in text


def test_config_urdf_relative_path_and_overrides(tmp_path):
    from mrel_jax.app import config as C

    (tmp_path / "arms").mkdir()
    (tmp_path / "arms" / "panda.urdf").write_text(
        (ROOT / "mrel_jax" / "arm" / "data" / "panda.urdf").read_text())
    cfg = tmp_path / "c.toml"
    cfg.write_text('[robot]\nurdf = "arms/panda.urdf"\ntip_link = "panda_link8"\nI_r = 0.5\n'
                   'qd_max_deg_per_s = [100.0, 100, 100, 100, 150, 150, 150]\n'
                   '[task]\nq0_deg = [0, -20, 0, -120, 0, 100, 45]\n'
                   'target_position_m = [0.3, 0.1, 0.5]\ntracking_tolerance_m = 0.005\n'
                   '[reliability]\nthreshold_m = 0.0002\n')
    arm = C.load(cfg).config.robot  # cwd is the repository: the path is the config's
    assert isinstance(arm, Chain) and arm.n == 7
    np.testing.assert_allclose(np.asarray(arm.I_r), 0.5)
    np.testing.assert_allclose(np.asarray(arm.qd_max)[4], np.radians(150.0))
    np.testing.assert_allclose(np.asarray(arm.q_max), np.asarray(robots.panda().q_max))
    for text, message in [
        ('[robot]\nurdf = "none.urdf"\n', r"robot\.urdf: .*none\.urdf: URDF file does not exist"),
        ('[robot]\nurdf = "arms/panda.urdf"\nconvention = "standard"\n',
         r"robot\.convention: the DH convention \(standard or modified\) is for DH tables only"),
        ('[robot]\npreset = "iiwa14"\nq_min_deg = [1, 2]\n',
         r"robot\.q_min_deg: expected 7 values"),
        ('[robot]\npreset = "iiwa14"\nconvention = "modified"\n',
         r"robot\.convention: the DH convention .* the iiwa14 preset is a URDF arm"),
    ]:
        cfg.write_text(text)
        with pytest.raises(C.ConfigError, match=message):
            C.load(cfg)


def test_study_perturbs_a_joint_placement():
    from mrel_jax import study

    arm = robots.iiwa14()
    moved = study.perturb(arm, {("robot.origin_x_offset_m", 4): 0.01,
                                ("robot.origin_yaw_offset_deg", 2): 1.0})
    d_xyz = np.asarray(moved.origin_xyz) - np.asarray(arm.origin_xyz)
    d_rpy = np.asarray(moved.origin_rpy) - np.asarray(arm.origin_rpy)
    expect_xyz = np.zeros((7, 3))
    expect_xyz[3, 0] = 0.01
    expect_rpy = np.zeros((7, 3))
    expect_rpy[1, 2] = np.radians(1.0)
    np.testing.assert_allclose(d_xyz, expect_xyz, atol=1e-15)
    np.testing.assert_allclose(d_rpy, expect_rpy, atol=1e-15)
    with pytest.raises(ValueError, match="a_offset_m: the arm .Chain. has no a"):
        study.perturb(arm, {("robot.a_offset_m", 1): 0.01})


def test_study_md_lists_the_placement_keys_a_chain_takes():
    """docs/study.md's URDF table: each key offsets the documented component of the documented
    field by the value in the documented unit, and the table holds every key a Chain takes."""
    import re

    from mrel_jax import study

    text = (ROOT / "docs" / "study.md").read_text()
    table = text.split("| URDF arm (`Chain`)", 1)[1].split("\n\n", 1)[0]
    rows = re.findall(r"^  \| `(robot\.\w+)`\s*\| `(\w+)\[joint\]\[(\d)\]`\s*\| (m|degree)\s*\|$",
                      table, re.M)
    assert len(rows) == 6, table
    arm = robots.iiwa14()
    for key, field, comp, unit in rows:
        moved = study.perturb(arm, {(key, 3): 0.5})
        delta = np.asarray(getattr(moved, field)) - np.asarray(getattr(arm, field))
        expect = np.zeros_like(delta)
        expect[2, int(comp)] = 0.5 if unit == "m" else np.radians(0.5)
        np.testing.assert_allclose(delta, expect, atol=1e-15, err_msg=key)
    taken = []
    for key in study.PERTURBATIONS:
        try:
            study.perturb(arm, {(key, 1): 0.0})
            taken.append(key)
        except ValueError:
            pass
    assert sorted(k for k, *_ in rows) == sorted(taken)


def test_calibration_sensitivity_of_placements_matches_finite_differences():
    from mrel_jax.beyond import explain
    from mrel_jax.reliability.gaussian_ball import path_reliability as gaussian_reliability

    arm = robots.iiwa14()
    q0 = np.radians([0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0])
    q_path = jnp.asarray(q0 + np.linspace(0.0, 0.2, 8)[:, None] * np.ones(7))
    std = jnp.full(q_path.shape, 2e-4)
    thr = 3e-4
    s = explain.calibration_sensitivity(arm, q_path, std, thr)
    assert s.d_a is None and set(s.d_geometry) == {"origin_xyz", "origin_rpy"}
    assert 0.05 < s.reliability < 0.95
    h = 1e-6
    R = jax.jit(gaussian_reliability)
    for field, j, c in [("origin_xyz", 2, 2), ("origin_rpy", 3, 1)]:
        base = np.asarray(getattr(arm, field))
        up, dn = base.copy(), base.copy()
        up[j, c] += h
        dn[j, c] -= h
        fd = (float(R(arm.replace(**{field: up}), q_path, std, thr))
              - float(R(arm.replace(**{field: dn}), q_path, std, thr))) / (2 * h)
        g = float(s.d_geometry[field][j, c])
        assert abs(g - fd) < 1e-5 * max(1.0, abs(fd)), (field, j, c, g, fd)
