"""The report of a run: ``summary.json``, CSV tables, the figures (`app.figures`), the console
summary and ``report.md``.

Everything written is derived from an `experiment.Record` (and a few facts about the run that
the library does not know: versions, the configuration's source, the compilation cache) by pure
functions: `build_summary`, the `TABLES` and `figures.FIGURES`. `render` returns every file as
bytes; the command line writes them together (`app.files.write_run`), so a run's files appear
together or not at all.

Candidates are always, in this order, `experiment.CANDIDATES`: the w = 0 baseline, the paper's
procedure (sweep, per-cycle argmin, Gaussian fit) and gradient descent over the schedule.
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Callable, Mapping

import numpy as np

from ..accuracy import joint_errors
from ..arm import robots
from ..experiment import (CANDIDATES, INTERVAL_SEARCH_CAP, PAPER_FEASIBLE_INTERVAL,
                          PAPER_REPORTED, Record, joint_label)
from ..motion import tasks
from ..optimize import cycle_times
from .figures import FIGURES, UNDERFLOW_BOUND, render_figure
from .files import json_ready

def _value_ci(value, low, high) -> dict:
    return {"value": float(value), "ci": [float(low), float(high)]}


# --------------------------------------------------------------------------- sections


UNITS = {
    "length": "m (tracking and position errors, thresholds)",
    "angle": "rad, except keys ending _deg (degrees)",
    "time": "s",
    "w": "dimensionless per cycle: h = -w (theta - theta~) with theta in h_unit (eq. 20)",
    "Z": "dimensionless (indexes scaled by the baseline path's means, eq. 14-17)",
    "reliability": "probability in [0, 1]; ci is Clopper-Pearson at inputs.confidence",
    "error_model": "theta and std in degrees (eq. 23)",
}
# What changes for an arm with prismatic joints (written only for such an arm, so every other
# run's summary is as it was).
PRISMATIC_UNITS = {
    "angle": "rad, except keys ending _deg (degrees); a prismatic joint's variable, limits, "
             "speeds and error std in m (keys ending _m, _m_per_s), its torque a force in N "
             "and its I_r a mass in kg",
    "error_model": "theta and std in degrees (eq. 23) at revolute joints; q and std in m at "
                   "prismatic joints (const_m, coeff_per_m2, center_m)",
}


def _inputs(record: Record, meta: Mapping) -> dict:
    cfg = record.config
    r, o = cfg.reliability, cfg.optimizer
    return {
        "source": meta.get("source", "python"),
        "robot": cfg.robot.to_dict(),
        "joints": cfg.robot.n,
        "joint_names": [joint_label(cfg.robot, j) for j in range(cfg.robot.n)],
        "task": cfg.task.to_dict(),
        "error_model": cfg.error_model.to_dict(),
        "sampling": r.sampling,
        "mode": o.mode,
        "reduction": o.reduction,
        "h_unit": o.h_unit,
        "per_joint": o.per_joint,
        "n_sweep": o.n_sweep,
        "max_steps": o.max_steps,
        "runs": r.runs,
        "seed": r.seed,
        "confidence": r.confidence,
        "threshold_m": r.threshold_m,
        "matched_reliability": r.matched_reliability,
        "fresh_runs": r.fresh_runs,
        "paper_variant": o.paper_variant,
        "units": {**UNITS, **PRISMATIC_UNITS} if cfg.robot.has_prismatic else UNITS,
        "notes": list(meta.get("notes", [])),
        "versions": dict(meta.get("versions", {})),
        "compilation_cache": meta.get("compilation_cache"),
    }


def _matched_method(m) -> str:
    return (f"midpoint between order statistics {m.successes} and {m.successes + 1} (1-based) "
            f"of the baseline's {m.runs} per-run maximum errors: the baseline's empirical "
            f"reliability there is {m.successes}/{m.runs}, the count nearest "
            f"{m.target:g} x {m.runs}")


def _before_after(record: Record, stage: dict, i: int) -> dict:
    # The stage's path was measured on the main Monte Carlo's draws at [threshold, matched];
    # the baseline's figures there are the main ones (same draws, same counts).
    mc, b = stage.mc, record.monte_carlo["baseline"]
    base = (b.reliability[0], b.ci_low[0], b.ci_high[0]) if i == 0 \
        else record.at_matched["baseline"]
    return {"threshold_m": float(mc.thresholds[i]), "baseline": _value_ci(*base),
            "optimized": _value_ci(mc.reliability[i], mc.ci_low[i], mc.ci_high[i])}


def _reliability_pair(mc) -> dict:
    """A Monte Carlo result at [threshold, matched] as {"threshold", "matched"}: value and ci."""
    return {k: _value_ci(mc.reliability[i], mc.ci_low[i], mc.ci_high[i])
            for i, k in enumerate(("threshold", "matched"))}


def _reading(record: Record, name: str) -> dict:
    """One reading of the paper's procedure: its interval, and per path (the fitted w(t) and the
    raw per-cycle argmin replayed) total Z, tracking error, violations, reliability."""
    v = record.paper_readings[name]
    res = v.result
    out = {"variant": res.variant, "interval": [float(res.ws.min()), float(res.ws.max())],
           "sweep_feasible": int(np.sum(res.feasible)), "sweep_size": int(res.ws.size),
           "gaussian_rmse": res.fit.rmse}
    for kind, c, mc in (("fitted", v.fitted, v.fitted_mc), ("raw", v.raw, v.raw_mc)):
        out[kind] = {"total_Z": c.total_z,
                     "max_tracking_error_m": float(np.max(np.asarray(c.path.tracking_error))),
                     "violations": [x.as_dict() for x in c.violations],
                     "reliability": _reliability_pair(mc)}
    return out


def _optimum(record: Record) -> dict:
    """The tracking optimum: its predicted and measured reliability at the matched threshold,
    the grid convergence, the bound, and every schedule's gap to it in points (fresh runs when
    there are, else the main runs)."""
    opt, mc = record.optimum.result, record.optimum.mc
    conf = record.confirmations

    def fresh_or_main(name):
        c = conf.get(name)
        if c is not None and c.fresh is not None:
            return float(c.fresh.reliability[1])
        return None

    best = fresh_or_main("tracking_optimum")
    gaps = {}
    for name in conf:
        v = fresh_or_main(name)
        if best is not None and v is not None and name != "tracking_optimum":
            gaps[name] = 100.0 * (best - v)
    return {
        "sampling_exact": record.config.reliability.sampling == "white",
        "predicted_reliability": opt.predicted_reliability,
        "upper_bound": opt.upper_bound,
        "min_norm_predicted_reliability": opt.min_norm_reliability,
        "reliability": _reliability_pair(mc),
        "convergence": [[float(a), float(r)] for a, r in opt.convergence],
        "converged": bool(opt.converged), "feasible": bool(opt.feasible),
        "violations": {k: v for k, v in opt.violations.items()},
        "branches": len(opt.branches),
        "gap_points": gaps,
    }


def _test(t) -> dict:
    return {"only_this": t.only_a, "only_baseline": t.only_b, "both": t.both,
            "neither": t.neither, "p_value": t.p_value, "difference": t.difference}


def _confirmation(c) -> dict:
    out = {"main": _test(c.main), "verdict": c.verdict}
    if c.fresh is not None:
        out["fresh"] = {"runs": c.fresh.runs, "reliability": _reliability_pair(c.fresh),
                        "test": _test(c.fresh_test)}
    return out


def build_summary(record: Record, meta: Mapping | None = None, *,
                  report_s: float | None = None) -> dict:
    """summary.json as plain JSON data (`files.json_ready`: non-finite floats as the strings
    "nan", "inf", "-inf"). ``meta``: ``source``, ``versions``, ``compilation_cache``.
    report_s: the seconds the report took, listed with the stages' timings."""
    meta = meta or {}
    cands, iv, r = record.candidates, record.interval, record.config.reliability
    d = record.descent
    out = {
        "inputs": _inputs(record, meta),
        # False only for a run asked to measure a path that breaks a limit (--allow-infeasible).
        "feasible": bool(record.feasible),
        "infeasibility": record.infeasibility,
        "feasible_interval": [iv.low, iv.high],
        "feasible_interval_tracking_only": [record.tracking_interval.low,
                                            record.tracking_interval.high],
        "paper_feasible_interval": list(PAPER_FEASIBLE_INTERVAL),
        "feasible_interval_capped": list(record.interval_capped),
        "feasible_interval_search_cap": INTERVAL_SEARCH_CAP,
        "feasible_interval_detail": {
            "threshold_m": iv.threshold_m, "baseline_max_tracking_error_m": iv.baseline_error_m,
            "evaluations": iv.evaluations, "constraints": list(iv.constraints)},
        "total_Z": {c: cands[c].total_z for c in CANDIDATES},
        "max_tracking_error_m": {c: float(np.max(np.asarray(cands[c].path.tracking_error)))
                                 for c in CANDIDATES},
        "gaussian_fit": dict(record.paper.fit._asdict()),
        # The per-step history shows whether descent moved at all (its result is the best
        # *feasible* iterate, which may be its start).
        "gradient_descent": {
            "steps": d.steps, "converged": d.converged, "feasible": d.feasible,
            "initial_total_Z": float(d.history["total_z"][0]),
            "history_total_Z": d.history["total_z"], "history_penalty": d.history["penalty"]},
        "reliability": {"threshold_m": r.threshold_m, **{
            c: _value_ci(m.reliability[0], m.ci_low[0], m.ci_high[0])
            for c, m in record.monte_carlo.items()}},
        "max_error_range_m": [
            float(min(np.min(np.asarray(m.max_error)) for m in record.monte_carlo.values())),
            float(max(np.max(np.asarray(m.max_error)) for m in record.monte_carlo.values()))],
        "matched_threshold_m": record.matched.threshold_m,
        "matched_method": _matched_method(record.matched),
        "reliability_at_matched": {c: _value_ci(*record.at_matched[c]) for c in CANDIDATES},
        "paper_reported": dict(PAPER_REPORTED),
        # Path evaluations of the objective: the sweep's constant weights plus the fitted
        # replay; gradient descent's value-and-gradient evaluations.
        "evaluations": {"feasible_interval": iv.evaluations,
                        "paper_procedure": record.paper.evaluations, "gradient": d.evaluations},
        "constraints": {c: [v.as_dict() for v in cands[c].violations] for c in CANDIDATES},
        "paper_readings": {name: _reading(record, name) for name in record.paper_readings},
        "confirmations": {name: _confirmation(c) for name, c in record.confirmations.items()},
    }
    if record.point_to_point is not None:
        pp = record.point_to_point.result
        h = pp.history["reliability"]
        out["point_to_point"] = {
            "target_error_m": pp.target_error_m, "target_error_rad": pp.target_error_rad,
            "reliability": _before_after(record, record.point_to_point, 0),
            "reliability_at_matched": _before_after(record, record.point_to_point, 1),
            "violations": [v.as_dict() for v in pp.violations], "steps": pp.steps,
            "training_reliability": [float(h[0]), float(h.max())],
            "method": pp.method,
            "predicted_reliability": pp.predicted_reliability,
            # The bound on any free path (white errors): the best per-cycle reliability over
            # the box reachable from q0, multiplied over cycles (free_path_bound).
            "bound": None if pp.bound is None else {
                "reliability": pp.bound.reliability, "converged": bool(pp.bound.converged),
                "check_reliability": pp.bound.check_reliability,
                "predicted_gap_points": pp.predicted_gap_points,
                "assumes": pp.bound.assumes}}
    if record.reliability_objective is not None:
        ro = record.reliability_objective.result
        h = ro.history["reliability"]
        out["reliability_objective"] = {
            "reliability": _before_after(record, record.reliability_objective, 0),
            "reliability_at_matched": _before_after(record, record.reliability_objective, 1),
            "steps": ro.steps, "training_reliability": [float(h[0]), float(h.max())]}
    if record.explain is not None:
        c, g = record.explain.contributions, record.explain.sensitivity
        out["explanations"] = {
            "variance_share_by_joint": c.mean_share, "dR_dlog_std": g.d_log_std,
            "dR_da_per_m": g.d_a, "dR_dd_per_m": g.d_d, "dR_dalpha_per_rad": g.d_alpha,
            "dR_doffset_per_rad": g.d_offset, "gaussian_reliability_at_matched": g.reliability}
    if record.readings is not None:
        out["readings"] = record.readings
    if record.optimum is not None:
        out["tracking_optimum"] = _optimum(record)
    if record.failure:
        out["failure_probability"] = {
            name: {"threshold_m": f.threshold_m, "p_f": f.p_f, "ci": [f.ci_low, f.ci_high],
                   "method": f.method, "evaluations": f.evaluations,
                   f.diagnostic_name: f.diagnostic, "trustworthy": f.trustworthy,
                   "form": f.p_form, "beta": f.beta}
            for name, f in record.failure.items()}
    fc = record.failure_curve
    p, lo, hi = fc.column("p_f"), fc.column("ci_low"), fc.column("ci_high")
    out["failure_curve"] = {
        "thresholds_m": fc.thresholds, "schedules": list(fc.names),
        **{name: {"p_f": p[i], "ci": np.stack([lo[i], hi[i]], axis=1),
                  "method": [e.method for e in fc.estimates[i]]}
           for i, name in enumerate(fc.names)}}
    out["skipped"] = dict(record.skipped)
    out["timings_s"] = dict(record.timings_s)
    if report_s is not None:
        out["timings_s"]["report"] = report_s
    out["compile_s"] = {k: dict(v) for k, v in record.compile_s.items()}
    return json_ready(out)


