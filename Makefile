# Two commands on a fresh machine: `make train` and `make test` (both create .venv first).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
ENV ?= cheetah-run
ARGS ?=

.PHONY: install train test

# torch first, pinned to the local CPU build: the project's range then installs nothing bigger.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install torch==2.13.0
	$(BIN)/pip install -e ".[app,dev]"
	touch $@

install: $(VENV)/.installed

train: install
	$(BIN)/python examples/cdpp.py env=$(ENV) $(ARGS)

test: install
	$(BIN)/python -m pytest -q
