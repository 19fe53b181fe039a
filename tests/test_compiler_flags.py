"""The suite compiles with XLA:CPU's loop emitters at backend optimisation level 0
(`conftest.TEST_XLA_FLAGS`, chosen for compile time); users, `mrel-jax bench` and the main job
compile with XLA's defaults. This checks that the two give the same numbers: kinematics, the
planner, a reverse-mode derivative and the Monte Carlo kernel computed here and in a child
process with the suite's flags removed, compared to rounding."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from conftest import TEST_XLA_FLAGS

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from mrel_jax.motion import planning, tasks
    from mrel_jax import reliability as rel
    from mrel_jax.arm.kinematics import forward_kinematics, geometric_jacobian
    from mrel_jax.arm.robots import paper_arm

    robot = paper_arm()
    rng = np.random.default_rng(7)
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (64, robot.n)))
    q0 = np.deg2rad([-50.0, -170.0, 150.0, -60.0, 130.0, 170.0, 0.0])
    task = tasks.task_to_configuration(robot, q0, q0 + np.deg2rad([5, -4, 6, -5, 4, 3, 2]),
                                       duration_s=1.2, accel_time_s=0.3, dt_s=0.05)
    draws = jnp.asarray(rng.standard_normal((40, task.cycles + 1, robot.n)))

    # One program, one compile per flag set: kinematics, the planner, a reverse-mode
    # derivative through the chain (the planner's and Z's use the same rules) and the
    # Monte Carlo kernel.
    @jax.jit
    def everything(q, draws):
        path = planning.plan_path(robot, task, 0.02, check=False)
        return {"fk": jax.vmap(lambda x: forward_kinematics(robot, x))(q),
                "jac": jax.vmap(lambda x: geometric_jacobian(robot, x))(q),
                "path": path.q,
                "dfk": jax.grad(lambda x: jnp.sum(forward_kinematics(robot, x)[:3, 3] ** 2))(q[0]),
                "max_error": rel.max_position_error(robot, path.q, jnp.full(path.q.shape, 1e-3),
                                                    draws)}

    result = {k: np.asarray(v).tolist() for k, v in everything(q, draws).items()}
""")


def _here() -> dict:
    scope = {}
    exec(SCRIPT, scope)
    return json.loads(json.dumps(scope["result"]))


def _child(xla_flags: str) -> dict:
    env = {**os.environ, "XLA_FLAGS": xla_flags}
    # The persistent cache keys on the flags, but a separate cache keeps this honest.
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    code = SCRIPT + "json.dump(result, sys.stdout)\n"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_default_xla_flags_give_the_suites_numbers():
    suite = os.environ["XLA_FLAGS"]
    assert TEST_XLA_FLAGS in suite
    default = suite.replace(TEST_XLA_FLAGS, "").strip()
    a, b = _here(), _child(default)
    for name in a:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.shape == y.shape, name
        assert np.all(np.isfinite(x)), name
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, err_msg=name)
