"""The VO2 and PRBS protocols in the browser, on the clinician's and the subject's pages.

One real server for the module. The first test creates a ``vo2-sbf`` cycling session on
the new-session page (time_scale 60; rest 60 s, high 240 s at 20, low 240 s at
10 ml/min/kg), after the page has refused a VO2 target out of range, starts it and watches
the VO2 plot gain points; at the end the plot holds exactly what the server logged, and
the subject's screen of this session never showed the PRBS lamp. The second test creates
a ``prbs`` session (bits shortened to 20 s) after the page has refused a cadence outside
the band, and follows the lamp of the cue screen: ON and OFF in turn, each time the bit
of the phase the screen names in the table the page sent.

At time_scale 60 a cue arrives six times per wall second: what must agree is read in one
``page.evaluate``, or recorded in the page by a MutationObserver.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import EMAIL, PASSWORD, SCREENSHOTS, Watched, watch
from tests.e2e.conftest import Api, Server, create_clinician, free_port, login

pytestmark = pytest.mark.slow

CYCLING_BAND_HZ = (0.36, 1.4)
COMMANDS = ("speed_up", "slow_down", "maintain")
BIT_S = 20


@pytest.fixture(scope="module")
def srv(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data_dir: Path = tmp_path_factory.mktemp("vo2-pages")
    create_clinician(data_dir)
    server = Server(data_dir, free_port())
    server.start()
    try:
        yield server
    finally:
        server.stop()


def _subject(api: Api, name: str) -> int:
    body = {"name": name, "age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}
    return int(api.post("/api/subjects", body, expect=201)["id"])


def _signed_in(context: Any, server: Server) -> None:
    r = context.request.post(
        server.base + "/api/auth/login", data={"email": EMAIL, "password": PASSWORD}
    )
    assert r.ok, r.text()


def _full_page(w: Watched, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    w.page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)


def _log(api: Api, sid: int) -> list[dict[str, Any]]:
    return list(api.get(f"/api/sessions/{sid}/log?limit=5000")["items"])


def _open_form(w: Watched, server: Server, subject_id: int, preset: str) -> Any:
    page = w.page
    page.goto(f"{server.base}/sessions/new?subject={subject_id}")
    expect(page.locator("#subject")).to_have_value(str(subject_id))
    page.check("#exercise-cycling")
    page.select_option("#preset", preset)
    return page


def _create(page: Any, api: Api) -> tuple[dict[str, Any], int, str]:
    """Create the session with the page's button: the JSON the page POSTed, the new
    session's id (from the live page it goes to) and a cue-screen path for it."""
    with page.expect_request(
        lambda r: r.url.endswith("/api/sessions") and r.method == "POST"
    ) as info:
        page.click("#create-session")
    body = info.value.post_data_json
    # the reply is gone with the navigation: the live page's URL names the session
    page.wait_for_url(re.compile(r".*/sessions/\d+$"))
    sid = int(page.url.rsplit("/", 1)[1])
    cue_url = api.post(f"/api/sessions/{sid}/share-token")["cue_url"]
    return body, sid, "/cue/" + cue_url.rsplit("/cue/", 1)[1]


# the cue screen's lamp, recorded at each change with the phase the screen names
_RECORD_LAMP = """() => {
  const lamp = document.getElementById("lamp");
  const phase = document.getElementById("phase-name");
  const root = document.getElementById("cue");
  window.__lamp = [];
  window.__states = [root.dataset.state];
  const note = () => {
    const rec = {hidden: lamp.hidden, bit: lamp.dataset.bit, root: root.dataset.prbsBit,
                 text: document.getElementById("lamp-text").textContent,
                 phase: phase.textContent, on: lamp.matches('[data-bit="1"]')};
    const last = window.__lamp[window.__lamp.length - 1];
    if (!last || last.bit !== rec.bit || last.phase !== rec.phase || last.hidden !== rec.hidden)
      window.__lamp.push(rec);
  };
  note();
  new MutationObserver(note).observe(lamp, {attributes: true});
  new MutationObserver(note).observe(phase, {childList: true, characterData: true, subtree: true});
  new MutationObserver(() => {
    const s = root.dataset.state;
    if (window.__states[window.__states.length - 1] !== s) window.__states.push(s);
  }).observe(root, {attributes: true, attributeFilter: ["data-state"]});
}"""

