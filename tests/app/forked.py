"""The app's command lines as real processes, forked from one that has already imported torch.

A new interpreter spends most of a short run importing torch, TorchRL and Hydra (about 5 s of
a 400-frame run's 8). The tests that need a process of the run's own (its pid holds the lock,
a crash point kills it, a signal stops it, its exit code is the operating system's) run it here
instead: a ``forkserver`` that imported those libraries once forks a child per command line,
which runs the script as ``python <script> <args>`` would, with its own environment, folder and
standard streams. The import phase itself is what a forked child skips: the tests of a Ctrl-C
during the imports start a new interpreter.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import runpy
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

from torchrl_cdpp.app.cli import MULTIRUN_ARGS

#: What the fork server imports once: what every command line of the app imports first, and
#: what a finished run imports last to draw its learning curve (about 1.5 s of a short run).
PRELOAD = [
    "torch",
    "tensordict",
    "torchrl",
    "hydra",
    "omegaconf",
    "torchrl_cdpp.app.launch",
    "pandas",
    "matplotlib.pyplot",
]
#: What a command line's environment may set otherwise than the server's and still be forked:
#: what the app and W&B read when they run, not when they are imported. Anything else (MuJoCo's
#: OpenGL backend, torch's logging and Inductor settings, the interpreter's own variables, the
#: thread counts) starts a new interpreter, as does a multirun through another launcher than
#: Hydra's basic one (joblib's workers hang in a fork).
READ_WHEN_RUN = (
    "TORCHRL_CDPP_",
    "WANDB_",
    "HYDRA_",  # HYDRA_FULL_ERROR; HYDRA_MAIN_MODULE, which an in-process run of a test sets
    "PYTEST_",  # pytest's own, per test
    "PYGAME_HIDE_SUPPORT_PROMPT",  # set when gymnasium is imported, read when pygame is
)

_context = None
_server_env: dict = {}


def _forkserver():
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _context.set_forkserver_preload(PRELOAD)
        # The server starts now, with this environment and one thread (as the runs use); the
        # test process's own environment is left as it was.
        saved = dict(os.environ)
        os.environ["OMP_NUM_THREADS"] = "1"
        try:
            multiprocessing.forkserver.ensure_running()
            _server_env.update(_compared(os.environ))
        finally:
            os.environ.clear()
            os.environ.update(saved)
    return _context


def _compared(env) -> dict:
    return {k: v for k, v in env.items() if not k.startswith(READ_WHEN_RUN)}


def _forkable(args, env: dict) -> bool:
    _forkserver()  # the environment to compare with is the server's
    # Hydra's basic launcher (the app's default) runs a multirun's jobs one after another in
    # the process itself; any other launcher, or a setting of one, starts a new interpreter.
    launched = MULTIRUN_ARGS & set(args) and any(
        ("hydra/launcher" in arg or "hydra.launcher" in arg) and arg != "hydra/launcher=basic"
        for arg in args
    )
    return not launched and _compared(env) == _server_env


def _main(
    script: str, args: list[str], env: dict, cwd: str, out: str, err: str, start_method: str | None
) -> None:
    """The child: ``python <script> <args>`` with ``env`` in ``cwd``, streams to ``out``/``err``."""
    os.setsid()  # its own process group: a timeout ends its workers with it
    if start_method is not None:
        multiprocessing.set_start_method(start_method, force=True)
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
    sys.argv = [script, *args]
    sys.path[0] = str(Path(script).parent)  # as the interpreter sets it for a script
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as exit_:
        if isinstance(exit_.code, int) or exit_.code is None:
            code = exit_.code or 0
        else:  # sys.exit("message"), as the interpreter reports it
            print(exit_.code, file=sys.stderr)
            code = 1
    except BaseException:  # noqa: BLE001 - reported as the interpreter would, exit status 1
        traceback.print_exc()
        code = 1
    finally:
        threading._shutdown()  # as the interpreter's exit: non-daemon threads are waited for
        atexit._run_exitfuncs()  # a forked child ends with os._exit, which runs none
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)


class Started:
    """A forked command line in progress: the part of ``subprocess.Popen`` the tests use.

    Its ``pid`` is the command line's own process (a lock it takes holds its pid), the leader
    of a session of its own; its exit status reads as Popen's (``-N`` for signal ``N``). As
    Popen's, :meth:`communicate` returns once the command line and every process it started
    (collector workers, which hold its streams in a new interpreter too) have ended.
    """

    def __init__(self, process, args: list[str], tmp: tempfile.TemporaryDirectory):
        self._process, self.args, self._tmp = process, args, tmp
        self.pid = process.pid
        self.returncode = None
        _running.add(self)

    def poll(self) -> int | None:
        self.returncode = self._process.exitcode
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # as Popen's: nothing once it has ended (its pid is reaped)
            os.kill(self.pid, sig)

    def kill(self) -> None:
        """Ends the command line and whatever of its session still runs."""
        if self.poll() is None:  # by pid: before its setsid it has no session of its own
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
        for pid in _session(self.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        """Waits for the end of its session and returns its standard streams; past ``timeout``
        all of it is ended and ``TimeoutExpired`` raised."""
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            self.wait(timeout)
            while _session(self.pid):  # a worker that outlives the command line
                if deadline is not None and time.monotonic() > deadline:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                time.sleep(0.05)
        except subprocess.TimeoutExpired:
            self.kill()
            self._process.join()
            raise
        _running.discard(self)
        # (a child that died before it opened its streams, in the fork server's set-up, has none)
        paths = [Path(self._tmp.name, name) for name in OUTS]
        out, err = (path.read_text(errors="replace") if path.is_file() else "" for path in paths)
        return out, err

    def __enter__(self) -> Started:
        return self

    def __exit__(self, *exc) -> None:  # a test that failed half-way leaves nothing running
        self.kill()
        self._process.join()
        _running.discard(self)
        self._tmp.cleanup()


def _session(sid: int) -> list[int]:
    """The processes of session ``sid`` that have not ended (zombies aside)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # it ended while we looked
            continue
        state, _ppid, _pgrp, session = text[text.rindex(")") + 2 :].split()[:4]
        if state != "Z" and int(session) == sid:
            found.append(int(stat.parent.name))
    return found


