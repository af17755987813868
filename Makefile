# Common tasks. `make run` sets up and serves the shipped models; `make test` sets up and tests.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip

.PHONY: setup setup-dev run test lint bench models browser-deps clean

setup:
	$(PIP) install -q -e .

setup-dev:
	$(PIP) install -q -e ".[dev]"

run: setup
	shapespace serve

browser-deps:
	@test -x /usr/bin/chromium || (apt-get update -qq && apt-get install -y -qq chromium)

test: setup-dev browser-deps
	ruff check .
	$(PYTHON) -m pytest -q

lint:
	ruff check .

bench: setup-dev
	$(PYTHON) benchmarks/run_all.py

models: setup
	$(PYTHON) scripts/build_models.py

clean:
	rm -rf build *.egg-info .pytest_cache .ruff_cache
