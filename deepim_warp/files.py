"""Writing a file atomically: the one helper every writer in the package goes through.

A reader (a resumed run, a second process, a user opening the file mid-run) sees the old file or the new one,
never a part of one, and a write that fails leaves the old file and no temporary one behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write"]


def atomic_write(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then move it onto ``path`` (``os.replace``).

    Folders are created. The file gets the permissions a plain ``open`` would give it (the umask), not the
    private ones of ``tempfile.mkstemp``. Returns ``path`` as a ``Path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
