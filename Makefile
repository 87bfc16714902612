# The two set-up commands: `make run` and `make test`. Each creates .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint typecheck bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/cardiopace serve --demo

lint: $(STAMP)
	$(BIN)/ruff check backend tests alembic
	$(BIN)/ruff format --check backend tests alembic

typecheck: $(STAMP)
	$(BIN)/mypy

# pytest exits 5 when it collects no test: that is a failure of the suite, not a pass.
# Three pytest-xdist workers on this 2-core machine: much of the suite waits on the wall
# clock. The tests that run whole sessions on a sped-up clock are one group, run on one
# worker one after another (tests/conftest.py): several at once overload the machine.
# PYTEST_WORKERS=0 runs one process.
PYTEST_WORKERS ?= 3
test: lint typecheck
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/cardiopace bench-core

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
