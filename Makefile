# polar6d — the two commands:  make demo  (set up + generate the demo dataset and previews)
#                              make test  (set up + run the test suite)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
EXTRAS ?= dev,dist,bench
STAMP  := $(VENV)/.polar6d-installed

.PHONY: setup demo test lint bench clean

$(STAMP): pyproject.toml scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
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

clean:
	rm -rf $(VENV) out .pytest_cache
