"""The control tick's own safety on a live session: ticks held up are skipped, not
replayed; HR too sparse for the 10-s mean is missing; the first controller design may
fail or be late; the control log survives store failures and a shutdown.

Each test runs the real runtime on a real SQLite file (``tests/runtime/conftest.py``), at
time_scale 50: 0.2 s of wall time per 10-s tick.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import sqlalchemy as sa

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.samples import HrSample, RrSample, Sample
from cardiopace.devices.simulated import SimulatedDevice
from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.start_config import last_cue
from cardiopace.science.controllers import ControlContext, Controller, PiController
from cardiopace.science.errors import DesignError
from cardiopace.science.presets import exercise_spec
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head
from tests.runtime.conftest import (
    SHORT,
    Run,
    create_session,
    read_log,
    run_session,
    start_manager,
)

pytestmark = pytest.mark.slow

LO, HI = exercise_spec("cycling").band
STEP = 0.1
SCALE = 50.0
SPARSE_SCALE = 25.0
"""The sparse-HR test's time scale: half the others', so that a loaded machine's stall of
the event loop (0.7 s of wall time was seen in CI) moves its ticks half as far against
the 5-s gaps it times."""
TICK = 10.0  # s, the control tick
SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}


def _cues(run: Run) -> list[dict[str, Any]]:
    return sorted(
        (c for c in run.cues if c.get("type") == "cue" and c.get("er_target") is not None),
        key=lambda c: c["issued_at_unix"],
    )


def _alarms(run: Run, kind: str) -> list[dict[str, Any]]:
    return sorted((a for a in run.alarms if a["kind"] == kind), key=lambda a: a["t"])


# --- ticks held up are skipped, not replayed ---------------------------------------------


class _SlowOnce:
    """Asks for 0.5 Hz, then for the band's top; the update at ``t_prof = 50 s`` takes 1 s
    of wall time (50 session seconds, five ticks), within the 5-s controller deadline."""

    name = "slow-once"

    def __init__(self) -> None:
        self.calls: list[float] = []

    def reset(self, context: ControlContext) -> None:
        pass

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        self.calls.append(t)
        if abs(t - 50.0) < 1e-6:
            time.sleep(1.0)
        return 0.5 if t < 50.0 else HI


_C = TypeVar("_C", bound=Controller)


def _recording(make: Callable[[], _C]) -> tuple[list[_C], Callable[[str], Controller]]:
    """A controller factory for the runtime that keeps every controller it made."""
    made: list[_C] = []

    def factory(name: str) -> Controller:
        made.append(make())
        return made[-1]

    return made, factory


def _check_no_burst(run: Run) -> None:
    cues = _cues(run)
    assert len(cues) > 10
    for a, b in itertools.pairwise(cues):
        # one rate-limited step per tick run, and never two ticks at once: before the fix
        # the ticks missed ran back to back (within a few ms), one step each
        assert b["er_target"] <= a["er_target"] + STEP + 1e-9, (a, b)
        assert b["issued_at_unix"] - a["issued_at_unix"] >= 0.05, (a["t"], b["t"])


def test_a_tick_held_up_by_the_controller_skips_the_ticks_it_missed(tmp_path: Path) -> None:
    made, factory = _recording(_SlowOnce)
    run = run_session(tmp_path, SIM, controller_factory=factory)
    assert run.final == "finished"
    assert len(run.log) == 36  # every tick has its row, the missed ones too
    _check_no_burst(run)
    missed = [r for r in run.log if r["reason"] == "tick_missed"]
    assert all(r["cue"] is None and r["er_target"] is None for r in missed)
    assert run.snapshot["ticks_missed"] == len(missed)
    # the controller's stall (t = 170 s) misses the ticks after it; a loaded machine may
    # stall the loop elsewhere too (a CI run missed 3 ticks of the rest that way): those
    # are skipped and logged the same, but this test is about the controller's
    ours = [r for r in missed if r["t"] > 170.0]
    assert len(ours) >= 3, [(r["t"], r["reason"]) for r in run.log]
    # their periods' HR is logged (a loaded machine's records may come too late for a
    # period's mean, and a run tick then logs none either)
    assert any(r["hr"] is not None for r in ours), ours
    # at most one controller step per tick run, none for a missed tick
    ctrl = made[0]
    run_ticks = [r for r in run.log if r["cue"] is not None]
    assert len(ctrl.calls) == len(run_ticks)
    assert not {r["t"] - 120.0 for r in missed} & set(ctrl.calls)
    alarms = [a for a in _alarms(run, "ticks_missed") if a["t"] >= 170.0]
    assert alarms and alarms[0]["priority"] == "medium"
    assert alarms[0]["cleared_t"] is not None


class _BottomTopBottom:
    """Asks for the band's lower edge until ``t_prof = 30 s``, then for its top until
    ``t_prof = 170 s``, then for its lower edge again."""

    name = "bottom-top-bottom"

    def __init__(self) -> None:
        self.context: ControlContext | None = None

    def reset(self, context: ControlContext) -> None:
        self.context = context

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        return HI if 30.0 <= t < 170.0 else LO


def test_in_an_hr_protocol_the_cue_rises_by_a_step_and_falls_by_more(tmp_path: Path) -> None:
    # the service's rate limit: a rise of STEP per tick, a fall of 0.5 Hz (slowing down is
    # the safe direction), in the controller's context and in the supervisor alike
    fall = 0.5
    made, factory = _recording(_BottomTopBottom)
    run = run_session(tmp_path, SIM, controller_factory=factory)
    assert run.final == "finished"
    ctx = made[-1].context
    assert ctx is not None
    assert ctx.max_step_hz == STEP and ctx.max_fall_hz == fall
    u = [c["er_target"] for c in _cues(run)]
    moves = np.diff(u)
    # the climb: one step per tick (to the top in 11 ticks, unless ticks are missed)
    assert 0 < np.max(moves) <= STEP + 1e-9, u
    assert max(u) > LO + 2 * fall, u
    # the way down: FALL per tick, to the lower edge
    assert np.min(moves) == pytest.approx(-fall), u
    assert np.all(moves >= -fall - 1e-9), u
    assert u[-1] == pytest.approx(LO), u


def test_a_stalled_event_loop_skips_the_ticks_it_missed(tmp_path: Path) -> None:
    async def during(runner: Any) -> None:
        await runner.clock.sleep_until(200.0)
        time.sleep(1.5)  # the whole event loop blocked: 75 session seconds

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    assert run.final == "finished"
    assert len(run.log) == 36
    _check_no_burst(run)
    missed = [r for r in run.log if r["reason"] == "tick_missed"]
    assert len(missed) >= 4
    assert _alarms(run, "ticks_missed")


# --- HR too sparse for the 10-s mean ---------------------------------------------------


class _SparseHr(DeviceClient):
    """The simulator as a device that sends HR values (one per beat, as an ergometer or a
    gateway would) instead of R-R intervals; between 180 and 300 s only those of the first
    1.5 s of every 5 get through (two whole seconds of HR): no gap reaches the 5-s no-HR
    timeout, but 4 valid seconds of 10 are too few for the control tick's 10-s mean."""

    kind = DeviceKind.SIMULATED

    def __init__(self) -> None:
        self.inner = SimulatedDevice("S1", "cycling", time_scale=SPARSE_SCALE, seed=3)

    @property
    def emitted(self) -> dict[str, int]:
        return self.inner.emitted

    async def run(self, sink: SampleSink) -> None:
        class Sink:
            def on_samples(self, samples: Sequence[Sample]) -> None:
                sink.on_samples([x for s in samples for x in _as_hr(s)])

            def on_fault(self, fault: DeviceFault) -> None:
                sink.on_fault(fault)

        await self.inner.run(Sink())

    async def close(self) -> None:
        await self.inner.close()

    def command(self, er_target_hz: float | None, cue: str) -> None:
        self.inner.command(er_target_hz, cue)


