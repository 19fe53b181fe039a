"""`app.config`: the embedded paper preset, a user's TOML file merged on top of it key by key,
command-line overrides, and the messages of a bad file (one line, starting with the key the
user wrote).

Expectations come from the library's own presets and defaults (`robots`, `tasks`,
`joint_errors`, the settings dataclasses: the single source the preset must agree with), the
paper's section 5.2-5.3 numbers, and the configuration file as loaded without the change under
test; no run is computed here."""

import dataclasses
import json

import numpy as np
import pytest

from mrel_jax.accuracy import joint_errors
from mrel_jax.app import config
from mrel_jax.arm import robots
from mrel_jax.motion import tasks
from _oracles import SIX_JOINT_ARM, SMALL_TASK_TOML, SMALL_TOML  # noqa: E402

TASK_OK = SMALL_TASK_TOML  # the small run's task: a reachable line of 20 cycles


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _load_text(tmp_path, text):
    return config.load(_write(tmp_path, text))


# ----------------------------------------------------------------------------- the preset


def test_preset_is_the_paper_experiment_and_the_library_defaults():
    cfg = config.load().config
    assert cfg.robot.to_dict() == robots.paper_arm().to_dict()
    assert cfg.task.to_dict() == tasks.paper_task().to_dict()
    assert cfg.error_model.to_dict() == joint_errors.paper_error_model().to_dict()
    # Every settings table of the preset is the library's default: a user of `experiment.Config`
    # and of the command line runs the same experiment.
    for name, cls in config.SETTINGS.items():
        assert getattr(cfg, name) == cls(), name
    # The paper's numbers (section 5.2: 20 s at 50 ms; section 5.3: 0.03 m, 39.12 % before).
    assert cfg.task.cycles == 400
    assert cfg.reliability.threshold_m == 0.03
    assert cfg.reliability.matched_reliability == 0.3912


def test_flags_override_only_their_keys(tmp_path):
    path = _write(tmp_path, SMALL_TOML)
    flags = {"reliability.runs": 7, "reliability.seed": 3, "optimizer.mode": "closed",
             "robot.convention": "modified", "reliability.sampling": "systematic"}
    cfg = config.load(path, flags).config
    base = config.load(path).config
    assert cfg.reliability == dataclasses.replace(base.reliability, runs=7, seed=3,
                                                  sampling="systematic")
    assert cfg.optimizer == dataclasses.replace(base.optimizer, mode="closed")
    assert cfg.robot.to_dict() == robots.paper_arm("modified").to_dict()
    # What no flag names is the file's (on top of the preset's).
    assert cfg.task.to_dict() == base.task.to_dict()
    assert cfg.beyond == base.beyond and cfg.readings == base.readings
    assert cfg.error_model.to_dict() == base.error_model.to_dict()


def test_flag_errors_name_the_flag():
    with pytest.raises(config.ConfigError,
                       match=r"^--runs \(reliability.runs\): must be an integer >= 2"):
        config.load(None, {"reliability.runs": 1}, flags={"reliability.runs": "--runs"})


# ----------------------------------------------------------------------------- merging


def test_task_with_one_key_overrides_the_preset_key_by_key(tmp_path):
    loaded = _load_text(tmp_path, '[task]\norientation_convention = "euler_zyx"\n')
    task, paper = loaded.config.task, tasks.paper_task()
    assert task.orientation_convention == "euler_zyx"
    assert task.cycles == paper.cycles and task.duration_s == paper.duration_s
    np.testing.assert_allclose(np.asarray(task.q0), np.asarray(paper.q0))
    np.testing.assert_allclose(np.asarray(task.target_angles), np.asarray(paper.target_angles))


def test_robot_preset_panda_starts_from_that_preset(tmp_path):
    panda = robots.panda()
    merged = config.merge(config.preset_tables(), {"robot": {"preset": "panda"}})
    assert merged["robot"] == {"preset": "panda"}  # not the paper arm's convention
    q0 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
    t = tasks.task_to_configuration(panda, q0, q0 + 0.1, duration_s=2.0, accel_time_s=0.5,
                                    dt_s=0.1)
    loaded = _load_text(tmp_path, (
        '[robot]\npreset = "panda"\n[task]\n'
        f"q0 = {q0.tolist()}\ntarget_position_m = {np.asarray(t.target_position).tolist()}\n"
        f"target_angles_rad = {np.asarray(t.target_angles).tolist()}\n"
        "duration_s = 2.0\naccel_time_s = 0.5\ndt_s = 0.1\n" + TOLERANCE + THRESHOLD))
    assert loaded.config.robot.to_dict() == panda.to_dict()


