"""One process per run directory: an exclusive advisory lock held for the whole run.

The lock is ``fcntl.flock`` on ``<run dir>/.run.lock``, taken before the app writes anything
there and released by the kernel when the process ends, however it ends (a kill -9 included),
so a stale lock never blocks a resume. The file holds the holder's pid, for the refusal's
message; it stays behind after the run, empty of meaning once no process holds it.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from torchrl_cdpp.app.atomic import describe_os_error
from torchrl_cdpp.app.checkpoint import CheckpointError

__all__ = ["LOCK_NAME", "RunDirInUse", "lock_run_dir"]

LOCK_NAME = ".run.lock"


class RunDirInUse(CheckpointError):
    """Another process holds the run directory's lock."""


def lock_run_dir(run_dir: Path, key: str) -> int:
    """Takes ``run_dir``'s lock for this process; returns its file descriptor (kept open).

    Args:
        run_dir: the run's folder (it exists: Hydra made it).
        key: the setting that named the folder (``hydra.run.dir`` or ``resume``), for the message.

    Raises:
        RunDirInUse: another process holds it; the message names that process's pid.
        CheckpointError: the lock file could not be written (a full disk, a read-only mount) or
            locked (a file system without ``flock``).

    Example:
        >>> import tempfile, pathlib
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> fd = lock_run_dir(folder, "hydra.run.dir")
        >>> int((folder / LOCK_NAME).read_text()) == os.getpid()
        True
        >>> os.close(fd)  # what the end of the process does
    """
    path = Path(run_dir) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:  # a read-only mount, a folder of another user's
        raise _failed(key, run_dir, f"{str(path)!r} could not be written", err) from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise RunDirInUse(
            f"{key}={str(run_dir)!r} is in use by process {holder} (it holds {LOCK_NAME}); "
            "wait for that run to end, or choose another directory"
        ) from None
    except OSError as err:  # a file system without flock: some NFS mounts (ENOLCK)
        os.close(fd)
        reason = (
            f"{str(path)!r} could not be locked (a run directory needs a file system with flock)"
        )
        raise _failed(key, run_dir, reason, err) from err
    # Spawned children (collector workers started with exec) do not inherit the descriptor,
    # so a worker that outlives the learner does not keep the directory locked.
    os.set_inheritable(fd, False)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
    except OSError as err:  # the run's first write: a full disk shows here first
        os.close(fd)
        raise _failed(key, run_dir, f"{str(path)!r} could not be written", err) from err
    return fd


def _failed(key: str, run_dir: Path, what: str, err: OSError) -> CheckpointError:
    return CheckpointError(f"{key}={str(run_dir)!r} is invalid: {what}: {describe_os_error(err)}")
