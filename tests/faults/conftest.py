"""Fault injection between a simulated sensor set and a live session.

:class:`FaultyDevice` wraps the real :class:`~cardiopace.devices.simulated.SimulatedDevice`
(a virtual subject that follows the cues) and corrupts one stream inside a window of
device time, the way a failing sensor or gateway would: it stops, stutters, repeats
time stamps, steps its clock back, holds records and sends them in a burst, or sends
values out of range (those go through the real line-protocol decoder, which turns them
into the transport faults a serial gateway reports).

:func:`run_matrix` runs many such sessions at once in one event loop, with the real
:class:`~cardiopace.runtime.manager.SessionManager`, store writer and bus on one SQLite
file, and returns what each left behind (control log, alarms, raw rows, live messages).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.line_protocol import LineError, parse_line
from cardiopace.devices.samples import AccSample, RespSample, RrSample, Sample
from cardiopace.devices.simulated import SimulatedDevice
from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.manager import SessionManager
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

REST_S = 60.0
EXERCISE_S = 80.0
DURATION_S = REST_S + EXERCISE_S
PHASES = [
    {"name": "rest", "duration_s": REST_S, "target_bpm": None},
    {"name": "exercise", "duration_s": EXERCISE_S, "target_bpm": 105.0},
]
WINDOW = (75.0, 115.0)
"""The fault window on the device clock (which starts with the session): in exercise."""
BACK_S = 20.0
"""How far the device clock steps back during a ``backwards`` fault, s."""
BURST_HOLD_S = 15.0
"""How long a ``burst`` fault holds the stream's records back, s."""
STUTTER = (3.0, 1.5)
"""``stutter``: every 3 s of the window the stream drops out for 1.5 s (below every
missing-data timeout: the rules must not cry wolf, and no data is invented)."""

STREAMS = ("rr", "acc", "resp")
FAULTS = ("stop", "stutter", "repeat", "backwards", "burst", "range")


@dataclass(frozen=True)
class Case:
    """One cell of the fault matrix."""

    stream: str
    fault: str

    @property
    def name(self) -> str:
        return f"{self.stream}-{self.fault}"


def _stream(s: Sample) -> str:
    if isinstance(s, RrSample):
        return "rr"
    if isinstance(s, AccSample):
        return "acc"
    if isinstance(s, RespSample):
        return "resp"
    return "other"


def _bad_line(s: Sample, i: int) -> bytes:
    """A line a broken gateway might send instead of ``s``: not a number, or out of range."""
    if isinstance(s, RrSample):
        return f"RR,{s.t:.3f},{'nan' if i % 2 else '7.5'}".encode()
    if isinstance(s, AccSample):
        return f"ACC,{s.t:.3f},{'inf' if i % 2 else '400.0'},{s.ay:.3f},{s.az:.3f}".encode()
    assert isinstance(s, RespSample)
    return f"RESP,{s.t:.3f},{'nan' if i % 2 else '1e999'}".encode()


def _extreme(s: Sample, i: int) -> Sample:
    """A value a sample record admits but no body makes: an implausible beat, an
    accelerometer pinned at its ±16 g rails, a belt at 1e300 device units."""
    if isinstance(s, RrSample):
        return RrSample(s.t, 0.21)  # 286 bpm: a valid record, an implausible beat
    if isinstance(s, AccSample):
        rail = 156.9 if i % 4 < 2 else -156.9
        return AccSample(s.t, rail, -rail, rail)
    assert isinstance(s, RespSample)
    return RespSample(s.t, 1e300 if i % 4 < 2 else -1e300)


