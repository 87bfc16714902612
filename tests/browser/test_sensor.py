"""The phone sensor page ``/sensor/{device-token}`` in a real chromium, on a live session.

A registered websocket device and a real-time session (time_scale 1) take what the page
streams: the test dispatches synthetic ``devicemotion`` events at 50 Hz with a known
cadence, cuts the page's socket for 2 s mid-way (the page buffers and resends in order),
and checks that the session's ER estimate converges to the cadence, that every sample
the page made reached the server, and that the stored series has no hole.
"""

from __future__ import annotations

import sqlite3
import time
from typing import Any

import numpy as np
import pytest

from tests.browser.conftest import watch
from tests.e2e.conftest import Reader, Server, login
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow

CADENCE_HZ = 1.0
STREAM_S = 25.0
DROP_AT_S = 10.0
DROP_S = 2.0

# A thigh-pocket phone while cycling: gravity on one axis, the leg's movement at the
# cadence with a second harmonic (the waveform's shape), mostly in one plane, a little
# noise. Each sample is computed at the time it is dispatched, so timer jitter changes the
# sample times, not the signal.
_DISPATCH = """(f) => {
  const t0 = performance.now();
  window.__motion = setInterval(() => {
    const t = (performance.now() - t0) / 1000;
    const w = 2 * Math.PI * f * t;
    const noise = () => (Math.random() - 0.5) * 0.3;
    const acc = {
      x: 3.0 * Math.sin(w) + 1.5 * Math.sin(2 * w + 0.7) + noise(),
      y: 1.2 * Math.sin(w + 1.1) + noise(),
      z: 9.80665 + 0.8 * Math.sin(2 * w + 0.3) + noise(),
    };
    window.dispatchEvent(new DeviceMotionEvent("devicemotion", {
      accelerationIncludingGravity: acc, interval: 20,
    }));
  }, 20);
}"""

_STATS = "() => window.cardiopaceSensor.stats()"


def _start_session(server: Server) -> tuple[Any, int, str]:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Phone", "age": 38, "sex": "female", "mass_kg": 62.0, "height_cm": 166.0},
        expect=201,
    )
    device = api.post(
        "/api/devices", {"kind": "websocket", "name": "phone", "config": {}}, expect=201
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "protocol": "custom",
            "phases": [
                {"name": "rest", "duration_s": 60, "target_bpm": None},
                {"name": "exercise", "duration_s": 600, "target_bpm": 105},
            ],
            "controller": "adaptive-hinf",
            "device_id": device["id"],
            "time_scale": 1,
        },
        expect=201,
    )
    assert api.post(f"/api/sessions/{created['id']}/start")["state"] == "running"
    return api, int(created["id"]), str(device["token"])


def _connection(page: Any) -> str:
    """The sensor page's connection state (``open``, ``reconnecting``, ``ended``, ...)."""
    return str(page.evaluate(_STATS)["connection"])


def test_phone_page_streams_a_cadence_the_session_estimates(server: Server, context: Any) -> None:
    api, sid, token = _start_session(server)
    live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
    live.start()
    assert live.connected.wait(20)

    watched = watch(context, server, width=390, height=844)
    page = watched.page
    page.goto(f"{server.base}/sensor/{token}")
    assert page.locator("#connection-text").inner_text() == "Not started"
    page.get_by_role("button", name="Start").press("Enter")  # keyboard, as a tap
    wait_until(lambda: _connection(page) == "open", 10, "the page's socket to open")
    assert page.locator("#connection-text").inner_text() == "Connected · sending"
    page.evaluate(_DISPATCH, CADENCE_HZ)
    t0 = time.monotonic()

    time.sleep(DROP_AT_S)
    page.evaluate(f"() => window.cardiopaceSensor.simulateDrop({DROP_S * 1000})")
    wait_until(lambda: _connection(page) != "open", 2, "the dropped socket to close")
    time.sleep(DROP_S / 2)
    during = page.evaluate(_STATS)
    assert during["connection"] == "reconnecting"
    assert during["queued"] + during["pending"] > 0  # buffered while the socket is away
    assert "reconnecting" in page.locator("#connection-text").inner_text()
    wait_until(lambda: _connection(page) == "open", 10, "the page's socket to open")

    rate = int(page.locator("#acc-rate").inner_text())
    assert 40 <= rate <= 60, rate  # the 50-Hz grid, whatever the event rate
    assert page.locator("#acc-last").inner_text().count(",") == 2
    watched.screenshot("sensor-390x844")

    time.sleep(max(0.0, STREAM_S - (time.monotonic() - t0)))
    page.evaluate("() => clearInterval(window.__motion)")
    wait_until(
        lambda: page.evaluate(
            "() => { const s = window.cardiopaceSensor.stats();"
            " return s.queued + s.inFlight + s.pending === 0; }"
        ),
        10,
        "every record sent and answered",
    )
    stats = page.evaluate(_STATS)
    assert stats["dropped"] == 0 and stats["rejected"] == 0, stats
    made = stats["generated"]["acc"]
    assert made >= 0.9 * STREAM_S * 50, stats

    # every sample the page made reached the session, in order, without a hole; the
    # one message in flight at the drop may have arrived twice
    session = api.get(f"/api/sessions/{sid}")
    received = session["live"]["received"]["acc"]
    assert made <= received <= made + 50, (made, received)
    deadline = time.monotonic() + 10
    stored: list[float] = []
    while time.monotonic() < deadline:
        with sqlite3.connect(server.db_file) as db:
            stored = [
                r[0]
                for r in db.execute(
                    "SELECT DISTINCT t FROM acc_samples WHERE session_id = ? ORDER BY t", (sid,)
                )
            ]
        if len(stored) >= made:
            break
        time.sleep(0.2)
    assert len(stored) == made, (len(stored), made)
    steps = np.diff(stored)
    assert np.allclose(steps, 0.02, atol=1e-3), (steps.min(), steps.max())

    # the session's ER estimate converged to the cadence
    live.stop_flag.set()
    live.join(5)
    assert live.error is None
    er = [v for m in live.of("samples") for _, v in m["er"]]
    assert len(er) >= 10, er
    last = np.asarray(er[-5:])
    assert np.all(np.abs(last - CADENCE_HZ) <= 0.05 * CADENCE_HZ), er[-10:]

    # the session ends while the phone streams: the page says so and waits for the next
    page.evaluate(_DISPATCH, CADENCE_HZ)
    assert api.post(f"/api/sessions/{sid}/stop")
    wait_until(lambda: _connection(page) == "ended", 10, "the page to show the ended session")
    page.evaluate("() => clearInterval(window.__motion)")
    assert page.locator("#connection-text").inner_text().startswith("The session has ended")
    watched.check()


