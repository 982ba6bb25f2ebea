# Everything a newcomer needs: `make demo` (the main job on a small default) and `make test`.
# Both create .venv with Python 3.12 and install the package on first use, from requirements.lock
# (every package's exact version and hashes; `make lock` refreshes it), with uv: it installs the
# lock in about a minute where pip took ~9 (no cache either way). uv lives in its own venv
# (.venv-uv, pip-installed at UV_VERSION), not in .venv. It compiles the bytecode as pip does:
# where PYTHONDONTWRITEBYTECODE is set (these machines) nothing compiled later is kept, and every
# process would compile torch and lerobot again (~13 s of CPU per import instead of ~5).
# Python 3.12: PYTHON=... if given, else a python3.12 on PATH that runs (resolved to its real
# executable; a pyenv shim whose selected versions lack 3.12 does not), else `pyenv prefix 3.12`;
# none of them: the targets that need it stop with a one-line error.
ifeq ($(origin PYTHON),undefined)
PYTHON := $(or $(shell python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null),$(shell \
	p=$$(pyenv prefix 3.12 2>/dev/null) && test -x "$$p/bin/python3.12" && echo "$$p/bin/python3.12"))
endif
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
UV_VERSION := 0.13.8
UV := $(VENV)-uv/bin/uv
# the platform the lock is resolved for: the Linux x86_64 machines README's commands run on
LOCK_TARGET := --python-version 3.12 --python-platform x86_64-manylinux_2_28
LOCK_FLAGS ?= --upgrade
export MUJOCO_GL ?= egl
NEED_PYTHON = @test -n "$(PYTHON)" || { echo "error: Python 3.12 not found (no python3.12 on PATH, no pyenv 3.12); set PYTHON=/path/to/python3.12"; exit 1; }

.PHONY: demo test test-fast lint bench clean-demo lock

$(UV):
	$(NEED_PYTHON)
	test -x $(VENV)-uv/bin/python || $(PYTHON) -m venv $(VENV)-uv
	$(VENV)-uv/bin/pip install -q uv==$(UV_VERSION)

$(STAMP): pyproject.toml $(LOCK) | $(UV)
	$(NEED_PYTHON)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(UV) pip install -q --python $(BIN)/python --require-hashes --compile-bytecode -r $(LOCK)
	$(UV) pip install -q --python $(BIN)/python --no-deps --no-build-isolation -e .
	touch $(STAMP)

# Re-resolve requirements.lock from pyproject.toml's ranges (`[test]`, which includes `[scale]`)
# with uv, each package at its newest allowed version (LOCK_FLAGS= keeps the current pins that
# still fit). Needs the package index.
lock: | $(UV)
	cp $(LOCK) $(LOCK).new 2>/dev/null || true  # uv reads the current pins from its output file
	$(UV) pip compile -q pyproject.toml --extra test $(LOCK_TARGET) \
		--generate-hashes --no-header $(LOCK_FLAGS) -o $(LOCK).new
	{ echo '# The exact versions `make demo` and `make test` install (Python 3.12, Linux x86_64).'; \
	  echo '# Made by `make lock` (uv pip compile pyproject.toml --extra test); do not edit by hand.'; \
	  cat $(LOCK).new; } > $(LOCK) && rm $(LOCK).new

demo: $(STAMP)
	$(BIN)/ccrig demo --out demo

# Tests run in parallel workers (pytest-xdist, one per core): most of a test's time is process
# start-up, imports and waiting on subprocesses, which overlap well.
# mypy runs beside the tests, not as one of them: cold (a fresh clone) it takes ~1 min of one
# core, which as a test was the suite's longest tail (264 s beside the other worker), and before
# them it left the other core idle that minute. Its report is printed after the tests'; either
# failing fails the target.
test: $(STAMP)
	$(BIN)/ruff check .
	@report=$$(mktemp); $(BIN)/mypy > $$report 2>&1 & typing=$$!; \
	$(BIN)/python -m pytest -q -n auto; tests=$$?; \
	wait $$typing; typed=$$?; echo "mypy:"; cat $$report; rm -f $$report; \
	[ $$tests -eq 0 ] && [ $$typed -eq 0 ]

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/run_all.py
