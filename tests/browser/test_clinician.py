"""The clinician pages in a real browser: sign-in, overview, subjects, new session, session.

One real server with two clinicians for the module. The first test walks a whole session
through the pages: sign in (keyboard), create and edit a subject, create a simulated
session (time_scale 30, rest 60 s + 2400 s at 105 bpm, an ``hr-stop`` fault at 500-620 s)
on the new-session page, start it and switch the loop on, watch the HR plot gain points,
add a marker, see the stale banner while the server is frozen (SIGSTOP), see the ``no_hr``
alarm of the fault and acknowledge it, read the overview's tile, stop, and find the session
in the subject's history. The second test signs in the other clinician, whose page shows
"not found" and whose live socket is refused, and then signs out.

Chromium logs every HTTP error response as a console error ("Failed to load resource"),
including the 401 of the sign-in page's ``GET /api/auth/me``. The tests name the errors
they provoke on purpose (:func:`_expected_console`) and then require none other.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
from playwright.sync_api import expect

from tests.browser.conftest import EMAIL, PASSWORD, Watched, watch
from tests.e2e.conftest import Server, create_clinician, free_port, login

pytestmark = pytest.mark.slow

OTHER_EMAIL = "other-clinician@example.org"
OTHER_PASSWORD = "other-" + secrets.token_urlsafe(12)
SUBJECT = "Subject BR-01"
FAULT_START_S = 500.0
FAULT_DURATION_S = 120.0
FREEZE_S = 4.0
# 30, not 60: the server at 60 needs a third of a core, which a loaded 2-core CI machine
# (two other test workers and the browser) did not always give it; it then fell behind
# and the plots waited in vain
TIME_SCALE = 30
# long enough that a loaded machine's slow page work never outlasts it (a CI run found the
# 900-s session of 15 wall seconds finished before the overview's tile was read): the test
# stops it
EXERCISE_S = 2400


@pytest.fixture(scope="module")
def srv(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server whose database holds two clinicians, created before it starts."""
    data_dir: Path = tmp_path_factory.mktemp("clinician-pages")
    create_clinician(data_dir)
    create_clinician(data_dir, OTHER_EMAIL, OTHER_PASSWORD)
    server = Server(data_dir, free_port())
    server.start()
    try:
        yield server
    finally:
        server.stop()


def _expected_console(w: Watched, needle: str, count: int | None = 1) -> None:
    """Take the console errors containing ``needle`` off ``w`` (``count`` of them, or at
    least one when None), failing if they are not there."""
    hits = [e for e in w.console_errors if needle in e]
    if count is None:
        assert hits, (needle, w.console_errors)
    else:
        assert len(hits) == count, (needle, count, w.console_errors)
    w.console_errors[:] = [e for e in w.console_errors if needle not in e]


def _shot(w: Watched, name: str) -> None:
    """A screenshot of the top of the page (clicks may have scrolled it)."""
    w.page.evaluate("() => window.scrollTo(0, 0)")
    w.screenshot(name)


# the session time the live page shows (its "m:ss" facts line), s
_SESSION_T_JS = (
    'document.getElementById("f-time").textContent'
    '.split(":").reduce((acc, part) => acc * 60 + Number(part), 0)'
)


def _hr_points(page: Any) -> int:
    """Measured HR points on the live plot (a second without HR is a null point)."""
    return int(
        page.evaluate(
            "() => document.getElementById('hr-plot').data[0].y.filter(v => v !== null).length"
        )
    )


def _wait_or_say(
    page: Any, what: str, state: Callable[[], Any], expression: str, arg: Any = None
) -> None:
    """``page.wait_for_function(expression, arg)``; on its timeout, fail saying ``what``
    and ``state()`` (the session as the API has it)."""
    try:
        page.wait_for_function(expression, arg=arg, polling=100)
    except PlaywrightTimeoutError:
        raise AssertionError(f"{what}; the session: {state()}") from None


@contextlib.contextmanager
def _frozen(server: Server) -> Iterator[None]:
    """The server process stopped (SIGSTOP) for the block, resumed whatever happens."""
    assert server.proc is not None
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)


