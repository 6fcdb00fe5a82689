# Two commands for a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: serve demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

## The main job: the airspace server on the shipped map and model, in-process store.
serve: $(STAMP)
	$(BIN)/pharos serve

## The whole system: server, simulated fleet, pedestrian feed, a MAVLink vehicle via the bridge.
demo: $(STAMP)
	$(BIN)/pharos demo

## The browser tests drive the system Chromium (Playwright's own download cannot work offline).
/usr/bin/chromium:
	apt-get install -y chromium || (apt-get update && apt-get install -y chromium)

## Lint, then the whole test suite.
test: $(STAMP) /usr/bin/chromium
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/pharos bench core

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
