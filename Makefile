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
	$(VENV)/bin/lint-imports

# PIL toolchain (Debian): the ARM cross compiler and QEMU user mode, installed only if absent
.PHONY: pil-deps
PIL_SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
pil-deps:
	@if command -v arm-linux-gnueabihf-gcc >/dev/null 2>&1 && command -v qemu-arm >/dev/null 2>&1; then \
		echo "pil-deps: arm-linux-gnueabihf-gcc and qemu-arm found"; \
	else \
		$(PIL_SUDO) apt-get update && $(PIL_SUDO) apt-get install -y gcc-arm-linux-gnueabihf qemu-user; \
	fi

test: lint pil-deps
	$(PY) -m pytest -q

# the fast tier: every test but those marked slow (the end-to-end runs; pyproject's markers)
.PHONY: test-fast
test-fast: setup
	$(PY) -m pytest -q -m "not slow"

# the default study end to end (stages already computed in runs/default are reused)
demo: setup
	$(VENV)/bin/hevmpc run --out runs/default

bench: setup pil-deps
	$(PY) benchmarks/bench_simulator.py
	$(PY) benchmarks/bench_dp.py
	$(PY) benchmarks/bench_nmpc.py
	$(PY) benchmarks/bench_inference.py
	$(PY) benchmarks/bench_pil.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
