"""A session that continues (resumed after the server stopped, or taken over in a cluster)
is limited from its last cue, as if it had never stopped.

Each test runs the real runtime on a real SQLite file (``tests/runtime/conftest.py``):
one manager runs the session into its controlled phase and shuts down, which leaves it
``interrupted``; a second manager on the same file resumes it. Until this was fixed the
new runner's supervisor and controller started with no previous cue, so its first cue
was free: on S1 cycling the resumed H∞ law jumped from 1.17 Hz to the band's top (1.4 Hz)
in one tick, and the MPC from 1.19 Hz too. (The simulated device starts its virtual
subject from rest again on a resume: what a subject who rested during the outage would
give.)
"""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from cardiopace.runtime.bus import Bus
from cardiopace.runtime.manager import SessionManager, _last_cue
from cardiopace.science.controllers import Controller
from cardiopace.science.presets import exercise_spec
from cardiopace.sim.registry import make_controller
from cardiopace.store import models as m
from tests.runtime.conftest import create_session, read_log

pytestmark = pytest.mark.slow

LO, HI = exercise_spec("cycling").band
STEP, FALL = 0.1, 0.5  # the service's limits in an HR protocol (runtime/session.py)
SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
PHASES = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 1200.0, "target_bpm": 100.0},
]


async def _until(cond: Any, timeout_s: float = 60.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not cond():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("timed out")
        await asyncio.sleep(0.02)


markers: list[tuple[float, str, str]] = []  # (t, note, author) of the last run's session


def _interrupt_and_resume(
    tmp_path: Path, controller: str
) -> tuple[list[dict[str, Any]], float, list[Controller], list[tuple[float, float]]]:
    """Run to a cue inside the band, interrupt, resume for 6 ticks. Returns the control
    log, the session time the resumed run starts from, the controllers the runtime made
    (the first run's, then the resumed run's) and every ``(profile time, ER_T)`` a
    controller answered."""
    engine, sm, sid = create_session(
        tmp_path, SIM, controller=controller, phases=PHASES, time_scale=50.0
    )
    resumed_at: list[float] = []
    made: list[Controller] = []
    asked: list[tuple[float, float]] = []  # (profile time, the controller's own ER_T)
    markers.clear()

    def factory(name: str) -> Controller:
        c = make_controller(name)
        update = c.update

        def recorded(hr: float, er: float, t: float) -> float:
            u = update(hr, er, t)
            asked.append((t, u))
            return u

        c.update = recorded  # type: ignore[method-assign]
        made.append(c)
        return c

    async def main() -> None:
        bus = Bus(maxsize=100_000)
        first = SessionManager(sm, bus, controller_factory=factory)
        await first.startup()
        runner = await first.start(sid)

        def high() -> bool:
            cue = runner.cue
            # mid-band, HR near its target: a free first cue may go either way from here
            return (
                runner.ticks >= 30
                and cue is not None
                and LO + 0.6 < (cue.er_target or 0) < HI - 0.15
            )

        await _until(high)
        await first.shutdown()
        second = SessionManager(sm, bus, controller_factory=factory)
        await second.startup()
        with sm() as db:  # the first manager's shutdown left it interrupted
            assert db.get(m.ExerciseSession, sid).state == "interrupted"  # type: ignore[union-attr]
        runner = await second.start(sid, resume=True)
        resumed_at.append(runner.clock_start)
        await _until(lambda: runner.ticks >= 6)
        await second.shutdown()

    asyncio.run(main())
    log = read_log(sm, sid)
    with sm() as db:
        markers.extend(
            (r.t, r.note, r.author)
            for r in db.scalars(sa.select(m.Marker).where(m.Marker.session_id == sid))
        )
    engine.dispose()
    return log, resumed_at[0], made, asked


@pytest.mark.parametrize("controller", ["adaptive-hinf", "mpc"])
def test_a_resumed_session_is_limited_from_its_last_cue(tmp_path: Path, controller: str) -> None:
    log, t0, made, asked = _interrupt_and_resume(tmp_path, controller)
    cued = [r for r in log if r["er_target"] is not None]
    before = [r for r in cued if r["t"] <= t0 + 1e-9]
    after = [r for r in cued if r["t"] > t0 + 1e-9]
    assert before and len(after) >= 3, (len(before), len(after))  # (a loaded machine misses some)
    last = before[-1]["er_target"]
    assert last > LO + 0.6
    # every move, across the interruption too, within the rise and fall limits; nothing
    # here takes HR away (the simulator's belt keeps beating), so no rule may fall faster
    for a, b in itertools.pairwise(cued):
        assert b["er_target"] <= a["er_target"] + STEP + 1e-9, (a["t"], b["t"])
        assert b["er_target"] >= a["er_target"] - FALL - 1e-9, (a["t"], b["t"])
    # the resumed run's controller was told the cue in force (it starts from it, and
    # does not update its model from a past it does not know: tests/science/
    # test_controllers.py and test_mpc.py check what it does with it)
    assert len(made) == 2, made
    first, resumed = (c._ctx for c in made)  # type: ignore[attr-defined]
    assert first.er_start is None  # the session started from rest: its first cue was free
    assert resumed.er_start == pytest.approx(last)
    # and the resumed controller itself kept to the limits from it: its first answer
    # needs nothing from the supervisor. (The simulator's subject starts the resumed run
    # from rest, 30 bpm below the target, so both controllers climb; one that started
    # free asked for the band's top at once.)
    t_prof0 = t0 - PHASES[0]["duration_s"]  # the profile time the resumed run starts at
    own = [u for t, u in asked if t > t_prof0 + 1e-9]
    assert own and last - FALL - 1e-9 <= own[0] <= last + STEP + 1e-9, (last, own[:3])
    # the timeline says where and how the session went on (the report shows markers)
    mm, ss = divmod(round(t0), 60)
    assert markers == [
        (
            pytest.approx(t0),
            f"Resumed at {mm}:{ss:02d} after an interruption: the cues go on from the last "
            f"one ({last:.2f} Hz), rate limited from it",
            "system",
        )
    ]
    # the session was created with its loop on: the resumed run keeps delivering cues
    # (it read the loop's state back; until this was fixed it went on in advisory mode,
    # since a loop on from the start was never stored)
    assert all(r["delivered"] is True for r in cued), [r["t"] for r in cued if not r["delivered"]]
    # the resumed run continues the tick numbers
    ticks = [r["tick"] for r in log]
    assert ticks == sorted(set(ticks))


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
        assert _last_cue(db, sid) is None  # nothing logged
    add(11, None, None, "rest")
    with sm() as db:
        assert _last_cue(db, sid) is None  # the rest cues no cadence
    add(13, 0.9, "control", "exercise")
    add(14, None, "tick_missed", "exercise")
    add(15, None, "tick_missed", "exercise")
    with sm() as db:
        assert _last_cue(db, sid) == pytest.approx(0.9)
    engine.dispose()
