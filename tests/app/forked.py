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
import traceback
from pathlib import Path

from torchrl_cdpp.app.cli import MULTIRUN_ARGS

#: What the fork server imports once: what every command line of the app imports first.
PRELOAD = ["torch", "tensordict", "torchrl", "hydra", "omegaconf", "torchrl_cdpp.app.launch"]
#: What a command line's environment may set otherwise than the server's and still be forked:
#: what the app and W&B read when they run, not when they are imported. Anything else (MuJoCo's
#: OpenGL backend, torch's logging and Inductor settings, the interpreter's own variables, the
#: thread counts) starts a new interpreter, as does a multirun (joblib's workers hang in a fork).
READ_WHEN_RUN = ("TORCHRL_CDPP_", "WANDB_", "HYDRA_FULL_ERROR", "PYTEST_")  # pytest's own per test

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


def _main(script: str, args: list[str], env: dict, cwd: str, out: str, err: str) -> None:
    """The child: ``python <script> <args>`` with ``env`` in ``cwd``, streams to ``out``/``err``."""
    os.setsid()  # its own process group: a timeout ends its workers with it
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


def run(
    script: Path, *args: str, env: dict, cwd: Path, timeout: float = 300
) -> subprocess.CompletedProcess:
    """``subprocess.run([python, script, *args], ...)``'s result, from a forked process."""
    context = _forkserver()
    if MULTIRUN_ARGS & set(args) or _compared(env) != _server_env:
        return subprocess.run(
            [sys.executable, str(script), *args],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    with tempfile.TemporaryDirectory(prefix="forked-") as tmp:
        out, err = os.path.join(tmp, "out"), os.path.join(tmp, "err")
        proc = context.Process(
            target=_main, args=(str(script), list(args), dict(env), str(cwd), out, err)
        )
        proc.start()
        try:
            proc.join(timeout)
        finally:  # a timeout, or the test itself interrupted: the run and its workers end
            if proc.exitcode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.join()
                raise subprocess.TimeoutExpired([str(script), *args], timeout)
        return subprocess.CompletedProcess(
            [sys.executable, str(script), *args],
            proc.exitcode,
            Path(out).read_text(errors="replace"),
            Path(err).read_text(errors="replace"),
        )
