"""The notebooks: stored executed at full size, of the current code; and they run, in quick mode.

The repository stores each notebook in ``notebooks/`` executed at full size, with its outputs,
so a reader sees the figures and numbers without running anything; ``python
notebooks/refresh.py`` makes them. What "the stored outputs belong to the current code" means
here, each part a test (the suite cannot re-run a full-size notebook: minutes each):

- they come from the stored code cells: the digest of the code cells' sources recorded at the
  run equals the digest of the cells now;
- they come from a complete run at full size with every claim true: every code cell executed,
  in order, no error, ``QUICK = False`` printed, every check of the last cell PASS;
- they agree with the reference run of the current code, ``docs/results/summary.json`` (a full
  ``mrel-jax reproduce``, which the README's results are checked against): the numbers a
  notebook prints that summary.json also holds (notebook 01's headline from `experiment.run` on
  the paper's experiment, the baseline's total Z and feasible interval, the variance shares) are
  equal to the printed precision; and the notebook was executed against that same reference run
  (its results' digest, recorded at the run), so a code change that moves any result, once the
  reference run is made again, marks every notebook stale.

A stale notebook fails with the command that refreshes it.

Each notebook is also executed cell by cell in quick mode (``MREL_NOTEBOOK_QUICK=1``), by the
same code the refresh uses (`refresh.session`, `refresh.execute`), in an IPython shell in this
test process, each from an empty namespace: its parameters cell then picks the reduced size, a
20-cycle task near the start pose, about a hundred Monte Carlo runs, a few optimiser steps. Every
notebook ends with a cell that computes a dict of checks on what it claims and asserts them, so a
false claim fails here. Nothing is written into the repository: each executed notebook is saved
in a temporary directory for a post-mortem. The shell runs after the suite's small run
(`small_experiment`) and in its xdist group, so the programs that run traced and compiled are
reused: 41-48 s for the three notebooks against about 100 s in a kernel process of their own
that found them only in the persistent cache (docs/performance.md §10).
"""

from __future__ import annotations

import base64
import copy
import importlib.util
import json
import re
import struct
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("IPython")
pytest.importorskip("matplotlib_inline")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
SUMMARY_PATH = ROOT / "docs" / "results" / "summary.json"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ["01_reproduce_paper.ipynb", "02_gradient_weight_tuning.ipynb",
            "03_batched_reliability_study.ipynb"]

_spec = importlib.util.spec_from_file_location("notebook_refresh", NOTEBOOK_DIR / "refresh.py")
refresh = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(refresh)


def test_the_three_notebooks_exist():
    assert NOTEBOOKS == EXPECTED


