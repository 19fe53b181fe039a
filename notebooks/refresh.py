"""Execute the notebooks at full size and store them with their outputs.

    python notebooks/refresh.py                 # every notebooks/*.ipynb
    python notebooks/refresh.py notebooks/02_gradient_weight_tuning.ipynb   # some of them
    python notebooks/refresh.py --quick --out /tmp/nb   # reduced size, copies in /tmp/nb only

Needs IPython, nbformat and matplotlib-inline (``pip install -e ".[notebooks]"`` or
``".[test]"``); no Jupyter server and no kernel process. Each notebook runs cell by cell in an
IPython shell (the interpreter a Jupyter kernel wraps, with the inline matplotlib backend), in a
Python process of its own as a fresh kernel would be, from an empty temporary working directory,
with ``MREL_NOTEBOOK_QUICK=0`` (the full size its parameters cell defines) unless ``--quick``.
Its outputs are stored as a Jupyter kernel reports them (nbformat v4): ``stream`` (stdout,
stderr; carriage-return overwrites resolved), ``display_data`` (figures as image/png with
their text/plain), ``execute_result`` (every representation the value has: text/plain,
text/html ...), ``error``, in the order they happened, with execution counts 1, 2, ...

A notebook is stored only if every cell ran without error; otherwise the stored copy is left as
it was, the failed run (up to its failing cell) is kept in a temporary directory whose path is
printed, and the command exits 1. The stored notebook's metadata ``mrel_jax`` records what tests/test_notebooks.py
needs to tell whether the stored outputs belong to the current code: a digest of the code
cells' sources, a digest of the reference run ``docs/results/summary.json`` the outputs were
made against, the size (quick or not) and the seconds the run took.
"""

from __future__ import annotations

import argparse
import builtins
import contextlib
import hashlib
import io
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
SUMMARY = ROOT / "docs" / "results" / "summary.json"
COMMAND = "python notebooks/refresh.py"
QUICK_ENV = "MREL_NOTEBOOK_QUICK"

# Entries of summary.json that change from one run to the next with the same results: how long
# the stages took, the versions and the compilation cache of the machine that ran it.
VOLATILE_SUMMARY_KEYS = ("timings_s", "compile_s")
VOLATILE_INPUT_KEYS = ("versions", "compilation_cache")


# --------------------------------------------------------------------------- fingerprints


def cells_digest(nb) -> str:
    """sha256 of the notebook's code cells' sources, in order: the code its outputs came from."""
    sources = [c.source for c in nb.cells if c.cell_type == "code"]
    return hashlib.sha256(json.dumps(sources).encode()).hexdigest()


def summary_digest(path: Path = SUMMARY) -> str:
    """sha256 of the reference run's results (summary.json less its volatile entries)."""
    data = json.loads(Path(path).read_text())
    for key in VOLATILE_SUMMARY_KEYS:
        data.pop(key, None)
    for key in VOLATILE_INPUT_KEYS:
        data.get("inputs", {}).pop(key, None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


# --------------------------------------------------------------------------- execution


def _resolve_carriage_returns(text: str) -> str:
    """What a terminal (and Jupyter's output area) shows of ``text``: on each line, only what
    follows its last carriage return; a progress line redrawn a thousand times is stored once."""
    lines = text.split("\n")
    out = []
    for line in lines:
        parts = line.split("\r")
        kept = [p for p in parts if p]
        out.append(kept[-1] if kept else "")
    return "\n".join(out)


class _CellOutputs:
    """The outputs of one cell in the order they were produced, as nbformat outputs."""

    def __init__(self):
        self.items = []

    def stream(self, name, text):
        import nbformat

        last = self.items[-1] if self.items else None
        if last is not None and last.output_type == "stream" and last.name == name:
            last.text += text
        else:
            self.items.append(nbformat.v4.new_output("stream", name=name, text=text))

    def display(self, data, metadata):
        import nbformat

        self.items.append(nbformat.v4.new_output("display_data", data=dict(data),
                                                 metadata=dict(metadata or {})))

    def result(self, data, metadata, count):
        import nbformat

        self.items.append(nbformat.v4.new_output("execute_result", data=dict(data),
                                                 metadata=dict(metadata or {}),
                                                 execution_count=count))

    def error(self, ename, evalue, traceback):
        import nbformat

        self.items.append(nbformat.v4.new_output("error", ename=ename, evalue=evalue,
                                                 traceback=list(traceback)))

    def clear(self):
        self.items.clear()

    def finished(self):
        for o in self.items:
            if o.output_type == "stream":
                o.text = _resolve_carriage_returns(o.text)
        return [o for o in self.items if o.output_type != "stream" or o.text]


class _Stream(io.TextIOBase):
    """A text file object that appends what is written to the current cell's outputs."""

    encoding = "utf-8"
    errors = "strict"

    def __init__(self, name, sink):
        super().__init__()
        self._name, self.sink = name, sink

    @property
    def name(self):
        return self._name

    def write(self, text):
        if text:
            self.sink().stream(self._name, text)
        return len(text)

    def writable(self):
        return True


def _shell_class():
    """An InteractiveShell subclass that routes results, displays and tracebacks into the
    current cell's outputs, as ipykernel's shell does through its messages."""
    from IPython.core.displayhook import DisplayHook
    from IPython.core.displaypub import DisplayPublisher
    from IPython.core.interactiveshell import InteractiveShell
    from traitlets import Type

    class ResultHook(DisplayHook):
        """The value of a cell's last expression, as an execute_result with every format."""

        def start_displayhook(self):
            pass

        def write_output_prompt(self):
            pass

        def write_format_data(self, format_dict, md_dict=None):
            self.shell.cell_outputs.result(format_dict, md_dict, self.shell.cell_count)

        def finish_displayhook(self):
            pass

    class Publisher(DisplayPublisher):
        def publish(self, data, metadata=None, source=None, *, transient=None, update=False,
                    **kwargs):
            self.shell.cell_outputs.display(data, metadata)

        def clear_output(self, wait=False):
            self.shell.cell_outputs.clear()

    class Shell(InteractiveShell):
        displayhook_class = Type(ResultHook)
        display_pub_class = Type(Publisher)
        cell_outputs = _CellOutputs()
        cell_count = 0

        def enable_gui(self, gui=None):  # `%matplotlib inline` needs no event loop
            pass

        def _showtraceback(self, etype, evalue, stb):
            self.cell_outputs.error(getattr(etype, "__name__", str(etype)), str(evalue),
                                    stb)

    return Shell


@contextlib.contextmanager
def session(workdir: Path, *, quick: bool):
    """An IPython shell to execute notebooks in (`execute`), in ``workdir`` with
    ``MREL_NOTEBOOK_QUICK`` set for ``quick``. The process's global changes are undone on exit:
    the working directory and environment, matplotlib's backend and rcParams, the display and
    exception hooks, standard output and error, the builtins IPython adds."""
    import matplotlib
    from traitlets.config import Config

    workdir = Path(workdir)
    (workdir / "ipython").mkdir(parents=True, exist_ok=True)
    saved_env = {k: os.environ.get(k) for k in (QUICK_ENV, "IPYTHONDIR")}
    saved_cwd, saved_rc = os.getcwd(), matplotlib.rcParams.copy()
    backend = matplotlib.get_backend()
    hooks = (sys.displayhook, sys.excepthook, sys.stdout, sys.stderr)
    before = set(vars(builtins))
    os.environ[QUICK_ENV] = "1" if quick else "0"
    os.environ["IPYTHONDIR"] = str(workdir / "ipython")  # nothing written to ~/.ipython
    os.chdir(workdir)
    Shell = _shell_class()
    try:
        # Plain tracebacks in the stored outputs; the history in memory, not in a database
        # file that the working directory's removal would leave behind open.
        shell = Shell.instance(colors="nocolor",
                               config=Config({"HistoryManager": {"enabled": False}}))
        yield shell
    finally:
        Shell.clear_instance()
        sys.displayhook, sys.excepthook, sys.stdout, sys.stderr = hooks
        for k in set(vars(builtins)) - before:
            vars(builtins).pop(k, None)
        import matplotlib.pyplot as plt

        plt.close("all")
        plt.switch_backend(backend)
        matplotlib.rcParams.update(saved_rc)
        os.chdir(saved_cwd)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def execute(shell, nb) -> BaseException | None:
    """Execute the code cells of ``nb`` in ``shell``, in order, from an empty namespace,
    replacing each one's outputs and execution count; stops at the first failing cell (the
    cells after it are left without outputs). Returns its exception, or None."""
    import matplotlib

    shell.reset(new_session=False)  # the namespace of `%reset -f`: empty
    import matplotlib.pyplot as plt

    plt.close("all")
    matplotlib.rcdefaults()  # no figure style carried over from a notebook run before
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    saved = sys.stdout, sys.stderr
    sys.stdout = _Stream("stdout", lambda: shell.cell_outputs)
    sys.stderr = _Stream("stderr", lambda: shell.cell_outputs)
    try:
        for count, cell in enumerate((c for c in nb.cells if c.cell_type == "code"), start=1):
            shell.cell_outputs, shell.cell_count = _CellOutputs(), count
            # As a kernel runs a cell: in the history (a trailing semicolon is read from there),
            # under the execution count it is stored with (so `_3` is cell 3's result).
            shell.execution_count = count
            result = shell.run_cell(cell.source, store_history=True)
            cell.execution_count = count
            cell.outputs = shell.cell_outputs.finished()
            error = result.error_before_exec or result.error_in_exec
            if error is not None:
                return error
    finally:
        sys.stdout, sys.stderr = saved
    return None


def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("mrel_jax", "jax", "numpy", "matplotlib"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def run_one(src: Path, dst: Path, *, quick: bool) -> int:
    """Execute ``src`` in this process and write it with its outputs to ``dst``; 0 if every cell
    ran, 1 if one failed (``dst`` then holds the run up to the failing cell)."""
    import nbformat

    nb = nbformat.read(src, as_version=4)
    with tempfile.TemporaryDirectory(prefix="mrel_nb_") as work:
        with session(Path(work), quick=quick) as shell:
            t0 = time.perf_counter()
            error = execute(shell, nb)
            seconds = time.perf_counter() - t0
    nb.metadata["mrel_jax"] = {
        "refresh_command": COMMAND,
        "quick": quick,
        "seconds": round(seconds, 1),
        "cells_sha256": cells_digest(nb),
        "summary_sha256": summary_digest() if SUMMARY.exists() else None,
        "versions": _versions(),
    }
    nb.metadata.setdefault("language_info", {}).update(name="python",
                                                       version=platform.python_version())
    nbformat.validate(nb)
    nbformat.write(nb, dst)
    if error is not None:
        print(f"{src.name}: {type(error).__name__}: {error}", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------- command line


def _summary_line(path: Path) -> str:
    import nbformat

    nb = nbformat.read(path, as_version=4)
    figures = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
                  for o in c.outputs)
    return f"{figures} figures, {nb.metadata['mrel_jax']['seconds']:.0f} s"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n\n")[0])
    p.add_argument("notebooks", nargs="*", type=Path,
                   help="notebooks to refresh (default: every notebooks/*.ipynb)")
    p.add_argument("--quick", action="store_true",
                   help=f"reduced size ({QUICK_ENV}=1); needs --out: quick outputs are never "
                        "stored in the repository")
    p.add_argument("--out", type=Path, help="write the executed copies here instead of in place")
    p.add_argument("--timeout", type=float, default=3600.0,
                   help="seconds per notebook before its process is stopped (default 3600)")
    p.add_argument("--_child", nargs=3, metavar=("SRC", "DST", "QUICK"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._child:
        src, dst, quick = args._child
        return run_one(Path(src), Path(dst), quick=quick == "1")
    if args.quick and args.out is None:
        p.error("--quick needs --out (the repository stores full-size runs only)")
    paths = args.notebooks or sorted(NOTEBOOK_DIR.glob("*.ipynb"))
    missing = [str(x) for x in paths if not Path(x).is_file()]
    if missing:
        p.error(f"no such notebook: {', '.join(missing)}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    failed = []
    with tempfile.TemporaryDirectory(prefix="mrel_refresh_") as tmp:
        for path in paths:
            path = Path(path).resolve()
            run_path = Path(tmp) / path.name
            print(f"{path.name}: running ({'quick' if args.quick else 'full size'}) ...",
                  flush=True)
            t0 = time.perf_counter()
            cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(path),
                   str(run_path), "1" if args.quick else "0"]
            try:
                rc = subprocess.run(cmd, timeout=args.timeout).returncode
            except subprocess.TimeoutExpired:
                rc = f"stopped after {args.timeout:.0f} s"
            wall = time.perf_counter() - t0
            if rc == 0:
                target = (args.out / path.name) if args.out is not None else path
                staged = target.with_name(f".{target.name}.partial")
                staged.write_bytes(run_path.read_bytes())
                os.replace(staged, target)  # a reader never sees a half-written notebook
                print(f"{path.name}: stored in {target} ({_summary_line(target)}; "
                      f"{wall:.0f} s with the process start)", flush=True)
            else:
                kept = None
                if run_path.exists():
                    kept = Path(tempfile.mkdtemp(prefix="mrel_refresh_failed_")) / path.name
                    kept.write_bytes(run_path.read_bytes())
                print(f"{path.name}: FAILED ({rc if isinstance(rc, str) else f'exit {rc}'}); "
                      f"the stored copy is unchanged"
                      + (f"; the failed run is in {kept}" if kept else ""), flush=True)
                failed.append(path.name)
    if failed:
        print(f"not refreshed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
