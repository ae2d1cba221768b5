# Every target installs what it needs into .venv on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=
# pytest-xdist worker processes for the tests: one per core of a 2-core machine; 0 runs them in this process.
PYTEST_WORKERS ?= 2
# the slowest tests, listed after every run: the suite must stay under 15 minutes on 2 cores.
PYTEST_DURATIONS ?= 20

.PHONY: install demo test test-all lint format type bench clean

$(STAMP): setup.cfg pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned: it is the CPU build on this machine kind; anything else pulls a CUDA build.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[tests,zoo]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m sb3_latent_barrier.demo

test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -q -n $(PYTEST_WORKERS) --durations=$(PYTEST_DURATIONS) $(PYTEST_ARGS)

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --durations=$(PYTEST_DURATIONS) $(PYTEST_ARGS)

LINT_PATHS := sb3_latent_barrier envs_bullet tests benchmarks

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)

format: $(STAMP)
	$(BIN)/ruff format $(LINT_PATHS)

type: $(STAMP)
	$(BIN)/mypy sb3_latent_barrier envs_bullet benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/env_throughput.py --json benchmarks/results/env_throughput.json

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .mypy_cache .ruff_cache