def _code(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def _stream_text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")


def _all_text(nb) -> str:
    return "".join(_stream_text(c) for c in _code(nb))


def _png_size(b64: str) -> tuple[int, int]:
    """Width and height in pixels from a base64 PNG's header chunk."""
    raw = base64.b64decode(b64)
    assert raw[:8] == b"\x89PNG\r\n\x1a\n" and raw[12:16] == b"IHDR", "not a PNG"
    return struct.unpack(">II", raw[16:24])


def _stale(name: str, why: str) -> str:
    return (f"{name}: the stored outputs are stale ({why}); refresh them with "
            f"`{refresh.COMMAND} notebooks/{name}` (full size, minutes; README, Notebooks)")


# --------------------------------------------------------------------------- the stored run


def _stored(name):
    return nbformat.read(NOTEBOOK_DIR / name, as_version=4)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_layout(name):
    """Valid nbformat v4, a markdown cell first, a tagged parameters cell first among the code
    cells, enough explanation, a last cell that asserts its checks."""
    nb = _stored(name)
    nbformat.validate(nb)
    code = _code(nb)
    assert code, "no code cells"
    first = code[0]
    assert "parameters" in first.metadata.get("tags", []), "first code cell is not tagged 'parameters'"
    assert "MREL_NOTEBOOK_QUICK" in first.source
    assert nb.cells[0].cell_type == "markdown"
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= len(code) // 2, "too little explanation"
    assert "assert all(checks.values())" in code[-1].source, "the last cell must assert its checks"


def stored_run_problems(nb) -> list[str]:
    """What keeps ``nb`` from being a complete full-size run with every claim true (empty if
    nothing): every code cell executed in order (counts 1, 2, ...), every cell but the
    parameters cell with outputs, no error output and no traceback, figures as PNGs of a
    readable size, the full size, the last cell's checks all PASS."""
    problems = []
    code = _code(nb)
    counts = [c.execution_count for c in code]
    if counts != list(range(1, len(code) + 1)):
        problems.append(f"execution counts {counts}, not 1..{len(code)}: not every cell ran, in order")
    for c in code[1:]:
        if not c.outputs:
            problems.append(f"a cell without outputs: {c.source[:60]!r}")
    for c in code:
        for o in c.outputs:
            if o.output_type == "error":
                problems.append(f"an error output: {o.ename}: {o.evalue}")
            if o.output_type == "stream" and "Traceback (most recent call last)" in o.text:
                problems.append(f"a traceback in {o.name}: {c.source[:60]!r}")
    pngs = [o.data["image/png"] for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    if len(pngs) < 3:
        problems.append(f"{len(pngs)} figures stored, fewer than 3")
    for b64 in pngs:
        w, h = _png_size(b64)
        if not (300 <= w <= 2500 and 150 <= h <= 2000):
            problems.append(f"a figure of {w} x {h} px")
    meta = nb.metadata.get("mrel_jax", {})
    if meta.get("quick") is not False or "QUICK = False" not in "".join(_stream_text(c) for c in code[:3]):
        problems.append("not a full-size run (QUICK = False not printed, or the run's record says quick)")
    checks = _stream_text(code[-1]) if code else ""
    if "PASS" not in checks or "FAIL" in checks:
        problems.append(f"the checks did not all pass: {checks[-300:]!r}")
    return problems


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_executed_at_full_size(name):
    problems = stored_run_problems(_stored(name))
    assert not problems, _stale(name, "; ".join(problems))


def provenance_problems(nb, summary_path=SUMMARY_PATH) -> list[str]:
    """Whether the stored outputs came from the notebook's current code cells and were made
    against the current reference run (empty if both)."""
    meta = nb.metadata.get("mrel_jax")
    if not meta:
        return ["no record of the run in the metadata (never refreshed)"]
    problems = []
    if meta.get("cells_sha256") != refresh.cells_digest(nb):
        problems.append("the code cells changed since the stored run")
    if meta.get("summary_sha256") != refresh.summary_digest(summary_path):
        problems.append("docs/results/summary.json (the reference run) changed since the stored run")
    return problems


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_outputs_of_the_current_code_and_reference_run(name):
    problems = provenance_problems(_stored(name))
    assert not problems, _stale(name, "; ".join(problems))


# --------------------------------------------------------------------------- numbers vs summary.json

_NUM = r"[-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?"


def agrees(printed: str, value: float) -> bool:
    """``printed`` is ``value`` rounded to the digits printed (half a unit of the last digit,
    and a relative 1e-9 for the difference between the machine that made the reference run and
    this one)."""
    m = re.fullmatch(r"[-+]?\d+(?:\.(\d*))?(?:e([-+]?\d+))?", printed)
    assert m, f"not a number: {printed!r}"
    half = 0.5 * 10.0 ** (int(m.group(2) or 0) - len(m.group(1) or ""))
    return abs(float(printed) - value) <= half + 1e-9 * abs(value)


def _get(summary, path):
    for key in path.split("."):
        summary = summary[int(key)] if isinstance(summary, list) else summary[key]
    return summary


def printed_numbers(name: str, text: str) -> list[tuple[str, str]]:
    """[(summary.json path, the number as printed)] for the numbers ``text`` (a notebook's
    streams) prints that summary.json holds. A pattern the text does not match is missing from
    the result: the caller reports it."""
    found = []

    def take(pattern, paths):
        m = re.search(pattern, text)
        if m:
            found.extend(zip(paths, m.groups()))

    if name.startswith("01"):
        take(rf"headline: matched threshold ({_NUM}) mm; feasible interval \[({_NUM}), ({_NUM})\]",
             ["matched_threshold_mm", "feasible_interval.0", "feasible_interval.1"])
        for cand in ("baseline", "paper_procedure", "gradient"):
            take(rf"headline: {cand}\s+total Z ({_NUM})\s+R at matched ({_NUM})\s+"
                 rf"fresh R at matched ({_NUM})",
                 [f"total_Z.{cand}", f"reliability_at_matched.{cand}.value",
                  f"confirmations.{cand}.fresh.reliability.matched.value"])
        take(rf"\nbaseline \(w = 0\)\s+({_NUM})\s", ["total_Z.baseline"])  # the step-by-step table
    elif name.startswith("02"):
        take(rf"feasible interval \[({_NUM}), ({_NUM})\]; baseline total Z ({_NUM})",
             ["feasible_interval_tracking_only.0", "feasible_interval_tracking_only.1",
              "total_Z.baseline"])
    elif name.startswith("03"):
        m = re.search(r"mean share per joint: \[([^\]]*)\]", text)
        if m:
            found.extend((f"explanations.variance_share_by_joint.{j}", v)
                         for j, v in enumerate(m.group(1).split()))
    return found


EXPECTED_NUMBERS = {"01": 13, "02": 3, "03": 7}  # how many each notebook prints


def number_problems(name, text, summary) -> list[str]:
    found = printed_numbers(name, text)
    problems = []
    if len(found) != EXPECTED_NUMBERS[name[:2]]:
        problems.append(f"{len(found)} of the {EXPECTED_NUMBERS[name[:2]]} numbers compared with "
                        f"summary.json found in the outputs")
    for path, printed in found:
        value = (1e3 * summary["matched_threshold_m"] if path == "matched_threshold_mm"
                 else _get(summary, path))
        if path.startswith("explanations."):
            # numpy prints the shares rounded to 4 decimals with trailing zeros dropped.
            ok = abs(float(printed) - value) <= 0.5e-4 + 1e-12
        else:
            ok = agrees(printed, value)
        if not ok:
            problems.append(f"{path}: printed {printed}, summary.json {value!r}")
    return problems


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_numbers_agree_with_the_reference_run(name):
    summary = json.loads(SUMMARY_PATH.read_text())
    problems = number_problems(name, _all_text(_stored(name)), summary)
    assert not problems, (_stale(name, "; ".join(problems))
                          + "; or, if docs/results/summary.json is the older of the two, make "
                            "the reference run again first")


# --------------------------------------------------------------------------- the checks can fail


def test_agrees_to_the_printed_precision():
    assert agrees("1199.9325", 1199.932516180956)
    assert not agrees("1199.9326", 1199.932516180956)
    assert agrees("0.392", 0.392) and not agrees("0.394", 0.392)
    assert agrees("-0.004619", -0.004619295767592374) and not agrees("-0.004618", -0.004619295767592374)
    assert agrees("1.2e-05", 1.24e-5) and not agrees("1.2e-05", 1.26e-5)
    assert agrees("7", 7.4) and not agrees("7", 7.6)


def test_staleness_is_detected():
    """A stored notebook made stale in each way the tests look for is found stale: an edited
    code cell, another reference run, a number off by one printed digit, a failed check, a
    quick run, an error; the volatile entries of summary.json (timings, versions) are not."""
    name = EXPECTED[0]
    nb = _stored(name)
    summary = json.loads(SUMMARY_PATH.read_text())
    text = _all_text(nb)
    assert not provenance_problems(nb) and not number_problems(name, text, summary), \
        "the stored notebook must be fresh for this test to mean anything"

    edited = copy.deepcopy(nb)
    _code(edited)[3].source += "\n"
    assert provenance_problems(edited) == ["the code cells changed since the stored run"]

    def with_summary(change):
        other = copy.deepcopy(summary)
        change(other)
        return other

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "summary.json"
        for change, stale in ((lambda s: s["total_Z"].update(gradient=s["total_Z"]["gradient"] + 1e-6), True),
                              (lambda s: s["timings_s"].update(problem=0.0), False),
                              (lambda s: s["inputs"].update(versions={}), False)):
            path.write_text(json.dumps(with_summary(change)))
            assert bool(provenance_problems(nb, path)) == stale

    # One digit off in the headline, or a headline missing.
    m = re.search(rf"headline: gradient\s+total Z ({_NUM})", text)
    digits = m.group(1)
    bumped = digits[:-1] + str((int(digits[-1]) + 1) % 10)
    assert any("total_Z.gradient" in p for p in
               number_problems(name, text.replace(m.group(0), m.group(0).replace(digits, bumped)), summary))
    assert number_problems(name, text.replace("headline: matched", "matched"), summary)
    off = with_summary(lambda s: s.update(matched_threshold_m=s["matched_threshold_m"] * 1.001))
    assert any("matched_threshold_mm" in p for p in number_problems(name, text, off))

    assert not stored_run_problems(nb)
    failed = copy.deepcopy(nb)
    out = next(o for o in _code(failed)[-1].outputs if o.output_type == "stream")
    out.text = out.text.replace("PASS", "FAIL", 1)
    assert any("checks" in p for p in stored_run_problems(failed))
    quick = copy.deepcopy(nb)
    quick.metadata["mrel_jax"]["quick"] = True
    assert any("full-size" in p for p in stored_run_problems(quick))
    broken = copy.deepcopy(nb)
    _code(broken)[4].outputs.append(nbformat.v4.new_output("error", ename="E", evalue="x", traceback=[]))
    _code(broken)[5].execution_count = None
    assert len(stored_run_problems(broken)) == 2


# --------------------------------------------------------------------------- quick-mode execution

# A notebook of every kind of output, to check what `refresh.execute` stores against what a
# Jupyter kernel would report for the same cells.
PROBE = [
    "import os\nQUICK = os.environ['MREL_NOTEBOOK_QUICK'] == '1'",
    "%matplotlib inline\nimport matplotlib.pyplot as plt\nimport sys\n"
    "print('before', QUICK)\nplt.plot([1, 2]); plt.show()\n"
    "print('10 %\\r50 %\\r100 %')\nprint('to stderr', file=sys.stderr)",
    "class Table:\n    def _repr_html_(self): return '<table><tr><td>1</td></tr></table>'\n"
    "    def __repr__(self): return 'Table()'\nTable()",
    "x = 1\nx;",
    "1 / 0",
    "print('not reached')",
]


@pytest.fixture(scope="module")
def executed(small_experiment, tmp_path_factory):
    """Every notebook executed in quick mode, one after the other in one IPython shell, each
    from an empty namespace, and the probe notebook first: {name: (executed notebook, seconds,
    error or None)}.

    ``small_experiment`` is requested first so that the small run has compiled its programs in
    this process."""
    work = tmp_path_factory.mktemp("notebooks")
    probe = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s) for s in PROBE])
    out = {}
    with refresh.session(work / "cwd", quick=True) as shell:
        for name, nb in [("probe", probe),
                         *((n, nbformat.read(NOTEBOOK_DIR / n, as_version=4)) for n in NOTEBOOKS)]:
            t0 = time.perf_counter()
            error = refresh.execute(shell, nb)
            nbformat.write(nb, work / f"executed_{name}.ipynb")
            out[name] = (nb, time.perf_counter() - t0, error)
    return out


