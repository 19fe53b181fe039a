"""Task kinds beyond the line: segment geometry against closed forms, time laws, blends, slerp
against scipy, limits, via points, given trajectories and joint paths, configuration."""

import math
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
import scipy.spatial.transform as sst

import mrel_jax as mj
from mrel_jax.app import config
from mrel_jax.motion import paths, tasks, trajectory
from mrel_jax import reliability as rel
from _oracles import np_rpy_xyz

ROBOT = mj.robots.paper_arm()
Q0 = tasks.paper_task().q0
P0, R0 = tasks.start_pose(ROBOT, Q0)


def _build(segments, **kw):
    kw.setdefault("dt_s", 0.1)
    return paths.build_path_task(np.asarray(Q0), P0, R0, segments, **kw)


def _desired(task):
    d = task.desired()
    return tuple(np.asarray(x) for x in d)


def _dense(task, n=4001):
    t = np.linspace(0.0, task.duration_s, n)
    pos, R, vel, acc, piece = (np.asarray(x) for x in paths.evaluate_at(task, t))
    return t, pos, R, vel, acc, piece


def _circle_centre(a, b, c):
    """Centre of the circle through three points (numpy linear solve; independent of paths)."""
    n = np.cross(b - a, c - a)
    A = np.stack([2 * (b - a), 2 * (c - a), n])
    rhs = np.array([b @ b - a @ a, c @ c - a @ a, n @ a])
    return np.linalg.solve(A, rhs)


# ----------------------------------------------------------------------------- geometry


def test_line_moves_along_its_direction_and_matches_the_paper_line_task():
    target = np.array([9.6, 0.0, 3.0])
    ang = np.array([-1.0, -0.5, -2.0])
    task = _build([paths.Line(target, ang)], duration_s=20.0, accel_time_s=5.0, dt_s=0.05)
    t, pos, R, vel, acc = _desired(task)
    d = (target - P0) / np.linalg.norm(target - P0)
    off = pos - P0[None, :]
    assert np.max(np.linalg.norm(np.cross(off, d[None, :]), axis=1)) < 1e-12
    assert np.all(np.diff(off @ d) >= -1e-12)  # never goes back
    # The same line and law as the paper's Task: the same desired path.
    line = jax.jit(tasks.desired_path)(ROBOT, tasks.paper_task())
    for a, b in zip((pos, R, vel, acc), (line.position, line.rotation, line.velocity,
                                         line.acceleration)):
        np.testing.assert_allclose(a, np.asarray(b), atol=1e-12)


def test_arc_through_a_point_keeps_its_radius_and_centre_at_every_cycle():
    via = P0 + np.array([0.3, 0.3, 0.0])
    to = P0 + np.array([0.6, 0.0, 0.1])
    task = _build([paths.ArcThrough(via, to)], duration_s=4.0, accel_time_s=1.0)
    _, pos, _, vel, acc = _desired(task)
    c = _circle_centre(P0, via, to)
    r = np.linalg.norm(P0 - c)
    np.testing.assert_allclose(np.linalg.norm(pos - c[None, :], axis=1), r, rtol=1e-12)
    n = np.cross(via - P0, to - P0)
    np.testing.assert_allclose((pos - c[None, :]) @ n, 0.0, atol=1e-12)
    np.testing.assert_allclose(pos[-1], to, atol=1e-12)
    # It passes through the via point (on a fine grid) and moves tangentially.
    _, dense, *_ = _dense(task)
    assert np.min(np.linalg.norm(dense - via[None, :], axis=1)) < 1e-3
    np.testing.assert_allclose(np.sum((pos - c[None, :]) * vel[:, :3], axis=1), 0.0, atol=1e-12)
    # Centripetal part of the acceleration: |v|^2 / r towards the centre.
    speed2 = np.sum(vel[:, :3] ** 2, axis=1)
    radial = -np.sum((pos - c[None, :]) / r * acc[:, :3], axis=1)
    np.testing.assert_allclose(radial, speed2 / r, atol=1e-12)


