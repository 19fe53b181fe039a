"""The reliability package's public names under the module name ``core``, for code that imports
``mrel_jax.reliability.core`` (the stored notebooks do, and change only when they are executed
again by ``notebooks/refresh.py``). New code imports ``mrel_jax.reliability``; the functions
live in `draws`, `kernels`, `driver` and `statistics`."""

from .draws import SAMPLINGS, sample_joint_errors, standard_normal_draws  # noqa: F401
from .driver import (  # noqa: F401
    MonteCarloResult,
    MultiIndexResult,
    measure_path,
    monte_carlo,
    multi_index,
    study,
)
from .kernels import INDEX_NAMES, INDEX_UNITS, max_index_errors, max_position_error  # noqa: F401
from .statistics import (  # noqa: F401
    MatchedThreshold,
    PairedComparison,
    clopper_pearson,
    curve_thresholds,
    matched_threshold,
    max_error_density,
    mcnemar,
    reliability_curve,
)
