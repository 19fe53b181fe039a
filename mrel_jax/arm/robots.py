"""Robot presets: the paper's 7-DOF space arm (Table 1, both DH readings), the Franka Panda as
a DH table, two real arms from their URDF descriptions (the Panda and the KUKA LBR iiwa 14
R820, shipped in ``mrel_jax/arm/data`` with their Apache-2.0 licence and notices), and a UR5-class
arm on a 2 m linear track (a prismatic joint first; its URDF written here from the UR5's
published DH table).

Where the paper gives no value (joint limits, speeds, torques, inertias) the preset states the
assumption it makes; none of them is tuned to reproduce the paper's numbers.
"""

from __future__ import annotations

import importlib.resources
import math

import numpy as np

from .robot import Chain, DHRobot
from .urdf import from_urdf  # noqa: F401  (robots.from_urdf)

_DEG = math.pi / 180.0

# Table 1 of the paper, row by row (theta_i is the joint offset; docs/paper_reading.md).
PAPER_TABLE1 = {
    "offset_deg": [0.0, 90.0, 0.0, 0.0, 0.0, -90.0, 0.0],
    "d": [0.6, 0.5, 0.5, 0.5, 0.5, 0.5, 0.6],
    "a": [0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0],
    "alpha_deg": [90.0, -90.0, 0.0, 0.0, 90.0, -90.0, 0.0],
}


def paper_arm(convention: str = "standard") -> DHRobot:
    """The paper's 7-DOF arm (Table 1).

    ``convention="standard"`` (default) reads the columns as standard DH: the SSRMS layout with
    a real one-dimensional redundancy. ``"modified"`` is the literal reading of the headings
    ``a_{i-1}, alpha_{i-1}``: axes 6 and 7 are then coaxial and the only null-space motion is
    joints 6 and 7 counter-rotating (docs/paper_reading.md).

    Assumptions (the paper gives none): joint limits +-270 deg (the range implied by eq. 23's
    270), joint speed limit 10 deg/s, rated torque 100 N m, rotational inertia 1 kg m^2 per joint.
    """
    if convention not in ("standard", "modified"):
        raise ValueError(f"convention: must be 'standard' or 'modified', got {convention!r}")
    n = 7
    return DHRobot(
        a=np.array(PAPER_TABLE1["a"]),
        alpha=np.array(PAPER_TABLE1["alpha_deg"]) * _DEG,
        d=np.array(PAPER_TABLE1["d"]),
        offset=np.array(PAPER_TABLE1["offset_deg"]) * _DEG,
        convention=convention,
        q_min=np.full(n, -270.0 * _DEG),
        q_max=np.full(n, 270.0 * _DEG),
        qd_max=np.full(n, 10.0 * _DEG),
        tau_rated=np.full(n, 100.0),
        I_r=np.ones(n),
        name=f"paper_arm_{convention}",
    )


def panda() -> DHRobot:
    """Franka Emika Panda, modified DH (Craig), to the flange (no gripper).

    Parameters, limits and rated torques from Franka's published data (the same table as
    roboticstoolbox-python's ``models.DH.Panda``). Rotational inertia 1 kg m^2 is an assumption.
    """
    return DHRobot(
        a=np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]),
        alpha=np.array([0.0, -90.0, 90.0, 90.0, -90.0, 90.0, 90.0]) * _DEG,
        d=np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.107]),
        offset=np.zeros(7),
        convention="modified",
        # Franka's limits in radians as published (degrees rounded would be up to 0.003 deg off).
        q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
        q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
        qd_max=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
        tau_rated=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
        I_r=np.ones(7),
        name="panda",
    )


def _data(name: str) -> str:
    return importlib.resources.files("mrel_jax.arm").joinpath("data", name).read_text("utf-8")


def panda_urdf() -> Chain:
    """Franka Emika Panda from franka_description's URDF, ``panda_link0`` to ``panda_link8``
    (the flange; no hand): the same arm as `panda` (limits, speeds, torques from the file)
    with the file's frames. Rotational inertia 1 kg m^2 (URDF gives none), an assumption."""
    return from_urdf(_data("panda.urdf"), name="panda_urdf")


def iiwa14() -> Chain:
    """KUKA LBR iiwa 14 R820 from ROS-Industrial's kuka_lbr_iiwa_support URDF, ``base_link``
    to ``tool0`` (the flange). Limits and speeds from the file; its efforts are 0 (unknown),
    so the rated torques are those of KUKA's data sheet (320, 320, 176, 176, 110, 40, 40 N m;
    EPFL LASA's iiwa_ros description of the arm, ``iiwa14.xacro``, carries the same values, and
    the same speeds as this file). Rotational inertia 1 kg m^2, an assumption."""
    arm = from_urdf(_data("lbr_iiwa_14_r820.urdf"), name="iiwa14")
    return arm.replace(tau_rated=np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]))


def ur5_on_rail() -> Chain:
    """A UR5-class 6R arm on a 2 m linear track along the world x axis: 7 joints, the track
    (prismatic, 0 .. 2 m, 1 m/s, 1000 N: assumed) first, then the UR5's six revolute joints
    (+-360 deg, 180 deg/s, 150 / 28 N m as published), ``world`` to ``tool0``; the arm's base
    0.2 m above the track frame (assumed). From ``data/ur5_on_rail.urdf`` (the UR5's published
    DH table written as URDF; the file says where each number comes from). ``I_r`` is
    `urdf.DEFAULT_I_R` per joint (1 kg for the track's moving mass, 1 kg m^2 per revolute
    joint): an assumption, to be set by the user (docs/examples/ur5_rail.toml sets it)."""
    return from_urdf(_data("ur5_on_rail.urdf"), name="ur5_on_rail")


PRESETS = {"paper_arm": paper_arm, "panda": panda, "panda_urdf": panda_urdf, "iiwa14": iiwa14,
           "ur5_on_rail": ur5_on_rail}
