"""A session that continues (resumed after the server stopped, or taken over in a cluster)
is limited from its last cue, as if it had never stopped.

Each test runs the real runtime on a real SQLite file (``tests/runtime/conftest.py``):
one manager runs the session into its controlled phase and shuts down, which leaves it
``interrupted``; a second manager on the same file resumes it. A runner whose supervisor
and controller started with no previous cue would cue freely: on S1 cycling a resumed H∞
law jumped from 1.17 Hz to the band's top (1.4 Hz) in one tick, and the MPC from 1.19 Hz
too. (The simulated device starts its virtual
subject from rest again on a resume: what a subject who rested during the outage would
give.)
"""

from __future__ import annotations

import asyncio
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.design_worker import WORKER_EXECUTOR
from cardiopace.runtime.start_config import last_cue
from cardiopace.science.controllers import Controller
from cardiopace.science.presets import exercise_spec
from cardiopace.science.registry import make_controller
from cardiopace.science.vo2_control import Vo2ModelController
from cardiopace.store import models as m
from tests.runtime.conftest import create_session, read_log, start_manager
from tests.support.waiting import until

pytestmark = pytest.mark.slow

LO, HI = exercise_spec("cycling").band
STEP, FALL = 0.1, 0.5  # the service's limits in an HR protocol (runtime/session/modes.py)
SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
PHASES = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 1200.0, "target_bpm": 100.0},
]


@dataclass
class Continued:
    """What a run that was interrupted and continued left behind."""

    log: list[dict[str, Any]]
    t0: float  # the session time the second run starts from
    made: list[Controller]  # the first run's controller, then the second run's
    asked: list[tuple[Controller, float, float]]  # (controller, profile time, its ER_T)
    markers: list[tuple[float, str, str]]  # (t, note, author)
    marker_ids: list[int]  # the stored markers' ids
    published: list[dict[str, Any]]  # the "marker" messages on the live bus
    loop_on_stored: bool | None  # the row's loop_on right after the loop call, if any


def _interrupt_and_continue(
    tmp_path: Path, controller: str, how: str, *, loop_off_first: bool = False
) -> Continued:
    """Run to a cue inside the band, stop the process, and continue the session for 6
    ticks in a second manager on the same file: ``how`` = "resume" (a clinician's, after
    a graceful shutdown left it interrupted) or "takeover" (the session left running, as
    a killed process leaves it, and taken over). With ``loop_off_first`` the clinician
    switches the loop off just before the process stops."""
    engine, sm, sid = create_session(
        tmp_path, SIM, controller=controller, phases=PHASES, time_scale=25.0
    )
    out = Continued([], 0.0, [], [], [], [], [], None)

    def factory(name: str) -> Controller:
        c = make_controller(name, executor=WORKER_EXECUTOR)
        update = c.update

        def recorded(hr: float, er: float, t: float) -> float:
            u = update(hr, er, t)
            out.asked.append((c, t, u))
            return u

        c.update = recorded  # type: ignore[method-assign]
        out.made.append(c)
        return c

    def row() -> m.ExerciseSession:
        with sm() as db:
            r = db.get(m.ExerciseSession, sid)
            assert r is not None
            return r

    async def main() -> None:
        bus = Bus(maxsize=100_000)
        first = await start_manager(sm, bus, controller_factory=factory)
        runner = await first.start(sid)

        def mid_band() -> bool:
            cue = runner.cue
            # HR near its target: a free first cue may go either way from here
            return (
                runner.ticks >= 30
                and cue is not None
                and LO + 0.6 < (cue.er_target or 0) < HI - 0.15
            )

        await until(mid_band, 60.0, "a cue mid-band, 30 ticks in")
        if loop_off_first:
            await first.loop(sid, False, "clinician:1")
            # answered once stored: what a process that takes over reads back
            out.loop_on_stored = row().loop_on
        await first.shutdown()
        assert row().state == "interrupted"
        second = await start_manager(sm, bus, controller_factory=factory)
        live = bus.subscribe(live_topic(sid), maxsize=100_000)
        if how == "takeover":
            # as a cluster member finds a session its killed owner left running (this
            # manager has no cluster: its start-up does not look for one)
            with sm() as db:
                db.execute(
                    sa.update(m.ExerciseSession)
                    .where(m.ExerciseSession.id == sid)
                    .values(state="running")
                )
                db.commit()
        runner = await second.start(sid, resume=how == "resume", takeover=how == "takeover")
        out.t0 = runner.clock_start
        await until(lambda: runner.ticks >= 6, 60.0, "6 ticks of the continued run")
        await second.shutdown()
        for _ in range(live.queue.qsize()):
            msg = live.queue.get_nowait()
            if msg.get("type") == "marker":
                out.published.append(msg)

    asyncio.run(main())
    out.log = read_log(sm, sid)
    with sm() as db:
        stored = list(db.scalars(sa.select(m.Marker).where(m.Marker.session_id == sid)))
        out.markers = [(r.t, r.note, r.author) for r in stored]
        out.marker_ids = [r.id for r in stored]
    engine.dispose()
    return out


