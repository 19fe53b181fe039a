"""`mrel_jax.report` pieces that need no pipeline run: the matched threshold, the schema
validator, the registries, atomic writes, CSV text. (The files of a real run are checked in
test_cli.py.)"""

import json
import os

import numpy as np
import pytest

from mrel_jax import report


# ----------------------------------------------------------------------------- matched threshold


@pytest.mark.parametrize("runs", [1, 2, 7, 50, 500, 1001])
@pytest.mark.parametrize("target", [0.01, 0.3912, 0.5, 0.99])
def test_matched_threshold_is_the_nearest_achievable_reliability(runs, target):
    m = np.random.default_rng(runs).gamma(4.0, 1e-3, runs)
    mt = report.matched_threshold(m, target)
    achieved = float(np.mean(m < mt.threshold_m))  # eq. 1, strict
    assert achieved == mt.reliability == mt.successes / runs
    # The nearest count: no other count is closer to the target.
    assert abs(achieved - target) <= 0.5 / runs + 1e-12
    assert abs(achieved - target) <= min(abs(k / runs - target) for k in range(runs + 1)) + 1e-12
    # Strictly inside a gap between order statistics (robust to rounding at a data point).
    assert not np.any(m == mt.threshold_m)


def test_matched_threshold_order_statistics():
    m = np.array([5.0, 1.0, 3.0, 2.0, 4.0])  # sorted 1..5
    assert report.matched_threshold(m, 0.4).threshold_m == 2.5  # 2 of 5 below
    assert report.matched_threshold(m, 0.05).threshold_m == 0.5  # k = 0: half the smallest
    assert report.matched_threshold(m, 0.95).threshold_m == pytest.approx(5.005)  # k = N


def test_matched_threshold_ties_report_what_they_give():
    m = np.array([1.0, 2.0, 2.0, 2.0, 3.0])
    mt = report.matched_threshold(m, 0.5)  # the gap between 2.0 and 2.0 is empty
    assert mt.successes == int(np.sum(m < mt.threshold_m))


