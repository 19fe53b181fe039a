"""Long paths: the gradient of a 1600-cycle path finishes, and the chunked pseudo-inverse that
makes it finish gives the unchunked one's numbers.

jaxlib 0.10's LAPACK kernels split a large batch over XLA:CPU's intra-op thread pool and block
their own pool thread until the pieces finish; when as many such calls run at once as the pool
has threads, the program never finishes (docs/performance.md, §9). The gradient of a path of more
than about 800 cycles had such calls (the force index's damped pseudo-inverse batched over the
path's rows) and hung in a third to most of the processes on a two-core machine. The run is in a
child process with a timeout, so a hang fails this file instead of freezing the suite; the
compiled program is also checked for LAPACK calls that jaxlib would split, which catches the
hazard every time, not only when the threads happen to race.
"""

import json
import math
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mrel_jax import optimize, tasks
from mrel_jax.arm import geometry
from mrel_jax.arm.kinematics import geometric_jacobian
from mrel_jax.arm.robots import paper_arm

WHICH = ("tracking", "angle", "velocity", "torque")

CHILD = textwrap.dedent("""
    import json, re, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from mrel_jax import optimize, tasks
    from mrel_jax.arm.robots import paper_arm

    cycles, calls = int(sys.argv[1]), int(sys.argv[2])
    t = tasks.paper_task()
    problem = optimize.make_problem(
        paper_arm(), t.replace(duration_s=cycles * t.dt_s, accel_time_s=cycles * t.dt_s / 4))
    args = (problem, jnp.zeros(cycles), jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(100.0))
    compiled = optimize._loss_and_grad.lower(
        *args, which=("tracking", "angle", "velocity", "torque"), per_joint=False).compile()
    # Each LAPACK call of the program: the routine, the shape that sets its cost, left-sided.
    lapack = []
    for line in compiled.as_text().splitlines():
        m = re.search(r'custom_call_target="(lapack_[a-z0-9_]+)"', line)
        if m:
            # The operands' shapes; a triangular solve's cost is set by its right-hand sides.
            ops = re.search(r"operand_layout_constraints=\\{(.*?)\\}, [a-z_]+=", line).group(1)
            shapes = [[int(d) for d in x.split(",") if d]
                      for x in re.findall(r"[a-z0-9]+\\[([0-9,]*)\\]", ops)]
            dims = shapes[1] if "trsm" in m.group(1) else shapes[0]
            left = "side = 76" in line  # 'L'
            lapack.append([m.group(1), dims, left])
    for _ in range(calls):
        (loss, _), grad = jax.block_until_ready(compiled(*args))
    print(json.dumps({"loss": float(loss), "grad_finite": bool(jnp.all(jnp.isfinite(grad))),
                      "grad_norm": float(jnp.linalg.norm(grad)), "lapack": lapack}))
""")


def _splits(name, dims, left):
    """Whether jaxlib 0.10 splits this LAPACK call over the thread pool
    (jaxlib/cpu/lapack_kernels.cc: GetLapackBatchChunkSize, the kernels' cost estimates)."""
    batch, (r, c) = math.prod(dims[:-2]), dims[-2:]
    if "trsm" in name:
        cost = r * c * (r if left else c)
    elif "potrf" in name:
        cost = r ** 3 // 3
    else:  # any other routine: no batch past one chunk
        return batch > geometry.LAPACK_ROWS
    return batch > math.ceil(2e5 / cost)


def test_split_rule_flags_the_unchunked_pseudo_inverse():
    # The rule the check below applies, on the calls of the gradient before the chunking (1600
    # rows: the factor and the solves with 6 and 7 right-hand sides) and after it.
    assert _splits("lapack_dtrsm_ffi", [1600, 6, 7], True)
    assert _splits("lapack_dtrsm_ffi", [1600, 6, 6], True)
    assert not _splits("lapack_dpotrf_ffi", [1600, 6, 6], True)  # cheap: splits past 2778
    assert _splits("lapack_dtrsm_ffi", [795, 6, 7], True)
    assert not _splits("lapack_dtrsm_ffi", [794, 6, 7], True)
    for dims in ([geometry.LAPACK_ROWS, 6, 7], [geometry.LAPACK_ROWS, 6, 6]):
        assert not _splits("lapack_dtrsm_ffi", dims, True)


