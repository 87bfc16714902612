"""Shared test configuration: the throwaway PostgreSQL and Redis servers.

``make test`` runs the store, end-to-end and scale-out tests against a real PostgreSQL and a
real Redis (started once per test run by :mod:`cardiopace.bench.servers`) as well as against
SQLite and the in-process bus. Where the server binaries are missing the tests that need them
skip, saying what to install; ``CARDIOPACE_REQUIRE_SERVERS=1`` (set by ``.ci/run``) turns that
skip into a failure, so CI can never pass by skipping them.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

import pytest

from cardiopace.bench.servers import (
    LocalServerError,
    PostgresServer,
    RedisServer,
    postgres_server,
    redis_server,
)

_REQUIRE = os.environ.get("CARDIOPACE_REQUIRE_SERVERS", "") == "1"
_db_names = itertools.count(1)


def _unavailable(what: str, exc: Exception) -> NoReturn:
    if _REQUIRE:
        pytest.fail(f"{what} is required (CARDIOPACE_REQUIRE_SERVERS=1): {exc}")
    pytest.skip(f"{what} not available: {exc}")


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    """One throwaway PostgreSQL cluster for the whole run."""
    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(postgres_server())
        except LocalServerError as exc:
            _unavailable("PostgreSQL", exc)
        yield server


@pytest.fixture(scope="session")
def redis() -> Iterator[RedisServer]:
    """One throwaway Redis server for the whole run."""
    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(redis_server())
        except LocalServerError as exc:
            _unavailable("Redis", exc)
        yield server


@pytest.fixture
def pg_url(pg_server: PostgresServer) -> str:
    """The URL of a new, empty PostgreSQL database (one per test)."""
    return pg_server.create_database(f"t{os.getpid()}_{next(_db_names)}")


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A new, empty database on each backend: a SQLite file that does not exist yet (in a
    directory that does not either), then a PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'data' / 'cardiopace.db'}"
    return str(request.getfixturevalue("pg_url"))


# Hypothesis: the suite is deterministic (a failure replays on every run, and CI cannot pass
# or fail by luck); HYPOTHESIS_PROFILE=explore draws new examples for a longer hunt.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("suite", derandomize=True, database=None)
_hypothesis_settings.register_profile("explore", max_examples=2000, derandomize=False)
_hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "suite"))


# Scheduling on the xdist workers (``make test`` runs ``-n 3 --dist loadgroup``). Tests that
# run sessions on a sped-up clock (time_scale 10-60) form two groups, each run one test after
# another on one worker: several such sessions at once overload this 2-core machine, and
# they then fall behind their clock. "servers" holds the browsers and most server
# subprocesses, "runtime" the in-process runners plus two server-subprocess modules (the
# kill campaign and the protocol sessions) that balance the two: measured with
# ``--durations=0``, "servers" alone took 734 s of the suite's 753 s, "runtime" 289 s.
# Both go first, so two workers start on them at once; the third runs everything else. A
# stable sort by file keeps each module's tests together (and its fixtures set up once).
# The first group whose prefixes match wins.
_GROUPS = (
    ("runtime", ("tests/e2e/test_kill.py", "tests/e2e/test_protocols.py")),
    (
        "servers",
        (
            "tests/e2e/",
            "tests/browser/",
            "tests/faults/test_slow_clients.py",
            "tests/test_loadbench.py",
        ),
    ),
    ("runtime", ("tests/runtime/", "tests/faults/", "tests/reports/")),
)
_ORDER = {"servers": 0, "runtime": 1}


def _group(item: pytest.Item) -> int:
    """Index into ``_ORDER`` of the item's group; ``len(_ORDER)`` for the ungrouped."""
    path = item.nodeid.split("::", 1)[0]
    name = next((n for n, prefixes in _GROUPS if path.startswith(prefixes)), None)
    return _ORDER[name] if name is not None else len(_ORDER)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        g = _group(item)
        if g < len(_ORDER):
            item.add_marker(pytest.mark.xdist_group(list(_ORDER)[g]))
    # the servers first, then the runtime, interleaved by xdist across the workers
    items.sort(key=_group)


# The ungrouped tests are CPU-bound and keep no clock (units, properties, schemathesis):
# the worker that runs them gives way (nice +10, inherited by what it starts), so the two
# groups' sessions on sped-up clocks get the cores first. A stall of 0.2 s of wall time is
# 10 s of session time at time_scale 50, a whole control tick missed.
_GAVE_WAY = False


def pytest_runtest_setup(item: pytest.Item) -> None:
    global _GAVE_WAY
    if not _GAVE_WAY and _group(item) == len(_ORDER) and os.environ.get("PYTEST_XDIST_WORKER"):
        os.nice(10)
        _GAVE_WAY = True
