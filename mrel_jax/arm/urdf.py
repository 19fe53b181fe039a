"""A serial arm from a URDF description: `from_urdf` -> `robot.Chain`.

Parsed with the standard library's ``xml.etree.ElementTree``: the kinematic part of URDF
(``<link name>``, ``<joint type>`` with ``<parent>``, ``<child>``, ``<origin xyz rpy>``,
``<axis xyz>``, ``<limit>``, ``<mimic>``) is a few elements, and reading them directly keeps the
file's ``xyz`` and ``rpy`` numbers as the chain's leaves (the parsers that build 4x4 matrices
lose them) with no dependency. Visual, collision and inertial elements are ignored, so mesh
references need not resolve. Xacro files (macros that generate URDF: a ``.xacro`` name or
``xacro:`` elements) are refused with the command that expands them: ``xacrodoc arm.urdf.xacro
-o arm.urdf`` (``pip install xacrodoc``, no ROS needed) or ROS's own ``xacro arm.urdf.xacro -o
arm.urdf``.

Rules:
  * the chain runs from ``base_link`` (default: the tree's root) to ``tip_link`` (default: the
    one leaf reached from the base through at least one movable joint; several such leaves,
    e.g. a gripper's two fingers or a dual-arm tree, are an error that asks for ``tip_link``);
  * fixed joints are folded: those before the first movable joint into its placement, those
    between two movable joints into the second's placement, those after the last into the tool;
  * revolute joints take ``<limit lower upper>``; continuous joints get ``q_min, q_max =
    -/+ CONTINUOUS_RANGE`` (two turns in all, as `DHRobot`'s default), the file's velocity and
    effort still read; a velocity or effort that is missing or <= 0 (the ROS-Industrial
    iiwa files give ``effort="0"``) means unknown: ``inf``;
  * prismatic joints (the chain's ``joint_types``) slide along their axis: ``<limit lower
    upper>`` in metres is required (URDF requires it too; a travel has no sensible default),
    velocity in m/s and effort in N read as above;
  * floating and planar joints and mimic joints on the chain are refused by name;
  * URDF has no rotor inertia: ``I_r`` is ``DEFAULT_I_R`` per joint unless given (kg m^2; for
    a prismatic joint the moving mass, kg, since ``tau = I_r qdd`` is then a force).
"""

from __future__ import annotations

import math
import shlex
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from .robot import Chain

CONTINUOUS_RANGE = 2.0 * math.pi  # rad: each side of zero for a continuous joint
DEFAULT_I_R = 1.0  # kg m^2, as DHRobot's default
MOVABLE = ("revolute", "continuous", "prismatic")
REFUSED = ("floating", "planar")


