"""The report's figures (paper Fig. 2-5 and the checks): each a pure function
``figure(record, fig)`` that draws an `experiment.Record` onto a matplotlib ``Figure`` of the
fixed size `FIG_SIZE_IN` at `FIG_DPI`; `FIGURES` names their files and `render_figure` turns one
into PNG bytes with the Agg canvas of that figure only (no pyplot, no global backend).
"""

from __future__ import annotations

import io
import math
from typing import Any, Callable

import numpy as np

from ..experiment import CANDIDATES, PAPER_REPORTED, Record, joint_label
from ..optimize import cycle_times
from ..reliability import max_error_density

LABELS = {"baseline": "baseline (w = 0)", "paper_procedure": "paper procedure (fit)",
          "gradient": "gradient descent"}
COLOURS = {"baseline": "black", "paper_procedure": "tab:orange", "gradient": "tab:blue"}

FIG_SIZE_IN = (8.0, 5.0)
FIG_DPI = 100  # -> 800 x 500 pixels
# A failure probability below every float is shown (and written) as below this bound.
UNDERFLOW_BOUND = 1e-300


def _style(c, lw=1.2):
    """Line style per candidate: the baseline dashed and on top, so a candidate that equals it
    shows through the gaps instead of hiding it."""
    if c == "baseline":
        return dict(color=COLOURS[c], lw=lw, ls="--", label=LABELS[c], zorder=3)
    return dict(color=COLOURS[c], lw=lw, ls="-", label=LABELS[c], zorder=2)


def fig2_objective_region(record, fig):
    """Z per cycle over the feasible interval (Fig. 2): the band min..max over the constant-w
    sweep, its per-cycle minimum in red, and the baseline's and gradient schedule's Z."""
    res = record
    t = cycle_times(res.problem.task)
    z = np.asarray(res.paper.z_grid)
    ax = fig.add_subplot()
    lo, hi = z.min(axis=0), z.max(axis=0)
    # Where the sweep's Z hardly depends on w the band is a sliver: a darker fill and its upper
    # edge drawn as a line keep it visible under the curves.
    ax.fill_between(t, lo, hi, color="0.55", alpha=0.55, lw=0, zorder=1,
                    label=f"Z over the sweep, w in [{res.interval.low:.3g}, {res.interval.high:.3g}]"
                          f" ({len(res.paper.ws)} values)")
    ax.plot(t, hi, color="0.35", lw=0.8, zorder=1, label="sweep maximum (band's upper edge)")
    ax.plot(t, _z_of(res, "baseline"), **_style("baseline", lw=1.0))
    ax.plot(t, _z_of(res, "gradient"), **_style("gradient", lw=1.0))
    ax.plot(t, lo, color="red", lw=1.4, label="per-cycle minimum over the sweep")
    ax.set_yscale("log")
    _mark_phases(ax, res.problem.task)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("Z per cycle (dimensionless, log scale)")
    ax.set_title("Fig. 2: objective Z per cycle over the feasible interval of constant w")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")


def _mark_phases(ax, task):
    """Dotted lines where the trapezoidal profile changes phase (the jumps in Z): the end of
    the acceleration at accel_time_s, the start of the deceleration at duration - accel_time.
    Only a line task (`tasks.Task`) has one such profile; other kinds get no marks."""
    from ..motion.tasks import Task

    if type(task) is not Task:
        return
    ta, td = task.accel_time_s, task.duration_s - task.accel_time_s
    marks = [(ta, f"acceleration ends ({ta:g} s)")]
    if td > ta:
        marks.append((td, f"deceleration starts ({td:g} s)"))
    else:  # no constant-velocity phase: one switch
        marks = [(ta, f"acceleration ends, deceleration starts ({ta:g} s)")]
    for x, _ in marks:
        ax.axvline(x, color="0.3", lw=0.8, ls=":", zorder=1)
    # Named on a top axis, where no legend or curve can hide the names.
    top = ax.secondary_xaxis("top")
    top.set_xticks([x for x, _ in marks], labels=[text for _, text in marks], fontsize=7,
                   color="0.25")
    top.tick_params(length=2, pad=1)


