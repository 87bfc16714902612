"""End to end, one test per VO2 and PRBS protocol: ``cardiopace serve`` as a subprocess, the
simulator at time_scale 60, the presets as the clinician picks them (25 wall seconds each).

- ``prbs``: the thesis's 20 bits, ER_T at the bit's level, the bit on the cue screen;
- ``vo2-sbf``: VO2_est logged, the SBF words, then a gas-analyser file attached and
  compared, personal models identified, and a next session that starts from them;
- ``vo2-control``: the model-based VO2 controller holds VO2_est near each target.

References: the presets' phase tables (the thesis's bits, levels and targets), the band,
and the ±5 % SBF rule written out here.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

import httpx2
import numpy as np
import pytest

from cardiopace.science.prbs import PRBS_BITS
from cardiopace.science.presets import exercise_spec
from tests.e2e.conftest import Api, Reader, Server, login

pytestmark = pytest.mark.slow

DURATION_S = 1500.0  # every preset here: 5 min rest + 20 min


def _run(server: Server, protocol: str, exercise: str = "cycling") -> tuple[Api, int, Reader]:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": protocol, "age": 35, "sex": "male", "mass_kg": 72.0, "height_cm": 176.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": exercise,
            "protocol": protocol,
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 60},
            "loop_on_at_start": True,
        },
        expect=201,
    )
    sid = created["id"]
    cues = Reader(f"{server.ws_base}/ws/sessions/{sid}/cues?token={created['share_token']}")
    cues.start()
    assert cues.connected.wait(20)
    assert api.post(f"/api/sessions/{sid}/start")["state"] == "running"
    deadline = time.monotonic() + DURATION_S / 60 + 60
    # the runner stores "running" a moment after the start returns: "created" until then
    while api.get(f"/api/sessions/{sid}")["state"] in ("created", "running"):
        assert time.monotonic() < deadline, "the session did not end in time"
        time.sleep(0.5)
    cues.join(10)
    assert api.get(f"/api/sessions/{sid}")["state"] == "finished"
    return api, sid, cues


def _log(api: Api, sid: int) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = api.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")["items"]
    assert len(items) == DURATION_S / 10
    return items


def test_prbs_session(server: Server) -> None:
    api, sid, cues = _run(server, "prbs")
    out = api.get(f"/api/sessions/{sid}")
    assert out["controller"] == "prbs-open-loop"
    assert [p["bit"] for p in out["phases"][1:]] == list(PRBS_BITS)
    items = _log(api, sid)
    low, high = 48 / 60, 60 / 60  # thesis: 48 and 60 pedals/min
    prev = None
    for r in items:
        k = int((r["t"] - 300 - 10) // 60)  # the bit of the logged period (t - 10, t]
        if 0 <= k < 20:
            assert r["prbs_bit"] == PRBS_BITS[k], r
        k_next = int((r["t"] - 300) // 60)  # the bit the tick's cue is for
        if 0 <= k_next < 20 and r["reason"] == "control" and prev is not None:
            # open loop at the bit's level, through the supervisor's rate limit (0.1 Hz per
            # tick from the last ER_T, which a safety fallback may have moved): the level
            # once it is one step away, else one step toward it
            level = high if PRBS_BITS[k_next] else low
            gap = abs(prev - level)
            expected = level if gap <= 0.1 + 1e-9 else prev + 0.1 * np.sign(level - prev)
            assert r["er_target"] == pytest.approx(expected, abs=1e-9), (prev, r)
        if r["er_target"] is not None:
            prev = r["er_target"]
    # Each bit's cues reach its level and hold it. The levels are 0.2 Hz apart, two steps
    # of the rate limit: from the last bit's level a bit's second cue is at its own, and a
    # cue at the level stays there while the bit lasts. A tick the runtime held or skipped
    # (the safety rules on a late batch, on a loaded machine at time_scale 60) may move
    # ER_T; after one, only the exact check above applies.
    window = [r for r in items if 0 <= int((r["t"] - 300) // 60) < 20]
    assert len(window) == 120

    def at(r: dict[str, Any], k: int) -> bool:
        level = high if PRBS_BITS[k] else low
        return r["reason"] == "control" and r["er_target"] == pytest.approx(level, abs=1e-9)

    reached = 0
    for k in range(20):
        ticks = window[6 * k : 6 * (k + 1)]
        for a, b in itertools.pairwise(ticks):
            if at(a, k) and b["reason"] == "control":
                assert at(b, k), (k, a, b)
        before = window[6 * k - 1] if k > 0 else None
        if (
            before is not None
            and at(before, k - 1)
            and all(r["reason"] == "control" for r in ticks[:2])
        ):
            assert at(ticks[1], k), (k, ticks[:2])
            reached += 1
    assert reached >= 10, reached  # the checks ran: most bits began from the last level
    control = [r for r in window if r["reason"] == "control"]
    assert len(control) >= 60, len(control)  # the PRBS law cued most of them
    # the cue screen got the bit with each cue
    bits = [c.get("prbs_bit") for c in cues.of("cue") if c["cue"] != "rest"]
    assert bits and set(bits) == {0, 1}
    # open loop: the cadence the subject rode follows the levels. In the second half of
    # each bit (the simulated human follows a new cue with a lag), the high bits' ER_est
    # exceeds the low bits' by at least half the levels' gap
    late = [r for r in items if r["prbs_bit"] is not None and (r["t"] - 300 - 10) % 60 >= 30]
    er = np.array([r["er_est"] for r in late], dtype=float)
    on = np.array([r["prbs_bit"] for r in late])
    assert np.nanmean(er[on == 1]) - np.nanmean(er[on == 0]) > 0.5 * (high - low)


def _sbf_word(vo2: float, target: float) -> str:
    # thesis, section "Real-time Implementation of Estimation based SBF Control of VO2"
    if vo2 < 0.95 * target:
        return "speed_up"
    if vo2 > 1.05 * target:
        return "slow_down"
    return "maintain"


def _gas_file(items: list[dict[str, Any]], offset_s: float, seed: int = 0) -> str:
    """A breath-by-breath export (``t_s,vo2_ml_min_kg``, analyser clock = session clock +
    offset): breaths every 2.5-3.5 s around the logged VO2_est with 1 ml/min/kg noise."""
    rng = np.random.default_rng(seed)
    t_log = np.array([r["t"] for r in items if r["vo2_est"] is not None], dtype=float)
    v_log = np.array([r["vo2_est"] for r in items if r["vo2_est"] is not None], dtype=float)
    t, lines = t_log[0] - 10 + 1.0, ["t_s,vo2_ml_min_kg"]
    while t < t_log[-1]:
        v = float(np.interp(t, t_log - 5, v_log)) + rng.normal(0, 1.0)
        lines.append(f"{t + offset_s:.2f},{max(v, 0.1):.3f}")
        t += rng.uniform(2.5, 3.5)
    return "\n".join(lines) + "\n"


def test_vo2_sbf_session_then_gas_import_and_personal_models(server: Server) -> None:
    api, sid, _ = _run(server, "vo2-sbf")
    out = api.get(f"/api/sessions/{sid}")
    assert out["controller"] == "vo2-sbf"
    items = _log(api, sid)
    lo, hi = exercise_spec("cycling").band
    words = controlled = 0
    for r in items:
        if r["phase"] == "rest":
            assert r["vo2_est"] is None
            continue
        assert r["vo2_est"] is not None and math.isfinite(r["vo2_est"])
        if r["cue"] is None:
            continue  # the last tick only logs
        assert lo - 1e-9 <= r["er_target"] <= hi + 1e-9
        target = 20.0 if r["t"] - 300 < 600 else 10.0
        if r["reason"] == "control":
            rule = _sbf_word(r["vo2_est"], target)
            assert {rule, r["cue"]} != {"speed_up", "slow_down"}, r
            words += rule == r["cue"]
            controlled += 1
    # of 150 cued ticks, those the rule chose (not a missed tick, not a late batch that
    # left the cadence unknown for a tick: at time_scale 60 a loaded machine has both; a
    # CI run had 57): a third of them, for the agreement to mean something
    assert controlled >= 50 and words >= 2 * controlled / 3, (words, controlled)

    # a gas analyser's file, 30 s ahead of the session clock
    text = _gas_file(items, offset_s=30.0)
    r = httpx2.post(
        f"{server.base}/api/sessions/{sid}/vo2-measurements?t_offset_s=30",
        content=text.encode(),
        headers={"Authorization": f"Bearer {api.token}", "Content-Type": "text/csv"},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    summary = r.json()
    assert summary["breaths"] == len(text.splitlines()) - 1
    comp = summary["comparison"]
    assert comp["n"] >= 110 and comp["rmse"] < 1.5 and comp["fit_pct"] > 70, comp
    grid = api.get(f"/api/sessions/{sid}/vo2-measurements")
    assert len(grid["t"]) == len(grid["vo2"]) and grid["comparison"] == comp
    # a malformed file is a 422 naming the line
    bad = "t_s,vo2_ml_min_kg\n1,10\n2,abc\n"
    r = httpx2.post(
        f"{server.base}/api/sessions/{sid}/vo2-measurements",
        content=bad.encode(),
        headers={"Authorization": f"Bearer {api.token}"},
        timeout=30,
    )
    assert r.status_code == 422 and "line 3" in r.text, r.text
    # the earlier import is intact
    assert api.get(f"/api/sessions/{sid}/vo2-measurements")["comparison"] == comp

    # personal models from the recorded session
    models = api.post(f"/api/sessions/{sid}/identify", expect=201)
    kinds = {m["kind"] for m in models}
    assert kinds == {"hr-arx", "vo2-hammerstein"}, models
    hr_model = next(m for m in models if m["kind"] == "hr-arx")
    assert len(hr_model["params"]["theta"]) == 4 and hr_model["fit"]["static_gain"] > 0
    listed = api.get(f"/api/subjects/{out['subject_id']}/models")
    assert {m["id"] for m in listed} == {m["id"] for m in models}
    # the next session starts from them
    nxt = api.post(
        "/api/sessions",
        {
            "subject_id": out["subject_id"],
            "exercise": "cycling",
            "protocol": "hr-thesis",
            "initial_model": "personal",
        },
        expect=201,
    )
    got = api.get(f"/api/sessions/{nxt['id']}")
    assert got["initial_model"] == "personal"
    assert got["hr_model_id"] == hr_model["id"]
    assert got["vo2_model_id"] == next(m["id"] for m in models if m["kind"] == "vo2-hammerstein")


def test_vo2_control_session(server: Server) -> None:
    api, sid, _ = _run(server, "vo2-control")
    assert api.get(f"/api/sessions/{sid}")["controller"] == "vo2-model"
    items = _log(api, sid)
    lo, hi = exercise_spec("cycling").band
    cued = [r for r in items if r["cue"] is not None and r["phase"] != "rest"]
    assert all(lo - 1e-9 <= r["er_target"] <= hi + 1e-9 for r in cued)
    # the model-based loop holds VO2_est near each target in the phase's second half
    for phase, target, t0 in (("high", 20.0, 300 + 300), ("low", 10.0, 900 + 300)):
        v = [r["vo2_est"] for r in items if t0 < r["t"] <= t0 + 300]
        err = np.sqrt(np.mean((np.array(v) - target) ** 2))
        print(f"\nvo2-control {phase}: RMSE {err:.2f} ml/min/kg over the second half")
        assert err < 0.15 * target, (phase, err)
