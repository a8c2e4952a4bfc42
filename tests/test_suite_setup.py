"""What tests/suite_environment.py sets for the whole suite reaches the processes the tests start."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from suite_environment import COMPILE_THREADS_FROM_ENV


def test_the_app_processes_write_bytecode_and_compile_in_process():
    # The app's subprocesses inherit the suite's environment: bytecode is written whatever
    # PYTHONDONTWRITEBYTECODE said when pytest started, and Inductor compiles in the process
    # (no pool) unless the environment chose a pool size itself.
    import torch._inductor.config as inductor_config

    threads = COMPILE_THREADS_FROM_ENV or "1"
    code = (
        "import sys, torch._inductor.config as c; print(sys.dont_write_bytecode, c.compile_threads)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.stdout.split() == ["False", threads], proc.stderr
    # This process too: the variable was set before torch was first imported.
    assert not sys.dont_write_bytecode and inductor_config.compile_threads == int(threads)


def test_conftest_imports_no_torch():
    # pytest-xdist's controller imports conftest.py and runs its configure hook before it starts
    # the workers, and runs no test: torch, tensordict and TorchRL imported there would hold back
    # every worker's start. (Run as the controller: without the variable xdist sets in workers.)
    code = (
        "import sys; sys.path.insert(0, 'tests'); import conftest; conftest.pytest_configure(None); "
        "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))"
    )
    env = {key: value for key, value in os.environ.items() if key != "PYTEST_XDIST_WORKER"}
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[1],
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]", proc.stdout