def test_matched_threshold_rejects_bad_input():
    with pytest.raises(ValueError, match="target"):
        report.matched_threshold([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="max_error"):
        report.matched_threshold([], 0.5)


def test_curve_thresholds_span_the_maxima():
    g = report.curve_thresholds([np.array([2.0, 3.0]), np.array([1.0, 4.0])], 11)
    assert g.shape == (11,) and g[0] == pytest.approx(0.9) and g[-1] == pytest.approx(4.4)
    g = report.curve_thresholds([np.array([2.0])], 5, low=1.0, high=2.0)
    np.testing.assert_allclose(g, [1.0, 1.25, 1.5, 1.75, 2.0])


# ----------------------------------------------------------------------------- schema


SCHEMA = {"a": "number", "b": {"value": "number", "ci": ["number", "number"]},
          "c": report.ArrayOf("integer"), "d": report.MapOf("string"), "e": ("string", None)}
GOOD = {"a": 1.5, "b": {"value": 0.5, "ci": [0.1, 0.9]}, "c": [1, 2], "d": {"x": "y"}, "e": None}


def test_validate_accepts_good():
    report.validate(GOOD, SCHEMA)
    report.validate({**GOOD, "e": "text", "c": []}, SCHEMA)


@pytest.mark.parametrize("change, where", [
    ({"a": "1.5"}, "summary.a"),
    ({"a": True}, "summary.a"),  # a bool is not a number
    ({"a": float("nan")}, "summary.a"),
    ({"b": {"value": 0.5, "ci": [0.1]}}, "summary.b.ci"),
    ({"b": {"value": 0.5}}, "summary.b.ci"),
    ({"b": {"value": 0.5, "ci": [0.1, 0.9], "x": 1}}, "summary.b.x"),
    ({"c": [1, 2.5]}, "summary.c[1]"),
    ({"d": {"x": 3}}, "summary.d.x"),
    ({"e": 3}, "summary.e"),
])
def test_validate_names_the_path(change, where):
    with pytest.raises(report.SchemaError, match=rf"^{__import__('re').escape(where)}"):
        report.validate({**GOOD, **change}, SCHEMA)


def test_validate_missing_and_extra_top_level_keys():
    bad = dict(GOOD)
    del bad["a"]
    with pytest.raises(report.SchemaError, match=r"summary\.a: missing"):
        report.validate(bad, SCHEMA)
    with pytest.raises(report.SchemaError, match=r"summary\.z: not in the schema"):
        report.validate({**GOOD, "z": 1}, SCHEMA)


def test_schema_documents_every_built_in_section():
    schema = report.schema_for()
    for key in ("inputs", "feasible_interval", "paper_feasible_interval", "total_Z",
                "gaussian_fit", "reliability", "matched_threshold_m", "reliability_at_matched",
                "paper_reported", "evaluations", "constraints", "timings_s"):
        assert key in schema
    for c in report.CANDIDATES:
        assert schema["reliability"][c] == report.VALUE_CI
        assert schema["reliability_at_matched"][c] == report.VALUE_CI


# ----------------------------------------------------------------------------- registries


@pytest.fixture
def clean_registries(monkeypatch):
    monkeypatch.setattr(report, "SECTIONS", list(report.SECTIONS))
    monkeypatch.setattr(report, "TABLES", list(report.TABLES))
    monkeypatch.setattr(report, "FIGURES", list(report.FIGURES))


def test_a_stage_adds_a_section_table_and_figure(clean_registries, tmp_path):
    """What issue 8 will do: put a result under its own key and register what it writes."""

    @report.section("point_to_point", {"total_Z": "number"}, needs=("point_to_point",))
    def _p2p(record):
        return {"total_Z": record["point_to_point"]}

    @report.table("p2p.csv", needs=("point_to_point",))
    def _p2p_table(record):
        return ["x"], [[record["point_to_point"]]]

    @report.figure("p2p.png", needs=("point_to_point",))
    def _p2p_fig(record, fig):
        ax = fig.add_subplot()
        ax.plot([0, 1], [0, record["point_to_point"]])
        ax.set_xlabel("t (s)")

    # Sections and files whose needs are missing are skipped: only the paper constants remain.
    assert "point_to_point" not in report.schema_for({})
    summary = report.build_summary({})
    assert set(summary) == {"paper_feasible_interval", "paper_reported"}

    record = {"point_to_point": 2.5}
    assert report.build_summary(record)["point_to_point"] == {"total_Z": 2.5}
    written = report.write_report(tmp_path / "r", record)
    assert [p.name for p in written] == ["p2p.csv", "p2p.png", "summary.json"]
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["point_to_point"] == {
        "total_Z": 2.5}
    assert (tmp_path / "r" / "p2p.csv").read_text() == "x\n2.5\n"
    data = (tmp_path / "r" / "p2p.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(data[16:20], "big") == 800 and int.from_bytes(data[20:24], "big") == 500


def test_a_section_that_breaks_its_schema_is_caught(clean_registries):
    @report.section("broken", {"x": "number"})
    def _broken(record):
        return {"x": "not a number"}

    with pytest.raises(report.SchemaError, match=r"summary\.broken\.x"):
        report.build_summary({})


def test_registering_a_name_again_replaces_it(clean_registries):
    n = len(report.SECTIONS)
    report.section("paper_reported", "number")(lambda record: 1.0)
    assert len(report.SECTIONS) == n
    assert report.build_summary({})["paper_reported"] == 1.0


def test_plain_makes_json_ready_values():
    out = report._plain({"a": np.float64(1.5), "b": np.arange(3), "c": np.bool_(True),
                         "d": float("inf"), "e": (np.int32(2), None)})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": True, "d": "inf", "e": [2, None]}
    json.dumps(out, allow_nan=False)


# ----------------------------------------------------------------------------- writing


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.json"
    report.atomic_write(p, b"old")
    report.atomic_write(p, b"new contents")
    assert p.read_bytes() == b"new contents"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]
    # Ordinary permissions (umask), not a temp file's private 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_write_interrupted_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "f.json"
    report.atomic_write(p, b"old")

    def boom(src, dst):
        raise KeyboardInterrupt  # e.g. Ctrl-C between writing and renaming

    monkeypatch.setattr(report.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        report.atomic_write(p, b"new")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def test_csv_text_round_trips_floats_exactly():
    x = 0.1 + 0.2
    text = report.csv_text(["a", "b"], [[x, 3]])
    assert text.splitlines() == ["a,b", f"{x!r},3"]
    assert float(text.splitlines()[1].split(",")[0]) == x
