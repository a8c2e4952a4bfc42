"""The Hydra entry points' wrapper: a bad command line is one ``error:`` line, exit 2.

Hydra reports a composition error (a wrongly typed value, an unknown key) on several lines
and adds a note about ``HYDRA_FULL_ERROR``. :func:`run_hydra` lets such errors reach it and
prints their message on one line that names the key; any other exception keeps its traceback.
A user who sets ``HYDRA_FULL_ERROR`` gets Hydra's own report.

Hydra creates ``hydra.run.dir`` before the app's ``main`` runs: a path there that is a file, or
where nothing can be created, is refused first, by name.

In a multirun (``-m``) a job that is refused does not end the sweep: :func:`refuse` prints its
error and marks the job failed, the other jobs run, and the sweep ends with one line listing
the failed jobs (exit 2, or 3 when one diverged).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from torchrl_cdpp.app.atomic import WRITE_FAILURES, describe_os_error
from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.rundir import check_run_path
from torchrl_cdpp.app.settings import one_line

__all__ = [
    "INTERRUPTED_STARTING",
    "MULTIRUN_ARGS",
    "JobFailed",
    "interrupted",
    "one_line_hydra_error",
    "refuse",
    "run_hydra",
]


class JobFailed(Exception):
    """A job of a multirun was refused; Hydra records it as failed and runs the next one."""

    def __init__(self, message: str, code: int) -> None:
        # Both in args: a launcher of other processes (joblib) pickles it back to the sweep.
        super().__init__(message, code)

    @property
    def code(self) -> int:
        return self.args[1]

    def __str__(self) -> str:
        return self.args[0]


#: The file where the jobs of a multirun record their refusals, one JSON line each: the jobs of
#: a launcher of other processes (joblib) inherit it, and Hydra re-raises only the first.
FAILED_JOBS = "TORCHRL_CDPP_FAILED_JOBS"


def _record(failed: JobFailed) -> None:
    """Best effort: a job that cannot record its refusal (another host's /tmp) still raises it."""
    path = os.environ.get(FAILED_JOBS)
    if not path:
        return
    line = json.dumps({"message": str(failed), "code": failed.code}) + "\n"
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)  # run_hydra's file: never created here
        with open(fd, "ab", buffering=0) as f:  # one write per line: jobs never interleave
            f.write(line.encode())


def _recorded(path: str) -> list[JobFailed]:
    with open(path) as f:
        return [JobFailed(**json.loads(line)) for line in f if line.strip()]


def refuse(message: str, code: int, hydra_cfg) -> NoReturn:
    """Prints ``error: message``; ends the process with ``code``, or in a multirun the job only.

    Args:
        hydra_cfg: the job's Hydra config (``HydraConfig.get()``): its mode, number and
            overrides.
    """
    from hydra.types import RunMode

    print(f"error: {message}", file=sys.stderr, flush=True)
    if hydra_cfg.mode != RunMode.MULTIRUN:
        sys.exit(code)
    job = f"#{hydra_cfg.job.num} ({' '.join(hydra_cfg.overrides.task)})"
    failed = JobFailed(f"{job}: {message}", code)
    _record(failed)
    raise failed


def one_line_hydra_error(err: BaseException) -> str:
    """A Hydra or OmegaConf error and its cause (:func:`~torchrl_cdpp.app.settings.one_line`
    each), on one line that names the key.

    Example:
        >>> from omegaconf import OmegaConf
        >>> from omegaconf.errors import ValidationError
        >>> from torchrl_cdpp.app.config import ReplayBufferConfig
        >>> cfg = OmegaConf.structured(ReplayBufferConfig)
        >>> try:
        ...     cfg.size = "abc"
        ... except ValidationError as err:
        ...     print(one_line_hydra_error(err))
        size: Value 'abc' of type 'str' could not be converted to Integer
    """
    parts = [part for part in (err, err.__cause__) if part is not None and str(part).strip()]
    message = "; ".join(dict.fromkeys(one_line(part) for part in parts)) or type(err).__name__
    key = next((part.full_key for part in parts if getattr(part, "full_key", None)), None)
    return f"{key}: {message}" if key and key not in message else message


