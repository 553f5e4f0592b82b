# Two-command quickstart (README): `make demo` flies, `make test` tests.
# Each target creates .venv and installs the project into it on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sitl run leader-follow --out runs/leader-follow

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/physics_steps.py
	$(BIN)/python bench/render_encode.py

clean:
	rm -rf $(VENV) runs .pytest_cache
