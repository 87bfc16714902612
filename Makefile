# The two set-up commands: `make run` and `make test`. Each creates .venv on first use and
# installs exactly the locked versions (requirements/dev.txt, hashes checked, wheels only),
# then cardiopace itself with no dependencies of its own and no build isolation, so nothing
# unlocked is fetched.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/dev.txt

.PHONY: run test test-fast lint typecheck pytest bench clean lock lock-upgrade test-latest missing-packages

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

# The pure units, for a quick check while editing: the science core, the simulator and the
# device parsers, their doctests too, without the tests marked slow and without the unit
# tests of FAST_DESELECT, which take more than a few seconds of CPU each (H-infinity over
# the tables, Hammerstein fits, the oracle's floor searches, the receding-horizon
# references). No server, no browser. CPU-bound: one worker per core.
FAST_TESTS := tests/science tests/sim tests/devices \
  backend/cardiopace/science backend/cardiopace/sim backend/cardiopace/devices
FAST_DESELECT := \
  tests/science/test_hammerstein.py::test_the_stall_rule_stops_a_start_that_no_longer_improves \
  tests/science/test_hammerstein.py::test_fit_recovers_known_system_noise_free \
  tests/science/test_hammerstein.py::test_fit_recovers_known_system_with_output_noise \
  tests/science/test_hammerstein.py::test_fit_is_deterministic \
  tests/science/test_hinf.py::test_worst_case_over_table_models_reported \
  tests/science/test_hinf.py::test_is_stable_on_agrees_with_the_full_loop_checks \
  tests/sim/test_oracle.py::test_floor_is_below_the_thesis_floor_and_the_causal_controller \
  tests/sim/test_oracle.py::test_floor_is_deterministic_given_the_seed \
  tests/sim/test_oracle.py::test_coordinate_sweep_never_increases_the_cost \
  tests/sim/test_receding.py::test_on_s1_walking_the_first_cue_alone_decides_more_than_a_tenth_of_the_floor \
  tests/sim/test_receding.py::test_no_first_cue_brings_both_rowing_subjects_within_a_tenth_of_the_floor \
  tests/sim/test_receding.py::test_the_causal_reference_reproduces_the_table_or_improves_on_it \
  tests/sim/test_receding.py::test_bench_adds_the_references_on_the_clean_variant \
  tests/sim/test_receding.py::test_with_the_plant_and_ten_ticks_of_preview_the_loop_reaches_the_floor \
  tests/sim/test_receding.py::test_the_causal_form_does_not_read_the_future_and_the_preview_form_does \
  tests/sim/test_bench.py::test_cohort_rows_carry_the_final_law_verdict \
  tests/sim/test_sensors.py::test_closed_loop_pi_in_sensor_mode
FAST_WORKERS ?= 2
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n $(FAST_WORKERS) -m "not slow" \
	  $(addprefix --deselect ,$(FAST_DESELECT)) $(FAST_TESTS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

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
