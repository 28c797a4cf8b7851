# Two set-up commands for a fresh clone: `make demo` (the main job) and `make test`.
# Both create or reuse .venv and install the project from its own files.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench fault clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m flightsw demo

test: $(STAMP)
	$(PY) -m pytest -q

# The whole fault campaign (issue 16): 100 kill -9 trials, a one-hour soak, the full fuzzers;
# prints the campaign table.  CI runs a short seeded subset of the same tests inside `make test`.
fault: $(STAMP)
	FLIGHTSW_FAULT_FULL=1 $(PY) -m pytest -q tests/fault

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[test,bench]'   # mystic, the OUQ reference, for bench/ouq_vs_mystic.py
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b --json || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
