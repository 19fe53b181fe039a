"""Strict test configuration: float64 on, silent rank promotion is an error; one persistent
compilation cache for the whole run.

The cache is a temporary directory made by the first pytest process (the controller when
pytest-xdist runs the suite on several workers) and named in the environment, so the workers, the
subprocesses the tests start (the command line, Dask workers, the bench's children) and this
process all read back what any of them compiled. Most of the suite's time is XLA compiling the planner
and the Monte Carlo kernels for the same small task; with the cache each is compiled about once.
It is removed when the run ends; nothing is written to ``~/.cache``.
"""

import gc
import os
import shutil
import tempfile

# Before the first XLA client exists (this process) and inherited by every child: XLA:CPU's
# loop emitters at backend optimisation level 0 compile the suite's programs about 3x faster
# (the gradient's program: 7.0 s -> 2.1 s); test sizes are small, so their run time does not
# matter. `tests/test_compiler_flags.py` checks that the default flags give the same numbers.
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import mrel_jax  # noqa: E402,F401

CACHE_ENV = "MREL_TEST_XLA_CACHE"
_OWNED = []  # the cache directory, if this process made it


def pytest_configure(config):
    path = os.environ.get(CACHE_ENV)
    if not path:
        path = tempfile.mkdtemp(prefix="mrel_test_xla_")
        _OWNED.append(path)
        os.environ[CACHE_ENV] = path
    # Children: JAX reads these at import; the command line reads MREL_JAX_CACHE (without
    # --no-cache), so a subprocess's run never falls back to ~/.cache.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["MREL_JAX_CACHE"] = path
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def pytest_unconfigure(config):
    for path in _OWNED:
        shutil.rmtree(path, ignore_errors=True)


_LAST = {"group": None}  # the xdist group of the test file this process ran last


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs(request):
    """Drop this process's compiled programs when a test file of another group starts (every
    file is its own group but those that share `small_experiment`, which keep its programs).
    Every XLA:CPU executable holds a few memory mappings for as long as its jitted function's
    cache keeps it, and the suite in one process compiled enough of them to reach the kernel's
    limit (vm.max_map_count, 65530; ~2,900 mappings per file): the next compile then crashed
    inside XLA (SIGSEGV or SIGABRT in the tracking optimum's first test). A program a later
    group needs again is read back from the persistent cache."""
    group = _group(request.module.__name__)
    if _LAST["group"] not in (None, group):
        jax.clear_caches()
        gc.collect()
    _LAST["group"] = group
    yield


# Test files that share `small_experiment` run on the same xdist worker, one after the other
# without releasing their programs (the notebooks rerun much of the small run's pipeline); every
# other file is a group of its own (loadfile's placement, so module fixtures are computed once).
_SHARED_RUN_FILES = {"test_cli", "test_optimize", "test_notebooks", "test_report",
                     "test_experiment"}


# The groups that take longest first (measured with --durations): pyproject.toml turns off
# xdist's own order (by number of tests), so the groups are handed out in this order and a long
# one never starts last, leaving the other worker idle. The rest follow in file order.
_LONGEST_FIRST = ["workflows:urdf_preset", "workflows:dh_preset", "workflows:urdf_file",
                  "small_experiment", "test_free_path", "test_study", "test_bench",
                  "test_driver", "test_tracking_optimum", "test_rare_events",
                  "test_soft_reliability", "test_compiler_flags"]


def _group(module_name: str) -> str:
    return "small_experiment" if module_name in _SHARED_RUN_FILES else module_name


def _item_group(item) -> str:
    """test_workflows runs one child process per arm (its module fixture starts each arm's row
    the first time one of its cells is asked for): one group per arm, so the rows run on both
    workers at once."""
    if item.module.__name__ == "test_workflows":
        cell = getattr(getattr(item, "callspec", None), "params", {}).get("cell")
        return f"workflows:{item.module.arm_of(cell or 'infeasible_allowed')}"
    return _group(item.module.__name__)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    rank = {g: i for i, g in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(_item_group(item), len(rank)))  # stable
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_item_group(item)))


@pytest.fixture(scope="session")
def small_experiment(tmp_path_factory):
    """The suite's one end-to-end run: ``mrel-jax reproduce -q`` on `_oracles.SMALL_TOML`
    through `cli.main`, in this process. Returns ``out`` (the run's directory), ``summary``
    (summary.json), ``stdout``, ``stderr``, ``record`` (the `experiment.Record` the command
    rendered) and ``config`` (the TOML file). Tests must not write into ``out``."""
    import contextlib
    import io
    import json
    import types

    import mrel_jax.experiment
    from mrel_jax.app import cli
    from _oracles import SMALL_TOML

    cfg = tmp_path_factory.mktemp("cfg") / "small.toml"
    cfg.write_text(SMALL_TOML)
    out = tmp_path_factory.mktemp("run") / "out"
    captured = {}
    real_run = mrel_jax.experiment.run

    def capture(*args, **kwargs):
        captured["record"] = real_run(*args, **kwargs)
        return captured["record"]

    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mrel_jax.experiment, "run", capture)
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            rc = cli.main(["reproduce", "--config", str(cfg), "--out", str(out), "--no-cache",
                           "-q"])
    assert rc == 0, stderr.getvalue()
    return types.SimpleNamespace(out=out, summary=json.loads((out / "summary.json").read_text()),
                                 stdout=stdout.getvalue(), stderr=stderr.getvalue(),
                                 record=captured["record"], config=cfg)
