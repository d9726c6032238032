# Two commands set up everything (see README.md):
#   make run    -- create .venv, install jaxca, run the main job (the calibration fit) on its defaults
#   make test   -- create .venv, install jaxca with test extras, run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

.PHONY: install run test
install: $(VENV)/.installed

run: $(VENV)/.installed
	$(PY) -m calibrate fit --out out/fit

# Two pytest-xdist workers, one test file each at a time (the tests of a file share their compilations).
test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile
