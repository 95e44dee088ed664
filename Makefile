# The two commands of the README: `make run` and `make test`. Both set up .venv from nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint install bench figures clean mypy-links

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# pip byte-compiles the installed modules one at a time; compileall does it on every core (the install
# 103-105 s against 121-147 s, two of each, 2026-12-23). They are compiled at install because this
# machine sets PYTHONDONTWRITEBYTECODE=1: left to the first import, every process the tests start would
# compile torch again (a suite run that way took 807 s against 531).
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --no-compile -e '.[test,ray,tensorboard]'
	$(BIN)/python -m compileall -qq -j 0 $$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))') \
	  || true  # as pip's own step, it skips what does not compile here (a test file of torch's for Python 3.12)
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/risnoma run

# mypy reads risnoma.* through links to the package folders (the top-level ones with an __init__.py) under
# build/mypy-path: the editable install's import hook is invisible to it (pyproject.toml [tool.mypy])
MYPY_LINKS := build/mypy-path/risnoma
mypy-links:
	mkdir -p $(MYPY_LINKS)
	for p in $(patsubst %/__init__.py,%,$(wildcard */__init__.py)); do ln -sfn ../../../$$p $(MYPY_LINKS)/$$p; done

# ruff (lint and format) and mypy (types), configured in pyproject.toml, before the tests
lint: $(STAMP) mypy-links
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

# Parallel (pytest-xdist, addopts); coverage of the package, least-covered files first (pyproject.toml)
test: $(STAMP) mypy-links
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q --cov --cov-report=term

# The paper's figures from trained agents (about 1.5-2 hours here; resumable): experiments/results/REPORT.md
figures: $(STAMP)
	$(BIN)/risnoma reproduce --full --out experiments/results

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[profile]'
	for b in bench/[!_]*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .mypy_cache build/mypy-path .coverage
