"""The hazard behind the CI crash of the whole suite, and the release conftest.py relies on.

Every XLA:CPU executable holds memory mappings for as long as its jitted function's cache keeps
it; one process that compiles enough programs reaches ``vm.max_map_count`` and the next compile
crashes inside XLA. conftest.py drops the compiled programs after every test file with
``jax.clear_caches()``; this checks, in this process, that the mappings grow with the number of
distinct programs (the hazard is real) and that the release gives them back.
"""

import gc
import sys

import jax
import jax.numpy as jnp
import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="counts /proc/self/maps")

PROGRAMS = 60


def _mappings() -> int:
    with open("/proc/self/maps") as fh:
        return sum(1 for _ in fh)


def test_clear_caches_gives_back_the_mappings_of_compiled_programs():
    f = jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)
    f(jnp.ones(1)).block_until_ready()
    jax.clear_caches()
    gc.collect()
    before = _mappings()
    for n in range(2, 2 + PROGRAMS):  # a distinct shape: a distinct executable
        f(jnp.ones(n)).block_until_ready()
    grown = _mappings() - before
    assert grown >= 2 * PROGRAMS, grown  # each program holds mappings: the hazard
    jax.clear_caches()
    gc.collect()
    left = _mappings() - before
    assert left < 0.1 * grown, (grown, left)
