"""mrel_jax: differentiable motion reliability of redundant manipulators, in JAX.

The stages, in the paper's order (each a module; docs/design.md draws them):
robot, robots, kinematics -> tasks, planning -> joint_errors -> indexes, objective -> optimize
-> reliability, gaussian_ball -> soft_reliability, free_path, explain; `experiment` runs them
all. The command line, configuration files, report and benchmarks live in `mrel_jax.app`, which
the library never imports.

float64 is switched on at import (``jax_enable_x64``): the Monte Carlo tails and the finite-
difference checks need it. To work in float32, cast a robot with ``robot.astype(jnp.float32)``
and pass float32 arrays; see the README for what that costs in accuracy.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import (  # noqa: E402
    experiment,
    explain,
    free_path,
    gaussian_ball,
    geometry,
    indexes,
    joint_errors,
    kinematics,
    objective,
    optimize,
    planning,
    reliability,
    robots,
    soft_reliability,
    tasks,
)
from .joint_errors import FunctionErrorModel, QuadraticErrorModel  # noqa: E402
from .kinematics import (  # noqa: E402
    ee_position,
    fk_and_jacobian,
    forward_kinematics,
    geometric_jacobian,
    link_frames,
)
from .optimize import make_problem  # noqa: E402
from .planning import PlanSettings, plan, plan_path  # noqa: E402
from .robot import DHRobot  # noqa: E402
from .tasks import Task  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "DHRobot",
    "Task",
    "QuadraticErrorModel",
    "FunctionErrorModel",
    "PlanSettings",
    "plan",
    "plan_path",
    "make_problem",
    "forward_kinematics",
    "geometric_jacobian",
    "fk_and_jacobian",
    "link_frames",
    "ee_position",
    "experiment",
    "explain",
    "free_path",
    "gaussian_ball",
    "geometry",
    "indexes",
    "joint_errors",
    "kinematics",
    "objective",
    "optimize",
    "planning",
    "reliability",
    "robots",
    "soft_reliability",
    "tasks",
]
