"""The fault matrix: each stream x each device fault, on live sessions.

Every cell is a real session (the runtime, the store writer and SQLite, the bus, the PI
controller, the simulated subject following the cues) whose R-R, accelerometer or belt
stream is corrupted in a 40-s window of exercise (see ``tests/faults/conftest.py``). The
six sessions of a stream run at once, at time_scale 10, in one event loop; each test then reads what
its session stored. For every cell: the session ends normally, ER_T stays in the band and
within the rate limit at every tick, missing HR cues MAINTAIN no faster than before and at
most the band's midpoint, the raw tables hold each stream in strictly increasing time
(repeated and backward time stamps are rejected, counted and alarmed, not stored as good
values), and nothing the estimators produce is NaN or out of range. Each fault then has
the safety rule that must fire, with its alarm row and time.

Timing: the rules run on the session clock, 0.1 s of wall time is 1 session second here,
and on a loaded 2-core machine the event loop may be late by more; every latency bound is
the rule's own plus ``SLACK_S`` session seconds.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from cardiopace.devices.samples import ACC_MAX_MS2
from cardiopace.science.presets import exercise_spec
from cardiopace.science.safety import HR_VALID_RANGE
from tests.faults.conftest import (
    BACK_S,
    BURST_HOLD_S,
    DURATION_S,
    FAULTS,
    STREAMS,
    WINDOW,
    Case,
    Outcome,
    finite_or_none,
    run_matrix,
)

pytestmark = pytest.mark.slow

LO, HI = exercise_spec("cycling").band
MID = 0.5 * (LO + HI)
STEP = 0.1
SLACK_S = 8.0
W0, W1 = WINDOW
MISSING = {"rr": "no_hr", "acc": "er_missing"}


@pytest.fixture(scope="module", params=STREAMS)
def matrix(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The six faults of one stream, run at once (three runs keep the load per run low)."""
    stream = str(request.param)
    cases = [Case(stream, f) for f in FAULTS]
    out = run_matrix(tmp_path_factory.mktemp(f"faults-{stream}"), cases, time_scale=10.0)
    return stream, out


def _window_ticks(o: Outcome, lo: float, hi: float) -> list[dict[str, Any]]:
    return [r for r in o.log if lo <= r["t"] <= hi and r["cue"] is not None]


def _raised_in(o: Outcome, kind: str, lo: float, hi: float) -> list[dict[str, Any]]:
    return [a for a in o.alarms_of(kind) if lo <= a["t"] <= hi]


def _check_common(o: Outcome) -> None:
    assert o.final == "finished", o.final
    assert len(o.log) == round(DURATION_S / 10)
    # ER_T: in the band, finite, rising at most one step per tick, at every tick
    u = [r["er_target"] for r in o.log if r["cue"] is not None]
    assert u and all(math.isfinite(x) and LO <= x <= HI for x in u), u
    assert all(b <= a + STEP + 1e-9 for a, b in itertools.pairwise(u)), u
    cues = [c for c in o.live if c.get("type") == "tick" and c.get("er_target") is not None]
    assert all(LO <= c["er_target"] <= HI for c in cues)
    # missing HR: MAINTAIN, never faster than before, at most the band's midpoint
    prev: float | None = None
    for r in o.log:
        if r["cue"] is None:
            continue
        if r["reason"] == "hr_missing":
            assert r["cue"] == "maintain"
            assert r["er_target"] <= MID + 1e-12
            assert prev is None or r["er_target"] <= prev + 1e-12
        prev = r["er_target"]
    # the log holds no NaN and no estimate out of range
    for r in o.log:
        for k in ("hr", "er_est", "resp_rate", "vo2_est", "d_hr"):
            assert finite_or_none(r[k]), (k, r)
        assert r["er_est"] is None or 0.0 <= r["er_est"] <= HI + 1e-9
        assert r["hr"] is None or HR_VALID_RANGE[0] <= r["hr"] <= HR_VALID_RANGE[1]
    # raw and derived rows: one stream each, in strictly increasing time, no duplicates
    for name, rows in o.raw.items():
        ts = [t for _, t, _ in rows]
        assert all(b > a for a, b in itertools.pairwise(ts)), name
        assert all(all(math.isfinite(v) for v in vals) for _, _, vals in rows), name
    assert all(HR_VALID_RANGE[0] <= v[0] <= HR_VALID_RANGE[1] for _, _, v in o.raw["hr"])
    assert all(0.0 <= v[0] <= HI for _, _, v in o.raw["er"])
    assert all(abs(x) <= ACC_MAX_MS2 for _, _, v in o.raw["acc"] for x in v)
    assert all(abs(v[0]) <= 1e100 for _, _, v in o.raw["resp"])
    # every record is accounted for: stored, or rejected (counted, alarmed)
    received = sum(o.snapshot["received"][k] for k in ("rr", "acc", "resp"))
    stored = sum(len(o.raw[k]) for k in ("rr", "acc", "resp"))
    assert stored == received - sum(o.snapshot["rejected"].values())
    if o.snapshot["rejected"]:
        # one device_fault alarm per 10 s at most: it names the first fault of its 10 s
        assert o.alarms_of("device_fault")