def _z_of(res, name):
    ev = res.paper.evaluation if name == "paper_procedure" else (
        res.descent.evaluation if name == "gradient" else None)
    if ev is None:
        # The baseline's Z per cycle is the sweep's row at w = 0 (the sweep always includes it).
        i = int(np.argmin(np.abs(np.asarray(res.paper.ws))))
        return np.asarray(res.paper.z_grid)[i]
    return np.asarray(ev.z)


def fig3_optimal_coefficient(record, fig):
    """w* per cycle (the sweep's argmin, Fig. 3), the six-Gaussian fit (eq. 24) and the gradient
    schedule; below, the gradient schedule on its own scale (it is usually far smaller than the
    sweep's range, and flat on the top panel's)."""
    res = record
    t = cycle_times(res.problem.task)
    ax, zoom = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    ax.plot(t, res.paper.w_star, ".", ms=3, color="red", label="w* per cycle (sweep argmin)")
    ax.plot(t, res.paper.schedule, color=COLOURS["paper_procedure"], lw=1.5,
            label=f"six-Gaussian fit (eq. 24), rmse {res.paper.fit.rmse:.3g}")
    g = np.asarray(res.candidates["gradient"].schedule)
    lines = [g] if g.ndim == 1 else [g[:, j] for j in range(g.shape[1])]
    for target in (ax, zoom):
        for j, w in enumerate(lines):
            label = LABELS["gradient"] + ("" if g.ndim == 1 else " (per joint)")
            target.plot(t, w, color=COLOURS["gradient"], lw=1.5 if g.ndim == 1 else 0.8,
                        alpha=1.0 if g.ndim == 1 else 0.3 + 0.1 * j,
                        label=label if j == 0 else None)
        target.axhline(0.0, color="black", lw=0.6)
        target.grid(alpha=0.3)
    _interval_band(ax, res.interval, res.tracking_interval,
                   [res.paper.w_star, res.paper.schedule, g])
    ax.set_ylabel(f"w per cycle (h in {res.problem.settings.h_unit})", fontsize=9)
    ax.set_title("Fig. 3: optimal coefficient per cycle within the feasible interval")
    ax.legend(loc="best", fontsize=7)
    zoom.set_xlabel("time t (s)")
    # The lower panel: the gradient-descent schedule on its own scale, in the top panel's unit.
    zoom.set_ylabel(f"gradient w (h in {res.problem.settings.h_unit})", fontsize=8)
    zoom.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))


def _interval_band(ax, interval, tracking, data):
    """The feasible interval of constant w (every constraint) as a band; the tracking-only
    interval's edges as dashed lines. The y range covers the data and the band, not a
    tracking-only edge far beyond them (the legend gives its values)."""
    ax.axhspan(interval.low, interval.high, color="tab:green", alpha=0.12, lw=0, zorder=0,
               label=f"feasible constant w, every constraint [{interval.low:.3g}, "
                     f"{interval.high:.3g}]")
    values = np.concatenate([np.ravel(np.asarray(d, dtype=float)) for d in data]
                            + [[interval.low, interval.high]])
    values = values[np.isfinite(values)]
    lo, hi = float(values.min()), float(values.max())
    pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi), 1e-12)
    lo, hi = lo - pad, hi + pad
    edges = [e for e in (tracking.low, tracking.high) if lo <= e <= hi]
    label = f"tracking only [{tracking.low:.3g}, {tracking.high:.3g}]"
    if len(edges) < 2:
        label += " (beyond the axis)" if not edges else " (one edge beyond the axis)"
    for i, e in enumerate(edges):
        ax.axhline(e, color="tab:green", lw=0.8, ls="--", label=label if i == 0 else None)
    if not edges:  # still in the legend
        ax.plot([], [], color="tab:green", lw=0.8, ls="--", label=label)
    ax.set_ylim(lo, hi)


def shown_joint(record) -> int:
    """The joint Fig. 4 shows (0-based): the paper's joint 2 on the paper arm; on any other arm
    the joint whose error std varies most along the w = 0 path (where the schedule acts)."""
    robot = record.config.robot
    if robot.name.startswith("paper_arm"):
        return 1
    std = np.asarray(record.candidates["baseline"].joint_std)
    return int(np.argmax(std.max(axis=0) - std.min(axis=0)))


