"""Report and file pieces that need no pipeline run: the matched threshold and the curve grid
(`reliability`), JSON-ready values, atomic files and run directories (`app.files`), CSV text.
(The files of a real run are checked in test_cli.py.)"""

import json
import os

import numpy as np
import pytest

from mrel_jax import reliability
from mrel_jax.app import files, report


# ----------------------------------------------------------------------------- matched threshold


@pytest.mark.parametrize("runs", [1, 2, 7, 50, 500, 1001])
@pytest.mark.parametrize("target", [0.01, 0.3912, 0.5, 0.99])
def test_matched_threshold_is_the_nearest_achievable_reliability(runs, target):
    m = np.random.default_rng(runs).gamma(4.0, 1e-3, runs)
    mt = reliability.matched_threshold(m, target)
    achieved = float(np.mean(m < mt.threshold_m))  # eq. 1, strict
    assert achieved == mt.reliability == mt.successes / runs
    # The nearest count: no other count is closer to the target.
    assert abs(achieved - target) <= 0.5 / runs + 1e-12
    assert abs(achieved - target) <= min(abs(k / runs - target) for k in range(runs + 1)) + 1e-12
    # Strictly inside a gap between order statistics (robust to rounding at a data point).
    assert not np.any(m == mt.threshold_m)


def test_matched_threshold_order_statistics():
    m = np.array([5.0, 1.0, 3.0, 2.0, 4.0])  # sorted 1..5
    assert reliability.matched_threshold(m, 0.4).threshold_m == 2.5  # 2 of 5 below
    assert reliability.matched_threshold(m, 0.05).threshold_m == 0.5  # k = 0: half the smallest
    assert reliability.matched_threshold(m, 0.95).threshold_m == pytest.approx(5.005)  # k = N


def test_matched_threshold_ties_report_what_they_give():
    m = np.array([1.0, 2.0, 2.0, 2.0, 3.0])
    mt = reliability.matched_threshold(m, 0.5)  # the gap between 2.0 and 2.0 is empty
    assert mt.successes == int(np.sum(m < mt.threshold_m))


def test_matched_threshold_rejects_bad_input():
    with pytest.raises(ValueError, match="target"):
        reliability.matched_threshold([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="max_error"):
        reliability.matched_threshold([], 0.5)


def test_curve_thresholds_span_the_maxima():
    g = reliability.curve_thresholds([np.array([2.0, 3.0]), np.array([1.0, 4.0])], 11)
    assert g.shape == (11,) and g[0] == pytest.approx(0.9) and g[-1] == pytest.approx(4.4)
    g = reliability.curve_thresholds([np.array([2.0])], 5, low=1.0, high=2.0)
    np.testing.assert_allclose(g, [1.0, 1.25, 1.5, 1.75, 2.0])


# ----------------------------------------------------------------------------- files


def test_json_ready_values():
    out = files.json_ready({"a": np.float64(1.5), "b": np.arange(3), "c": np.bool_(True),
                         "d": float("inf"), "e": (np.int32(2), None)})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": True, "d": "inf", "e": [2, None]}
    json.dumps(out, allow_nan=False)


# ----------------------------------------------------------------------------- writing


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.json"
    files.atomic_write(p, b"old")
    files.atomic_write(p, b"new contents")
    assert p.read_bytes() == b"new contents"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]
    # Ordinary permissions (umask), not a temp file's private 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_write_interrupted_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "f.json"
    files.atomic_write(p, b"old")

    def boom(src, dst):
        raise KeyboardInterrupt  # e.g. Ctrl-C between writing and renaming

    monkeypatch.setattr(files.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(p, b"new")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def test_csv_text_round_trips_floats_exactly():
    x = 0.1 + 0.2
    text = report.csv_text(["a", "b"], [[x, 3]])
    assert text.splitlines() == ["a,b", f"{x!r},3"]
    assert float(text.splitlines()[1].split(",")[0]) == x


def _tree(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_run_dir_swaps_the_whole_set_in(tmp_path):
    out = tmp_path / "run"
    files.RunDir.prepare(out, force=False).commit({"a.txt": b"1", "b.txt": b"2"})
    assert _tree(out) == {"a.txt": b"1", "b.txt": b"2"}
    with pytest.raises(files.OutputError, match="--out: .* is not empty; use --force"):
        files.RunDir.prepare(out, force=False)
    rd = files.RunDir.prepare(out, force=True)
    assert _tree(out) == {"a.txt": b"1", "b.txt": b"2"}  # untouched until the commit
    rd.commit({"c.txt": b"3"})
    assert _tree(out) == {"c.txt": b"3"}  # the old run's files are gone with it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging left behind


def test_run_dir_abort_leaves_the_destination_untouched(tmp_path):
    out = tmp_path / "run"
    files.RunDir.prepare(out, force=False).commit({"a.txt": b"1"})
    rd = files.RunDir.prepare(out, force=True)
    (rd.staging / "half.txt").write_bytes(b"x")  # a run interrupted while writing
    rd.abort()
    assert _tree(out) == {"a.txt": b"1"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


@pytest.mark.parametrize("make, needle", [
    (lambda t: (t / "f").write_text("x") and t / "f", "exists and is not a directory"),
    (lambda t: (t / "f").write_text("x") and t / "f" / "sub", "cannot create"),
    (lambda t: "/proc/mrel_jax_test_out", "cannot create"),
])
def test_run_dir_refuses_impossible_destinations_before_any_work(tmp_path, make, needle):
    with pytest.raises(files.OutputError, match=needle):
        files.RunDir.prepare(make(tmp_path), force=True)
