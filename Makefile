# Fresh machine: `make test` and `make demo` create the venv, install, then run.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: setup lint test demo bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

lint: setup
	$(VENV)/bin/ruff check src tests benchmarks tools
	$(VENV)/bin/ruff format --check src tests benchmarks tools
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest -q

demo: setup
	$(VENV)/bin/hevmpc simulate --cycle wltc3 --strategy rule --out runs/demo/rule-wltc3 --force
	$(VENV)/bin/hevmpc simulate --cycle wltc3 --strategy ecms --out runs/demo/ecms-wltc3 --force

bench: setup
	$(PY) benchmarks/bench_simulator.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