def _joint_scales(robot):
    """Per joint, the factor and unit a figure shows its variable in: degrees for a revolute
    joint, millimetres for a prismatic one (its SI value is metres)."""
    return ([1e3 if p else 180 / math.pi for p in robot.prismatic],
            ["mm" if p else "deg" for p in robot.prismatic])


def fig4_joint2(record, fig):
    """One joint's variable and its error std, in degrees (mm for a prismatic joint), for each
    candidate (Fig. 4 a, b): the paper's joint 2 on the paper arm, else `shown_joint`."""
    res = record
    j = shown_joint(record)
    name = joint_label(record.config.robot, j)
    scales, units = _joint_scales(record.config.robot)
    scale, unit = scales[j], units[j]
    ax1, ax2 = fig.subplots(1, 2)
    for c, cand in res.candidates.items():
        t = np.asarray(cand.path.t)
        kw = _style(c)
        ax1.plot(t, np.asarray(cand.path.q)[:, j] * scale, **kw)
        ax2.plot(t, np.asarray(cand.joint_std)[:, j] * scale, **kw)
    if res.optimum is not None:
        q = np.asarray(res.optimum.result.q)
        t = np.asarray(res.candidates["baseline"].path.t)
        kw = dict(color="tab:green", lw=1.4, label="tracking optimum (DP)", zorder=1)
        ax1.plot(t, q[:, j] * scale, **kw)
        ax2.plot(t, np.asarray(res.optimum.joint_std)[:, j] * scale, **kw)
    ax1.set_xlabel("time t (s)")
    short = f"q{j + 1}" if name == f"joint {j + 1}" else name
    ax1.set_ylabel(f"{name} variable {short} ({unit})" if short != name else f"{name} ({unit})")
    ax1.set_title(f"(a) {name} {'position' if unit == 'mm' else 'angle'}")
    ax2.set_xlabel("time t (s)")
    ax2.set_ylabel(f"{name} error std ({unit}{'' if unit == 'mm' else ', eq. 23'})")
    ax2.set_title(f"(b) {name} error std")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"Fig. 4: {name} before and after optimisation")


def fig5_reliability(record, fig):
    """Density of the path's maximum position error (left) and reliability against threshold
    with Clopper-Pearson bands (right), per candidate (Fig. 5)."""
    cur, matched = record.curve, record.matched
    rel = record.config.reliability
    ax1, ax2 = fig.subplots(1, 2)
    xmin, xmax = math.inf, -math.inf
    for i, c in enumerate(CANDIDATES):
        m = np.asarray(record.monte_carlo[c].max_error)
        x, d = max_error_density(m)
        xmin, xmax = min(xmin, x[0] * 1e3), max(xmax, x[-1] * 1e3)
        ax1.plot(x * 1e3, d * 1e-3, **_style(c))
        ax2.fill_between(cur.thresholds * 1e3, cur.ci_low[i], cur.ci_high[i], color=COLOURS[c],
                         alpha=0.15, lw=0)
        ax2.plot(cur.thresholds * 1e3, cur.reliability[i], **_style(c))
    # Both panels span the runs' maxima: the threshold (merged into the curve's grid for
    # reliability.csv) can lie far beyond them and would squash the rise into a sliver.
    shown = xmin <= rel.threshold_m * 1e3 <= xmax
    for ax in (ax1, ax2):
        ax.set_xlim(xmin, xmax)
        ax.axvline(matched.threshold_m * 1e3, color="tab:green", lw=1.0, ls=":",
                   label=f"matched threshold {matched.threshold_m * 1e3:.3g} mm")
        if shown:
            ax.axvline(rel.threshold_m * 1e3, color="tab:red", lw=1.0, ls=":",
                       label=f"threshold {rel.threshold_m * 1e3:.3g} mm")
        ax.set_xlabel("maximum position error over the path (mm)")
        ax.grid(alpha=0.3)
    ax2.axhline(rel.matched_reliability, color="tab:green", lw=0.6, alpha=0.6)
    ax2.text(0.98, rel.matched_reliability, _matched_label(rel.matched_reliability),
             transform=ax2.get_yaxis_transform(), ha="right", va="bottom", fontsize=7,
             color="tab:green")
    ax1.set_ylabel("probability density (1/mm)")
    ax1.set_title("(a) density of the path's maximum error")
    ax2.set_ylabel("reliability P(max error < threshold)")
    ax2.set_title(f"(b) reliability, {int(100 * rel.confidence)}% CI bands")
    ax2.set_ylim(-0.02, 1.02)
    ax1.legend(loc="best", fontsize=7)
    ax2.legend(loc="lower right", fontsize=7)
    runs = record.monte_carlo[CANDIDATES[0]].runs
    if not shown:
        # Off the axes: say what the reliability is there, in the empty upper left.
        short = {"baseline": "baseline", "paper_procedure": "paper", "gradient": "gradient"}
        text = "\n".join([f"at {rel.threshold_m * 1e3:g} mm (off the axes):"] + [
            f"  {short[c]} {float(record.monte_carlo[c].reliability[0]):.3f}"
            for c in CANDIDATES])
        # Opaque and above the grid and curves: nothing shows through the text.
        ax2.text(0.03, 0.97, text, transform=ax2.transAxes, va="top", ha="left", fontsize=7,
                 zorder=10, bbox=dict(facecolor="white", alpha=1.0, edgecolor="0.8", lw=0.5))
    fig.suptitle(f"Fig. 5: motion reliability, {runs} runs, {rel.sampling} errors")