def _sign_in_page(w: Watched, server: Server) -> None:
    page = w.page
    page.goto(server.base + "/")
    expect(page.locator("#signin")).to_be_visible()
    expect(page.locator("#site-nav")).to_be_hidden()
    expect(page.locator("#email")).to_be_focused()
    w.screenshot("clinician-signin")

    # a wrong password is refused with a message, and the form stays
    page.keyboard.type(EMAIL)
    page.keyboard.press("Tab")
    page.keyboard.type("not-the-password")
    page.keyboard.press("Enter")
    expect(page.locator("#signin-error")).to_have_text("Incorrect email or password.")
    expect(page.locator("#overview")).to_be_hidden()

    # keyboard only: the email is kept, the password retyped, Enter submits
    page.locator("#password").fill("")
    page.locator("#password").focus()
    page.keyboard.type(PASSWORD)
    page.keyboard.press("Enter")
    expect(page.locator("#overview")).to_be_visible()
    expect(page.locator("#who")).to_have_text(EMAIL)
    expect(page.locator("#signin")).to_be_hidden()
    expect(page.locator("#overview-title")).to_be_focused()
    # the 401 of GET /api/auth/me (nobody signed in yet), then the wrong password's
    _expected_console(w, "status of 401", count=2)


def _create_and_edit_subject(w: Watched, server: Server, api: Any) -> int:
    page = w.page
    page.get_by_role("link", name="Subjects").click()
    expect(page).to_have_url(server.base + "/subjects")
    expect(page.locator("#form-title")).to_have_text("New subject")

    page.fill("#s-name", "   ")
    page.fill("#s-age", "52")
    page.select_option("#s-sex", "female")
    page.fill("#s-mass", "64.5")
    page.fill("#s-height", "166")
    page.click("#save-subject")
    expect(page.locator("#form-error")).to_have_text("Name cannot be blank.")
    # the page's ranges are the server's (it had its own, 5-110 years, and sent 101 on)
    page.fill("#s-name", SUBJECT)
    page.fill("#s-age", "101")
    page.click("#save-subject")
    expect(page.locator("#form-error")).to_have_text(
        "Age must be a whole number from 10 to 100 years, got 101."
    )
    page.fill("#s-age", "52")
    page.fill("#s-height", "231")
    page.click("#save-subject")
    expect(page.locator("#form-error")).to_have_text("Height must be from 100 to 230 cm, got 231.")
    assert api.get("/api/subjects") == []
    page.fill("#s-height", "166")

    page.click("#save-subject")
    row = page.locator("#subjects-body tr", has_text=SUBJECT)
    expect(row).to_have_count(1)
    expect(row).to_contain_text("64.5")
    (subject,) = api.get("/api/subjects")
    assert (subject["name"], subject["age"], subject["sex"]) == (SUBJECT, 52, "female")
    assert (subject["mass_kg"], subject["height_cm"]) == (64.5, 166.0)

    page.get_by_role("button", name=f"Edit {SUBJECT}").click()
    expect(page.locator("#form-title")).to_have_text(f"Edit subject: {SUBJECT}")
    expect(page.locator("#s-mass")).to_have_value("64.5")
    assert (subject["vo2max"], subject["vo2rest"]) == (None, None)  # left empty
    page.fill("#s-mass", "66")
    page.fill("#s-height", "167.5")
    page.fill("#s-vo2max", "120")
    page.click("#save-subject")
    expect(page.locator("#form-error")).to_contain_text(
        "Measured VO2max must be from 10 to 95 ml/min/kg"
    )
    page.fill("#s-vo2max", "41.5")  # measured by a gas analyser
    page.click("#save-subject")
    expect(row).to_contain_text("66.0")
    expect(row).to_contain_text("167.5")
    edited = api.get(f"/api/subjects/{subject['id']}")
    assert (edited["mass_kg"], edited["height_cm"], edited["age"]) == (66.0, 167.5, 52)
    assert (edited["vo2max"], edited["vo2rest"]) == (41.5, None)
    return int(subject["id"])


def _create_session(w: Watched, server: Server, api: Any, subject_id: int) -> int:
    page = w.page
    page.get_by_role("link", name="New session").first.click()
    expect(page).to_have_url(server.base + "/sessions/new")
    page.select_option("#subject", str(subject_id))
    expect(page.locator("#subject-hint")).to_contain_text("52 years")
    page.check("#exercise-rowing")
    expect(page.locator("#band-info")).to_contain_text("0.27–0.666 Hz")
    page.check("#exercise-cycling")
    expect(page.locator("#band-info")).to_contain_text("0.36–1.4 Hz")
    expect(page.locator("#band-state")).to_have_text("The whole band.")
    expect(page.locator("#controller")).to_have_value("adaptive-hinf")

    page.select_option("#preset", "constant")
    expect(page.locator("#phases-body tr")).to_have_count(2)
    expect(page.locator("#protocol-state")).to_contain_text("preset “constant”")
    page.get_by_label("Phase 1 duration (s)").fill("60")
    page.get_by_label("Phase 2 duration (s)").fill(str(EXERCISE_S))
    page.get_by_label("Phase 2 target HR (bpm)").fill("105")
    expect(page.locator("#protocol-state")).to_contain_text("custom")
    expect(page.locator("#phases-total")).to_contain_text(f"{60 + EXERCISE_S} s")

    expect(page.locator("#device-simulated")).to_be_checked()
    page.fill("#time-scale", str(TIME_SCALE))
    page.click("#add-fault")
    page.select_option("[aria-label='Fault 1 kind']", "hr-stop")
    page.get_by_label("Fault 1 start (s)").fill(str(int(FAULT_START_S)))
    page.get_by_label("Fault 1 duration (s)").fill(str(int(FAULT_DURATION_S)))
    _shot(w, "clinician-new-session")

    page.click("#create-session")
    page.wait_for_url(re.compile(r".*/sessions/\d+$"))
    sid = int(page.url.rsplit("/", 1)[1])
    s = api.get(f"/api/sessions/{sid}")
    assert s["state"] == "created"
    assert (s["subject_id"], s["exercise"], s["controller"]) == (
        subject_id,
        "cycling",
        "adaptive-hinf",
    )
    assert s["protocol"] == "custom"
    none = {"target_vo2": None, "er_hz": None, "bit": None}  # an HR protocol's phases
    assert s["phases"] == [
        {"name": "rest", "duration_s": 60.0, "target_bpm": None, **none},
        {"name": "exercise", "duration_s": float(EXERCISE_S), "target_bpm": 105.0, **none},
    ]
    assert s["band"] == [0.36, 1.4]
    return sid


def _page_of(request: Any) -> Any:
    """The page that made ``request``, or None for a new tab's first navigation."""
    try:
        return request.frame.page
    except Exception:  # playwright: "Frame for this navigation request is not available"
        return None