def test_arc_about_a_centre_ends_where_the_rotation_takes_the_start():
    axis = np.array([0.0, 0.0, 1.0])
    centre = P0 + np.array([-0.4, 0.0, 0.0])
    angle = -math.radians(70.0)
    task = _build([paths.ArcAbout(centre, angle, axis)], duration_s=3.0, time_law="quintic")
    _, pos, *_ = _desired(task)
    np.testing.assert_allclose(np.linalg.norm(pos - centre[None, :], axis=1), 0.4, rtol=1e-12)
    end = centre + sst.Rotation.from_rotvec(angle * axis).apply(P0 - centre)
    np.testing.assert_allclose(pos[-1], end, atol=1e-12)
    np.testing.assert_allclose(pos[:, 2], P0[2], atol=1e-12)  # in the plane normal to the axis
    with pytest.raises(ValueError, match=r"segments\[0\]\.centre: .* off the arc's plane"):
        _build([paths.ArcAbout(centre + [0, 0, 0.1], angle, axis)], duration_s=3.0)


def test_blended_corner_is_tangent_with_continuous_velocity():
    a = P0 + np.array([0.5, 0.0, 0.0])
    b = a + np.array([0.0, 0.5, 0.0])
    r = 0.1
    task = _build([paths.Line(a), paths.Line(b)], timing="whole", duration_s=6.0,
                  accel_time_s=1.5, blend_radius_m=r)
    t, pos, _, vel, acc, piece = _dense(task, 12001)
    h = t[1] - t[0]
    # Velocity is the derivative of position (central differences) and is continuous: its
    # jumps between neighbouring samples are O(h), never a step.
    np.testing.assert_allclose((pos[2:] - pos[:-2]) / (2 * h), vel[1:-1, :3], atol=2e-4)
    assert np.max(np.linalg.norm(np.diff(vel[:, :3], axis=0), axis=1)) < 20 * h
    # The blend rounds the corner: closest approach r / cos(45 deg) - r, never through it.
    dmin = np.min(np.linalg.norm(pos - a[None, :], axis=1))
    np.testing.assert_allclose(dmin, r / math.cos(math.pi / 4) - r, rtol=1e-4)
    # Inside the blend the path is a circle of radius r.
    arc = piece == 1
    centre = a + np.array([-r, r, 0.0])
    np.testing.assert_allclose(np.linalg.norm(pos[arc] - centre[None, :], axis=1), r, rtol=1e-9)
    # The stated order: velocity continuous, acceleration not (a circular blend adds the
    # centripetal |v|^2 / r at once where it starts).
    inward = np.sum((centre[None, :] - pos[arc]) / r * acc[arc, :3], axis=1)
    np.testing.assert_allclose(inward, np.sum(vel[arc, :3] ** 2, axis=1) / r, rtol=1e-9)
    # Without a blend, the same corner under one law is refused, naming the segment.
    with pytest.raises(ValueError, match=r"segments\[1\]: the path turns by 90 deg"):
        _build([paths.Line(a), paths.Line(b)], timing="whole", duration_s=6.0)


def _waypoints_spec(points, **kw):
    return {"kind": "waypoints", "q0": np.asarray(Q0).tolist(), "timing": "whole",
            "positions_m": [np.asarray(x).tolist() for x in points], "duration_s": 6.0,
            "accel_time_s": 1.0, **kw}