# --------------------------------------------------------------------------- tables


def _schedule_columns(sched, name, n):
    w = np.asarray(sched, dtype=np.float64)
    if w.ndim == 1:
        return [f"w_{name}"], [w]
    return [f"w_{name}_j{j + 1}" for j in range(n)], [w[:, j] for j in range(w.shape[1])]


def schedule_table(record):
    """One row per cycle: ``t_s`` (the end of the cycle, where its Z is measured and the fit is
    evaluated), then each candidate's weight for that cycle and the sweep's per-cycle argmin
    ``w_star``. A per-joint schedule has one column per joint (``w_gradient_j1``...)."""
    res = record
    task, n = res.problem.task, res.problem.robot.n
    header, cols = ["t_s"], [cycle_times(task)]
    for c in CANDIDATES:
        h, v = _schedule_columns(res.candidates[c].schedule, c, n)
        header += h
        cols += v
    header.append("w_star")
    cols.append(np.asarray(res.paper.w_star))
    return header, np.stack(cols, axis=1).tolist()


def reliability_table(record):
    """One row per threshold (m): the curve grid with the threshold and the matched threshold
    merged in; per candidate the reliability and its interval."""
    cur = record.curve
    header = ["threshold_m"]
    for c in CANDIDATES:
        header += [f"{c}_reliability", f"{c}_ci_low", f"{c}_ci_high"]
    cols = [cur.thresholds]
    for i in range(len(CANDIDATES)):
        cols += [cur.reliability[i], cur.ci_low[i], cur.ci_high[i]]
    return header, np.stack(cols, axis=1).tolist()


