# polar6d — the two commands:  make demo  (set up + generate the demo dataset and previews)
#                              make test  (set up + run the test suite)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
EXTRAS ?= dev,dist,bench
# LOCK=1: install the exact versions of constraints.txt (what the suite passed with; CI does this).
# LOCK=0: the newest releases pyproject.toml's ranges allow, e.g. `make test LOCK=0 VENV=.venv-latest`.
LOCK   ?= 1
STAMP  := $(VENV)/.polar6d-installed
CONSTRAINTS := $(if $(filter 1,$(LOCK)),-c constraints.txt,)

.PHONY: setup demo test lint bench lock clean

$(STAMP): pyproject.toml constraints.txt scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(CONSTRAINTS) -e ".[$(EXTRAS)]"
	$(PY) scripts/check_mitsuba.py
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/polar6d demo --out out/demo

test: setup
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: setup
	$(PY) benchmarks/priors.py
	$(PY) benchmarks/datagen.py

# re-resolve constraints.txt from pyproject.toml's ranges (then run `make test` and commit both)
lock: setup
	$(PY) scripts/lock.py

clean:
	rm -rf $(VENV) out .pytest_cache