def test_corner_messages_name_the_keys_the_configuration_wrote(tmp_path):
    """A corner that cannot be blended names the via point, the legs and the arcs entry as the
    configuration writes them (it said segments[1], a name no configuration has, and told a
    user who had given blend_radius_m around a line-to-arc corner to give blend_radius_m)."""
    a = P0 + np.array([0.5, 0.0, 0.0])
    b = a + np.array([0.0, 0.5, 0.0])
    via = a + np.array([0.1, 0.25, 0.0])
    spec = _waypoints_spec([a, b], arcs=[{"leg": 2, "via_m": via.tolist()}],
                           blend_radius_m=0.1)
    with pytest.raises(ValueError) as exc:
        tasks.from_dict(spec, ROBOT)
    msg = str(exc.value)
    # The turn between the line's direction and the arc's tangent at a (the circle through a,
    # via, b: the tangent is normal to the radius, in the plane, towards via).
    centre = _circle_centre(a, via, b)
    n = np.cross(via - a, b - a)
    tangent = np.cross(n, a - centre)
    tangent *= np.sign(tangent @ (via - a)) / np.linalg.norm(tangent)
    turn = math.degrees(math.acos(tangent @ (a - P0) / np.linalg.norm(a - P0)))
    head = "positions_m[0]: the path turns by "
    assert msg.startswith(head), msg
    assert float(msg[len(head):].split()[0]) == pytest.approx(turn, rel=1e-5)
    assert ("between leg 1 (a line to positions_m[0]) and leg 2 (arcs[0]: an arc to "
            "positions_m[1])") in msg
    assert "blend_radius_m (given: 0.1 m) rounds only a corner between two lines" in msg
    assert "its via_m" in msg and 'timing = "per_segment"' in msg
    assert "segments[" not in msg
    # Through the configuration, prefixed with the table.
    toml = textwrap.dedent(f"""\
        [task]
        kind = "waypoints"
        timing = "whole"
        positions_m = [{a.tolist()}, {b.tolist()}]
        arcs = [{{leg = 2, via_m = {via.tolist()}}}]
        q0 = {np.asarray(Q0).tolist()}
        duration_s = 6.0
        accel_time_s = 1.0
        blend_radius_m = 0.1
        """)
    (tmp_path / "task.toml").write_text(toml)
    with pytest.raises(config.ConfigError) as exc:
        config.load(str(tmp_path / "task.toml"))
    assert str(exc.value).startswith("task.positions_m[0]: the path turns by "), exc.value
    # Two lines and no blend: blend_radius_m is the remedy.
    with pytest.raises(ValueError, match=r"^positions_m\[0\]: the path turns by 90 deg between "
                       r"leg 1 .*give blend_radius_m > 0"):
        tasks.from_dict(_waypoints_spec([a, b]), ROBOT)


def test_blend_too_large_for_its_lines_says_the_largest_that_fits():
    # A 90 deg corner between lines of 0.5 m and 0.3 m: a blend of radius r cuts r tan(45 deg)
    # = r off each line, at most half the shorter one: r <= 0.15 m.
    a = P0 + np.array([0.5, 0.0, 0.0])
    b = a + np.array([0.0, 0.3, 0.0])
    with pytest.raises(ValueError) as exc:
        tasks.from_dict(_waypoints_spec([a, b], blend_radius_m=0.2), ROBOT)
    msg = str(exc.value)
    assert msg.startswith("blend_radius_m: 0.2 m needs 0.2 m of each line at positions_m[0] "
                          "(between leg 1 (a line to positions_m[0]) and leg 2 (a line to "
                          "positions_m[1])), more than half of the shorter line (0.15 m): at "
                          "most 0.15 m there"), msg
    tasks.from_dict(_waypoints_spec([a, b], blend_radius_m=0.15), ROBOT)  # the largest fits