def test_heart_rate_measurement_parsing(server: Server, context: Any) -> None:
    """The belt's 0x2A37 values: the flags pick uint8/uint16 HR, energy and R-R (1/1024 s)."""
    watched = watch(context, server, width=390, height=844)
    page = watched.page
    page.goto(f"{server.base}/sensor/cpd_unused")
    parse = """(bytes) => window.cardiopaceSensor.parseHeartRate(
        new DataView(new Uint8Array(bytes).buffer))"""
    # uint8 HR, no contact bits, nothing else
    assert page.evaluate(parse, [0x00, 72]) == {
        "bpm": 72,
        "contact": None,
        "energyKj": None,
        "rr": [],
    }
    # uint16 HR (little endian 0x012C = 300), contact supported and detected
    got = page.evaluate(parse, [0x07, 0x2C, 0x01])
    assert got["bpm"] == 300 and got["contact"] is True
    # contact supported, not detected
    assert page.evaluate(parse, [0x04, 80])["contact"] is False
    # uint8 HR, energy expended (0x0102 = 258 kJ), two R-R: 1024/1024 s and 512/1024 s
    got = page.evaluate(parse, [0x18, 60, 0x02, 0x01, 0x00, 0x04, 0x00, 0x02])
    assert got == {"bpm": 60, "contact": None, "energyKj": 258, "rr": [1.0, 0.5]}
    # uint16 HR and R-R without energy: 0x0333 / 1024 s
    got = page.evaluate(parse, [0x11, 0x5A, 0x00, 0x33, 0x03])
    assert got["bpm"] == 90 and got["rr"] == [0x0333 / 1024]
    # a truncated value is refused, not misread
    with pytest.raises(Exception, match="at least 2 bytes"):
        page.evaluate(parse, [0x00])
    watched.check()


def test_the_page_says_when_no_session_uses_the_device_and_when_its_link_is_dead(
    server: Server, context: Any
) -> None:
    """The server closes the socket with 4404 when no live session uses the device and
    with 4401 when its token was replaced. The page read neither: it said "Connection
    lost · reconnecting" for ever, and went on buffering what it could never send."""
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Links", "age": 41, "sex": "male", "mass_kg": 80.0, "height_cm": 181.0},
        expect=201,
    )
    device = api.post("/api/devices", {"kind": "websocket", "name": "phone"}, expect=201)
    watched = watch(context, server, width=390, height=844)
    page = watched.page
    page.goto(f"{server.base}/sensor/{device['token']}")
    page.get_by_role("button", name="Start").click()
    wait_until(lambda: _connection(page) == "no-session", 10, "the page to say no session runs")
    assert page.locator("#connection-text").inner_text() == (
        "No live session uses this device yet · waiting for one"
    )

    # a session starts: the page finds it by itself (its retries back off to 8 s)
    sid = api.post(
        "/api/sessions",
        {"subject_id": subject["id"], "exercise": "cycling", "device_id": device["id"]},
        expect=201,
    )["id"]
    assert api.post(f"/api/sessions/{sid}/start")["state"] == "running"
    wait_until(lambda: _connection(page) == "open", 20, "the socket of the started session")
    page.get_by_role("button", name="Stop").click()
    assert page.locator("#connection-text").inner_text() == "Connected · paused"
    page.get_by_role("button", name="Start").click()
    assert page.locator("#connection-text").inner_text() == "Connected · sending"

    # the clinician makes a new phone link: this one is dead, and the page says so
    api.post(f"/api/devices/{device['id']}/token")
    wait_until(lambda: _connection(page) == "replaced", 10, "the page to show its replaced link")
    assert page.locator("#connection-text").inner_text().startswith("This link is no longer valid")
    assert page.get_by_role("button", name="Start").is_visible()
    time.sleep(3)  # and it stays so: no reconnecting with the dead token
    assert page.evaluate(_STATS)["connection"] == "replaced"
    assert api.post(f"/api/sessions/{sid}/stop")["state"] == "stopped"
    watched.check()
