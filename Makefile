# Two commands for a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
RUN    := $(VENV)/.installed-run
STAMP  := $(VENV)/.installed
APT    ?= apt-get
CHROMIUM ?= /usr/bin/chromium

.PHONY: serve demo test lint bench clean apidocs-vendor

## What the server, the demo's clients and the MAVLink bridge import (no torch, no casadi).
$(RUN): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[service,clients]'
	$(BIN)/python -m compileall -q airspace service clients pharos  # (cold starts: see the Dockerfile)
	touch $(RUN)

## Everything: training, evaluation, maps, and the test tools.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/python -m compileall -q airspace service clients pharos
	touch $(STAMP) $(RUN)

## The main job: the airspace server on the shipped map and model, in-process store.
serve: $(RUN)
	$(BIN)/pharos serve

## The whole system: server, simulated fleet, pedestrian feed, a MAVLink vehicle via the bridge.
demo: $(RUN)
	$(BIN)/pharos demo

## The browser tests drive the system Chromium (Playwright's own download cannot work offline).
## Skipped when it is there; else Debian's package with the least change: no recommended extras,
## and nothing already installed is upgraded (unless CHROMIUM_UPGRADES=yes): the plan is shown first.
$(CHROMIUM):
	@echo "make: the browser tests drive $(CHROMIUM), which is missing: installing Debian's 'chromium'"
	@echo "      ($(APT) install --no-install-recommends; it stops if that would upgrade an installed package)"
	$(APT) update -qq
	@plan=$$($(APT) install -s --no-install-recommends chromium | grep '^Inst ') || true; \
	echo "$$plan" | sed -E 's/^Inst ([^ ]+) \[([^]]+)\].*/  upgrade \1 (installed: \2)/; s/^Inst ([^ ]+) .*/  install \1/'; \
	if echo "$$plan" | grep -q '^Inst [^ ]* \['; then \
	  if [ "$(CHROMIUM_UPGRADES)" != yes ]; then \
	    echo "make: stopped: chromium needs the upgrades above. Allow them with 'make test CHROMIUM_UPGRADES=yes'"; \
	    echo "      or install a Chromium at $(CHROMIUM) yourself."; exit 1; \
	  fi; \
	fi
	$(APT) install -y -q --no-install-recommends chromium

## Lint, then the whole test suite.
test: $(STAMP) $(CHROMIUM)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(RUN)
	$(BIN)/pharos bench core

## Refetch the API docs pages' committed scripts (service/apidocs/): Swagger UI and ReDoc from npm.
SWAGGER_UI_DIST ?= 5.36.0
REDOC ?= 2.5.4
apidocs-vendor:
	set -e; out=$$(pwd)/service/apidocs; tmp=$$(mktemp -d); cd $$tmp; \
	npm pack --silent swagger-ui-dist@$(SWAGGER_UI_DIST) redoc@$(REDOC) >/dev/null; \
	mkdir s r; tar xzf swagger-ui-dist-$(SWAGGER_UI_DIST).tgz -C s; tar xzf redoc-$(REDOC).tgz -C r; \
	cp s/package/swagger-ui-bundle.js s/package/swagger-ui-bundle.js.LICENSE.txt s/package/swagger-ui.css \
	   s/package/favicon-32x32.png r/package/bundles/redoc.standalone.js \
	   r/package/bundles/redoc.standalone.js.LICENSE.txt $$out/; \
	cp s/package/LICENSE $$out/swagger-ui.LICENSE; cp s/package/NOTICE $$out/swagger-ui.NOTICE; \
	cp r/package/LICENSE $$out/redoc.LICENSE; rm -rf $$tmp

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
