# The two commands of the README: `make run` and `make test`. Both set up .venv from nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test install bench figures clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test,ray]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/risnoma run

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The paper's figures from trained agents (about 1.5-2 hours here; resumable): experiments/results/REPORT.md
figures: $(STAMP)
	$(BIN)/risnoma reproduce --full --out experiments/results

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[profile]'
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
