"""The FastAPI dependencies routes declare, as ``Annotated`` aliases::

    @router.get("/things/{thing_id}")
    def read_thing(thing_id: IdPath, db: DbSession, me: CurrentClinician) -> ThingOut: ...

- :data:`SettingsDep`: the app's :class:`~cardiopace.settings.Settings`;
- :data:`DbSession`: a SQLAlchemy session from ``app.state.sessionmaker``, closed after the
  request (not committed: the service function commits what it wrote);
- :data:`CurrentClinician`: the clinician of the request's access token
  (:func:`cardiopace.api.auth.request_clinician`: a 401 without one, a 403 for a state
  change by cookie from another origin);
- :data:`IdPath`: a path id bounded to SQLite's integer range, so a huge id is a 422;
  :data:`OffsetQuery` and :data:`LimitQuery`: bounded paging parameters.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Path, Query, Request
from fastapi.security import APIKeyCookie, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.api.auth import COOKIE_NAME, request_clinician
from cardiopace.settings import Settings
from cardiopace.store.models import Clinician

__all__ = [
    "MAX_ID",
    "MAX_LIMIT",
    "MAX_OFFSET",
    "CurrentClinician",
    "DbSession",
    "IdPath",
    "LimitQuery",
    "OffsetQuery",
    "SettingsDep",
    "get_current_clinician",
    "get_db",
    "get_settings_dep",
]

MAX_ID = 2**63 - 1
"""Largest id a path accepts (SQLite's and PostgreSQL's BIGINT maximum)."""

MAX_OFFSET = 1_000_000_000
"""Largest ``offset`` of a paged list."""
MAX_LIMIT = 1000
"""Largest ``limit`` of a paged list."""

# Declared only so that the OpenAPI document shows both ways of authenticating; the header
# and the cookie are read by request_clinician itself, which needs to tell "absent" from
# "malformed".
_bearer_scheme = HTTPBearer(auto_error=False, description="Access token from /api/auth/login")
_cookie_scheme = APIKeyCookie(name=COOKIE_NAME, auto_error=False)


def get_settings_dep(request: Request) -> Settings:
    """The settings the app was created with (``app.state.settings``)."""
    settings: Settings = request.app.state.settings
    return settings


def get_db(request: Request) -> Iterator[Session]:
    """A database session for one request, closed (and rolled back if uncommitted) after it."""
    factory: sessionmaker[Session] = request.app.state.sessionmaker
    with factory() as db:
        yield db


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
DbSession = Annotated[Session, Depends(get_db)]
IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description="object id")]
OffsetQuery = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="rows to skip")]
LimitQuery = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="rows to return at most")]


def get_current_clinician(
    request: Request,
    db: DbSession,
    settings: SettingsDep,
    _bearer: Annotated[object, Depends(_bearer_scheme)],
    _cookie: Annotated[object, Depends(_cookie_scheme)],
) -> Clinician:
    """The clinician making the request (:func:`~cardiopace.api.auth.request_clinician`)."""
    return request_clinician(request, db, settings)


CurrentClinician = Annotated[Clinician, Depends(get_current_clinician)]
