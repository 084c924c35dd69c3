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

test: setup lint
	$(BIN)/python -m pytest -q -x --durations=15

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

benchmarks: setup
	$(BIN)/python benchmarks/data_pipeline.py
	$(BIN)/python benchmarks/renderer.py
	$(BIN)/python benchmarks/inference.py
	$(BIN)/python benchmarks/training.py --fit --workers 1

clean:
	rm -rf runs .pytest_cache
