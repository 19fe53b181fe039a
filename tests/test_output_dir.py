"""The destinations of `mrel-jax reproduce` and `mrel-jax study`, with real processes.

A run takes its ``--out`` for itself (a lock beside it, with its pid): a second run into the same
directory is refused at once, in one line naming the holder. A run killed with SIGKILL leaves its
staging directory behind; the next run removes it (its pid is dead) and its lock does not block
(the kernel drops a dead process's lock). A destination that cannot work is refused before any
computation: a mount point (the files are swapped in by renaming a directory; a read-only mount
point was noticed only at that rename, after the whole run), an unreachable Dask scheduler
(named, nothing written). An unwritable path (inside /proc, which refuses new files even to root:
the suite runs as root, so a chmod 0555 directory would test nothing) is test_report's.
Each command that could run long without its check runs in a subprocess with a timeout: without
the check it would run the whole experiment and time out.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mrel_jax._io import DirectoryLock, lock_path
from mrel_jax.app.files import OutputError, RunDir
from _oracles import SMALL_TOML, SMALL_TASK_TOML  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# Long enough for a loaded machine to import JAX and load the configuration, far shorter than
# the experiment a missing check would start.
FAST_S = 120


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _mrel(*argv, timeout=FAST_S):
    return subprocess.run([sys.executable, "-m", "mrel_jax", *argv], capture_output=True,
                          text=True, timeout=timeout, env=_env(), cwd=ROOT)


def _one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrel-jax: error: "), proc.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _wait_for_lock(out: Path, pid: int, proc, limit_s=FAST_S):
    path = lock_path(out)
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        if path.exists() and path.read_text().strip() == str(pid):
            return path
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        time.sleep(0.2)
    raise AssertionError(f"{pid} never took {path}")


def test_second_run_is_refused_while_the_first_runs_and_a_killed_run_is_cleaned_up(tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(SMALL_TOML)
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "mrel_jax", "reproduce", "--config",
                              str(config), "--out", str(out), "-q", "--no-cache"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             env=_env(), cwd=ROOT)
    try:
        _wait_for_lock(out, first.pid, first)
        t0 = time.monotonic()
        second = _mrel("reproduce", "--config", str(config), "--out", str(out), "-q",
                       "--no-cache")
        _one_line_error(second, "--out", "in use by another run", f"pid {first.pid}")
        assert time.monotonic() - t0 < FAST_S
        staging = list(tmp_path.glob(f".out.staging-{first.pid}-*"))
        assert len(staging) == 1 and first.poll() is None
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    assert staging[0].exists() and not out.exists()  # SIGKILL: nothing could clean up
    # A later run: the dead run's lock does not block it, its staging directory goes.
    run = RunDir.prepare(out, force=False)
    try:
        assert run.removed_stale == staging and not staging[0].exists()
        assert lock_path(out).read_text().strip() == str(os.getpid())
    finally:
        run.abort()
    assert not lock_path(out).exists() and list(tmp_path.glob(".out.staging-*")) == []


def test_lock_is_exclusive_across_processes_and_released(tmp_path):
    out = tmp_path / "out"
    holder = DirectoryLock(out).acquire()
    try:
        with pytest.raises(OutputError, match=f"in use by another run \\(pid {os.getpid()}"):
            RunDir.prepare(out, force=False)
    finally:
        holder.release()
    RunDir.prepare(out, force=False).abort()  # free again


def test_staging_of_a_live_process_is_kept(tmp_path):
    out = tmp_path / "out"
    live = tmp_path / f".out.staging-{os.getppid()}-0123abcd"
    live.mkdir()
    dead_pid = subprocess.run(["sh", "-c", "echo $$"], capture_output=True, text=True).stdout
    dead = tmp_path / f".out.staging-{int(dead_pid)}-0123abcd-old"
    dead.mkdir()
    run = RunDir.prepare(out, force=False)
    run.abort()
    assert live.exists() and not dead.exists()


def _mount_point() -> Path:
    for p in ("/dev/shm", "/proc", "/sys"):
        if os.path.ismount(p):
            return Path(p)
    pytest.skip("no mount point to try")


def test_mount_point_is_refused_before_the_run(capsys):
    mount = _mount_point()
    try:
        run = RunDir.prepare(mount, force=True)
    except OutputError as exc:
        assert str(exc).startswith(f"--out: {mount} is a mount point"), exc
    else:
        run.abort()
        pytest.fail(f"{mount} accepted: the swap at the end of the run would fail")


def test_unreachable_scheduler_is_named_and_nothing_is_written(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spec = tmp_path / "spec.toml"
    spec.write_text(SMALL_TASK_TOML.replace("[task]", "[base.task]") + """
