# `make demo` and `make test` work on a fresh clone: they create .venv when missing, install, then run.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo notebooks lint test test-fast benchmarks clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,export]'
	touch $(STAMP)

demo: setup
	$(BIN)/egopose demo --out runs/demo

# installs the [notebooks] extra (jupyter) once, then opens notebooks/ in JupyterLab
notebooks: $(VENV)/.notebooks
	$(BIN)/jupyter lab notebooks

$(VENV)/.notebooks: $(STAMP)
	$(BIN)/pip install -q -e '.[notebooks]'
	touch $@

lint: setup
	$(BIN)/ruff check .

# the suite in parallel (pytest-xdist: one process per core and one more, as many tests wait on a child process, a
# poll or a retry); the `slow` tests are queued first (tests/conftest.py), and every test is handed out on its own
# to whichever worker is free; --durations keeps the slowest in view (docs/development.md)
PYTEST_WORKERS ?= $(shell echo $$(( $$(nproc) + 1 )))
PYTEST_PARALLEL = -n $(PYTEST_WORKERS) --dist load --maxschedchunk 1
test: setup lint
	$(BIN)/python -m pytest -q $(PYTEST_PARALLEL) --durations=25

# the edit loop: unit and recipe tests
test-fast: setup
	$(BIN)/python -m pytest -q $(PYTEST_PARALLEL) tests/unit tests/recipes

benchmarks: setup
	$(BIN)/python benchmarks/data_pipeline.py
	$(BIN)/python benchmarks/renderer.py
	$(BIN)/python benchmarks/inference.py
	$(BIN)/python benchmarks/training.py --fit --workers 1

clean:
	rm -rf runs .pytest_cache
