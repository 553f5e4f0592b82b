# Two-command quickstart (README): `make demo` flies, `make test` tests.
# Each target creates .venv and installs the project into it on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test check lint test-under-load bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sitl run leader-follow --out runs/leader-follow

# everything (CI): the layer contracts, then the whole suite, multi-process flights included,
# on two pytest-xdist workers, one per core; each test file on one worker (its module
# fixtures, shared flights among them, computed once; tests that share a machine-wide
# resource are in one file and so in turn): docs/DESIGN.md, "The test suite"
XDIST := -n 2 --dist loadfile
test: $(STAMP) lint
	$(BIN)/python -m pytest -q $(XDIST)

# the fast set (no process started, under a minute): the layer contracts and unit tests
check: $(STAMP) lint
	$(BIN)/python -m pytest -q -m "not slow"

lint: $(STAMP)
	$(BIN)/lint-imports

# the whole suite with a CPU hog on both cores (tests must not depend on the machine's speed)
test-under-load: $(STAMP)
	$(BIN)/python tests/under_load.py $(BIN)/python -m pytest -q $(XDIST)

bench: $(STAMP)
	$(BIN)/python bench/physics_steps.py
	$(BIN)/python bench/render_encode.py

clean:
	rm -rf $(VENV) runs .pytest_cache
