# piezoctl — developer tasks.  `make install demo` then `make test` on a fresh machine.
# `make install` installs what piezoctl needs to run; `make test` adds the test and lint
# extras, `make bench` the benchmark extra, each once (a stamp file in the venv).
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
PIP     := $(BIN)/pip install --quiet
export OPENBLAS_NUM_THREADS := 1

.PHONY: install demo test lint bench soak clean

$(BIN)/piezoctl: pyproject.toml
	$(PY) -m venv $(VENV)
	$(PIP) --upgrade pip
	$(PIP) -e .
	$(BIN)/piezoctl warm-up
	touch $@

install: $(BIN)/piezoctl

$(VENV)/.test-extras: $(BIN)/piezoctl pyproject.toml
	$(PIP) -e '.[test,lint]'
	touch $@

$(VENV)/.bench-extras: $(BIN)/piezoctl pyproject.toml
	$(PIP) -e '.[bench]'
	touch $@

# The main job on the embedded virtual stage: the paper's comparison (3 controllers x 3 omega), with its report.
demo: install
	$(BIN)/piezoctl compare

# Layers, lint and types first (seconds), so that CI fails on them before the suite runs.
lint: $(VENV)/.test-extras
	$(BIN)/lint-imports
	$(BIN)/ruff check piezoctl tests
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest

# Every benchmark in turn (inner loop vs python-control, sweep throughput, track step cost);
# ends with one JSON line merging theirs.
bench: $(VENV)/.bench-extras
	$(BIN)/python benchmarks/run_all.py

# Long-run behaviour of the learning law (10 simulated minutes at 50 rad/s, with and without the Q-filter),
# then the kill -9 battery: 200 kills of the trace writer, 20 of a session's supervisor, and the tally.
soak: install
	$(BIN)/python benchmarks/soak.py
	$(BIN)/python benchmarks/soak_kill.py --trials 200 --session-trials 20

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
	find . -name __pycache__ -prune -exec rm -rf {} +
