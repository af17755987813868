# Common tasks. `make run` sets up and serves the shipped models; `make test` sets up and tests.
#
# Everything installs into a virtual environment: the active one ($VIRTUAL_ENV) or else
# ./.venv, created on first use. Installs come from the locks in requirements/ (the exact
# versions the tests passed with); pyproject.toml keeps the compatible ranges.
#   make lock          re-resolve the locks after a dependency change in pyproject.toml
#                      (keeps the pinned versions that still fit, adds what is new)
#   make lock-upgrade  re-resolve everything to the newest versions the ranges allow
#   make test-latest   the tests in a fresh venv against the newest versions (no lock):
#                      drift shows here before a user meets it
PYTHON ?= python3
VENV ?= $(or $(VIRTUAL_ENV),.venv)
VPY := $(VENV)/bin/python
PIP := $(VPY) -m pip
LATEST_VENV ?= build/venv-latest
# The locks are for CPython 3.11 on x86_64 Linux (the project's machines and CI).
UV_COMPILE = $(VPY) -m uv pip compile pyproject.toml --quiet --python-version 3.11 \
	--python-platform x86_64-unknown-linux-gnu --custom-compile-command "make lock"

.PHONY: venv setup setup-dev run test test-latest lock lock-upgrade lint bench models \
	figures browser-deps clean

$(VPY):
	$(PYTHON) -m venv $(VENV)

venv: $(VPY)

setup: $(VPY)
	$(PIP) install -q -r requirements/run.lock
	$(PIP) install -q --no-deps -e .

setup-dev: $(VPY)
	$(PIP) install -q -r requirements/dev.lock
	$(PIP) install -q --no-deps -e .

# make run PORT=9000 VIEWER_PORT=9080: other ports (passed to shapespace serve)
PORT ?= 8000
VIEWER_PORT ?= 8080
run: setup
	$(VENV)/bin/shapespace serve --port $(PORT) --viewer-port $(VIEWER_PORT)

# Debian packages the tests need: chromium (browser tests), curl (the README's HTTP block)
browser-deps:
	@(test -x /usr/bin/chromium && command -v curl >/dev/null) || \
		(apt-get update -qq && apt-get install -y -qq chromium curl)

test: setup-dev browser-deps
	$(VENV)/bin/ruff check .
	$(VPY) -m pytest -q

test-latest: browser-deps
	$(PYTHON) -m venv --clear $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install -q --upgrade -e ".[dev]"
	$(LATEST_VENV)/bin/python -m pip list --format=freeze > $(LATEST_VENV)/versions.txt
	@echo "newest versions: $(LATEST_VENV)/versions.txt (compare: diff with requirements/dev.lock)"
	$(LATEST_VENV)/bin/ruff check .
	$(LATEST_VENV)/bin/python -m pytest -q

# dev.lock first; run.lock is resolved within it, so the two never pin different versions
lock: $(VPY)
	$(PIP) install -q uv
	$(UV_COMPILE) --extra dev -o requirements/dev.lock
	$(UV_COMPILE) --constraint requirements/dev.lock -o requirements/run.lock

lock-upgrade: $(VPY)
	$(PIP) install -q uv
	$(UV_COMPILE) --upgrade --extra dev -o requirements/dev.lock
	$(UV_COMPILE) --constraint requirements/dev.lock -o requirements/run.lock

lint: $(VPY)
	$(VENV)/bin/ruff check .

bench: setup-dev
	$(VPY) benchmarks/run_all.py

models: setup
	$(VPY) scripts/build_models.py

figures: $(VPY)
	$(VPY) scripts/readme_figures.py

clean:
	rm -rf build dist *.egg-info .pytest_cache .ruff_cache