def test_clinician_session_through_the_pages(context: Any, srv: Server) -> None:
    api = login(srv)
    w = watch(context, srv)
    page = w.page
    _sign_in_page(w, srv)
    subject_id = _create_and_edit_subject(w, srv, api)
    sid = _create_session(w, srv, api, subject_id)

    # the live page of a created session
    expect(page.locator("#title")).to_have_text(f"Session {sid}: {SUBJECT}")
    expect(page.locator("#state-chip")).to_have_text("CREATED (NOT STARTED)")
    expect(page.locator("#btn-loop-on")).to_be_disabled()
    expect(page.locator("#conn-status")).to_have_text("live: connected")

    page.click("#btn-start")
    expect(page.locator("#state-chip")).to_have_text("RUNNING", timeout=15_000)
    page.click("#btn-loop-on")
    expect(page.locator("#loop-chip")).to_contain_text("LOOP ON")
    expect(page.locator("#btn-loop-off")).to_be_enabled()
    assert api.get(f"/api/sessions/{sid}")["loop_on"] is True

    # the overview, left open in its own tab: its tile is read later
    overview = watch(context, srv)
    overview.page.goto(srv.base + "/")
    # a hidden tab gets throttled timers and no animation frames: keep the live page in front
    page.bring_to_front()

    # the HR plot has points, a measured HR among them (read once now, again after the
    # freeze; a second without HR is a null point, drawn as a gap)
    page.wait_for_function(
        "() => document.getElementById('hr-plot').data[0].y.some(v => v !== null)", polling=100
    )
    first = _hr_points(page)

    # no live message for 3 s: the stale banner; it clears when data flow again. The
    # session clock runs on meanwhile, so the session comes out of the freeze 120 s later:
    # freezing early leaves the no_hr alarm of the freeze time to clear before the fault.
    banner = page.locator("#stale-banner")
    expect(banner).to_be_hidden()
    t0 = time.monotonic()
    with _frozen(srv):
        expect(banner).to_be_visible(timeout=int(FREEZE_S * 1000))
        assert time.monotonic() - t0 >= 2.5  # not before about 3 s
        expect(banner).to_contain_text("DATA STALE")
        time.sleep(max(0.0, FREEZE_S - (time.monotonic() - t0)))
    expect(banner).to_be_hidden(timeout=10_000)

    # measured HR again after the freeze, and points on the other plots
    def session() -> Any:
        return api.get(f"/api/sessions/{sid}")

    _wait_or_say(
        page,
        "no measured HR after the freeze",
        session,
        "n => document.getElementById('hr-plot').data[0].y.filter(v => v !== null).length > n + 20",
        arg=first,
    )
    assert _hr_points(page) > first + 20
    for plot in ("er-plot", "resp-plot", "params-plot"):
        _wait_or_say(
            page,
            f"{plot} has no points",
            session,
            f"() => document.getElementById('{plot}').data[0].x.length > 0",
        )

    # what follows runs while the session heads for the fault window, at no cost in time
    page.fill("#marker-note", "subject reports leg fatigue")
    page.click("#btn-marker")
    expect(page.locator("#marker-list")).to_contain_text("subject reports leg fatigue")
    assert page.evaluate("() => document.getElementById('hr-plot').layout.shapes.length") == 1
    # a marker put there elsewhere (another tab; the runtime's on a resume) comes over the
    # socket, once, without a reload
    api.post(f"/api/sessions/{sid}/markers", {"note": "ankle strap loose"}, expect=201)
    expect(page.locator("#marker-list")).to_contain_text("ankle strap loose")
    page.wait_for_function("() => document.getElementById('hr-plot').layout.shapes.length === 2")
    expect(page.locator("#marker-list li")).to_have_count(2)
    # a page opened later shows the markers already on the timeline (a resumed session's
    # is put there by the runtime), in the list and on the HR plot
    page.reload()
    page.wait_for_function("() => document.getElementById('hr-plot').layout !== undefined")
    expect(page.locator("#marker-list")).to_contain_text("subject reports leg fatigue")
    expect(page.locator("#marker-list")).to_contain_text("ankle strap loose")
    assert page.evaluate("() => document.getElementById('hr-plot').layout.shapes.length") == 2

    # the overview's tile of this running session: HR against HR_T as a label
    overview.page.bring_to_front()
    tile = overview.page.locator(f"article.tile[data-session-id='{sid}']")
    expect(tile).to_contain_text("RUNNING")
    expect(tile).to_contain_text(SUBJECT)
    expect(tile).to_contain_text("LOOP ON")
    expect(tile.locator(".hr-line .chip")).to_have_text(
        re.compile(r"IN RANGE \(±5\)|ABOVE \+\d+|BELOW −\d+|NO HR")
    )
    expect(tile).to_contain_text("pedals/min")
    overview.screenshot("clinician-overview")
    overview.check()
    overview.page.close()
    page.bring_to_front()

    # the fault window stops the HR stream: a no_hr alarm covers it (raised at its start,
    # or still up from the freeze when HR had not come back by then), priority as text
    handle = page.wait_for_function(
        """([lo, hi]) => {
            const now = """
        + _SESSION_T_JS
        + """;
            const li = [...document.querySelectorAll("#alarm-list li[data-kind='no_hr']")]
                .find(li => {
                    if (li.dataset.alarmId === "" || Number(li.dataset.t) > hi) return false;
                    if (li.dataset.state === "active") return now >= lo + 5;
                    return li.dataset.clearedT !== "" && Number(li.dataset.clearedT) >= lo + 5;
                });
            return li ? li.dataset.alarmId : null;
        }""",
        arg=[FAULT_START_S, FAULT_START_S + FAULT_DURATION_S],
        polling=100,
        timeout=40_000,
    )
    alarm_id = int(handle.json_value())
    fault_item = page.locator(f"#alarm-list li[data-alarm-id='{alarm_id}']")
    expect(fault_item).to_contain_text("MEDIUM")
    expect(fault_item).to_contain_text("no valid HR")
    fault_item.get_by_role("button", name="Acknowledge medium alarm no_hr").click()
    expect(fault_item).to_contain_text("ACKNOWLEDGED")
    _shot(w, "clinician-session")
    # on past the fault window's inside, which the gap check below reads
    page.wait_for_function(
        f"t => {_SESSION_T_JS} >= t",
        arg=FAULT_START_S + FAULT_DURATION_S - 15,
        polling=100,
        timeout=30_000,
    )

    # stop ends the session
    page.click("#btn-stop")
    expect(page.locator("#state-chip")).to_have_text("STOPPED", timeout=15_000)
    stored = {a["id"]: a for a in api.get(f"/api/sessions/{sid}")["alarms"]}
    assert stored[alarm_id]["kind"] == "no_hr"
    assert stored[alarm_id]["acknowledged_at"] is not None
    expect(page.locator("#cue-word")).to_have_text("STOP")
    expect(page.locator("#btn-start")).to_be_disabled()
    expect(page.locator("#btn-stop")).to_be_disabled()
    assert api.get(f"/api/sessions/{sid}")["state"] == "stopped"
    expect(page.locator("#stale-banner")).to_be_hidden()

    # the HR plot shows the fault window as a gap: no HR value inside it (the estimator
    # holds its last value a few seconds, and device time is offset from session time)
    in_fault = page.evaluate(
        """([lo, hi]) => {
            const d = document.getElementById("hr-plot").data[0];
            return d.x.filter((x, i) => x >= lo / 60 && x <= hi / 60 && d.y[i] !== null).length;
        }""",
        [FAULT_START_S + 15, FAULT_START_S + FAULT_DURATION_S - 15],
    )
    assert in_fault == 0

    # the identified model's redesigns are marked; the plots show the last 10 min, or all
    redesigns = int(page.inner_text("#redesigns"))
    assert redesigns >= 1
    assert (
        page.evaluate("() => document.getElementById('params-plot').layout.shapes.length")
        == redesigns
    )
    width = "() => (a => a.range[1] - a.range[0])(document.getElementById('hr-plot').layout.xaxis)"
    assert page.evaluate(width) == pytest.approx(10.0, abs=0.3)
    page.click("#btn-window")
    expect(page.locator("#btn-window")).to_have_attribute("aria-pressed", "true")
    page.wait_for_function(
        "() => document.getElementById('hr-plot').layout.xaxis.autorange === true", polling=100
    )
    # the whole protocol (41 min): the ceiling line spans it
    assert page.evaluate(width) >= (60 + EXERCISE_S) / 60 - 0.1

    # the ended session's reports: the HTML report opens in a new tab, draws its figures
    # from the session's data under its own CSP, and fetches nothing
    expect(page.locator("#reports")).to_be_visible()
    expect(page.locator("#report-pdf")).to_have_attribute("href", f"/api/sessions/{sid}/report.pdf")
    requests: list[tuple[Any, str]] = []
    errors: list[tuple[Any, str]] = []
    # on the context, so that the new tab's first requests and messages are seen too
    context.on("request", lambda r: requests.append((_page_of(r), r.url)))
    context.on("console", lambda m: errors.append((m.page, m.text)) if m.type == "error" else None)
    ceiling_trace = """() => [...document.querySelectorAll('.js-plotly-plot')]
        .flatMap(p => p.data || []).map(t => t.name).find(n => n.startsWith('ceiling'))"""
    # 85 % of HRmax (220 - 52) is 142.8 bpm: the page and the report say so alike (the
    # page rounded it up, the report to even)
    assert page.evaluate(ceiling_trace) == "ceiling 142.8"
    with context.expect_page() as opened:
        page.click("#report-html")
    report = opened.value
    report.wait_for_load_state("load")
    report.wait_for_function(
        "() => [...document.querySelectorAll('.js-plotly-plot')].some(p => (p.data || []).length)",
        timeout=20_000,
    )
    n_hr = report.evaluate(
        """() => {
            const p = [...document.querySelectorAll('.js-plotly-plot')]
                .find(p => (p.data || []).some(t => t.name === 'HR'));
            return p ? p.data.find(t => t.name === 'HR').x.length : 0;
        }"""
    )
    # the session's 1-Hz HR, every stored sample (how many depends on how far the session
    # got before its stop on a busy machine), and not an empty figure
    [(stored_hr,)] = srv.sql("SELECT count(*) FROM hr_samples WHERE session_id = :sid", sid=sid)
    assert n_hr == stored_hr > 0
    expect(report.locator("body")).to_contain_text(SUBJECT)
    assert report.evaluate(ceiling_trace) == "ceiling 142.8"
    expect(report.locator("body")).to_contain_text("142.8 bpm (default 85 % HRmax)")
    # the new tab's navigation comes before its frame exists (no page: None)
    mine = [u for pg, u in requests if pg is report or pg is None]
    assert mine == [f"{srv.base}/api/sessions/{sid}/report.html"], mine  # the page, no more
    assert [t for pg, t in errors if pg is report] == []
    report.close()

    # the subject screen's link and QR code
    page.click("#btn-share")
    expect(page.locator("#share-link")).to_have_attribute("href", re.compile(r"/cue/cps_"))
    expect(page.locator("#share-qr svg")).to_have_count(1)

    # the subject's history lists the stopped session
    page.goto(srv.base + "/subjects")
    page.get_by_role("button", name=f"Sessions of {SUBJECT}").click()
    history = page.locator(f"#history-body tr[data-session-id='{sid}']")
    expect(history).to_contain_text("stopped")
    expect(history).to_contain_text("Cycling")
    expect(history.get_by_role("link", name=f"Session {sid} report, PDF")).to_have_attribute(
        "href", f"/api/sessions/{sid}/report.pdf"
    )
    _shot(w, "clinician-subjects")
    w.check()