def test_segment_corner_messages_keep_the_segments_names():
    a = P0 + np.array([0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^segments\[1\]: the path turns by .* between "
                       r"segments\[0\] \(a line\) and segments\[1\] \(an arc\); .*"
                       r"blend_radius_m \(given: 0.1 m\) rounds only"):
        _build([paths.Line(a), paths.ArcThrough(a + [0.1, 0.25, 0], a + [0, 0.5, 0])],
               timing="whole", duration_s=6.0, accel_time_s=1.0, blend_radius_m=0.1)


def test_quintic_law_has_continuous_acceleration_zero_at_rest():
    T = 2.0
    t = np.linspace(0.0, T, 2001)
    s, sd, sdd = (np.asarray(x) for x in paths.quintic(t, T))
    h = t[1] - t[0]
    np.testing.assert_allclose((s[2:] - s[:-2]) / (2 * h), sd[1:-1], atol=2e-6)  # h^2 s''' / 6
    np.testing.assert_allclose((sd[2:] - sd[:-2]) / (2 * h), sdd[1:-1], atol=1e-5)
    assert np.max(np.abs(np.diff(sdd))) < 50 * h  # no step anywhere
    assert s[0] == 0 and abs(s[-1] - 1) < 1e-15 and sd[0] == sd[-1] == 0 and sdd[0] == 0
    assert abs(sdd[-1]) < 1e-12
    np.testing.assert_allclose(np.max(sd), 1.875 / T, rtol=1e-6)  # closed form of the peak


def test_via_points_reached_at_rest_and_held_through_the_dwell():
    a = P0 + np.array([0.3, 0.0, 0.0])
    b = P0 + np.array([0.3, 0.3, 0.0])
    task = tasks.waypoints_task(ROBOT, Q0, [a, b], durations_s=[1.0, 1.2], dwell_s=0.5,
                                time_law="quintic", dt_s=0.1)
    t, pos, R, vel, acc = _desired(task)
    assert task.cycles == 27
    dwell = (t >= 1.0 - 1e-9) & (t <= 1.5 + 1e-9)
    np.testing.assert_allclose(pos[dwell], np.broadcast_to(a, pos[dwell].shape), atol=1e-12)
    np.testing.assert_allclose(vel[dwell], 0.0, atol=1e-12)
    np.testing.assert_allclose(acc[dwell], 0.0, atol=1e-12)
    np.testing.assert_allclose(pos[-1], b, atol=1e-12)
    np.testing.assert_allclose(vel[[0, -1]], 0.0, atol=1e-12)


# ----------------------------------------------------------------------------- orientation


def test_orientation_is_scipy_slerp_by_arc_length():
    ang = np.array([-2.0, -0.1, -0.6])
    to = P0 + np.array([0.4, -0.2, 0.1])
    task = _build([paths.Line(to, ang)], duration_s=2.0, accel_time_s=0.5)
    t, pos, R, vel, _ = _desired(task)
    frac = np.linalg.norm(pos - P0[None, :], axis=1) / np.linalg.norm(to - P0)
    key = sst.Rotation.from_matrix(np.stack([R0, np_rpy_xyz(*ang)]))
    want = sst.Slerp([0.0, 1.0], key)(np.clip(frac, 0, 1)).as_matrix()
    np.testing.assert_allclose(R, want, atol=1e-12)
    # Held orientation: a segment without angles keeps the one it starts with.
    held = _build([paths.Line(to, ang), paths.Line(to + [0.2, 0, 0])], durations_s=[1.0, 1.0],
                  timing="per_segment")
    _, _, Rh, vh, _ = _desired(held)
    np.testing.assert_allclose(Rh[-5:], np.broadcast_to(np_rpy_xyz(*ang), (5, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(vh[-5:, 3:], 0.0, atol=1e-12)


# ----------------------------------------------------------------------------- limits


def test_limits_checked_before_planning_naming_the_segment():
    a = P0 + np.array([0.3, 0.0, 0.0])
    b = P0 + np.array([0.3, 1.0, 0.0])  # the second leg is 1 m in 1 s
    kw = dict(durations_s=[2.0, 1.0], timing="per_segment", accel_time_s=0.25, dt_s=0.05)
    with pytest.raises(ValueError, match=r"max_speed_m_per_s: segments\[1\] reaches 1\.333"):
        _build([paths.Line(a), paths.Line(b)], max_speed_m_per_s=0.5, **kw)
    with pytest.raises(ValueError, match=r"max_accel_m_per_s2: segments\[1\]"):
        _build([paths.Line(a), paths.Line(b)], max_accel_m_per_s2=2.0, **kw)
    task = _build([paths.Line(a), paths.Line(b)], max_speed_m_per_s=1.34,
                  max_accel_m_per_s2=5.34, **kw)
    _, _, _, vel, acc = _desired(task)
    # Closed forms of the trapezoid: peak speed L / (T - ta), acceleration peak / ta.
    np.testing.assert_allclose(np.max(np.linalg.norm(vel[:, :3], axis=1)), 1 / 0.75, rtol=1e-12)
    assert np.max(np.linalg.norm(acc[:, :3], axis=1)) <= 5.34


# ----------------------------------------------------------------------------- trajectories


def test_trajectory_table_round_trips_through_csv_and_is_tracked(tmp_path):
    # A timed pose table sampled from a smooth path every 0.3 s, written and read as CSV.
    src = tasks.waypoints_task(ROBOT, Q0, [P0 + [0.25, 0.1, -0.05]], angles=[[-2.3, -0.3, -0.9]],
                               durations_s=[2.4], time_law="quintic", dt_s=0.1)
    _, pos, R, *_ = _desired(src)
    rows = np.arange(0, 25, 3)
    t = rows * 0.1
    ang = np.stack([np.asarray(mj.arm.geometry.matrix_to_rpy(r)) for r in R[rows]])
    f = tmp_path / "poses.csv"
    trajectory.write_poses_csv(f, t, pos[rows], ang)
    assert f.read_text().splitlines()[0] == "t_s,x_m,y_m,z_m,angle1_rad,angle2_rad,angle3_rad"
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(textwrap.dedent("""
        [task]
        kind = "trajectory"
        file = "poses.csv"
        dt_s = 0.1
    """))
    task = config.build_task(config.load(cfg).tables["task"], ROBOT)
    assert isinstance(task, trajectory.TrajectoryTask) and task.cycles == 24
    d = task.desired()
    # The spline passes through the table's knots; between them it stays near the source.
    np.testing.assert_allclose(np.asarray(d.position)[rows], pos[rows], atol=1e-12)
    np.testing.assert_allclose(np.asarray(d.position), pos, atol=2e-3)
    path = mj.plan_path(ROBOT, task, 0.0, mode="closed")
    assert float(np.max(path.tracking_error)) <= task.tracking_tolerance_m
    # A table that does not span whole cycles is refused, naming dt_s.
    with pytest.raises(ValueError, match="dt_s: the table spans 2.35 s"):
        trajectory.trajectory_task(Q0, t[:-1].tolist() + [2.35], pos[rows], ang, dt_s=0.1)


def test_given_joint_path_gets_the_planned_paths_reliability():
    task = tasks.task_to_configuration(ROBOT, Q0, np.asarray(Q0) + np.radians(3.0),
                                       duration_s=2.0, accel_time_s=0.5, dt_s=0.1)
    q = np.asarray(mj.plan_path(ROBOT, task, 0.0).q)
    model = mj.accuracy.joint_errors.paper_error_model()
    # Given at twice the rate (a spline of the planned rows, scipy's own), resampled back.
    import scipy.interpolate
    t_fine = np.arange(41) * 0.05
    q_fine = scipy.interpolate.CubicSpline(np.arange(21) * 0.1, q, axis=0)(t_fine)
    jt = trajectory.joint_trajectory(t_fine, q_fine, dt_s=0.1)
    np.testing.assert_allclose(jt.q, q, atol=1e-12)
    a = rel.measure_path(ROBOT, model, q, [0.002, 0.004], runs=50, key=3)
    b = rel.measure_path(ROBOT, model, jt.q, [0.002, 0.004], runs=50, key=3)
    np.testing.assert_array_equal(np.asarray(a.reliability), np.asarray(b.reliability))
    np.testing.assert_allclose(np.asarray(a.max_error), np.asarray(b.max_error), rtol=1e-10)


def test_joint_path_from_csv_round_trips_and_is_measured_as_given(tmp_path):
    """A joint path written as CSV (t_s,q1_rad,...,qn_rad) reads back to the bit and measures
    as the array it came from, on the same draws."""
    task = tasks.task_to_configuration(ROBOT, Q0, np.asarray(Q0) + np.radians(3.0),
                                       duration_s=2.0, accel_time_s=0.5, dt_s=0.1)
    q = np.asarray(mj.plan_path(ROBOT, task, 0.0).q)
    t = np.arange(q.shape[0]) * 0.1
    f = tmp_path / "joints.csv"
    trajectory.write_joint_csv(f, t, q)
    assert f.read_text().splitlines()[0] == "t_s," + ",".join(f"q{i}_rad" for i in range(1, 8))
    t2, q2 = trajectory.read_joint_csv(f)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(q2, q)
    jt = trajectory.joint_trajectory(t2, q2, dt_s=0.1)
    model = mj.accuracy.joint_errors.paper_error_model()
    a = rel.measure_path(ROBOT, model, q, [0.002], runs=20, key=4)
    b = rel.measure_path(ROBOT, model, jt.q, [0.002], runs=20, key=4)
    np.testing.assert_array_equal(np.asarray(a.max_error), np.asarray(b.max_error))


@pytest.mark.parametrize("reader, header, row", [
    (trajectory.read_poses_csv, "t_s,x_m,y_m,z_m,angle1_rad,angle2_rad,angle3_rad",
     "0,1,2,3,0,0,0"),
    (trajectory.read_joint_csv, "t_s,q1_rad,q2_rad", "0,0.1,0.2"),
])
def test_csv_tables_refuse_bad_files_naming_the_file_and_the_line(tmp_path, reader, header, row):
    f = tmp_path / "table.csv"
    with pytest.raises(ValueError, match=r"file: .*table.csv does not exist"):
        reader(f)
    fields = len(row.split(","))
    cases = [
        (f"{header}\n{row}\n", "has 1 .* rows; at least 2"),
        (f"{header}\n{row}\n{row},9\n", f"line 3 has {fields + 1} fields, not {fields}"),
        (f"{header}\n{row}\n{row.replace('0', 'x', 1)}\n", "line 3 is not numbers"),
        (f"{header}\n{row.replace('0', 'nan', 1)}\n{row}\n", "line 2 has a value that is not "
         "finite"),
        (f"{header.replace('t_s', 'time')}\n{row}\n{row}\n", "must start with the header"),
        (f"{row}\n{row}\n", "must start with the header"),
        ("", "must start with the header"),
    ]
    if reader is trajectory.read_joint_csv:
        cases.append(("t_s,q2_rad,q1_rad\n0,1,2\n1,1,2\n", "must start with the header"))
        cases.append(("t_s\n0\n1\n", "must start with the header"))
    for text, message in cases:
        f.write_text(text)
        with pytest.raises(ValueError, match=message):
            reader(f)


# ----------------------------------------------------------------------------- configuration


def test_waypoints_from_toml_and_errors_name_the_key(tmp_path):
    f = tmp_path / "wp.toml"
    body = """
        [task]
        kind = "waypoints"
        positions_m = [[6.69, 4.2, 4.9], [6.89, 4.04, 4.81]]
        angles_rad = [[-2.0, -0.42, -0.97], [-2.3, -0.4, -0.94]]
        durations_s = [0.8, 0.8]
        dwell_s = 0.4
        dt_s = 0.1
    """
    f.write_text(textwrap.dedent(body))
    cfg = config.load(f).config
    assert isinstance(cfg.task, paths.PathTask) and cfg.task.cycles == 20
    np.testing.assert_allclose(np.asarray(cfg.task.target_position), [6.89, 4.04, 4.81])
    assert cfg.task.to_dict()["kind"] == "waypoints"
    assert "target_position_m" not in config.load(f).tables["task"]  # the line's keys dropped
    # positionK_m replaces one via point (what a study axis sets).
    t2 = config.build_task({**config.load(f).tables["task"], "position1_m": [6.6, 4.3, 4.9]},
                           ROBOT)
    np.testing.assert_allclose(np.asarray(t2.seg_start[1]), [6.6, 4.3, 4.9])
    for extra, needle in ((["durations_s = [0.8]"], "task.durations_s: one per segment"),
                          (["colour = 1"], "task.colour: unknown key for kind = waypoints"),
                          (["position3_m = [1, 2, 3]"], "task.position3_m: there are 2"),
                          (["dt_s = 0.3"], "task.dt_s: the control cycle")):
        g = tmp_path / "bad.toml"
        lines = [x for x in textwrap.dedent(body).splitlines()
                 if not any(x.startswith(e.split(" =")[0] + " ") for e in extra)]
        g.write_text("\n".join(lines + extra) + "\n")
        with pytest.raises(config.ConfigError, match=needle.replace(".", r"\.", 1)):
            config.load(g)


def test_study_axis_over_a_via_point_on_a_waypoints_task(tmp_path):
    """A two-point study over one via point's coordinates (a subprocess with a timeout)."""
    spec = tmp_path / "study.toml"
    spec.write_text(textwrap.dedent("""
        stages = ["baseline"]
        thresholds_m = [0.004]
        [base.task]
        kind = "waypoints"
        positions_m = [[6.69, 4.2, 4.9], [6.89, 4.04, 4.81]]
        durations_s = [0.8, 0.8]
        dwell_s = 0.4
        dt_s = 0.1
        [base.reliability]
        runs = 40
        [[axis]]
        key = "task.position1_m"
        values = [[6.69, 4.2, 4.9], [6.69, 4.25, 4.95]]
    """))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "mrel_jax", "study", str(spec), "--out",
                           str(out), "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import csv
    rows = list(csv.DictReader((out / "study.csv").open()))
    assert len(rows) == 2
    r = [float(x["reliability"]) for x in rows]
    assert all(0.0 <= x <= 1.0 for x in r)


def test_documented_waypoints_example_builds():
    import re
    import tomllib
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    block = re.search(r"\*\*Task kinds\.\*\*.*?```toml\n(.*?)```", text, re.S).group(1)
    task = config.build_task(config.merge(config.preset_tables(), tomllib.loads(block))["task"],
                             ROBOT)
    assert isinstance(task, paths.PathTask) and task.cycles == int(round(4.5 / 0.05))
    _, pos, *_ = _desired(task)
    np.testing.assert_allclose(pos[-1], [6.9, 4.0, 4.8], atol=1e-12)


def test_check_task_refuses_a_path_off_the_start_or_out_of_reach():
    t = np.linspace(0.0, 1.0, 11)
    P = np.linspace(P0, P0 + [0.1, 0.0, 0.0], 11)
    A = np.broadcast_to(np.asarray(mj.arm.geometry.matrix_to_rpy(R0)), (11, 3))
    with pytest.raises(ValueError, match=r"q0: the path starts 0\.2 m from the arm's position"):
        tasks.trajectory_task(ROBOT, Q0, t, P + [0.2, 0, 0], A, dt_s=0.1)
    far = _build([paths.Line(P0 + [30.0, 0, 0])], duration_s=2.0, accel_time_s=0.5)
    with pytest.raises(ValueError, match=r"task: the path reaches .* beyond the arm's reach"):
        tasks.check_task(ROBOT, far)
    with pytest.raises(ValueError, match="kind: must be one of line, waypoints"):
        tasks.from_dict({"kind": "spline"}, ROBOT)


def test_point_to_point_kind_targets_the_pose_at_the_target_configuration():
    import roboticstoolbox as rtb
    qt = np.asarray(Q0) + np.radians([5.0, -4.0, 6.0, -5.0, 4.0, 3.0, 2.0])
    task = tasks.from_dict({"kind": "point_to_point", "q0": np.asarray(Q0).tolist(),
                            "target_q_deg": np.degrees(qt).tolist(), "duration_s": 2.0,
                            "accel_time_s": 0.5, "dt_s": 0.1}, ROBOT)
    arm = rtb.DHRobot([rtb.RevoluteDH(a=float(a), alpha=float(al), d=float(d), offset=float(o))
                       for a, al, d, o in zip(ROBOT.a, ROBOT.alpha, ROBOT.d, ROBOT.offset)])
    T = arm.fkine(qt).A
    np.testing.assert_allclose(np.asarray(task.target_position), T[:3, 3], atol=1e-10)
    np.testing.assert_allclose(np.asarray(task.target_rotation), T[:3, :3], atol=1e-10)
    assert task.cycles == 20
