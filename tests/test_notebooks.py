"""The notebooks run, in quick mode, and their own checks pass.

Each notebook in ``notebooks/`` is copied to a temporary directory and executed there with
nbclient (nothing is written into the repository), all in one kernel, each from an empty
namespace (``%reset -f``; see `executed`). ``MREL_NOTEBOOK_QUICK=1`` makes its parameters
cell pick the reduced size: a 20-cycle task near the start pose, about a hundred Monte Carlo
runs, a few optimiser steps (no 400-cycle gradient). Every notebook ends with a cell that
computes a dict of checks on what it claims and asserts them, so a false claim fails here.

The kernel is this interpreter: a ``python3`` kernelspec pointing at ``sys.executable`` is written
to a temporary directory placed first on ``JUPYTER_PATH`` (nothing is registered globally). The
kernel also runs with ``jax_numpy_rank_promotion="raise"``, as the rest of the suite does
(conftest.py), and reads the run's persistent compilation cache (conftest.py), so the planner and
objective compiled for the 20-cycle task elsewhere in the suite are not compiled again.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300  # per cell; a quick-mode cell takes seconds (tens when compiling)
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


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """Every notebook executed in quick mode, one after the other in one kernel:
    {name: (executed notebook, seconds, error or None)}.

    One kernel, not one each: the three build the same quick task and problem, so the programs
    the first traced and compiled are reused (three kernels took 119 s, one 93 s, the same
    notebooks on this machine). Each notebook starts with ``%reset -f``: its namespace is empty,
    so a name it uses without defining still fails; only process state (imported modules,
    compiled programs, JAX's configuration) carries over.
    """
    from jupyter_client.manager import KernelManager

    jupyter = tmp_path_factory.mktemp("jupyter")
    spec = jupyter / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test interpreter)",
        "language": "python",
    }))
    work = tmp_path_factory.mktemp("notebooks")
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JUPYTER_PATH", os.pathsep.join(
            [str(jupyter)] + [p for p in os.environ.get("JUPYTER_PATH", "").split(os.pathsep) if p]))
        mp.setenv("MREL_NOTEBOOK_QUICK", "1")
        mp.setenv("JAX_NUMPY_RANK_PROMOTION", "raise")
        km = KernelManager(kernel_name="python3")
        km.start_kernel(cwd=str(work))
        try:
            for name in NOTEBOOKS:
                shutil.copy(NOTEBOOK_DIR / name, work / name)
                nb = nbformat.read(work / name, as_version=4)
                nb.cells.insert(0, nbformat.v4.new_code_cell("%reset -f"))
                client = nbclient.NotebookClient(nb, km=km, timeout=CELL_TIMEOUT_S,
                                                 resources={"metadata": {"path": str(work)}})
                t0, error = time.perf_counter(), None
                try:
                    client.execute()
                except Exception as e:  # reported by this notebook's test, the next still runs
                    error = e
                # Kept beside the input for a post-mortem.
                nbformat.write(nb, work / f"executed_{name}")
                out[name] = (nb, time.perf_counter() - t0, error)
        finally:
            km.shutdown_kernel(now=True)
    return out


def _stream_text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_quick_mode(name, executed):
    nb, elapsed, error = executed[name]
    assert error is None, error
    code = [c for c in nb.cells if c.cell_type == "code"][1:]  # without the %reset cell
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, errors
    assert "QUICK = True" in "".join(_stream_text(c) for c in code[:3]), "quick mode did not reach the kernel"
    figures = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert figures >= 3, f"only {figures} figures rendered"
    checks = _stream_text(code[-1])
    assert "PASS" in checks and "FAIL" not in checks, checks
    print(f"{name}: {elapsed:.1f} s in quick mode, {figures} figures")