def test_gradient_of_a_1600_cycle_path_finishes():
    # Before the chunking, about a third of such processes hung on a two-core machine (more with
    # XLA's default flags: 16 of 19 with three calls each). The run is the backstop; the check of
    # the compiled program below catches a regression every time.
    cycles, calls = 1600, 12
    try:
        out = subprocess.run([sys.executable, "-c", CHILD, str(cycles), str(calls)],
                             capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the gradient of a {cycles}-cycle path did not finish in 240 s (a hang: "
                    "docs/performance.md §9)")
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["grad_finite"] and result["grad_norm"] > 0
    assert np.isfinite(result["loss"])
    assert result["lapack"], "expected the chunked pseudo-inverse's LAPACK calls"
    split = [call for call in result["lapack"] if _splits(*call)]
    assert not split, f"LAPACK calls jaxlib would split over the thread pool: {split}"


# --------------------------------------------------------------------------- the same numbers


def _unchunked(J, damping):
    return jax.vmap(geometry.damped_pinv, in_axes=(0, None))(J, damping)


# One call; two chunks, the second filled up by one row; two chunks. The unchunked gradient's
# calls split past 794 rows (and may hang), so the comparison stays below.
@pytest.mark.parametrize("rows", [20, 513, 790])
def test_chunked_pseudo_inverse_is_the_vmapped_one(rows):
    robot = paper_arm()
    rng = np.random.default_rng(rows)
    q = rng.uniform(-np.pi, np.pi, (rows, robot.n))
    q[:3, 4] = 0.0  # wrist aligned: rank-deficient J
    J = jax.vmap(geometric_jacobian, in_axes=(None, 0))(robot, jnp.asarray(q))
    w = jnp.asarray(rng.normal(size=(rows, robot.n, 6)))
    # Each matrix goes through the same LAPACK routines: the same bits.
    for damping in (1e-4, 1e-2):
        np.testing.assert_array_equal(np.asarray(geometry.damped_pinv_rows(J, damping)),
                                      np.asarray(_unchunked(J, damping)))

    def loss(f):
        return lambda J: jnp.sum(jnp.sin(f(J, 1e-4)) * w)

    # Through a reduction XLA may fuse differently around the chunks: the same to rounding.
    a, ga = jax.jit(jax.value_and_grad(loss(geometry.damped_pinv_rows)))(J)
    b, gb = jax.jit(jax.value_and_grad(loss(_unchunked)))(J)
    assert float(a) == pytest.approx(float(b), rel=1e-14)
    assert np.all(np.isfinite(np.asarray(ga)))
    np.testing.assert_allclose(np.asarray(ga), np.asarray(gb), rtol=1e-13, atol=1e-13)


def test_long_path_gradient_is_the_unchunked_gradient(monkeypatch):
    # The paper task stretched to 700 cycles (two chunks of 350 rows; unchunked, no call splits
    # yet): value and gradient of the optimiser's loss with the chunked pseudo-inverse, and the
    # same program traced with the one batched call patched in. Paths of up to LAPACK_ROWS
    # rows, the paper's 400 cycles among them, compile the one batched call as before.
    cycles = 700
    t = tasks.paper_task()
    problem = optimize.make_problem(
        paper_arm(), t.replace(duration_s=cycles * t.dt_s, accel_time_s=cycles * t.dt_s / 4))
    u = jnp.asarray(0.002 * np.sin(2 * np.pi * np.arange(cycles) / cycles))
    args = (jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(100.0))
    (loss, (z, pen)), g = optimize._loss_and_grad(problem, u, *args, which=WHICH,
                                                  per_joint=False)
    monkeypatch.setattr(geometry, "damped_pinv_rows", _unchunked)
    (loss_r, (z_r, pen_r)), g_r = jax.jit(
        lambda u: optimize._loss_and_grad.__wrapped__(problem, u, *args, which=WHICH,
                                                      per_joint=False))(u)
    # Compiled with XLA's default flags, the two agree to 2e-16 (loss) and 3e-16 of max |g|
    # (the gradient). With the suite's flags (optimisation level 0) rounding moves more: a change
    # of flags alone moves the loss by 7e-14 and the gradient by 4e-11 of max |g| (its last
    # cycles' entries, the torque terms' second differences over 0.05 s, amplify rounding).
    assert float(loss) == pytest.approx(float(loss_r), rel=1e-12)
    assert float(z) == pytest.approx(float(z_r), rel=1e-12)
    assert float(pen) == pytest.approx(float(pen_r), rel=1e-10, abs=1e-300)
    g, g_r = np.asarray(g), np.asarray(g_r)
    np.testing.assert_allclose(g, g_r, rtol=1e-10, atol=1e-9 * np.abs(g_r).max())
