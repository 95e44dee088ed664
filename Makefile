# The two commands of the README: `make run` and `make test`. Both set up .venv from nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint install bench figures clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test,ray,tensorboard]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/risnoma run

# ruff: lint and format (configured in pyproject.toml), in seconds, before the tests
lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

# Parallel (pytest-xdist, addopts); coverage of the package, least-covered files first (pyproject.toml)
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q --cov --cov-report=term

# The paper's figures from trained agents (about 1.5-2 hours here; resumable): experiments/results/REPORT.md
figures: $(STAMP)
	$(BIN)/risnoma reproduce --full --out experiments/results

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[profile]'
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .coverage