class _FaultSink:
    def __init__(self, sink: SampleSink, case: Case, dev: FaultyDevice) -> None:
        self.sink = sink
        self.case = case
        self.dev = dev
        self.held: list[Sample] = []
        self.n_bad = 0

    def on_fault(self, fault: DeviceFault) -> None:
        self.sink.on_fault(fault)

    def on_samples(self, samples: Sequence[Sample]) -> None:
        case, lo, hi = self.case, WINDOW[0], WINDOW[1]
        out: list[Sample] = []
        faults: list[DeviceFault] = []
        for s in samples:
            if _stream(s) != case.stream or not lo <= s.t < hi:
                if self.held and _stream(s) == case.stream:
                    out.extend(self.held)  # the burst: everything held, at once
                    self.held = []
                out.append(s)
                continue
            f = case.fault
            if f == "stop":
                self.dev.dropped += 1
            elif f == "stutter":
                if (s.t - lo) % STUTTER[0] < STUTTER[1]:
                    self.dev.dropped += 1
                else:
                    out.append(s)
            elif f == "repeat":
                out.extend((s, s))
                self.dev.duplicated += 1
            elif f == "backwards":
                out.append(type(s)(s.t - BACK_S, *_values(s)))
            elif f == "burst":
                if s.t < lo + BURST_HOLD_S:
                    self.held.append(s)
                else:
                    out.extend(self.held)
                    self.held = []
                    out.append(s)
            elif f == "range":
                self.n_bad += 1
                if self.n_bad % 2:
                    rec = parse_line(_bad_line(s, self.n_bad // 2))
                    assert isinstance(rec, LineError), rec
                    kind = "invalid-sample" if "must" in rec.reason else "garbage"
                    faults.append(DeviceFault(kind, f"bad line {rec.raw!r}: {rec.reason}"))
                    self.dev.dropped += 1
                else:
                    out.append(_extreme(s, self.n_bad // 2))
                    self.dev.extreme += 1
            else:  # pragma: no cover - the matrix names every fault
                raise AssertionError(f)
        for fault in faults:
            self.sink.on_fault(fault)
        if out:
            self.sink.on_samples(out)


def _values(s: Sample) -> tuple[float, ...]:
    if isinstance(s, RrSample):
        return (s.rr_s,)
    if isinstance(s, AccSample):
        return (s.ax, s.ay, s.az)
    assert isinstance(s, RespSample)
    return (s.value,)


class FaultyDevice(DeviceClient):
    """The simulator with one stream corrupted in :data:`WINDOW` (see the module docstring)."""

    kind = DeviceKind.SIMULATED

    def __init__(self, case: Case, time_scale: float, seed: int) -> None:
        self.case = case
        self.inner = SimulatedDevice("S1", "cycling", time_scale=time_scale, seed=seed)
        self.dropped = 0
        self.duplicated = 0
        self.extreme = 0

    @property
    def emitted(self) -> dict[str, int]:
        return self.inner.emitted

    async def run(self, sink: SampleSink) -> None:
        await self.inner.run(_FaultSink(sink, self.case, self))

    async def close(self) -> None:
        await self.inner.close()

    def command(self, er_target_hz: float | None, cue: str) -> None:
        self.inner.command(er_target_hz, cue)


@dataclass
class Outcome:
    """What one session of the matrix left behind."""

    case: Case
    final: str
    log: list[dict[str, Any]]
    alarms: list[dict[str, Any]]
    raw: dict[str, list[tuple[int, float, tuple[float, ...]]]]
    """Per stream, the stored rows as (id, t, values) in insertion order."""
    live: list[dict[str, Any]]
    snapshot: dict[str, Any]
    device: FaultyDevice
    extra: dict[str, Any] = field(default_factory=dict)

    def alarms_of(self, kind: str) -> list[dict[str, Any]]:
        return sorted((a for a in self.alarms if a["kind"] == kind), key=lambda a: a["t"])

    def kinds(self) -> set[str]:
        return {a["kind"] for a in self.alarms}


_RAW = {
    "rr": (m.RrSample, ("rr_s",)),
    "acc": (m.AccSample, ("ax", "ay", "az")),
    "resp": (m.RespSample, ("value",)),
    "hr": (m.HrSample, ("bpm",)),
    "er": (m.ErSample, ("er_hz",)),
}


def run_matrix(
    tmp_path: Path, cases: Sequence[Case], *, time_scale: float = 10.0
) -> dict[Case, Outcome]:
    """Run one session per case, all at once, and collect what each stored."""
    url = f"sqlite:///{tmp_path / 'faults.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    sm = make_sessionmaker(engine)
    sids: dict[Case, int] = {}
    with sm() as db:
        c = m.Clinician(email="faults@example.org", password_hash="not-a-login")
        db.add(c)
        db.flush()
        s = m.Subject(owner_id=c.id, name="f", age=40, sex="male", mass_kg=75, height_cm=178)
        db.add(s)
        db.flush()
        for case in cases:
            row = m.ExerciseSession(
                subject_id=s.id,
                owner_id=c.id,
                exercise="cycling",
                protocol="custom",
                controller="pi",
                params={
                    "device": {"kind": "faulty", "case": case.name},
                    "phases": PHASES,
                    "time_scale": time_scale,
                    "loop_on_at_start": True,
                },
            )
            db.add(row)
            db.flush()
            sids[case] = row.id
        db.commit()
    by_name = {case.name: case for case in cases}
    devices: dict[Case, FaultyDevice] = {}

    def factory(config: Mapping[str, Any]) -> DeviceClient:
        case = by_name[config["case"]]
        dev = FaultyDevice(case, time_scale, seed=len(devices) + 1)
        devices[case] = dev
        return dev

    async def main() -> dict[Case, tuple[str, list[dict[str, Any]], dict[str, Any]]]:
        bus = Bus(maxsize=100_000)
        mgr = SessionManager(sm, bus, device_factory=factory)
        await mgr.startup()
        subs = {case: bus.subscribe(live_topic(sid), maxsize=100_000) for case, sid in sids.items()}
        runners = {case: await mgr.start(sid) for case, sid in sids.items()}
        finals = await asyncio.gather(*(mgr.wait(sid) for sid in sids.values()))
        snaps = {case: r.snapshot() for case, r in runners.items()}
        await mgr.shutdown()
        out = {}
        for (case, sub), final in zip(subs.items(), finals, strict=True):
            live = [sub.queue.get_nowait() for _ in range(sub.queue.qsize())]
            out[case] = (final or "", live, snaps[case])
        return out

    results = asyncio.run(main())
    outcomes: dict[Case, Outcome] = {}
    with sm() as db:
        for case, sid in sids.items():
            log = [
                {col.name: getattr(r, col.name) for col in m.ControlLogEntry.__table__.columns}
                for r in db.scalars(
                    sa.select(m.ControlLogEntry)
                    .where(m.ControlLogEntry.session_id == sid)
                    .order_by(m.ControlLogEntry.tick)
                )
            ]
            alarms = [
                {col.name: getattr(r, col.name) for col in m.Alarm.__table__.columns}
                for r in db.scalars(sa.select(m.Alarm).where(m.Alarm.session_id == sid))
            ]
            raw: dict[str, list[tuple[int, float, tuple[float, ...]]]] = {}
            for name, (model, cols) in _RAW.items():
                rows = db.execute(
                    sa.select(model.id, model.t, *(getattr(model, c) for c in cols))
                    .where(model.session_id == sid)
                    .order_by(model.id)
                ).all()
                raw[name] = [(int(r[0]), float(r[1]), tuple(float(x) for x in r[2:])) for r in rows]
            final, live, snap = results[case]
            outcomes[case] = Outcome(case, final, log, alarms, raw, live, snap, devices[case])
    engine.dispose()
    return outcomes


def finite_or_none(x: float | None) -> bool:
    """True for None or a finite number."""
    return x is None or math.isfinite(x)
