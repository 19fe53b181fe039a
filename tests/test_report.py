"""The report of the suite's small run (`small_experiment`): it only reads its record, names
its own threshold and reports an underflowing failure probability as a bound; its figures are
PNGs of the fixed size, not blank, and checked on their matplotlib objects (axis ranges, bands,
labels, legends off the curves); its CSV text. (The files of a real run are checked in
test_cli.py, atomic files and run directories in test_files.py; a run on another arm and
threshold in test_experiment.py.)"""

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from mrel_jax import experiment, reliability
from mrel_jax.reliability import rare_events
from mrel_jax.app import figures, files, report


def test_csv_text_round_trips_floats_exactly():
    x = 0.1 + 0.2
    text = report.csv_text(["a", "b"], [[x, 3]])
    assert text.splitlines() == ["a,b", f"{x!r},3"]
    assert float(text.splitlines()[1].split(",")[0]) == x


# ----------------------------------------------------------------------------- the report


REFERENCE = Path(__file__).resolve().parents[1] / "docs" / "results" / "summary.json"


def test_paper_setting_is_recognised_from_the_inputs(small_experiment):
    assert report.is_paper_setting(json.loads(REFERENCE.read_text()))
    assert not report.is_paper_setting(small_experiment.summary)  # a task of its own


def test_the_report_reads_the_record_and_recomputes_nothing(small_experiment, monkeypatch):
    """Joint std, margins and reliability curves come from the record: the functions that
    compute them are not called while the figures are drawn."""
    from mrel_jax.accuracy import joint_errors
    from mrel_jax.motion import planning

    def refuse(*args, **kwargs):
        raise AssertionError("the report recomputed what the record holds")

    for module, name in ((joint_errors, "joint_std_along"), (planning, "path_margins"),
                         (planning, "constraint_report"), (reliability, "reliability_curve"),
                         (reliability, "monte_carlo")):
        monkeypatch.setattr(module, name, refuse)
    for name in report.figure_names(small_experiment.record):
        assert figures.render_figure(small_experiment.record, name)[:8] == b"\x89PNG\r\n\x1a\n"


def test_beyond_figure_bands_at_the_configured_confidence(small_experiment):
    import dataclasses

    rec = small_experiment.record
    cfg = dataclasses.replace(rec.config, reliability=dataclasses.replace(
        rec.config.reliability, confidence=0.5))
    maxima = np.stack([np.asarray(rec.monte_carlo[c].max_error) for c in experiment.CANDIDATES]
                      + [np.asarray(rec.reliability_objective.mc.max_error),
                         np.asarray(rec.point_to_point.mc.max_error)])
    wide = rec.beyond_curve
    _, r, lo, hi = experiment._beyond_grid_curve(maxima, cfg.reliability.confidence)
    np.testing.assert_array_equal(r, wide.reliability)
    inside = (wide.reliability > 0) & (wide.reliability < 1)
    assert np.all(lo[inside] >= wide.ci_low[inside]) and np.all(hi[inside] <= wide.ci_high[inside])
    assert np.any(lo[inside] > wide.ci_low[inside])  # a 50 % band is narrower than the 95 % one


def _labels(fig):
    return [ax.get_ylabel() for ax in fig.axes]


def _figure(record, fn):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figures.FIG_SIZE_IN, dpi=figures.FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fn(record, fig)
    fig.canvas.draw()
    return fig


def _texts(fig) -> str:
    """Every text of a drawn figure: titles, labels, texts, legend entries."""
    return "\n".join(t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_text")))


def _png_size(data: bytes):
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_every_figure_is_a_png_of_the_fixed_size_and_not_blank(small_experiment):
    from matplotlib.image import imread

    want = tuple(round(x * figures.FIG_DPI) for x in figures.FIG_SIZE_IN)
    pngs = sorted(small_experiment.out.glob("*.png"))
    assert {p.name for p in pngs} == set(report.figure_names(small_experiment.record))
    for p in pngs:
        assert _png_size(p.read_bytes()) == want, p
        img = imread(p)[..., :3]
        ink = np.any(img < 0.9, axis=-1).mean()  # share of pixels that are not white
        colours = len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0))
        assert ink > 0.03 and colours > 50, (p, ink, colours)


