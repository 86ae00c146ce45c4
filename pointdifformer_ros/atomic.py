"""Atomic writes: files through a temporary in the target's directory, folders through a staged sibling.

A reader sees the old file (folder) or the complete new one, never a half-written one; a failed
write leaves no temporary behind. Output folders carry a marker file, and an existing folder is
replaced only when it has the marker: ``--overwrite`` never deletes anything the tools did not write.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator

import numpy as np

from pointdifformer_ros.errors import UserError

OUTPUT_MARKER = ".pointdifformer_output"
_MARKER_TEXT = "Written by pointdifformer_ros. `--overwrite` may replace this folder as a whole.\n"


def _file_mode() -> int:
    """0o666 less the umask: the mode ``open()`` gives a new file (mkstemp's are private, 0o600)."""
    try:
        with open("/proc/self/status") as fh:
            umask = next(int(line.split()[1], 8) for line in fh if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError):
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write`` on a binary file that replaces ``path`` only once it returns."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def jsonable(value: Any, unknown: str = "str") -> Any:
    """Plain-JSON copy: numpy scalars and arrays -> Python, NaN/Inf -> None, tuples -> lists, keys -> str.
    Anything else becomes its ``str`` (``unknown="str"``) or is left out (``unknown="drop"``, arrays too:
    a checkpoint's summary keeps its numbers, not its RNG states)."""
    drop = unknown == "drop"

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): c for k, c in ((k, clean(x)) for k, x in v.items()) if c is not _DROP}
        if isinstance(v, (list, tuple)):
            return [c for c in (clean(x) for x in v) if c is not _DROP]
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, np.ndarray):
            return _DROP if drop else clean(v.tolist())
        if v is None or isinstance(v, (str, int, bool)):
            return v
        return _DROP if drop else str(v)

    out = clean(value)
    return None if out is _DROP else out


_DROP = object()


def atomic_write_json(path: str | os.PathLike, doc: Any) -> Path:
    """``path`` as indented strict JSON of :func:`jsonable` ``(doc)`` (no NaN), written atomically."""
    return atomic_write_text(path, json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n")


def check_apart(path: str | os.PathLike, inputs: Iterable[str | os.PathLike | None]) -> None:
    """UserError when the output ``path`` is one of ``inputs`` (None: not given), lies inside one or
    contains one, links resolved: writing it (or replacing it with ``--overwrite``) would touch the input."""
    out = Path(os.path.realpath(path))
    for given in inputs:
        if given is None:
            continue
        source = Path(os.path.realpath(given))
        if source == out:
            raise UserError(f"output {path} is the input itself; choose another output path")
        if out in source.parents:
            raise UserError(f"output {path} contains the input {given}; choose another output path")
        if source in out.parents:
            raise UserError(f"output {path} lies inside the input {given}; choose another output path")


def check_output_dir(path: str | os.PathLike, overwrite: bool = False,
                     inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """``path`` (absolute) if a tool may write its output folder there; UserError otherwise. Touches nothing.

    An existing ``path`` is accepted only with ``overwrite``, only when it is a folder holding
    :data:`OUTPUT_MARKER`, and never when it is the current directory, one of its parents or the
    home directory. It must be apart from every one of ``inputs`` (:func:`check_apart`), and its
    nearest existing parent a folder this process can write in.
    """
    check_apart(path, inputs)
    path = Path(os.path.abspath(path))
    if path.is_symlink():
        raise UserError(f"{path} is a symbolic link; give the folder itself, or another path")
    if path.exists():
        if not path.is_dir():
            raise UserError(f"{path} exists and is not a folder")
        if not overwrite:
            raise UserError(f"{path} already exists (pass --overwrite to replace it)")
        cwd, home = Path.cwd().resolve(), Path.home().resolve()
        if path.resolve() in (cwd, home, *cwd.parents, *home.parents):
            raise UserError(f"--overwrite never replaces {path}: it is the current directory, one of its "
                            f"parents or the home directory")
        if not (path / OUTPUT_MARKER).is_file():
            raise UserError(f"{path} was not written by pointdifformer (it has no {OUTPUT_MARKER}); "
                            f"--overwrite replaces only the tools' own output: choose another path")
    _check_writable_parent(path)
    return path


def check_output_file(path: str | os.PathLike, suffix: str) -> Path:
    """``path`` (absolute) if a tool may write its output file there (atomically, replacing a file);
    UserError otherwise. Touches nothing: the name must end in ``suffix``, ``path`` must not be a
    folder, and its nearest existing parent must be a folder this process can write in."""
    path = Path(os.path.abspath(path))
    if path.is_dir():
        raise UserError(f"{path} is a folder; give the {suffix} file to write, e.g. {path / ('out' + suffix)}")
    if path.suffix.lower() != suffix:
        raise UserError(f"{path}: the name must end in {suffix}")
    _check_writable_parent(path)
    return path


def _check_writable_parent(path: Path) -> None:
    """UserError unless the nearest existing parent of ``path`` is a folder this process can write in
    (probed by creating and removing an empty folder), so a doomed run fails before it starts."""
    parent = path.parent
    while not parent.exists() and not parent.is_symlink():
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"cannot write {path}: {parent} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".pointdifformer-probe-", dir=parent))
    except OSError as exc:
        raise UserError(f"cannot write {path}: {parent} is not writable ({exc.strerror or exc})") from None


@contextmanager
def staged_directory(path: str | os.PathLike, overwrite: bool = False, create: bool = True) -> Iterator[Path]:
    """Yield a staging folder that becomes ``path`` (with the output marker) when the block succeeds.

    ``path`` is checked first (:func:`check_output_dir`). The staging folder sits in a hidden
    temporary sibling and has ``path``'s name; it is created unless ``create`` is False (for writers
    that insist on making the folder themselves). An old folder at ``path`` is swapped out only after
    the block succeeded. On failure nothing changes: the staging area and any parent folders
    created for it are removed.
    """
    path = check_output_dir(path, overwrite)
    created = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    container = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    stage = container / path.name
    try:
        if create:
            stage.mkdir()
        yield stage
        (stage / OUTPUT_MARKER).write_text(_MARKER_TEXT)
        if path.exists() or path.is_symlink():
            if not overwrite:
                raise UserError(f"{path} appeared while this run was writing it; nothing was replaced")
            check_output_dir(path, overwrite)
            old = container / f"{path.name}.old"
            os.replace(path, old)
            try:
                os.replace(stage, path)
            except BaseException:
                os.replace(old, path)
                raise
        else:
            os.replace(stage, path)
    except BaseException:
        shutil.rmtree(container, ignore_errors=True)
        for folder in created:  # deepest first; only the ones this call made, and only if still empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    shutil.rmtree(container, ignore_errors=True)
