"""Motion reliability (eq. 1-3): the probability that the position error stays under a
threshold along the whole path, with its interval.

Modules, from the draws to the summaries:
  * `draws`: standard normals (Box-Muller), the three error models (``SAMPLINGS``);
  * `kernels`: pure, jittable maps from fixed draws to per-run maxima (exact or linearised);
  * `driver`: the one chunked Monte Carlo driver (`run_chunks`) and the estimators on it
    (`monte_carlo`, `measure_path`, `study`, `multi_index`);
  * `statistics`: Clopper-Pearson intervals, curves, densities, matched thresholds, McNemar;
  * `gaussian_ball`: the white-noise linearised reliability without sampling (the per-cycle
    covariance, the sphere quadrature, the path reliability);
  * `rare_events`: failure probabilities far below what plain Monte Carlo resolves;
  * `bounds`: what holds in every configuration: the largest possible error
    (`max_possible_error_m`), the joints' lever arms, an upper bound on a failure probability.

The public names of the first four are re-exported here (``mrel_jax.reliability.monte_carlo``).
"""

from . import bounds, draws, driver, gaussian_ball, kernels, rare_events, statistics
from .bounds import max_possible_error_m
from .draws import SAMPLINGS, sample_joint_errors, standard_normal_draws
from .driver import (
    MonteCarloResult,
    MultiIndexResult,
    arm_dtype,
    measure_path,
    monte_carlo,
    multi_index,
    study,
)
from .kernels import INDEX_NAMES, INDEX_UNITS, max_index_errors, max_position_error
from .statistics import (
    MatchedThreshold,
    PairedComparison,
    clopper_pearson,
    curve_thresholds,
    matched_threshold,
    max_error_density,
    mcnemar,
    reliability_curve,
)

__all__ = [
    "bounds", "draws", "driver", "gaussian_ball", "kernels", "rare_events", "statistics",
    "INDEX_NAMES", "INDEX_UNITS", "SAMPLINGS", "MatchedThreshold", "MonteCarloResult",
    "MultiIndexResult", "PairedComparison", "clopper_pearson", "curve_thresholds",
    "arm_dtype", "matched_threshold", "max_error_density", "max_index_errors",
    "max_position_error", "max_possible_error_m", "mcnemar",
    "measure_path", "monte_carlo", "multi_index", "reliability_curve", "sample_joint_errors",
    "standard_normal_draws", "study",
]
