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
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test,notebooks,bench]"
	touch $@ $(STAMP)

demo: $(STAMP)
	$(BIN)/jaxik demo

# Two workers, whole files per worker (module-scoped fixtures compile once per file): the
# suite is mostly single-threaded XLA compilation, so this halves it on a 2-core machine.
test: $(TEST_STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile

bench: $(TEST_STAMP)
	$(BIN)/python -m benchmarks.bench_fk
	$(BIN)/python -m benchmarks.bench_bspline
	$(BIN)/python -m benchmarks.bench_ik
	$(BIN)/python -m benchmarks.bench_edit
	$(BIN)/python -m benchmarks.bench_skinning

lint: $(TEST_STAMP)
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) jaxik-demo .pytest_cache