def _split(run: Continued) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    cued = [r for r in run.log if r["er_target"] is not None]
    before = [r for r in cued if r["t"] <= run.t0 + 1e-9]
    after = [r for r in cued if r["t"] > run.t0 + 1e-9]
    assert before and len(after) >= 3, (len(before), len(after))  # (a loaded machine misses some)
    return before, after


@pytest.mark.parametrize("controller", ["adaptive-hinf", "mpc"])
def test_a_resumed_session_is_limited_from_its_last_cue(tmp_path: Path, controller: str) -> None:
    run = _interrupt_and_continue(tmp_path, controller, "resume")
    before, after = _split(run)
    last = before[-1]["er_target"]
    assert last > LO + 0.6
    # every move, across the interruption too, within the rise and fall limits; nothing
    # here takes HR away (the simulator's belt keeps beating), so no rule may fall faster
    cued = before + after
    for a, b in itertools.pairwise(cued):
        assert b["er_target"] <= a["er_target"] + STEP + 1e-9, (a["t"], b["t"])
        assert b["er_target"] >= a["er_target"] - FALL - 1e-9, (a["t"], b["t"])
    # the resumed run's controller was told the cue in force (it starts from it, and
    # does not update its model from a past it does not know: tests/science/
    # test_controllers.py and test_mpc.py check what it does with it)
    assert len(run.made) == 2, run.made
    first, resumed = (c._ctx for c in run.made)  # type: ignore[attr-defined]
    assert first.er_start is None  # the session started from rest: its first cue was free
    assert resumed.er_start == pytest.approx(last)
    # and the resumed controller itself kept to the limits from it: its first answer
    # needs nothing from the supervisor. (The simulator's subject starts the resumed run
    # from rest, 30 bpm below the target, so both controllers climb; one that started
    # free asked for the band's top at once.)
    own = [u for c, _, u in run.asked if c is run.made[1]]
    assert own and last - FALL - 1e-9 <= own[0] <= last + STEP + 1e-9, (last, own[:3])
    # the timeline says where and how the session went on (the report shows markers)
    mm, ss = divmod(round(run.t0), 60)
    assert run.markers == [
        (
            pytest.approx(run.t0),
            f"Resumed at {mm}:{ss:02d} after an interruption, advisory until the loop is "
            f"on: the cues go on from the last one ({last:.2f} Hz), rate limited from it",
            "system",
        )
    ]
    # and an open session page is told, as it is of a clinician's marker
    (t, note, author), marker_id = run.markers[0], run.marker_ids[0]
    assert run.published == [
        {"type": "marker", "id": marker_id, "t": t, "note": note, "author": author}
    ]
    # a clinician's resume, after an outage of any length, is advisory again until the
    # clinician switches the loop on (the session was created with its loop on)
    assert all(r["delivered"] is True for r in before)
    assert all(r["delivered"] is False for r in after), [r["t"] for r in after]
    # the resumed run continues the tick numbers
    ticks = [r["tick"] for r in run.log]
    assert ticks == sorted(set(ticks))


def test_a_takeover_goes_on_with_the_loop_as_it_was(tmp_path: Path) -> None:
    # a takeover comes seconds later, with no clinician there: the loop stays on. Until
    # this was fixed a loop on from the start (loop_on_at_start) was never stored, and the
    # new owner went on in advisory mode: the subject got no more cues
    run = _interrupt_and_continue(tmp_path, "adaptive-hinf", "takeover")
    before, after = _split(run)
    assert all(r["delivered"] is True for r in before + after)
    for a, b in itertools.pairwise(before + after):
        assert b["er_target"] <= a["er_target"] + STEP + 1e-9, (a["t"], b["t"])
        assert b["er_target"] >= a["er_target"] - FALL - 1e-9, (a["t"], b["t"])
    [(t, note, author)] = run.markers
    mm, ss = divmod(round(run.t0), 60)
    assert t == pytest.approx(run.t0) and author == "system"
    assert note.startswith(f"Taken over at {mm}:{ss:02d} by another server process: ")