#: The command lines started and not yet waited for: a test that left one running (it failed
#: half-way) must not keep its pytest worker waiting at exit, where multiprocessing joins them.
_running: set[Started] = set()


@atexit.register  # registered after multiprocessing's exit function: it runs before that one
def _end_the_running() -> None:
    for proc in list(_running):
        proc.__exit__()


OUTS = ("out", "err")


def start(
    script: Path, *args: str, env: dict, cwd: Path, spawn_workers: bool = False
) -> Started | subprocess.Popen:
    """``subprocess.Popen([python, script, *args], ..., stdout=PIPE, stderr=PIPE, text=True)``,
    forked; a new interpreter where the environment or a multirun needs one (see READ_WHEN_RUN).

    The processes the command line starts (collector workers) start the fork server's way: a
    fork server of the command line's own imports its modules once and forks each of them.
    With ``spawn_workers`` they start as in a new interpreter that imported TorchRL: spawned,
    children of the command line's process, each importing torch itself (seconds more each).
    Either way they are in the command line's session, which :meth:`Started.kill` ends.
    """
    argv = [sys.executable, str(script), *args]
    if not _forkable(args, env):
        return subprocess.Popen(
            argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    tmp = tempfile.TemporaryDirectory(prefix="forked-")
    out, err = (os.path.join(tmp.name, name) for name in OUTS)
    process = _forkserver().Process(
        target=_main,
        args=(
            str(script),
            list(args),
            dict(env),
            str(cwd),
            out,
            err,
            "spawn" if spawn_workers else None,
        ),
    )
    process.start()
    return Started(process, argv, tmp)


def run(
    script: Path, *args: str, env: dict, cwd: Path, timeout: float = 300
) -> subprocess.CompletedProcess:
    """``subprocess.run([python, script, *args], ...)``'s result, from a forked process."""
    if not _forkable(args, env):
        return subprocess.run(
            [sys.executable, str(script), *args],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    with start(script, *args, env=env, cwd=cwd) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise subprocess.TimeoutExpired([str(script), *args], timeout) from None
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