def test_an_acknowledgement_survives_a_read_that_was_on_its_way(context: Any, srv: Server) -> None:
    """The page re-reads the session's alarms after a clear or a stop. A read answered
    after an acknowledge, but taken before it, must not take ACKNOWLEDGED off the alarm
    (it did: a loaded CI machine showed the race in the walk-through above)."""
    api = login(srv)
    subject = api.post(
        "/api/subjects",
        {"name": "Ack race", "age": 55, "sex": "female", "mass_kg": 65, "height_cm": 168},
        expect=201,
    )
    device = {
        "kind": "simulated",
        "subject": "S1",
        "time_scale": 20,
        "faults": [{"kind": "hr-stop", "start_s": 5, "duration_s": 1200}],
    }
    sid = api.post(
        "/api/sessions",
        {"subject_id": subject["id"], "exercise": "walking", "device": device},
        expect=201,
    )["id"]
    api.post(f"/api/sessions/{sid}/start")
    deadline = time.monotonic() + 30
    while not api.get(f"/api/sessions/{sid}")["alarms"]:
        assert time.monotonic() < deadline, "no alarm stored within 30 s"
        time.sleep(0.2)

    r = context.request.post(
        srv.base + "/api/auth/login", data={"email": EMAIL, "password": PASSWORD}
    )
    assert r.ok, r.text()
    w = watch(context, srv)
    page = w.page
    page.goto(f"{srv.base}/sessions/{sid}")
    item = page.locator("#alarm-list li[data-kind='no_hr']").first
    expect(item.get_by_role("button", name="Acknowledge medium alarm no_hr")).to_be_visible()

    # hold the page's reads of the session, each fetched from the server when it is made
    held: list[tuple[Any, Any]] = []
    holding = True

    def hold(route: Any) -> None:
        if route.request.method == "GET" and holding:
            held.append((route, route.fetch()))
        else:
            route.continue_()

    page.route(f"{srv.base}/api/sessions/{sid}", hold)
    page.click("#btn-stop")  # the page re-reads the alarms after a stop
    deadline = time.monotonic() + 15
    while not held:
        assert time.monotonic() < deadline, "the page did not re-read the session"
        page.wait_for_timeout(50)
    holding = False
    item.get_by_role("button", name="Acknowledge medium alarm no_hr").click()
    expect(item).to_contain_text("ACKNOWLEDGED")
    assert all(resp.json()["alarms"][0]["acknowledged_at"] is None for _, resp in held)

    # the reads taken before the acknowledge now answer
    for route, resp in held:
        with page.expect_response(lambda r: r.url.endswith(f"/api/sessions/{sid}")):
            route.fulfill(response=resp)
    page.evaluate("() => new Promise(r => setTimeout(r, 100))")
    expect(item).to_contain_text("ACKNOWLEDGED", timeout=1)
    page.unroute(f"{srv.base}/api/sessions/{sid}")
    w.check()