def test_a_loop_switched_off_is_stored_before_the_answer(tmp_path: Path) -> None:
    # and a process that takes over then goes on advisory, as the clinician left it
    run = _interrupt_and_continue(tmp_path, "pi", "takeover", loop_off_first=True)
    assert run.loop_on_stored is False
    _, after = _split(run)
    assert all(r["delivered"] is False for r in after)


def test_the_last_cue_passes_over_missed_ticks(tmp_path: Path) -> None:
    engine, sm, sid = create_session(tmp_path, SIM, phases=PHASES)

    def add(tick: int, er: float | None, reason: str | None, phase: str) -> None:
        with sm() as db:
            db.execute(
                sa.insert(m.ControlLogEntry),
                [
                    {
                        "session_id": sid,
                        "tick": tick,
                        "t": 10.0 * tick,
                        "er_target": er,
                        "reason": reason,
                        "phase": phase,
                    }
                ],
            )
            db.commit()

    with sm() as db:
        assert last_cue(db, sid) is None  # nothing logged
    add(11, None, None, "rest")
    with sm() as db:
        assert last_cue(db, sid) is None  # the rest cues no cadence
    add(13, 0.9, "control", "exercise")
    add(14, None, "tick_missed", "exercise")
    add(15, None, "tick_missed", "exercise")
    with sm() as db:
        assert last_cue(db, sid) == pytest.approx(0.9)
    engine.dispose()


VO2_SUBJECT = {"age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}
VO2_PHASES = [
    {"name": "rest", "duration_s": 120.0},
    {"name": "high", "duration_s": 1200.0, "target_vo2": 20.0},
]
VO2_STEP = 0.1  # the service's limit both ways in a VO2 protocol (runtime/session/modes.py)


def test_a_resumed_vo2_session_goes_on_from_its_last_cue(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the VO2 controller is told the cue in force too (Vo2ControlContext.er_start): its
    # own first answer after the resume is rate limited from it. Before, it started from
    # rest, and only the supervisor kept its first cue within the limit
    engine, sm, sid = create_session(
        tmp_path,
        SIM,
        phases=VO2_PHASES,
        protocol="vo2-control",
        subject=VO2_SUBJECT,
        time_scale=25.0,
    )
    answers: list[tuple[Vo2ModelController, float, float]] = []
    update = Vo2ModelController.update

    def recorded(self: Vo2ModelController, *args: Any, **kwargs: Any) -> float:
        u = update(self, *args, **kwargs)
        answers.append((self, args[2], u))
        return u

    monkeypatch.setattr(Vo2ModelController, "update", recorded)
    t0: list[float] = []

    async def main() -> None:
        bus = Bus(maxsize=100_000)
        first = await start_manager(sm, bus)
        runner = await first.start(sid)
        await until(lambda: runner.ticks >= 26, 60.0, "26 ticks")  # 14 into the exercise
        await first.shutdown()
        second = await start_manager(sm, bus)
        runner = await second.start(sid, resume=True)
        t0.append(runner.clock_start)
        await until(lambda: runner.ticks >= 6, 60.0, "6 ticks of the resumed run")
        await second.shutdown()

    asyncio.run(main())
    log = read_log(sm, sid)
    engine.dispose()
    cued = [r for r in log if r["er_target"] is not None]
    before = [r for r in cued if r["t"] <= t0[0] + 1e-9]
    after = [r for r in cued if r["t"] > t0[0] + 1e-9]
    assert len(before) >= 5 and len(after) >= 3, (len(before), len(after))
    last = before[-1]["er_target"]
    for a, b in itertools.pairwise(before + after):
        assert abs(b["er_target"] - a["er_target"]) <= VO2_STEP + 1e-9, (a["t"], b["t"])
    made = list(dict.fromkeys(c for c, _, _ in answers))
    assert len(made) == 2, made  # one controller per run
    own = [u for c, _, u in answers if c is made[1]]
    # the subject starts the resumed run from rest, far below the VO2 target: a free
    # first answer asks for much more
    assert own and abs(own[0] - last) <= VO2_STEP + 1e-9, (last, own[:3])
