"""Schemathesis against the service's own OpenAPI schema.

The whole service (:func:`cardiopace.api.service.create_service_app`) runs in-process on a
real SQLite file; schemathesis loads ``/openapi.json`` from it (``from_asgi``) and sends
its requests through its in-process ASGI client, whose lifespan (migrations, the session
runtime) it starts once. Every request carries the ``Authorization`` header of a real
clinician (A), who owns real objects (:func:`tests.security.conftest.make_world`): a
subject, a device, a recorded session with its alarm, a created session.

Every operation of the schema is run through schemathesis's coverage phase (its
deterministic cases: each input's boundaries and wrong types, missing and unexpected
properties, nulls, undeclared methods, malformed content types), then three ways with a
fixed Hypothesis seed (``derandomize``) and a small ``max_examples``, so that the file
stays within a minute:

- positive data (valid by the schema) with generated path ids (mostly missing rows);
- the same with the ids of A's real objects in the path (the session drawn from the
  recorded and the created one) and as ``subject_id``/``device_id`` of a JSON body, so
  that bodies and queries reach rows that exist (updates, actions, reports, new sessions);
- negative data (invalid by the schema), for every operation that takes any input.

Deletions run last, so that the other operations still find A's device.

Checks: every response check schemathesis has for one request (:data:`CHECKS`): no 5xx,
no status code, content type, header or body outside the document, schema-valid data
accepted and schema-invalid data refused, 405 with ``Allow``. A schema-valid request may
be refused with 422 only for what no schema can state (:data:`BEYOND_SCHEMA`, and a route's
check of the request as a whole, whose 422 has an empty ``loc``). No operation is
excluded. Sign-out ends the token
it is sent with, so it runs last of all, and every other operation must not meet a 401 (the
run's token is valid until then; a 401 means the run lost its credentials and tests
nothing). The PDF report is run once per mode with real ids (it needs the system chromium,
and its request has nothing else to vary). Failures of all
operations are collected and reported together.

Around the run, the audit log is checked to be append-only (no row deleted or changed),
and clinician B's objects are checked to be untouched by anything A's token did.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.generation import GenerationMode
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
    unsupported_method,
)
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.api.accounts import create_clinician
from cardiopace.api.service import create_service_app
from cardiopace.settings import Settings
from tests.security.conftest import Account, World, audit_snapshot, bearer, make_world

pytestmark = pytest.mark.slow

MAX_EXAMPLES = {"random-ids": 10, "real-ids": 10, "negative": 10}
"""Examples per operation and mode of generated data; 41 operations, so about 1000 requests,
besides the coverage phase's cases (about 1,300, fixed by the schema)."""
PDF_PATH = "/api/sessions/{session_id}/report.pdf"
BEYOND_SCHEMA = {
    "config": "a device's parameters: at most 4 KiB as JSON and 8 levels deep, no control "
    "character in any key or string at any depth",
    "device": "a session's device spec: the same, and checked by its transport's own model",
}
"""The only fields whose rules a JSON Schema cannot state (a size in bytes of the value
as JSON, a rule at every depth of free-form JSON); their descriptions say them."""


CHECKED_AS_A_WHOLE = {
    ("POST", "/api/sessions"): "the band inside the exercise's, the targets under the "
    "subject's HR ceiling, the ceiling within 50-95 % of HRmax, a registered device's "
    "stored parameters, a personal model the subject has",
    ("POST", "/api/sessions/{session_id}/identify"): "data that support a model",
    ("POST", "/api/sessions/{session_id}/vo2-measurements"): "the file's content",
    ("POST", "/api/devices"): "a serial port the operator allows",
    ("PATCH", "/api/devices/{device_id}"): "a serial port the operator allows",
}
"""The operations whose route checks the request as a whole, against stored rows or
between its fields, beyond what any schema can state: a 422 with an empty ``loc``. On any
other operation such a 422 for schema-valid data is a check the schema should carry."""


def _refused_beyond_the_schema(response: Any, case: Any) -> bool:
    """Whether a 422 refuses only what the schema cannot state: a field of
    :data:`BEYOND_SCHEMA`, or the request as a whole (``loc`` empty) where the operation is
    one of :data:`CHECKED_AS_A_WHOLE`."""
    if response.status_code != 422:
        return False
    whole = (case.method.upper(), case.operation.path) in CHECKED_AS_A_WHOLE
    detail = json.loads(response.content)["detail"]
    return all(
        (whole and not item["loc"])
        or (item["loc"][:1] == ["body"] and str(item["loc"][-1]) in BEYOND_SCHEMA)
        for item in detail
    )


def accepts_schema_valid_data(ctx: Any, response: Any, case: Any) -> bool | None:
    """Schemathesis's ``positive_data_acceptance``, but for a 422 that refuses only what
    the schema cannot state (:func:`_refused_beyond_the_schema`)."""
    if _refused_beyond_the_schema(response, case):
        return None
    return positive_data_acceptance(ctx, response, case)


CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    accepts_schema_valid_data,
    negative_data_rejection,
    unsupported_method,
]
"""Every response check schemathesis has for one request: no 5xx; only documented status
codes, content types, headers and bodies; schema-valid data accepted (a 2xx, or a 404 for
a missing row, a 409 for a state conflict); schema-invalid data refused; an undeclared
method answered 405 with ``Allow``."""


@dataclasses.dataclass
class Fuzz:
    app: FastAPI
    client: asgi.ASGIClient
    factory: sessionmaker[Session]
    headers: dict[str, str]
    world: World
    other_id: int


@pytest.fixture
def fuzz(settings: Settings) -> Iterator[Fuzz]:
    app = create_service_app(settings)
    try:
        with asgi.get_client(app) as client:  # starts the app's lifespan, once
            factory: sessionmaker[Session] = app.state.sessionmaker
            with factory() as db:
                a = create_clinician(db, "fuzz.a@example.org", "fuzz-a-password")
                b = create_clinician(db, "fuzz.b@example.org", "fuzz-b-password")
                a_id, b_id = a.id, b.id
            headers = bearer(settings, a_id)
            make_world(client, bearer(settings, b_id), factory)
            world = make_world(client, headers, factory)
            yield Fuzz(app, client, factory, headers, world, b_id)
    finally:
        # the lifespan outlives the client: stop it (the runtime interrupts live sessions)
        asgi.shutdown_lifespans()


def _rows_of(factory: sessionmaker[Session], owner: int) -> dict[str, list[tuple[Any, ...]]]:
    sql = {
        "subjects": "SELECT * FROM subjects WHERE owner_id = :o ORDER BY id",
        "devices": "SELECT * FROM devices WHERE owner_id = :o ORDER BY id",
        "sessions": "SELECT * FROM sessions WHERE owner_id = :o ORDER BY id",
    }
    for table in ("alarms", "markers", "control_log"):
        sql[table] = (
            f"SELECT * FROM {table} WHERE session_id IN "
            "(SELECT id FROM sessions WHERE owner_id = :o) ORDER BY id"
        )
    with factory() as db:
        return {t: [tuple(r) for r in db.execute(sa.text(q), {"o": owner})] for t, q in sql.items()}


def _has_input(operation: Any, *, beyond_path: bool = False) -> bool:
    """Whether the operation takes any input (other than its path ids, if ``beyond_path``)."""
    params = [operation.query, operation.headers]
    if not beyond_path:
        params.append(operation.path_parameters)
    return any(len(p) for p in params) or bool(list(operation.body))


def _with_real_ids(case: Any, world: World, session_id: int) -> Any:
    """``case`` naming A's real objects: its path ids, and the ids in its JSON body."""
    ids = {**world.path_ids(), "session_id": session_id}
    for name in list(case.path_parameters or {}):
        if name in ids:
            case.path_parameters[name] = ids[name]
    if isinstance(case.body, dict):
        for name in ("subject_id", "device_id"):
            if isinstance(case.body.get(name), int):
                case.body[name] = ids[name]
    return case


def _uses_ids(operation: Any) -> bool:
    """Whether the operation names an object by id, in its path or its JSON body."""
    if len(operation.path_parameters):
        return True
    return any(
        '"subject_id"' in json.dumps(body.definition)
        or '"device_id"' in json.dumps(body.definition)
        for body in operation.body
    )


LOGOUT_PATH = "/api/auth/logout"
_MAY_401 = frozenset({"/api/auth/login", LOGOUT_PATH})  # a wrong password; a spent token


