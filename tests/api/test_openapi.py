"""The OpenAPI document says what the service does.

The schemathesis run (``tests/security/test_schemathesis.py``) sends generated requests
and checks each answer against the document. These tests check the rules behind it
directly: the shared error responses, ``Allow`` on every 405, and the schema's patterns
and types against the validators that enforce them.
"""

from __future__ import annotations

import re
from typing import Any

import jsonschema_rs
import pytest
from fastapi.testclient import TestClient

from cardiopace.api.openapi import document_errors
from cardiopace.api.schemas import (
    NAME_PATTERN,
    NOTE_PATTERN,
    PRINTABLE_PATTERN,
    check_note,
    check_printable,
)
from tests.api.conftest import Account

METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS")


@pytest.fixture
def document(client: TestClient) -> dict[str, Any]:
    response = client.get("/openapi.json")
    assert response.status_code == 200
    doc: dict[str, Any] = response.json()
    return doc


def _operations(document: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (path, method, op)
        for path, item in document["paths"].items()
        for method, op in item.items()
        if method in {m.lower() for m in METHODS}
    ]


def test_every_operation_documents_the_errors_its_shape_can_give(
    document: dict[str, Any],
) -> None:
    ops = _operations(document)
    assert len(ops) > 30
    for path, method, op in ops:
        codes = set(op["responses"])
        where = f"{method.upper()} {path}"
        assert {"503", "413"} <= codes, where  # a busy database, a body too large: any route
        assert "Retry-After" in op["responses"]["503"].get("headers", {}), where
        if op.get("security"):
            assert "401" in codes, where
            assert ("403" in codes) == (method != "get"), where
        if "{" in path:
            assert "404" in codes, where
        content = op.get("requestBody", {}).get("content", {})
        if "application/json" in content:
            assert {"400", "415"} <= codes, where
        for code, entry in op["responses"].items():
            if code.startswith(("4", "5")) and code != "422":
                schema = entry["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/ErrorOut"}, (where, code)


def test_a_routes_own_entry_is_kept_and_the_input_is_not_changed() -> None:
    own = {"description": "Too many", "content": {}}
    doc = {
        "paths": {
            "/a/{a_id}": {
                "post": {
                    "parameters": [{"in": "path", "name": "a_id"}],
                    "requestBody": {"content": {"text/csv": {"schema": {"type": "string"}}}},
                    "responses": {"200": {"description": "OK"}, "404": own},
                }
            },
            "/open": {"get": {"responses": {"200": {"description": "OK"}}}},
        }
    }
    out = document_errors(doc)
    post = out["paths"]["/a/{a_id}"]["post"]["responses"]
    # a CSV body: no JSON parse errors; no security: no 401 or 403
    assert sorted(post) == ["200", "404", "413", "503"]
    assert post["404"] == own
    assert sorted(out["paths"]["/open"]["get"]["responses"]) == ["200", "413", "503"]
    assert sorted(doc["paths"]["/a/{a_id}"]["post"]["responses"]) == ["200", "404"]
    assert "ErrorOut" in out["components"]["schemas"]


def test_a_body_too_large_is_a_documented_413_on_any_operation(
    client: TestClient, document: dict[str, Any], clinician_a: Account
) -> None:
    """The size limit is checked before routing, so a GET with a body over it is a 413
    too; every operation documents it."""
    body = b"x" * (1024 * 1024 + 1)
    for method, path in (("GET", "/api/subjects"), ("POST", "/api/sessions/{session_id}/stop")):
        url = _concrete(path)
        response = client.request(method, url, content=body, headers=clinician_a.headers)
        assert response.status_code == 413, (method, path, response.status_code)
        assert "413" in document["paths"][path][method.lower()]["responses"], (method, path)


def _concrete(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def test_every_undeclared_method_is_a_405_whose_allow_lists_the_resources_methods(
    client: TestClient, document: dict[str, Any], clinician_a: Account
) -> None:
    """RFC 9110 15.5.6: a 405 carries ``Allow`` with the target resource's methods. Before,
    it named those of the first route whose path matched: ``GET`` alone for
    ``/api/subjects``, which also takes POST."""
    checked = 0
    for path, item in document["paths"].items():
        declared = {m.upper() for m in item if m.upper() in METHODS}
        for method in sorted(set(METHODS) - declared - {"OPTIONS"}):
            response = client.request(method, _concrete(path), headers=clinician_a.headers)
            assert response.status_code == 405, (method, path, response.status_code)
            allow = {m.strip() for m in response.headers["allow"].split(",")}
            assert allow == declared, (method, path, allow)
            checked += 1
    assert checked > 100


def _validator_accepts(check: Any, text: str) -> bool:
    try:
        check(text)
    except ValueError:
        return False
    return True


@pytest.mark.parametrize(
    ("pattern", "check", "blank_refused"),
    [
        (PRINTABLE_PATTERN, check_printable, False),
        (NAME_PATTERN, lambda s: check_printable(s).strip() or _raise(), True),
        (NOTE_PATTERN, lambda s: check_note(s).strip() or _raise(), True),
    ],
    ids=["printable", "name", "note"],
)
def test_each_schema_pattern_accepts_exactly_what_its_validator_accepts(
    pattern: str, check: Any, blank_refused: bool
) -> None:
    """Every character of the Basic Multilingual Plane, alone and inside text, through the
    validator the service runs and the pattern as a JSON Schema validator reads it:
    jsonschema-rs (Rust's regex engine, what schemathesis checks with)."""
    schema = jsonschema_rs.validator_for({"type": "string", "pattern": pattern})
    disagree = []
    for code in range(0x10000):
        if 0xD800 <= code <= 0xDFFF:
            continue  # surrogates are not characters of a JSON string
        c = chr(code)
        for text in (c, f"a{c}b", f"{c}a", f"a{c}"):
            if schema.is_valid(text) != _validator_accepts(check, text):
                disagree.append((hex(code), text))
    assert disagree == []
    assert schema.is_valid("   ") is not blank_refused


def _raise() -> str:
    raise ValueError("blank")


def test_an_integer_may_come_as_a_number_without_a_fraction(
    client: TestClient, clinician_a: Account
) -> None:
    """JSON Schema's ``integer`` is any number with no fraction, 34.0 included; a string
    or a fraction is still refused."""
    body = {"name": "Whole", "sex": "female", "mass_kg": 60.0, "height_cm": 165.0}
    created = client.post("/api/subjects", json={**body, "age": 34.0}, headers=clinician_a.headers)
    assert created.status_code == 201, created.text
    assert created.json()["age"] == 34
    for age in (34.5, "34", True):
        refused = client.post(
            "/api/subjects", json={**body, "age": age}, headers=clinician_a.headers
        )
        assert refused.status_code == 422, (age, refused.text)
    session = client.post(
        "/api/sessions",
        json={"subject_id": float(created.json()["id"]), "exercise": "cycling"},
        headers=clinician_a.headers,
    )
    assert session.status_code == 201, session.text


def test_a_field_that_cannot_be_nulled_offers_no_null(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    for model, fields in (
        ("SubjectPatch", ("name", "age", "sex", "mass_kg", "height_cm")),
        ("DevicePatch", ("kind", "name", "config")),
    ):
        for name in fields:
            assert "null" not in str(schemas[model]["properties"][name]), (model, name)
    # those that may be nulled (not measured) still offer it
    assert "null" in str(schemas["SubjectPatch"]["properties"]["hr_rest"])