def _as_hr(s: Sample) -> list[Sample]:
    if not isinstance(s, RrSample):
        return [s]
    if 180.0 <= s.t < 300.0 and s.t % 5.0 >= 1.5:
        return []
    return [HrSample(s.t, 60.0 / s.rr_s)]


def test_hr_too_sparse_for_the_mean_falls_back_to_maintain_and_alarms(tmp_path: Path) -> None:
    def devices(config: Mapping[str, Any]) -> DeviceClient:
        return _SparseHr()

    run = run_session(
        tmp_path,
        {"kind": "sparse"},
        controller="pi",
        device_factory=devices,
        time_scale=SPARSE_SCALE,
    )
    assert run.final == "finished"
    sparse = [r for r in run.log if 200.0 <= r["t"] <= 300.0 and r["cue"] is not None]
    no_mean = [r for r in sparse if r["hr"] is None]
    assert no_mean, [(r["t"], r["hr"]) for r in sparse]
    # gaps of 3 s stay below the 5-s no-HR timeout (on a sped-up clock the HR's latency
    # may stretch one past it now and then: a no_hr alarm is the rule working); the
    # runtime's rule sees every tick whose mean is missing
    for r in no_mean:
        assert r["cue"] == "maintain" and r["reason"] == "hr_missing", r
    raised = _alarms(run, "hr_unavailable")
    assert raised and raised[0]["priority"] == "medium"
    assert 180.0 <= raised[0]["t"] <= 220.0
    assert "10-s mean" in raised[0]["message"]
    # the alarm of the sparse window clears once HR is dense again (t >= 300 s). One raised
    # after the window is a loaded machine's late batch leaving a tick without its mean
    # (a CI run had one at the session's last ticks, with no tick after it to clear it)
    in_window = [a for a in raised if a["t"] < 300.0]
    assert all(a["cleared_t"] is not None for a in in_window)
    assert in_window[-1]["cleared_t"] >= 300.0
    assert any(r["reason"] == "control" for r in run.log if r["t"] >= 330.0)


