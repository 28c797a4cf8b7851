# Two set-up commands for a fresh clone: `make demo` (the main job) and `make test`.
# Both create or reuse .venv and install the project from its own files.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench fault clean browser

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m flightsw demo

# tests/test_replay_report.py opens the replay reports in headless Chromium (Debian's package).  Installed
# here when missing and root (about 70 s and 112 MB of downloads on a fresh Debian 12); otherwise that test
# is skipped with the reason (and fails under CI=1).
browser:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  echo "chromium missing: installing Debian's package for the report test (tests/test_replay_report.py)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null || \
	  { DEBIAN_FRONTEND=noninteractive apt-get update -q >/dev/null && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null; } || \
	  echo "chromium could not be installed: tests/test_replay_report.py will be skipped"; \
	else \
	  echo "chromium missing and not root: 'sudo apt-get install -y chromium' to run tests/test_replay_report.py (skipped now)"; \
	fi

test: $(STAMP) browser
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