def max_error_table(record):
    """One row per Monte Carlo run: its maximum position error over the path (m) for each
    candidate. Run r used the same draws for every candidate (common random numbers), so any
    threshold's reliability can be recomputed from this file."""
    mc = record.monte_carlo
    cols = [np.asarray(mc[c].max_error, dtype=np.float64) for c in CANDIDATES]
    header = ["run"] + [f"{c}_m" for c in CANDIDATES]
    rows = [[r] + [float(col[r]) for col in cols] for r in range(cols[0].size)]
    return header, rows


def readings_csv(record):
    """One row per combination of the open readings (`experiment.readings_table`)."""
    header = list(record.readings[0])
    return header, [[row[k] for k in header] for row in record.readings]


def csv_text(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([repr(float(x)) if isinstance(x, (float, np.floating)) else x for x in r])
    return buf.getvalue()


# --------------------------------------------------------------------------- the run's setting


def _plain(x):
    return json.loads(json.dumps(json_ready(x)))


def _same(a, b) -> bool:
    """Equal JSON data, numbers to 1e-12 relative (a summary's values went through JSON)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) \
            and not isinstance(a, bool) and not isinstance(b, bool):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-300)
    return a == b


def is_paper_setting(summary: Mapping) -> bool:
    """Whether the run is the paper's setting (section 5: the Table 1 arm in either DH reading,
    the section 5.2 task, eq. 23 in either reading, the 0.03 m threshold), where the paper's
    reported figures are comparable; judged from summary.json's inputs alone."""
    inp = summary["inputs"]
    robot = inp["robot"]
    paper = robots.paper_arm(robot.get("convention", "standard"))
    model = {k: v for k, v in inp["error_model"].items() if k != "reading"}
    paper_model = {k: v for k, v in _plain(joint_errors.paper_error_model().to_dict()).items()
                   if k != "reading"}
    return (_same(robot, _plain(paper.to_dict())) and _same(inp["task"],
                                                           _plain(tasks.paper_task().to_dict()))
            and _same(model, paper_model)
            and math.isclose(inp["threshold_m"], PAPER_REPORTED["threshold_m"]))


def _mm(x_m: float) -> str:
    return f"{x_m * 1e3:.4g} mm"


# The bound given for an estimate that underflows with no positive bound of its own.


def _pf_text(f: Mapping) -> str:
    """P_f as text: the estimate, or for one that underflows (0 or not finite) a bound, the
    method's upper interval end when it is positive, else `UNDERFLOW_BOUND`."""
    p, hi = f["p_f"], f["ci"][1]
    if isinstance(p, (int, float)) and p > 0 and math.isfinite(p):
        return f"{p:.3g}"
    if isinstance(hi, (int, float)) and hi > 0 and math.isfinite(hi):
        return f"< {hi:.3g}"
    return f"< {UNDERFLOW_BOUND:g}"


def _num(x, fmt=".3g") -> str:
    """A number of summary.json as text; a non-finite one (stored as "nan", "inf") as is."""
    if isinstance(x, str) or x is None:
        return "-" if x is None else x
    return format(x, fmt)


# --------------------------------------------------------------------------- console


def summary_text(summary: Mapping) -> str:
    """The table printed at the end of a run, from summary.json's data."""
    inp = summary["inputs"]
    task = inp["task"]
    opt = summary.get("tracking_optimum")
    cols = list(CANDIDATES) + (["tracking_optimum"] if opt is not None else [])
    w0 = 26
    w = 22

    def row(name, values):
        return f"{name:<{w0}}" + "".join(f"{v:>{w}}" for v in values)

    def vci(d):
        return f"{d['value']:.4f} [{d['ci'][0]:.3f}, {d['ci'][1]:.3f}]"

    def per(values: dict, fmt, missing="-"):
        return [fmt(values[c]) if c in values else missing for c in cols]

    thr = summary["reliability"]["threshold_m"]
    mt = summary["matched_threshold_m"]
    conf = summary["confirmations"]
    at_thr = {c: summary["reliability"][c] for c in CANDIDATES}
    at_mt = dict(summary["reliability_at_matched"])
    if opt is not None:
        at_thr["tracking_optimum"] = opt["reliability"]["threshold"]
        at_mt["tracking_optimum"] = opt["reliability"]["matched"]
    lo, hi = summary["feasible_interval"]
    cap = summary.get("feasible_interval_capped", [False, False])
    capped = " (1 = the search's cap, no constraint found there)" if any(cap) else ""
    paper = is_paper_setting(summary)
    lines = [
        *([f"INFEASIBLE: {summary['infeasibility']}"] if summary.get("feasible") is False
          else []),
        f"{inp['robot']['name']}, {task['cycles']} cycles of {task['dt_s']:g} s, "
        f"{inp['mode']}-loop, reduction {inp['reduction']}, {inp['runs']} runs "
        f"({inp['sampling']} errors), seed {inp['seed']}, threshold {_mm(thr)}",
        f"feasible interval of w (every constraint): [{lo:.4g}, {hi:.4g}]{capped}; tracking "
        f"only: [{summary['feasible_interval_tracking_only'][0]:.4g}, "
        f"{summary['feasible_interval_tracking_only'][1]:.4g}]"
        + (f" (paper: [{PAPER_FEASIBLE_INTERVAL[0]:g}, {PAPER_FEASIBLE_INTERVAL[1]:g}])"
           if paper else ""),
        row("", [c if c != "tracking_optimum" else "tracking optimum" for c in cols]),
        row("total Z", per(summary["total_Z"], lambda v: f"{v:.6g}")),
        row("max tracking error (mm)",
            per(summary["max_tracking_error_m"], lambda v: f"{v * 1e3:.4g}")),
        row("constraint violations",
            per(summary["constraints"], lambda v: str(len(v)))[:len(CANDIDATES)]
            + ([("none" if opt["feasible"] else "infeasible")] if opt is not None else [])),
        row(f"R at {_mm(thr)}", per(at_thr, vci)),
        row(f"R at matched {_mm(mt)}", per(at_mt, vci)),
    ]
    if "fresh" in conf["baseline"]:
        n = conf["baseline"]["fresh"]["runs"]
        fresh = {c: conf[c]["fresh"]["reliability"]["matched"] for c in cols if c in conf}
        lines.append(row(f"same, {n} fresh runs", per(fresh, vci)))
        tests = {c: f"{conf[c]['verdict']} (p {conf[c]['fresh']['test']['p_value']:.2g})"
                 for c in cols[1:] if c in conf}
        lines.append(row("vs w = 0 (McNemar)", ["-"] + per(tests, str)[1:]))
    values = {round(at_thr[c]["value"], 12) for c in CANDIDATES}
    if paper:
        closing = (f"paper reported: {PAPER_REPORTED['before']:.2%} -> "
                   f"{PAPER_REPORTED['after']:.2%} at {_mm(PAPER_REPORTED['threshold_m'])}; "
                   f"here ")
    else:
        closing = ""
    if len(values) == 1:
        closing += (f"every schedule has R = {at_thr['baseline']['value']:.3f} at {_mm(thr)}, "
                    f"so schedules are compared at the matched threshold {_mm(mt)}, where the "
                    f"w = 0 path has {100 * inp['matched_reliability']:.4g} %.")
    else:
        closing += (f"the matched threshold {_mm(mt)} is where the w = 0 path has "
                    f"{100 * inp['matched_reliability']:.4g} %.")
    lines += [
        *_beyond_lines(summary),
        *(f"skipped {k}: {v}" for k, v in summary.get("skipped", {}).items()),
        closing[:1].upper() + closing[1:],
        "timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in summary["timings_s"].items()),
        "of which tracing, lowering and compiling programs (s): " + ", ".join(
            f"{k} {sum(v.values()):.1f}" for k, v in summary.get("compile_s", {}).items()),
    ]
    return "\n".join(lines)


