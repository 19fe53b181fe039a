"""The README's Python blocks, run as written, one after another in one namespace, in a child
process with a timeout (a hang fails the test), from a directory holding the files they name:
``my_arm.urdf`` (a shipped arm's file with its base and flange links named as the README names
them) and ``joints.csv`` (the waypoints task's planned joint path, written as a user's tool
would). Only ``experiment.run`` of the whole paper experiment is replaced by a stand-in that
checks its arguments: the full run is the command line's, tested on its own."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)

PRELUDE = r'''
import numpy as np
import mrel_jax as mj
from mrel_jax import experiment
from mrel_jax.motion import tasks, trajectory

calls = []
def stand_in(config, progress=None, **kwargs):
    assert isinstance(config, experiment.Config) and progress == "text"
    calls.append(config)
    return "record"
experiment.run = stand_in

# joints.csv: the README's waypoints task, planned, at the arm's own dt.
robot = mj.robots.paper_arm()
q0 = np.radians([-50, -170, 150, -60, 130, 170, 0])
start = np.asarray(mj.forward_kinematics(robot, q0))[:3, 3]
task = tasks.waypoints_task(robot, q0, [start + [0.3, 0, 0], start + [0.3, 0.3, 0]],
                            durations_s=[4.0, 4.0], dwell_s=1.0)
planned = mj.plan_path(robot, task, 0.0, mode="closed")
trajectory.write_joint_csv("joints.csv", np.asarray(planned.t), np.asarray(planned.q))
del robot, q0, start, task, planned
'''

CHECKS = r'''
assert calls and calls[0].robot.name == "paper_arm_standard"
assert path.q.shape == (task.cycles + 1, 7) and task.cycles == 180
assert isinstance(arm, mj.Chain) and np.all(np.isfinite(np.asarray(g)))
assert np.all(np.isfinite(np.asarray(dx_dd)))
assert mc.runs == 500 and 0.0 <= float(mc.reliability[0]) <= 1.0
print("snippets ok")
'''


def test_readme_python_blocks_run_as_written(tmp_path):
    assert len(BLOCKS) == 3, "the README's Python blocks changed: update this test's files"
    urdf = (ROOT / "mrel_jax" / "arm" / "data" / "panda.urdf").read_text()
    (tmp_path / "my_arm.urdf").write_text(urdf.replace('"panda_link0"', '"base"')
                                          .replace('"panda_link8"', '"flange"'))
    code = PRELUDE + "\n".join(BLOCKS) + CHECKS
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0 and "snippets ok" in proc.stdout, proc.stderr[-3000:]


def test_the_renamed_aliases_are_gone_and_their_targets_exist():
    """README "Renamed": each old name is gone, and the name it became is there."""
    import importlib

    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Renamed"):text.index("## Dependencies")]
    pairs = re.findall(r"`([\w.]+)` is `([\w.]+)`", section)
    assert len(pairs) == 5
    for old, new in pairs:
        mod, name = old.rsplit(".", 1)
        old_mod = importlib.import_module({"soft_reliability": "mrel_jax.beyond.soft_reliability",
                                           "free_path_bound": "mrel_jax.beyond.free_path_bound",
                                           "rare_events": "mrel_jax.reliability.rare_events"}[mod])
        assert not hasattr(old_mod, name), old
        nmod, nname = new.rsplit(".", 1)
        target = importlib.import_module("mrel_jax.reliability.gaussian_ball")
        assert nmod.endswith("gaussian_ball") and callable(getattr(target, nname)), new