_VO2_DATA = """() => {
  const d = document.getElementById("vo2-plot").data;
  const svg = document.querySelector("#vo2-plot .main-svg");
  return {x: d[0].x, est: d[0].y, tx: d[1].x, target: d[1].y,
          hidden: document.getElementById("vo2-card").hidden,
          svg: svg.getBoundingClientRect().width,
          card: document.getElementById("vo2-card").getBoundingClientRect().width};
}"""

# the VO2 plot is drawn once a tick carries VO2: until then its div has no data
_VO2_POINTS = "() => (document.getElementById('vo2-plot').data || [{x: []}])[0].x.length"


def test_vo2_sbf_session_through_the_pages(context: Any, srv: Server) -> None:
    api = login(srv)
    subject_id = _subject(api, "Subject VO2-01")
    _signed_in(context, srv)
    w = watch(context, srv)
    page = _open_form(w, srv, subject_id, "vo2-sbf")

    # the table follows the mode; the HR controller is not used
    expect(page.locator("#target-head")).to_have_text("Target VO2 (ml/min/kg)")
    expect(page.locator("#bit-head")).to_be_hidden()
    expect(page.locator("#phases-body tr")).to_have_count(3)
    expect(page.get_by_label("Phase 2 target VO2 (ml/min/kg)")).to_have_value("20")
    expect(page.locator("#controller")).to_be_disabled()
    expect(page.locator("#controller-note")).to_contain_text("Not used")
    expect(page.locator("#protocol-state")).to_have_text("preset “vo2-sbf”")
    page.select_option("#initial-model", "thesis")
    expect(page.locator("#initial-model-hint")).to_contain_text("thesis's mean models")

    # an HR preset gives the controller back (and its column)
    page.select_option("#preset", "constant")
    expect(page.locator("#target-head")).to_have_text("Target HR (bpm)")
    expect(page.locator("#controller")).to_be_enabled()
    page.select_option("#preset", "vo2-sbf")
    expect(page.locator("#controller")).to_be_disabled()

    page.get_by_label("Phase 1 duration (s)").fill("60")
    page.get_by_label("Phase 2 duration (s)").fill("240")
    page.get_by_label("Phase 3 duration (s)").fill("240")
    expect(page.locator("#protocol-state")).to_have_text(
        "edited table: sent as “vo2-sbf” with these phases"
    )
    page.fill("#time-scale", "60")
    page.check("#loop-at-start")

    # a VO2 target out of 3-80 ml/min/kg is refused before anything is sent
    target = page.get_by_label("Phase 2 target VO2 (ml/min/kg)")
    target.fill("90")
    page.click("#create-session")
    expect(page.locator("#form-error")).to_have_text(
        "Phase 2 (high): VO2 target must be from 3 to 80 ml/min/kg."
    )
    expect(target).to_have_attribute("aria-invalid", "true")
    expect(target).to_be_focused()
    assert api.get("/api/sessions") == []
    _full_page(w, "vo2-new-session-error")
    target.fill("20")
    expect(target).not_to_have_attribute("aria-invalid", "true")

    body, sid, cue_path = _create(page, api)
    # expected: the table above, in the shape the API documents for a vo2 protocol
    assert body["protocol"] == "vo2-sbf"
    assert body["phases"] == [
        {"name": "rest", "duration_s": 60, "target_vo2": None},
        {"name": "high", "duration_s": 240, "target_vo2": 20},
        {"name": "low", "duration_s": 240, "target_vo2": 10},
    ]
    assert "controller" not in body
    assert body["initial_model"] == "thesis"
    assert body["device"]["time_scale"] == 60
    stored = api.get(f"/api/sessions/{sid}")
    assert stored["protocol"] == "vo2-sbf"
    assert [p["target_vo2"] for p in stored["phases"]] == [None, 20.0, 10.0]

    # the subject's screen of this session: opened before the start, never a lamp
    cue = watch(context, srv, width=768, height=1024)
    cue.page.goto(srv.base + cue_path)
    cue.page.wait_for_function(
        "() => document.getElementById('connection').textContent.startsWith('Connected')"
    )
    cue.page.evaluate(_RECORD_LAMP)

    page.bring_to_front()
    expect(page.locator("#state-chip")).to_have_text("CREATED (NOT STARTED)")
    expect(page.locator("#vo2-card")).to_be_hidden()
    expect(page.locator("#f-bit-wrap")).to_be_hidden()
    page.click("#btn-start")
    expect(page.locator("#state-chip")).to_have_text("RUNNING", timeout=15_000)

    # VO2 points arrive and the plot is extended as they do
    page.wait_for_function(
        "() => (document.getElementById('vo2-plot').data || [{y: []}])[0].y.some(Number.isFinite)",
        polling=100,
        timeout=30_000,
    )
    first = page.evaluate(_VO2_DATA)
    # shown, and drawn to its card's width (the card lies in a grid column of ~440 px)
    assert first["hidden"] is False and 200 < first["svg"] <= first["card"], first
    page.wait_for_function(
        f"n => ({_VO2_POINTS})() > n + 5",
        arg=len(first["x"]),
        polling=100,
        timeout=30_000,
    )
    expect(page.locator("#n-vo2")).to_contain_text("ml/min/kg")
    page.locator("#vo2-card").scroll_into_view_if_needed()
    w.screenshot("vo2-session-running")

    expect(page.locator("#state-chip")).to_have_text(re.compile("FINISHED|STOPPED"), timeout=60_000)
    page.wait_for_timeout(600)  # the last flush (every 250 ms)
    shown = page.evaluate(_VO2_DATA)
    log = _log(api, sid)
    # expected: the server's own control log; the page draws one point per tick with a
    # VO2 value (a tick before the first such value is not drawn)
    logged = {round(r["t"] / 60, 9): (r["vo2_est"], r["vo2_target"]) for r in log}
    drawn = {
        round(x, 9): (e, g)
        for x, e, g in zip(shown["x"], shown["est"], shown["target"], strict=True)
    }
    assert shown["x"] == shown["tx"]
    assert drawn, shown
    for x, (est, tgt) in drawn.items():
        assert x in logged, (x, sorted(logged))
        l_est, l_tgt = logged[x]
        assert (est is None) == (l_est is None), (x, est, l_est)
        if est is not None:
            assert est == pytest.approx(l_est, rel=1e-9)
        assert tgt == l_tgt
    first_vo2 = min(x for x, (e, g) in logged.items() if e is not None or g is not None)
    assert sorted(drawn) == sorted(x for x in logged if x >= first_vo2)
    # both phases' targets were drawn, and nothing else
    assert {g for _, g in drawn.values()} - {None} == {20.0, 10.0}
    ests = [e for e, _ in drawn.values() if e is not None]
    assert ests and all(0 < e < 80 for e in ests), ests

    page.click("#btn-window")
    page.locator("#vo2-card").scroll_into_view_if_needed()
    page.wait_for_timeout(400)
    w.screenshot("vo2-session-finished")

    # the cue screen saw commands, and no lamp: this is not a PRBS session
    states = cue.page.evaluate("() => window.__states")
    assert set(states) & {*COMMANDS}, states
    lamp = cue.page.evaluate("() => window.__lamp")
    assert all(r["hidden"] and r["bit"] == "" and r["root"] == "" for r in lamp), lamp
    cue.check()
    w.check()


