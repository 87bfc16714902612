"""``X-Forwarded-For`` is believed only from the proxies named in ``trusted_proxies``.

uvicorn believes it from loopback by default, so a client on the host could give itself a new
address with every login attempt and never meet the per-address limit (20 failures in 5 min).
The real server (``cardiopace serve``) is started, as uvicorn's proxy handling is not in the
app a TestClient drives.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx2
import pytest

from cardiopace.api.ratelimit import DEFAULT_MAX_PER_ADDRESS
from cardiopace.settings import Settings
from tests.e2e.conftest import Server, create_clinician, free_port


def _failed_logins(server: Server, forwarded_for: list[str]) -> list[int]:
    codes = []
    with httpx2.Client(base_url=server.base, timeout=30) as http:
        for i, address in enumerate(forwarded_for):
            r = http.post(
                "/api/auth/login",
                # a new e-mail each time, so that only the per-address limit can refuse
                json={"email": f"nobody{i}@example.org", "password": "wrong"},
                headers={"X-Forwarded-For": address},
            )
            codes.append(r.status_code)
    return codes


@pytest.fixture
def started(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Server]:
    create_clinician(tmp_path)
    srv = Server(tmp_path, free_port(), extra_env=dict(request.param))
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


N = DEFAULT_MAX_PER_ADDRESS + 1


@pytest.mark.parametrize("started", [{}], indirect=True, ids=["no trusted proxy"])
def test_forwarded_addresses_from_loopback_do_not_escape_the_login_limit(
    started: Server,
) -> None:
    codes = _failed_logins(started, [f"203.0.113.{i}" for i in range(N)])
    assert codes[:-1] == [401] * (N - 1)
    assert codes[-1] == 429


@pytest.mark.parametrize(
    "started", [{"CARDIOPACE_TRUSTED_PROXIES": "127.0.0.1"}], indirect=True, ids=["loopback"]
)
def test_a_trusted_proxy_s_forwarded_address_is_the_client_s(started: Server) -> None:
    # each forwarded address is a client of its own: none reaches its limit ...
    assert set(_failed_logins(started, [f"203.0.113.{i}" for i in range(N)])) == {401}
    # ... and one forwarded address alone meets it
    assert _failed_logins(started, ["198.51.100.7"] * N)[-1] == 429


@pytest.mark.parametrize(
    ("given", "kept"),
    [
        ("", []),
        ("127.0.0.1", ["127.0.0.1"]),
        ("10.0.0.0/24, ::1,10.0.0.7/32", ["10.0.0.0/24", "::1", "10.0.0.7"]),
        # (a network with host bits set, 10.0.0.5/24, is refused: it would widen silently)
        ('["192.168.1.0/24"]', ["192.168.1.0/24"]),
    ],
)
def test_trusted_proxies_are_addresses_or_networks(given: str, kept: list[str]) -> None:
    assert Settings(trusted_proxies=given).trusted_proxies == kept


@pytest.mark.parametrize(
    "given", ["*", "proxy.example", "10.0.0.0/33", "127.0.0.1:80", "10.0.0.5/24"]
)
def test_anything_else_is_refused_naming_the_setting(given: str) -> None:
    with pytest.raises(ValueError, match="trusted_proxies entries must be IP addresses"):
        Settings(trusted_proxies=given)