def _run(operation: Any, mode: str, fuzz: Fuzz) -> None:
    generation = GenerationMode.NEGATIVE if mode == "negative" else GenerationMode.POSITIVE
    strategy = operation.as_strategy(generation_mode=generation)
    if mode == "real-ids":
        strategy = st.tuples(strategy, st.sampled_from(fuzz.world.session_ids())).map(
            lambda pair: _with_real_ids(pair[0], fuzz.world, pair[1])
        )
    examples = MAX_EXAMPLES[mode]
    if mode == "real-ids" and not _has_input(operation, beyond_path=True):
        examples = 4  # nothing varies but which session: a report is made once or twice each
    if operation.path == PDF_PATH:
        examples = 1  # each renders a PDF in chromium (seconds); the request has nothing else

    @hsettings(
        max_examples=examples,
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def check(case: Any) -> None:
        response = case.call(session=fuzz.client, headers=fuzz.headers)
        case.validate_response(response, checks=CHECKS, headers=fuzz.headers)
        if operation.path not in _MAY_401:
            assert response.status_code != 401, f"the run's token was refused: {response.text}"

    check()


def _run_coverage(schema: Any, operation: Any, fuzz: Fuzz) -> list[str]:
    """Schemathesis's coverage phase for ``operation``: its deterministic cases (every
    boundary and wrong type of each input, missing and extra properties, unspecified
    methods, malformed content types), each validated by every check; the failures."""
    failures = []
    cases = schema.iter_coverage_cases(
        operation,
        generation_modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
        generation_config=schema.config.generation_for(operation=operation),
    )
    for case in cases:
        response = case.call(session=fuzz.client, headers=fuzz.headers)
        try:
            case.validate_response(response, checks=CHECKS, headers=fuzz.headers)
            if operation.path not in _MAY_401:
                assert response.status_code != 401, f"the token was refused: {response.text}"
        except (Exception, BaseExceptionGroup) as exc:
            scenario = case.meta.phase.data.scenario if case.meta is not None else "?"
            failures.append(f"{case.method} {case.formatted_path} ({scenario}): {exc}")
    return failures


def _operations(schema: Any) -> list[Any]:
    operations = []
    for result in schema.get_all_operations():
        operations.append(result.ok())
    return operations


def test_no_server_error_and_every_response_conforms(fuzz: Fuzz) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", fuzz.app)
    # deletions last, so that the other operations still find A's device; sign-out after
    # them, as it ends the run's token
    operations = sorted(
        _operations(schema),
        key=lambda op: (op.path == LOGOUT_PATH, op.method.upper() == "DELETE"),
    )
    documented = {(op.method.upper(), op.path) for op in operations}
    # the schema documents the API, so the run reaches every /api/ route of the app
    routes = {
        (method, route.path)
        for route in _api_routes(fuzz.app)
        for method in route.methods
        if route.path.startswith("/api/")
    }
    assert routes == documented
    audit_before = audit_snapshot(fuzz.factory)
    b_before = _rows_of(fuzz.factory, fuzz.other_id)

    failures: list[str] = []
    for operation in operations:
        failures += _run_coverage(schema, operation, fuzz)
        for mode in ("random-ids", "real-ids", "negative"):
            if mode == "real-ids" and not _uses_ids(operation):
                continue
            if mode == "negative" and not _has_input(operation):
                continue  # nothing to make invalid (logout, me, health, the lists' defaults)
            try:
                _run(operation, mode, fuzz)
            except (Exception, BaseExceptionGroup) as exc:  # collect every operation's
                failures.append(f"{operation.method.upper()} {operation.path} [{mode}]: {exc}")
    assert failures == [], "\n\n".join(f[:3000] for f in failures)

    after = audit_snapshot(fuzz.factory)
    changed = {k: v for k, v in audit_before.items() if after.get(k) != v}
    assert changed == {}, "audit rows deleted or changed by the run"
    assert len(after) > len(audit_before)  # the run itself was audited
    assert _rows_of(fuzz.factory, fuzz.other_id) == b_before


def _api_routes(app: FastAPI) -> list[Any]:
    return [
        ctx
        for ctx in iter_route_contexts(app.routes)
        if isinstance(ctx.original_route, APIRoute) and ctx.original_route.include_in_schema
    ]


def _known_422_case(client: TestClient, headers: dict[str, str], subject: int, case: str) -> Any:
    body = {
        "subject_id": subject,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "device": {"kind": "simulated", "subject": "S1"},
    }
    if case == "create-band":
        return client.post("/api/sessions", json={**body, "band": [2.0, 1.0]}, headers=headers)
    created = client.post("/api/sessions", json=body, headers=headers)
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    if case == "log-limit":
        return client.get(f"/api/sessions/{sid}/log?limit=0", headers=headers)
    if case == "vo2-empty":
        return client.post(
            f"/api/sessions/{sid}/vo2-measurements",
            content=b"",
            headers={**headers, "Content-Type": "text/csv"},
        )
    assert client.post(f"/api/sessions/{sid}/stop", headers=headers).status_code == 200
    return client.post(f"/api/sessions/{sid}/identify", headers=headers)


@pytest.mark.parametrize(
    ("case", "operation"),
    [
        ("create-band", ("post", "/api/sessions")),
        ("log-limit", ("get", "/api/sessions/{session_id}/log")),
        ("vo2-empty", ("post", "/api/sessions/{session_id}/vo2-measurements")),
        ("identify-no-data", ("post", "/api/sessions/{session_id}/identify")),
    ],
)
def test_a_routes_own_422_has_the_documented_shape(
    client: TestClient,
    clinician_a: Account,
    subject_a: int,
    case: str,
    operation: tuple[str, str],
) -> None:
    # these routes check their input by hand (beyond the schema); such a 422 once had a
    # string detail, which the schema's HTTPValidationError (a list) contradicts
    method, path = operation
    documented = client.get("/openapi.json").json()["paths"][path][method]["responses"]["422"]
    schema_ref = documented["content"]["application/json"]["schema"]["$ref"]
    assert schema_ref.endswith("/HTTPValidationError")
    response = _known_422_case(client, clinician_a.headers, subject_a, case)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, list), f"detail is {detail!r}, the schema wants a list"
    assert all({"loc", "msg", "type"} <= set(item) for item in detail)