def test_full_dh_table_without_preset_replaces_the_arm():
    user = {"a": [0.0, 1.0, 1.0], "alpha_deg": [90.0, 0.0, 0.0], "d": [0.1, 0.0, 0.0],
            "offset": [0.0, 0.0, 0.0]}
    merged = config.merge(config.preset_tables(), {"robot": user})
    assert merged["robot"] == user  # nothing inherited
    robot = config.build_robot(merged["robot"])
    assert robot.n == 3 and robot.convention == "standard"


def test_full_dh_table_robot_from_a_file(tmp_path):
    arm = robots.paper_arm()
    d = arm.to_dict()
    table = "\n".join(f"{k} = {json.dumps(d[k])}" for k in ("a", "d", "alpha_deg", "offset_deg",
                                                             "q_min_deg", "q_max_deg"))
    cfg = _load_text(tmp_path, "[robot]\n" + table + '\nconvention = "standard"\n'
                     'name = "mine"\n' + TASK_OK + "tracking_tolerance_m = 0.05\n"
                     "[reliability]\nthreshold_m = 0.03\n").config
    assert cfg.robot.name == "mine"
    np.testing.assert_allclose(np.asarray(cfg.robot.a), np.asarray(arm.a))
    np.testing.assert_allclose(np.asarray(cfg.robot.alpha), np.asarray(arm.alpha))


# ----------------------------------------------------------------------------- bad files


