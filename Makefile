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
# Two workers (pytest-xdist), one per core; the longest test files go first
# (tests/conftest.py), each worker taking the next test as it finishes one. Three overloaded this machine: the
# sessions on a sped-up clock then fell behind it. PYTEST_WORKERS=0 runs one process.
PYTEST_WORKERS ?= 2
test: lint typecheck
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/cardiopace bench-core

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
