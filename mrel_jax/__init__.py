"""mrel_jax: differentiable motion reliability of redundant manipulators, in JAX.

float64 is switched on at import (``jax_enable_x64``): the Monte Carlo tails and the finite-
difference checks need it. To work in float32, cast a robot with ``robot.astype(jnp.float32)``
and pass float32 arrays; see the README for what that costs in accuracy.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import (  # noqa: E402
    errors,
    geometry,
    indexes,
    objective,
    optimize,
    planning,
    reliability,
    robots,
    soft_reliability,
    tasks,
)
from .errors import FunctionErrorModel, QuadraticErrorModel  # noqa: E402
from .optimize import make_problem, optimise  # noqa: E402
from .planning import plan_path  # noqa: E402
from .tasks import Task  # noqa: E402
from .kinematics import (  # noqa: E402
    ee_position,
    fk_and_jacobian,
    forward_kinematics,
    geometric_jacobian,
    link_frames,
)
from .robot import DHRobot  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "DHRobot",
    "Task",
    "QuadraticErrorModel",
    "FunctionErrorModel",
    "plan_path",
    "make_problem",
    "optimise",
    "robots",
    "tasks",
    "geometry",
    "planning",
    "errors",
    "indexes",
    "objective",
    "optimize",
    "reliability",
    "soft_reliability",
    "forward_kinematics",
    "geometric_jacobian",
    "fk_and_jacobian",
    "link_frames",
    "ee_position",
]