DEGENERATE = {
    # Every std zero: Z vanishes on every path and the first gradient step is 0/0.
    "no_joint_error": ("[error_model]\nconst_deg = 0.0\ncoeff_per_deg2 = 0.0\n",
                       "error_model: const_deg and coeff_per_deg2 are both 0"),
    "no_joint_error_per_joint": ("[error_model]\nconst_deg = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "
                                 "0.0]\ncoeff_per_deg2 = 0.0\n", "error_model: "),
    # Six joints for a 6-D task: no null space for w.
    "no_redundancy": (SIX_JOINT_ARM, "robot: has 6 joints"),
    "zero_threshold": ("[reliability]\nthreshold_m = 0.0\n",
                       "reliability.threshold_m: must be a finite number > 0 m"),
    "zero_runs": ("[reliability]\nruns = 0\n", "reliability.runs: must be an integer >= 2"),
    "target_out_of_reach": (TASK_OK.replace("[6.89, 4.04, 4.81]", "[30.0, 0.0, 3.0]"),
                            "task.target_position_m: "),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_inputs_are_refused_when_the_config_is_read(name, tmp_path):
    text, message = DEGENERATE[name]
    with pytest.raises(config.ConfigError) as info:
        _load_text(tmp_path, text)
    assert str(info.value).startswith(message), info.value
    assert "\n" not in str(info.value)


DH_DEG = ("[robot]\na = [0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0]\nd = [0.6, 0.5, 0.5, 0.5, 0.5, 0.5, "
          "0.6]\n")


@pytest.mark.parametrize("text, key", [
    # Angles in degrees (the reference's spelling): the missing key is offset_deg.
    (DH_DEG + "alpha_deg = [90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0]\n", "robot.offset_deg: "),
    (DH_DEG + "offset_deg = [0.0, 90.0, 0.0, 0.0, 0.0, -90.0, 0.0]\n", "robot.alpha_deg: "),
    # A table that writes its angles in radians is told the radian key.
    (DH_DEG + "alpha = [1.5, -1.5, 0.0, 0.0, 1.5, -1.5, 0.0]\n", "robot.offset: "),
    (DH_DEG + "units = {angles = \"deg\"}\nalpha = [90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0]\n",
     "robot.offset: "),
    ("[robot]\nd = [0.6]\nalpha_deg = [90.0]\noffset_deg = [0.0]\n", "robot.a: "),
])
def test_missing_dh_key_is_named_as_the_user_writes_it(text, key, tmp_path):
    with pytest.raises(config.ConfigError) as info:
        _load_text(tmp_path, text)
    assert str(info.value).startswith(key + "required key missing"), info.value


def test_duplicate_key_is_named_with_its_table_and_lines(tmp_path):
    with pytest.raises(config.ConfigError) as info:
        _load_text(tmp_path, "[reliability]\nruns = 10\nseed = 1\n\n[optimizer]\nmax_steps = 3\n"
                             "max_steps = 4\n")
    assert str(info.value).startswith("optimizer.max_steps: given twice"), info.value
    assert "lines 6 and 7" in str(info.value)
    # A table given twice: tomllib's own message names it.
    with pytest.raises(config.ConfigError, match="reliability"):
        _load_text(tmp_path, "[reliability]\nruns = 10\n[reliability]\nseed = 2\n")


def test_reversed_limits_message_shows_the_degrees_given(tmp_path):
    lo = [-170.0, 37.5, -170.0, -170.0, -170.0, -170.0, -170.0]
    hi = [170.0, 12.25, 170.0, 170.0, 170.0, 170.0, 170.0]
    with pytest.raises(config.ConfigError) as exc:
        _load_text(tmp_path, f'[robot]\npreset = "paper_arm"\nq_min_deg = {lo}\n'
                             f"q_max_deg = {hi}\n")
    msg = str(exc.value)
    assert msg.startswith("robot.q_min_deg: ")  # the key the user wrote
    assert "joint 2" in msg and "37.5 > 12.25 deg" in msg


# ----------------------------------------------------------------------------- a user's own arm


USER_ARM = """
[robot]
preset = "iiwa14"
[task]
q0_deg = [0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0]
target_position_m = [0.60, 0.05, 0.40]
duration_s = 2.0
accel_time_s = 0.5
dt_s = 0.1
"""
TOLERANCE = "tracking_tolerance_m = 0.005\n"
THRESHOLD = "\n[reliability]\nthreshold_m = 0.0002\n"


def test_a_users_arm_inherits_none_of_the_paper_arms_tolerance_or_threshold(tmp_path):
    with pytest.raises(config.ConfigError) as e:
        _load_text(tmp_path, USER_ARM)
    assert str(e.value).startswith("task.tracking_tolerance_m: required for an arm other than "
                                   "the paper's")
    with pytest.raises(config.ConfigError) as e:
        _load_text(tmp_path, USER_ARM + TOLERANCE)
    msg = str(e.value)
    assert msg.startswith("reliability.threshold_m: required for an arm other than the paper's")
    # The arm's own error level, computed here independently: the position rows of the
    # Jacobian by central differences of the position, eq. 23's std at q0.
    import mrel_jax as mj

    arm = robots.iiwa14()
    q0 = np.radians([0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0])
    h = 1e-6
    Jv = np.stack([(np.asarray(mj.ee_position(arm, q0 + h * e)) -
                    np.asarray(mj.ee_position(arm, q0 - h * e))) / (2 * h)
                   for e in np.eye(7)], axis=1)
    deg = np.degrees(q0)
    std = np.radians(4.1152263374485594e-07 * deg ** 2 + 0.005)
    level_mm = 1e3 * np.sqrt(np.sum((Jv * std) ** 2))
    assert f"about {level_mm:.3g} mm" in msg
    cfg = _load_text(tmp_path, USER_ARM + TOLERANCE + THRESHOLD).config
    assert cfg.task.tracking_tolerance_m == 0.005 and cfg.reliability.threshold_m == 0.0002


def test_a_line_without_target_angles_holds_the_start_orientation(tmp_path):
    import mrel_jax as mj
    from mrel_jax.arm import geometry

    cfg = _load_text(tmp_path, USER_ARM + TOLERANCE + THRESHOLD).config
    R0 = np.asarray(mj.forward_kinematics(cfg.robot, cfg.task.q0))[:3, :3]
    R = np.asarray(geometry.angles_to_matrix(cfg.task.target_angles, "rpy_xyz"))
    assert np.allclose(R, R0, atol=1e-12)


def test_a_defaulted_urdf_rotor_inertia_is_named_and_a_given_one_is_not(tmp_path):
    loaded = _load_text(tmp_path, USER_ARM + TOLERANCE + THRESHOLD)
    assert len(loaded.notes) == 1 and loaded.notes[0].startswith("robot.I_r: not given")
    assert np.all(np.asarray(loaded.config.robot.I_r) == 1.0)
    given = USER_ARM.replace('preset = "iiwa14"', 'preset = "iiwa14"\nI_r = 0.3')
    loaded = _load_text(tmp_path, given + TOLERANCE + THRESHOLD)
    assert loaded.notes == () and np.all(np.asarray(loaded.config.robot.I_r) == 0.3)
    # The paper's arm (a DH table with its own I_r) and the preset run: no note.
    assert config.load().notes == ()


def test_convention_on_a_urdf_arm_says_it_is_for_dh_tables(tmp_path):
    with pytest.raises(config.ConfigError) as e:
        config.load(_write(tmp_path, USER_ARM + TOLERANCE + THRESHOLD),
                    {"robot.convention": "modified"}, flags={"robot.convention": "--convention"})
    assert str(e.value).startswith("--convention (robot.convention): the DH convention "
                                   "(standard or modified) is for DH tables only")
