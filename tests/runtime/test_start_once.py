"""A session starts once: concurrent starts give one runner and conflicts for the rest."""

from __future__ import annotations

import asyncio
from pathlib import Path

from cardiopace.runtime.bus import Bus
from cardiopace.runtime.manager import SessionError
from cardiopace.store import models as m
from tests.runtime.conftest import create_session, start_manager

SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}


def test_concurrent_starts_give_one_runner(tmp_path: Path) -> None:
    """Eight starts at once (two clicks, a retried request) started four runners of one
    session: each stored its own samples and cues, and a stop ended only the last one."""
    engine, sm, sid = create_session(tmp_path, SIM, time_scale=20.0)

    async def main() -> tuple[list[object], int, str, int]:
        mgr = await start_manager(sm, Bus(maxsize=1000))
        try:
            got = await asyncio.gather(*(mgr.start(sid) for _ in range(8)), return_exceptions=True)
            runners = {id(r) for r in got if not isinstance(r, BaseException)}
            final = await mgr.stop(sid, "clinician:1")
            return got, len(runners), final, len(mgr.runners)
        finally:
            await mgr.shutdown()

    got, n_runners, final, left = asyncio.run(main())
    engine.dispose()
    errors = [g for g in got if isinstance(g, BaseException)]
    assert n_runners == 1 and len(errors) == 7, got
    assert all(isinstance(e, SessionError) and e.code == "conflict" for e in errors), errors
    assert (final, left) == ("stopped", 0)


def test_a_stop_at_the_moment_of_a_start_stops_the_session(tmp_path: Path) -> None:
    """A stop sent with a start answered 200, found no runner yet, wrote the session
    stopped, and the starting runner then ran it on, cueing the subject. Now the stop waits
    for the start and stops its runner (or the start finds the session stopped: 409)."""
    engine, sm, sid = create_session(tmp_path, SIM, time_scale=20.0)

    async def main() -> tuple[list[object], int]:
        mgr = await start_manager(sm, Bus(maxsize=1000))
        try:
            got = await asyncio.gather(
                mgr.start(sid), mgr.stop(sid, "clinician:1"), return_exceptions=True
            )
            await asyncio.sleep(0.5)  # 10 session seconds: a runner left would tick
            return got, len(mgr.runners)
        finally:
            await mgr.shutdown()

    got, left = asyncio.run(main())
    with sm() as db:
        state = db.get_one(m.ExerciseSession, sid).state
    engine.dispose()
    assert got[1] == "stopped", got
    assert (left, state) == (0, "stopped"), got
