# The two set-up commands: `make run` and `make test`. Each creates .venv on first use and
# installs exactly the locked versions (requirements/dev.txt, hashes checked, wheels only),
# then cardiopace itself with no dependencies of its own and no build isolation, so nothing
# unlocked is fetched.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/dev.txt

.PHONY: run test lint typecheck pytest bench clean lock lock-upgrade test-latest missing-packages

# A changed lock gets a new environment: installing over the old one would keep packages
# that the lock no longer has.
# Wheels only (--only-binary): a source build would fetch its build dependencies unpinned.
$(STAMP): $(LOCK) pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || { \
	  echo "the lock is for CPython 3.11, and $(PYTHON) is $$($(PYTHON) -V 2>&1): run with PYTHON=python3.11"; \
	  exit 1; }
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --only-binary :all: -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/cardiopace serve --demo

# ESLint for the pages' scripts, at the versions of frontend/package-lock.json: `npm ci`
# (re)installs them when frontend/node_modules is missing or older than the lock.
lint: $(STAMP)
	$(BIN)/ruff check backend tests alembic
	$(BIN)/ruff format --check backend tests alembic
	@[ frontend/node_modules/.installed -nt frontend/package-lock.json ] \
	  && [ frontend/node_modules/.installed -nt frontend/package.json ] \
	  || { npm ci --prefix frontend --no-audit --no-fund --loglevel=error >/dev/null \
	       && touch frontend/node_modules/.installed; }
	cd frontend && node_modules/.bin/eslint --max-warnings 0 js

typecheck: $(STAMP)
	$(BIN)/mypy

# The Debian packages whose tests skip without them (CI makes the skips failures), by the
# commands the tests run: chromium, firefox-esr, pdftoppm, redis-server, PostgreSQL's initdb
# (on PATH or in /usr/lib/postgresql/*/bin) and the DejaVu fonts the PDF reports embed.
# `make -s missing-packages` prints the missing ones' names; .ci/run installs them.
missing-packages:
	@missing=""; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	command -v firefox-esr >/dev/null 2>&1 || missing="$$missing firefox-esr"; \
	command -v pdftoppm >/dev/null 2>&1 || missing="$$missing poppler-utils"; \
	command -v redis-server >/dev/null 2>&1 || missing="$$missing redis-server"; \
	{ command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; } \
	  || missing="$$missing postgresql"; \
	[ -d /usr/share/fonts/truetype/dejavu ] || missing="$$missing fonts-dejavu-core"; \
	echo $$missing

# pytest exits 5 when it collects no test: that is a failure of the suite, not a pass.
# Three pytest-xdist workers on this 2-core machine: much of the suite waits on the wall
# clock. The tests that run whole sessions on a sped-up clock are one group, run on one
# worker one after another (tests/conftest.py): several at once overload the machine.
# PYTEST_WORKERS=0 runs one process.
PYTEST_WORKERS ?= 3
pytest: $(STAMP)
	@missing=$$($(MAKE) -s --no-print-directory missing-packages); \
	  if [ -n "$$missing" ]; then \
	    echo "make test: missing Debian packages, their tests will skip: $$missing (apt-get install $$missing)"; \
	  fi
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

test: lint typecheck pytest

# The lock: `make lock` after editing pyproject.toml's dependencies (keeps every pin that
# still fits); `make lock-upgrade` moves to the newest allowed versions, runs the suite on a
# fresh environment and commits the lock only if it passes.
lock: $(STAMP)
	UV=$(BIN)/uv requirements/lock.sh

lock-upgrade: $(STAMP)
	UV=$(BIN)/uv requirements/upgrade.sh

# The suite on the newest versions pyproject.toml allows, in .venv-latest (the lock is not
# touched): a new release that breaks cardiopace shows here before it reaches a user.
# The one test that the environment equals the lock is skipped there (CARDIOPACE_UNLOCKED).
LATEST := .venv-latest
test-latest:
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --upgrade pip setuptools wheel
	$(LATEST)/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager -e '.[dev,ble,pdf,postgres,redis]'
	touch $(LATEST)/.installed
	$(LATEST)/bin/python -m pip list --format=freeze > $(LATEST)/versions.txt
	CARDIOPACE_UNLOCKED=1 $(MAKE) --no-print-directory test VENV=$(LATEST)

bench: $(STAMP)
	$(BIN)/cardiopace bench-core

clean:
	rm -rf $(VENV) $(LATEST) .venv-upgrade .pytest_cache .mypy_cache .ruff_cache
