# Everything a newcomer needs: `make demo` (the main job on a small default) and `make test`.
# Both create .venv with Python 3.12 and install the package on first use.
PYTHON ?= $(shell test -x /root/.pyenv/versions/3.12.1/bin/python && echo /root/.pyenv/versions/3.12.1/bin/python || command -v python3.12)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test test-fast lint bench clean-demo

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: Python 3.12 not found; set PYTHON=/path/to/python3.12"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ccrig demo --out demo

# Tests run in parallel workers (pytest-xdist, one per core): most of a test's time is process
# start-up, imports and waiting on subprocesses, which overlap well.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n auto

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python bench/run_all.py