# --- the first controller design --------------------------------------------------------


class _FlakyFirstDesign(PiController):
    """A PI whose first design fails on the first ``fails`` controllers made, or is late."""

    made = 0

    def __init__(self, fails: int, late_s: float = 0.0) -> None:
        super().__init__()
        type(self).made += 1
        self.n = type(self).made
        self.fails = fails
        self.late_s = late_s
        self.went_on_from: list[float] = []
        self.started_from: float | None = None

    def reset(self, context: ControlContext) -> None:
        if self.late_s:
            time.sleep(self.late_s)
        if self.n <= self.fails:
            raise DesignError(f"injected: first design {self.n} failed")
        self.started_from = context.er_start
        self._resetting = True  # (reset starts from context.er_start by continue_from)
        super().reset(context)
        self._resetting = False

    def continue_from(self, er_target: float) -> None:
        if not getattr(self, "_resetting", False):
            self.went_on_from.append(er_target)  # the runtime's call
        super().continue_from(er_target)


def _run_exercise_ticks(run: Run) -> list[float]:
    """Times of the exercise ticks that ran. A loaded machine may miss some at time_scale
    50 (logged as ``tick_missed``, not replayed): the first design is made at the first
    one that runs."""
    return [r["t"] for r in run.log if r["t"] >= 120.0 and r["reason"] != "tick_missed"]


def _check_held_until_control(run: Run) -> list[dict[str, Any]]:
    assert run.final == "finished"
    assert len(run.log) == 36
    first = _run_exercise_ticks(run)[0]
    held = [r for r in run.log if r["reason"] == "no_controller"]
    assert held and held[0]["t"] == first
    for r in held:
        assert r["cue"] == "maintain" and r["er_target"] == pytest.approx(LO), r
    alarms = _alarms(run, "controller_unavailable")
    assert len(alarms) == 1 and alarms[0]["priority"] == "high"
    assert alarms[0]["t"] == pytest.approx(first)
    assert alarms[0]["cleared_t"] is not None
    control = [r for r in run.log if r["reason"] == "control"]
    assert control and control[0]["t"] > held[-1]["t"]
    assert len(control) >= 10
    # from the lower edge, the controller's ER_T rises one step per tick at most
    u = [r["er_target"] for r in run.log if r["cue"] is not None]
    assert all(b <= a + STEP + 1e-9 for a, b in itertools.pairwise(u))
    return held


