"""One live session: device samples in, the 10-s control tick, the store and the bus out.

:class:`SessionRunner` is the asyncio side of a session. Its :meth:`SessionRunner.run`
runs these tasks until the protocol ends, the session is stopped, or it is cancelled
(server shutdown: the session is then *interrupted*, its data intact):

- the device (:class:`~cardiopace.devices.base.DeviceClient`), which pushes records into
  :meth:`SessionRunner.on_samples` (:mod:`~cardiopace.runtime.session.feed`);
- the watchdog, every session second: the streaming estimators, the safety rules' HR
  intake and watchdog (:mod:`cardiopace.science.safety`), and the live samples on the bus;
- the writer, every ``flush_s`` of wall time (:mod:`~cardiopace.runtime.session.records`):
  a record is *acknowledged* once its commit returns; no write is cancelled with the
  session, which waits for them before it ends;
- the control tick, every 10 session seconds, on the schedule of
  :func:`~cardiopace.runtime.session.tick.decide_tick`: in the rest phase HR is logged and
  HR_rest and RespR_rest are measured (mean of the rest's last 2 minutes); then the
  protocol's mode (:mod:`~cardiopace.runtime.session.modes`) asks for an ER_T, the safety
  rules turn it into the cue, the tick's control-log row is stored
  (:mod:`~cardiopace.runtime.session.outbox`) and then the cue goes to the device (the
  simulator's virtual subject follows it) and the subject screen
  (:mod:`~cardiopace.runtime.session.cues`).

The alarms are listed in :mod:`~cardiopace.runtime.session.alarms`, the controller's first
design and deadlines in :mod:`~cardiopace.runtime.session.slot`, the VO2 estimate in
:mod:`~cardiopace.runtime.session.vo2`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

from cardiopace.devices.base import DeviceClient, DeviceFault
from cardiopace.devices.samples import Sample
from cardiopace.runtime.bus import Bus, cues_topic, live_topic
from cardiopace.runtime.clock import SessionClock
from cardiopace.runtime.pipeline import SignalPipeline
from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import (
    CUE_LOG_WAIT_S,
    CUE_LOG_WAIT_TICKS,
    DATA_LATENCY_S,
    FINISH_RETRIES,
    FINISH_RETRY_WAIT_S,
    HR_LATENCY_S,
    MAX_STEP_HZ,
    RESP_REST_DEFAULT,
    START_GRACE_S,
    WALL_SLACK_S,
    RunnerConfig,
)
from cardiopace.runtime.session.cues import TickOutput
from cardiopace.runtime.session.feed import SignalFeed
from cardiopace.runtime.session.modes import ControlInputs, ModeEnv, make_mode, max_fall_hz
from cardiopace.runtime.session.outbox import ControlLogOutbox
from cardiopace.runtime.session.records import SessionRecords
from cardiopace.runtime.session.slot import ControllerSlot, start_synthesis_worker, warm_up
from cardiopace.runtime.session.tick import (
    TickAction,
    TickDecision,
    TickInputs,
    TickKind,
    TickPlan,
    decide_tick,
    rest_means,
    tick_done,
    tick_init,
    tick_row,
)
from cardiopace.runtime.session.vo2 import Vo2Branch
from cardiopace.runtime.session.writes import SessionWrites
from cardiopace.runtime.writer import FenceLike, StoreWriter
from cardiopace.science import safety as sf
from cardiopace.science.controllers import Controller
from cardiopace.science.presets import TS, exercise_spec
from cardiopace.science.vo2 import Vo2Baseline

__all__ = ["SessionRunner"]

_log = logging.getLogger(__name__)


class SessionRunner:
    """The runtime of one live session (see the module docstring).

    Parameters
    ----------
    config : RunnerConfig
    device : DeviceClient
    writer : StoreWriter
    bus : Bus
    controller_factory : callable
        ``factory(name) -> Controller``.
    fence : FenceLike, optional
        In a cluster, the session's lease fence: every store write of the session is
        committed only while it holds (checked by the writer thread); a dropped write
        is not retried. None (one process): nothing is fenced.
    """

    def __init__(
        self,
        config: RunnerConfig,
        device: DeviceClient,
        writer: StoreWriter,
        bus: Bus,
        controller_factory: Callable[[str], Controller],
        *,
        fence: FenceLike | None = None,
    ) -> None:
        self.config = config
        self.device = device
        self.writer = writer
        self.bus = bus
        self.sid = config.session_id
        self._writes = SessionWrites(self.sid, writer, fence)
        spec = exercise_spec(config.exercise)
        self.band = config.band or spec.band
        self.unit = spec.unit
        self.clock = SessionClock(config.time_scale, t0=config.t_start)
        self.clock_start = config.t_start
        self._init_timing(config)
        self._init_parts(controller_factory)
        self._init_safety(config)
        self._init_state(config)

    def _init_timing(self, config: RunnerConfig) -> None:
        """The estimators, and the tick's latencies and waits on this clock."""
        # Records arrive in batches and the event loop may be late by a fraction of a
        # second of wall time: on a sped-up clock that is many session seconds, so the
        # estimators wait for late records that long, and the tick and the watchdog too.
        self._slack_s = WALL_SLACK_S * config.time_scale
        self.pipeline = SignalPipeline(
            config.exercise, t0=config.t_start, hr_latency_s=HR_LATENCY_S + self._slack_s
        )
        self._data_latency_s = DATA_LATENCY_S + self._slack_s
        # How late a tick may start: half a tick, plus the wall slack, but always less
        # than a tick, so that two ticks never run back to back
        self._tick_grace_s = min(0.5 * TS + self._slack_s, 0.9 * TS)
        # wall s a control tick waits for its log row's commit before it cues: a commit
        # takes ms; a slow or failing store must not hold the cue up for long
        self._cue_log_wait_s = min(CUE_LOG_WAIT_S, CUE_LOG_WAIT_TICKS * TS / config.time_scale)

    def _init_parts(self, controller_factory: Callable[[str], Controller]) -> None:
        """The session's writes, alarms, control-log outbox, controller slot, VO2
        estimate and mode."""
        self._alarms = Alarms(self._writes, self.bus, lambda: self.clock.now())
        self._outbox = ControlLogOutbox(self._writes, self._alarms)
        self._slot = ControllerSlot(self.config, self._alarms, controller_factory)
        self._vo2 = Vo2Branch(self.config, self._alarms)
        self._records = SessionRecords(
            self.config,
            self.device,
            self._writes,
            self._alarms,
            self._outbox,
            self.bus,
            lambda: (self.phase or None, self.hr_rest, self.resp_rest),
        )
        # the parts' own dicts, mutated in place: the API and the tests read them here
        self.alarms = self._alarms.active
        self.acknowledged = self._records.acknowledged
        self._buf = self._records.buf
        self._feed = SignalFeed(self.sid, self.pipeline, self._records.buf, self._alarms, self.bus)
        self.received = self._feed.received
        self.rejected = self._feed.rejected
        self._out = TickOutput(
            self.sid, self.unit, self.device, self.bus, self._outbox, lambda: self.clock
        )
        self._mode = make_mode(ModeEnv(self.config, self.band, self._alarms, self._slot, self._vo2))

    def _init_safety(self, config: RunnerConfig) -> None:
        """The safety rules' state (:mod:`cardiopace.science.safety`)."""
        self.safety = sf.safety_init(
            sf.SafetyConfig(
                band=self.band,
                age=config.age,
                hr_ceiling_bpm=config.hr_ceiling_bpm,
                max_step_hz=MAX_STEP_HZ,
                max_fall_hz=max_fall_hz(config.protocol.mode),
                start_in_advisory=not config.loop_on,
            ),
            # a belt needs a few beats before its first HR: the no-HR watchdog starts later
            config.t_start + START_GRACE_S,
            # a session that continues: its first cue is limited against its last one
            last_er_target=config.last_er_target,
        )

    def _init_state(self, config: RunnerConfig) -> None:
        """The session's counters, the device intake's state, and its events."""
        self.state = "running"
        self.phase = ""
        self.hr_rest = config.hr_rest
        self.resp_rest = config.resp_rest
        self.ticks_missed = 0
        self._stop = asyncio.Event()
        self._stopped_by: str | None = None
        # set once the session's last data are stored (also after a cancellation)
        self.finished = asyncio.Event()
        # another server process took the session over (its lease was lost): end here
        # without storing a final state or announcing the end, which belong to the new owner
        self.abandoned = False
        self._control_started = False
        self._rest_closed = False

    # -- the parts' state, as the API and the tests see it -----------------------------
    @property
    def fence(self) -> FenceLike | None:
        """The session's lease fence (None: not fenced); every store write goes behind it."""
        return self._writes.fence

    @fence.setter
    def fence(self, fence: FenceLike | None) -> None:
        self._writes.fence = fence

    @property
    def faults(self) -> int:
        """Device faults seen."""
        return self._alarms.faults

    @property
    def cue(self) -> sf.SupervisedCue | None:
        """The last cue sent."""
        return self._out.cue

    @property
    def last_tick(self) -> dict[str, Any] | None:
        """The last tick logged, as the clinician is shown it."""
        return self._out.last_tick

    @property
    def ticks(self) -> int:
        """Ticks logged."""
        return self._out.ticks

    @property
    def controller(self) -> Controller | None:
        """The HR controller in charge (None before its first design, or not HR)."""
        return self._slot.controller

    @property
    def vo2_baseline(self) -> Vo2Baseline | None:
        """The subject's VO2 baseline, once the rest phase closed (None: no VO2_est)."""
        return self._vo2.baseline

    @property
    def loop_is_on(self) -> bool:
        """Cues are delivered to the subject."""
        return bool(self.safety.loop_on)

    # -- the device sink ---------------------------------------------------------------

    def on_samples(self, samples: Sequence[Sample]) -> int:
        """Take a batch from the device (device clock), store and process it; the number
        of its records not taken.

        Records the estimators drop (not after their stream's previous record, a repeated
        time stamp included, or a value they cannot take) are not stored: they are
        counted in :attr:`rejected` and raise a ``device_fault`` alarm. A batch that shows
        the device clock restarted maps it afresh first (:mod:`.intake`), with an alarm.
        """
        if not samples:
            return 0
        return self._feed.take(samples, self.clock.now())

    def on_fault(self, fault: DeviceFault) -> None:
        """Take a transport fault from the device."""
        self._alarms.device_fault(fault)

    # -- controls from the API ---------------------------------------------------------

    def loop_on(self, who: str) -> asyncio.Future[Any]:
        """Deliver cues to the subject from the next tick. Returns the store write of the
        loop's state (a runner that takes the session over reads it back)."""
        self.safety, events = sf.loop_on(self.safety, self.clock.now(), who)
        self._alarms.safety_events(events)
        return self._writes.spawn(self._records.store_session(loop_on=True))

    def loop_off(self, who: str) -> asyncio.Future[Any]:
        """Back to advisory mode. Returns the store write, as :meth:`loop_on`."""
        self.safety, events = sf.loop_off(self.safety, self.clock.now(), who)
        self._alarms.safety_events(events)
        return self._writes.spawn(self._records.store_session(loop_on=False))

    def stop(self, who: str) -> None:
        """End cues at once (STOP to the subject) and end the session."""
        t = self.clock.now()
        if self._stopped_by is None:
            self.safety, cue = sf.stop(self.safety, t, who)
            self._stopped_by = who
            self._out.send_cue(cue, t, phase=self.phase)
            self._alarms.safety_events(cue.events)
        self._stop.set()

    # -- the main task -----------------------------------------------------------------

    async def run(self) -> str:
        """Run the session to its end; returns the final state."""
        # the loop's state is stored from the start (a session created with
        # loop_on_at_start is on without a loop_on call): a runner that continues the
        # session reads it back, and keeps delivering cues or not, as before
        spawn = self._writes.spawn
        spawn(self._records.store_session(state="running", started=True, loop_on=self.loop_is_on))
        if self.config.continued is not None:
            spawn(self._records.store_continued_marker())
        if warm_up(self.config.controller):
            # warm the H∞ synthesis worker during the rest phase, so the first design at
            # the end of rest does not wait for it
            spawn(asyncio.to_thread(start_synthesis_worker))
        device_task = asyncio.ensure_future(self._run_device())
        flush_task = asyncio.ensure_future(self._records.flush_loop())
        watch_task = asyncio.ensure_future(self._watch_loop())
        final = "interrupted"
        try:
            final = await self._tick_loop()
        except asyncio.CancelledError:
            final = "interrupted"
            raise
        except Exception:
            _log.exception("session %s failed", self.sid)
            final = "interrupted"
        finally:
            self.state = final
            for task in (watch_task, flush_task):
                task.cancel()
            with contextlib.suppress(Exception):
                await self.device.close()
            device_task.cancel()
            await asyncio.gather(device_task, watch_task, flush_task, return_exceptions=True)
            await asyncio.shield(self._finish(final))
        return final

    async def _finish(self, final: str) -> None:
        """Store what is waiting (a few tries), then the final state, and announce the end."""
        with contextlib.suppress(Exception):
            self._advance_pipeline()
        inflight = self._records.flush_inflight
        if inflight is not None and not inflight.done():
            with contextlib.suppress(Exception):
                await inflight
        await self._records.flush()
        await self._writes.settle()
        for _ in range(FINISH_RETRIES):
            # what failed to store is still held: a few more tries before it is lost
            if not self._outbox.waiting or self.abandoned:
                break
            await asyncio.sleep(FINISH_RETRY_WAIT_S)
            await self._records.flush()
            await self._outbox.retry()
            await self._writes.settle()
        self._records.report_lost(abandoned=self.abandoned)
        if self.abandoned:
            self.finished.set()
            return
        await self._records.store_session(state=final, ended=True)
        self.bus.publish(live_topic(self.sid), {"type": "state", **self.snapshot()})
        self.bus.publish(live_topic(self.sid), {"type": "end", "state": final})
        self.bus.publish(cues_topic(self.sid), {"type": "end", "state": final})
        self.finished.set()

    async def _run_device(self) -> None:
        """The device's own task; a crash is a fatal device fault, not the session's end."""
        try:
            await self.device.run(self)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a transport must not take the session down
            _log.exception("session %s device crashed", self.sid)
            self._alarms.device_fault(
                DeviceFault("crash", f"{type(exc).__name__}: {exc}", fatal=True)
            )

    async def until_ingested(self, batch: int, timeout: float) -> bool:
        """Wait until the device's batches up to ``batch`` are stored (True), or for
        ``timeout`` s of wall time, or the end of the session (False).

        Parameters
        ----------
        batch : int
            A batch number of the device (:attr:`IngestResult.seq
            <cardiopace.devices.websocket.IngestResult.seq>`).
        timeout : float, s
        """
        return await self._records.until_ingested(batch, timeout, self.finished)

    # -- watchdog: estimators, safety intake, live samples -----------------------------

    def _advance_pipeline(self) -> None:
        """Run the estimators to now: HR to the safety rules, derived series to the
        buffers, the watchdogs, and the live samples to the bus."""
        now = self.clock.now()
        out = self.pipeline.advance(now)
        for t, bpm in self._feed.hr_in_order(now, out.implausible, out.hr):
            last = self.safety.last_sample_t
            if last is not None and t < last:
                continue  # a late record: the rules have moved past its time
            self.safety, ev = sf.on_hr_sample(self.safety, t, bpm)
            self._alarms.safety_events(ev)
        self._feed.buffer_derived(out)
        self.safety, ev = sf.check(self.safety, max(now - self._slack_s, self.clock_start))
        self._alarms.safety_events(ev)
        self._feed.check_er(self.config.protocol, now - self._slack_s)
        self._feed.publish(now, out)

    async def _watch_loop(self) -> None:
        """The watchdog: the estimators every session second."""
        t = math.floor(self.clock.now()) + 1.0
        while True:
            await self.clock.sleep_until(t)
            try:
                self._advance_pipeline()
            except Exception:
                _log.exception("session %s: the estimators failed on this batch", self.sid)
            t = max(t + 1.0, math.floor(self.clock.now()))

    # -- the control tick --------------------------------------------------------------

    async def _tick_loop(self) -> str:
        """Run the ticks of :mod:`~cardiopace.runtime.session.tick`; the final state."""
        plan = TickPlan(self.config.protocol, self._data_latency_s, self._tick_grace_s)
        state = tick_init(plan, self.config.t_start)
        while True:
            # wait for the period's last records: they arrive in batches, and the 1-Hz HR
            # of a second is emitted hr_latency_s after it
            sleep = asyncio.ensure_future(self.clock.sleep_until(state.due))
            stop = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait({sleep, stop}, return_when=asyncio.FIRST_COMPLETED)
            sleep.cancel()
            stop.cancel()
            now = self.clock.now()
            state, d = decide_tick(state, TickInputs(now, stopped=self._stop.is_set()))
            if d.action is TickAction.STOP:
                return "stopped"
            if d.action is TickAction.LATE:
                continue
            await self._run_tick(d, now)
            if d.kind is TickKind.FINAL:
                return "finished"
            state = tick_done(state, self.clock.now())

    async def _run_tick(self, d: TickDecision, now: float) -> None:
        """Run one tick decided on (woken at session time ``now``)."""
        assert d.phase is not None
        self._advance_pipeline()
        if d.missed:
            self._missed_ticks(d.missed.start, d.k, now)
        else:
            self._alarms.clear("ticks_missed", "control ticks on time again", now)
        if d.phase.name != self.phase:
            self.phase = d.phase.name
            self._writes.spawn(self._records.store_session())
        if d.kind is TickKind.FINAL:
            self._store_measured_tick(d.k, d.t, d.phase.name)
        elif d.kind is TickKind.REST:
            self._rest_tick(d.k, d.t, d.phase.name, d.left)
        else:
            if not self._control_started:
                self._start_control(d.t)
            await self._control_tick(d)

    def _missed_ticks(self, first: int, k: int, now: float) -> None:
        """Log ticks ``first`` to ``k - 1``, which were due but not run, and alarm.

        Each keeps its period's row (HR, ER, respiration, VO2_est, targets) with no cue
        and reason ``tick_missed``; no controller or safety step is taken for it.
        """
        proto = self.config.protocol
        n = k - first
        self.ticks_missed += n
        late = now - (first * TS + self._data_latency_s)
        _log.warning(
            "session %s: %d control tick(s) missed (t = %g to %g s; the loop was held up "
            "%.1f s): skipped, not replayed",
            self.sid,
            n,
            first * TS,
            (k - 1) * TS,
            late,
        )
        for j in range(first, k):
            t = j * TS
            _, phase, _ = proto.phase_at(min(t, proto.duration_s - 1e-6))
            if not phase.is_rest:
                self._close_rest(t)
            self._store_measured_tick(j, t, phase.name, reason="tick_missed")
        self._alarms.raise_(
            "ticks_missed",
            "medium",
            f"{n} control tick(s) missed from t = {first * TS:g} s (the loop was held up "
            f"{late:.0f} s): skipped, not replayed (ER_T held meanwhile)",
            now,
        )

    def _store_measured_tick(self, k: int, t: float, phase: str, reason: str | None = None) -> None:
        """Log tick ``k``'s period without a cue (the final tick, a missed one)."""
        t_prof = t - self.config.protocol.rest_s
        hr, er = self.pipeline.hr_mean(t), self.pipeline.er_mean(t)
        resp = self.pipeline.resp_last(t)
        vo2 = self._vo2.update(hr, er, resp)
        row = self._log_row(k, t, phase, hr=hr, resp=resp, er=er, vo2=vo2, **self._period(t_prof))
        if reason is not None:
            row["reason"] = reason
        self._outbox.store(row)

    def _period(self, t_prof: float) -> dict[str, Any]:
        """The targets and the PRBS bit of the period a tick logs, by the mode."""
        mode = self._mode
        return {
            "target": mode.period_target(t_prof),
            "vo2_target": mode.period_vo2_target(t_prof),
            "prbs_bit": mode.prbs_bit_logged(t_prof),
        }

    def _rest_tick(self, k: int, t: float, phase: str, left: float) -> None:
        """Log the rest period; cue rest."""
        hr = self.pipeline.hr_mean(t)
        resp = self.pipeline.resp_last(t)
        row = self._log_row(k, t, phase, hr=hr, resp=resp, er=self.pipeline.er_mean(t))
        self._out.rest_cue(phase, left, self.safety.config.cue_ttl_s)
        self._outbox.store(row)

    def _close_rest(self, t: float) -> None:
        """Once, at the first exercise tick, run or missed: HR_rest and RespR_rest from the
        rest's last 2 minutes (unless known), then the VO2 estimator. A missed first tick
        closes the rest too, so that its row, like every exercise row, has its VO2_est."""
        if self._rest_closed:
            return
        self._rest_closed = True
        if self.hr_rest is None:
            self._measure_rest(t)
            self._writes.spawn(self._records.store_session())
        self._vo2.start(t, self.hr_rest, self.resp_rest)

    def _measure_rest(self, t: float) -> None:
        """HR_rest and RespR_rest (:func:`~cardiopace.runtime.session.tick.rest_means`);
        an alarm for each not measured."""
        p = self.pipeline
        self.hr_rest, self.resp_rest = rest_means(
            p.hr_hist, p.resp_hist, t, self.config.protocol.rest_s
        )
        if self.resp_rest is None and self.config.subject is not None:
            self._alarms.raise_(
                "resp_rest_unknown",
                "low",
                f"no respiratory rate in the rest phase: RespR_rest taken as "
                f"{RESP_REST_DEFAULT:g} breaths/min for the VO2 estimate",
                t,
            )
        if self.hr_rest is None:
            self._alarms.raise_(
                "hr_rest_unknown",
                "medium",
                "no HR in the rest phase: HR_rest taken as 70 bpm until measured",
                t,
            )

    def _start_control(self, t: float) -> None:
        """The first exercise tick: close the rest, and start the mode's control."""
        self._close_rest(t)
        self._control_started = True
        self._mode.start(t, hr_rest=self.hr_rest, er_start=self.safety.last_er_target)

    async def _control_tick(self, d: TickDecision) -> None:
        """Ask the mode for ER_T, supervise it, log the row, then send the cue."""
        assert d.phase is not None
        k, t, phase, t_prof = d.k, d.t, d.phase, d.t_prof
        hr, er = self.pipeline.hr_mean(t), self.pipeline.er_mean(t)
        resp = self.pipeline.resp_last(t)
        vo2 = self._vo2.update(hr, er, resp)
        mode = self._mode
        u, control_ok = await mode.decide(
            ControlInputs(
                t=t,
                t_prof=t_prof,
                phase=phase,
                hr=hr,
                hr_usable=sf.hr_is_usable(self.safety, t) and math.isfinite(hr),
                er=er,
                resp=resp,
                vo2=vo2,
                held=self.safety.last_er_target,
                # a third of a tick at most: on a sped-up clock the wall deadline is many ticks
                design_wait_s=min(
                    self.config.controller_deadline_s, self.clock.wall_seconds(0.3 * TS)
                ),
            )
        )
        # HR can reach the rules often enough for none of theirs to fire and still be too
        # sparse for the 10-s mean (2 s of every 5): the mean is what the controller
        # steers by, so without it HR is missing for the cues too
        self.safety, cue = sf.supervise(
            self.safety,
            t,
            u,
            er_est=er if math.isfinite(er) else None,
            hr_ok=math.isfinite(hr),
            control_ok=control_ok,
            hr_why="too sparse for the tick's 10-s mean (fewer than 5 valid seconds of 10)",
        )
        self._alarms.safety_events(cue.events)
        mode.tell(u, cue.er_target)
        self._slot.check_designs(t)
        row = self._log_row(
            k,
            t,
            phase.name,
            hr=hr,
            resp=resp,
            er=er,
            cue=cue,
            vo2=vo2,
            publish=False,
            **self._period(t_prof),
        )
        # the row first, then the cue (TickOutput.after_row)
        await self._out.after_row(
            cue,
            row,
            self._outbox.store(row),
            wait_s=self._cue_log_wait_s,
            before=self.safety,
            now=lambda: self.safety,
            phase=phase.name,
            left=d.left,
            prbs_bit=mode.cue_bit(phase),
        )

    def _log_row(
        self,
        k: int,
        t: float,
        phase: str,
        *,
        publish: bool = True,
        **values: Any,
    ) -> dict[str, Any]:
        """The control-log row of tick ``k`` (:func:`~cardiopace.runtime.session.tick.
        tick_row` of ``values``), kept as :attr:`last_tick`; with ``publish``, sent to the
        clinician's live view (a control tick sends it once its cue is decided for good:
        :meth:`TickOutput.release`)."""
        t_prof = t - self.config.protocol.rest_s
        row = tick_row(
            self.sid,
            k,
            t,
            phase,
            hr_rest=self.hr_rest,
            controller=self._slot.log_fields(t_prof),
            **values,
        )
        self._out.keep_tick(row, list(self.alarms.values()), self.loop_is_on)
        if publish:
            self._out.publish_tick()
        return row

    # -- views -------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The live state for ``GET /api/sessions/{id}``."""
        now = self.clock.now()
        _, phase, left = self.config.protocol.phase_at(now)
        return {
            "state": self.state,
            "phase": phase.name if self.state == "running" else self.phase,
            "phase_left_s": left,
            "t": now,
            "loop_on": self.loop_is_on,
            "hr_rest": self.hr_rest,
            "resp_rest": self.resp_rest,
            "latest": self.last_tick,
            "cue": None
            if self.cue is None
            else {
                "cue": self.cue.cue.value,
                "er_target": self.cue.er_target,
                "expires_at": self.cue.expires_at,
                "delivered": self.cue.deliver_to_subject,
            },
            "alarms": list(self.alarms.values()),
            "received": dict(self.received),
            "acknowledged": dict(self.acknowledged),
            "device_faults": self.faults,
            "rejected": dict(self.rejected),
            "implausible_hr": self.pipeline.implausible_hr,
            # direct HR records that came in order but after their second had gone out
            # (buffered across a lost connection): stored, not in the estimate
            "late_hr": self.pipeline.late_hr,
            "ticks_missed": self.ticks_missed,
            # session time minus device time (s), as mapped at the device's first batch
            # (or after a clock restart); None before any data
            "device_clock_offset_s": self._feed.offset,
            "device": getattr(self.device, "emitted", None),
            "rejected_designs": self._slot.rejected_designs,
        }
