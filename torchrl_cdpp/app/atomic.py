"""Files replaced whole or not at all: write a temporary file, fsync, rename, fsync the folder.

A crash at any point leaves either the previous file or the new one, never a torn file; a write
that fails (a full disk, a size limit) leaves the previous file and removes the temporary one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["fsync_dir", "probe_writable", "replace_file", "write_text"]


def probe_writable(path: str | os.PathLike) -> Path:
    """The nearest existing folder of ``path`` (itself or an ancestor), proved writable.

    By creating and removing a file in it: ``os.access`` says yes to root everywhere, /proc
    included, where writing then fails.

    Raises:
        OSError: the file could not be created there (or the nearest existing entry is a file).
    """
    folder = Path(path)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-probe-"):
        pass
    return folder


def fsync_dir(directory: str | os.PathLike) -> None:
    """Makes a rename inside ``directory`` durable (the folder's entry, not only the data)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_file(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Calls ``write(f)`` on a temporary file beside ``path``, then renames it over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``path`` replaced atomically by ``text`` (UTF-8)."""
    return replace_file(path, lambda f: f.write(text.encode()))