def _beyond_lines(summary: Mapping) -> list[str]:
    lines = []
    for key, label in (("reliability_objective", "reliability objective (fixed path)"),
                       ("point_to_point", "point to point (free path)")):
        if key in summary:
            d = summary[key]
            parts = []
            for sub in ("reliability", "reliability_at_matched"):
                b, o = d[sub]["baseline"], d[sub]["optimized"]
                parts.append(f"at {d[sub]['threshold_m'] * 1e3:.4g} mm {b['value']:.4f} -> "
                             f"{o['value']:.4f} [{o['ci'][0]:.3f}, {o['ci'][1]:.3f}]")
            lines.append(f"{label}: " + "; ".join(parts))
    return lines


# --------------------------------------------------------------------------- rendering


TABLES: dict[str, Callable[[Record], tuple]] = {
    "schedule.csv": schedule_table,
    "reliability.csv": reliability_table,
    "max_error.csv": max_error_table,
    "readings.csv": readings_csv,
}


# Files written only when the record holds the stage they show.
_NEEDS = {"fig_beyond_reliability.png": ("point_to_point", "reliability_objective"),
          "fig_explanations.png": ("explain",), "readings.csv": ("readings",)}


def _present(record: Record, names) -> list[str]:
    return [n for n in names if all(getattr(record, k) is not None for k in _NEEDS.get(n, ()))]


def figure_names(record: Record) -> list[str]:
    return _present(record, FIGURES)


def outputs(record: Record) -> list[str]:
    """The filenames `render` returns for ``record``, summary.json last."""
    return _present(record, TABLES) + figure_names(record) + ["report.md", "summary.json"]


