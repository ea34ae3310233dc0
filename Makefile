# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SOURCES := pyproject.toml setup.py $(wildcard sim/*.c)

.PHONY: run test lint venv bench clean mutate replant bytecode

$(STAMP): $(SOURCES)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,dask]'
	touch $(STAMP)
	$(MAKE) --no-print-directory bytecode

# Every labctl process would otherwise compile the project's ~100 modules from source where
# bytecode is not written (PYTHONDONTWRITEBYTECODE): up to ~0.4 s a command. Stale files are
# harmless (Python checks the source's time stamp), so `make run` refreshes them each time.
bytecode:
	@$(BIN)/python -m compileall -q labctl procedures drivers sim >/dev/null

venv: $(STAMP)

# The main job, on the built-in emulated bench: the whole bench session (~17 s), then one
# HTML page of it. The sweep uses a reduced grid (21 points instead of 41) to keep it short.
run: $(STAMP) bytecode
	$(BIN)/labctl resonance
	$(BIN)/labctl calibrate
	$(BIN)/labctl sweep --points 21
	$(BIN)/labctl tf
	$(BIN)/labctl tune --verify --choose measured
	$(BIN)/labctl step-test --hold 15
	$(BIN)/labctl report runs

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q

# Mutation testing of the wave model and the experiment code's numerics (docs/testing.md):
# not part of `make test`; one worker, so the machine stays usable (~35 min from empty;
# incremental after). Then every survivor must be listed with its reason in docs/testing.md.
mutate: $(STAMP)
	$(BIN)/mutmut run --max-children 1
	$(BIN)/mutmut results
	$(BIN)/python tests/mutants_listed.py

# the audit's five planted bugs, re-planted one at a time in a copy: each must fail its tests
replant: $(STAMP)
	$(BIN)/python tests/replant.py

bench: $(STAMP)
	for b in benchmarks/*_bench.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info runs
