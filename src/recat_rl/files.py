"""Atomic file writes: the one helper every layer uses to publish a file.

``write_atomic(path, write)`` calls ``write(tmp)`` on a fresh temporary file next to ``path``
(same folder, same suffix, so that writers choosing a format by suffix work), fsyncs it, makes it
readable by everyone (``0o644``), renames it onto ``path`` (``os.replace``, atomic on POSIX) and
fsyncs the folder: a reader sees the old file or the new one, never a part, and after a crash
the new file is either complete or absent. On an error the temporary file is removed and
``path`` is left as it was. :func:`write_text_atomic` and :func:`write_json_atomic` are the text
and JSON forms. This module imports nothing of the package (like :mod:`recat_rl.keys`).

Examples:
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> write_json_atomic(folder / "a.json", {"x": 1})
    >>> (folder / "a.json").read_text(), oct((folder / "a.json").stat().st_mode & 0o777)
    ('{\\n "x": 1\\n}', '0o644')
    >>> def fail(tmp):
    ...     tmp.write_text("half")
    ...     raise OSError("disk full")
    >>> write_atomic(folder / "a.json", fail)
    Traceback (most recent call last):
    ...
    OSError: disk full
    >>> (folder / "a.json").read_text(), sorted(p.name for p in folder.iterdir())
    ('{\\n "x": 1\\n}', ['a.json'])
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def fsync(path: str | os.PathLike) -> None:
    """Flush a file's contents, or a folder's entries (a rename or a new file in it), to disk.

    Examples:
        >>> import tempfile
        >>> fsync(tempfile.mkdtemp())
    """
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Publish the file ``write(tmp)`` writes at ``tmp`` as ``path`` (module docstring), making
    its folder first if needed; returns ``path``.

    Examples:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "note.txt"
        >>> write_atomic(target, lambda tmp: tmp.write_text("done")).read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".tmp-{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync(path.parent)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`write_atomic`).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "a.txt"
        >>> write_text_atomic(p, "hello")
        >>> p.read_text()
        'hello'
    """
    write_atomic(path, lambda tmp: tmp.write_text(text))


def write_json_atomic(path: str | os.PathLike, obj: object, indent: int = 1) -> None:
    """Write ``obj`` as JSON (``indent`` spaces) to ``path`` atomically (:func:`write_atomic`).

    Examples:
        >>> import json, tempfile
        >>> p = Path(tempfile.mkdtemp()) / "a.json"
        >>> write_json_atomic(p, [1, 2])
        >>> json.loads(p.read_text())
        [1, 2]
    """
    write_text_atomic(path, json.dumps(obj, indent=indent))
