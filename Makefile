# The two commands of README: `make demo` (set up + a real demo) and `make test` (the tests CI runs).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO := runs/demo
DEMO_S ?= 180

.PHONY: setup demo test test-all bench clean

$(BIN)/ecoramp: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $@

# the trackers' compiled loops go into numba's cache at set-up (and after an edit), not inside a run
$(VENV)/.kernels: rsu/_kernels.py $(BIN)/ecoramp
	$(BIN)/python -m rsu._kernels
	touch $@

setup: $(BIN)/ecoramp $(VENV)/.kernels

demo: setup
	$(BIN)/ecoramp run --scenario scenario1 --strategy optimal_control --duration $(DEMO_S) --out $(DEMO)/optimal_control
	$(BIN)/ecoramp run --scenario scenario1 --strategy no_control --duration $(DEMO_S) --out $(DEMO)/no_control
	$(BIN)/ecoramp report $(DEMO)/optimal_control $(DEMO)/no_control --out $(DEMO)/report.md

LINTED := rsu messages vehicle_agent sim_harness benchmarks tests

test: setup
	$(BIN)/python -m pyflakes $(LINTED)
	$(BIN)/python -m pytest -m "not slow" -n 2 -q

test-all: setup
	$(BIN)/python -m pytest -n 2 -q

bench: setup
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
