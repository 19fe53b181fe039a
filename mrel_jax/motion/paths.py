"""Cartesian paths built from segments, and the time laws that move along them.

A path is a chain of segments from the arm's start pose: straight lines (`Line`), circular arcs
through a point (`ArcThrough`) or about a centre by an angle (`ArcAbout`). Corners between two
lines may be blended by a circular arc of radius ``blend_radius_m`` tangent to both, so the
velocity is continuous through them (the acceleration is not: the centripetal ``|v|^2 / r``
starts at once where the blend starts; stop at the via point, ``timing="per_segment"``, with the
quintic law for an acceleration continuous everywhere). The orientation is interpolated on the geodesic (slerp)
between the poses given at the segments' ends, by arc length; a segment without angles holds
the orientation it starts with.

Timing. ``timing="whole"``: one time law over the whole arc length (the arm does not stop at
the via points; every corner must be tangent or blended). ``timing="per_segment"``: one time law
per segment, the arm at rest at each via point, where it may dwell (``dwell_s``). Time laws
(`TIME_LAWS`): ``"trapezoid"`` (constant acceleration for ``accel_time_s``, the paper's) and
``"quintic"`` (``s = 10 tau^3 - 15 tau^4 + 6 tau^5``: velocity and acceleration continuous,
both zero at rest).

`PathTask` holds the built path as tables (one row per segment, per orientation key and per
move), all pytree leaves; only the duration, the cycle, the time law and the angle convention
are static. ``desired(robot)`` evaluates the `tasks.DesiredPath` at the cycle boundaries without
the robot: the path is in world coordinates. Speed and acceleration limits on the path
(``max_speed_m_per_s``, ``max_accel_m_per_s2``) are checked when the task is built, the error
naming the first segment that breaks one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..arm import geometry
from .._pytree import is_traced, label_field, pytree_dataclass, static_field

TIME_LAWS = ("trapezoid", "quintic")
TIMINGS = ("whole", "per_segment")
_TANGENT_RAD = 1e-6  # corners sharper than this need a blend (or a stop) under whole timing


# =========================================================================== time laws


def trapezoid(t, duration_s, accel_time_s):
    """Trapezoidal time law: ``(s, ds/dt, d2s/dt2)`` at times ``t`` (any shape), s from 0 to 1.

    Constant acceleration for ``t_a``, constant speed ``1 / (T - t_a)``, constant deceleration.
    """
    T, ta = duration_s, accel_time_s
    v = 1.0 / (T - ta)
    acc = v / ta
    t = jnp.clip(t, 0.0, T)
    rising = t < ta
    falling = t > T - ta
    s = jnp.where(rising, 0.5 * acc * t**2,
                  jnp.where(falling, 1.0 - 0.5 * acc * (T - t) ** 2, v * (t - 0.5 * ta)))
    sd = jnp.where(rising, acc * t, jnp.where(falling, acc * (T - t), v))
    sdd = jnp.where(rising, acc, jnp.where(falling, -acc, 0.0))
    return s, sd, sdd


def quintic(t, duration_s, accel_time_s=None):
    """Quintic (minimum-jerk) time law ``s = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = t / T``:
    ``(s, ds/dt, d2s/dt2)``; velocity and acceleration are zero at both ends and continuous.
    ``accel_time_s`` is accepted for a common signature and ignored."""
    T = duration_s
    tau = jnp.clip(t / T, 0.0, 1.0)
    s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    sd = 30.0 * tau**2 * (1.0 - tau) ** 2 / T
    sdd = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (T * T)
    return s, sd, sdd


def law_function(name: str):
    """The time-law function of a `TIME_LAWS` name."""
    if name not in TIME_LAWS:
        raise ValueError(f"time_law: must be one of {TIME_LAWS}, got {name!r}")
    return trapezoid if name == "trapezoid" else quintic


# =========================================================================== segments


class Line(NamedTuple):
    """A straight line to ``to`` (3,) m; ``angles`` (3,) the orientation at its end (in the
    task's ``orientation_convention``), or None to carry the orientation on unchanged."""

    to: Any
    angles: Any = None


class ArcThrough(NamedTuple):
    """A circular arc from the current point through ``via`` (3,) m to ``to`` (3,) m."""

    via: Any
    to: Any
    angles: Any = None


class ArcAbout(NamedTuple):
    """A circular arc about the axis through ``centre`` (3,) m along ``axis`` (3,), turning the
    current point by ``angle_rad`` (right-handed about the axis; negative turns the other way).
    The current point must lie in the plane through the centre normal to the axis."""

    centre: Any
    angle_rad: float
    axis: Any
    angles: Any = None


def _vec(name, v, shape=(3,)):
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numbers, got {v!r}") from None
    if a.shape != shape:
        raise ValueError(f"{name}: must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {a.tolist()}")
    return a


def _unit(v):
    return v / np.linalg.norm(v)


class _Piece(NamedTuple):
    """One geometric piece: a line (start, direction, length) or an arc (centre, u, v, radius,
    angle), in numpy."""

    kind: int  # 0 line, 1 arc
    start: np.ndarray
    end: np.ndarray
    direction: np.ndarray
    centre: np.ndarray
    u: np.ndarray
    v: np.ndarray
    radius: float
    length: float

    def tangent(self, at_end: bool) -> np.ndarray:
        if self.kind == 0:
            return self.direction
        phi = self.length / self.radius if at_end else 0.0
        return -math.sin(phi) * self.u + math.cos(phi) * self.v


def _line(p0, p1, name):
    d = p1 - p0
    L = float(np.linalg.norm(d))
    if L < 1e-9:
        raise ValueError(f"{name}: the line has zero length (ends where it starts, {p1.tolist()})")
    z = np.zeros(3)
    return _Piece(0, p0, p1, d / L, z, z, z, 1.0, L)


def _arc(p0, centre, v_dir, angle, name):
    r0 = p0 - centre
    radius = float(np.linalg.norm(r0))
    if radius < 1e-9:
        raise ValueError(f"{name}: the arc's radius is zero (the current point is its centre)")
    if not 1e-9 < angle < 2.0 * math.pi + 1e-12:
        raise ValueError(f"{name}: the arc's angle must be in (0, 360] deg, got "
                         f"{math.degrees(angle):.6g} deg")
    u = r0 / radius
    end = centre + radius * (math.cos(angle) * u + math.sin(angle) * v_dir)
    return _Piece(1, p0, end, np.zeros(3), centre, u, v_dir, radius, radius * angle)


def _arc_through(p0, via, to, name):
    a, b = via - p0, to - via
    n = np.cross(a, b)
    if np.linalg.norm(n) < 1e-9 * max(1.0, np.linalg.norm(a) * np.linalg.norm(b)):
        raise ValueError(f"{name}: the start, via and end points are on one line; no arc passes "
                         f"through them (use a Line)")
    n = _unit(n)
    # Circumcentre of (p0, via, to).
    ac, ab = to - p0, via - p0
    centre = p0 + (np.cross(n, ab) * np.dot(ac, ac) - np.cross(n, ac) * np.dot(ab, ab)) \
        / (2.0 * np.dot(np.cross(ab, ac), n))
    u = _unit(p0 - centre)
    v = np.cross(n, u)
    e = to - centre
    angle = math.atan2(float(np.dot(e, v)), float(np.dot(e, u))) % (2.0 * math.pi)
    return _arc(p0, centre, v, angle, name)


def _arc_about(p0, centre, angle, axis, name):
    axis_n = np.linalg.norm(axis)
    if axis_n < 1e-12:
        raise ValueError(f"{name}.axis: must be a non-zero vector")
    k = axis / axis_n
    r0 = p0 - centre
    off = float(np.dot(r0, k))
    if abs(off) > 1e-9 * max(1.0, np.linalg.norm(r0)):
        raise ValueError(f"{name}.centre: the current point lies {off:.6g} m off the arc's plane "
                         f"(the plane through the centre normal to the axis)")
    u = _unit(r0)
    v = np.cross(k, u) * (1.0 if angle >= 0 else -1.0)
    return _arc(p0, centre, v, abs(float(angle)), name)


class SegmentNames(NamedTuple):
    """How the corner messages name the path's parts, in the terms of the caller's input (the
    configuration's ``positions_m`` and ``arcs``, or the ``segments`` given here).

    segments[i]: segment i, said whole (``"segments[1] (an arc)"``, ``"leg 2 (arcs[0]: an arc
    to positions_m[1])"``); corners[i]: the head of a message about the corner where segment i
    starts, a key the caller wrote (``"segments[1]"``, ``"positions_m[0]"``); arc_shape: what
    places an arc, to move so that it meets a line tangentially."""
    segments: Sequence[str]
    corners: Sequence[str]
    arc_shape: str = "its via point or centre"


def _default_names(segments) -> SegmentNames:
    return SegmentNames(
        [f"segments[{i}] ({'a line' if isinstance(seg, Line) else 'an arc'})"
         for i, seg in enumerate(segments)],
        [f"segments[{i}]" for i in range(len(segments))])


def _between(names: SegmentNames, i: int) -> str:
    return f"between {names.segments[i - 1]} and {names.segments[i]}"


def _blend(l1: _Piece, l2: _Piece, radius, name, names: SegmentNames, i: int):
    """Trim two lines meeting at a corner and the tangent arc of ``radius`` between them
    (the corner at the start of segment ``i``, for the messages)."""
    d1, d2 = l1.direction, l2.direction
    theta = math.acos(float(np.clip(np.dot(d1, d2), -1.0, 1.0)))
    if theta < _TANGENT_RAD:
        return l1, None, l2
    if theta > math.pi - 1e-6:
        raise ValueError(f"{names.corners[i]}: the path reverses there ({_between(names, i)}); "
                         f"a blend cannot turn 180 deg: give timing = \"per_segment\" (a stop "
                         f"there)")
    cut = radius * math.tan(0.5 * theta)
    half = 0.5 * min(l1.length, l2.length)
    if cut > half + 1e-12:
        raise ValueError(
            f"blend_radius_m: {radius:g} m needs {cut:.6g} m of each line at "
            f"{names.corners[i]} ({_between(names, i)}), more than half of the shorter line "
            f"({half:.6g} m): at most {half / math.tan(0.5 * theta):.6g} m there")
    corner = l1.end
    t1, t2 = corner - cut * d1, corner + cut * d2
    bis = _unit(d2 - d1)
    centre = corner + radius / math.cos(0.5 * theta) * bis
    arc = _arc(t1, centre, d1, theta, name)
    arc = arc._replace(end=t2)
    return _line(l1.start, t1, name), arc, _line(t2, l2.end, name)


# =========================================================================== the task


def _pad(x):
    return np.asarray(x, dtype=np.float64)


@pytree_dataclass
class PathTask:
    """A Cartesian task along a path of segments (see the module docstring).

    q0 (n,) rad; the segment table (m pieces, blends included): ``seg_kind`` (m,) 0 line / 1
    arc, ``seg_start``, ``seg_direction``, ``seg_centre``, ``seg_u``, ``seg_v`` (m, 3),
    ``seg_radius``, ``seg_l0`` (arc length at the piece's start), ``seg_length`` (m,) m; the
    orientation keys (K pieces of slerp): ``ori_l0``, ``ori_length`` (K,) m, ``ori_R0`` (K, 3, 3),
    ``ori_phi`` (K, 3) body-frame rotation vector over the piece; the moves (M time laws):
    ``move_t0``, ``move_T``, ``move_ta`` (M,) s, ``move_l0``, ``move_length`` (M,) m.
    Static: duration_s, dt_s, time_law, orientation_convention. ``spec`` (a label) is the plain
    description the task was built from (`to_dict`).
    """

    q0: Any
    seg_kind: Any
    seg_start: Any
    seg_direction: Any
    seg_centre: Any
    seg_u: Any
    seg_v: Any
    seg_radius: Any
    seg_l0: Any
    seg_length: Any
    ori_l0: Any
    ori_length: Any
    ori_R0: Any
    ori_phi: Any
    move_t0: Any
    move_T: Any
    move_ta: Any
    move_l0: Any
    move_length: Any
    tracking_tolerance_m: Any = 0.05
    duration_s: float = static_field(default=20.0)
    dt_s: float = static_field(default=0.05)
    time_law: str = static_field(default="trapezoid")
    orientation_convention: str = static_field(default="rpy_xyz")
    spec: Any = label_field(default=None)

    @property
    def cycles(self) -> int:
        """Number of control cycles s (static)."""
        return int(round(self.duration_s / self.dt_s))

    @property
    def kind(self) -> str:
        return (self.spec or {}).get("kind", "waypoints")

    @property
    def target_position(self):
        """(3,) m: where the path ends."""
        return self.seg_start[-1] + self._local(self.seg_length[-1], -1)[0]

    @property
    def target_rotation(self):
        """(3, 3): the orientation at the path's end."""
        return self.ori_R0[-1] @ geometry.so3_exp(self.ori_phi[-1])

    @property
    def accel_time_s(self) -> float:
        """Time from rest to the path's speed at the start (the first move's blend time for the
        trapezoid, a fifth of the first move for the quintic): the free path's ramp."""
        return self.move_ta[0] if self.time_law == "trapezoid" else 0.2 * self.move_T[0]

    def replace(self, **changes) -> "PathTask":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The description it was built from (``kind`` first), plus the derived ``cycles``."""
        out = {"kind": self.kind, **(self.spec or {})}
        out["cycles"] = self.cycles
        return out

    # ---------------------------------------------------------------- evaluation

    def _local(self, lam, i):
        """Position offset from the piece's start, tangent and d2p/dl2 at arc length lam into
        piece i."""
        r = self.seg_radius[i]
        phi = lam / r
        c, s = jnp.cos(phi), jnp.sin(phi)
        u, v = self.seg_u[i], self.seg_v[i]
        arc_p = self.seg_centre[i] + r * (c * u + s * v) - self.seg_start[i]
        arc_t = -s * u + c * v
        arc_k = -(c * u + s * v) / r
        d = self.seg_direction[i]
        is_arc = self.seg_kind[i] > 0.5
        return (jnp.where(is_arc, arc_p, lam * d), jnp.where(is_arc, arc_t, d),
                jnp.where(is_arc, arc_k, jnp.zeros_like(d)))

    def evaluate(self, t):
        """At one time t (s): position (3,), rotation (3, 3), velocity (6,), acceleration (6,)
        ``[m/s, rad/s]`` world frame, and the piece index."""
        law = law_function(self.time_law)
        m = jnp.clip(jnp.searchsorted(self.move_t0, t, side="right") - 1, 0,
                     self.move_t0.shape[0] - 1)
        s, sd, sdd = law(t - self.move_t0[m], self.move_T[m], self.move_ta[m])
        ell = self.move_l0[m] + s * self.move_length[m]
        ld, ldd = sd * self.move_length[m], sdd * self.move_length[m]
        i = jnp.clip(jnp.searchsorted(self.seg_l0, ell, side="right") - 1, 0,
                     self.seg_l0.shape[0] - 1)
        lam = jnp.clip(ell - self.seg_l0[i], 0.0, self.seg_length[i])
        dp, tan, curv = self._local(lam, i)
        pos = self.seg_start[i] + dp
        vel = tan * ld
        acc = tan * ldd + curv * ld * ld
        k = jnp.clip(jnp.searchsorted(self.ori_l0, ell, side="right") - 1, 0,
                     self.ori_l0.shape[0] - 1)
        frac = jnp.clip((ell - self.ori_l0[k]) / self.ori_length[k], 0.0, 1.0)
        inside = (ell >= self.ori_l0[k]) & (ell <= self.ori_l0[k] + self.ori_length[k])
        phi = self.ori_phi[k]
        R = self.ori_R0[k] @ geometry.so3_exp(frac * phi)
        axis_w = self.ori_R0[k] @ phi / self.ori_length[k]  # world rate per metre of path
        omega = jnp.where(inside, ld, 0.0) * axis_w
        alpha = jnp.where(inside, ldd, 0.0) * axis_w
        return (pos, R, jnp.concatenate([vel, omega]), jnp.concatenate([acc, alpha]), i)

    def desired(self, robot=None):
        """The `tasks.DesiredPath` at the s + 1 cycle boundaries (the robot is not needed: the
        path is in world coordinates)."""
        from .tasks import DesiredPath
        t = jnp.arange(self.cycles + 1, dtype=jnp.result_type(float)) * self.dt_s
        pos, R, vel, acc, _ = evaluate_at(self, t)
        return DesiredPath(t, pos, R, vel, acc)


@jax.jit
def evaluate_at(task: PathTask, t):
    """`PathTask.evaluate` at every time of ``t`` (m,): position (m, 3), rotation (m, 3, 3),
    velocity and acceleration (m, 6), piece index (m,). Jitted: eagerly, the vmapped ops would
    compile one by one."""
    return jax.vmap(task.evaluate)(t)


def build_path_task(q0, start_position, start_rotation, segments: Sequence, *,
                    durations_s=None, duration_s=None, timing: str = "whole",
                    time_law: str = "trapezoid", accel_time_s=None, dwell_s=0.0,
                    blend_radius_m: float = 0.0, dt_s: float = 0.05,
                    orientation_convention: str = "rpy_xyz", tracking_tolerance_m: float = 0.05,
                    max_speed_m_per_s=None, max_accel_m_per_s2=None, spec=None,
                    names: SegmentNames | None = None) -> PathTask:
    """A `PathTask` from the start pose (``start_position`` (3,) m, ``start_rotation`` (3, 3):
    the arm's pose at q0) and `Line` / `ArcThrough` / `ArcAbout` segments (see the module
    docstring).

    timing ``"whole"``: ``duration_s`` for the whole path; ``"per_segment"``: ``durations_s``
    (one per segment) and ``dwell_s`` (a number, or one per via point: between segments).
    accel_time_s: the trapezoid's blend time per move (default a quarter of the shortest move),
    at most half of every move. The limits, when given, are checked on a grid 16 times finer
    than the cycle; a violation names the segment (``segments[i]``, counted from 0).
    names: how the corner messages name the segments and corners (`SegmentNames`; default
    ``segments[i]``): a caller that built the segments from other input (the configuration's
    via points) names them as that input does.
    """
    if timing not in TIMINGS:
        raise ValueError(f"timing: must be one of {TIMINGS}, got {timing!r}")
    law_function(time_law)
    if orientation_convention not in geometry.ORIENTATION_CONVENTIONS:
        raise ValueError(f"orientation_convention: must be one of "
                         f"{sorted(geometry.ORIENTATION_CONVENTIONS)}, got "
                         f"{orientation_convention!r}")
    if not len(segments):
        raise ValueError("segments: at least one segment is needed")
    names = _default_names(segments) if names is None else names
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
    if not (isinstance(tracking_tolerance_m, (int, float)) and tracking_tolerance_m > 0):
        raise ValueError(f"tracking_tolerance_m: must be > 0, got {tracking_tolerance_m!r}")
    p = _vec("start_position", start_position)
    R = _vec("start_rotation", start_rotation, (3, 3))
    # ---- geometry: one piece per segment, then the blends
    pieces, keys = [], [R]
    for i, seg in enumerate(segments):
        name = f"segments[{i}]"
        if isinstance(seg, Line):
            piece = _line(p, _vec(f"{name}.to", seg.to), name)
        elif isinstance(seg, ArcThrough):
            piece = _arc_through(p, _vec(f"{name}.via", seg.via), _vec(f"{name}.to", seg.to),
                                 name)
        elif isinstance(seg, ArcAbout):
            piece = _arc_about(p, _vec(f"{name}.centre", seg.centre), float(seg.angle_rad),
                               _vec(f"{name}.axis", seg.axis), name)
        else:
            raise ValueError(f"{name}: must be a Line, ArcThrough or ArcAbout, got "
                             f"{type(seg).__name__}")
        pieces.append(piece)
        p = piece.end
        if seg.angles is None:
            keys.append(keys[-1])
        else:
            keys.append(np.asarray(geometry.angles_to_matrix(
                jnp.asarray(_vec(f"{name}.angles", seg.angles)), orientation_convention)))
    if not (isinstance(blend_radius_m, (int, float)) and blend_radius_m >= 0):
        raise ValueError(f"blend_radius_m: must be >= 0, got {blend_radius_m!r}")
    # chains[i]: the pieces that stand for segment i (a blend belongs to the segment after it);
    # corner_at[i]: arc length of segment i's end (the middle of a blend there).
    chains = [[pc] for pc in pieces]
    blended = [False] * len(pieces)
    if timing == "whole":
        for i in range(1, len(pieces)):
            a, b = chains[i - 1][-1], chains[i][0]
            turn = math.acos(float(np.clip(np.dot(a.tangent(True), b.tangent(False)), -1, 1)))
            if turn < _TANGENT_RAD:
                continue
            lines = a.kind == 0 and b.kind == 0
            if blend_radius_m > 0 and lines:
                l1, arc, l2 = _blend(a, b, blend_radius_m, f"segments[{i}]", names, i)
                chains[i - 1][-1] = l1
                chains[i] = [arc, l2] + chains[i][1:]
                blended[i] = True
                continue
            head = (f"{names.corners[i]}: the path turns by {math.degrees(turn):.6g} deg "
                    f"{_between(names, i)}; under timing = \"whole\" the velocity must be "
                    f"continuous: ")
            stop = "or give timing = \"per_segment\" (a stop there)"
            if lines:
                raise ValueError(head + f"give blend_radius_m > 0 (an arc tangent to both "
                                        f"lines) {stop}")
            # A blend rounds only two lines: saying "give blend_radius_m" here sent users who
            # had given it in circles.
            given = f" (given: {blend_radius_m:g} m)" if blend_radius_m > 0 else ""
            raise ValueError(head + f"blend_radius_m{given} rounds only a corner between two "
                                    f"lines, so the arc must meet the other piece tangentially "
                                    f"(move {names.arc_shape}) {stop}")
    flat = [pc for ch in chains for pc in ch]
    lengths = np.array([pc.length for pc in flat])
    l0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    total = float(np.sum(lengths))
    seg_end, acc = [], 0.0
    for i, ch in enumerate(chains):
        acc += sum(pc.length for pc in ch)
        # A blend at the start of the next chain: its middle is this segment's key point.
        half = 0.5 * chains[i + 1][0].length if i + 1 < len(chains) and blended[i + 1] else 0.0
        seg_end.append(acc + half)
    # ---- orientation keys (slerp by arc length between the segments' end poses)
    bounds = np.array([0.0] + seg_end)
    ori_R0, ori_phi = [], []
    for i in range(len(segments)):
        Ra, Rb = keys[i], keys[i + 1]
        ori_R0.append(Ra)
        ori_phi.append(np.asarray(geometry.so3_log(jnp.asarray(Ra.T @ Rb))))
    ori_l0 = bounds[:-1]
    ori_len = np.maximum(np.diff(bounds), 1e-300)
    # ---- timing
    if timing == "whole":
        if duration_s is None or durations_s is not None:
            raise ValueError("duration_s: timing = whole takes duration_s (the whole path's "
                             "time), not durations_s")
        Ts = [float(duration_s)]
        dw = []
        move_l0, move_len = [0.0], [total]
    else:
        if durations_s is None or duration_s is not None:
            raise ValueError("durations_s: timing = per_segment takes durations_s (one per "
                             "segment), not duration_s")
        Ts = [float(x) for x in np.atleast_1d(np.asarray(durations_s, dtype=np.float64))]
        if len(Ts) != len(segments):
            raise ValueError(f"durations_s: one per segment ({len(segments)}), got {len(Ts)}")
        dw = np.broadcast_to(np.asarray(dwell_s, dtype=np.float64), (len(segments) - 1,)) \
            if np.ndim(dwell_s) == 0 else np.asarray(dwell_s, dtype=np.float64)
        if dw.shape != (len(segments) - 1,):
            raise ValueError(f"dwell_s: a number or one per via point ({len(segments) - 1}), got "
                             f"{dw.shape[0]}")
        if not np.all(np.isfinite(dw)) or np.any(dw < 0):
            raise ValueError(f"dwell_s: must be finite and >= 0, got {dw.tolist()}")
        dw = [float(x) for x in dw]
        move_l0 = [float(b) for b in bounds[:-1]]
        move_len = [float(x) for x in np.diff(bounds)]
    for i, T in enumerate(Ts):
        if not (math.isfinite(T) and T > 0):
            what = "duration_s" if timing == "whole" else f"durations_s[{i}]"
            raise ValueError(f"{what}: must be finite and > 0, got {T!r}")
    ta = min(Ts) / 4.0 if accel_time_s is None else float(accel_time_s)
    if time_law == "trapezoid":
        for i, T in enumerate(Ts):
            if not 0 < ta <= 0.5 * T:
                what = "duration_s" if timing == "whole" else f"durations_s[{i}]"
                raise ValueError(f"accel_time_s: must be in (0, {what} / 2 = {0.5 * T:g}] s, "
                                 f"got {ta:g} s")
    t0 = np.concatenate([[0.0], np.cumsum(np.array(Ts[:-1]) + np.array(dw))]) \
        if len(Ts) > 1 else np.zeros(1)
    duration = float(t0[-1] + Ts[-1])
    ratio = duration / dt_s
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ValueError(f"dt_s: the control cycle {dt_s:g} s must divide the task's duration "
                         f"{duration:g} s (durations and dwells) into a whole number of cycles")
    q0 = np.asarray(q0, dtype=np.float64)
    if q0.ndim != 1 or not np.all(np.isfinite(q0)):
        raise ValueError(f"q0: must be a finite 1-D array of joint variables, got {q0.tolist()}")
    task = PathTask(
        q0=jnp.asarray(q0),
        seg_kind=jnp.asarray([float(pc.kind) for pc in flat]),
        seg_start=jnp.asarray(np.stack([pc.start for pc in flat])),
        seg_direction=jnp.asarray(np.stack([pc.direction for pc in flat])),
        seg_centre=jnp.asarray(np.stack([pc.centre for pc in flat])),
        seg_u=jnp.asarray(np.stack([pc.u for pc in flat])),
        seg_v=jnp.asarray(np.stack([pc.v for pc in flat])),
        seg_radius=jnp.asarray([pc.radius for pc in flat]),
        seg_l0=jnp.asarray(l0), seg_length=jnp.asarray(lengths),
        ori_l0=jnp.asarray(ori_l0), ori_length=jnp.asarray(ori_len),
        ori_R0=jnp.asarray(np.stack(ori_R0)), ori_phi=jnp.asarray(np.stack(ori_phi)),
        move_t0=jnp.asarray(t0), move_T=jnp.asarray(Ts), move_ta=jnp.asarray([ta] * len(Ts)),
        move_l0=jnp.asarray(move_l0), move_length=jnp.asarray(move_len),
        tracking_tolerance_m=float(tracking_tolerance_m), duration_s=duration, dt_s=float(dt_s),
        time_law=time_law, orientation_convention=orientation_convention, spec=spec)
    # The piece each segment's pieces map back to, for the limits' messages.
    owner = np.concatenate([[i] * len(ch) for i, ch in enumerate(chains)])
    check_limits(task, max_speed_m_per_s, max_accel_m_per_s2, owner)
    return task


def check_limits(task: PathTask, max_speed_m_per_s=None, max_accel_m_per_s2=None,
                 owner=None) -> None:
    """Raise ``ValueError`` naming the first segment whose path speed or acceleration (m/s,
    m/s^2, the norm of the linear part) exceeds a limit, on a grid 16 times finer than the
    cycle (every cycle boundary included)."""
    if max_speed_m_per_s is None and max_accel_m_per_s2 is None:
        return
    if is_traced(task):
        return
    t = np.arange(task.cycles * 16 + 1) * (task.dt_s / 16.0)
    _, _, vel, acc, piece = evaluate_at(task, jnp.asarray(t))
    piece = np.asarray(piece)
    seg = piece if owner is None else np.asarray(owner)[piece]
    for name, lim, x, unit in (("max_speed_m_per_s", max_speed_m_per_s, vel, "m/s"),
                               ("max_accel_m_per_s2", max_accel_m_per_s2, acc, "m/s^2")):
        if lim is None:
            continue
        if not (isinstance(lim, (int, float)) and lim > 0):
            raise ValueError(f"{name}: must be > 0, got {lim!r}")
        mag = np.linalg.norm(np.asarray(x)[:, :3], axis=1)
        bad = np.nonzero(mag > lim * (1 + 1e-12))[0]
        if bad.size:
            j = int(bad[0])
            worst = float(np.max(mag[seg == seg[j]]))
            raise ValueError(
                f"{name}: segments[{int(seg[j])}] reaches {worst:.6g} {unit} (at t = "
                f"{t[j]:.6g} s), over the limit {lim:g} {unit}; slow it down (a longer "
                f"duration) or raise the limit")


__all__ = ["TIME_LAWS", "TIMINGS", "Line", "ArcThrough", "ArcAbout", "PathTask",
           "build_path_task", "check_limits", "trapezoid", "quintic", "law_function"]
