"""The run directory's lock: refusals that name the folder and the cause, and leave nothing open."""

from __future__ import annotations

import errno
import fcntl
import os

import pytest

from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.lock import LOCK_NAME, RunDirInUse, lock_run_dir


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_a_lock_file_that_cannot_be_opened_is_refused_naming_it(tmp_path):
    (tmp_path / LOCK_NAME).mkdir()  # opening it for writing fails (EISDIR), as root too
    with pytest.raises(CheckpointError) as info:
        lock_run_dir(tmp_path, "resume")
    message = str(info.value)
    assert message.startswith(f"resume={str(tmp_path)!r} is invalid: ")
    assert f"{str(tmp_path / LOCK_NAME)!r} could not be written" in message
    assert "IsADirectoryError" in message


def test_a_file_system_without_flock_is_refused_by_name(tmp_path, monkeypatch):
    # No local file system here refuses flock; some NFS mounts do, with ENOLCK.
    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    before = _open_fds()
    monkeypatch.setattr(fcntl, "flock", no_locks)
    with pytest.raises(CheckpointError) as info:
        lock_run_dir(tmp_path, "hydra.run.dir")
    assert not isinstance(info.value, RunDirInUse)
    message = str(info.value)
    assert message.startswith(f"hydra.run.dir={str(tmp_path)!r} is invalid: ")
    assert "could not be locked (a run directory needs a file system with flock)" in message
    assert os.strerror(errno.ENOLCK) in message
    assert _open_fds() == before  # the lock file's descriptor was closed
