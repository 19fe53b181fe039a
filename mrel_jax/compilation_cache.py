"""JAX's persistent compilation cache for mrel_jax's programs, as the command line uses it.

`enable_compilation_cache()` switches it on in this process (never on import): the directory
``$MREL_JAX_CACHE`` if set, else ``~/.cache/mrel_jax/xla`` (`cache_dir`), every program kept
however fast it compiled (`MIN_COMPILE_S`). A notebook or script that calls it first reads back
what an earlier run (``mrel-jax reproduce`` included) compiled: a restarted kernel runs warm.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "MREL_JAX_CACHE"
# Every compilation is cached, the tiny ones too: a warm run of the default job reads its 294
# programs in about 5 s, and with the 267 programs under 0.5 s left out it compiled them again
# (14-19 s of compiling, 67-87 s of stages against 59-60 s; 6.2 MB of cache against 5.0 MB;
# docs/performance.md §6).
MIN_COMPILE_S = 0.0


def cache_dir() -> Path:
    """``$MREL_JAX_CACHE`` if set, else ``~/.cache/mrel_jax/xla``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mrel_jax" / "xla"


def enable_compilation_cache(path: str | Path | None = None) -> Path:
    """Switch on JAX's persistent compilation cache in ``path`` (default `cache_dir`) for this
    process and return the directory (created if missing)."""
    import jax

    path = cache_dir() if path is None else Path(path).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path


__all__ = ["CACHE_ENV", "MIN_COMPILE_S", "cache_dir", "enable_compilation_cache"]