def _matched_label(r: float) -> str:
    """The label of the horizontal line at the matched reliability."""
    if math.isclose(r, PAPER_REPORTED["before"]):
        return f"paper's before, {100 * r:.2f} %"
    return f"matched reliability, {100 * r:.4g} %"


def tracking_error_figure(record, fig):
    """Tracking error |p - p_desired| per candidate against the tolerance (h1, eq. 7)."""
    res = record
    tol = res.problem.task.tracking_tolerance_m
    ax = fig.add_subplot()
    floor = None
    for c, cand in res.candidates.items():
        path = cand.path
        t = np.asarray(path.t)[1:]
        e = np.asarray(path.tracking_error)[1:] * 1e3
        pos = e[e > 0]
        if pos.size:
            floor = pos.min() if floor is None else min(floor, pos.min())
        ax.plot(t, np.where(e > 0, e, np.nan), **_style(c))
    ax.axhline(tol * 1e3, color="red", lw=1.0, ls=":", label=f"tolerance {tol * 1e3:g} mm")
    ax.set_yscale("log")
    if floor is not None:
        ax.set_ylim(bottom=max(floor * 0.5, 1e-12))
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("tracking error |p - p_desired| (mm, log scale)")
    ax.set_title(f"Tracking error per candidate ({res.problem.settings.mode}-loop), tolerance "
                 f"{tol * 1e3:g} mm")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")


def path_3d_figure(record, fig):
    """The desired end-effector path in 3-D (any task kind) beside the tracked ones: the
    baseline's and the gradient schedule's positions, the start and the end marked; the
    tracking error (mm) is far below the path's scale, so it is given in the legend."""
    res = record
    paths = {c: cand.path for c, cand in record.candidates.items()}
    desired = np.asarray(next(iter(paths.values())).desired.position)
    ax = fig.add_subplot(projection="3d")
    ax.plot(*desired.T, color="0.5", lw=3.0, alpha=0.5, label="desired path")
    for c in ("baseline", "gradient"):
        p = np.asarray(paths[c].position)
        err = float(np.max(np.asarray(paths[c].tracking_error))) * 1e3
        ax.plot(*p.T, **{**_style(c, lw=1.0),
                         "label": f"{LABELS[c]}: tracked, max error {err:.3g} mm"})
    v = np.linalg.norm(np.asarray(next(iter(paths.values())).desired.velocity), axis=1)
    stops = np.unique(np.round(desired[1:-1][v[1:-1] == 0.0], 9), axis=0)
    if len(stops):
        ax.scatter(*stops.T, color="tab:purple", s=24, marker="s", label="stops (at rest)")
    ax.scatter(*desired[0], color="green", s=30, label="start")
    ax.scatter(*desired[-1], color="red", s=30, label="end")
    span = np.ptp(desired, axis=0).max() or 1.0
    mid = 0.5 * (desired.min(axis=0) + desired.max(axis=0))
    for set_lim, m in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid):
        set_lim(m - 0.55 * span, m + 0.55 * span)  # equal scale on the three axes
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    kind = res.problem.task.to_dict().get("kind", "line")
    ax.set_title(f"Desired and tracked end-effector path ({kind} task, "
                 f"{res.problem.settings.mode}-loop)")
    ax.legend(loc="upper left", fontsize=7)


