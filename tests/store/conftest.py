"""Fixtures of the store tests: a fresh, migrated database per test, on SQLite and PostgreSQL."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head
from cardiopace.store.models import Clinician, ExerciseSession, Subject


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No CARDIOPACE_* variable of the caller's shell leaks into a test."""
    import os

    for name in list(os.environ):
        if name.startswith("CARDIOPACE_"):
            monkeypatch.delenv(name)


@pytest.fixture
def db_url(any_db_url: str) -> str:
    """URL of a new database: a SQLite file that does not exist yet (in a directory that does
    not either), then an empty PostgreSQL database (``tests/conftest.py``)."""
    return any_db_url


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    """URL of a SQLite file that does not exist yet, for the SQLite-only tests."""
    return f"sqlite:///{tmp_path / 'data' / 'cardiopace.db'}"


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    """An engine on a database migrated to head."""
    upgrade_to_head(db_url)
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def session(engine: Engine) -> Iterator[Session]:
    with make_sessionmaker(engine)() as s:
        yield s


@pytest.fixture
def exercise_session(session: Session) -> ExerciseSession:
    """A clinician, a subject and a created session, committed."""
    clinician = Clinician(email="Dr.Who@Example.org", password_hash="argon2$x")
    subject = Subject(owner=clinician, name="S1", age=30, sex="male", mass_kg=75, height_cm=180)
    es = ExerciseSession(
        subject=subject,
        owner=clinician,
        exercise="walking",
        protocol="hr-thesis",
        controller="adaptive-hinf",
    )
    session.add(es)
    session.commit()
    return es