def test_prbs_session_lamp_on_the_cue_screen(context: Any, srv: Server) -> None:
    api = login(srv)
    subject_id = _subject(api, "Subject PRBS-01")
    _signed_in(context, srv)
    # expected levels: the server's own preset, read independently of the page
    (preset,) = [p for p in api.get("/api/protocols?exercise=cycling") if p["name"] == "prbs"]
    assert preset["mode"] == "prbs"
    w = watch(context, srv)
    page = _open_form(w, srv, subject_id, "prbs")

    expect(page.locator("#target-head")).to_have_text("Cadence (pedals/min)")
    expect(page.locator("#bit-head")).to_be_visible()
    expect(page.locator("#phases-body tr")).to_have_count(len(preset["phases"]))
    expect(page.locator("#controller")).to_be_disabled()
    row2 = preset["phases"][1]
    cadence = page.get_by_label("Phase 2 cadence (pedals/min)")
    # the table shows Hz x 60
    expect(cadence).to_have_value(f"{row2['er_hz'] * 60:g}")
    expect(page.get_by_label("Phase 2 bit")).to_have_value(str(row2["bit"]))

    # the levels are the exercise's: rowing reloads the preset in strokes/min
    (rowing,) = [p for p in api.get("/api/protocols?exercise=rowing") if p["name"] == "prbs"]
    page.check("#exercise-rowing")
    expect(page.locator("#target-head")).to_have_text("Cadence (strokes/min)")
    expect(page.get_by_label("Phase 2 cadence (strokes/min)")).to_have_value(
        f"{round(rowing['phases'][1]['er_hz'] * 60, 2):g}"
    )
    page.check("#exercise-cycling")
    expect(cadence).to_have_value(f"{row2['er_hz'] * 60:g}")

    page.get_by_label("Phase 1 duration (s)").fill("60")
    page.fill("#bit-duration", str(BIT_S))
    page.click("#apply-bit-duration")
    n_bits = len(preset["phases"]) - 1
    expect(page.locator("#phases-total")).to_contain_text(f"{60 + BIT_S * n_bits} s")
    expect(page.locator("#protocol-state")).to_have_text(
        "edited table: sent as “prbs” with these phases"
    )

    # a cadence outside the band (21.6-84 pedals/min for cycling) is refused
    cadence.fill("100")
    page.click("#create-session")
    expect(page.locator("#form-error")).to_have_text(
        f"Phase 2 ({row2['name']}): cadence must be from 21.6 to 84 pedals/min "
        "(the band in force, 0.36–1.4 Hz)."
    )
    expect(cadence).to_have_attribute("aria-invalid", "true")
    assert all(s["subject_id"] != subject_id for s in api.get("/api/sessions"))
    cadence.fill(f"{row2['er_hz'] * 60:g}")
    page.fill("#time-scale", "60")
    page.check("#loop-at-start")
    _full_page(w, "prbs-new-session")

    body, sid, cue_path = _create(page, api)
    # expected: the preset's levels and bits, every bit shortened to BIT_S
    assert body["protocol"] == "prbs"
    assert "controller" not in body
    assert body["phases"][0] == {"name": "rest", "duration_s": 60, "er_hz": None}
    for sent, pre in zip(body["phases"][1:], preset["phases"][1:], strict=True):
        assert sent["name"] == pre["name"] and sent["duration_s"] == BIT_S
        assert sent["bit"] == pre["bit"]
        assert sent["er_hz"] == pytest.approx(pre["er_hz"], abs=1e-12)
    expect(page.locator("#f-bit-wrap")).to_be_visible()  # a PRBS session, by its protocol
    bits = {f"Bit {i}": p["bit"] for i, p in enumerate(body["phases"]) if i > 0}
    assert all(p["name"] == f"bit {i}" for i, p in enumerate(body["phases"]) if i > 0)

    # the live page records the bit it shows (it stays open behind the cue screen)
    page.evaluate(
        """() => {
          const b = document.getElementById("f-bit");
          window.__bits = [];
          new MutationObserver(() => window.__bits.push([b.dataset.bit, b.textContent]))
            .observe(b, {attributes: true, childList: true, subtree: true, characterData: true});
        }"""
    )
    cue = watch(context, srv, width=768, height=1024)
    cp = cue.page
    cp.goto(srv.base + cue_path)
    cp.wait_for_function(
        "() => document.getElementById('connection').textContent.startsWith('Connected')"
    )
    expect(cp.locator("#lamp")).to_be_hidden()
    cp.evaluate(_RECORD_LAMP)
    assert api.post(f"/api/sessions/{sid}/start")["state"] == "running"

    cp.wait_for_function(
        "() => document.getElementById('lamp').dataset.bit === '1'", polling=50, timeout=30_000
    )
    cue.screenshot("prbs-cue-768x1024-on")
    cp.wait_for_function(
        "() => document.getElementById('lamp').dataset.bit === '0'", polling=50, timeout=30_000
    )
    cue.screenshot("prbs-cue-768x1024-off")
    cp.set_viewport_size({"width": 1024, "height": 768})
    cp.wait_for_function(
        "() => document.getElementById('lamp').dataset.bit === '1'", polling=50, timeout=30_000
    )
    cue.screenshot("prbs-cue-1024x768-on")
    cp.wait_for_function(
        "() => document.getElementById('lamp').dataset.bit === '0'", polling=50, timeout=30_000
    )
    cue.screenshot("prbs-cue-1024x768-off")
    # the lamp is a large, visible light in both orientations
    box = cp.locator("#lamp-light").bounding_box()
    assert box is not None and box["width"] >= 60 and box["height"] >= 60, box
    cp.set_viewport_size({"width": 768, "height": 1024})
    box = cp.locator("#lamp-light").bounding_box()
    assert box is not None and box["width"] >= 60, box

    # the subject never sees HR
    text = cp.locator("body").inner_text()
    assert not re.search(r"\bHR\b|bpm|heart", text, re.IGNORECASE), text

    cp.wait_for_function(
        "() => document.getElementById('connection').textContent === 'Session ended'",
        timeout=60_000,
    )
    lamp = cp.evaluate("() => window.__lamp")
    shown = [r for r in lamp if r["bit"] in ("0", "1")]
    # each shown bit is the bit of the phase the screen names, in the table sent
    checked = 0
    for r in shown:
        assert not r["hidden"], r
        assert r["root"] == r["bit"], r
        assert r["on"] is (r["bit"] == "1"), r
        assert r["text"] == ("ON · high pace" if r["bit"] == "1" else "OFF · low pace"), r
        if r["phase"] in bits:
            assert int(r["bit"]) == bits[r["phase"]], (r, bits)
            checked += 1
    changes = sum(1 for a, b in itertools.pairwise(shown) if a["bit"] != b["bit"])
    n_changes = sum(1 for a, b in itertools.pairwise(body["phases"][1:]) if a["bit"] != b["bit"])
    # most of the table's level changes reached the screen (one tick in 333 ms of wall time)
    assert checked >= n_bits // 2 and changes >= n_changes // 2, (checked, changes, lamp)
    assert lamp[0]["hidden"] is True  # hidden before the first bit
    assert lamp[-1]["bit"] == ""  # no level claimed after the end
    cue.screenshot("prbs-cue-768x1024-ended")
    cue.check()

    # the live page: the bit of the last tick, as the server logged it
    page.bring_to_front()
    expect(page.locator("#state-chip")).to_have_text(re.compile("FINISHED|STOPPED"), timeout=30_000)
    # (the final tick, at the end of the protocol, logs no bit: then no bit is shown)
    log = _log(api, sid)
    assert {r["prbs_bit"] for r in log} == {0, 1, None}
    seen = page.evaluate("() => window.__bits")
    texts = {"": "–", "0": "0 · low", "1": "1 · high"}
    assert {bit for bit, _ in seen} >= {"0", "1"}, seen
    # both are written in one go, and the observer runs after it: they always agree
    assert all(texts[bit] == text for bit, text in seen), seen
    last = log[-1]["prbs_bit"]
    expect(page.locator("#f-bit")).to_have_attribute("data-bit", "" if last is None else str(last))
    expect(page.locator("#f-bit")).to_have_text({None: "–", 0: "0 · low", 1: "1 · high"}[last])
    # the VO2 plot shows when the ticks carry a VO2 value, whatever the mode
    vo2_card = expect(page.locator("#vo2-card"))
    if any(r["vo2_est"] is not None or r["vo2_target"] is not None for r in _log(api, sid)):
        vo2_card.to_be_visible()
    else:
        vo2_card.to_be_hidden()
    w.page.evaluate("() => window.scrollTo(0, 0)")
    w.screenshot("prbs-session-finished")
    w.check()