def test_another_clinician_cannot_open_the_session(context: Any, srv: Server) -> None:
    owner = login(srv)
    subject = owner.post(
        "/api/subjects",
        {"name": "Owned", "age": 60, "sex": "male", "mass_kg": 80, "height_cm": 180},
        expect=201,
    )
    session = owner.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "walking",
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 60},
        },
        expect=201,
    )
    sid = session["id"]

    r = context.request.post(
        srv.base + "/api/auth/login", data={"email": OTHER_EMAIL, "password": OTHER_PASSWORD}
    )
    assert r.ok, r.text()
    assert context.request.get(f"{srv.base}/api/sessions/{sid}").status == 404

    w = watch(context, srv)
    page = w.page
    page.goto(f"{srv.base}/sessions/{sid}")
    expect(page.locator("#not-found")).to_be_visible()
    expect(page.locator("#nf-title")).to_have_text("Session not found")
    expect(page.locator("#session-view")).to_be_hidden()
    expect(page.locator("#nf-socket")).to_have_text("The live connection was refused.")
    expect(page.locator("body")).not_to_contain_text("Owned")
    w.screenshot("clinician-not-found")

    # the page's own socket was refused: accepted and closed at once with 4404 (an HTTP
    # 403, as before, reached the page as a console error without a code)
    assert [e for e in w.console_errors if "WebSocket connection" in e] == [], w.console_errors
    _expected_console(w, "status of 404", count=None)

    # nor does the session show on this clinician's overview
    page.goto(srv.base + "/")
    expect(page.locator("#overview")).to_be_visible()
    expect(page.locator("#who")).to_have_text(OTHER_EMAIL)
    expect(page.locator("#no-live")).to_be_visible()
    expect(page.locator(f"[data-session-id='{sid}']")).to_have_count(0)

    # signing out ends the cookie: a clinician page sends the browser to the sign-in form,
    # which returns to that page afterwards
    page.get_by_role("button", name="Sign out").click()
    expect(page.locator("#signin")).to_be_visible()
    page.goto(srv.base + "/subjects")
    page.wait_for_url(re.compile(r".*/\?next=%2Fsubjects$"))
    expect(page.locator("#signin")).to_be_visible()
    page.fill("#email", OTHER_EMAIL)
    page.fill("#password", OTHER_PASSWORD)
    page.click("#signin-submit")
    page.wait_for_url(srv.base + "/subjects")
    expect(page.locator("#no-subjects")).to_be_visible()
    _expected_console(w, "status of 401", count=None)
    w.check()
