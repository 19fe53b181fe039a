"""Writing a run's files (`app.files`): JSON-ready values, a file replaced whole or not at all,
and a run directory whose files appear together or not at all, refused before any work when it
cannot be written."""

import json
import os

import numpy as np
import pytest

from mrel_jax.app import files


def test_json_ready_values():
    out = files.json_ready({"a": np.float64(1.5), "b": np.arange(3), "c": np.bool_(True),
                         "d": float("inf"), "e": (np.int32(2), None)})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": True, "d": "inf", "e": [2, None]}
    json.dumps(out, allow_nan=False)


# ----------------------------------------------------------------------------- writing


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.json"
    files.atomic_write(p, b"old")
    files.atomic_write(p, b"new contents")
    assert p.read_bytes() == b"new contents"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]
    # Ordinary permissions (umask), not a temp file's private 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_write_interrupted_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "f.json"
    files.atomic_write(p, b"old")

    def boom(src, dst):
        raise KeyboardInterrupt  # e.g. Ctrl-C between writing and renaming

    monkeypatch.setattr(files.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(p, b"new")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def _tree(d):
    """The run's files in ``d`` by name, the manifest aside (it lists them: checked here)."""
    tree = {p.name: p.read_bytes() for p in sorted(d.iterdir())}
    assert sorted(json.loads(tree.pop(files.MANIFEST))["files"]) == sorted(
        [*tree, files.MANIFEST])
    return tree


def test_run_dir_swaps_the_whole_set_in(tmp_path):
    out = tmp_path / "run"
    files.RunDir.prepare(out, force=False).commit({"a.txt": b"1", "b.txt": b"2"})
    assert _tree(out) == {"a.txt": b"1", "b.txt": b"2"}
    with pytest.raises(files.OutputError, match="--out: .* is not empty; use --force"):
        files.RunDir.prepare(out, force=False)
    rd = files.RunDir.prepare(out, force=True)
    assert _tree(out) == {"a.txt": b"1", "b.txt": b"2"}  # untouched until the commit
    rd.commit({"c.txt": b"3"})
    assert _tree(out) == {"c.txt": b"3"}  # the old run's files are gone with it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging left behind


def test_run_dir_abort_leaves_the_destination_untouched(tmp_path):
    out = tmp_path / "run"
    files.RunDir.prepare(out, force=False).commit({"a.txt": b"1"})
    rd = files.RunDir.prepare(out, force=True)
    (rd.staging / "half.txt").write_bytes(b"x")  # a run interrupted while writing
    rd.abort()
    assert _tree(out) == {"a.txt": b"1"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


@pytest.mark.parametrize("make, needle", [
    (lambda t: (t / "f").write_text("x") and t / "f", "exists and is not a directory"),
    (lambda t: (t / "f").write_text("x") and t / "f" / "sub", "cannot create"),
    (lambda t: "/proc/mrel_jax_test_out", "cannot create"),
])
def test_run_dir_refuses_impossible_destinations_before_any_work(tmp_path, make, needle):
    with pytest.raises(files.OutputError, match=needle):
        files.RunDir.prepare(make(tmp_path), force=True)
