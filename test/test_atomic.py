"""Atomic writes: the old file survives a failed write, and no temporary is left behind."""
from __future__ import annotations

import pytest

from pointdifformer_ros.atomic import atomic_write, atomic_write_text


def test_replaces_the_file_and_creates_parents(tmp_path):
    target = tmp_path / "a" / "b.txt"
    atomic_write_text(target, "one\n")
    atomic_write_text(target, "two\n")
    assert target.read_text() == "two\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["b.txt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "data.bin"
    atomic_write(target, lambda f: f.write(b"old"))

    def half_then_fail(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]


def test_written_files_get_the_usual_mode(tmp_path):
    import os
    import stat

    umask = os.umask(0o022)
    os.umask(umask)
    target = atomic_write_text(tmp_path / "m.txt", "x")
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask  # not mkstemp's private 0o600


def test_staged_directory_replaces_only_its_own_output(tmp_path):
    from pointdifformer_ros.atomic import OUTPUT_MARKER, staged_directory
    from pointdifformer_ros.errors import UserError

    out = tmp_path / "deep" / "out"
    with staged_directory(out) as stage:
        assert not out.exists() and stage.name == "out"
        (stage / "a.txt").write_text("one")
    assert sorted(p.name for p in out.iterdir()) == [OUTPUT_MARKER, "a.txt"]
    with pytest.raises(UserError, match="already exists"):
        with staged_directory(out):
            pass
    with staged_directory(out, overwrite=True) as stage:
        (stage / "b.txt").write_text("two")
    assert sorted(p.name for p in out.iterdir()) == [OUTPUT_MARKER, "b.txt"]
    (out / OUTPUT_MARKER).unlink()  # no marker: not the tools' folder any more
    with pytest.raises(UserError, match="was not written by pointdifformer"):
        with staged_directory(out, overwrite=True):
            pass
    assert [p.name for p in out.iterdir()] == ["b.txt"]
    assert sorted(p.name for p in (tmp_path / "deep").iterdir()) == ["out"]  # no staging leftovers


def test_a_failed_staged_write_changes_nothing(tmp_path):
    from pointdifformer_ros.atomic import staged_directory

    with pytest.raises(RuntimeError):
        with staged_directory(tmp_path / "new" / "out") as stage:
            (stage / "half").write_text("x")
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []  # neither the staging area nor the parent it made
    with staged_directory(tmp_path / "out") as stage:
        (stage / "old").write_text("x")
    with pytest.raises(RuntimeError):
        with staged_directory(tmp_path / "out", overwrite=True) as stage:
            raise RuntimeError("crash")
    assert (tmp_path / "out" / "old").is_file() and [p.name for p in tmp_path.iterdir()] == ["out"]


@pytest.mark.parametrize("where", ["cwd", "parent", "home"])
def test_never_replaces_cwd_its_parents_or_home(tmp_path, monkeypatch, where):
    from pointdifformer_ros.atomic import OUTPUT_MARKER, check_output_dir
    from pointdifformer_ros.errors import UserError

    work = tmp_path / "home" / "work"
    work.mkdir(parents=True)
    for folder in (tmp_path / "home", work):
        (folder / OUTPUT_MARKER).write_text("")  # even a marked folder
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    target = {"cwd": ".", "parent": "..", "home": str(tmp_path / "home")}[where]
    with pytest.raises(UserError, match="never replaces"):
        check_output_dir(target, overwrite=True)


@pytest.mark.parametrize("where", ["under a file", "in /proc"])
def test_an_unwritable_place_fails_before_any_work(tmp_path, where):
    from pointdifformer_ros.atomic import check_output_dir
    from pointdifformer_ros.errors import UserError

    (tmp_path / "file").write_text("x")
    target = tmp_path / "file" / "out" if where == "under a file" else "/proc/pointdifformer_out"
    with pytest.raises(UserError, match="cannot write"):
        check_output_dir(target)
