"""Bounds that hold for every configuration of an arm: how far its end point can move at all,
and how far it can move per radian of each joint. They turn a nonsense threshold into an early
answer: a threshold beyond the largest error the arm can make is never reached, and a failure
probability whose upper bound underflows float64 is 0 to double precision (`rare_events`).

Why they hold (revolute joints; a prismatic joint adds its travel to its translation and moves
the tool point by its own error, a lever of 1; `arm.robot`): the tool point is the base frame's origin
carried through one rigid translation per link (DH: ``sqrt(a_i^2 + d_i^2)``, the length of
``a_i x + d_i z`` or ``a_i x + Rx(alpha) d_i z``, orthogonal parts; a chain: its placements'
``origin_xyz``) and the tool's; rotations keep lengths, so every end point lies within
``rho = sum of those lengths`` of the base point, and two end points are at most ``2 rho``
apart (`max_possible_error_m`). Turning joint j alone by ``e_j`` moves the tool point along a
circle about joint j's axis of radius at most the distance from a point of that axis to the
tool point, ``R_j`` = the lengths from that joint on (`lever_arms_m`), so the chord is at most
``R_j |e_j|``; changing the joints one after another,
``|p(q + e) - p(q)| <= sum_j R_j |e_j|``, and the linearised ``|J_v e|`` obeys the same bound
(column j of J_v is ``k_j x (p - o_j)``, of length at most ``R_j``).
"""

from __future__ import annotations

import math

import numpy as np

from ..arm.robot import Arm, Chain, DHRobot


def _translations(robot: Arm) -> np.ndarray:
    """Lengths (n,) m of the per-joint rigid translations, in the order of the joints, a
    prismatic joint's travel added (it slides its frame by at most max(|q_min|, |q_max|): the
    triangle inequality keeps the bound)."""
    if isinstance(robot, DHRobot):
        a = np.asarray(robot.a, dtype=np.float64)
        d = np.asarray(robot.d, dtype=np.float64)
        t = np.hypot(a, d)
    elif isinstance(robot, Chain):
        t = np.linalg.norm(np.asarray(robot.origin_xyz, dtype=np.float64), axis=-1)
    else:
        raise ValueError(f"robot: must be a DHRobot or a Chain, got {type(robot).__name__}")
    return t + _travel(robot)


def _travel(robot: Arm) -> np.ndarray:
    """(n,) m: each prismatic joint's largest slide, 0 for a revolute joint."""
    mask = np.asarray(getattr(robot, "prismatic", (False,) * robot.n), dtype=bool)
    if not mask.any():
        return np.zeros(robot.n)
    lo = np.abs(np.asarray(robot.q_min, dtype=np.float64))
    hi = np.abs(np.asarray(robot.q_max, dtype=np.float64))
    return np.where(mask, np.maximum(lo, hi), 0.0)


def _tool_length(robot: Arm) -> float:
    tool = np.eye(4) if robot.tool is None else np.asarray(robot.tool, dtype=np.float64)
    return float(np.linalg.norm(tool[:3, 3]))


def lever_arms_m(robot: Arm) -> np.ndarray:
    """An upper bound (n,) m on the distance from joint j's axis to the tool point, in every
    configuration: the translations from joint j on plus the tool's (module docstring). For a
    chain joint j's axis passes through its placement's end, so its own placement is left out;
    for a DH row it is kept (a modified row's ``a`` precedes the axis; keeping it only makes the
    bound larger)."""
    t = _translations(robot)
    if t.ndim != 1:
        raise ValueError("robot: one arm, not a batch")
    suffix = np.cumsum(t[::-1])[::-1]  # sum_{i >= j}
    if isinstance(robot, Chain):
        suffix = suffix - t  # sum_{i > j}
    lever = suffix + _tool_length(robot)
    # A prismatic joint's error moves the tool point by itself (1 m per m), not about an axis.
    mask = np.asarray(getattr(robot, "prismatic", (False,) * robot.n), dtype=bool)
    return np.where(mask, 1.0, lever)


def max_possible_error_m(robot: Arm) -> float:
    """The largest distance, m, between the arm's end points in any two configurations, or an
    upper bound on it: ``2 (sum of the link translations + the tool's offset)``, the diameter of
    the ball about the base point that holds every end point (module docstring). A position
    error (exact kinematics) is never larger, so a threshold beyond it is never reached; a
    configuration layer can refuse thresholds many times beyond it."""
    if not isinstance(robot, Arm):
        raise ValueError(f"robot: must be an arm (DHRobot or Chain), got {type(robot).__name__}")
    t = _translations(robot)
    if t.ndim != 1:
        raise ValueError("robot: one arm, not a batch")
    return 2.0 * (float(np.sum(t)) + _tool_length(robot))


def log_failure_bound(robot: Arm, effective_std, threshold_m: float, *,
                      linearised: bool) -> float:
    """Natural log of an upper bound on ``P(max_k |err_k| >= threshold_m)``; -inf when the
    failure is impossible (exact kinematics and a threshold beyond `max_possible_error_m`).

    effective_std (cycles, n) rad: the std of each cycle's joint error ``e_k`` (the random
    walk's accumulated one; `rare_events.effective_std`). Per cycle, with ``w_k = |R c_k|``
    (R the `lever_arms_m`): ``|err_k| <= sum_j R_j c_kj |z_j| <= w_k |z|`` (Cauchy-Schwarz),
    so ``P(|err_k| >= l) <= P(chi^2_n >= (l / w_k)^2)``, bounded by Chernoff's
    ``(x / n)^(n / 2) exp(-(x - n) / 2)`` for ``x > n``; the union over cycles bounds the path
    whatever the cycles' dependence. Loose (the lever arms and Cauchy-Schwarz), so it decides
    only that a probability is negligible, never its size. float64 numpy, no compilation.
    """
    c = np.asarray(effective_std, dtype=np.float64)
    l = float(threshold_m)
    if not linearised and l > max_possible_error_m(robot):
        return -math.inf
    n = c.shape[-1]
    w = np.sqrt(np.sum((c * lever_arms_m(robot)[None, :]) ** 2, axis=-1))  # (cycles,)
    with np.errstate(divide="ignore", over="ignore"):
        x = np.where(w > 0, (l / np.where(w > 0, w, 1.0)) ** 2, np.inf)
        r = x / n
        log_p = np.where(r > 1.0, -0.5 * n * (r - 1.0 - np.log(r)), 0.0)
    log_p = np.where(np.isinf(x), -np.inf, log_p)
    top = float(np.max(log_p))
    if top == -math.inf:
        return -math.inf
    total = top + math.log(float(np.sum(np.exp(log_p - top))))
    return min(total, 0.0)


def beta_lower_bound(robot: Arm, effective_std, threshold_m: float) -> float:
    """A lower bound on the reliability index: a failing draw has ``|zhat_k| >= l / w_k`` in
    some cycle (`log_failure_bound`), so ``beta >= l / max_k w_k`` (inf when every std is 0)."""
    c = np.asarray(effective_std, dtype=np.float64)
    w = np.sqrt(np.sum((c * lever_arms_m(robot)[None, :]) ** 2, axis=-1))
    top = float(np.max(w)) if w.size else 0.0
    return float(threshold_m) / top if top > 0 else math.inf


__all__ = ["lever_arms_m", "max_possible_error_m", "log_failure_bound", "beta_lower_bound"]
