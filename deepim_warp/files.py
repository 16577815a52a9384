"""Writing a file atomically: the one helper every writer in the package goes through.

A reader (a resumed run, a second process, a user opening the file mid-run) sees the old file or the new one,
never a part of one, and a write that fails leaves the old file and no temporary one behind. The new file's
data reaches the disk before the rename (fsync), so a power cut leaves the old file or the whole new one too.
"""

from __future__ import annotations

import os
import secrets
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
    tmp = _new_temporary(path)
    try:
        write(tmp)
        # (opened for writing, as it was written: under a umask without the owner's read bit it has none)
        _fsync(tmp, os.O_RDWR if os.name == "nt" else os.O_WRONLY)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    if os.name == "posix":  # the rename too (where a folder cannot be synced, a power cut may undo the rename)
        try:
            _fsync(path.parent, os.O_RDONLY)
        except OSError:
            pass
    return path


def _fsync(path: Path, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _new_temporary(path: Path) -> Path:
    """A new empty file beside ``path`` with a name no other file has, created with mode 0o666 so that the kernel
    applies the umask, as it does for a plain ``open`` (``tempfile.mkstemp`` makes it 0o600, and reading the
    umask means setting it, for the whole process: a file another thread created meanwhile got mode 0o666)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            os.close(os.open(tmp, flags, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"path: no unused temporary name beside {path} after 100 tries")
