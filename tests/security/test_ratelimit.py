"""Login rate limiting (#8): :mod:`cardiopace.api.ratelimit` on its own (a fake clock, no
sleeps) and wired into ``POST /api/auth/login``."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import redis as redis_lib
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

import cardiopace.services.auth as auth_service
from cardiopace.api.accounts import create_clinician
from cardiopace.api.ratelimit import LoginRateLimiter, Refusal, SharedLoginRateLimiter
from tests.api.conftest import audit_rows
from tests.security.conftest import Account

IP, OTHER_IP = "192.0.2.1", "192.0.2.2"
EMAIL = "a@example.org"


class Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _limiter(**kwargs: Any) -> tuple[LoginRateLimiter, Clock]:
    clock = Clock()
    return LoginRateLimiter(clock=clock, **kwargs), clock


Make = Callable[..., tuple[LoginRateLimiter, Clock]]


@pytest.fixture(params=["in-process", "redis"])
def make(request: pytest.FixtureRequest) -> Iterator[Make]:
    """Both limiters, on the same rule: the in-process one, and the shared one on a real
    Redis server (each test with its own key prefix)."""
    if request.param == "in-process":
        yield _limiter
        return
    redis_server = request.getfixturevalue("redis")
    made: list[SharedLoginRateLimiter] = []

    def shared(**kwargs: Any) -> tuple[LoginRateLimiter, Clock]:
        clock = Clock()
        prefix = f"t{next(_prefixes)}:"
        made.append(SharedLoginRateLimiter(redis_server.url, prefix=prefix, clock=clock, **kwargs))
        return made[-1], clock

    yield shared
    for limiter in made:
        limiter.close()


_prefixes = itertools.count()


# --- the limiter -----------------------------------------------------------------------------


def test_five_failures_per_email_then_refused_until_the_oldest_leaves_the_window(
    make: Make,
) -> None:
    limiter, clock = make()
    for i in range(5):
        assert limiter.check(IP, EMAIL) is None, i
        limiter.record_failure(IP, EMAIL)
        clock.now += 10  # failures at 1000, 1010, ..., 1040
    # now 1050: the oldest failure (1000) leaves the 300-s window at 1300
    assert limiter.check(IP, EMAIL) == Refusal("email", 250, True)
    assert limiter.check(IP, EMAIL) == Refusal("email", 250, False)  # audited once only
    assert limiter.check(IP, "other@example.org") is None  # another e-mail is not limited
    clock.now = 1299.5
    assert limiter.check(IP, EMAIL) == Refusal("email", 1, False)  # rounded up, never 0
    clock.now = 1300.0
    assert limiter.check(IP, EMAIL) is None  # sliding: one slot is free again
    limiter.record_failure(IP, EMAIL)
    refusal = limiter.check(IP, EMAIL)
    assert refusal is not None and refusal.first  # a new blocked period is audited again
    assert refusal.retry_after_s == 10  # the failure of 1010 leaves at 1310


def test_a_success_clears_the_emails_failures_but_not_the_addresses(make: Make) -> None:
    limiter, _ = make(max_per_address=6)
    for _ in range(5):
        limiter.record_failure(IP, EMAIL)
    assert limiter.check(IP, EMAIL) is not None
    limiter.record_success(IP, EMAIL)
    assert limiter.check(IP, EMAIL) is None
    limiter.record_failure(IP, EMAIL)  # the address's sixth failure
    refusal = limiter.check(IP, "third@example.org")
    assert refusal is not None and refusal.limit == "address"
    assert limiter.check(OTHER_IP, EMAIL) is None


def test_twenty_failures_per_address_whatever_the_emails(make: Make) -> None:
    limiter, clock = make()
    for i in range(20):
        assert limiter.check(IP, f"user{i}@example.org") is None, i
        limiter.record_failure(IP, f"user{i}@example.org")
    refusal = limiter.check(IP, "fresh@example.org")
    assert refusal == Refusal("address", 300, True)
    assert limiter.check(OTHER_IP, "fresh@example.org") is None
    clock.now += 300
    assert limiter.check(IP, "fresh@example.org") is None


def test_both_limits_reached_gives_the_longer_wait(make: Make) -> None:
    limiter, clock = make(max_per_email=2, max_per_address=2)
    limiter.record_failure(IP, "b@example.org")  # 1000
    clock.now = 1100
    limiter.record_failure(IP, EMAIL)  # the address is full: free again at 1300
    clock.now = 1200
    limiter.record_failure(OTHER_IP, EMAIL)  # the e-mail is full: free again at 1400
    clock.now = 1250
    assert limiter.check(IP, EMAIL) == Refusal("email", 150, True)
    assert limiter.check(IP, "c@example.org") == Refusal("address", 50, False)
    assert limiter.check(OTHER_IP, "c@example.org") is None


def test_memory_stays_bounded() -> None:
    limiter, clock = _limiter(max_keys=50)
    for i in range(1000):
        limiter.record_failure(f"10.0.{i // 250}.{i % 250}", f"user{i}@example.org")
    emails, addresses = limiter.key_count()
    assert emails <= 50 and addresses <= 50
    # each key keeps at most its limit of failure times
    for _ in range(100):
        limiter.record_failure(IP, EMAIL)
    assert len(limiter._emails.windows[EMAIL].stamps) == limiter.max_per_email
    assert len(limiter._addresses.windows[IP].stamps) == limiter.max_per_address
    # keys whose failures have all left the window are dropped on the next failure
    clock.now += 301
    limiter.record_failure(OTHER_IP, "late@example.org")
    assert limiter.key_count() == (1, 1)


def test_limits_can_be_changed_and_are_checked() -> None:
    limiter, _ = _limiter()
    limiter.max_per_email = 1
    limiter.record_failure(IP, EMAIL)
    assert limiter.check(IP, EMAIL) is not None
    for bad in ({"max_per_email": 0}, {"max_per_address": 0}, {"max_keys": 0}, {"window_s": 0}):
        with pytest.raises(ValueError):
            LoginRateLimiter(**bad)


def test_the_shared_limit_holds_across_processes(redis: Any) -> None:
    # two processes (two limiters on one Redis): 3 failures through one and 2 through the
    # other reach the 5 per e-mail, and both refuse; the refusal is audited once in all
    clock = Clock()
    prefix = f"t{next(_prefixes)}:"
    a = SharedLoginRateLimiter(redis.url, prefix=prefix, clock=clock)
    b = SharedLoginRateLimiter(redis.url, prefix=prefix, clock=clock)
    try:
        for i in range(5):
            (a if i < 3 else b).record_failure(IP if i % 2 else OTHER_IP, EMAIL)
            clock.now += 10
        first, second = a.check(IP, EMAIL), b.check(OTHER_IP, EMAIL)
        assert first == Refusal("email", 250, True)
        assert second == Refusal("email", 250, False)
        # a success through either clears the e-mail for both
        b.record_success(IP, EMAIL)
        assert a.check(IP, EMAIL) is None
        # what Redis holds names neither the e-mail nor the address
        raw = redis_lib.Redis.from_url(redis.url)
        keys = [k.decode() for k in raw.scan_iter(match=f"{prefix}*")]
        assert keys and not any(EMAIL in k or IP in k for k in keys)
        assert a.key_count() == (0, 2)
    finally:
        a.close()
        b.close()


def test_without_redis_the_shared_limiter_still_limits_per_process() -> None:
    clock = Clock()
    limiter = SharedLoginRateLimiter("redis://127.0.0.1:1/0", clock=clock)  # nothing there
    try:
        for _ in range(5):
            assert limiter.check(IP, EMAIL) is None
            limiter.record_failure(IP, EMAIL)
        assert limiter.check(IP, EMAIL) == Refusal("email", 300, True)
    finally:
        limiter.close()


def test_the_app_shares_its_limit_when_it_has_redis(redis: Any) -> None:
    from types import SimpleNamespace

    from cardiopace.api.ratelimit import get_login_limiter

    def request(url: str) -> Any:
        return SimpleNamespace(
            app=SimpleNamespace(state=SimpleNamespace(settings=SimpleNamespace(redis_url=url)))
        )

    shared = get_login_limiter(request(redis.url))
    assert isinstance(shared, SharedLoginRateLimiter)
    shared.close()
    assert type(get_login_limiter(request(""))) is LoginRateLimiter


# --- the login route -------------------------------------------------------------------------


def _login(client: TestClient, email: str, password: str) -> Any:
    return client.post("/api/auth/login", json={"email": email, "password": password})


@pytest.fixture
def clock(app: FastAPI) -> Clock:
    """A fake clock in the app's limiter, installed before the first login."""
    fake = Clock()
    app.state.login_limiter = LoginRateLimiter(clock=fake)
    return fake


