"""Tasks and the trapezoidal time law (paper section 5.2, docs/paper_reading.md §2).

Expectations come from the paper's numbers, closed forms of the time law, an independent numpy
``Rz @ Ry @ Rx`` and finite differences; never from numbers printed by the code under test.
"""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax.arm import robots
from mrel_jax.motion import tasks
from mrel_jax.arm.kinematics import forward_kinematics
from _oracles import np_rpy_xyz  # noqa: E402

DEG = math.pi / 180.0
PAPER_Q0_DEG = [-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0]


# ----------------------------------------------------------------------------- independent oracles


def np_angle_axis(R):
    """Rotation angle in [0, pi) and unit axis of R, numpy (valid away from pi)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    angle = math.atan2(np.linalg.norm(v), c)
    axis = v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-12 else np.zeros(3)
    return angle, axis


def np_log(R):
    angle, axis = np_angle_axis(R)
    return angle * axis


@pytest.fixture(scope="module")
def arm():
    return robots.paper_arm()


@pytest.fixture(scope="module")
def task():
    return tasks.paper_task()


@pytest.fixture(scope="module")
def desired(arm, task):
    return jax.tree_util.tree_map(np.asarray, tasks.desired_path(arm, task))


# ----------------------------------------------------------------------------- the paper's task


def test_paper_task_matches_section_5_2(task):
    assert task.cycles == 400  # 20 s / 50 ms
    np.testing.assert_allclose(np.asarray(task.q0), np.radians(PAPER_Q0_DEG), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(task.target_position), [9.6, 0.0, 3.0])
    np.testing.assert_array_equal(np.asarray(task.target_angles), [-1.0, -0.5, -2.0])
    assert task.orientation_convention == "rpy_xyz"
    assert (task.duration_s, task.accel_time_s, task.dt_s) == (20.0, 5.0, 0.05)
    assert task.tracking_tolerance_m == 0.05
    np.testing.assert_allclose(np.asarray(task.target_rotation), np_rpy_xyz(-1.0, -0.5, -2.0),
                               atol=1e-15)


def test_euler_zyx_is_rpy_with_angles_reversed(task):
    t2 = task.replace(orientation_convention="euler_zyx",
                      target_angles=np.array([-2.0, -0.5, -1.0]))
    np.testing.assert_allclose(np.asarray(t2.target_rotation), np_rpy_xyz(-1.0, -0.5, -2.0),
                               atol=1e-15)


def test_task_dict_round_trip(task):
    t2 = tasks.Task.from_dict(task.to_dict())
    assert t2.to_dict() == task.to_dict()
    np.testing.assert_allclose(np.asarray(t2.q0), np.asarray(task.q0), rtol=0, atol=1e-14)
    for name in ("target_position", "target_angles"):
        np.testing.assert_array_equal(np.asarray(getattr(t2, name)),
                                      np.asarray(getattr(task, name)))
    assert (t2.duration_s, t2.accel_time_s, t2.dt_s, t2.cycles) == (
        task.duration_s, task.accel_time_s, task.dt_s, task.cycles)
    with pytest.raises(ValueError, match="colour"):
        tasks.Task.from_dict({**task.to_dict(), "colour": "red"})
    with pytest.raises(ValueError, match="cycles"):
        tasks.Task.from_dict({**task.to_dict(), "cycles": 399})


def test_q0_deg_written_back_is_the_decimals_given(task):
    rng = np.random.default_rng(0)
    given = np.round(rng.uniform(-170.0, 170.0, size=(200, 7)), 2)
    # The values the conversion disturbs (degrees -> radians -> degrees), so the test can fail.
    noisy = np.degrees(np.radians(given)) != given
    assert noisy.sum() > 20
    base = task.to_dict()
    for q in given:
        t = tasks.Task.from_dict({**base, "q0_deg": q.tolist()})
        assert t.to_dict()["q0_deg"] == q.tolist()


# ----------------------------------------------------------------------------- trapezoid


T_S, TA_S = 20.0, 5.0


def s_of(t, T=T_S, ta=TA_S):
    return tasks.trapezoid(jnp.asarray(t, dtype=float), T, ta)


def test_trapezoid_end_points_and_symmetry():
    s, sd, sdd = (np.asarray(x) for x in s_of(np.array([0.0, T_S])))
    np.testing.assert_allclose(s, [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(sd, [0.0, 0.0], atol=1e-15)  # starts and ends at rest
    t = np.linspace(0.0, T_S, 2001)
    s_t = np.asarray(s_of(t)[0])
    s_mirror = np.asarray(s_of(T_S - t)[0])
    np.testing.assert_allclose(s_mirror, 1.0 - s_t, atol=1e-14)
    assert np.all(np.diff(s_t) >= 0)


@pytest.mark.parametrize("knot", [TA_S, T_S - TA_S])
def test_trapezoid_continuous_at_blends(knot):
    eps = 1e-9
    s, sd, _ = (np.asarray(x) for x in s_of(np.array([knot - eps, knot + eps])))
    assert abs(s[1] - s[0]) < 1e-8
    assert abs(sd[1] - sd[0]) < 1e-8
    # The speed at the blend is the cruise speed 1 / (T - t_a) (closed form).
    np.testing.assert_allclose(sd, 1.0 / (T_S - TA_S), rtol=1e-7)


def test_trapezoid_peak_speed_and_closed_form():
    t = np.linspace(0.0, T_S, 4001)
    s, sd, sdd = (np.asarray(x) for x in s_of(t))
    v = 1.0 / (T_S - TA_S)
    np.testing.assert_allclose(sd.max(), v, rtol=1e-14)
    # Independent closed form: accelerate at v / t_a, cruise, decelerate.
    a = v / TA_S
    expect = np.where(t < TA_S, 0.5 * a * t**2,
                      np.where(t > T_S - TA_S, 1 - 0.5 * a * (T_S - t) ** 2, v * (t - TA_S / 2)))
    np.testing.assert_allclose(s, expect, atol=1e-14)
    # The integral of the speed is the position (trapezoidal rule, independent of the closed form).
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (sd[1:] + sd[:-1]) * np.diff(t))])
    np.testing.assert_allclose(integral, s, atol=1e-6)


def test_trapezoid_derivatives_match_autodiff():
    t = np.linspace(0.0, T_S, 398)[1:-1]  # 398 points miss the knots (s is not C2 there)
    assert not np.any(np.isclose(t, TA_S)) and not np.any(np.isclose(t, T_S - TA_S))
    ds = jax.vmap(jax.grad(lambda x: s_of(x)[0]))(jnp.asarray(t))
    dsd = jax.vmap(jax.grad(lambda x: s_of(x)[1]))(jnp.asarray(t))
    _, sd, sdd = (np.asarray(x) for x in s_of(t))
    np.testing.assert_allclose(np.asarray(ds), sd, atol=1e-14)
    np.testing.assert_allclose(np.asarray(dsd), sdd, atol=1e-14)
    # ... and central finite differences (s is piecewise quadratic: exact up to rounding).
    h = 1e-5
    fd = (np.asarray(s_of(t + h)[0]) - np.asarray(s_of(t - h)[0])) / (2 * h)
    np.testing.assert_allclose(fd, sd, atol=1e-9)


# ----------------------------------------------------------------------------- desired path


def test_desired_path_closed_forms_of_the_time_law(task, desired):
    """The line of length L in T s with blends of t_a s: the cycle times k dt, the distance
    travelled L, the plateau speed L / (T - t_a) (and the rotation's angle / (T - t_a)), the
    blends' acceleration +-L / (t_a (T - t_a)), every motion along the line."""
    T, ta, dt, s = task.duration_s, task.accel_time_s, task.dt_s, task.cycles
    np.testing.assert_allclose(desired.t, np.arange(s + 1) * dt, rtol=0, atol=1e-12)
    p = desired.position
    dp = p[-1] - p[0]
    L = np.linalg.norm(dp)
    u = dp / L
    # Monotone along a straight line: the cycles' steps add up to the line's length.
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert math.fsum(steps) == pytest.approx(L, rel=1e-12)
    t = desired.t
    cruise = (t > ta + 1e-9) & (t < T - ta - 1e-9)
    accel, decel = (t > 1e-9) & (t < ta - 1e-9), (t > T - ta + 1e-9) & (t < T - 1e-9)
    assert cruise.sum() > 100 and accel.sum() > 50 and decel.sum() > 50
    v, a = desired.velocity, desired.acceleration
    v_cruise, a_blend = L / (T - ta), L / (ta * (T - ta))
    np.testing.assert_allclose(v[cruise, :3], np.broadcast_to(v_cruise * u, (cruise.sum(), 3)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[accel, :3], np.broadcast_to(a_blend * u, (accel.sum(), 3)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[decel, :3], np.broadcast_to(-a_blend * u, (decel.sum(), 3)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[cruise], 0.0, rtol=0, atol=1e-12)
    # The rotation turns by its whole angle about one world axis: at the plateau its angular
    # speed is that angle / (T - t_a), and the translation's speed is along the line everywhere.
    angle, axis_body = np_angle_axis(desired.rotation[0].T @ desired.rotation[-1])
    omega = angle / (T - ta) * (desired.rotation[0] @ axis_body)
    np.testing.assert_allclose(v[cruise, 3:], np.broadcast_to(omega, (cruise.sum(), 3)),
                               rtol=0, atol=1e-10)
    speed = v[:, :3] @ u
    np.testing.assert_allclose(v[:, :3], speed[:, None] * u[None, :], rtol=0, atol=1e-12)
    assert np.all(speed >= 0.0) and speed.max() == pytest.approx(v_cruise, rel=1e-12)


def test_desired_path_starts_at_fk_and_ends_at_target(arm, task, desired):
    T0 = np.asarray(forward_kinematics(arm, task.q0))
    np.testing.assert_allclose(desired.position[0], T0[:3, 3], atol=1e-12)
    np.testing.assert_allclose(desired.rotation[0], T0[:3, :3], atol=1e-12)
    np.testing.assert_allclose(desired.position[-1], [9.6, 0.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(desired.rotation[-1], np_rpy_xyz(-1.0, -0.5, -2.0), atol=1e-10)
    np.testing.assert_allclose(desired.velocity[[0, -1]], 0.0, atol=1e-15)  # at rest


def test_desired_positions_on_the_straight_line(task, desired):
    p0, p1 = desired.position[0], desired.position[-1]
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    rel = desired.position - p0
    along = rel @ u
    off_line = rel - along[:, None] * u[None, :]
    np.testing.assert_allclose(off_line, 0.0, atol=1e-12)
    # Progress along the line is the time law.
    s = np.asarray(s_of(desired.t)[0])
    np.testing.assert_allclose(along / np.linalg.norm(p1 - p0), s, atol=1e-12)


def test_desired_orientations_on_the_geodesic(desired):
    R0 = desired.rotation[0]
    angle_total, axis_total = np_angle_axis(R0.T @ desired.rotation[-1])
    angles, axes = zip(*(np_angle_axis(R0.T @ R) for R in desired.rotation[1:]))
    angles = np.array(angles)
    assert np.all(np.diff(angles) > 0), "angle from the start must grow monotonically"
    np.testing.assert_allclose(np.array(axes), np.broadcast_to(axis_total, (len(axes), 3)),
                               atol=1e-8)
    # The angle follows the same time law as the position.
    s = np.asarray(s_of(desired.t[1:])[0])
    np.testing.assert_allclose(angles, s * angle_total, atol=1e-10)
    for R in desired.rotation[::50]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_desired_velocity_matches_finite_differences(arm, task):
    # A fine-cycle copy of the task, so central differences are accurate even across the blends
    # (where sdd jumps: there the error is |jump| * h / 4 * |dp|, about 2e-5 at h = 1 ms).
    fine = tasks.desired_path(arm, task.replace(dt_s=1e-3))
    h = 1e-3
    pos, rot, vel = np.asarray(fine.position), np.asarray(fine.rotation), np.asarray(fine.velocity)
    fd_v = (pos[2:] - pos[:-2]) / (2 * h)
    np.testing.assert_allclose(vel[1:-1, :3], fd_v, atol=1e-4)
    idx = np.arange(1, len(rot) - 1, 37)
    fd_w = np.array([np_log(rot[k + 1] @ rot[k - 1].T) / (2 * h) for k in idx])
    np.testing.assert_allclose(vel[idx, 3:], fd_w, atol=1e-4)
    # Acceleration column vs differences of the velocity column, away from the blends.
    acc = np.asarray(fine.acceleration)
    t = np.asarray(fine.t)
    away = (np.abs(t - 5.0) > 2 * h) & (np.abs(t - 15.0) > 2 * h)
    away[[0, -1]] = False
    fd_a = (vel[2:] - vel[:-2]) / (2 * h)
    np.testing.assert_allclose(acc[away], fd_a[away[1:-1]], atol=1e-9)


def test_desired_path_jits_and_matches(arm, task, desired):
    jitted = jax.jit(tasks.desired_path)(arm, task)
    np.testing.assert_allclose(np.asarray(jitted.position), desired.position, atol=1e-12)


# ----------------------------------------------------------------------------- validation


def paper_kwargs(**changes):
    kw = dict(q0=np.radians(PAPER_Q0_DEG), target_position=np.array([9.6, 0.0, 3.0]),
              target_angles=np.array([-1.0, -0.5, -2.0]))
    kw.update(changes)
    return kw


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(accel_time_s=10.5), "accel_time_s"),  # more than half of 20 s
        (dict(dt_s=0.03), "dt_s"),  # 20 / 0.03 is not whole
        (dict(duration_s=math.inf), "duration_s"),
        (dict(duration_s=-1.0), "duration_s"),
        (dict(dt_s=math.nan), "dt_s"),
        (dict(q0=np.array([0.0, math.nan, 0, 0, 0, 0, 0])), "q0"),
        (dict(target_position=np.array([9.6, math.inf, 3.0])), "target_position"),
        (dict(target_angles=np.array([math.nan, 0.0, 0.0])), "target_angles"),
        (dict(target_position=np.array([9.6, 0.0])), "target_position"),
        (dict(orientation_convention="zyz"), "orientation_convention"),
    ],
)
def test_task_rejects_bad_fields(changes, field):
    with pytest.raises(ValueError, match=field):
        tasks.Task(**paper_kwargs(**changes))


def test_accel_time_exactly_half_is_allowed():
    t = tasks.Task(**paper_kwargs(accel_time_s=10.0))
    s = np.asarray(tasks.trapezoid(jnp.array([10.0]), 20.0, 10.0)[0])
    np.testing.assert_allclose(s, [0.5], atol=1e-15)  # triangular profile: halfway at T / 2
    assert t.cycles == 400


def test_check_task_limits_are_inclusive_and_exact(arm):
    # A start on a joint limit is inside it; a micro-radian beyond is outside.
    hi = np.asarray(arm.q_max)
    q0 = np.radians(PAPER_Q0_DEG)
    q0[2] = hi[2]
    tasks.check_task(arm, tasks.Task(**paper_kwargs(q0=q0)))
    q0[2] = hi[2] + 1e-6
    with pytest.raises(ValueError, match=r"q0.*joint 3"):
        tasks.check_task(arm, tasks.Task(**paper_kwargs(q0=q0)))


@pytest.mark.parametrize("direction", [[1.0, 0.0, 0.0], [0.3, -0.5, 0.8]])
def test_check_task_reach_is_the_sum_of_the_links(arm, direction):
    # Reach bound from Table 1 by hand: sum over links of sqrt(a^2 + d^2), from the base origin
    # (the paper arm's base is the world frame). A target just inside is accepted, one just
    # outside refused.
    assert np.array_equal(np.asarray(arm.base), np.eye(4))
    d = np.array([0.6, 0.5, 0.5, 0.5, 0.5, 0.5, 0.6])
    a = np.array([0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0])
    reach = np.sum(np.sqrt(a**2 + d**2))
    u = np.asarray(direction) / np.linalg.norm(direction)
    tasks.check_task(arm, tasks.Task(**paper_kwargs(target_position=(1 - 1e-9) * reach * u)))
    with pytest.raises(ValueError, match="target_position"):
        tasks.check_task(arm, tasks.Task(**paper_kwargs(target_position=(1 + 1e-6) * reach * u)))


def test_check_task_wrong_q0_length(arm):
    t = tasks.Task(**paper_kwargs(q0=np.zeros(6)))
    with pytest.raises(ValueError, match="q0"):
        tasks.check_task(arm, t)


def test_check_task_q0_outside_limits(arm):
    q0 = np.radians(PAPER_Q0_DEG)
    q0[2] = 280.0 * DEG  # the preset's limits are +-270 deg
    with pytest.raises(ValueError, match=r"q0.*joint 3"):
        tasks.check_task(arm, tasks.Task(**paper_kwargs(q0=q0)))


def test_check_task_target_out_of_reach_says_by_how_much(arm):
    # Reach bound from Table 1 by hand: sum over links of sqrt(a^2 + d^2).
    d = np.array([0.6, 0.5, 0.5, 0.5, 0.5, 0.5, 0.6])
    a = np.array([0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0])
    reach = np.sum(np.sqrt(a**2 + d**2))
    target = np.array([20.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="target_position") as info:
        tasks.check_task(arm, tasks.Task(**paper_kwargs(target_position=target)))
    numbers = [float(x) for x in re.findall(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", str(info.value))]
    assert any(abs(x - (20.0 - reach)) < 1e-4 for x in numbers), str(info.value)


def test_task_to_configuration_targets_the_pose_at_that_configuration():
    # Oracle: roboticstoolbox's fkine of the same DH table, and the hand-written rpy matrix.
    import roboticstoolbox as rtb

    robot = robots.paper_arm()
    q0 = np.asarray(tasks.paper_task().q0)
    q1 = q0 + np.radians([10.0, -20.0, 5.0, 15.0, -5.0, 30.0, -40.0])
    task = tasks.task_to_configuration(robot, q0, q1, duration_s=2.0, accel_time_s=0.5,
                                       dt_s=0.1)
    links = [rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
             for a, al, d, o in zip(robot.a, robot.alpha, robot.d, robot.offset)]
    T = rtb.DHRobot(links).fkine(q1).A
    np.testing.assert_allclose(np.asarray(task.target_position), T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(np_rpy_xyz(*np.asarray(task.target_angles)), T[:3, :3], atol=1e-12)
    assert task.cycles == 20 and np.allclose(np.asarray(task.q0), q0)


# ----------------------------------------------------------------------------- given joint paths
def _joint_arm(qd_max_deg=90.0):
    from mrel_jax import DHRobot
    return DHRobot(a=np.array([1.0, 0.8]), alpha=np.zeros(2), d=np.zeros(2), offset=np.zeros(2),
                   q_min=np.radians([-170.0, -120.0]), q_max=np.radians([170.0, 120.0]),
                   qd_max=np.radians([qd_max_deg, qd_max_deg]))


def test_csv_readers_count_file_lines_alike_header_line_1_blank_lines_counted(tmp_path):
    """Both readers name the line an editor shows: header line 1, blank lines counted (they
    used to count only the non-blank ones), and times that do not increase are refused there,
    by line, not later by a row index of another count."""
    from mrel_jax.motion import trajectory
    f = tmp_path / "t.csv"
    for reader, header, row in (
            (trajectory.read_poses_csv, ",".join(trajectory.CSV_HEADER), "{t},1,2,3,0,0,0"),
            (trajectory.read_joint_csv, "t_s,q1_rad,q2_rad", "{t},0.1,0.2")):
        # line 1 header, 2 blank, 3 and 4 rows, 5 blank, 6 a bad row
        text = "\n".join([header, "", row.format(t=0), row.format(t=1), "",
                          row.format(t=2) + ",9"]) + "\n"
        f.write_text(text)
        with pytest.raises(ValueError, match=r"line 6 has \d+ fields"):
            reader(f)
        f.write_text("\n".join([header, "", row.format(t=0), row.format(t=1), "",
                                row.format(t="x")]) + "\n")
        with pytest.raises(ValueError, match=r"line 6 is not numbers"):
            reader(f)
        f.write_text("\n".join([header, row.format(t=0), "", row.format(t=2),
                                row.format(t=1)]) + "\n")
        with pytest.raises(ValueError, match=r"t_s: times must increase strictly; line 5 "
                                             r"\(1 s\) does not follow line 4 \(2 s\)"):
            reader(f)
        f.write_text("\n".join([header, row.format(t=0), "", row.format(t=1)]) + "\n")
        assert reader(f)[0].tolist() == [0.0, 1.0]


def test_read_joint_csv_with_the_robot_refuses_degrees_and_jumps_by_line(tmp_path):
    from mrel_jax.motion import trajectory
    robot = _joint_arm()
    f = tmp_path / "j.csv"
    f.write_text("t_s,q1_rad,q2_rad\n0,0,0\n0.1,0.05,0.02\n\n0.2,0.1,0.04\n")
    t, q = trajectory.read_joint_csv(f, robot=robot)
    assert q.shape == (3, 2)
    f.write_text("t_s,q1_rad,q2_rad\n0,0,0\n0.1,5,2\n0.2,10,4\n")  # degrees, not radians
    with pytest.raises(ValueError, match=r"file: .*j\.csv: line 3, joint 1 = 5 rad \(286\.479 "
                                         r"deg\) is above q_max 2\.96706 rad \(170 deg\)"):
        trajectory.read_joint_csv(f, robot=robot)
    # 300 deg in 0.1 s on joint 2 (well inside its range as angles: -150 .. 150 is not; use
    # 0 -> 1.2 rad, 688 deg/s, against 90 deg/s).
    f.write_text("t_s,q1_rad,q2_rad\n0,0,0\n0.1,0,0\n0.2,0,1.2\n")
    with pytest.raises(ValueError, match=r"joint 2 moves 1\.2 rad \(68\.7549 deg\) from line 3 "
                                         r"to line 4 in 0\.1 s: 12 rad/s \(687\.549 deg/s\), "
                                         r"above qd_max 1\.5708 rad/s \(90 deg/s\)"):
        trajectory.read_joint_csv(f, robot=robot)
    assert trajectory.read_joint_csv(f)[1].shape == (3, 2)  # without the robot: read as it is
    f.write_text("t_s,q1_rad\n0,0\n1,0\n")
    with pytest.raises(ValueError, match=r"has 1 joint columns; the robot has 2 joints"):
        trajectory.read_joint_csv(f, robot=robot)


def test_joint_trajectory_with_the_robot_checks_given_and_resampled_rows():
    from mrel_jax.motion import trajectory
    robot = _joint_arm()
    t = np.arange(5) * 0.1
    q = np.stack([np.radians([0.0, 5.0, 10.0, 15.0, 20.0]), np.zeros(5)], axis=1)
    jt = trajectory.joint_trajectory(t, q, dt_s=0.05, robot=robot)
    assert jt.q.shape == (9, 2)
    at = q.copy()
    at[:, 1] = np.radians(120.0)  # exactly at q_max: passes
    trajectory.joint_trajectory(t, at, dt_s=0.1, robot=robot)
    with pytest.raises(ValueError, match=r"^q: row 1 \(t = 0\.1 s\), joint 1 = 5 rad"):
        trajectory.joint_trajectory(t, np.degrees(q), dt_s=0.1, robot=robot)
    jump = q.copy()
    jump[3:, 0] += np.radians(300.0) * 0.5  # +150 deg from row 2 to row 3 in 0.1 s
    with pytest.raises(ValueError, match=r"^q: joint 1 moves .* from row 2 \(t = 0\.2 s\) to "
                                         r"row 3 \(t = 0\.3 s\) in 0\.1 s"):
        trajectory.joint_trajectory(t, jump, dt_s=0.1, robot=robot)
    # A spline through rows at the limit overshoots between them: the resampled path is refused.
    ts = np.array([0.0, 1.0, 2.0, 3.0])
    wave = np.stack([np.radians([0.0, 170.0, 170.0, 0.0]), np.zeros(4)], axis=1)
    with pytest.raises(ValueError, match=r"^q resampled to dt_s = 0\.5 s: cycle \d \(t = "
                                         r"[\d.]+ s\), joint 1 = .* above q_max"):
        trajectory.joint_trajectory(ts, wave, dt_s=0.5, robot=_joint_arm(qd_max_deg=1e4))
    trajectory.joint_trajectory(ts, wave, dt_s=0.5)  # without the robot nothing is checked
    with pytest.raises(ValueError, match=r"has 3 joint columns; the robot has 2"):
        trajectory.joint_trajectory(t, np.zeros((5, 3)), dt_s=0.1, robot=robot)
