"""Writing a file atomically: the one helper every writer in the package goes through.

A reader (a resumed run, a second process, a user opening the file mid-run) sees the old file or the new one,
never a part of one, and a write that fails leaves the old file and no temporary one behind. The new file's
data reaches the disk before the rename (fsync), so a power cut leaves the old file or the whole new one too.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Callable
from pathlib import Path

__all__ = ["PathTypeError", "atomic_write", "check_file", "check_folder", "check_path", "check_write_path"]


class PathTypeError(TypeError, ValueError):
    """A path argument is not a path (None, a number, an empty string).

    Both a ``TypeError`` (what ``pathlib`` raised for it before) and a ``ValueError`` (a bad argument, as the
    package's other checks raise), so either ``except`` catches it.
    """


def check_path(path: object, name: str, what: str = "a file path") -> Path:
    """``path`` as a ``Path``, or :class:`PathTypeError` naming ``name`` unless it is a non-empty ``str`` or
    ``os.PathLike`` (``Path("")`` is the current folder, never what was meant)."""
    if isinstance(path, os.PathLike):
        path = os.fspath(path)
    if not isinstance(path, str) or not path:
        raise PathTypeError(f"{name}: expected {what} (str or os.PathLike), got {path!r}")
    return Path(path)


def check_file(path: object, name: str, what: str = "file") -> Path:
    """An existing file to read, checked before any work: a path (:func:`check_path`), not a folder
    (``IsADirectoryError``), there (``FileNotFoundError``); each message names ``name`` and the path."""
    p = check_path(path, name)
    if p.is_dir():
        raise IsADirectoryError(f"{name}: expected a {what}, got the folder {p}")
    if not p.is_file():
        raise FileNotFoundError(f"{name}: no {what} at {p}")
    return p


def check_folder(path: object, name: str, what: str = "folder") -> Path:
    """An existing folder to read, checked before any work: a path, not a file (``NotADirectoryError``), there
    (``FileNotFoundError``); each message names ``name`` and the path."""
    p = check_path(path, name, "a folder path")
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{name}: expected a {what}, got the file {p}")
    if not p.is_dir():
        raise FileNotFoundError(f"{name}: no {what} at {p}")
    return p


def check_write_path(path: object, name: str) -> Path:
    """A file to write (with :func:`atomic_write`), checked before any work: a path, not a folder
    (``IsADirectoryError``), and no file in the way of its folders (``NotADirectoryError``: folders that do not
    exist yet are created by :func:`atomic_write`). Each message names ``name`` and the path."""
    p = check_path(path, name)
    if p.is_dir():
        raise IsADirectoryError(f"{name}: expected a file to write, got the folder {p}")
    above = p.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if above.exists() and not above.is_dir():
        raise NotADirectoryError(f"{name}: cannot write {p}: {above} is a file, not a folder")
    return p


def atomic_write(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then move it onto ``path`` (``os.replace``).

    Folders are created. The file gets the permissions a plain ``open`` would give it (the umask), not the
    private ones of ``tempfile.mkstemp``. Returns ``path`` as a ``Path``.

    Raises:
        PathTypeError, IsADirectoryError, NotADirectoryError: see :func:`check_write_path` (before ``write``
            is called).
    """
    path = check_write_path(path, "path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_temporary(path)
    mode = stat.S_IMODE(os.stat(tmp).st_mode)
    try:
        write(tmp)
        # (a writer that makes its own file, as safetensors' save_file does, leaves it 0o600: the umask's again)
        if stat.S_IMODE(os.stat(tmp).st_mode) != mode:
            os.chmod(tmp, mode)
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