_MARGIN_UNITS = {"angle": ("deg", 180 / math.pi), "velocity": ("deg/s", 180 / math.pi),
                 "torque": ("N m", 1.0), "tracking": ("mm", 1e3)}


def constraint_margins_figure(record, fig):
    """Per constraint (eq. 4-7), the smallest margin over joints at each cycle, per candidate;
    below 0 is a violation."""
    res = record
    robot = record.config.robot
    axes = fig.subplots(2, 2).ravel()
    for ax, name in zip(axes, _MARGIN_UNITS):
        unit, scale = _MARGIN_UNITS[name]
        per_joint = None
        if robot.has_prismatic and name in ("angle", "velocity"):
            # A prismatic joint's margin is metres: shown in mm (mm/s) before the min over
            # joints, so that each joint's sign and size read in its own unit.
            per_joint = np.where(np.asarray(robot.prismatic), 1e3, scale)
            unit, scale = f"{unit}; mm{unit[3:]} prismatic", 1.0
        finite_any = False
        for c, cand in res.candidates.items():
            m, path = np.asarray(cand.margins[name]), cand.path
            if per_joint is not None:
                m = m * per_joint[None, :]
            m = m if m.ndim == 1 else m.min(axis=1)
            t = np.asarray(path.t)[-m.size:]
            if np.all(np.isinf(m)):
                continue
            finite_any = True
            ax.plot(t, m * scale, **_style(c, lw=1.0))
        if not finite_any:
            ax.text(0.5, 0.5, "no limit set", ha="center", va="center", transform=ax.transAxes)
        ax.axhline(0.0, color="red", lw=0.8, ls=":")
        over = "" if name == "tracking" else " (min over joints)"
        ax.set_title(f"{name} margin{over}", fontsize=9)
        ax.set_xlabel("time t (s)", fontsize=8)
        ax.set_ylabel(f"margin ({unit})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=7)
    fig.suptitle("Constraint margins (eq. 4-7); below the red line is a violation")


def fig_beyond_reliability(record, fig):
    """Reliability against threshold for every optimiser on common draws, the two stages
    beyond the paper beside the paper procedure and the Z optimisation; right, the free path's
    joints. The threshold axis starts where the first curve leaves 0; each panel's legend sits
    below it, off the curves."""
    left, right = fig.subfigures(1, 2, width_ratios=[3, 2])
    ax, axq = left.subplots(), right.subplots()
    cur = record.beyond_curve
    grid = cur.thresholds
    lo_m, hi_m = float(grid[0]), float(grid[-1])
    extra = {"reliability_objective": ("reliability objective (fixed path)", "tab:green"),
             "point_to_point": ("point to point (free path)", "tab:purple")}
    for i, name in enumerate(cur.names):
        r, lo, hi = cur.reliability[i], cur.ci_low[i], cur.ci_high[i]
        if name in extra:
            label, colour = extra[name]
            ax.plot(grid * 1e3, r, color=colour, lw=1.5, label=label)
            ax.fill_between(grid * 1e3, lo, hi, color=colour, alpha=0.15, lw=0)
        else:
            ax.plot(grid * 1e3, r, **_style(name))
    mt = record.matched.threshold_m
    ax.axvline(mt * 1e3, color="gray", ls=":", lw=1.0, label=f"matched threshold {mt * 1e3:.3g} mm")
    target = record.config.reliability.matched_reliability
    ax.axhline(target, color="gray", lw=0.6)
    ax.text(0.98, target, _matched_label(target), transform=ax.get_yaxis_transform(),
            ha="right", va="bottom", fontsize=7, color="0.3")
    ax.set_xlim(lo_m * 1e3, hi_m * 1e3)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("position threshold l (mm)")
    ax.set_ylabel("path reliability P(max error < l)")
    ax.set_title(f"Beyond the paper: reliability on common draws, "
                 f"{int(100 * record.config.reliability.confidence)}% CI bands", fontsize=10)
    left.legend(loc="outside lower center", ncol=2, fontsize=7, handlelength=1.8,
                columnspacing=1.0)
    ax.grid(alpha=0.3)
    res = record
    t = np.arange(res.problem.task.cycles + 1) * res.problem.task.dt_s
    scales = np.asarray(_joint_scales(res.config.robot)[0])
    qb = np.asarray(res.candidates["baseline"].path.q) * scales
    qp = np.asarray(record.point_to_point.result.q) * scales
    for j in range(qb.shape[1]):
        colour = f"C{j}"
        axq.plot(t, qb[:, j], color=colour, lw=0.8, ls="--")
        axq.plot(t, qp[:, j], color=colour, lw=1.3, label=joint_label(res.config.robot, j))
    axq.set_xlabel("time t (s)")
    axq.set_ylabel("joint variable (deg; mm prismatic)" if res.config.robot.has_prismatic
                   else "joint angle (deg)")
    axq.set_title("joints: free path (solid)\nvs tracking path (dashed)", fontsize=9)
    right.legend(loc="outside lower center", ncol=4, fontsize=7, handlelength=1.2,
                 columnspacing=0.8, handletextpad=0.4)
    axq.grid(alpha=0.3)


def _share_pct(x: float) -> str:
    p = 100 * float(x)
    return f"{p:.1f} %" if p >= 0.95 else (f"{p:.2g} %" if p >= 0.01 else "< 0.01 %")


def fig_explanations(record, fig):
    """Which joint drives the error (variance split along the baseline path: stacked, and
    each joint's share on a log scale so that the small ones show) and which to calibrate
    first (d reliability / d log std per joint at the matched threshold). The legend, below,
    gives each joint's share of the whole path's error variance."""
    from matplotlib.patches import Patch

    c, g = record.explain.contributions, record.explain.sensitivity
    res = record
    t = cycle_times(res.problem.task)
    share, mean = np.asarray(c.share), np.asarray(c.mean_share)
    n = share.shape[1]
    colours = [f"C{j}" for j in range(n)]
    gs = fig.add_gridspec(2, 2, width_ratios=[3, 2], height_ratios=[3, 2])
    ax = fig.add_subplot(gs[0, 0])
    axl = fig.add_subplot(gs[1, 0], sharex=ax)
    axb = fig.add_subplot(gs[:, 1])
    ax.stackplot(t, share.T, colors=colours, alpha=0.85)
    ax.set_ylabel("share (stacked)", fontsize=9)
    ax.set_ylim(0, 1)
    ax.tick_params(labelbottom=False)
    ax.set_title("Per-joint share of the linearised error variance (baseline)", fontsize=9)
    floor = 1e-4  # 0.01 %: a share below it is listed in the legend as "< 0.01 %"
    for j in range(n):
        axl.plot(t, np.where(share[:, j] > 0, share[:, j], np.nan), color=colours[j], lw=1.2)
    axl.set_yscale("log")
    axl.set_ylim(floor, 1.5)
    axl.set_ylabel("share (log)", fontsize=9)
    axl.set_xlabel("time t (s)")
    axl.grid(alpha=0.3, which="major")
    joints = np.arange(1, n + 1)
    bars = axb.bar(joints, -np.asarray(g.d_log_std), color=colours)
    axb.bar_label(bars, fmt="%.2g", fontsize=6, padding=1)
    axb.set_xticks(joints)
    axb.set_xlabel("joint")
    axb.set_ylabel("gain in R per unit reduction of log std", fontsize=9)
    axb.set_title(f"Calibrate first: -dR/d log std\n({g.estimate} estimate, matched threshold)",
                  fontsize=9)
    axb.grid(alpha=0.3, axis="y")
    handles = [Patch(color=colours[j], alpha=0.85,
                     label=f"{joint_label(res.config.robot, j)} ({_share_pct(mean[j])})")
               for j in range(n)]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(n, 4), fontsize=7,
               title="share of the path's error variance", title_fontsize=7)


