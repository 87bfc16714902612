"""A request authenticated by the cookie that changes something must come from our origin.

The cookie is SameSite=Strict, so a browser should not send it on a cross-site request; the
Origin check makes that not the only guard (an old browser, a same-site but cross-origin page,
a subdomain). Bearer requests are untouched: a page elsewhere cannot read the token to send.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from cardiopace.api.auth import COOKIE_NAME
from cardiopace.api.security import create_access_token
from cardiopace.settings import Settings
from tests.security.conftest import SUBJECT_BODY, Account

OWN = "http://testserver"  # the TestClient's origin (its Host header)


@pytest.fixture
def cookie(client: TestClient, settings: Settings, clinician_a: Account) -> TestClient:
    client.cookies.clear()
    client.cookies.set(COOKIE_NAME, create_access_token(settings, clinician_a.id))
    return client


def _post(client: TestClient, **headers: str) -> int:
    return client.post("/api/subjects", json=SUBJECT_BODY, headers=headers).status_code


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "https://evil.example"},
        {"Origin": "http://testserver.evil.example"},
        {"Origin": "null"},  # a sandboxed frame or a data: page
        {"Origin": "null", "Sec-Fetch-Site": "cross-site"},
        {"Referer": "https://evil.example/page"},
        {"Sec-Fetch-Site": "cross-site"},
        {},  # nothing says where it comes from
    ],
    ids=[
        "foreign",
        "lookalike",
        "null",
        "null-cross-site",
        "foreign-referer",
        "cross-site",
        "none",
    ],
)
def test_a_cookie_post_from_elsewhere_is_403(cookie: TestClient, headers: dict[str, str]) -> None:
    r = cookie.post("/api/subjects", json=SUBJECT_BODY, headers=headers)
    assert r.status_code == 403, r.text
    assert r.json()["detail"].startswith("cross-origin request refused")
    assert cookie.get("/api/subjects").json() == []  # nothing was created


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": OWN},
        {"Origin": "HTTP://TESTSERVER/"},
        {"Origin": "http://127.0.0.1:8000"},  # one of the allowed origins
        # a form posted from a no-referrer page (ours) sends Origin: null even to itself
        {"Origin": "null", "Sec-Fetch-Site": "same-origin"},
        {"Sec-Fetch-Site": "same-origin"},
        {"Referer": f"{OWN}/subjects"},
    ],
    ids=["own", "own-case", "allowed", "null-same-origin", "same-origin", "own-referer"],
)
def test_a_cookie_post_from_our_pages_is_accepted(
    cookie: TestClient, headers: dict[str, str]
) -> None:
    assert _post(cookie, **headers) == 201


def test_every_state_change_by_cookie_is_checked_but_reads_are_not(
    cookie: TestClient, clinician_a: Account
) -> None:
    evil = {"Origin": "https://evil.example"}
    sid = cookie.post("/api/subjects", json=SUBJECT_BODY, headers={"Origin": OWN}).json()["id"]
    assert cookie.get(f"/api/subjects/{sid}", headers=evil).status_code == 200
    assert cookie.get("/api/auth/me", headers=evil).status_code == 200
    r = cookie.patch(f"/api/subjects/{sid}", json={"age": 50}, headers=evil)
    assert r.status_code == 403, r.text
    assert cookie.delete(f"/api/subjects/{sid}", headers=evil).status_code == 403
    r = cookie.post("/api/sessions", json={"subject_id": sid, "exercise": "cycling"}, headers=evil)
    assert r.status_code == 403, r.text
    assert cookie.get(f"/api/subjects/{sid}").json()["age"] == SUBJECT_BODY["age"]


def test_a_bearer_request_needs_no_origin(client: TestClient, clinician_a: Account) -> None:
    client.cookies.clear()
    evil = {**clinician_a.headers, "Origin": "https://evil.example"}
    r = client.post("/api/subjects", json=SUBJECT_BODY, headers=evil)
    assert r.status_code == 201, r.text
    r = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers)
    assert r.status_code == 201, r.text


def test_the_header_wins_over_the_cookie_for_the_check_too(
    cookie: TestClient, clinician_a: Account
) -> None:
    headers = {**clinician_a.headers, "Origin": "https://evil.example"}
    assert _post(cookie, **headers) == 201


@pytest.mark.parametrize(
    "headers",
    [{"Origin": "https://evil.example"}, {"Sec-Fetch-Site": "cross-site"}, {}],
    ids=["foreign", "cross-site", "none"],
)
def test_a_cookie_logout_from_elsewhere_is_403_and_signs_nobody_out(
    cookie: TestClient, headers: dict[str, str]
) -> None:
    # another site could sign the clinician out and close their live views
    r = cookie.post("/api/auth/logout", headers=headers)
    assert r.status_code == 403, r.text
    assert r.json()["detail"].startswith("cross-origin request refused")
    assert cookie.get("/api/auth/me").status_code == 200  # still signed in
    assert cookie.post("/api/auth/logout", headers={"Origin": OWN}).status_code == 204
    assert cookie.get("/api/auth/me").status_code == 401


def test_a_cross_site_logout_without_the_cookie_deletes_nothing(client: TestClient) -> None:
    # another site's form post carries no SameSite=Strict cookie, but the browser would
    # still apply the answer's cookie deletion, signing the clinician out
    client.cookies.clear()
    r = client.post("/api/auth/logout", headers={"Origin": "https://evil.example"})
    assert r.status_code == 403, r.text
    assert "set-cookie" not in r.headers
