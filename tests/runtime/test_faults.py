"""Fault injection on a live session: each fault produces the cue and the alarm
of the safety rules, and the session keeps running to its end.

The simulator's fault windows (:class:`cardiopace.devices.simulated.SimFault`) are on the
device clock, which starts with the session: a window at 180-250 s falls in the exercise
phase of the short protocol (rest 120 s, exercise 240 s at 105 bpm, at time_scale 50).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import pytest

from cardiopace.runtime import design_worker
from cardiopace.science.controllers import Controller
from cardiopace.science.errors import DesignError
from cardiopace.science.hinf import HinfWeights, SynthesisRequest
from cardiopace.science.hinf_control import AdaptiveHinfController
from cardiopace.science.presets import exercise_spec
from tests.runtime.conftest import Run, run_session

pytestmark = pytest.mark.slow

LO, HI = exercise_spec("cycling").band
MID = 0.5 * (LO + HI)
WINDOW = (180.0, 250.0)
LONG = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 360.0, "target_bpm": 105.0},
]
SLACK_S = 5.0
HR_FAULT_SCALE = 25.0
"""The HR and accelerometer faults' time scale: half the others', so that a loaded
machine's stall of the event loop (0.7 s of wall time was seen in CI, 37 session seconds
at time_scale 50) moves their windows' ticks half as far."""