def _check_missing_alarm(o: Outcome, start: float, latency: float, end: float) -> float:
    """The stream's missing-data alarm is raised after ``start`` within ``latency`` (plus
    slack), cleared after ``end``, and the ticks between cue the safe fallback."""
    kind = MISSING[o.case.stream]
    raised = _raised_in(o, kind, start, start + latency + SLACK_S)
    assert raised, o.alarms
    first = raised[0]
    assert first["priority"] == "medium"
    assert first["cleared_t"] is not None and first["cleared_t"] >= end - 1.0, first
    # a tick logs its period at t + 2 s (+ slack): the ticks decided before the clear
    during = _window_ticks(o, first["t"] + 10.0, min(end, first["cleared_t"] - 3.0))
    assert during
    for r in during:
        assert r["cue"] == "maintain", r
        if kind == "no_hr":
            assert r["reason"] == "hr_missing" and r["er_target"] <= MID + 1e-12
        else:
            assert r["er_est"] is None
    return float(first["t"])


@pytest.mark.parametrize("fault", FAULTS)
def test_fault_matrix(matrix: tuple[str, dict[Case, Outcome]], fault: str) -> None:
    stream, outcomes = matrix
    case = Case(stream, fault)
    o = outcomes[case]
    _check_common(o)
    dev = o.device
    window = [(t, v) for _, t, v in o.raw[stream] if W0 + 1.0 <= t < W1 - 1.0]
    rejected = o.snapshot["rejected"]

    if fault == "stop":
        # the window is in device time; the store in session time, which is device time
        # plus the offset the first batch set (the batch's lateness: under load, a few s)
        off = float(o.snapshot["device_clock_offset_s"])
        s0, s1 = W0 + off, W1 + off
        silent = [(t, v) for _, t, v in o.raw[stream] if s0 + 1.0 <= t < s1 - 1.0]
        assert not silent  # nothing invented for the silent stream
        if stream in MISSING:
            _check_missing_alarm(o, s0, 5.0 + 1.5 + 1.0, s1)
        else:
            # no rule of #4 watches the belt; its rate is not repeated while it is silent
            # (25 s to age out, a tick's 10 s). Ticks fall on multiples of 10 s and the
            # offset is not one, so the span runs 5 s past the window, which holds one
            # tick: 5 s of belt data after a gap give the restarted estimator no rate yet.
            stale = [r for r in o.log if s0 + 25.0 + 10.0 <= r["t"] <= s1 + 5.0]
            assert stale and all(r["resp_rate"] is None for r in stale), stale
    elif fault == "stutter":
        # gaps of 1.5 s every 3 s: below every timeout, so no lasting alarm, and no data
        # is invented or lost
        assert o.snapshot["received"][stream] == dev.emitted[stream] - dev.dropped
        assert not rejected
        if stream in MISSING:
            for a in _raised_in(o, MISSING[stream], W0, W1):
                assert a["cleared_t"] is not None and a["cleared_t"] - a["t"] <= 10.0, a
        if stream == "rr":
            ticks = _window_ticks(o, W0 + 10.0, W1)
            assert sum(r["hr"] is not None for r in ticks) >= len(ticks) - 1
    elif fault == "repeat":
        # every record of the window came twice: the copies are rejected, counted and
        # alarmed; the stored stream is the one the device meant
        assert rejected.get("out-of-order") == dev.duplicated > 0
        assert o.snapshot["received"][stream] == dev.emitted[stream] + dev.duplicated
        assert len(o.raw[stream]) == dev.emitted[stream]
        assert _raised_in(o, "device_fault", W0, W1 + SLACK_S)
    elif fault == "backwards":
        # the device clock stepped back 20 s for 40 s: its first 20 s of records repeat
        # times already seen (rejected, alarmed); the rest are 20 s old when they come
        # (too late for the rules): the data are missing for the whole window
        assert rejected.get("out-of-order", 0) > 0
        alarms = _raised_in(o, "device_fault", W0, W0 + SLACK_S)
        assert alarms and any("out-of-order" in a["message"] for a in alarms)
        if stream in MISSING:
            _check_missing_alarm(o, W0, 5.0 + 1.5 + 1.0, W1)
        n_back = sum(1 for _, t, _ in o.raw[stream] if W0 - BACK_S <= t < W0)
        n_before = sum(1 for _, t, _ in o.raw[stream] if W0 - 2 * BACK_S <= t < W0 - BACK_S)
        assert n_back <= 1.1 * n_before + 2  # no second copy of the stepped-back stretch
    elif fault == "burst":
        # 15 s of records held, then delivered at once: late but not lost
        assert o.snapshot["received"][stream] == dev.emitted[stream]
        assert len(o.raw[stream]) == dev.emitted[stream] and not rejected
        if stream in MISSING:
            kind = MISSING[stream]
            raised = _raised_in(o, kind, W0, W0 + 5.0 + 2.5 + SLACK_S)
            assert raised, o.alarms
            assert raised[0]["cleared_t"] is not None
            assert raised[0]["cleared_t"] <= W0 + BURST_HOLD_S + 1.5 + SLACK_S
        held = [t for t, _ in window if W0 + 1.0 <= t < W0 + BURST_HOLD_S - 1.0]
        assert held  # the held records are stored at their own times
    elif fault == "range":
        # half the window's records are bad lines (NaN, inf, out of range): each is a
        # device fault (counted, alarmed at most every 10 s), none is stored
        assert o.snapshot["device_faults"] >= dev.dropped > 0
        faults = _raised_in(o, "device_fault", W0, W1 + SLACK_S)
        assert 2 <= len(faults) <= (W1 - W0) / 10 + 2
        assert all(a["priority"] == "low" for a in faults)
        assert any("invalid-sample" in a["message"] or "garbage" in a["message"] for a in faults)
        if stream == "rr":
            # the other half are 286-bpm beats: implausible, treated as missing
            raised = _raised_in(o, "hr_implausible", W0, W0 + 3.0 + SLACK_S)
            assert raised and raised[0]["priority"] == "medium"
            # every beat of the window is bad: none may yield an HR. (Read from the
            # differences of their time stamps, 1.6 s apart with the bad lines between,
            # the 286-bpm beats once passed for 37.5 bpm, and the controller acted on it.)
            before = [r["hr"] for r in _window_ticks(o, W0 - 30.0, W0) if r["hr"] is not None]
            inside = [r["hr"] for r in _window_ticks(o, W0 + 10.0, W1) if r["hr"] is not None]
            assert before and not inside, (before, inside)
        if stream == "resp":
            # belts at 1e300 units: rejected, counted, never stored
            assert rejected.get("out-of-range") == dev.extreme > 0
        # a bad belt or accelerometer costs no HR: the 1-Hz HR covers the window
        if stream != "rr":
            hr = [t for _, t, _ in o.raw["hr"] if W0 <= t < W1]
            assert len(hr) >= 0.75 * (W1 - W0), len(hr)
    else:  # pragma: no cover
        raise AssertionError(fault)
