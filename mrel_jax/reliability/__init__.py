"""Motion reliability (eq. 1-3): Monte Carlo kernels and drivers, exact Gaussian-ball
probabilities, rare-event failure probabilities, interval statistics.

The Monte Carlo entry points are re-exported here (``mrel_jax.reliability.monte_carlo``)."""

from . import core, gaussian_ball, rare_events
from .core import (
    INDEX_NAMES,
    INDEX_UNITS,
    SAMPLINGS,
    MatchedThreshold,
    MonteCarloResult,
    MultiIndexResult,
    PairedComparison,
    clopper_pearson,
    curve_thresholds,
    matched_threshold,
    max_error_density,
    max_index_errors,
    max_position_error,
    mcnemar,
    measure_path,
    monte_carlo,
    multi_index,
    reliability_curve,
    sample_joint_errors,
    standard_normal_draws,
    study,
)

__all__ = [
    "core", "gaussian_ball", "rare_events",
    "INDEX_NAMES", "INDEX_UNITS", "SAMPLINGS", "MatchedThreshold", "MonteCarloResult",
    "MultiIndexResult", "PairedComparison", "clopper_pearson", "curve_thresholds",
    "matched_threshold", "max_error_density", "max_index_errors", "max_position_error", "mcnemar",
    "measure_path", "monte_carlo", "multi_index", "reliability_curve", "sample_joint_errors",
    "standard_normal_draws", "study",
]
