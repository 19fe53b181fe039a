"""Types, and the PRNG key argument, shared across stages."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

# The progress protocol of every long loop in the package: ``progress(done, total, note)``,
# called after each step (an optimiser step, a Monte Carlo chunk). The library never prints;
# the application (``mrel_jax.app.progress``) draws it.
Progress = Callable[[int, int, str], None]


def as_key(key):
    """The PRNG key of a ``key`` argument: a jax PRNG key (new-style or a raw uint32 (2,) key),
    an int seed, or None (key 0); anything else is a ValueError naming the argument."""
    if key is None:
        return jax.random.key(0)
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return jax.random.key(int(key))
    if isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                                       or (key.dtype == jnp.uint32 and key.shape == (2,))):
        return key
    raise ValueError(f"key: must be a jax PRNG key (jax.random.key(seed)) or an int seed, got {key!r}")
