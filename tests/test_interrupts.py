"""`app.interrupts` under the command line: SIGINT or SIGTERM during a ``--force`` run leaves
the older run byte for byte and no staging directory, in one line and exit status 130, in a real
process stopped in its first stage; a SIGINT that Python would drop (raised inside a gc
callback, as JAX registers one) still stops the run at its next progress report."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import mrel_jax.experiment
from mrel_jax.app import cli
from mrel_jax.app.files import MANIFEST, manifest_bytes
from _oracles import SMALL_TOML, sigint_inside_a_gc_callback  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# The stages beyond the paper off: the run stops in its first stage anyway.
NO_BEYOND_TOML = SMALL_TOML.replace("[beyond]\n", "[beyond]\nenabled = false\n")


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _stderr_lines(proc):
    """A queue receiving the process's stderr lines (None at EOF)."""
    q: queue.Queue = queue.Queue()

    def pump():
        for line in proc.stderr:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


OLD_RUN = {"summary.json": b'{"old": true}\n', "report.md": b"# the older run\n",
           "fig2_objective_region.png": bytes(range(256)) * 4}
# A previous run's directory holds its manifest (--force replaces nothing else).
OLD_RUN[MANIFEST] = manifest_bytes(OLD_RUN)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_during_a_force_run_keeps_the_older_run(sig, tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(NO_BEYOND_TOML)
    parent = tmp_path / "runs"
    out = parent / "DIR"
    out.mkdir(parents=True)
    for name, data in OLD_RUN.items():
        (out / name).write_bytes(data)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mrel_jax", "reproduce", "--config", str(cfg), "--out", str(out),
         "--force", "--no-cache"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = _stderr_lines(proc)
    seen = []
    try:
        deadline = time.monotonic() + 180
        while True:  # wait until the run computes: its first progress line
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.1))
            assert line is not None, "".join(seen)
            seen.append(line)
            if line.startswith("["):
                break
        staging = [p.name for p in parent.iterdir() if p.name.startswith(".DIR.staging-")]
        assert len(staging) == 1  # prepared before computing
        time.sleep(0.5)
        proc.send_signal(sig)
        rc = proc.wait(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while (line := lines.get(timeout=10)) is not None:
        seen.append(line)
    err = "".join(seen)
    assert rc == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    last = err.strip("\n").splitlines()[-1]
    assert last.startswith("mrel-jax: interrupted:"), err
    assert "still holds the previous run" in last and str(out) in last
    assert sum(x.startswith("mrel-jax:") for x in err.splitlines()) == 1, err
    assert proc.stdout.read() == ""
    assert {p.name: p.read_bytes() for p in out.iterdir()} == OLD_RUN  # byte for byte
    assert [p.name for p in parent.iterdir()] == ["DIR"]  # no staging directory left


def test_an_interrupt_inside_a_gc_callback_is_honoured_without_a_traceback(tmp_path, capsys,
                                                                           monkeypatch):
    """A SIGINT handled while a gc callback runs (JAX registers one): an exception raised
    there would be dropped by Python with an "Exception ignored" traceback on stderr. The
    handler only records it there; the run stops at the next progress report, one line, and
    leaves the older run in place."""
    out = tmp_path / "DIR"
    out.mkdir()
    for name, data in OLD_RUN.items():
        (out / name).write_bytes(data)
    cfg = tmp_path / "small.toml"
    cfg.write_text(NO_BEYOND_TOML)

    def run(config, progress=None, **_):
        sigint_inside_a_gc_callback()
        progress(0, 1, "after the interrupt")
        raise AssertionError("the interrupt was lost: the run went on")

    monkeypatch.setattr(mrel_jax.experiment, "run", run)
    dropped = []  # what Python would print as "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    previous = signal.getsignal(signal.SIGINT)
    rc, _, err = _run(["reproduce", "--config", str(cfg), "--out", str(out), "--force",
                       "--no-cache", "-q"], capsys)
    assert rc == 130
    assert dropped == [] and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("mrel-jax: interrupted:")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == OLD_RUN
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert signal.getsignal(signal.SIGINT) is previous  # handlers restored