def render(record: Record, meta: Mapping | None = None, *, on_file=None) -> dict[str, bytes]:
    """Every file of the report as ``{filename: bytes}``, summary.json last (its timings
    include the report's own). on_file: optional ``on_file(done, total, filename)``."""
    import time

    t0 = time.perf_counter()
    names = outputs(record)
    files: dict[str, bytes] = {}

    def done(name, data):
        files[name] = data
        if on_file:
            on_file(len(files), len(names), name)

    for name in _present(record, TABLES):
        done(name, csv_text(*TABLES[name](record)).encode())
    for name in figure_names(record):
        done(name, render_figure(record, name))
    summary = build_summary(record, meta, report_s=time.perf_counter() - t0)
    done("report.md", report_markdown(summary, figure_names(record)).encode())
    done("summary.json", (json.dumps(summary, indent=2, allow_nan=False) + "\n").encode())
    return files


# --------------------------------------------------------------------------- report.md


def _pct(d) -> str:
    return f"{100 * d['value']:.2f} % [{100 * d['ci'][0]:.2f}, {100 * d['ci'][1]:.2f}]"


def results_table(summary: Mapping) -> str:
    """The results table (Markdown): this run's numbers, with the paper's beside them when the
    run is the paper's setting (`is_paper_setting`), from summary.json alone, so the README's
    copy can be checked against a reference summary."""
    s = summary
    inp = s["inputs"]
    paper = is_paper_setting(s)
    mt = s["matched_threshold_m"]
    thr = s["reliability"]["threshold_m"]
    conf = s["confirmations"]
    fresh = "fresh" in conf["baseline"]
    n_fresh = conf["baseline"]["fresh"]["runs"] if fresh else 0
    lo, hi = s["feasible_interval"]
    tlo, thi = s["feasible_interval_tracking_only"]
    cap = s.get("feasible_interval_capped", [False, False])
    capped = (f"; {' and '.join(e for e, c in zip(('the low end', 'the high end'), cap) if c)} "
              f"is the search's cap |w| = {s.get('feasible_interval_search_cap', 1):g}, not a "
              f"constraint") if any(cap) else ""
    rows = [
        ("feasible interval of constant w", "[-3e-5, 3e-5]",
         f"[{lo:.4g}, {hi:.4g}] (every constraint{capped}); tracking only [{tlo:.4g}, "
         f"{thi:.4g}]"),
        ("total Z: baseline / paper procedure / gradient", "-",
         " / ".join(f"{s['total_Z'][c]:.1f}" for c in ("baseline", "paper_procedure",
                                                      "gradient"))),
        (f"reliability at {thr * 1e3:g} mm, before -> after",
         f"{100 * PAPER_REPORTED['before']:.2f} % -> {100 * PAPER_REPORTED['after']:.2f} %",
         f"{_pct(s['reliability']['baseline'])} -> {_pct(s['reliability']['gradient'])}"),
        (f"matched threshold (baseline at {100 * inp['matched_reliability']:.4g} %)", "-",
         f"{mt * 1e3:.4g} mm"),
    ]
    names = {"baseline": "baseline (w = 0)",
             "paper_procedure": f"paper procedure ({inp['paper_variant']} argmin, fitted)",
             "gradient": "gradient descent on Z (fixed path)",
             "tracking_optimum": "global optimum of white-noise tracking (DP)",
             "reliability_objective": "gradient ascent on reliability (fixed path)",
             "point_to_point": "free point-to-point path, reliability objective"}
    paper_col = {"baseline": "39.12 %", "paper_procedure": "73.77 %"}
    for name, label in names.items():
        if name not in conf:
            continue
        c = conf[name]
        main = c["main"]
        base_main = s["reliability_at_matched"]["baseline"]["value"]
        r_main = base_main + main["difference"]
        cell = f"{100 * r_main:.1f} % ({inp['runs']} runs"
        if name != "baseline":
            cell += f"; +{main['only_this']} / -{main['only_baseline']}, p = {main['p_value']:.2g}"
        cell += ")"
        if fresh:
            f = c["fresh"]
            cell += f"; {_pct(f['reliability']['matched'])} on {n_fresh} fresh runs"
            if name != "baseline":
                t = f["test"]
                cell += (f" (+{t['only_this']} / -{t['only_baseline']}, p = {t['p_value']:.2g}): "
                         f"**{c['verdict']}**")
        rows.append((f"at the matched threshold: {label}", paper_col.get(name, "-"), cell))
    bound = s.get("point_to_point", {}).get("bound")
    if bound is not None:
        pred = s["point_to_point"]["predicted_reliability"]
        rows.append(("bound on any free path (white errors), at the matched threshold", "-",
                     f"{100 * bound['reliability']:.3f} %; the free path {100 * pred:.3f} % "
                     f"predicted, {bound['predicted_gap_points']:.4f} points below"))
        if bound.get("assumes"):
            rows.append(("what the bound assumes", "-", bound["assumes"]))
    # A Markdown cell: a "|" in its text (|w|, |qd|) must not end the cell.
    rows = [tuple(x.replace("|", "\\|") for x in row) for row in rows]
    if paper:
        lines = ["| quantity | paper | mrel_jax |", "| --- | --- | --- |"]
        lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    else:
        lines = ["| quantity | this run |", "| --- | --- |"]
        lines += [f"| {a} | {c} |" for a, _, c in rows]
    return "\n".join(lines) + "\n"


