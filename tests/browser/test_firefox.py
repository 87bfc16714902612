"""The pages in Firefox: Debian's stock Firefox ESR, driven over WebDriver BiDi
(``tests/browser/bidi.py``; Playwright drives only its own patched Firefox builds).

One live simulated session (time_scale 30, the loop on) is followed through the pages a
clinician and a subject use: sign-in and the overview's tile, the live session's plots,
and the cue screen with its command, target and metronome started by a tap. No console
error and no request to another host, as in chromium (``test_clinician``, ``test_cue``).
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from tests.browser.bidi import FIREFOX, Firefox
from tests.browser.conftest import SCREENSHOTS
from tests.e2e.conftest import EMAIL, PASSWORD, Reader, Server, login

pytestmark = pytest.mark.slow

COMMANDS = ("speed_up", "slow_down", "maintain")


@pytest.fixture
def firefox() -> Iterator[Firefox]:
    if not Path(FIREFOX).exists():
        if os.environ.get("CARDIOPACE_REQUIRE_BROWSER") == "1":
            pytest.fail(f"firefox is required (CARDIOPACE_REQUIRE_BROWSER=1): no {FIREFOX}")
        pytest.skip(f"no firefox at {FIREFOX} (install Debian's firefox-esr)")
    ff = Firefox()
    try:
        yield ff
    finally:
        ff.close()


def test_pages_in_firefox(server: Server, firefox: Firefox) -> None:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Firefox Subject", "age": 55, "sex": "male", "mass_kg": 82.0, "height_cm": 180.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "rowing",
            "protocol": "custom",
            "phases": [
                {"name": "rest", "duration_s": 60, "target_bpm": None},
                {"name": "exercise", "duration_s": 3600, "target_bpm": 100},
            ],
            # a CI run's cue screen showed no command for 30 s: at time_scale 60 a cue lives
            # 0.25 wall s and the 31-s session may end before a loaded machine gets there.
            # At 30 a cue lives 0.5 s, and the session (2 min) outlasts the test, which
            # stops it
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 30},
            "loop_on_at_start": True,
        },
        expect=201,
    )
    sid, share = created["id"], created["share_token"]
    api.post(f"/api/sessions/{sid}/start")
    ff = firefox
    ff.viewport(1280, 800)

    # sign in through the form; the overview shows the live session's tile
    ff.navigate(server.base + "/")
    ff.wait_for("() => !document.getElementById('signin').hidden")
    ff.js(
        f"""() => {{
            document.getElementById('email').value = {EMAIL!r};
            document.getElementById('password').value = {PASSWORD!r};
            document.getElementById('signin-submit').click();
        }}"""
    )
    tile = ff.wait_for(
        f"() => {{ const t = document.querySelector('.tile[data-session-id=\"{sid}\"]');"
        " return t && t.innerText; }"
    )
    assert "Firefox Subject" in tile
    ff.screenshot(SCREENSHOTS / "firefox-overview.png")

    # the live session: the HR and ER plots fill as data arrive
    ff.navigate(f"{server.base}/sessions/{sid}")
    n = ff.wait_for(
        "() => { const p = document.getElementById('hr-plot');"
        " const d = p && p.data && p.data[0]; return d && d.x.length > 20 && d.x.length; }",
        timeout_s=30,
    )
    assert n > 20
    er = ff.wait_for(
        "() => { const p = document.getElementById('er-plot');"
        " return p && p.data && p.data.some(t => t.x.length > 5); }",
        timeout_s=30,
    )
    assert er is True
    ff.screenshot(SCREENSHOTS / "firefox-session.png")

    # the cue screen: a tap starts the sound; a command in words with the target in the
    # exercise's unit; the metronome's period is 1/ER_T of the cue shown
    ff.viewport(768, 1024)
    ff.navigate(f"{server.base}/cue/{share}")
    ff.js("() => document.getElementById('sound').click()", gesture=True)
    # a machine with no sound device (this one) never starts Firefox's audio output: the
    # page says so after its 3-s wait, and the beat goes on, silent, on the page clock
    sound = ff.wait_for(
        """() => window.cardiopaceMetronome.sound === true ? 'on'
            : document.getElementById('sound').textContent.startsWith('No sound output')
            ? 'no output' : null""",
        timeout_s=10,
    )
    assert sound in ("on", "no output")
    shown = ff.wait_for(
        """() => {
            const el = document.getElementById('cue');
            const m = window.cardiopaceMetronome;
            if (!['speed_up', 'slow_down', 'maintain'].includes(el.dataset.state)) return null;
            return {state: el.dataset.state, er: el.dataset.erTarget, period: m.period,
                    running: m.running, unit: document.getElementById('target-unit').textContent,
                    number: document.getElementById('target-number').textContent,
                    text: document.getElementById('command-text').textContent,
                    body: document.body.innerText};
        }""",
        timeout_s=30,
    )
    assert shown["state"] in COMMANDS and shown["running"] is True
    assert shown["text"] in ("SPEED UP", "SLOW DOWN", "MAINTAIN")
    assert shown["unit"] == "strokes/min" and re.fullmatch(r"\d{1,3}", shown["number"])
    assert abs(shown["period"] - 1 / float(shown["er"])) <= 0.02 / float(shown["er"])
    assert abs(int(shown["number"]) - float(shown["er"]) * 60) <= 1.0
    assert not re.search(r"\bHR\b|bpm|heart", shown["body"], re.IGNORECASE)
    ff.screenshot(SCREENSHOTS / "firefox-cue.png")

    host = urlsplit(server.base).netloc
    foreign = [u for u in ff.requested() if urlsplit(u).scheme in ("http", "https", "ws", "wss")]
    assert [u for u in foreign if urlsplit(u).netloc != host] == []
    assert ff.console_errors() == []
    api.post(f"/api/sessions/{sid}/stop")


def test_phone_page_in_firefox(server: Server, firefox: Firefox) -> None:
    """The phone page streams a known cadence (synthetic ``devicemotion`` at 50 Hz, as in
    ``test_sensor``) and the session's ER estimate converges to it; every sample arrives.
    Firefox has no Web Bluetooth: the page must say so, not fail."""
    from tests.browser.test_sensor import _DISPATCH, CADENCE_HZ, _start_session

    api, sid, token = _start_session(server)
    live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
    live.start()
    assert live.connected.wait(20)
    ff = firefox
    ff.viewport(390, 844)
    ff.navigate(f"{server.base}/sensor/{token}")
    assert ff.js("() => document.getElementById('connection-text').textContent") == "Not started"
    ff.js("() => document.getElementById('start').click()", gesture=True)
    ff.wait_for("() => window.cardiopaceSensor.stats().connection === 'open'", timeout_s=10)
    ff.js(f"() => ({_DISPATCH})({CADENCE_HZ})")
    stream_s = 20.0
    time.sleep(stream_s)
    # the ER estimates made while the phone streamed (1 per 0.2 s once locked)
    er = [v for m in live.of("samples") for _, v in m["er"]]
    ff.js("() => clearInterval(window.__motion)")
    ff.wait_for(
        "() => { const s = window.cardiopaceSensor.stats();"
        " return s.queued + s.inFlight + s.pending === 0; }",
        timeout_s=10,
    )
    stats = ff.js("() => window.cardiopaceSensor.stats()")
    assert stats["dropped"] == 0 and stats["rejected"] == 0, stats
    made = stats["generated"]["acc"]
    assert made >= 0.9 * stream_s * 50, stats
    deadline = time.monotonic() + 10
    while api.get(f"/api/sessions/{sid}")["live"]["received"]["acc"] < made:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert api.get(f"/api/sessions/{sid}")["live"]["received"]["acc"] == made
    live.stop_flag.set()
    live.join(5)
    assert len(er) >= 10, er
    last = np.asarray(er[-5:])
    assert np.all(np.abs(last - CADENCE_HZ) <= 0.05 * CADENCE_HZ), er[-10:]
    ble = ff.js("() => document.body.innerText")
    assert "Bluetooth" in ble
    ff.screenshot(SCREENSHOTS / "firefox-sensor-390x844.png")
    assert ff.console_errors() == []
    api.post(f"/api/sessions/{sid}/stop")
