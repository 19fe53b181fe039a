"""Strict test configuration: float64 on, silent rank promotion is an error; one persistent
compilation cache for the whole run.

The cache is a temporary directory made by the first pytest process (the controller when
pytest-xdist runs the suite on several workers) and named in the environment, so the workers, the
subprocesses the tests start (the command line, notebook kernels, Dask workers) and this process
all read back what any of them compiled. Most of the suite's time is XLA compiling the planner
and the Monte Carlo kernels for the same small task; with the cache each is compiled about once.
It is removed when the run ends; nothing is written to ``~/.cache``.
"""

import gc
import os
import shutil
import tempfile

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
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.1"
    os.environ["MREL_JAX_CACHE"] = path
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


def pytest_unconfigure(config):
    for path in _OWNED:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def xla_cache_dir():
    """The run's persistent compilation cache (for tests that hand it to a child explicitly)."""
    return os.environ[CACHE_ENV]


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop this process's compiled programs after each test file. Every XLA:CPU executable
    holds a few memory mappings for as long as its jitted function's cache keeps it, and the
    suite in one process compiled enough of them to reach the kernel's limit (vm.max_map_count,
    65530; ~2,900 mappings per file): the next compile then crashed inside XLA (SIGSEGV or
    SIGABRT in the tracking optimum's first test). A program a later file needs again is read
    back from the persistent cache."""
    yield
    jax.clear_caches()
    gc.collect()