def test_a_failed_first_design_holds_the_lower_edge_and_is_tried_again(tmp_path: Path) -> None:
    _FlakyFirstDesign.made = 0
    made, factory = _recording(lambda: _FlakyFirstDesign(3))
    run = run_session(tmp_path, SIM, controller_factory=factory)
    held = _check_held_until_control(run)
    # the design that worked was launched after the hold began: it starts from the cue
    # held, as its context says, and needs no continue_from
    assert made[-1].started_from == pytest.approx(LO) and made[-1].went_on_from == []
    # a new design, from a fresh controller, at every tick run: three fail, the fourth works
    assert [r["t"] for r in held] == _run_exercise_ticks(run)[:3]
    assert _FlakyFirstDesign.made == 4
    assert "injected: first design 1 failed" in _alarms(run, "controller_unavailable")[0]["message"]


def test_a_late_first_design_does_not_hold_the_ticks_up(tmp_path: Path) -> None:
    _FlakyFirstDesign.made = 0
    # 1.5 s of wall time: 75 session seconds, seven ticks
    made, factory = _recording(lambda: _FlakyFirstDesign(0, 1.5))
    run = run_session(tmp_path, SIM, controller_factory=factory)
    held = _check_held_until_control(run)
    # launched from rest, it came late: it goes on from the cue the supervisor held
    assert made[-1].started_from is None
    assert made[-1].went_on_from == [pytest.approx(LO)]
    # the ticks went on, with the safe cue, while it ran (the ones a loaded machine missed
    # are logged, not replayed)
    control_t = next(r["t"] for r in run.log if r["reason"] == "control")
    span = [r for r in run.log if held[0]["t"] <= r["t"] < control_t]
    assert len(held) >= 3 and len(span) >= 5, [(r["t"], r["reason"]) for r in span]
    assert "still running" in _alarms(run, "controller_unavailable")[0]["message"]
    assert _FlakyFirstDesign.made == 1  # awaited, not started again


# --- the control log and the store -------------------------------------------------------


def test_store_error_stays_until_every_control_log_row_is_stored(tmp_path: Path) -> None:
    async def during(runner: Any) -> None:
        engine = runner.writer._sessionmaker.kw["bind"]

        def fail_log(
            conn: Any, cursor: Any, statement: str, params: Any, context: Any, many: bool
        ) -> None:
            # the control log cannot be written from 150 to 250 s; samples still can
            if statement.startswith("INSERT INTO control_log") and (
                150.0 <= runner.clock.now() < 250.0
            ):
                raise RuntimeError("injected: control_log insert failed")

        sa.event.listen(engine, "before_cursor_execute", fail_log)

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    assert run.final == "finished"
    assert [r["tick"] for r in run.log] == list(range(1, 37))  # none lost: written later
    alarms = _alarms(run, "store_error")
    assert len(alarms) == 1, alarms  # no flapping with every sample flush
    assert alarms[0]["priority"] == "high"
    assert 150.0 <= alarms[0]["t"] <= 170.0
    assert alarms[0]["cleared_t"] is not None and alarms[0]["cleared_t"] >= 250.0
    events = [x["action"] for x in run.live if x.get("kind") == "store_error"]
    assert events.count("raised") == 1 and events.count("cleared") == 1
    assert "store_error" not in {a["kind"] for a in run.snapshot["alarms"]}