[[axis]]
key = "error_model.const_deg"
values = [0.005, 0.02]
""")
    out = tmp_path / "out"
    address = f"tcp://127.0.0.1:{port}"
    line = _one_line_error(_mrel("study", str(spec), "--out", str(out), "--scheduler",
                                 address, "--scheduler-timeout", "1.5", "-q", "--no-cache"),
                           "--scheduler", address, "after 1.5 s")
    assert "--out" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.toml"]  # no out, no lock
    from mrel_jax.app import study_cli, study_run
    from mrel_jax.study import StudyError

    for bad in ("0", "-2", "nan", "inf"):
        assert study_cli.main([str(spec), "--out", str(out), "--scheduler", address,
                               "--scheduler-timeout", bad, "-q"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"mrel-jax: error: --scheduler-timeout: must be a finite number > 0 s, "
                       f"got {float(bad)!r}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.toml"]

    with pytest.raises(StudyError, match=r"scheduler_timeout_s: must be a finite number > 0 s"):
        study_run.run({"base": {}, "axis": [{"key": "error_model.const_deg",
                                             "values": [0.005]}]},
                      scheduler=address, scheduler_timeout_s=True)


def test_study_removes_half_written_files_of_dead_studies(tmp_path):
    from mrel_jax.app.study_run import ChunkStore

    out = tmp_path / "study"
    (out / "chunks").mkdir(parents=True)
    dead = int(subprocess.run(["sh", "-c", "echo $$"], capture_output=True, text=True).stdout)
    stale = out / "chunks" / f".chunk_00003.json.{dead}.0123456789ab.tmp"
    live = out / "chunks" / f".chunk_00004.json.{os.getppid()}.0123456789ab.tmp"
    stale.write_text("{")
    live.write_text("{")
    (out / "spec.json").write_text('{"spec": 1}\n')  # a study to continue
    store = ChunkStore(out)
    try:
        store.prepare({"spec": 1}, force=False)
    finally:
        store.release()
    assert not stale.exists() and live.exists()


# ---------------------------------------------------------------------------- what --force replaces
# The swap at the end of a run replaces the destination's whole contents, so --force may replace
# only a previous run: a directory whose manifest (.mrel-jax-run.json, written with the run's
# files) lists every entry in it. `mrel-jax reproduce --out . --force` once deleted the
# configuration being run and the user's notes, `--out mydata --force` a thesis.


def _foreign(out, name):
    return (f"--out: {out} holds {name}, which no mrel-jax run wrote; --force replaces only a "
            f"previous run's files: choose another --out or move it")


def _snapshot(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def _previous_run(out: Path, files: dict) -> dict:
    RunDir.prepare(out, force=False).commit(files)
    return _snapshot(out)


def _nothing_beside(out: Path):
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(".")) == [], \
        "a staging directory or lock stayed"


@pytest.mark.parametrize("force", [True, False])
def test_a_user_file_is_refused_by_name_and_left_byte_for_byte(tmp_path, force):
    out = tmp_path / "mydata"
    out.mkdir()
    (out / "thesis.tex").write_bytes(b"\\chapter{Results}\n")
    with pytest.raises(OutputError) as exc:
        RunDir.prepare(out, force=force)
    assert str(exc.value) == _foreign(out, "thesis.tex")
    assert _snapshot(out) == {"thesis.tex": b"\\chapter{Results}\n"}
    _nothing_beside(out)


def test_run_file_names_without_a_manifest_are_not_a_run(tmp_path):
    # Only the manifest says a directory is a run: files that merely look like a report's
    # (or a run written before manifests existed) are the user's.
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}\n")
    with pytest.raises(OutputError, match="holds summary.json, which no mrel-jax run wrote"):
        RunDir.prepare(out, force=True)
    assert _snapshot(out) == {"summary.json": b"{}\n"}


def test_force_replaces_a_previous_run_and_its_manifest_lists_exactly_its_files(tmp_path):
    out = tmp_path / "out"
    _previous_run(out, {"summary.json": b"{}\n", "old.csv": b"1\n"})
    manifest = json.loads((out / ".mrel-jax-run.json").read_text())
    assert manifest["program"] == "mrel-jax"
    assert manifest["files"] == [".mrel-jax-run.json", "old.csv", "summary.json"]
    with pytest.raises(OutputError, match="is not empty; use --force"):
        RunDir.prepare(out, force=False)
    RunDir.prepare(out, force=True).commit({"summary.json": b'{"new": 1}\n', "new.csv": b"2\n"})
    assert sorted(p.name for p in out.iterdir()) == [".mrel-jax-run.json", "new.csv",
                                                     "summary.json"]
    assert json.loads((out / ".mrel-jax-run.json").read_text())["files"] == [
        ".mrel-jax-run.json", "new.csv", "summary.json"]
    assert (out / "summary.json").read_bytes() == b'{"new": 1}\n'
    _nothing_beside(out)


def test_an_empty_directory_needs_no_force(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    RunDir.prepare(out, force=False).commit({"a.txt": b"1"})
    assert sorted(p.name for p in out.iterdir()) == [".mrel-jax-run.json", "a.txt"]


@pytest.mark.parametrize("intruder", ["notes.txt", "a subdirectory", "a directory in a run "
                                      "file's place", "a foreign manifest", "a broken manifest"])
def test_a_previous_run_plus_anything_else_is_refused(tmp_path, intruder):
    out = tmp_path / "out"
    _previous_run(out, {"summary.json": b"{}\n", "report.md": b"# run\n"})
    manifest = out / ".mrel-jax-run.json"
    if intruder == "notes.txt":
        (out / "notes.txt").write_text("mine\n")
        name = "notes.txt"
    elif intruder == "a subdirectory":
        (out / "drafts").mkdir()
        (out / "drafts" / "a.txt").write_text("mine\n")
        name = "drafts"
    elif intruder == "a directory in a run file's place":
        (out / "report.md").unlink()
        (out / "report.md").mkdir()
        (out / "report.md" / "a.txt").write_text("mine\n")
        name = "report.md"
    elif intruder == "a foreign manifest":
        manifest.write_text('{"program": "other", "files": [".mrel-jax-run.json", "report.md", '
                            '"summary.json"]}\n')
        name = "report.md"  # nothing is a run's then; the first name is shown
    else:
        manifest.write_text('{"program": "mrel-jax", "files": ')
        name = "report.md"
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(OutputError) as exc:
        RunDir.prepare(out, force=True)
    assert str(exc.value) == _foreign(out, name)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    _nothing_beside(out)


def test_a_file_added_during_the_run_is_not_deleted_by_the_swap(tmp_path):
    out = tmp_path / "out"
    _previous_run(out, {"summary.json": b"{}\n", "old.csv": b"1\n"})
    run = RunDir.prepare(out, force=True)
    (out / "notes.txt").write_text("written while the run computed\n")
    (out / "new.csv").write_text("mine too, and the new run writes this name\n")
    run.commit({"summary.json": b'{"new": 1}\n', "new.csv": b"2\n"})
    # The user's file is back where it was; the previous run's files are gone.
    assert _snapshot(out) == {".mrel-jax-run.json": (out / ".mrel-jax-run.json").read_bytes(),
                              "new.csv": b"2\n", "notes.txt": b"written while the run computed\n",
                              "summary.json": b'{"new": 1}\n'}
    # The one whose name the new run took is kept beside it, under a name that says so.
    assert run.kept is not None and run.kept.parent == tmp_path
    assert run.kept.name.startswith("out.kept-")
    assert _snapshot(run.kept) == {"new.csv": b"mine too, and the new run writes this name\n"}
    # notes.txt is not the new run's: the next --force refuses it.
    with pytest.raises(OutputError, match="holds notes.txt, which no mrel-jax run wrote"):
        RunDir.prepare(out, force=True)


def _cli(argv, capsys, monkeypatch):
    """`mrel-jax reproduce` in this process; a refusal must come before any computation."""
    import mrel_jax.experiment
    from mrel_jax.app import cli

    def refuse(*args, **kwargs):
        raise AssertionError("the experiment ran before the destination was refused")

    monkeypatch.setattr(mrel_jax.experiment, "run", refuse)
    rc = cli.main(["reproduce", *argv, "--no-cache", "-q"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "", (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrel-jax: error: "), err
    return lines[0][len("mrel-jax: error: "):]


def test_cli_force_into_a_directory_of_the_users_refuses_and_keeps_the_config(
        tmp_path, capsys, monkeypatch):
    data = tmp_path / "mydata"
    data.mkdir()
    config = data / "small.toml"
    config.write_text(SMALL_TOML)
    (data / "thesis.tex").write_text("\\chapter{Results}\n")
    before = _snapshot(data)
    line = _cli(["--config", str(config), "--out", str(data), "--force"], capsys, monkeypatch)
    assert line == _foreign(data, "small.toml")
    assert _snapshot(data) == before
    _nothing_beside(data)


def test_cli_out_dot_is_refused_with_the_config_in_it_or_empty(tmp_path, capsys, monkeypatch):
    # `--out .` renames the current directory away at the end of the run, leaving the shell in
    # a removed directory: refused, even when it holds nothing.
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    line = _cli(["--out", ".", "--force"], capsys, monkeypatch)
    assert line.startswith(f"--out: {here} is the current directory"), line
    (here / "small.toml").write_text(SMALL_TOML)
    (here / "notes.txt").write_text("mine\n")
    before = _snapshot(here)
    line = _cli(["--config", "small.toml", "--out", ".", "--force"], capsys, monkeypatch)
    assert line.startswith(f"--out: {here} is the current directory"), line
    assert _snapshot(here) == before
    # A directory that holds the current one: refused the same way.
    (here / "sub").mkdir()
    monkeypatch.chdir(here / "sub")
    line = _cli(["--out", "..", "--force"], capsys, monkeypatch)
    assert line.startswith(f"--out: {here} is the current directory or holds it"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here"]  # no staging, no lock


def test_study_force_starts_over_a_study_by_its_own_file_names_only(tmp_path):
    from mrel_jax.app.study_run import ChunkStore
    from mrel_jax.study import StudyError

    # Not a study (no spec.json): refused with or without force, the user's files untouched
    # (force used to delete study.csv and the whole chunks/ of any directory).
    data = tmp_path / "mydata"
    (data / "chunks").mkdir(parents=True)
    (data / "chunks" / "notes.txt").write_text("mine\n")
    (data / "study.csv").write_text("my,own\n")
    for force in (False, True):
        store = ChunkStore(data)
        with pytest.raises(StudyError) as exc:
            store.prepare({"spec": 1}, force=force)
        assert str(exc.value).startswith(f"out: {data} holds chunks and no spec.json, so no "
                                         f"study wrote it"), exc.value
    assert (data / "chunks" / "notes.txt").read_text() == "mine\n"
    assert (data / "study.csv").read_text() == "my,own\n"
    # A study: force removes its chunks and outputs by name, nothing else.
    out = tmp_path / "study"
    (out / "chunks").mkdir(parents=True)
    (out / "spec.json").write_text('{"spec": 1}\n')
    for name in ("chunks/chunk_00000.json", "study.csv", "study.json", "study_heatmap.png"):
        (out / name).write_text("x")
    (out / "chunks" / "notes.txt").write_text("mine\n")
    (out / "notes.txt").write_text("mine too\n")
    store = ChunkStore(out)
    try:
        assert store.prepare({"spec": 2}, force=True) == 0  # no finished chunk kept
    finally:
        store.release()
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == [
        "chunks", "chunks/notes.txt", "notes.txt", "spec.json"]
    assert json.loads((out / "spec.json").read_text()) == {"spec": 2}
