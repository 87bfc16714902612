"""Run one session in-process: a real SQLite file, the real runtime, the real simulator."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus, cues_topic, live_topic
from cardiopace.runtime.manager import SessionManager
from cardiopace.science.controllers import Controller
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

SHORT = [
    {"name": "rest", "duration_s": 120.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 240.0, "target_bpm": 105.0},
]


@dataclass
class Run:
    """What a session left behind."""

    final: str
    live: list[dict[str, Any]]
    cues: list[dict[str, Any]]
    log: list[dict[str, Any]]
    alarms: list[dict[str, Any]]
    snapshot: dict[str, Any]

    def alarm_kinds(self) -> set[str]:
        return {a["kind"] for a in self.alarms}

    def ticks(self) -> list[dict[str, Any]]:
        return [x for x in self.live if x.get("type") == "tick"]


def create_session(
    tmp_path: Path,
    device: dict[str, Any],
    *,
    exercise: str = "cycling",
    controller: str = "adaptive-hinf",
    phases: list[dict[str, Any]] | None = None,
    time_scale: float = 50.0,
    hr_ceiling_bpm: float | None = None,
    protocol: str = "custom",
    subject: dict[str, Any] | None = None,
) -> tuple[sa.Engine, sessionmaker[Session], int]:
    """A real SQLite file (``tmp_path/runtime.db``) at the head migration, holding one
    clinician, one subject and one created session: ``(engine, sessionmaker, id)``."""
    url = f"sqlite:///{tmp_path / 'runtime.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    sm = make_sessionmaker(engine)
    with sm() as db:
        c = m.Clinician(email="rt@example.org", password_hash="not-a-login")
        db.add(c)
        db.flush()
        s = m.Subject(
            owner_id=c.id,
            name="rt",
            **(subject or {"age": 40, "sex": "male", "mass_kg": 75, "height_cm": 178}),
        )
        db.add(s)
        db.flush()
        row = m.ExerciseSession(
            subject_id=s.id,
            owner_id=c.id,
            exercise=exercise,
            protocol=protocol,
            controller=controller,
            params={
                "device": device,
                "phases": phases or SHORT,
                "time_scale": time_scale,
                "loop_on_at_start": True,
                "hr_ceiling_bpm": hr_ceiling_bpm,
            },
        )
        db.add(row)
        db.commit()
        sid = row.id
    return engine, sm, sid


def read_log(sm: sessionmaker[Session], sid: int) -> list[dict[str, Any]]:
    """The session's control log, in tick order, one dict per row."""
    with sm() as db:
        return [
            {c.name: getattr(r, c.name) for c in m.ControlLogEntry.__table__.columns}
            for r in db.scalars(
                sa.select(m.ControlLogEntry)
                .where(m.ControlLogEntry.session_id == sid)
                .order_by(m.ControlLogEntry.tick)
            )
        ]


async def start_manager(sm: sessionmaker[Session], bus: Bus, **kw: Any) -> SessionManager:
    """A session manager on the test's SQLite file, started up (``kw``: its options)."""
    mgr = SessionManager(sm, bus, **kw)
    await mgr.startup()
    return mgr


def run_session(
    tmp_path: Path,
    device: dict[str, Any],
    *,
    exercise: str = "cycling",
    controller: str = "adaptive-hinf",
    controller_factory: Callable[[str], Controller] | None = None,
    device_factory: Callable[[Mapping[str, Any]], DeviceClient] | None = None,
    phases: list[dict[str, Any]] | None = None,
    time_scale: float = 50.0,
    during: Callable[[Any], Any] | None = None,
    hr_ceiling_bpm: float | None = None,
    protocol: str = "custom",
    subject: dict[str, Any] | None = None,
) -> Run:
    engine, sm, sid = create_session(
        tmp_path,
        device,
        exercise=exercise,
        controller=controller,
        phases=phases,
        time_scale=time_scale,
        hr_ceiling_bpm=hr_ceiling_bpm,
        protocol=protocol,
        subject=subject,
    )

    async def main() -> tuple[str, list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
        bus = Bus(maxsize=100_000)
        mgr = await start_manager(
            sm, bus, device_factory=device_factory, controller_factory=controller_factory
        )
        live = bus.subscribe(live_topic(sid), maxsize=100_000)
        cues = bus.subscribe(cues_topic(sid), maxsize=100_000)
        runner = await mgr.start(sid)
        if during is not None:
            await during(runner)
        final = await mgr.wait(sid)
        snap = runner.snapshot()
        await mgr.shutdown()
        out_live = [live.queue.get_nowait() for _ in range(live.queue.qsize())]
        out_cues = [cues.queue.get_nowait() for _ in range(cues.queue.qsize())]
        return final or "", out_live, out_cues, snap

    final, live, cues, snap = asyncio.run(main())
    log = read_log(sm, sid)
    with sm() as db:
        alarms = [
            {c.name: getattr(r, c.name) for c in m.Alarm.__table__.columns}
            for r in db.scalars(sa.select(m.Alarm).where(m.Alarm.session_id == sid))
        ]
    engine.dispose()
    return Run(final, live, cues, log, alarms, snap)