def test_shutdown_keeps_the_control_log_rows_of_the_ticks_run(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'runtime.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    sm = make_sessionmaker(engine)
    with sm() as db:
        c = m.Clinician(email="rt@example.org", password_hash="not-a-login")
        db.add(c)
        db.flush()
        s = m.Subject(owner_id=c.id, name="rt", age=40, sex="male", mass_kg=75, height_cm=178)
        db.add(s)
        db.flush()
        row = m.ExerciseSession(
            subject_id=s.id,
            owner_id=c.id,
            exercise="cycling",
            protocol="custom",
            controller="pi",
            params={"device": SIM, "phases": SHORT, "time_scale": SCALE, "loop_on_at_start": True},
        )
        db.add(row)
        db.commit()
        sid = row.id

    async def main() -> tuple[str, list[dict[str, Any]]]:
        bus = Bus(maxsize=100_000)
        mgr = await start_manager(sm, bus)
        live = bus.subscribe(live_topic(sid), maxsize=100_000)
        runner = await mgr.start(sid)
        await runner.clock.sleep_until(195.0)
        # a slow commit (a busy disk) holds the writer: the next ticks' rows queue
        # behind it, and the server shuts down meanwhile
        stall = asyncio.ensure_future(mgr.writer.submit(lambda db: time.sleep(1.0)))
        await asyncio.sleep(0.5)
        await mgr.shutdown()
        await asyncio.gather(stall, return_exceptions=True)
        return runner.state, [live.queue.get_nowait() for _ in range(live.queue.qsize())]

    state, live = asyncio.run(main())
    with sm() as db:
        stored = set(
            db.scalars(sa.select(m.ControlLogEntry.tick).where(m.ControlLogEntry.session_id == sid))
        )
    engine.dispose()
    assert state == "interrupted"
    ticks = [x["tick"] for x in live if x.get("type") == "tick"]
    assert ticks and max(ticks) * 10.0 >= 200.0  # ticks ran during the stall
    assert set(ticks) <= stored, sorted(set(ticks) - stored)


def _watch_commands(
    runner: Any, seen: Callable[[float, float | None, str], None]
) -> list[tuple[float, float | None, str]]:
    """Wrap the device's ``command`` (the cue reaching the subject): ``seen(t, er, cue)``
    runs first, on the event loop, at the moment of the call. Returns the calls."""
    calls: list[tuple[float, float | None, str]] = []
    command = runner.device.command

    def watched(er_target_hz: float | None, cue: str) -> None:
        t = runner.clock.now()
        seen(t, er_target_hz, cue)
        calls.append((t, er_target_hz, cue))
        command(er_target_hz, cue)

    runner.device.command = watched
    return calls


PRBS_PHASES = [{"name": "rest", "duration_s": 60.0}] + [
    {"name": f"bit {i + 1}", "duration_s": 40.0, "er_hz": 1.0 if b else 0.8, "bit": b}
    for i, b in enumerate([1, 0, 0, 1, 1, 0])
]
SUBJECT = {"age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}


@pytest.mark.parametrize("protocol", ["custom", "prbs"])
def test_each_cue_is_stored_before_the_subject_gets_it(tmp_path: Path, protocol: str) -> None:
    """A resumed session is rate limited from the last cue its log holds
    (``runtime/start_config.py``, ``last_cue``). Were a cue sent before its row is stored, a
    process that died between the two would leave the subject with a cue the log does
    not hold, and the first cue after the resume could step from it by more than the
    limits (up to 0.5 Hz down and 0.1 Hz up, 0.6 Hz). So at the moment each cue reaches
    the device its own row must already be in the SQLite file: read here, on another
    connection, inside the device's ``command``.

    The PRBS run also stalls the event loop, so that ticks are missed: their rows' writes
    are queued, not yet started, when the next tick (a PRBS tick does not yield before it
    stores) queues its own. A tick that waited for the write it spawned, not for its own
    row, was then answered by an empty write while an older one carried its row."""
    url = f"sqlite:///{tmp_path / 'runtime.db'}"
    wrong: list[tuple[float, Any]] = []
    out: list[list[tuple[float, float | None, str]]] = []

    async def during(runner: Any) -> None:
        # the order, not the machine's disk, is under test: a loaded CI worker's commit
        # may take longer than the 10 ms this clock's bound gives it (the
        # bound itself: test_a_stalled_store_does_not_hold_the_cues_up)
        runner._cue_log_wait_s = 5.0
        reader = sa.create_engine(url)

        def seen(t: float, er: float | None, cue: str) -> None:
            with reader.connect() as conn:
                last = conn.execute(
                    sa.select(
                        m.ControlLogEntry.tick,
                        m.ControlLogEntry.er_target,
                        m.ControlLogEntry.cue,
                    )
                    .where(m.ControlLogEntry.session_id == runner.sid)
                    .order_by(m.ControlLogEntry.tick.desc())
                    .limit(1)
                ).first()
            # the row of the tick that cues: the last one the runner made
            if last is None:
                wrong.append((t, None))
                return
            tick_row, er_row, cue_row = last
            if tick_row != runner.last_tick["tick"] or er_row != er or cue_row != cue:
                wrong.append((t, (runner.last_tick["tick"], *last)))

        out.append(_watch_commands(runner, seen))
        if protocol == "prbs":
            await runner.clock.sleep_until(130.0)
            time.sleep(0.6)  # the whole event loop blocked: 30 session seconds

    if protocol == "prbs":
        run = run_session(
            tmp_path, SIM, phases=PRBS_PHASES, protocol="prbs", subject=SUBJECT, during=during
        )
    else:
        run = run_session(tmp_path, SIM, controller="pi", during=during)
    assert run.final == "finished"
    calls = [c for c in out[0] if c[2] != "stop"]
    delivered = [r for r in run.log if r["delivered"] and r["cue"] != "stop"]
    assert len(calls) >= 15 and len(calls) == len(delivered), (len(calls), len(delivered))
    if protocol == "prbs":
        assert any(r["reason"] == "tick_missed" for r in run.log)
    assert not wrong, wrong[:5]


def test_a_stalled_store_does_not_hold_the_cues_up(tmp_path: Path) -> None:
    """The cue waits for its row's commit a moment only (``_CUE_LOG_WAIT_S``, a twentieth
    of a tick on this sped-up clock): with the writer held for 1 s of wall time (50 s of
    session time, five ticks) the cues go on, each with its row not yet stored, and every
    row is stored afterwards."""
    out: list[list[tuple[float, float | None, str]]] = []
    window: list[float] = []

    async def during(runner: Any) -> None:
        out.append(_watch_commands(runner, lambda t, er, cue: None))
        await runner.clock.sleep_until(195.0)
        window.append(runner.clock.now())
        await runner.writer.submit(lambda db: time.sleep(1.0))
        window.append(runner.clock.now())

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    assert run.final == "finished"
    t0, t1 = window
    assert t1 - t0 >= 40.0  # the stall lasted
    during_stall = {round(t / TICK) for t, _, cue in out[0] if t0 + 2.5 < t < t1 and cue != "stop"}
    assert len(during_stall) >= 3, (t0, t1, sorted(during_stall))
    assert [r["tick"] for r in run.log] == list(range(1, 37))  # none lost


class _Hold:
    """Holds the writer on the insert of the first control tick's row from tick
    ``first_tick`` on (not a missed tick's): the tick that queued it then waits to cue.
    :attr:`begun` is set (from the writer thread) once the hold has begun, with the held
    tick in :attr:`tick`; the hold lasts until :meth:`release` (30 s at most)."""

    def __init__(self, runner: Any, first_tick: int, *, fail: bool = False) -> None:
        self.first_tick = first_tick
        self.fail = fail  # the held insert then fails (once; the retries succeed)
        self.begun = threading.Event()
        self._release = threading.Event()
        self.tick: int | None = None
        runner._cue_log_wait_s = 60.0  # longer than any hold: the tick waits for the commit
        engine = runner.writer._sessionmaker.kw["bind"]
        sa.event.listen(engine, "before_cursor_execute", self._hook)

    def _hook(
        self, conn: Any, cursor: Any, statement: str, params: Any, context: Any, many: bool
    ) -> None:
        if self.begun.is_set() or not statement.startswith("INSERT INTO control_log"):
            return
        for p in context.compiled_parameters:
            if p.get("tick", 0) >= self.first_tick and p.get("reason") != "tick_missed":
                self.tick = int(p["tick"])
                self.begun.set()
                self._release.wait(30.0)
                if self.fail:
                    raise RuntimeError("injected: the held control-log insert failed")
                return

    async def started(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.begun.is_set():
            assert time.monotonic() < deadline, "the hold never began"
            await asyncio.sleep(0.005)

    def release(self) -> None:
        self._release.set()


@pytest.mark.parametrize("action", ["stop", "loop-off"])
def test_a_stop_or_loop_off_while_a_cue_waits_for_its_row_wins(tmp_path: Path, action: str) -> None:
    """The tick waits for its row's commit before it cues, and the API may act in that
    moment. A stop then stays the last thing the subject is told (the tick's cadence cue
    is not sent after the STOP), and a loop switched off makes the waiting cue advisory;
    either way the tick's row says its cue was not delivered."""
    out: list[list[tuple[float, float | None, str]]] = []
    seen_at: list[float] = []

    holds: list[_Hold] = []

    async def during(runner: Any) -> None:
        out.append(_watch_commands(runner, lambda t, er, cue: None))
        hold = _Hold(runner, 15)
        holds.append(hold)
        await hold.started()
        seen_at.append(runner.clock.now())
        if action == "stop":
            runner.stop("clinician:1")
        else:
            runner.loop_off("clinician:1")
        hold.release()

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    calls = out[0]
    at = seen_at[0]
    # the tick whose row was held, while its cue waited
    held = next(r for r in run.log if r["tick"] == holds[0].tick)
    assert held["reason"] != "tick_missed" and held["delivered"] is False, held
    # held back after a stop (a resume would pass it over); shown as advisory after a
    # loop-off
    assert held["sent"] is (action != "stop"), held
    # and the clinician was shown it so
    shown = [x for x in run.ticks() if x["tick"] == held["tick"]]
    assert [x["delivered"] for x in shown] == [False], shown
    assert [x["sent"] for x in shown] == [action != "stop"], shown
    assert held["er_target"] is not None  # it had a cue: the rules made it
    if action == "stop":
        assert run.final == "stopped"
        assert calls[-1] == (pytest.approx(calls[-1][0]), None, "stop")
        assert all(c[2] != "stop" for c in calls[:-1])
        assert [c for c in calls if c[0] > at and c[2] != "stop"] == []
    else:
        assert run.final == "finished"
        # nothing more reached the subject after the loop went off, the waiting cue
        # included; the subject screen got it as advisory
        assert [c for c in calls if c[0] > at] == []
        advisory = [c for c in run.cues if c.get("t") == held["t"]]
        assert [c["cue"] for c in advisory] == ["advisory"], advisory
        later = [r for r in run.log if r["t"] > held["t"] and r["er_target"] is not None]
        assert later and all(r["delivered"] is False for r in later)


def test_a_cue_not_delivered_after_all_is_marked_so_once_the_store_takes_it(
    tmp_path: Path,
) -> None:
    """The row of a cue made advisory while it waited (the loop switched off) is stored
    first, then marked not delivered. When that UPDATE fails, ``store_error`` is raised
    and the mark is tried again with the next control-log writes, so the log never says
    the subject got a cue they did not; the alarm clears once the mark is stored."""
    holds: list[_Hold] = []
    failed: list[float] = []

    async def during(runner: Any) -> None:
        engine = runner.writer._sessionmaker.kw["bind"]

        def fail_update(
            conn: Any, cursor: Any, statement: str, params: Any, context: Any, many: bool
        ) -> None:
            if statement.startswith("UPDATE control_log") and len(failed) < 3:
                failed.append(runner.clock.now())
                raise RuntimeError("injected: control_log update failed")

        sa.event.listen(engine, "before_cursor_execute", fail_update)
        hold = _Hold(runner, 15)
        holds.append(hold)
        await hold.started()
        runner.loop_off("clinician:1")
        hold.release()

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    assert run.final == "finished"
    held = next(r for r in run.log if r["tick"] == holds[0].tick)
    assert held["er_target"] is not None and held["delivered"] is False, held
    assert len(failed) == 3  # the first mark and two retries failed; the third held
    assert failed[-1] > failed[0] + TICK / 2  # retried with later ticks, not at once
    alarms = [a for a in _alarms(run, "store_error") if "not delivered" in a["message"]]
    assert len(alarms) == 1, _alarms(run, "store_error")
    assert alarms[0]["cleared_t"] is not None and alarms[0]["cleared_t"] >= failed[-1]
    assert "store_error" not in {a["kind"] for a in run.snapshot["alarms"]}


@pytest.mark.parametrize("write", ["stored", "failed"])
def test_a_shutdown_while_a_cue_waits_for_its_row_sends_it_once_stored(
    tmp_path: Path, write: str
) -> None:
    """A session cancelled (a server's shutdown) while its tick waits for the row waits
    for it a moment more: stored (the write is not cancelled), the row says delivered and
    its cue goes out, so the log a resumed run is limited from is what the subject last
    got. A write that fails instead holds the cue back, and the row (stored by the
    session's last retries) says it was not delivered."""
    engine, sm, sid = create_session(tmp_path, SIM, controller="pi")
    calls: list[list[tuple[float, float | None, str]]] = []
    holds: list[_Hold] = []

    async def main() -> None:
        bus = Bus(maxsize=100_000)
        mgr = await start_manager(sm, bus)
        runner = await mgr.start(sid)
        calls.append(_watch_commands(runner, lambda t, er, cue: None))
        hold = _Hold(runner, 15, fail=write == "failed")
        holds.append(hold)
        await hold.started()
        down = asyncio.ensure_future(mgr.shutdown())
        await asyncio.sleep(0.2)  # the tick is cancelled, and waits again for its row
        assert not down.done()
        hold.release()
        await down

    asyncio.run(main())
    log = read_log(sm, sid)
    last = [r for r in log if r["er_target"] is not None][-1]
    assert last["tick"] == holds[0].tick, (last, holds[0].tick)
    cadence = [c for c in calls[0] if c[1] is not None]
    before = [r for r in log if r["er_target"] is not None and r["tick"] < last["tick"]][-1]
    with sm() as db:
        resumed_from = last_cue(db, sid)  # what a resumed run is rate limited from
    engine.dispose()
    if write == "stored":
        assert last["delivered"] is True and last["sent"] is True, last
        assert cadence[-1][1] == pytest.approx(last["er_target"]), (cadence[-3:], last)
        assert resumed_from == pytest.approx(last["er_target"])
    else:
        assert last["delivered"] is False and last["sent"] is False, last
        # the subject's last cue is the tick before's, and a resume goes on from it
        assert cadence[-1][1] == pytest.approx(before["er_target"]), (cadence[-3:], before)
        assert last["er_target"] != pytest.approx(before["er_target"])  # (it moved)
        assert resumed_from == pytest.approx(before["er_target"])


class _Switch:
    """A fence (``runtime/writer.py``, ``FenceLike``) that fails when told to."""

    def __init__(self, session_id: int) -> None:
        self.session_id = session_id
        self.valid = threading.Event()
        self.valid.set()

    def is_valid(self) -> bool:
        return self.valid.is_set()


@pytest.mark.parametrize("how", ["fenced", "failed as the fence failed"])
def test_a_fenced_tick_does_not_cue(tmp_path: Path, how: str) -> None:
    """Once the session's lease is no longer held for sure, its rows are dropped, and the
    cue of a tick whose row was dropped is not sent: the session's next owner cues from
    the log it holds, which lacks that cue. The same holds for a row whose write failed
    (a store outage often comes with a lost lease: a partition) while the fence failed:
    it can no longer be stored. (In a cluster the manager also abandons the runner; this
    one runs on, fenced, to show the rule alone.)"""
    out: list[list[tuple[float, float | None, str]]] = []
    flipped: list[float] = []

    async def during(runner: Any) -> None:
        out.append(_watch_commands(runner, lambda t, er, cue: None))
        fence = _Switch(runner.sid)
        runner.fence = fence
        if how == "fenced":
            await runner.clock.sleep_until(180.0)
            fence.valid.clear()
            flipped.append(runner.clock.now())
            return
        engine = runner.writer._sessionmaker.kw["bind"]

        def fail(
            conn: Any, cursor: Any, statement: str, params: Any, context: Any, many: bool
        ) -> None:
            # the first control-log insert from 180 s on fails, and the fence with it
            if (
                statement.startswith("INSERT INTO control_log")
                and fence.valid.is_set()
                and runner.clock.now() >= 180.0
            ):
                flipped.append(runner.clock.now())
                fence.valid.clear()
                raise RuntimeError("injected: the store went away with the lease")

        sa.event.listen(engine, "before_cursor_execute", fail)

    run = run_session(tmp_path, SIM, controller="pi", during=during)
    at = flipped[0]
    assert [r for r in run.log if r["t"] > at] == []  # dropped
    before = [c for c in out[0] if c[0] < at and c[1] is not None]
    assert len(before) >= 4  # cues went out while the fence held
    # (fenced from outside, a tick whose row was stored just before may still cue just
    # after; a write that fails as the fence fails comes before its tick's cue)
    margin = 2.5 if how == "fenced" else 0.0
    assert [c for c in out[0] if c[0] > at + margin and c[1] is not None] == []
