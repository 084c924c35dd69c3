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

# the suite in parallel (one process per core, pytest-xdist), then the tests that must run alone (marker serial:
# process groups and signals, several DDP processes); --durations keeps the slowest in view (docs/development.md)
PYTEST_WORKERS ?= auto
test: setup lint
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) -m "not serial" --durations=25
	$(BIN)/python -m pytest -q -m serial --durations=10

# the edit loop: unit and recipe tests
test-fast: setup
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) tests/unit tests/recipes

benchmarks: setup
	$(BIN)/python benchmarks/data_pipeline.py
	$(BIN)/python benchmarks/renderer.py
	$(BIN)/python benchmarks/inference.py
	$(BIN)/python benchmarks/training.py --fit --workers 1

clean:
	rm -rf runs .pytest_cache
