"""The safety rules as a live session applies them: the HR ceiling, the subject's stop,
and the log of who switched the loop on and off."""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker
from tests.runtime.conftest import run_session

pytestmark = pytest.mark.slow

SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}


def test_hr_above_the_ceiling_for_10_s_slows_down_with_a_high_alarm(tmp_path: Path) -> None:
    # age 40: HRmax 180 bpm; a ceiling of 90 bpm (50 % HRmax, the lowest the guard rails allow)
    # lies well below the 105 bpm target, so the subject must cross it while following the
    # cues; S1 cycling climbs to 90 bpm about 3 min into the exercise, and the exercise phase
    # lasts 6 min, so a loop slowed by a loaded machine still crosses it with minutes to spare
    ceiling = 90.0
    phases = [
        {"name": "rest", "duration_s": 120.0, "target_bpm": None},
        {"name": "exercise", "duration_s": 360.0, "target_bpm": 105.0},
    ]
    run = run_session(tmp_path, SIM, hr_ceiling_bpm=ceiling, phases=phases)
    assert run.final == "finished"
    raised = [a for a in run.alarms if a["kind"] == "hr_ceiling"]
    assert raised and all(a["priority"] == "high" for a in raised)
    first = min(a["t"] for a in raised)
    slowed = [r for r in run.log if r["t"] > first and r["reason"] == "hr_ceiling"]
    assert slowed and all(r["cue"] == "slow_down" for r in slowed)
    # ER_T falls tick by tick while the alarm holds
    u = [r["er_target"] for r in slowed]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(u))
    # no tick above the ceiling for long goes on cueing by the controller: within every
    # run of consecutive ticks more than 3 bpm above it, the ticks after the first two
    # (the 10-s hold, plus a tick of margin for the HR's latency) are the rule's
    runs: list[list[dict[str, Any]]] = []
    for r in run.log:
        high = r["hr"] is not None and r["hr"] > ceiling + 3.0
        if high and runs and runs[-1] and runs[-1][-1]["tick"] == r["tick"] - 1:
            runs[-1].append(r)
        elif high:
            runs.append([r])
    assert runs  # HR did go well above the ceiling
    late = [r for episode in runs for r in episode[2:]]
    # 10 s at or below the ceiling clear the alarm, and the 10-s hold starts again on the
    # next sample above: the controller may then cue for two ticks (20 s, plus 5 s for the
    # HR's latency)
    cleared = [a["cleared_t"] for a in raised if a.get("cleared_t") is not None]

    def ruled(r: dict[str, Any]) -> bool:
        # any rule but the controller's (hr_ceiling; hr_missing, when a loaded machine
        # stalls the samples: MAINTAIN, never faster), or the controller just after a clear
        return r["reason"] != "control" or any(0.0 <= r["t"] - c <= 25.0 for c in cleared)

    assert late and all(ruled(r) for r in late), [
        (r["t"], r["hr"], r["reason"], cleared) for r in late if not ruled(r)
    ]


def test_the_subjects_stop_ends_cues_at_once_and_is_logged(tmp_path: Path) -> None:
    stop_wall: dict[str, float] = {}

    async def during(runner: Any) -> None:
        await runner.clock.sleep_until(200.0)
        stop_wall["t"] = time.monotonic()
        runner.stop("subject")

    run = run_session(tmp_path, SIM, during=during)
    assert run.final == "stopped"
    stops = [c for c in run.cues if c.get("cue") == "stop"]
    assert stops and stops[0]["er_target"] is None and stops[0]["beep_period_s"] is None
    # the STOP cue went out in the same call (well within the rule's 1 s)
    assert stops[0]["issued_at_unix"] - time.time() < 1.0
    alarm = [a for a in run.alarms if a["kind"] == "stopped"]
    assert alarm and alarm[0]["priority"] == "high" and "subject" in alarm[0]["message"]
    engine = make_engine(f"sqlite:///{tmp_path / 'runtime.db'}")
    with make_sessionmaker(engine)() as db:
        rows = db.execute(
            sa.select(m.AuditLogEntry.who, m.AuditLogEntry.detail).where(
                m.AuditLogEntry.action == "session.stopped"
            )
        ).all()
    engine.dispose()
    assert rows and rows[0][0] == "subject" and rows[0][1]["t"] >= 200.0
    # no cue other than STOP after the stop
    after = [c for c in run.cues if c.get("t", 0) > alarm[0]["t"] and c.get("type") == "cue"]
    assert all(c["cue"] == "stop" for c in after)


def test_loop_on_and_off_are_logged_with_who(tmp_path: Path) -> None:
    async def during(runner: Any) -> None:
        await runner.clock.sleep_until(150.0)
        runner.loop_off("clinician:1")
        await runner.clock.sleep_until(200.0)
        runner.loop_on("clinician:1")
        await asyncio.sleep(0)

    run = run_session(tmp_path, SIM, during=during)
    assert run.final == "finished"
    advisory = [r for r in run.log if 160.0 <= r["t"] < 200.0 and r["cue"] is not None]
    assert advisory and all(r["delivered"] is False for r in advisory)
    # the subject screen saw "advisory" (no cadence) while the loop was off
    adv = [c for c in run.cues if c.get("cue") == "advisory"]
    assert adv and all(c["er_target"] is None for c in adv)
    later = [r for r in run.log if r["t"] > 210.0 and r["cue"] is not None]
    assert later and all(r["delivered"] is True for r in later)
    engine = make_engine(f"sqlite:///{tmp_path / 'runtime.db'}")
    with make_sessionmaker(engine)() as db:
        actions = db.execute(
            sa.select(m.AuditLogEntry.action, m.AuditLogEntry.who).order_by(m.AuditLogEntry.id)
        ).all()
    engine.dispose()
    assert ("session.loop_off", "clinician:1") in actions
    assert ("session.loop_on", "clinician:1") in actions


def test_the_controller_is_told_the_cue_the_rules_gave_instead(tmp_path: Path) -> None:
    # while the HR ceiling overrides the controller (SLOW DOWN), the runtime tells it the
    # ER_T actually cued, so that its memory is what the subject was asked to do
    from cardiopace.science.controllers import Controller, PiController

    class Recording(PiController):
        def __init__(self) -> None:
            super().__init__()
            self.told: list[float] = []

        def applied(self, er_target: float) -> None:
            self.told.append(er_target)
            super().applied(er_target)

    made: list[Recording] = []

    def factory(name: str) -> Controller:
        made.append(Recording())
        return made[-1]

    phases = [
        {"name": "rest", "duration_s": 120.0, "target_bpm": None},
        {"name": "exercise", "duration_s": 360.0, "target_bpm": 105.0},
    ]
    run = run_session(tmp_path, SIM, hr_ceiling_bpm=90.0, phases=phases, controller_factory=factory)
    assert run.final == "finished"
    slowed = [r["er_target"] for r in run.log if r["reason"] == "hr_ceiling"]
    assert slowed, [r["reason"] for r in run.log]
    told = made[-1].told
    # every ceiling tick's cue reached the controller (rate-limit trims may add more)
    assert all(any(abs(u - v) < 1e-12 for v in told) for u in slowed), (slowed, told)
