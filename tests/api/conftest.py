"""Fixtures of the API tests: a real app on a real SQLite file, two clinicians, a subject.

Reuse them for the session and WebSocket tests:

- ``settings``: a data directory in ``tmp_path`` and a secret key made for this test run;
- ``app`` / ``client``: the whole service, :func:`cardiopace.api.service.create_service_app`
  (the base app with the session routes, the WebSockets and the session runtime), and a
  TestClient entered as a context manager, so the lifespan (migrations, engine, the
  runtime's start-up and shut-down hooks) runs;
- ``db``: a SQLAlchemy session on the app's database, to set up or check rows directly;
- ``clinician_a`` / ``clinician_b``: :class:`Account` objects (id, email, password, bearer
  ``headers``), made with :func:`cardiopace.api.accounts.create_clinician`;
- ``subject_a``: the id of a subject of clinician A, made through the API.
"""

from __future__ import annotations

import datetime as dt
import os
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.accounts import create_clinician
from cardiopace.api.security import create_access_token
from cardiopace.api.service import create_service_app
from cardiopace.settings import Settings
from cardiopace.store.models import AuditLogEntry

# One key per test run, never a constant in the repository: 36 random bytes, 48 characters.
_TEST_SECRET_KEY = secrets.token_urlsafe(36)

SUBJECT_BODY: dict[str, Any] = {
    "name": "Subject A1",
    "age": 34,
    "sex": "female",
    "mass_kg": 62.5,
    "height_cm": 168,
}
"""A valid ``POST /api/subjects`` body."""


@dataclass(frozen=True)
class Account:
    """A clinician made for a test, with the header that authenticates as them."""

    id: int
    email: str
    password: str
    headers: dict[str, str]

    @property
    def who(self) -> str:
        return f"clinician:{self.id}"


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No CARDIOPACE_* variable of the caller's shell leaks into a test."""
    for name in list(os.environ):
        if name.startswith("CARDIOPACE_"):
            monkeypatch.delenv(name)


@pytest.fixture(scope="session")
def secret_key() -> str:
    assert len(_TEST_SECRET_KEY) == 48
    return _TEST_SECRET_KEY


@pytest.fixture
def settings(tmp_path: Path, secret_key: str) -> Settings:
    return Settings(data_dir=tmp_path / "data", secret_key=secret_key)


@pytest.fixture
def app(settings: Settings) -> FastAPI:
    return create_service_app(settings)


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as test_client:
        yield test_client


@pytest.fixture
def db(client: TestClient, app: FastAPI) -> Iterator[Session]:
    """A session on the app's database (the lifespan has migrated it)."""
    with app.state.sessionmaker() as session:
        yield session


def bearer(settings: Settings, clinician_id: int, **kwargs: Any) -> dict[str, str]:
    """An ``Authorization`` header with a fresh access token for ``clinician_id``."""
    return {"Authorization": f"Bearer {create_access_token(settings, clinician_id, **kwargs)}"}


def _account(db: Session, settings: Settings, email: str) -> Account:
    password = secrets.token_urlsafe(12)
    clinician = create_clinician(db, email, password)
    return Account(clinician.id, clinician.email, password, bearer(settings, clinician.id))


@pytest.fixture
def clinician_a(db: Session, settings: Settings) -> Account:
    return _account(db, settings, "a.clinician@example.org")


@pytest.fixture
def clinician_b(db: Session, settings: Settings) -> Account:
    return _account(db, settings, "b.clinician@example.org")


@pytest.fixture
def subject_a(client: TestClient, clinician_a: Account) -> int:
    response = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers)
    assert response.status_code == 201, response.text
    subject_id: int = response.json()["id"]
    return subject_id


def audit_rows(db: Session, action: str | None = None) -> list[AuditLogEntry]:
    """The audit log (optionally one action's rows), oldest first, read fresh."""
    db.expire_all()
    query = sa.select(AuditLogEntry).order_by(AuditLogEntry.id)
    if action is not None:
        query = query.where(AuditLogEntry.action == action)
    return list(db.scalars(query))


def expired_headers(settings: Settings, clinician_id: int) -> dict[str, str]:
    """A bearer header whose 12-h token expired an hour ago."""
    past = dt.datetime.now(dt.UTC) - dt.timedelta(hours=13)
    return bearer(settings, clinician_id, now=past)