def _numbers(text: str | None, count: int, default, where: str) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=np.float64)
    try:
        v = np.asarray([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: must be {count} numbers, got {text!r}") from None
    if v.shape != (count,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: must be {count} finite numbers, got {text!r}")
    return v


def _transform(xyz, rpy) -> np.ndarray:
    sr, sp, sy = np.sin(rpy)
    cr, cp, cy = np.cos(rpy)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


def _xyz_rpy(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `_transform` (pitch in [-pi/2, pi/2]; roll 0 at gimbal lock)."""
    R = T[:3, :3]
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:
        roll, yaw = 0.0, math.atan2(-R[0, 1], R[1, 1])
    else:
        roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    return T[:3, 3].copy(), np.array([roll, pitch, yaw])


# The namespace xacro elements are declared in (``xmlns:xacro=...``): ROS's wiki address, with
# or without "www.", as xacro itself accepts.
_XACRO_NAMESPACES = ("{http://www.ros.org/wiki/xacro}", "{http://ros.org/wiki/xacro}")


def _xacro_error(label: str, path: Path | None, what: str) -> ValueError:
    """A xacro source where URDF is needed: the message gives the command that expands it."""
    if path is None:
        how = ("expand it first, e.g. in Python with xacrodoc (pip install xacrodoc): "
               "xacrodoc.XacroDoc.from_string(text).to_urdf_string()")
    else:
        if path.suffix == ".xacro":  # arm.urdf.xacro -> arm.urdf, arm.xacro -> arm.urdf
            stem = path.name.removesuffix(".xacro")
            urdf = path.with_name(stem if stem.endswith(".urdf") else f"{stem}.urdf")
        else:  # an arm.urdf holding xacro: the output must not overwrite its source
            urdf = path.with_name(f"{path.stem}.expanded.urdf")
        src, dst = shlex.quote(str(path)), shlex.quote(str(urdf))  # commands to paste
        how = (f"expand it to URDF first: `xacrodoc {src} -o {dst}` (pip install xacrodoc; "
               f"-p NAME:=DIR for its $(find NAME) packages) or ROS's `xacro {src} -o {dst}`, "
               f"then give {urdf}")
    return ValueError(f"{label}: {what}, not URDF; {how}")


def _read(path_or_xml: Any) -> tuple[ET.Element, str]:
    """The ``<robot>`` element and a label for messages (the file name, or "URDF text")."""
    path = None
    if isinstance(path_or_xml, (str, Path)) and not str(path_or_xml).lstrip().startswith("<"):
        path = Path(path_or_xml)
        label = str(path)
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            raise ValueError(f"{label}: URDF file does not exist") from None
        except IsADirectoryError:
            raise ValueError(f"{label}: is a directory, not a URDF file") from None
        except PermissionError:
            raise ValueError(f"{label}: cannot be read (permission denied)") from None
    elif isinstance(path_or_xml, (str, bytes)):
        text, label = path_or_xml, "URDF text"
    else:
        raise ValueError(f"path_or_xml: must be a file path or URDF text, got "
                         f"{type(path_or_xml).__name__}")
    if path is not None and path.suffix == ".xacro":
        raise _xacro_error(label, path, "a xacro file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        # ``xacro:`` elements without their xmlns declaration do not parse ("unbound prefix").
        raw = text.encode() if isinstance(text, str) else text
        if b"<xacro:" in raw:
            raise _xacro_error(label, path, "xacro source (<xacro:...> elements)") from None
        raise ValueError(f"{label}: not XML ({exc})") from None
    for el in root.iter():
        tag = el.tag if isinstance(el.tag, str) else ""
        for ns in _XACRO_NAMESPACES:
            if tag.startswith(ns):
                raise _xacro_error(label, path, f"xacro source (it holds <xacro:"
                                   f"{tag[len(ns):]}>)")
    if root.tag != "robot":
        raise ValueError(f"{label}: the root element is <{root.tag}>, a URDF file has <robot>")
    return root, label


def _joint(el: ET.Element, label: str, links: set) -> dict:
    name = el.get("name")
    if not name:
        raise ValueError(f"{label}: a <joint> has no name")
    where = f"{label}: joint {name!r}"
    kind = el.get("type")
    parent, child = el.find("parent"), el.find("child")
    if parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise ValueError(f"{where}: needs <parent link=...> and <child link=...>")
    for role, link in (("parent", parent.get("link")), ("child", child.get("link"))):
        if link not in links:
            raise ValueError(f"{where}: {role} link {link!r} is not declared as a <link>")
    origin = el.find("origin")
    xyz = _numbers(None if origin is None else origin.get("xyz"), 3, [0, 0, 0],
                   f"{where}: origin xyz")
    rpy = _numbers(None if origin is None else origin.get("rpy"), 3, [0, 0, 0],
                   f"{where}: origin rpy")
    axis_el = el.find("axis")
    axis = _numbers(None if axis_el is None else axis_el.get("xyz"), 3, [1, 0, 0],
                    f"{where}: axis xyz")
    limit = el.find("limit")
    lim = {}
    if limit is not None:
        for key in ("lower", "upper", "velocity", "effort"):
            if limit.get(key) is not None:
                lim[key] = float(_numbers(limit.get(key), 1, [0], f"{where}: limit {key}")[0])
    return {"name": name, "type": kind, "parent": parent.get("link"),
            "child": child.get("link"), "xyz": xyz, "rpy": rpy, "axis": axis, "limit": lim,
            "mimic": el.find("mimic") is not None, "where": where}


def from_urdf(path_or_xml, base_link: str | None = None, tip_link: str | None = None, *,
              I_r=None, name: str | None = None) -> Chain:
    """The serial chain from ``base_link`` to ``tip_link`` of a URDF file (path) or URDF text.

    I_r: rotor inertia per joint (kg m^2; a prismatic joint's moving mass in kg; a number or n
    values; default `DEFAULT_I_R`).
    name: the robot's label (default the ``<robot name>``). Every problem raises one
    ``ValueError`` naming the file and the joint or link (module docstring for the rules).
    """
    root, label = _read(path_or_xml)
    links = [el.get("name") for el in root.findall("link")]
    if not links or any(not x for x in links):
        raise ValueError(f"{label}: needs <link name=...> elements (found {len(links)})")
    if len(set(links)) != len(links):
        dup = next(x for x in links if links.count(x) > 1)
        raise ValueError(f"{label}: link {dup!r} is declared twice")
    link_set = set(links)
    joints = [_joint(el, label, link_set) for el in root.findall("joint")]
    names = [j["name"] for j in joints]
    if len(set(names)) != len(names):
        dup = next(x for x in names if names.count(x) > 1)
        raise ValueError(f"{label}: joint {dup!r} is declared twice")
    parent_joint: dict = {}
    children: dict = {x: [] for x in links}
    for j in joints:
        if j["child"] in parent_joint:
            raise ValueError(f"{label}: link {j['child']!r} has two parent joints "
                             f"({parent_joint[j['child']]['name']!r}, {j['name']!r})")
        parent_joint[j["child"]] = j
        children[j["parent"]].append(j)

    roots = [x for x in links if x not in parent_joint]
    if base_link is None:
        if len(roots) != 1:
            raise ValueError(f"{label}: the links form {len(roots)} trees (roots "
                             f"{', '.join(map(repr, roots)) or 'none: a loop'}); name base_link")
        base_link = roots[0]
    elif base_link not in link_set:
        raise ValueError(f"{label}: base_link {base_link!r} not found (links: "
                         f"{', '.join(links)})")

    if tip_link is None:
        leaves = []  # (leaf, movable joints on the way) below the base
        stack = [(base_link, 0)]
        while stack:
            link, moves = stack.pop()
            if not children[link]:
                if moves:
                    leaves.append(link)
            for j in children[link]:
                stack.append((j["child"], moves + (j["type"] != "fixed")))
        if len(leaves) != 1:
            raise ValueError(f"{label}: {len(leaves)} leaf links are reached from "
                             f"{base_link!r} through movable joints "
                             f"({', '.join(map(repr, sorted(leaves))) or 'none'}); "
                             f"name tip_link")
        tip_link = leaves[0]
    elif tip_link not in link_set:
        raise ValueError(f"{label}: tip_link {tip_link!r} not found (links: {', '.join(links)})")

    path = []
    link = tip_link
    while link != base_link:
        if link not in parent_joint:
            raise ValueError(f"{label}: base_link {base_link!r} and tip_link {tip_link!r} are "
                             f"not on one chain (going up from {tip_link!r} reaches the root "
                             f"{link!r} without passing {base_link!r})")
        j = parent_joint[link]
        path.append(j)
        link = j["parent"]
    path.reverse()

    xyz, rpy, axes, lo, hi, vel, eff, jnames, kinds = [], [], [], [], [], [], [], [], []
    fixed = np.eye(4)
    for j in path:
        if j["type"] == "fixed":
            fixed = fixed @ _transform(j["xyz"], j["rpy"])
            continue
        if j["type"] in REFUSED:
            raise ValueError(f"{j['where']}: type {j['type']} is not supported (the chain "
                             f"takes revolute, continuous and prismatic joints; fixed ones are "
                             f"folded)")
        if j["type"] not in MOVABLE:
            raise ValueError(f"{j['where']}: unknown joint type {j['type']!r} (URDF: revolute, "
                             f"continuous, prismatic, fixed, floating, planar)")
        if j["mimic"]:
            raise ValueError(f"{j['where']}: mimic joints are not supported (each joint of the "
                             f"chain must move independently)")
        norm = float(np.linalg.norm(j["axis"]))
        if norm < 1e-9:
            raise ValueError(f"{j['where']}: axis xyz is the zero vector")
        lim = j["limit"]
        if j["type"] in ("revolute", "prismatic"):
            # The same limits, in the joint's unit; only a revolute joint has another type
            # (continuous) without them.
            unit, missing = (("rad", "(or type continuous)") if j["type"] == "revolute" else
                             ("m", "(its travel in metres; there is no default)"))
            if "lower" not in lim or "upper" not in lim:
                raise ValueError(f"{j['where']}: a {j['type']} joint needs <limit lower=... "
                                 f"upper=...> {missing}")
            if not lim["lower"] < lim["upper"]:
                raise ValueError(f"{j['where']}: limit lower {lim['lower']} must be below "
                                 f"upper {lim['upper']} {unit}")
            lo.append(lim["lower"])
            hi.append(lim["upper"])
        else:
            lo.append(-CONTINUOUS_RANGE)
            hi.append(CONTINUOUS_RANGE)
        vel.append(lim["velocity"] if lim.get("velocity", 0.0) > 0 else math.inf)
        eff.append(lim["effort"] if lim.get("effort", 0.0) > 0 else math.inf)
        if np.array_equal(fixed, np.eye(4)):
            p, r = j["xyz"], j["rpy"]
        else:
            p, r = _xyz_rpy(fixed @ _transform(j["xyz"], j["rpy"]))
        fixed = np.eye(4)
        xyz.append(p)
        rpy.append(r)
        axes.append(j["axis"] / norm)
        jnames.append(j["name"])
        kinds.append("prismatic" if j["type"] == "prismatic" else "revolute")
    if not jnames:
        raise ValueError(f"{label}: no revolute, continuous or prismatic joint between "
                         f"{base_link!r} and {tip_link!r}")
    n = len(jnames)
    try:
        return Chain(origin_xyz=np.array(xyz), origin_rpy=np.array(rpy), axis=np.array(axes),
                     q_min=np.array(lo), q_max=np.array(hi), qd_max=np.array(vel),
                     tau_rated=np.array(eff),
                     I_r=np.full(n, DEFAULT_I_R) if I_r is None else I_r, tool=fixed,
                     name=name or root.get("name") or "urdf", joint_names=tuple(jnames),
                     joint_types=tuple(kinds))
    except ValueError as exc:
        raise ValueError(f"{label}: {exc}") from None
