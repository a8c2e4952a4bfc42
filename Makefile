# Two commands on a fresh machine: `make train` and `make test` (both create .venv first).
# `make ci` is what CI runs (.ci/run): the full suite on the current TorchRL release in .venv,
# then the fast tier on the previous release in its own .venv014.
PYTHON ?= python3
# The TorchRL / tensordict releases under test (torchrl_cdpp/_compat.py lists the same).
TORCHRL_CURRENT ?= 0.15
TORCHRL_PREVIOUS ?= 0.14
VENV := .venv
VENV_PREVIOUS := .venv$(subst .,,$(TORCHRL_PREVIOUS))
BIN := $(VENV)/bin
ENV ?= cheetah-run
ARGS ?=

.PHONY: install install-previous train test test-previous ci

# torch first, with pip, pinned to the local CPU build: the project's range then installs nothing
# bigger. The rest with uv (installed into the venv by pip), much faster than pip (CI
# builds two venvs from scratch). uv reads PyPI and its own settings, not pip's (pip.conf's
# find-links, indexes and constraints): torch==2.13.0 is repeated so that it keeps the build pip
# put there whatever else asks for torch, and --native-tls takes the system's certificates as
# pip.conf's cert does. Should uv fail, pip installs the same requirements. Without make, plain pip
# does the same (docs/APP.md). Neither pip nor uv writes bytecode here: pip is told --no-compile
# (installing torch and uv took 71 s with pip's bytecode for torch, sympy and networkx, 19 s
# without, on a loaded 2-core machine) and uv writes none unless asked (--compile-bytecode: a venv
# took 210 s instead of 90). Python writes the bytecode of what a process imports, on first import,
# where PYTHONDONTWRITEBYTECODE is unset; the suite writes it whatever that says
# (tests/suite_environment.py). $(1): the venv, $(2): the TorchRL / tensordict release.
project_requirements = -e ".[app,dev]" "torchrl==$(1).*" "tensordict==$(1).*"

define make_venv
	$(PYTHON) -m venv $(1)
	$(1)/bin/pip install --no-compile --upgrade pip
	$(1)/bin/pip install --no-compile torch==2.13.0 "uv>=0.5"
	$(1)/bin/uv pip install --native-tls --python $(1)/bin/python torch==2.13.0 $(call project_requirements,$(2)) \
		|| $(1)/bin/pip install --no-compile $(call project_requirements,$(2))
	touch $(1)/.installed
endef

$(VENV)/.installed: pyproject.toml Makefile
	$(call make_venv,$(VENV),$(TORCHRL_CURRENT))

$(VENV_PREVIOUS)/.installed: pyproject.toml Makefile
	$(call make_venv,$(VENV_PREVIOUS),$(TORCHRL_PREVIOUS))

install: $(VENV)/.installed

install-previous: $(VENV_PREVIOUS)/.installed

train: install
	$(BIN)/python examples/cdpp.py env=$(ENV) $(ARGS)

# The full suite, on TorchRL $(TORCHRL_CURRENT), in two pytest-xdist workers (CI has 2 cores).
test: install
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

# The fast tier (no end-to-end runs of the app, no benchmark runs, one compiled update), on
# TorchRL $(TORCHRL_PREVIOUS), in two pytest-xdist workers.
test-previous: install-previous
	$(VENV_PREVIOUS)/bin/python -m pytest -q -n 2 --dist worksteal -m "not slow"

ci:
	.ci/run
