"""What tests/conftest.py sets for the whole suite reaches the processes the tests start."""

from __future__ import annotations

import os
import subprocess
import sys


def test_the_app_processes_write_bytecode_and_compile_in_process():
    # The app's subprocesses inherit the suite's environment: bytecode is written whatever
    # PYTHONDONTWRITEBYTECODE said when pytest started, and Inductor compiles without a pool.
    code = "import os, sys; print(sys.dont_write_bytecode, os.environ['TORCHINDUCTOR_COMPILE_THREADS'])"
    assert os.environ.get("PYTHONDONTWRITEBYTECODE") == "" and not sys.dont_write_bytecode
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    # "1" unless the environment chose a pool size itself (conftest only sets a default).
    assert proc.stdout.split() == ["False", os.environ["TORCHINDUCTOR_COMPILE_THREADS"]], (
        proc.stderr
    )
