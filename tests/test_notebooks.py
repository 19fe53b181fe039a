"""The notebooks run, in quick mode, and their own checks pass.

Each notebook in ``notebooks/`` is executed cell by cell in an IPython shell (the interpreter a
Jupyter kernel wraps), each from an empty namespace, with ``MREL_NOTEBOOK_QUICK=1``: its
parameters cell then picks the reduced size, a 20-cycle task near the start pose, about a
hundred Monte Carlo runs, a few optimiser steps (no 400-cycle gradient). Every notebook ends with
a cell that computes a dict of checks on what it claims and asserts them, so a false claim fails
here. Nothing is written into the repository: each executed notebook is saved, with its outputs,
in a temporary directory for a post-mortem.

The shell runs in this test process, after the suite's small run (`small_experiment`, the same
task and sizes as notebook 01's quick mode) and in its xdist group, so the programs that run
traced and compiled are reused: 41-48 s for the three notebooks against about 100 s in a kernel
process of their own that found them only in the persistent cache (docs/performance.md §10).
What a kernel process would add and this does not test: the kernel's own messaging and its
process state; the notebooks use neither (no widgets, no input, no comms).
"""

from __future__ import annotations

import builtins
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("IPython")
pytest.importorskip("matplotlib_inline")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ["01_reproduce_paper.ipynb", "02_gradient_weight_tuning.ipynb",
            "03_batched_reliability_study.ipynb"]


def test_the_three_notebooks_exist():
    assert NOTEBOOKS == EXPECTED


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_clean(name):
    """Valid nbformat v4, no outputs or execution counts, a tagged parameters cell first."""
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "no code cells"
    for c in code:
        assert not c.outputs and c.execution_count is None, f"committed with outputs: {c.source[:60]!r}"
    first = code[0]
    assert "parameters" in first.metadata.get("tags", []), "first code cell is not tagged 'parameters'"
    assert "MREL_NOTEBOOK_QUICK" in first.source
    assert nb.cells[0].cell_type == "markdown"
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= len(code) // 2, "too little explanation"
    assert "assert all(checks.values())" in code[-1].source, "the last cell must assert its checks"


def _run_cells(shell, nb) -> BaseException | None:
    """Execute the code cells of ``nb`` in ``shell`` in order, storing each one's outputs as
    nbformat outputs (stdout and stderr streams, displayed data, the error);
    stops at the first failing cell. Returns its exception, or None."""
    from IPython.utils.capture import capture_output

    for count, cell in enumerate((c for c in nb.cells if c.cell_type == "code"), start=1):
        with capture_output() as cap:
            result = shell.run_cell(cell.source, store_history=False)
        cell.execution_count = count
        cell.outputs = [nbformat.v4.new_output("stream", name=k, text=t)
                        for k, t in (("stdout", cap.stdout), ("stderr", cap.stderr)) if t]
        cell.outputs += [nbformat.v4.new_output("display_data", data=o.data, metadata=o.metadata)
                         for o in cap.outputs]
        error = result.error_before_exec or result.error_in_exec
        if error is not None:
            # The traceback is in the cell's stdout stream: the shell printed it there.
            cell.outputs.append(nbformat.v4.new_output(
                "error", ename=type(error).__name__, evalue=str(error), traceback=[]))
            return error
    return None


@pytest.fixture(scope="module")
def executed(small_experiment, tmp_path_factory):
    """Every notebook executed in quick mode, one after the other in one IPython shell, each
    from an empty namespace: {name: (executed notebook, seconds, error or None)}.

    ``small_experiment`` is requested first so that the small run has compiled its programs in
    this process. The shell's global changes are undone afterwards: matplotlib's backend (the
    notebooks' ``%matplotlib inline``), the display and exception hooks, IPython's builtins.
    """
    import matplotlib
    from IPython.core.interactiveshell import InteractiveShell

    class Shell(InteractiveShell):
        def enable_gui(self, gui=None):  # `%matplotlib inline` needs no event loop
            pass

    work = tmp_path_factory.mktemp("notebooks")
    backend, hooks = matplotlib.get_backend(), (sys.displayhook, sys.excepthook)
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MREL_NOTEBOOK_QUICK", "1")
        mp.setenv("IPYTHONDIR", str(work / "ipython"))  # nothing written to ~/.ipython
        mp.chdir(work)
        before = set(vars(builtins))
        shell = Shell.instance(colors="nocolor")  # plain tracebacks in the saved outputs
        shell.history_manager.enabled = False
        added = set(vars(builtins)) - before
        try:
            for name in NOTEBOOKS:
                nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
                shell.reset(new_session=False)  # the namespace of `%reset -f`: empty
                t0 = time.perf_counter()
                error = _run_cells(shell, nb)
                nbformat.write(nb, work / f"executed_{name}")
                out[name] = (nb, time.perf_counter() - t0, error)
        finally:
            Shell.clear_instance()
            sys.displayhook, sys.excepthook = hooks
            for k in added:
                vars(builtins).pop(k, None)
            import matplotlib.pyplot as plt
            plt.close("all")
            plt.switch_backend(backend)
    return out


def _stream_text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_quick_mode(name, executed):
    nb, elapsed, error = executed[name]
    assert error is None, error
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code), "not every cell ran"
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, errors
    assert "QUICK = True" in "".join(_stream_text(c) for c in code[:3]), "quick mode did not reach the notebook"
    figures = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert figures >= 3, f"only {figures} figures rendered"
    checks = _stream_text(code[-1])
    assert "PASS" in checks and "FAIL" not in checks, checks
    print(f"{name}: {elapsed:.1f} s in quick mode, {figures} figures")