def _sim(fault: str | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
    if fault is not None:
        cfg["faults"] = [{"kind": fault, "start_s": WINDOW[0], "duration_s": WINDOW[1] - WINDOW[0]}]
    return cfg


def _in_window(run: Run, lo_s: float, hi_s: float) -> list[dict[str, Any]]:
    return [r for r in run.log if lo_s <= r["t"] <= hi_s and r["cue"] is not None]


def _common(run: Run, ticks: int = 36) -> None:
    assert run.final == "finished"  # the session kept running to its end
    assert len(run.log) == ticks  # 360 s / 10 s for the short protocol
    u = [r["er_target"] for r in run.log if r["er_target"] is not None]
    assert u and all(LO <= x <= HI for x in u)


@pytest.mark.parametrize(
    ("fault", "alarm", "settle_s"),
    [
        ("hr-stop", "no_hr", 5.0 + 2.0),  # 5 s timeout, then the 1-s watchdog
        ("hr-flat", "flatline", 30.0 + 2.0),  # 30 s of identical HR
        ("hr-jump", "hr_implausible", 2.0),  # 250 bpm is outside 30-230 bpm at once
    ],
)
def test_hr_faults_fall_back_to_maintain_and_alarm(
    tmp_path: Path, fault: str, alarm: str, settle_s: float
) -> None:
    run = run_session(tmp_path, _sim(fault), time_scale=HR_FAULT_SCALE)
    _common(run)
    # the fault's alarm: on a loaded machine a late batch (0.2 s of wall time is 5 session
    # seconds) can raise a short no_hr before the fault too; that one
    # is the rule working, and it is not the one this test times
    raised = [a for a in run.alarms if a["kind"] == alarm and a["t"] >= WINDOW[0]]
    assert raised, run.alarm_kinds()
    first = min(a["t"] for a in raised)
    # raised within the rule's time after the fault began, plus the 1.5-s HR latency and
    # 5 session-seconds of scheduling slack (0.2 s of wall time at HR_FAULT_SCALE on a busy
    # machine: the rule's own latency, 1 s, is in real time)
    assert WINDOW[0] <= first <= WINDOW[0] + settle_s + 1.5 + SLACK_S, first
    assert all(a["priority"] == "medium" for a in raised)
    assert any(a["cleared_t"] is not None and a["cleared_t"] > WINDOW[1] for a in raised)
    # while HR is missing: MAINTAIN at most at the band's midpoint, never SPEED UP. The
    # window's end is on the device clock, which the session maps by the offset of the
    # first batch: on a loaded machine that is off by a few session seconds, so the tick
    # at the window's end may already see the HR back (it did once in CI, at t = 250 s)
    during = _in_window(run, first + 10.0, WINDOW[1] - SLACK_S)
    assert during
    for r in during:
        assert r["cue"] == "maintain" and r["reason"] == "hr_missing"
        assert r["er_target"] <= MID + 1e-12
    # and after it, control resumes
    after = _in_window(run, WINDOW[1] + 40.0, 360.0)
    assert any(r["reason"] == "control" for r in after)


def test_accelerometer_stop_raises_er_missing_and_maintains(tmp_path: Path) -> None:
    run = run_session(tmp_path, _sim("acc-stop"), time_scale=HR_FAULT_SCALE)
    _common(run)
    raised = [a for a in run.alarms if a["kind"] == "er_missing"]
    assert raised and WINDOW[0] <= raised[0]["t"] <= WINDOW[0] + 5.0 + 2.0 + SLACK_S
    assert raised[0]["cleared_t"] is not None
    during = _in_window(run, WINDOW[0] + 20.0, WINDOW[1] - SLACK_S)  # see above
    assert during and all(r["er_est"] is None for r in during)
    # ER unknown: the HAS rule cannot compare, so it never cues SPEED UP
    assert all(r["cue"] == "maintain" for r in during)
    # and neither ER_T nor the metronome runs ahead of a cadence nobody measures: from
    # the last tick with an estimate on, ER_T holds or falls (before, it followed the
    # controller up)
    unknown = [r for r in run.log if r["cue"] is not None and r["er_est"] is None]
    assert {r["tick"] for r in during} <= {r["tick"] for r in unknown}
    for r in unknown:
        before = [x for x in run.log if x["tick"] < r["tick"] and x["cue"] is not None]
        assert before and r["er_target"] <= before[-1]["er_target"] + 1e-12, r
        assert r["reason"] in ("er_missing", "hr_missing", "hr_ceiling"), r
    # (not vacuous: where the cadence is known, the controller's ER_T does rise)
    ramp = [r for r in run.log if r["reason"] == "control"]
    assert any(b["er_target"] > a["er_target"] for a, b in itertools.pairwise(ramp))


class _FailingDesign:
    """A design function whose redesigns raise (the first design, at reset, works)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.calls = 0

    def __call__(self, theta: tuple[float, float, float, float], ts: float, deadline: float) -> Any:
        self.calls += 1
        if self.calls == 1:
            from cardiopace.science.hinf import design_hinf

            return design_hinf(
                theta, ts=ts, deadline_s=deadline, executor=design_worker.WORKER_EXECUTOR
            )
        if self.mode == "raise":
            raise DesignError("injected: synthesis failed")
        # a synthesis that hangs in the real worker until its deadline kills it
        req = SynthesisRequest(theta=theta, ts=ts, weights=HinfWeights(), gamma_backoff=0.01)
        return design_worker.design_via_worker(req, deadline, hang_s=60.0)


@pytest.mark.parametrize("mode", ["raise", "hang"])
def test_failed_redesign_keeps_last_good_controller(tmp_path: Path, mode: str) -> None:
    made: list[AdaptiveHinfController] = []
    # the design worker up before the session: with an injected design function the
    # controller's reset does not start it, and its start-up (python-control's import)
    # inside the first design's 0.5-s deadline would make this a test of that start-up
    design_worker.start_worker()

    def factory(name: str) -> Controller:
        ctrl = AdaptiveHinfController(design_fn=_FailingDesign(mode), deadline_s=0.5)
        made.append(ctrl)
        return ctrl

    runners: list[Any] = []

    async def during(runner: Any) -> None:
        runners.append(runner)

    # two redesigns take 3 + 12 controller updates; a hanging one holds its tick for the
    # 0.5-s deadline (25 session seconds: two ticks missed), and a loaded machine misses
    # more (a CI run had 1 rejected design in the short protocol's 24 exercise ticks): 36
    run = run_session(tmp_path, _sim(), controller_factory=factory, during=during, phases=LONG)
    _common(run, ticks=48)
    # the controller in charge: on a loaded machine the first design (0.5-s deadline)
    # may fail, and the runtime makes another from a fresh controller at the next tick
    ctrl = runners[0].controller
    assert ctrl in made
    assert ctrl.rejected_designs >= 2  # N = 3, then every 12 ticks, over 36 ticks
    reasons = {ev.reason for ev in ctrl.events if not ev.accepted}
    assert any(("injected" in r) if mode == "raise" else ("timed out" in r) for r in reasons)
    rejected = [a for a in run.alarms if a["kind"] == "design_rejected"]
    assert len(rejected) == ctrl.rejected_designs
    assert all(a["priority"] == "low" for a in rejected)
    # the mean-model controller stayed in charge and kept cueing under the control rule.
    # A hanging redesign holds its tick for the 0.5-s design deadline, 25 session seconds
    # at time_scale 50: the ticks it overlaps are missed (skipped, not replayed)
    control = [r for r in run.log if r["reason"] == "control"]
    missed = [r for r in run.log if r["reason"] == "tick_missed" and r["t"] > 120.0]
    assert len(control) >= 12
    assert len(control) + len(missed) >= 20
    assert run.snapshot["rejected_designs"] == ctrl.rejected_designs