def run_dir_override(argv: Sequence[str]) -> str | None:
    """The last ``hydra.run.dir=`` of a command line (``+`` / ``++`` prefixed too), else None."""
    found = None
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == "hydra.run.dir":
            found = value
    return found


#: What makes a command line a multirun (``tests/app/forked.py`` reads it too).
MULTIRUN_ARGS = frozenset({"-m", "--multirun", "hydra.mode=MULTIRUN"})

#: Ctrl-C before the run's directory holds anything (``examples/*.py`` print it for the imports).
INTERRUPTED_STARTING = "interrupted (SIGINT) while starting; nothing was written"

_sigint = {"seen": False}


def _interrupt(signum, frame) -> None:
    """Python's own SIGINT handler (a KeyboardInterrupt), remembering that it came."""
    _sigint["seen"] = True
    raise KeyboardInterrupt


def interrupted() -> bool:
    """Whether Ctrl-C came during this command line's start: a library that was interrupted
    part-way (OmegaConf, Hydra) may raise an error of its own instead of the KeyboardInterrupt,
    and that error is then the interruption's, not the input's."""
    return _sigint["seen"]


def run_hydra(main: Callable[[], object], argv: Sequence[str] | None = None) -> None:
    """Runs a ``hydra.main``-decorated ``main``; its composition errors exit 2 on one line.

    ``argv``: the command line Hydra reads (default ``sys.argv[1:]``), whose ``hydra.run.dir``
    is checked before Hydra creates it.
    """
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    args = sys.argv[1:] if argv is None else argv
    run_dir = run_dir_override(args)
    if run_dir and "${" not in run_dir:  # an interpolation is Hydra's to resolve
        try:
            check_run_path(Path(run_dir).expanduser(), "hydra.run.dir")
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
    if os.environ.get("HYDRA_FULL_ERROR"):
        main()
        return
    # Hydra re-raises instead of printing its own report while this is set.
    os.environ["HYDRA_FULL_ERROR"] = "1"
    failed_jobs = None
    try:  # where a multirun's jobs record their refusals; without it, the first one is named
        fd, failed_jobs = tempfile.mkstemp(prefix="torchrl-cdpp-failed-jobs-")
        os.close(fd)
        os.environ[FAILED_JOBS] = failed_jobs
    except OSError:
        pass
    _sigint["seen"] = False
    previous = signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGINT, _interrupt)
    except ValueError:  # not the main thread: signals are the main thread's
        previous = None
    try:
        main()
    except (HydraException, OmegaConfBaseException) as err:
        print(
            f"error: {INTERRUPTED_STARTING if interrupted() else one_line_hydra_error(err)}",
            file=sys.stderr,
        )
        sys.exit(2)
    except OSError as err:  # Hydra's own records (.hydra/, the job's log) on a full disk
        if err.errno not in WRITE_FAILURES:
            raise
        where = repr(err.filename) if err.filename else "the run's records"
        print(f"error: {where} could not be written: {describe_os_error(err)}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:  # composing, checking: the run's own loop stops on the first
        if MULTIRUN_ARGS & set(args):
            print("error: interrupted (SIGINT): the multirun stops here", file=sys.stderr)
        else:
            print(f"error: {INTERRUPTED_STARTING}", file=sys.stderr)
        sys.exit(2)
    except JobFailed as err:  # a multirun whose other jobs all ran; Hydra raised the first
        failed = (_recorded(failed_jobs) if failed_jobs else []) or [err]
        print(
            f"error: multirun: {len(failed)} job(s) failed, the others ran: "
            + "; ".join(str(job) for job in failed),
            file=sys.stderr,
        )
        sys.exit(max(job.code for job in failed))
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        _sigint["seen"] = False  # a later command line in this process starts afresh
        del os.environ["HYDRA_FULL_ERROR"]
        if failed_jobs:
            os.environ.pop(FAILED_JOBS, None)
            os.unlink(failed_jobs)
