"""Types shared across stages."""

from __future__ import annotations

from typing import Callable

# The progress protocol of every long loop in the package: ``progress(done, total, note)``,
# called after each step (an optimiser step, a Monte Carlo chunk). The library never prints;
# the application (``mrel_jax.app.progress``) draws it.
Progress = Callable[[int, int, str], None]