def _legends(fig):
    """Every legend of a figure: its axes', its own and its subfigures'."""
    out = [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    stack = [fig]
    while stack:
        f = stack.pop()
        out += list(f.legends)
        stack += list(f.subfigs)
    return out


def _covers_no_axes(legend, fig):
    box = legend.get_window_extent()
    return not any(box.overlaps(a.get_window_extent()) for a in fig.axes)


def test_beyond_reliability_starts_where_the_first_curve_leaves_zero(small_experiment):
    rec = small_experiment.record
    fig = _figure(rec, figures.fig_beyond_reliability)
    ax, axq = fig.axes
    maxima = np.concatenate([np.asarray(rec.monte_carlo[c].max_error)
                             for c in experiment.CANDIDATES]
                            + [np.asarray(rec.reliability_objective.mc.max_error),
                               np.asarray(rec.point_to_point.mc.max_error)])
    lo, hi = ax.get_xlim()
    assert 0.0 < lo <= maxima.min() * 1e3  # not from 0, and no curve cut off on the left
    assert lo >= maxima.min() * 1e3 - 0.1 * (hi - lo)  # and not far below where it leaves 0
    assert hi >= np.quantile(maxima, 0.99) * 1e3
    legends = _legends(fig)
    assert len(legends) == 2
    labels = [t.get_text() for lg in legends for t in lg.get_texts()]
    assert "baseline (w = 0)" in labels and "joint 1" in labels
    for lg in legends:  # off every panel, so over no curve; readable
        assert _covers_no_axes(lg, fig)
        assert all(t.get_fontsize() >= 7 for t in lg.get_texts())
        box = lg.get_window_extent()
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0  # not cut off
    assert "paper's before, 39.12 %" in _texts(fig)  # the paper's 0.3912 line is labelled


def test_explanations_legend_beside_and_small_shares_visible(small_experiment):
    rec = small_experiment.record
    fig = _figure(rec, figures.fig_explanations)
    share = np.asarray(rec.explain.contributions.mean_share)
    n = share.size
    legends = _legends(fig)
    labels = [t.get_text() for lg in legends for t in lg.get_texts()]
    for j in range(n):  # every joint named with its share in %
        mine = [s for s in labels if s.startswith(f"joint {j + 1} (")]
        assert len(mine) == 1 and mine[0].endswith("%)"), labels
    assert figures._share_pct(share.max()) in " ".join(labels)
    for lg in legends:  # beside the panels, not over the stacked areas
        assert _covers_no_axes(lg, fig)
        assert all(t.get_fontsize() >= 7 for t in lg.get_texts())
        box = lg.get_window_extent()
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0
    # the small shares have a panel of their own (log scale): each joint's curve is drawn there
    logs = [a for a in fig.axes if a.get_yscale() == "log"]
    assert len(logs) == 1 and len(logs[0].get_lines()) == n
    lo, hi = logs[0].get_ylim()
    visible = np.asarray(rec.explain.contributions.share).max(axis=0) > lo
    assert visible.sum() >= n - 1  # a joint whose share is numerically 0 may stay below


def test_fig3_draws_the_feasible_interval_as_a_band(small_experiment):
    rec = small_experiment.record
    fig = _figure(rec, figures.fig3_optimal_coefficient)
    ax = fig.axes[0]
    iv, tr = rec.interval, rec.tracking_interval
    bands = [p for p in ax.patches if "every constraint" in p.get_label()]
    assert len(bands) == 1
    ys = ax.transData.inverted().transform(
        [[0, bands[0].get_window_extent().y0], [0, bands[0].get_window_extent().y1]])[:, 1]
    np.testing.assert_allclose(ys, (iv.low, iv.high), rtol=1e-3,
                               atol=1e-3 * (iv.high - iv.low))
    labels = ax.get_legend_handles_labels()[1]
    tracking = [s for s in labels if s.startswith("tracking only")]
    assert len(tracking) == 1 and f"{tr.low:.3g}" in tracking[0] and f"{tr.high:.3g}" in tracking[0]
    lo, hi = ax.get_ylim()  # the band and every w* are in view
    assert lo < iv.low and hi > iv.high
    w = np.asarray(rec.paper.w_star)
    assert lo <= w.min() and w.max() <= hi
    for a in fig.axes:
        assert "\n" not in a.get_ylabel()  # no awkward wrap


def test_fig5_labels_the_matched_reliability_and_the_text_box_is_opaque(small_experiment):
    rec = small_experiment.record
    fig = _figure(rec, figures.fig5_reliability)
    assert "paper's before, 39.12 %" in _texts(fig)  # the paper's reliability (section 5.3)
    ax2 = fig.axes[1]
    boxed = [t for t in ax2.texts if t.get_bbox_patch() is not None]
    # the small run's errors are millimetres: the 30 mm threshold is off the axes, in a box
    assert len(boxed) == 1 and "off the axes" in boxed[0].get_text()
    for t in boxed:
        box = t.get_bbox_patch()
        if box is not None:
            assert box.get_alpha() in (None, 1.0)
            assert box.get_facecolor()[3] == 1.0
            assert t.get_zorder() > max(gl.get_zorder() for gl in ax2.get_xgridlines())
            assert t.get_zorder() > max(line.get_zorder() for line in ax2.get_lines())


def test_fig2_band_visible_and_acceleration_phases_marked(small_experiment):
    rec = small_experiment.record
    task = rec.problem.task
    fig = _figure(rec, figures.fig2_objective_region)
    ax = fig.axes[0]
    xs = {round(float(line.get_xdata()[0]), 9) for line in ax.get_lines()
          if len(set(np.atleast_1d(line.get_xdata()))) == 1}
    assert round(task.accel_time_s, 9) in xs
    assert round(task.duration_s - task.accel_time_s, 9) in xs
    text = _texts(fig)
    assert "acceleration" in text and "deceleration" in text
    band = [c for c in ax.collections if "sweep" in c.get_label()]
    assert len(band) == 1 and band[0].get_alpha() >= 0.5
    # the band's upper edge is drawn as a line, so a thin band still shows
    assert any("sweep max" in line.get_label() for line in ax.get_lines())


def test_fig3_lower_panel_names_the_schedule_and_its_unit(small_experiment):
    fig = _figure(small_experiment.record, figures.fig3_optimal_coefficient)
    lower = _labels(fig)[1]
    assert "zoom" not in lower and lower.startswith("gradient w ") and "(h in rad)" in lower


def test_failure_probability_figure(small_experiment):
    rec = small_experiment.record
    fc = rec.failure_curve
    fig = _figure(rec, figures.fig_failure_probability)
    ax, ratio = fig.axes
    assert ax.get_yscale() == "log" and "mm" in ratio.get_xlabel()
    drawn = [ln for ln in ax.get_lines() if ln.get_marker() == "o"]
    assert len(drawn) == len(fc.names)
    for ln, row in zip(drawn, fc.column("p_f")):
        np.testing.assert_allclose(ln.get_xdata(), fc.thresholds * 1e3)
        np.testing.assert_allclose(ln.get_ydata(), np.where(row > 0, row, np.nan))
    assert len(ax.collections) >= len(fc.names)  # an interval band per schedule
    # Below: P_f over the w = 0 path's, the baseline's own row at 1.
    base = fc.column("p_f")[fc.names.index("baseline")]
    rows = [ln for ln in ratio.get_lines() if ln.get_marker() == "o"]
    assert len(rows) == len(fc.names)
    np.testing.assert_allclose(rows[0].get_ydata(), np.ones(int(np.sum(base > 0))))
    thr = rec.config.reliability.threshold_m
    assert f"threshold {thr * 1e3:.3g} mm" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_console_table_has_the_tracking_optimum_column(small_experiment):
    s = small_experiment.summary
    text = report.summary_text(s)
    header = next(x for x in text.splitlines() if "tracking optimum" in x and "baseline" in x)
    # The columns are right-aligned under their names: the last one, after the candidates'.
    assert header.rstrip().endswith("tracking optimum")
    start = header.index("gradient") + len("gradient")
    opt = s["tracking_optimum"]["reliability"]["matched"]["value"]
    row = next(x for x in text.splitlines() if x.startswith("R at matched"))
    assert row[start:].strip().startswith(f"{opt:.4f} [")
    assert len(row.rstrip()) == len(header.rstrip())


def _summary_with_failure(estimate, threshold_m=0.002):
    entry = {"threshold_m": estimate.threshold_m, "p_f": estimate.p_f,
             "ci": [estimate.ci_low, estimate.ci_high], "method": estimate.method,
             "evaluations": estimate.evaluations,
             estimate.diagnostic_name: estimate.diagnostic,
             "trustworthy": estimate.trustworthy, "form": estimate.p_form, "beta": estimate.beta}
    return json.loads(json.dumps(files.json_ready({
        "inputs": {"threshold_m": threshold_m, "confidence": 0.95},
        "failure_probability": {"baseline": entry}})))


@pytest.mark.parametrize("p_f, ci_high, shown", [
    (0.0, math.nan, "< 1e-300"),  # below every float, no bound of its own
    (0.0, 3e-200, "< 3e-200"),  # the method's bound
    (math.nan, math.nan, "< 1e-300"),
    (2.5e-40, 3e-40, "2.5e-40"),
])
def test_failure_table_reports_an_underflow_as_a_bound(p_f, ci_high, shown):
    est = rare_events.FailureEstimate(p_f, 0.0, ci_high, "is", 1000, "cov", math.inf, False,
                                      threshold_m=0.002, p_form=0.0, beta=math.inf)
    table = report.failure_table(_summary_with_failure(est))
    row = next(x for x in table.splitlines() if x.startswith("| baseline |"))
    assert row.split(" | ")[1] == shown
    assert "2 mm" in table.splitlines()[0]  # the table states its threshold
    for word in ("is = importance sampling", "CoV:", "FORM:", "Trusted:"):
        assert word in table


@pytest.mark.parametrize("capped", [[False, False], [False, True]])
def test_results_table_cells_never_split_on_a_bar_in_their_text(capped):
    """|w| (a capped interval) and |qd| (what the free path's bound assumes) inside a cell are
    escaped: every row of the Markdown table has the header's number of cell separators."""
    import re

    summary = json.loads((Path(__file__).resolve().parents[1] / "docs" / "results" /
                          "summary.json").read_text())
    summary["feasible_interval_capped"] = capped
    for paper in (True, False):
        if not paper:
            summary["inputs"]["threshold_m"] = 0.031  # no longer the paper's setting
        lines = report.results_table(summary).strip().splitlines()
        seps = [len(re.findall(r"(?<!\\)\|", line)) for line in lines]
        assert len(set(seps)) == 1, lines
        assert any("\\|qd\\|" in line for line in lines)
