"""The documented workflows as configurations: every arm kind by every task kind, at small sizes.

`ARMS` are the three ways a user brings an arm (a DH preset, a URDF preset, a URDF file of their
own with the chain picked out of a tree by ``tip_link``); `TASKS` the task kinds the
configuration reference documents (a line, waypoints with one law and blended corners,
waypoints per segment with a dwell, an arc, a table of timed poses from a CSV, point to point).
`cell_toml(arm, task, directory)` writes what a user would write for that cell: the targets are
poses the arm reaches from its start by a small joint move (computed here with the library's
forward kinematics, as a user would take them from their own tool), and the stage sizes are the
suite's small ones, so that every default stage still runs. Every cell has `CYCLES` cycles, so
that cells of one arm share compiled programs through the suite's compilation cache.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

DATA = Path(__file__).resolve().parent / "data"
CYCLES = 20
DT_S = 0.1

# name -> (the [robot] table, q0 in degrees, a joint move in degrees to a nearby reachable
# pose, the tracking tolerance and the threshold in metres: the arm's own scale).
ARMS = {
    "dh_preset": ('preset = "paper_arm"',
                  [-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0],
                  [5.0, -4.0, 6.0, -5.0, 4.0, 3.0, 2.0], 0.05, 0.03),
    "urdf_preset": ('preset = "iiwa14"',
                    [0.0, 40.0, 0.0, -70.0, 0.0, 60.0, 0.0],
                    [6.0, 5.0, -4.0, 6.0, 3.0, -5.0, 2.0], 0.005, 0.0002),
    "urdf_file": (f'urdf = "{DATA / "kinova_gen3_2f85.urdf"}"\n'
                  f'tip_link = "gen3_end_effector_link"\nI_r = 0.5',
                  [0.0, 20.0, 0.0, 80.0, 0.0, 50.0, 0.0],
                  [6.0, 5.0, -4.0, -6.0, 3.0, -5.0, 2.0], 0.005, 0.0002),
}
TASKS = ("line", "waypoints_whole", "waypoints_dwell", "arc", "trajectory_csv",
         "point_to_point")

SMALL_STAGES = """
[error_model]
coeff_per_deg2 = 4.1152263374485594e-07
const_deg = 0.005

[reliability]
threshold_m = {threshold}
runs = 40
fresh_runs = 200

[optimizer]
n_sweep = 5
max_steps = 3

[beyond]
train_runs = 8
max_steps = 2

[readings]
max_steps = 1
"""


def _robot(arm: str):
    from mrel_jax.app import config

    return config.build_robot(_robot_table(arm))


def _robot_table(arm: str) -> dict:
    import tomllib

    return tomllib.loads(ARMS[arm][0])


def _pose(robot, q_deg):
    import mrel_jax as mj

    T = np.asarray(mj.forward_kinematics(robot, np.radians(q_deg)))
    return T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz")  # fixed-axis X-Y-Z


def _list(x) -> str:
    return "[" + ", ".join(repr(float(v)) for v in np.ravel(x)) + "]"


def cell_toml(arm: str, task: str, directory: Path) -> Path:
    """Write the configuration of one cell (and its CSV, for the trajectory) into ``directory``;
    returns the TOML file."""
    table, q0, move, tol, thr = ARMS[arm]
    robot = _robot(arm)
    q0, q1 = np.asarray(q0), np.asarray(q0) + np.asarray(move)
    p0, a0 = _pose(robot, q0)
    p1, a1 = _pose(robot, q1)
    pm, am = _pose(robot, 0.5 * (q0 + q1))
    common = f"q0_deg = {_list(q0)}\ndt_s = {DT_S}\ntracking_tolerance_m = {tol}\n"
    duration = CYCLES * DT_S
    if task == "line":
        body = (f"target_position_m = {_list(p1)}\ntarget_angles_rad = {_list(a1)}\n"
                f"duration_s = {duration}\naccel_time_s = 0.5\n")
    elif task == "point_to_point":
        body = (f'kind = "point_to_point"\ntarget_q_deg = {_list(q1)}\n'
                f"duration_s = {duration}\naccel_time_s = 0.5\n")
    elif task == "waypoints_whole":
        body = (f'kind = "waypoints"\ntiming = "whole"\npositions_m = [{_list(pm)}, '
                f"{_list(p1)}]\nduration_s = {duration}\naccel_time_s = 0.5\n"
                f"blend_radius_m = {0.2 * float(np.linalg.norm(p1 - pm)):.6g}\n")
    elif task == "waypoints_dwell":
        body = (f'kind = "waypoints"\npositions_m = [{_list(pm)}, {_list(p1)}]\n'
                f"angles_rad = [{_list(am)}, {_list(a1)}]\n"
                f"durations_s = [{0.4 * duration}, {0.4 * duration}]\n"
                f"dwell_s = {0.2 * duration}\ntime_law = \"quintic\"\n")
    elif task == "arc":
        # One leg, an arc through a point off the chord's middle (a fifth of the chord away).
        chord = p1 - p0
        side = np.cross(chord, [0.0, 0.0, 1.0])
        side = side / np.linalg.norm(side) * 0.2 * np.linalg.norm(chord)
        via = 0.5 * (p0 + p1) + side
        body = (f'kind = "waypoints"\npositions_m = [{_list(p1)}]\n'
                f"arcs = [{{leg = 1, via_m = {_list(via)}}}]\n"
                f"durations_s = [{duration}]\ntime_law = \"quintic\"\n")
    elif task == "trajectory_csv":
        # Timed poses along a joint interpolation, five rows, as another tool would write them.
        t = np.linspace(0.0, duration, 5)
        rows = [np.concatenate([[ti], *_pose(robot, q0 + (ti / duration) * (q1 - q0))])
                for ti in t]
        csv = directory / f"{arm}_poses.csv"
        csv.write_text("t_s,x_m,y_m,z_m,angle1_rad,angle2_rad,angle3_rad\n"
                       + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows))
        body = f'kind = "trajectory"\nfile = "{csv.name}"\n'
    else:
        raise ValueError(task)
    path = directory / f"{arm}__{task}.toml"
    path.write_text(f"[robot]\n{table}\n\n[task]\n{common}{body}"
                    + SMALL_STAGES.format(threshold=thr))
    return path
