"""Device time to session time: a device clock that restarts (a belt or gateway reboot) is
mapped afresh, with an alarm; a late record is still a late record."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Any

from cardiopace.devices.samples import AccSample, HrSample, RrSample, Sample
from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.clock import SessionClock
from cardiopace.runtime.protocols import get_protocol
from cardiopace.runtime.session import RunnerConfig, SessionRunner
from cardiopace.science.controllers import PiController


class _Device:
    def command(self, er_target_hz: float | None, cue: str) -> None:
        pass


class _Writer:
    async def submit(self, job: Callable[..., Any], *, fence: Any = None, rows: int = 1) -> int:
        return 1


def _rr(t0: float, t1: float) -> list[Sample]:
    n = int((t1 - t0) / 0.6 + 1e-9)
    return [RrSample(t0 + 0.6 * i, 0.6) for i in range(1, n + 1)]


def _acc(t0: float, t1: float) -> list[Sample]:
    n = round((t1 - t0) * 50)
    return [AccSample(t0 + 0.02 * i, 0.0, 0.0, 9.8) for i in range(1, n + 1)]


def _with_runner(steps: Callable[[SessionRunner, list[float]], None]) -> tuple[SessionRunner, Bus]:
    """Run ``steps(runner, now)`` in an event loop; ``now[0]`` is the session clock (s)."""
    bus = Bus(maxsize=10_000)

    async def main() -> SessionRunner:
        r = SessionRunner(
            RunnerConfig(
                session_id=1,
                exercise="cycling",
                protocol=get_protocol("constant"),
                controller="pi",
                age=40,
            ),
            _Device(),  # type: ignore[arg-type]
            writer=_Writer(),  # type: ignore[arg-type]
            bus=bus,
            controller_factory=lambda name: PiController(),
        )
        now = [0.0]
        r.clock = SessionClock(1.0, monotonic=lambda: now[0])
        steps(r, now)
        await asyncio.sleep(0)  # let the alarms' store jobs run
        return r

    return asyncio.run(main()), bus


def _batch(r: SessionRunner, now: list[float], t: float, samples: Sequence[Sample]) -> None:
    now[0] = t
    r.on_samples(samples)


def test_a_device_clock_that_restarts_is_mapped_afresh_with_an_alarm() -> None:
    sub: list[Any] = []

    def steps(r: SessionRunner, now: list[float]) -> None:
        sub.append(r.bus.subscribe(live_topic(1)))
        # the belt's clock reads ~1000 s at the session's start
        _batch(r, now, 30.0, _rr(970.0, 1000.0) + _acc(970.0, 1000.0))
        _batch(r, now, 60.0, _rr(1000.0, 1030.0) + _acc(1000.0, 1030.0))
        # it reboots at session time 65 s: its clock starts again from 0
        _batch(r, now, 80.0, _rr(0.0, 15.0) + _acc(0.0, 15.0))
        _batch(r, now, 90.0, _rr(15.0, 25.0) + _acc(15.0, 25.0))

    r, _ = _with_runner(steps)
    assert r.rejected == {}  # before: every record after the reboot was out of order
    assert len(r._buf.rr) == r.received["rr"] and len(r._buf.acc) == r.received["acc"]
    times = [row["t"] for row in r._buf.rr]
    assert times == sorted(times) and max(times) <= 90.0 + 1e-9
    assert 65.0 < min(t for t in times if t > 60.0) < 66.0  # the reboot's first beat
    q = sub[0].queue
    raised = [x for x in (q.get_nowait() for _ in range(q.qsize())) if x.get("action") == "raised"]
    restart = [a for a in raised if a["kind"] == "device_fault" and "restarted" in a["message"]]
    assert len(restart) == 1 and restart[0]["priority"] == "low"
    assert restart[0]["t"] == 80.0


def test_late_records_are_still_rejected() -> None:
    def steps(r: SessionRunner, now: list[float]) -> None:
        _batch(r, now, 30.0, _rr(970.0, 1000.0) + _acc(970.0, 1000.0))
        # one stale beat on its own: a late record, not a restart
        _batch(r, now, 31.0, [RrSample(980.0, 0.6)])
        # one stream stepped back 20 s while the other goes on (a faulty stream's clock)
        _batch(r, now, 32.0, _rr(982.0, 983.2) + _acc(1000.0, 1002.0))
        # a stale stretch less than 5 s behind: out of order, not a restart
        _batch(r, now, 33.0, _rr(997.0, 999.4))

    r, _ = _with_runner(steps)
    assert r.rejected == {"out-of-order": 1 + 2 + 4}
    assert len(r._buf.rr) == 50 and len(r._buf.acc) == 1500 + 100
    assert r._feed.offset == 30.0 - 1000.0  # never mapped afresh


def test_implausible_direct_hr_is_stored_as_it_came() -> None:
    def steps(r: SessionRunner, now: list[float]) -> None:
        _batch(r, now, 10.0, [HrSample(float(t), 150.0 if t != 5 else 20.0) for t in range(10)])

    r, _ = _with_runner(steps)
    assert [row["bpm"] for row in r._buf.hr].count(20.0) == 1
    assert r.snapshot()["implausible_hr"] == 1


def test_a_record_stamped_far_ahead_is_refused_and_a_clock_set_forward_is_remapped() -> None:
    # Found by an exploratory review: an HR record stamped 1e12 s was taken and stored
    # at that session time, and the report then said the session ran 277,777,777 hours.
    sub: list[Any] = []

    def steps(r: SessionRunner, now: list[float]) -> None:
        sub.append(r.bus.subscribe(live_topic(1)))
        _batch(r, now, 30.0, [HrSample(float(t), 70.0) for t in range(971, 1001)])
        # one garbled time stamp among good ones: that record alone is refused
        _batch(r, now, 31.0, [HrSample(1001.0, 71.0), HrSample(1e12, 72.0)])
        # the device's clock set an hour forward: a whole batch ahead, mapped afresh
        _batch(r, now, 40.0, [HrSample(4610.0 + k, 73.0) for k in range(5)])

    r, _ = _with_runner(steps)
    assert r.rejected == {"in-the-future": 1}
    rows = r._buf.hr
    assert max(row["t"] for row in rows) <= 40.0 + 1e-9
    assert [row["bpm"] for row in rows].count(72.0) == 0
    assert [row["t"] for row in rows if row["bpm"] == 73.0] == [36.0, 37.0, 38.0, 39.0, 40.0]
    q = sub[0].queue
    raised = [x for x in (q.get_nowait() for _ in range(q.qsize())) if x.get("action") == "raised"]
    faults = [a["message"] for a in raised if a["kind"] == "device_fault"]
    assert any("ahead of the session clock" in f for f in faults), faults
    assert any("went forward" in f for f in faults), faults


def test_an_alarm_is_never_cleared_before_it_was_raised() -> None:
    # Found by an exploratory review (at 60x, under load): no_hr raised at 221.8 s by the
    # watchdog, then cleared by an HR record stamped 221.0 s that came late, so the page,
    # the report and the CSV said "3:42 ... cleared 3:41".
    sub: list[Any] = []

    def steps(r: SessionRunner, now: list[float]) -> None:
        sub.append(r.bus.subscribe(live_topic(1)))
        r._alarms.raise_("no_hr", "high", "no HR for 10 s", 221.8)
        r._alarms.clear("no_hr", "HR back", 221.0)

    _with_runner(steps)
    q = sub[0].queue
    msgs = [q.get_nowait() for _ in range(q.qsize())]
    cleared = [x for x in msgs if x.get("action") == "cleared"]
    assert [x["t"] for x in cleared] == [221.8]
