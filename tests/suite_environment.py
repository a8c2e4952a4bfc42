"""The environment of the whole suite, set before torch is imported (tests/conftest.py imports it
first). The app's subprocesses inherit it.
"""

from __future__ import annotations

import os
import sys

# Bytecode: where PYTHONDONTWRITEBYTECODE is set (as on CI), every process would parse TorchRL,
# W&B, Ray, pandas and the rest from source again, and the suite starts dozens of app processes.
# The suite writes the bytecode of what it imports instead (into the venv and __pycache__/, as an
# install with pip does), so only the first process to import a module parses it. Measured on a
# 2-core AMD EPYC under load, the app's imports in a venv installed without bytecode: about 14.4
# CPU s a process; 9.5 once written (the same as a venv installed with uv --compile-bytecode).
# An empty value counts as unset.
os.environ["PYTHONDONTWRITEBYTECODE"] = ""
sys.dont_write_bytecode = False

# Inductor compiles in a pool of subprocesses by default (one per core), each of which starts and
# imports torch: with two pytest-xdist workers on two cores the pool buys no parallelism and costs
# that start-up in every process that compiles, the app's subprocess runs included. Measured on a
# 2-core AMD EPYC under load, one cold Inductor test: 79 -> 63 CPU s. Inductor reads it once,
# when torch is imported. A pool size the environment chose is kept. One test goes the way users
# do, with the default pool: the compiled cdpp run of the app (tests/app/test_train_app.py).
COMPILE_THREADS_FROM_ENV = os.environ.get("TORCHINDUCTOR_COMPILE_THREADS")
os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")
