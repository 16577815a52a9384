"""deepim_warp.files.atomic_write: the file appears whole or not at all."""

import os
import stat

import pytest
import torch

from deepim_warp.files import atomic_write


def test_writes_the_file_creating_folders(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"
    assert atomic_write(path, lambda tmp: tmp.write_text("hello")) == path
    assert path.read_text() == "hello"
    assert os.listdir(path.parent) == ["out.txt"]  # no temporary file left beside it


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")

    def broken(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, broken)
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["out.txt"]


def test_permissions_follow_the_umask_not_mkstemp(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write(tmp_path / "w.bin", lambda tmp: tmp.write_bytes(b"\0"))
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644  # mkstemp alone would give 0o600


def test_a_writer_that_makes_its_own_file_still_gets_the_umask(tmp_path):
    # safetensors' save_file (0.8) replaces the file it is given with a 0o600 one of its own: exported weights
    # and snapshots came out unreadable to anyone else (a shared GPU node, a container) while log.csv was 0o644.
    from safetensors.torch import save_file

    old = os.umask(0o022)
    try:
        path = atomic_write(tmp_path / "w.safetensors", lambda tmp: save_file({"a": torch.zeros(2)}, str(tmp)))
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_the_process_umask_is_never_loosened(tmp_path, monkeypatch):
    # The umask is the whole process's: set to 0 for a moment (to read it), a file another thread created then
    # came out world-writable (0o666 under umask 022; /tmp/review-io/umask_race.py found 3 in 20000 writes).
    real = os.umask
    set_to = []
    monkeypatch.setattr(os, "umask", lambda mask: (set_to.append(mask), real(mask))[1])
    old = real(0o022)
    try:
        path = atomic_write(tmp_path / "w.bin", lambda tmp: tmp.write_bytes(b"\0"))
    finally:
        real(old)
    assert all(mask == 0o022 for mask in set_to), [oct(m) for m in set_to]
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_the_data_reaches_the_disk_before_the_rename(tmp_path, monkeypatch):
    # Renamed over the old file before its data was flushed, a power cut could leave the new name on an empty or
    # partial file, the old one gone: the temporary is fsync'ed first, the folder (the rename) after.
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.fstat(fd).st_ino)), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", None)), real_replace(a, b))[1])
    path = tmp_path / "ckpt.pt"
    path.write_text("old")
    atomic_write(path, lambda tmp: tmp.write_text("new"))
    assert path.read_text() == "new"
    file_ino, dir_ino = path.stat().st_ino, tmp_path.stat().st_ino  # a rename keeps the file's inode
    assert ("fsync", file_ino) in events and ("replace", None) in events
    assert events.index(("fsync", file_ino)) < events.index(("replace", None))
    if os.name == "posix":
        assert ("fsync", dir_ino) in events[events.index(("replace", None)):]


def test_a_umask_without_the_owners_read_bit_still_writes(tmp_path, monkeypatch):
    # Under umask 0o444 a plain open() writes a new file (the descriptor O_CREAT returns is writable; the file comes
    # out 0o222), and so did atomic_write before it fsync'ed the temporary: the fsync must not reopen it for reading,
    # which the kernel refuses an owner without the read bit. (Emulated: as root, these tests would not see it;
    # /tmp/review-session/umask/umask_write.py shows it as an unprivileged user.)
    real_open = os.open

    def owner_open(path, flags, mode=0o777, *, dir_fd=None):
        if dir_fd is None and os.path.isfile(path):
            m, access = os.stat(path).st_mode, flags & os.O_ACCMODE
            if ((access != os.O_WRONLY and not m & stat.S_IRUSR)
                    or (access != os.O_RDONLY and not m & stat.S_IWUSR)):
                raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, mode, dir_fd=dir_fd)

    monkeypatch.setattr(os, "open", owner_open)
    old = os.umask(0o444)
    try:
        path = atomic_write(tmp_path / "w.bin", lambda tmp: tmp.write_bytes(b"\0"))
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o222 and path.stat().st_size == 1  # as a plain open makes it


def test_a_path_that_cannot_be_written_is_refused_before_write_is_called(tmp_path):
    # a folder as the path ended in os.replace's IsADirectoryError naming the temporary; a file in the way of the
    # folders in mkdir's FileExistsError naming only that file; None in pathlib's TypeError
    (tmp_path / "file.txt").write_text("in the way")
    called = []
    cases = [(tmp_path, IsADirectoryError, f"^path: expected a file to write, got the folder {tmp_path}$"),
             (tmp_path / "file.txt" / "a" / "out.txt", NotADirectoryError,
              f"^path: cannot write .*out.txt: {tmp_path / 'file.txt'} is a file, not a folder$"),
             (None, TypeError, r"^path: expected a file path \(str or os.PathLike\), got None$"),
             ("", ValueError, r"^path: expected a file path \(str or os.PathLike\), got ''$")]
    for path, error, message in cases:
        with pytest.raises(error, match=message):
            atomic_write(path, called.append)
    assert not called and sorted(os.listdir(tmp_path)) == ["file.txt"]


def test_path_checks_name_the_argument(tmp_path):
    from deepim_warp.files import PathTypeError, check_file, check_folder

    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(IsADirectoryError, match=f"^weights: expected a model file, got the folder {tmp_path}$"):
        check_file(tmp_path, "weights", "model file")
    with pytest.raises(FileNotFoundError, match="^weights: no model file at .*nope$"):
        check_file(tmp_path / "nope", "weights", "model file")
    with pytest.raises(NotADirectoryError, match="^root: expected a folder, got the file .*f.txt$"):
        check_folder(tmp_path / "f.txt", "root")
    with pytest.raises(FileNotFoundError, match="^root: no folder at .*nope$"):
        check_folder(tmp_path / "nope", "root")
    with pytest.raises(PathTypeError, match="^root: expected a folder path"):
        check_folder(3, "root")
    assert check_file(str(tmp_path / "f.txt"), "x") == tmp_path / "f.txt"
