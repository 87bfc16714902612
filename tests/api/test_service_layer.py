"""The service layer (backend/cardiopace/services) and its one error handler (api/errors.py):
each domain error's status code and body, the HR ceiling's guard from the science core's
constants, and the layering (routes call services; services know nothing of HTTP)."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from cardiopace.api.errors import STATUS, domain_error_response
from cardiopace.science.physiology import hr_max
from cardiopace.services import session_setup
from cardiopace.services.errors import (
    Conflict,
    DomainError,
    Forbidden,
    Invalid,
    NotFound,
    Throttled,
    Unauthenticated,
    Unavailable,
)

BACKEND = Path(__file__).resolve().parents[2] / "backend" / "cardiopace"


def _answer(exc: DomainError) -> tuple[int, dict[str, str], Any]:
    response = domain_error_response(exc)
    return response.status_code, dict(response.headers), json.loads(bytes(response.body))


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (Conflict("session 3 is running"), 409),
        (NotFound.of("subject"), 404),
        (Forbidden("cross-origin request refused"), 403),
        (Unavailable("every report worker is busy"), 503),
        (DomainError("cannot"), 400),
    ],
)
def test_a_domain_error_is_its_status_code_with_a_detail(exc: DomainError, code: int) -> None:
    status, headers, body = _answer(exc)
    assert status == code
    assert body == {"detail": str(exc)}
    assert "www-authenticate" not in headers and "retry-after" not in headers


def test_not_found_names_the_object() -> None:
    assert str(NotFound.of("device")) == "device not found"


def test_invalid_is_a_422_in_the_validation_error_shape() -> None:
    status, _, body = _answer(Invalid("band must be a narrowing"))
    assert status == 422
    assert body == {
        "detail": [{"loc": [], "msg": "band must be a narrowing", "type": "value_error"}]
    }


def test_unauthenticated_is_a_401_with_www_authenticate() -> None:
    status, headers, body = _answer(Unauthenticated("invalid or expired token"))
    assert (status, headers["www-authenticate"], body) == (
        401,
        "Bearer",
        {"detail": "invalid or expired token"},
    )


def test_retry_after_is_sent_when_given() -> None:
    status, headers, _ = _answer(Throttled("too many failed logins", retry_after=42))
    assert (status, headers["retry-after"]) == (429, "42")
    _, headers, _ = _answer(Unavailable("busy", retry_after=5))
    assert headers["retry-after"] == "5"


def test_a_subclass_takes_its_parents_status() -> None:
    class Gone(NotFound):
        pass

    assert _answer(Gone("alarm not found"))[0] == 404
    assert set(STATUS) == {
        Invalid,
        Conflict,
        NotFound,
        Unauthenticated,
        Forbidden,
        Throttled,
        Unavailable,
    }


def test_the_hr_ceiling_guard_reads_the_science_cores_rails(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    subject: Any = SimpleNamespace(age=40)
    hmax = hr_max(40)
    session_setup._check_ceiling(subject, 0.5 * hmax)  # the core's rails: 50-95 %
    session_setup._check_ceiling(subject, 0.95 * hmax)
    with pytest.raises(Invalid, match=r"within 50-95 % of HRmax \(90 to 171 bpm at age 40\)"):
        session_setup._check_ceiling(subject, 0.96 * hmax)
    monkeypatch.setattr(session_setup, "CEILING_GUARD_RAILS", (0.6, 0.9))
    with pytest.raises(Invalid, match=r"within 60-90 % of HRmax \(108 to 162 bpm at age 40\)"):
        session_setup._check_ceiling(subject, 0.55 * hmax)
    session_setup._check_ceiling(subject, None)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_services_know_nothing_of_http() -> None:
    for path in sorted((BACKEND / "services").glob("*.py")):
        found = {n for n in _imports(path) if n.split(".")[0] in ("fastapi", "starlette")}
        assert found == set(), f"{path.name} imports {found}"
        assert "HTTPException" not in path.read_text(encoding="utf-8"), path.name


@pytest.mark.parametrize("name", ["subjects", "devices", "sessions", "personal", "reports", "auth"])
def test_routes_leave_the_store_to_the_services(name: str) -> None:
    path = BACKEND / "api" / "routes" / f"{name}.py"
    text = path.read_text(encoding="utf-8")
    assert "sqlalchemy" not in _imports(path)
    for call in ("db.commit(", "db.add(", "audit(", "owned_"):
        assert call not in text, f"routes/{name}.py calls {call}"
