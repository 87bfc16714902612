"""The subject cue screen ``/cue/{share-token}`` in a real chromium, on a live session.

One simulated session (time_scale 20: rest 60 s + exercise 1800 s, 93 s of wall time, which
the test ends with the clinician's stop; the loop on from the start) drives the page
through everything it must show: the commands as ER_T and ER_est differ, the metronome at
1/ER_T, the neutral "waiting for data" when cues go stale (the server is SIGSTOPped for
longer than a cue lives), STOP within 1 s of the clinician's stop, and "Session ended". HR
is never on the page.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import time
from typing import Any

import pytest

from tests.browser.conftest import watch
from tests.e2e.conftest import Server, login

pytestmark = pytest.mark.slow

COMMANDS = ("speed_up", "slow_down", "maintain")
WORDS = {"speed_up": "SPEED UP", "slow_down": "SLOW DOWN", "maintain": "MAINTAIN"}
CYCLING_BAND_HZ = (0.36, 1.4)

# every change of the shown state, recorded in the page (between the test's polls the state
# may change and change back)
_RECORD_STATES = """() => {
  const el = document.getElementById("cue");
  window.__states = [el.dataset.state];
  new MutationObserver(() => {
    const s = el.dataset.state;
    if (window.__states[window.__states.length - 1] !== s) window.__states.push(s);
  }).observe(el, {attributes: true, attributeFilter: ["data-state"]});
}"""

_METRONOME = """() => {
  const m = window.cardiopaceMetronome;
  const el = document.getElementById("cue");
  return {running: m.running, period: m.period, scheduled: m.scheduled, now: m.clock(),
          state: el.dataset.state, er: el.dataset.erTarget, history: window.__er || []};
}"""

# every ER_T the screen shows, stamped on the metronome's clock
_RECORD_ER = """() => {
  const el = document.getElementById("cue");
  const stamp = () => {
    const er = parseFloat(el.dataset.erTarget);
    window.__er.push([window.cardiopaceMetronome.clock(), Number.isFinite(er) ? er : null]);
  };
  window.__er = [];
  stamp();
  new MutationObserver(stamp).observe(el, {attributes: true, attributeFilter: ["data-er-target"]});
}"""

_STATE = "() => document.getElementById('cue').dataset.state"

_NUMBER_AND_CUE = """() => {
  const el = document.getElementById("cue");
  return {state: el.dataset.state, er: el.dataset.erTarget,
          number: document.getElementById("target-number").textContent};
}"""


def _is(states: tuple[str, ...]) -> str:
    names = ", ".join(f"'{s}'" for s in states)
    return f"() => [{names}].includes(document.getElementById('cue').dataset.state)"


def _start_session(server: Server) -> tuple[Any, int, str]:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Cue", "age": 45, "sex": "male", "mass_kg": 78.0, "height_cm": 178.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "protocol": "custom",
            "phases": [
                {"name": "rest", "duration_s": 60, "target_bpm": None},
                {"name": "exercise", "duration_s": 1800, "target_bpm": 105},
            ],
            "controller": "adaptive-hinf",
            # not faster: at time_scale 60 a cue lives 0.25 wall s, and a loaded machine's
            # server late by that much sent the screen to "waiting" and stopped the
            # metronome (a CI run matched 3 clicks in 12 s)
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 20},
            "loop_on_at_start": True,
        },
        expect=201,
    )
    started = api.post(f"/api/sessions/{created['id']}/start")
    assert started["state"] == "running" and started["loop_on"] is True
    return api, int(created["id"]), str(created["share_token"])


def _shown_between(history: list[list[Any]], t0: float, t1: float) -> list[float]:
    """The ER_T values (Hz) the screen showed at some time in [t0, t1]."""
    out = [
        er
        for (t, er), nxt in zip(history, [*history[1:], None], strict=True)
        if t <= t1 and (nxt is None or nxt[0] >= t0) and er is not None
    ]
    return out


def _check_metronome(page: Any) -> None:
    """Check the clicks against 1/ER_T of the cue on screen.

    At time_scale 20, ER_T may move at every tick (2 per wall second, up to 0.1 Hz each)
    while a click comes about once a second. A click is scheduled up to 100 ms ahead
    (later when the page is busy) with the period then in force: the next click is the
    last one plus the new period. So each interval must equal 1/ER_T, within 2 %, of a cue
    the screen showed around that click, or be a click played at once because a shorter
    new period made it due (the click then follows the cue by a few ms). And at every
    poll, the period in force is 1/ER_T of the cue shown.
    """
    page.evaluate(_RECORD_ER)
    matched: dict[float, float] = {}
    played_at_once: dict[float, float] = {}
    deadline = time.monotonic() + 20
    m: dict[str, Any] = {}
    lo, hi = CYCLING_BAND_HZ
    while time.monotonic() < deadline and len(matched) < 5:
        time.sleep(0.1)
        m = page.evaluate(_METRONOME)
        if m["state"] not in COMMANDS:
            continue
        assert m["running"] and m["er"], m
        expected = 1 / float(m["er"])
        assert abs(m["period"] - expected) <= 0.02 * expected, m
        sched, history = m["scheduled"], m["history"]
        for a, b in itertools.pairwise(sched):
            # a period change keeps the phase: no interval is ever shorter than the
            # fastest beat of the band (a restart or a doubled click would be)
            assert 1 / hi * 0.98 <= b - a <= 1 / lo * 1.02, sched
            if b in matched or b in played_at_once or b - 0.3 < history[0][0] or b > m["now"]:
                continue
            shown = _shown_between(history, b - 0.3, b + 0.2)
            # the observer stamps a change after the metronome took it (a few ms late):
            # a change within 50 ms either side of the click made it due
            changes = [t for t, _ in history[1:] if abs(b - t) <= 0.05]
            if any(abs((b - a) * er - 1) <= 0.02 for er in shown):
                matched[b] = b - a
            elif changes:
                played_at_once[b] = b - a
            else:
                raise AssertionError((b - a, shown, m))
    assert len(matched) >= 5, (matched, played_at_once, m)


def test_cue_screen_follows_a_live_session(server: Server, context: Any) -> None:
    api, sid, share = _start_session(server)
    watched = watch(context, server, width=768, height=1024)
    page = watched.page
    page.goto(f"{server.base}/cue/{share}")
    page.evaluate(_RECORD_STATES)
    # one tap starts the sound; the keyboard works as well as a finger
    page.get_by_role("button", name="Tap to start sound").press("Enter")
    page.wait_for_function("() => window.cardiopaceMetronome.sound === true", timeout=5000)
    assert page.get_by_role("button", name=re.compile("Sound on")).is_visible()

    # a command, in words, with the target in the exercise's unit
    page.wait_for_function(_is(COMMANDS), timeout=20000)
    state = page.evaluate(_STATE)
    command = page.locator("#command-text").inner_text()
    assert command in WORDS.values()
    assert page.locator("#target-unit").inner_text() == "pedals/min"
    assert re.fullmatch(r"\d{2,3}", page.locator("#target-number").inner_text())
    assert page.locator("#phase-name").inner_text() == "Exercise"
    assert re.fullmatch(r"\d+:\d\d left", page.locator("#phase-left").inner_text())

    _check_metronome(page)
    # the screen's number is the cue shown, rounded: read both in one evaluate, since at
    # time_scale 20 the cue changes twice per wall second
    shown = page.evaluate(_NUMBER_AND_CUE)
    if shown["state"] in COMMANDS:
        assert abs(int(shown["number"]) - float(shown["er"]) * 60) <= 1.0, shown

    # the subject never sees HR
    text = page.locator("body").inner_text()
    assert not re.search(r"\bHR\b|bpm|heart", text, re.IGNORECASE), text

    watched.screenshot("cue-768x1024-portrait")
    page.set_viewport_size({"width": 1024, "height": 768})
    page.wait_for_function(_is(COMMANDS), timeout=5000)
    watched.screenshot("cue-1024x768-landscape")
    page.set_viewport_size({"width": 1280, "height": 800})
    page.wait_for_function(_is(COMMANDS), timeout=5000)
    watched.screenshot("cue-1280x800")
    page.set_viewport_size({"width": 768, "height": 1024})

    # no cue for longer than a cue lives (15 session s = 0.75 wall s here): waiting for
    # data, silent; then cues again
    assert server.proc is not None
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        page.wait_for_function(_is(("waiting",)), timeout=3000)
        waiting = page.evaluate(_METRONOME)
        assert waiting["running"] is False and waiting["er"] == ""
        assert page.locator("#command-text").inner_text() == "Waiting for data"
        assert page.locator("#target-number").inner_text() == "–"
        watched.screenshot("cue-768x1024-waiting")
        time.sleep(1.0)
        assert page.evaluate(_STATE) == "waiting"
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
    page.wait_for_function(_is(COMMANDS), timeout=10000)

    # the command changed as ER_T and ER_est differed
    states = page.evaluate("() => window.__states")
    commands = [s for s in states if s in COMMANDS]
    assert len(set(commands)) >= 2, states
    assert state in commands

    # the clinician's stop reaches the screen within 1 s
    t_stop = time.time()
    assert api.post(f"/api/sessions/{sid}/stop")["state"] in ("stopped", "running")
    page.wait_for_function(_is(("stop",)), timeout=5000)
    changed_at = int(page.evaluate("() => document.getElementById('cue').dataset.changedAt"))
    assert changed_at / 1000 - t_stop < 1.0, changed_at / 1000 - t_stop
    assert page.locator("#command-text").inner_text() == "STOP"
    page.wait_for_function(
        "() => document.getElementById('connection').textContent === 'Session ended'",
        timeout=10000,
    )
    assert page.evaluate(_STATE) == "stop"  # STOP holds after the end
    assert "Session ended" in page.locator("#command-detail").inner_text()
    assert page.evaluate("() => window.cardiopaceMetronome.running") is False
    watched.screenshot("cue-768x1024-stop")
    watched.check()


def test_cue_screen_with_a_bad_token_says_the_link_does_not_work(
    server: Server, context: Any
) -> None:
    watched = watch(context, server, width=768, height=1024)
    page = watched.page
    page.goto(f"{server.base}/cue/cps_not-a-token")
    # the server accepts the handshake and closes at once with 4401: the screen says the
    # link does not work, and stops trying. (Before, the refusal was an HTTP 403, which a
    # browser reports without a code: the screen said "Cannot connect" and retried for
    # ever, found by an exploratory review.)
    page.wait_for_function(_is(("invalid",)), timeout=10000)
    assert page.locator("#command-text").inner_text() == "This link does not work"
    assert page.locator("#connection").inner_text() == "Not connected: the link is not valid"
    assert page.evaluate("() => window.cardiopaceMetronome.running") is False
    watched.check()  # and no console error


def test_cue_screen_waits_for_the_start_and_shows_the_end(server: Server, context: Any) -> None:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Short", "age": 60, "sex": "female", "mass_kg": 70.0, "height_cm": 160.0},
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
                {"name": "exercise", "duration_s": 120, "target_bpm": 100},
            ],
            "device": {"kind": "simulated", "subject": "S2", "time_scale": 60},
        },
        expect=201,
    )
    watched = watch(context, server, width=1024, height=768)
    page = watched.page
    page.goto(f"{server.base}/cue/{created['share_token']}")
    # the session is not running yet: a neutral screen that says so
    page.wait_for_function(
        "() => document.getElementById('connection').textContent"
        " === 'Connected · waiting for the session to start'",
        timeout=10000,
    )
    assert page.evaluate(_STATE) == "waiting"
    page.evaluate(_RECORD_STATES)
    api.post(f"/api/sessions/{created['id']}/start")
    # advisory (the loop is off): the subject is told to wait for the clinician, then the
    # protocol runs out
    page.wait_for_function(_is(("ended",)), timeout=20000)
    states = page.evaluate("() => window.__states")
    assert "rest" in states and "advisory" in states, states
    assert not set(states) & {*COMMANDS, "stop"}, states
    assert page.locator("#command-text").inner_text() == "Session ended"
    assert page.locator("#target-number").inner_text() == "–"
    assert page.locator("#target-unit").inner_text() == "strokes/min"
    assert page.evaluate("() => window.cardiopaceMetronome.running") is False
    watched.screenshot("cue-1024x768-ended")
    watched.check()


# a metronome on the page clock (no sound), stalled for 0.7 s of busy main thread
_STALL = """async () => {
  const { Metronome } = await import("/static/js/metronome.js");
  const m = new Metronome();
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  m.setPeriod(0.5);
  await sleep(1300);
  const before = m.scheduled.slice();
  const t0 = performance.now();
  while (performance.now() - t0 < 700) { /* a busy tablet */ }
  const stallEnd = m.now();
  await sleep(1200);
  const after = m.scheduled.slice();
  m.stop();
  return { before, after, stallEnd };
}"""


def test_the_metronome_keeps_its_phase_through_a_stall(server: Server, context: Any) -> None:
    """After the main thread stalls for longer than the look-ahead, the clicks the stall
    missed are skipped, not played in a burst, and the beat comes back on its old phase
    (a restart would put it anywhere: the subject kept pedalling through the gap)."""
    page = context.new_page()
    # any page of the origin will do (the module's own text: no app, no console noise
    # but the favicon's 404); a throw in the module fails the evaluate
    page.goto(f"{server.base}/static/js/metronome.js")
    r = page.evaluate(_STALL)
    before, after, stall_end = r["before"], r["after"], r["stallEnd"]
    assert len(before) >= 2 and len(after) >= 2, r
    period = 0.5
    for a, b in itertools.pairwise(after):
        assert abs(b - a - period) < 1e-6, after
    # nothing of the gap is played late: the first click after it is still ahead of it
    assert after[0] >= stall_end, r
    # on the old phase: a whole number of periods after the last click before the stall
    gap = (after[0] - before[-1]) / period
    assert gap >= 2 and abs(gap - round(gap)) < 1e-6, r