def fig_failure_probability(record, fig):
    """Failure probability against threshold per schedule (rare-event estimates, log scale),
    each estimate's interval drawn as a band and an error bar, the configured threshold marked;
    below, each schedule's P_f over the w = 0 path's at the same threshold (the curves above
    span many decades and differ by tens of percent), with the interval of the ratio from the
    schedule's own interval. An estimate that underflows (P_f = 0) is drawn at its bound, as an
    open marker, and left out of the ratio."""
    fc = record.failure_curve
    thr = record.config.reliability.threshold_m
    x = fc.thresholds * 1e3
    p, lo, hi = fc.column("p_f"), fc.column("ci_low"), fc.column("ci_high")
    ax, axr = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    colours = {**COLOURS, "tracking_optimum": "tab:green"}
    labels = {**LABELS, "tracking_optimum": "tracking optimum (DP)"}
    floor = np.finfo(np.float64).tiny
    base = p[fc.names.index("baseline")] if "baseline" in fc.names else None
    for i, name in enumerate(fc.names):
        kw = dict(color=colours.get(name, f"C{i}"), label=labels.get(name, name))
        if name == "baseline":
            kw.update(ls="--", zorder=3)
        shown = np.where(p[i] > 0, p[i], np.nan)
        top = np.where(np.isfinite(hi[i]) & (hi[i] > 0), hi[i], np.nan)
        bottom = np.where(np.isfinite(lo[i]) & (lo[i] > 0), lo[i], floor)
        ok = np.isfinite(shown) & np.isfinite(top)
        ax.plot(x, shown, marker="o", ms=3, lw=1.2, **kw)
        ax.fill_between(x, bottom, top, color=kw["color"], alpha=0.15, lw=0)
        ax.errorbar(x[ok], shown[ok], yerr=[shown[ok] - bottom[ok], top[ok] - shown[ok]],
                    fmt="none", ecolor=kw["color"], elinewidth=0.8, capsize=2)
        under = ~(p[i] > 0)
        if np.any(under):
            bound = np.where(np.isfinite(hi[i]) & (hi[i] > 0), hi[i], UNDERFLOW_BOUND)[under]
            ax.plot(x[under], bound, ls="none", marker="v", mfc="none", color=kw["color"])
        if base is not None:
            good = ok & (base > 0)
            ratio = shown[good] / base[good]
            axr.errorbar(x[good], ratio, yerr=[ratio - bottom[good] / base[good],
                                               top[good] / base[good] - ratio],
                         color=kw["color"], ls=kw.get("ls", "-"), marker="o", ms=3, lw=1.0,
                         elinewidth=0.8, capsize=2)
    for a in (ax, axr):
        a.axvline(thr * 1e3, color="tab:red", lw=1.0, ls=":",
                  label=f"threshold {thr * 1e3:.3g} mm" if a is ax else None)
        a.grid(alpha=0.3, which="major")
    ax.set_yscale("log")
    ax.set_ylim(top=min(ax.get_ylim()[1], 3.0))  # a probability: no decade above 1
    ax.set_ylabel("P_f = P(max error >= l)\n(log scale)", fontsize=9)
    ax.set_title(f"Failure probability against threshold (rare-event estimates, "
                 f"{record.config.reliability.sampling} errors, "
                 f"{int(100 * record.config.reliability.confidence)}% intervals)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    axr.set_ylabel("P_f / P_f(w = 0)", fontsize=9)
    axr.set_xlabel("position threshold l (mm)")


FIGURES: dict[str, Callable[[Record, Any], None]] = {
    "fig2_objective_region.png": fig2_objective_region,
    "fig3_optimal_coefficient.png": fig3_optimal_coefficient,
    "fig4_joint2.png": fig4_joint2,
    "fig5_reliability.png": fig5_reliability,
    "tracking_error.png": tracking_error_figure,
    "path_3d.png": path_3d_figure,
    "constraint_margins.png": constraint_margins_figure,
    "fig_failure_probability.png": fig_failure_probability,
    "fig_beyond_reliability.png": fig_beyond_reliability,
    "fig_explanations.png": fig_explanations,
}


def render_figure(record: Record, name: str) -> bytes:
    """One figure as PNG bytes, `FIG_SIZE_IN` at `FIG_DPI` (no tight bbox: the size is fixed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)  # Agg canvas on this figure only: no pyplot, no global backend
    FIGURES[name](record, fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI)
    return buf.getvalue()