def test_execute_stores_what_a_kernel_reports(executed):
    nb, _, error = executed["probe"]
    assert isinstance(error, ZeroDivisionError)
    params, plots, table, quiet, fails, after = nb.cells
    assert [c.execution_count for c in nb.cells] == [1, 2, 3, 4, 5, None]
    assert params.outputs == [] and after.outputs == []
    kinds = [(o.output_type, o.get("name")) for o in plots.outputs]
    assert kinds == [("stream", "stdout"), ("display_data", None), ("stream", "stdout"),
                     ("stream", "stderr")], "outputs not in the order they happened"
    assert plots.outputs[0].text == "before True\n"
    assert plots.outputs[2].text == "100 %\n", "carriage-return overwrites not resolved"
    assert set(plots.outputs[1].data) == {"image/png", "text/plain"}
    assert _png_size(plots.outputs[1].data["image/png"])[0] > 100
    (result,) = table.outputs
    assert result.output_type == "execute_result" and result.execution_count == 3
    assert result.data == {"text/html": "<table><tr><td>1</td></tr></table>", "text/plain": "Table()"}
    assert quiet.outputs == [], "a trailing semicolon shows nothing"
    (err,) = fails.outputs
    assert err.output_type == "error" and err.ename == "ZeroDivisionError"
    assert any("ZeroDivisionError" in line for line in err.traceback)
    nbformat.validate(nb)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_quick_mode(name, executed):
    nb, elapsed, error = executed[name]
    assert error is None, error
    code = _code(nb)
    assert all(c.execution_count is not None for c in code), "not every cell ran"
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, errors
    assert "QUICK = True" in "".join(_stream_text(c) for c in code[:3]), "quick mode did not reach the notebook"
    figures = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert figures >= 3, f"only {figures} figures rendered"
    checks = _stream_text(code[-1])
    assert "PASS" in checks and "FAIL" not in checks, checks
    # The current code still prints every number the staleness test reads from the stored run.
    found = printed_numbers(name, _all_text(nb))
    assert len(found) == EXPECTED_NUMBERS[name[:2]], sorted(found)
    print(f"{name}: {elapsed:.1f} s in quick mode, {figures} figures")
