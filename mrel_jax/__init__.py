"""mrel_jax: differentiable motion reliability of redundant manipulators, in JAX.

The stages, in the order data flows (docs/design.md draws them, with the data between them):
``arm`` (robot descriptions: DH tables, URDF chains, presets; kinematics) -> ``motion`` (task
kinds, planning, constraints) -> ``accuracy`` (joint errors, indexes, objective) -> ``optimize``
(the paper's procedure, gradient descent, the one optimiser loop ``minimize``) ->
``reliability`` (draws, Monte Carlo, Gaussian ball, rare events) -> ``beyond`` (soft
reliability, tracking optimum, free path and its bound, explanations); ``experiment`` runs them
all (``run(config) -> Record``) and ``study`` evaluates an experiment over a grid of parameters
in batches. The command line, configuration files, report, benchmarks and the study's storage
and scheduling live in ``mrel_jax.app``, which the library never imports.

Where to add a task kind (``motion.tasks``), a robot description (``arm.robots``, ``arm.urdf``),
an error model (``accuracy.joint_errors``), a rare-event method (``reliability.rare_events``,
the ``Method`` protocol) or a stage of the experiment: docs/design.md, "Where to add things".

float64 is switched on at import (``jax_enable_x64``): the Monte Carlo tails and the finite-
difference checks need it. Nothing else happens at import (no JAX listener, no environment
variable). To work in float32, cast a robot with ``robot.astype(jnp.float32)`` and pass float32
arrays; see the README for what that costs in accuracy.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import accuracy, arm, beyond, motion, reliability  # noqa: E402
from . import experiment, optimize, study  # noqa: E402
from .accuracy.joint_errors import FunctionErrorModel, QuadraticErrorModel  # noqa: E402
from .arm import robots  # noqa: E402
from .arm.kinematics import (  # noqa: E402
    ee_position,
    fk_and_jacobian,
    forward_kinematics,
    geometric_jacobian,
    link_frames,
)
from .arm.robot import Chain, DHRobot  # noqa: E402
from .compilation_cache import enable_compilation_cache  # noqa: E402
from .motion import tasks  # noqa: E402
from .motion.planning import PlanSettings, plan, plan_path  # noqa: E402
from .motion.tasks import Task  # noqa: E402
from .optimize import make_problem  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    # stages
    "arm", "motion", "accuracy", "optimize", "reliability", "beyond", "experiment", "study",
    # the modules users reach most, also at the top level
    "robots", "tasks",
    # types and functions
    "DHRobot", "Chain", "Task", "QuadraticErrorModel", "FunctionErrorModel", "PlanSettings",
    "plan", "plan_path", "make_problem",
    "forward_kinematics", "geometric_jacobian", "fk_and_jacobian", "link_frames", "ee_position",
    "enable_compilation_cache",
]
