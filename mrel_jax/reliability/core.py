"""The reliability package's public names under the module name ``core``, for code that imports
``mrel_jax.reliability.core`` (the stored notebooks do, and change only when they are executed
again by ``notebooks/refresh.py``). New code imports ``mrel_jax.reliability``; the functions
live in `draws`, `kernels`, `driver` and `statistics`."""

from . import *  # noqa: F401,F403 (the package is initialised before its submodules)
from . import __all__  # noqa: F401
