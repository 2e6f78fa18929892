PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[studio]"
	touch $@

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test,notebooks,bench,studio]"
	touch $@ $(STAMP)

demo: $(STAMP)
	$(BIN)/jaxik demo

# Three workers, whole files per worker (module-scoped fixtures compile once per file): the
# suite is mostly single-threaded XLA compilation, and a worker waiting on a notebook kernel or
# a subprocess leaves its core to another. The heaviest files go first (tests/conftest.py),
# in that order: xdist would otherwise order files by their number of tests. On the 2-core machine: 10.6 min serial, 6.7 min
# with 2 workers, 5.8 min with 3. --durations lists the slowest tests in the CI log.
# Then the float32 set, as users run jaxik (float32, XLA's default flags), in processes of
# its own: x64 and the XLA flags are process-wide (tests/conftest.py). Its tests are spread
# over two workers (the cores are free by then): 52 s against 66 s in one.
test: $(TEST_STAMP)
	$(BIN)/python -m pytest -n 3 --dist loadfile --no-loadscope-reorder --durations=15
	JAXIK_TEST_FLOAT32=1 $(BIN)/python -m pytest -q -n 2 --dist load tests/test_float32.py

bench: $(TEST_STAMP)
	$(BIN)/python -m benchmarks.bench_fk
	$(BIN)/python -m benchmarks.bench_bspline
	$(BIN)/python -m benchmarks.bench_ik
	$(BIN)/python -m benchmarks.bench_edit
	$(BIN)/python -m benchmarks.bench_skinning
	$(BIN)/python -m benchmarks.bench_studio

lint: $(TEST_STAMP)
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) jaxik-demo .pytest_cache
