"""A clinician cannot make the server connect somewhere through a serial device's URL.

pyserial's ``serial_for_url`` opens ``socket://host:port`` and ``rfc2217://host:port`` as TCP
connections, and the reason a connection failed came back in the session's alarm: with any
URL accepted, the device config was a port scanner of the server's network. Now a serial
URL must be a local serial device (or ``loop://``), refused with a 422 naming ``url`` when a
session or a device is created; network ports need the operator's
``CARDIOPACE_SERIAL_ALLOW_NETWORK``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from cardiopace.api.service import create_service_app
from cardiopace.devices import factory
from cardiopace.settings import Settings
from tests.security.conftest import Account

BAD = ["socket://10.0.0.5:22", "rfc2217://intranet.local:2217", "spy://COM1", "/etc/passwd"]


def _msg(response: Any) -> str:
    return " ".join(d["msg"] for d in response.json()["detail"])


@pytest.mark.parametrize("kind", ["serial-line", "serial-csafe"])
@pytest.mark.parametrize("url", BAD)
def test_a_session_with_a_network_serial_url_is_422(
    client: TestClient, clinician_a: Account, subject_a: int, kind: str, url: str
) -> None:
    body = {"subject_id": subject_a, "exercise": "cycling", "device": {"kind": kind, "url": url}}
    r = client.post("/api/sessions", json=body, headers=clinician_a.headers)
    assert r.status_code == 422, r.text
    assert "url:" in _msg(r) and "local serial device" in _msg(r)
    assert client.get("/api/sessions", headers=clinician_a.headers).json() == []


def test_a_session_on_a_pty_is_still_created(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    body = {
        "subject_id": subject_a,
        "exercise": "cycling",
        "device": {"kind": "serial-line", "url": "/dev/pts/3"},
    }
    r = client.post("/api/sessions", json=body, headers=clinician_a.headers)
    assert r.status_code == 201, r.text


@pytest.mark.parametrize("url", BAD)
def test_a_device_with_a_network_serial_url_is_422(
    client: TestClient, clinician_a: Account, url: str
) -> None:
    h = clinician_a.headers
    r = client.post(
        "/api/devices",
        json={"kind": "serial-csafe", "name": "erg", "config": {"url": url}},
        headers=h,
    )
    assert r.status_code == 422, r.text
    assert _msg(r).startswith("config.url: url must be a local serial device")
    # a stored device cannot be edited into one either, by its config or by its kind
    ok = client.post(
        "/api/devices",
        json={"kind": "serial-line", "name": "gw", "config": {"url": "/dev/ttyUSB0"}},
        headers=h,
    )
    assert ok.status_code == 201, ok.text
    did = ok.json()["id"]
    r = client.patch(f"/api/devices/{did}", json={"config": {"url": url}}, headers=h)
    assert r.status_code == 422 and "config.url" in _msg(r), r.text
    ws_dev = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "p", "config": {"url": url}},
        headers=h,
    ).json()  # not a serial device: the url means nothing to it
    r = client.patch(f"/api/devices/{ws_dev['id']}", json={"kind": "serial-line"}, headers=h)
    assert r.status_code == 422 and "config.url" in _msg(r), r.text
    assert client.get(f"/api/devices/{did}", headers=h).json()["config"] == {"url": "/dev/ttyUSB0"}


@pytest.fixture
def network_client(
    tmp_path: Path, secret_key: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[TestClient]:
    # the policy is process-wide: put it back for the tests that come after
    monkeypatch.setattr(factory, "_network_allowed", factory.serial_network_allowed())
    settings = Settings(data_dir=tmp_path / "net", secret_key=secret_key, serial_allow_network=True)
    with TestClient(create_service_app(settings)) as client:
        yield client


def test_the_operator_may_allow_network_ports(network_client: TestClient) -> None:
    from cardiopace.api.accounts import create_clinician
    from tests.api.conftest import bearer

    app: Any = network_client.app
    with app.state.sessionmaker() as db:
        clinician = create_clinician(db, "net@example.org", "a-long-password")
        db.commit()
        headers = bearer(app.state.settings, clinician.id)
    r = network_client.post(
        "/api/devices",
        json={"kind": "serial-line", "name": "gw", "config": {"url": "socket://gw.local:4001"}},
        headers=headers,
    )
    assert r.status_code == 201, r.text
    r = network_client.post(
        "/api/devices",
        json={"kind": "serial-line", "name": "gw", "config": {"url": "spy://COM1"}},
        headers=headers,
    )
    assert r.status_code == 422, r.text  # the other handlers stay off


def test_the_setting_is_off_by_default() -> None:
    assert Settings().serial_allow_network is False
