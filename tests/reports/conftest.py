"""Sessions for the report tests: real simulated sessions run in-process into real SQLite
files (``tests.runtime.conftest.run_session``), once per test run.

- ``hr``: a short HR protocol (rest 2 min, 4 min at 105 bpm), a clinician's marker added;
- ``vo2``: the ``vo2-sbf`` protocol (rest 2 min, 4 min at 20, 4 min at 10 ml/min/kg) with a
  breath-by-breath gas file attached through ``runtime.measurements.attach_gas_analyser``;
- ``interrupted``: an HR protocol (rest 2 min, 40 min at 105 bpm) whose runner task is
  cancelled at t = 200 s, as a server shutdown does, so the runtime itself marks the session
  ``interrupted``.

The subject is renamed after the run so the report's text layer has a name to look for.
Raw rows are read back with :mod:`sqlite3`, not through the code under test.
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cardiopace.runtime.measurements import attach_gas_analyser
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker
from tests.runtime.conftest import Run, run_session

SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
SUBJECT = {"age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}
NAME = "Ada Testperson"
HR_PHASES = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 240.0, "target_bpm": 105.0},
]
VO2_PHASES = [
    {"name": "rest", "duration_s": 120.0},
    {"name": "high", "duration_s": 240.0, "target_vo2": 20.0},
    {"name": "low", "duration_s": 240.0, "target_vo2": 10.0},
]
INTERRUPT_AT_S = 200.0
# the interrupted session's protocol: long after the interruption, so that a busy machine
# (a stalled event loop) cannot let the session finish before it is interrupted
INTERRUPTED_PHASES = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 2400.0, "target_bpm": 105.0},
]
MARKER = "subject reports mild calf pain"
CHROMIUM = os.environ.get("CARDIOPACE_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("CARDIOPACE_ARTIFACTS", ROOT / "artifacts")) / "reports"


@dataclass
class Case:
    """One recorded session: its SQLite file and what the run left behind."""

    name: str
    path: Path
    run: Run
    sid: int = 1

    @property
    def url(self) -> str:
        return f"sqlite:///{self.path}"

    def rows(self, sql: str, *args: Any) -> list[tuple[Any, ...]]:
        """Raw rows through sqlite3 (independent of the store's models)."""
        con = sqlite3.connect(self.path)
        try:
            return con.execute(sql, args).fetchall()
        finally:
            con.close()

    def db(self) -> Any:
        engine = make_engine(self.url)
        return _Db(engine)


class _Db:
    def __init__(self, engine: Any) -> None:
        self.engine = engine

    def __enter__(self) -> Any:
        self.session = make_sessionmaker(self.engine)()
        return self.session

    def __exit__(self, *exc: object) -> None:
        self.session.close()
        self.engine.dispose()


def _rename(path: Path) -> None:
    con = sqlite3.connect(path)
    con.execute("UPDATE subjects SET name = ?", (NAME,))
    con.commit()
    con.close()


def _gas_text(log: list[dict[str, Any]]) -> str:
    """Breaths every 3 s from 2 min: the logged VO2_est, interpolated, plus a deterministic
    ripple (a known error for the VO2 fit)."""
    t = np.array([r["t"] for r in log if r["vo2_est"] is not None], dtype=float)
    v = np.array([r["vo2_est"] for r in log if r["vo2_est"] is not None], dtype=float)
    lines = ["t,VO2/Kg"]
    for k, tb in enumerate(np.arange(123.0, float(t[-1]), 3.0)):
        value = float(np.interp(tb, t, v)) + 1.5 * math.sin(0.7 * k)
        mm, ss = divmod(int(tb), 60)
        lines.append(f"{mm:02d}:{ss:02d},{max(value, 0.5):.3f}")
    return "\n".join(lines) + "\n"


def _interrupt_during() -> Any:
    async def during(runner: Any) -> None:
        await runner.clock.sleep_until(INTERRUPT_AT_S)
        mine = []
        for task in asyncio.all_tasks():
            coro = task.get_coro()
            frame = getattr(coro, "cr_frame", None)
            if getattr(coro, "__qualname__", "") == "SessionRunner.run" and (
                frame is not None and frame.f_locals.get("self") is runner
            ):
                task.cancel()
                mine.append(task)
        assert mine, "the runner's task was not found"
        await asyncio.gather(*mine, return_exceptions=True)
        await runner.finished.wait()
        for _ in range(3):  # let the manager's done callback forget the task
            await asyncio.sleep(0)

    return during


@pytest.fixture(scope="session")
def cases(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Case]:
    out: dict[str, Case] = {}
    d = tmp_path_factory.mktemp("report_hr")
    run = run_session(d, SIM, phases=HR_PHASES, subject=SUBJECT, time_scale=50)
    assert run.final == "finished"
    path = d / "runtime.db"
    _rename(path)
    con = sqlite3.connect(path)
    con.execute(
        "INSERT INTO markers (session_id, t, note, author) VALUES (1, 250.0, ?, 'clinician:1')",
        (MARKER,),
    )
    con.commit()
    con.close()
    out["hr"] = Case("hr", path, run)

    d = tmp_path_factory.mktemp("report_vo2")
    run = run_session(d, SIM, phases=VO2_PHASES, protocol="vo2-sbf", subject=SUBJECT, time_scale=50)
    assert run.final == "finished"
    path = d / "runtime.db"
    _rename(path)
    engine = make_engine(f"sqlite:///{path}")
    with make_sessionmaker(engine)() as db:
        session = db.get(m.ExerciseSession, 1)
        assert session is not None
        attach_gas_analyser(db, session, _gas_text(run.log))
        db.commit()
    engine.dispose()
    out["vo2"] = Case("vo2", path, run)

    d = tmp_path_factory.mktemp("report_interrupted")
    run = run_session(
        d,
        SIM,
        phases=INTERRUPTED_PHASES,
        subject=SUBJECT,
        time_scale=50,
        during=_interrupt_during(),
    )
    path = d / "runtime.db"
    _rename(path)
    out["interrupted"] = Case("interrupted", path, run)
    (state,) = out["interrupted"].rows("SELECT state FROM sessions WHERE id = 1")[0]
    assert state == "interrupted"
    return out


def require_browser() -> None:
    if Path(CHROMIUM).exists():
        return
    if os.environ.get("CARDIOPACE_REQUIRE_BROWSER") == "1":
        pytest.fail(
            f"chromium is required (CARDIOPACE_REQUIRE_BROWSER=1) but {CHROMIUM} is missing"
        )
    pytest.skip(f"no chromium at {CHROMIUM} (install Debian's chromium)")


@pytest.fixture
def browser() -> Iterator[Any]:
    """A headless chromium; function scope, so that no Playwright loop is alive while the
    PDF renderer (its own Playwright) or ``asyncio.run`` runs. A test that needs ``cases``
    too lists it before ``browser`` (fixtures are set up in that order, so the sessions run
    before the browser's loop exists)."""
    require_browser()
    from playwright.sync_api import sync_playwright

    from cardiopace.reports.pdf import CHROMIUM_ARGS

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()
