# piezoctl — developer tasks.  `make install demo` then `make test` on a fresh machine.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
export OPENBLAS_NUM_THREADS := 1

.PHONY: install demo test bench soak clean

$(BIN)/piezoctl: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,bench]'
	$(BIN)/piezoctl warm-up
	touch $@

install: $(BIN)/piezoctl

# The main job on the embedded virtual stage: the paper's comparison (3 controllers x 3 omega), with its report.
demo: install
	$(BIN)/piezoctl compare

test: install
	$(BIN)/python -m pytest

# Every benchmark in turn (inner loop vs python-control, sweep throughput, track step cost);
# ends with one JSON line merging theirs.
bench: install
	$(BIN)/python benchmarks/run_all.py

# Long-run behaviour of the learning law (10 simulated minutes at 50 rad/s, with and without the Q-filter).
soak: install
	$(BIN)/python benchmarks/soak.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
	find . -name __pycache__ -prune -exec rm -rf {} +