def readings_of_paper_table(summary: Mapping) -> str:
    """The readings of the paper's procedure (docs/paper_reading.md §8), Markdown."""
    lines = ["| reading | interval of w | path | total Z | max tracking (mm) | violations | "
             "R at matched |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, v in summary["paper_readings"].items():
        for kind in ("fitted", "raw"):
            p = v[kind]
            viol = ", ".join(sorted({x["constraint"] for x in p["violations"]})) or "none"
            lines.append(f"| {name} | [{v['interval'][0]:.3g}, {v['interval'][1]:.3g}] | "
                         f"{'six-Gaussian fit' if kind == 'fitted' else 'raw argmin'} | "
                         f"{p['total_Z']:.1f} | {1e3 * p['max_tracking_error_m']:.3g} | {viol} | "
                         f"{_pct(p['reliability']['matched'])} |")
    return "\n".join(lines) + "\n"


METHOD_NAMES = {
    "is": "is = importance sampling around the design points",
    "quadrature": "quadrature = exact for white errors on the linearised kinematics",
    "subset": "subset = subset simulation",
    "mc": "mc = plain Monte Carlo",
    "form": "form = the first-order reliability method alone",
    "negligible": ("negligible = below the smallest normal double by the Gaussian-ball bound "
                   "(the interval's top), so no search ran"),
}


def failure_table(summary: Mapping) -> str:
    """P_f at the threshold per schedule (Markdown), with its legend: what the Monte Carlo
    reliability of 1.000 cannot say. An estimate that underflows is given as a bound."""
    thr = summary["inputs"]["threshold_m"]
    conf = summary["inputs"].get("confidence", 0.95)
    lines = [f"P_f = P(the path's largest position error >= {_mm(thr)}) = 1 - reliability at "
             f"the threshold.", "",
             f"| schedule | P_f | {100 * conf:g} % interval | method | evaluations | CoV | "
             f"trusted | FORM |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    methods = []
    for name, f in summary["failure_probability"].items():
        methods.append(f["method"])
        lines.append(f"| {name} | {_pf_text(f)} | [{_num(f['ci'][0])}, {_num(f['ci'][1])}] | "
                     f"{f['method']} | {_num(f['evaluations'])} | {_num(f.get('cov'), '.2g')} | "
                     f"{'yes' if f['trustworthy'] else 'no'} | {_num(f['form'])} |")
    legend = [METHOD_NAMES.get(m, m) for m in dict.fromkeys(methods)]
    lines += ["", "Method: " + "; ".join(legend) + ". Evaluations: single-configuration "
              "kinematics evaluations spent. CoV: the estimate's coefficient of variation (its "
              "standard error over P_f, from the method's own variance estimate). Trusted: the "
              "method's diagnostics (effective samples, CoV, weights) accept the estimate. "
              "FORM: the first-order reliability method's estimate Phi(-beta) beside it (no "
              "interval). \"< x\": the estimate is below the smallest float (it underflowed), "
              "and x bounds it (the interval's upper end, or 1e-300)."]
    return "\n".join(lines) + "\n"


def readings_table_md(summary: Mapping) -> str:
    """The readings table (Markdown); for the paper's setting nearest to the paper's
    39.12 % -> 73.77 % first, else in the order computed."""
    rows = summary["readings"]
    thr = summary["inputs"]["threshold_m"]

    def gap(row):  # distance to the paper: before at 30 mm and after at 30 mm
        return abs(row["baseline_R_threshold"] - PAPER_REPORTED["before"]) + abs(
            max(row["paper_procedure_R_threshold"], row["gradient_R_threshold"])
            - PAPER_REPORTED["after"])

    lines = [f"| DH | h in | eq. 23 as | sampling | R at {_mm(thr)}: baseline / paper proc. / "
             f"gradient | matched (mm) | R at matched: paper proc. / gradient |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in (sorted(rows, key=gap) if is_paper_setting(summary) else rows):
        lines.append(
            f"| {row['convention']} | {row['h_unit']} | {row['eq23']} | {row['sampling']} | "
            f"{row['baseline_R_threshold']:.3f} / {row['paper_procedure_R_threshold']:.3f} / "
            f"{row['gradient_R_threshold']:.3f} | {1e3 * row['matched_threshold_m']:.3g} | "
            f"{row['paper_procedure_R_matched']:.3f} / {row['gradient_R_matched']:.3f} |")
    return "\n".join(lines) + "\n"


def _run_sentence(summary: Mapping) -> str:
    """What the threshold says about the schedules, and where they are compared instead."""
    inp = summary["inputs"]
    thr, mt = inp["threshold_m"], summary["matched_threshold_m"]
    at = {c: summary["reliability"][c]["value"] for c in CANDIDATES}
    span = summary.get("max_error_range_m")
    if len({round(v, 12) for v in at.values()}) == 1:
        text = f"At the threshold {_mm(thr)} every schedule's reliability is {at['baseline']:.3f}"
        if span is not None:
            text += (f": the paths' largest errors over the {inp['runs']} runs lie between "
                     f"{_mm(span[0])} and {_mm(span[1])}, so the threshold does not separate "
                     f"the schedules")
        text += "."
    else:
        text = (f"At the threshold {_mm(thr)} the reliability is {at['baseline']:.3f} (w = 0), "
                f"{at['paper_procedure']:.3f} (paper procedure) and {at['gradient']:.3f} "
                f"(gradient descent).")
    paper = is_paper_setting(summary)
    text += (f" Schedules are compared at the *matched threshold* {_mm(mt)}, where the w = 0 "
             f"path has {100 * inp['matched_reliability']:.4g} %"
             + (" (the paper's before-reliability; docs/paper_reading.md §9.5)" if paper else "")
             + ". Every comparison is paired (the same draws for every schedule): the exact "
             "McNemar test counts the runs only one of the two keeps under the threshold; a "
             "difference the fresh-run confirmation does not support is reported as no "
             "difference.")
    return text


PAPER_READINGS_HEADING = ("## Every open reading (nearest to the paper's 39.12 % -> 73.77 % "
                          "first)")


# What each task kind is called in the report's first line.
TASK_KIND_NAMES = {"line": "move", "point_to_point": "point-to-point move",
                   "waypoints": "path through via points", "trajectory": "table of timed poses"}


def task_phrase(task: Mapping) -> str:
    """The task in words from its ``to_dict`` (any kind): its kind, its length in seconds
    (cycles x dt, which every kind has) and, where it has one, its target."""
    seconds = task["cycles"] * task["dt_s"]
    kind = TASK_KIND_NAMES.get(task.get("kind", "line"), str(task.get("kind")))
    target = task.get("target_position_m")
    to = f" to ({', '.join(f'{x:g}' for x in target)}) m" if target is not None else ""
    return f"a {seconds:g} s {kind}{to}"


def report_markdown(summary: Mapping, figures: list[str]) -> str:
    """report.md: the run in words, its tables and its figures."""
    inp = summary["inputs"]
    task = inp["task"]
    paper = is_paper_setting(summary)
    move = task_phrase(task)
    fc = summary.get("failure_curve")
    out = [
        "# mrel_jax reproduce: results",
        "",
        *([f"**INFEASIBLE**: the planned path (w = 0) breaks a limit, so no reliability below "
           f"is that of a path the arm can follow: {summary['infeasibility']}.", ""]
          if summary.get("feasible") is False else []),
        f"{inp['robot']['name']} ({inp['joints']} joints), {move} in "
        f"{task['cycles']} cycles of {task['dt_s']:g} s, {inp['mode']}-loop, reduction "
        f"{inp['reduction']}, h in {inp['h_unit']}, eq. 23 as the "
        f"{inp['error_model'].get('reading', 'std')}, {inp['sampling']} errors, {inp['runs']} "
        f"runs (seed {inp['seed']}), threshold {_mm(inp['threshold_m'])}, "
        f"{inp['fresh_runs']} fresh runs for the confirmations"
        + (" (the paper's setting: its reported figures stand beside this run's)." if paper
           else "."),
        "",
        *([f"Note: {note}." for note in inp.get("notes", [])] + [""] if inp.get("notes")
          else []),
        _run_sentence(summary),
        *([""] + [f"Skipped: {k} ({v})." for k, v in summary["skipped"].items()]
          if summary.get("skipped") else []),
        "",
        "## Results",
        "",
        results_table(summary),
        "## The paper's procedure in its readings",
        "",
        readings_of_paper_table(summary),
        *([PAPER_READINGS_HEADING if paper else "## Every open reading",
           "", ("Rows sorted by their distance to the paper's before and after reliability at "
                "30 mm; nothing is tuned to it." if paper else
                "One row per combination of the readings, at this run's threshold and each "
                "combination's own matched threshold."), "", readings_table_md(summary)]
          if "readings" in summary else []),
        *([f"## Failure probability at the threshold {_mm(inp['threshold_m'])} "
           f"(rare-event estimates)", "", failure_table(summary)]
          if "failure_probability" in summary else []),
        *([f"fig_failure_probability.png shows P_f from {_mm(fc['thresholds_m'][0])} to "
           f"{_mm(fc['thresholds_m'][-1])} for {', '.join(fc['schedules'])}, each estimate's "
           f"interval drawn, and below each schedule's P_f over the w = 0 path's.", ""] if fc is not None else []),
        "## Figures",
        "",
    ]
    out += [f"![{name}]({name})\n" for name in figures]
    return "\n".join(out)
