# Two commands for a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: serve demo test lint bench clean apidocs-vendor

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