@pytest.fixture
def checks(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The e-mails whose password the login checked."""
    seen: list[str] = []
    real = auth_service.authenticate

    def counting(db: Session, email: str, password: str) -> Any:
        seen.append(email)
        return real(db, email, password)

    monkeypatch.setattr(auth_service, "authenticate", counting)
    return seen


@pytest.mark.slow
def test_login_is_refused_over_the_limit_without_checking_the_password(
    client: TestClient, clinician_a: Account, db: Session, clock: Clock, checks: list[str]
) -> None:
    for _ in range(5):
        assert _login(client, clinician_a.email, "wrong password!").status_code == 401
    assert len(checks) == 5
    # the right password, after five wrong ones: refused, and not even checked
    response = _login(client, "  " + clinician_a.email.upper(), clinician_a.password)
    assert response.status_code == 429
    assert response.headers["retry-after"] == "300"
    assert response.json() == {
        "detail": "too many failed logins for this email: try again in 300 s"
    }
    assert "set-cookie" not in response.headers
    assert len(checks) == 5
    assert _login(client, clinician_a.email, "wrong again!").status_code == 429
    (row,) = audit_rows(db, "auth.login_throttled")  # the first refusal only
    assert (row.who, row.object_type) == ("anonymous", "clinician")
    assert row.detail == {"email": clinician_a.email, "limit": "email", "retry_after_s": 300}
    assert len(audit_rows(db, "auth.login_failed")) == 5  # refusals are not failures
    # once the oldest failure has left the window, the right password logs in again
    clock.now += 300
    response = _login(client, clinician_a.email, clinician_a.password)
    assert response.status_code == 200, response.text
    assert len(checks) == 6


@pytest.mark.slow
def test_a_successful_login_does_not_count_and_clears_the_emails_failures(
    client: TestClient, clinician_a: Account, clock: Clock
) -> None:
    for _ in range(4):
        assert _login(client, clinician_a.email, "wrong password!").status_code == 401
    for _ in range(3):
        assert _login(client, clinician_a.email, clinician_a.password).status_code == 200
    for _ in range(4):  # the count started again from zero
        assert _login(client, clinician_a.email, "wrong password!").status_code == 401
    assert _login(client, clinician_a.email, clinician_a.password).status_code == 200


@pytest.mark.slow
def test_the_address_limit_covers_unknown_emails(
    client: TestClient, clinician_a: Account, app: FastAPI, db: Session, clock: Clock
) -> None:
    app.state.login_limiter.max_per_address = 3  # 20 by default; the same rule, faster
    for i in range(3):
        assert _login(client, f"guess{i}@example.org", "wrong password!").status_code == 401
    response = _login(client, clinician_a.email, clinician_a.password)
    assert response.status_code == 429
    assert "for this address" in response.json()["detail"]
    (row,) = audit_rows(db, "auth.login_throttled")
    assert row.detail is not None and row.detail["limit"] == "address"


def test_the_limiter_is_created_on_first_use(client: TestClient, app: FastAPI, db: Session) -> None:
    assert getattr(app.state, "login_limiter", None) is None
    assert client.get("/api/health").status_code == 200
    assert getattr(app.state, "login_limiter", None) is None
    create_clinician(db, "first@example.org", "first-password")
    assert _login(client, "first@example.org", "first-password").status_code == 200
    limiter = app.state.login_limiter
    assert isinstance(limiter, LoginRateLimiter)
    assert (limiter.max_per_email, limiter.max_per_address, limiter.window_s) == (5, 20, 300.0)
    assert _login(client, "first@example.org", "first-password").status_code == 200
    assert app.state.login_limiter is limiter  # one per app


def test_the_429_is_documented(client: TestClient) -> None:
    responses = client.get("/openapi.json").json()["paths"]["/api/auth/login"]["post"]["responses"]
    assert "Retry-After" in responses["429"]["headers"]
