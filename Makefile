# Two commands set up everything (see README.md):
#   make run    -- create .venv, install jaxca, run the main job (the calibration fit) on its defaults
#   make test   -- create .venv, install jaxca with test extras, run the default test tier
# and `make test-slow` runs the slow tier (long physics checks, notebooks, reports, the bench).
# .ci/run runs both tiers.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# Two pytest-xdist workers, one test file each at a time (the tests of a file share their compilations).
PYTEST := $(PY) -m pytest -q -n 2 --dist loadfile

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

.PHONY: install run test test-slow test-all
install: $(VENV)/.installed

run: $(VENV)/.installed
	$(PY) -m calibrate fit --out out/fit --force

test: $(VENV)/.installed
	$(PYTEST) -m "not slow"

test-slow: $(VENV)/.installed
	$(PYTEST) -m slow

test-all: test test-slow
