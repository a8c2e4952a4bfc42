"""The app's command lines, run in the test's own process: what a subprocess prints, in a second.

``examples/cdpp.py`` and ``examples/evaluate.py`` are loaded as modules and their ``main`` is run
through :func:`torchrl_cdpp.app.cli.run_hydra` with ``sys.argv`` set, as ``python <script>
<args>`` runs it: the same Hydra parsing, composition, error wrapper and exit codes, without a
new interpreter (about 10 s of imports) per case. A few cases of each kind still run in a real
subprocess in their test files.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import io
import logging
import os
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "examples" / "cdpp.py"
EVALUATE = ROOT / "examples" / "evaluate.py"


class Finished(NamedTuple):
    """A command line's exit code, standard error and output, as ``subprocess.run`` reports them."""

    returncode: int
    stderr: str
    stdout: str = ""


@functools.cache
def _script(path: Path):
    spec = importlib.util.spec_from_file_location(f"example_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def run_command_line(script: Path, *args: str, monkeypatch) -> Finished:
    """``python <script> <args>`` in this process, with what it writes to stderr."""
    from hydra.core.global_hydra import GlobalHydra

    from torchrl_cdpp.app.cli import run_hydra

    module = _script(script)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)  # run_hydra sets it as a real run does
    # Hydra finds conf/ relative to the script's file when it runs as __main__, as it does here.
    monkeypatch.setenv("HYDRA_MAIN_MODULE", "__main__")
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    # Hydra's logging set-up (logging.config.dictConfig) closes every handler it finds, pytest's
    # own included: as Hydra's pytest plugin does, the in-process run leaves logging alone.
    monkeypatch.setattr("hydra._internal.hydra.configure_log", _no_logging_set_up)
    monkeypatch.setattr("hydra.core.utils.configure_log", _no_logging_set_up)
    GlobalHydra.instance().clear()
    logs = _logging_state()
    # The app sets MUJOCO_GL for its own process (launch._quiet_simulators). A subprocess's
    # environment ends with it; this run's must too, or a later subprocess of the same pytest
    # worker (a video test) inherits MUJOCO_GL=disable and cannot render.
    environ = dict(os.environ)
    # Streams of our own, never closed: a logging handler made during the run (a library's first
    # imported here) keeps a reference to them, and pytest closes its capture streams after the
    # test: a later write to one would fail.
    err, out = io.StringIO(), io.StringIO()
    code = 0
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            run_hydra(module.main)
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    finally:
        GlobalHydra.instance().clear()
        _restore_logging(logs)
        os.environ.clear()
        os.environ.update(environ)
    return Finished(code, err.getvalue(), out.getvalue())


def _no_logging_set_up(*args, **kwargs) -> None:
    """Stands in for Hydra's ``configure_log``."""


def _loggers() -> dict[str, logging.Logger]:
    known = logging.root.manager.loggerDict.items()
    return {"": logging.root} | {n: lg for n, lg in known if isinstance(lg, logging.Logger)}


def _logging_state() -> dict[str, tuple]:
    return {
        name: (list(lg.handlers), lg.level, lg.propagate, lg.disabled)
        for name, lg in _loggers().items()
    }


def _restore_logging(state: dict[str, tuple]) -> None:
    for name, lg in _loggers().items():
        handlers, level, propagate, disabled = state.get(name, ([], logging.NOTSET, True, False))
        lg.handlers[:] = handlers
        lg.setLevel(level)
        lg.propagate, lg.disabled = propagate, disabled


def assert_one_error_line(proc, named: str) -> None:
    """Exit code 2 and one ``error: `` line naming ``named``: no traceback, no Hydra hint.

    ``proc`` is what :func:`run_command_line` or ``subprocess.run`` returned.
    """
    assert proc.returncode == 2, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and named in errors[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "HYDRA_FULL_ERROR" not in proc.stderr, proc.stderr[-3000:]
