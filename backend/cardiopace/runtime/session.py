"""One live session: device samples in, the 10-s control tick, the store and the bus out.

:class:`SessionRunner` is the asyncio side of a session. Its :meth:`SessionRunner.run`
runs these tasks until the protocol ends, the session is stopped, or it is cancelled
(server shutdown: the session is then *interrupted*, its data intact):

- the device (:class:`~cardiopace.devices.base.DeviceClient`), which pushes records into
  :meth:`on_samples`; device time is mapped to session time by the offset seen on the
  first batch, mapped again when the device clock restarts (a batch of two or more
  records, every one of them more than ``_CLOCK_RESTART_S`` = 5 s behind its stream's
  last record: a belt or gateway that rebooted; a lone late record is still rejected);
- the watchdog, every session second: the streaming estimators
  (:class:`~cardiopace.runtime.pipeline.SignalPipeline`), the safety rules' HR intake and
  watchdog (:mod:`cardiopace.science.safety`), and the live samples on the bus;
- the writer, every ``flush_s`` of wall time: the raw records in one committed
  transaction per batch (:class:`~cardiopace.runtime.writer.StoreWriter`); only then are
  they *acknowledged* (counted in :attr:`acknowledged` and announced on the bus). Records
  and control-log rows whose write failed are kept and written again (samples at the
  next flush, log rows with the next tick's); none of these writes is cancelled with the
  session, which waits for them before it ends;
- the control tick, every 10 session seconds (computed ``_DATA_LATENCY_S`` = 2 s after the
  period's end, once its last records are in, plus ``_WALL_SLACK_S`` = 0.1 s of wall time
  in session seconds on a sped-up clock): in the rest phase HR is logged and HR_rest
  and RespR_rest are measured (mean of the rest's last 2 minutes); then the session's
  controller runs in a worker thread with a wall-clock deadline (an H∞ redesign never blocks
  the event loop; a late call leaves ER_T held and raises an alarm), the safety rules turn
  its ER_T into the cue, the cue goes to the device (the simulator's virtual subject
  follows it) and to the subject screen. The tick's control-log row is stored before
  the cue is sent (waited for ``_CUE_LOG_WAIT_S`` = 0.25 s of wall time at most, and at
  most a twentieth of a tick on a sped-up clock), so that a process that dies in
  between has stored every cue the subject saw, and a resumed session is rate limited
  from the last of them. The cue then goes out as things stand after the wait
  (:meth:`SessionRunner._send_tick_cue`: not after a stop or a fenced row, advisory
  after a loop-off, and, when the session is cancelled meanwhile, sent only once its
  row is stored).
  The first controller design (``controller.reset``) runs in a worker thread too, with
  the same deadline (and a third of a tick at most): until it succeeds no controller is
  in charge, the cue is MAINTAIN at the band's lower edge (at the last ER_T in a
  resumed session) and the high alarm ``controller_unavailable`` is active; a failed
  design is made again at the next tick, a late one is waited for without holding the
  ticks up.
  Ticks keep to their schedule: a tick that would start more than ``_tick_grace_s``
  after its time (half a tick plus the wall slack, under a tick) or sooner than
  ``_MIN_TICK_GAP_S`` = 4 s after the end of the one before (the loop was held up: a slow
  controller or store, a stalled event loop) is *missed*, not replayed: it is logged
  with its period's measurements and no cue (reason ``tick_missed``), counted in
  :attr:`ticks_missed`, and the next tick takes one rate-limited step. Replayed, the
  missed ticks would take one step each, at once: ER_T would climb the band in a
  fraction of a second. The protocol's last tick is never missed.

Alarms: those of the safety rules, plus the runtime's own technical alarms:
``er_missing`` (no accelerometer or cadence record for 5 s while exercising: ER_T does
not rise and the cue is MAINTAIN until it is back), ``device_fault`` (bad bytes or
frames, at most one per 10 s; a device clock that restarted), ``device_lost`` (the
transport stopped), ``design_rejected`` (a controller redesign failed, timed out or was
unstable; the last good controller stays in charge), ``controller_late`` (the controller
did not answer within its deadline), ``controller_unavailable`` (high: no first
controller design yet), ``ticks_missed`` (control ticks skipped; cleared at the next tick
on time), ``store_error`` (high; cleared only once every sample and control-log row
waiting has been stored, and never if some were lost), and ``hr_unavailable`` of the
safety rules whenever the tick's 10-s HR mean is missing (fewer than 5 valid seconds out
of 10: also HR that comes and goes too briefly for the other HR rules to fire).

VO2: once the rest phase has given HR_rest and RespR_rest, a streaming
Hammerstein estimator (:class:`~cardiopace.science.vo2.Vo2Estimator`, the exercise's thesis
preset as printed, the model the thesis ran in real time, or the subject's personal model)
turns each tick's HR, ER_est and RespR into VO2_est, logged beside the HR log in every
protocol (walking has no thesis preset: no VO2_est without a personal model). The protocol's
mode chooses ER_T: the HR controller (``hr``), the PRBS bit's level (``prbs``, open loop),
the self-biofeedback rule (``vo2-sbf``) or the model-based VO2 controller (``vo2-control``);
every ER_T goes through the same safety supervisor (band, rate limit, HR ceiling, stale
data). The logged VO2_est is floored at VO2rest: the printed rowing preset reads Δ%VO2 =
-0.134 at rest inputs (outside its exercise-only identification data), which would give a
VO2 below rest, or below zero, in the first ticks of exercise. Zeroing the preset's rest
output instead would shift every exercising value up by 0.134 VO2max and put the thesis's 10
ml/min/kg low target out of the band's reach, which the thesis's own rowing sessions
contradict.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import functools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.devices.base import DeviceClient, DeviceFault
from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.runtime.bus import Bus, cues_topic, live_topic, marker_message
from cardiopace.runtime.clock import SessionClock, mmss
from cardiopace.runtime.design_worker import start_worker
from cardiopace.runtime.pipeline import OUT_OF_ORDER, SignalPipeline
from cardiopace.runtime.protocols import Phase, Protocol
from cardiopace.runtime.writer import Fenced, FenceLike, StoreWriter
from cardiopace.science import safety as sf
from cardiopace.science.controllers import ControlContext, Controller
from cardiopace.science.cues import Cue
from cardiopace.science.hammerstein import HammersteinModel
from cardiopace.science.presets import MEAN_MODEL, TS, exercise_spec
from cardiopace.science.vo2 import (
    Vo2Baseline,
    Vo2Estimator,
    vo2_baseline,
    vo2_inputs,
)
from cardiopace.science.vo2_control import (
    SbfController,
    Vo2ControlContext,
    Vo2ModelController,
)
from cardiopace.science.vo2_presets import vo2_preset
from cardiopace.store import models as m
from cardiopace.store.db import insert_samples

__all__ = ["RunnerConfig", "SessionRunner", "SubjectInfo"]

_log = logging.getLogger(__name__)
_T = TypeVar("_T")

_REST_WINDOW_S = 120.0
_ER_MISSING_S = 5.0
_FAULT_ALARM_EVERY_S = 10.0
_MAX_STEP_HZ = 0.1  # ER_T's largest rise per tick
_MAX_FALL_HZ = 0.5  # ER_T's largest fall per tick in an HR protocol (see SessionRunner)
_HR_LATENCY_S = 1.5
_DATA_LATENCY_S = 2.0
_WALL_SLACK_S = 0.1
_START_GRACE_S = 5.0
# session s from one tick's end to the next tick's start: a tick whose controller used
# its whole 5-s deadline (real time) still leaves the next one its turn
_MIN_TICK_GAP_S = 0.4 * TS
_CLOCK_RESTART_S = 5.0  # a whole batch this far behind its streams: the device clock restarted
_FUTURE_S = 60.0  # a record this far ahead of the session clock: a garbled time stamp
FUTURE = "in-the-future"
"""Why a record was refused: stamped more than :data:`_FUTURE_S` ahead of the session."""


_CUE_LOG_WAIT_S = 0.25  # wall s at most that a cue waits for its control-log row's commit
_CUE_LOG_WAIT_TICKS = 0.05  # and at most this share of a tick, on a sped-up clock
_FINISH_RETRIES = 3  # last attempts at storing what is waiting when the session ends
_FINISH_RETRY_WAIT_S = 0.5  # wall s between them
_RESP_REST_DEFAULT = 12.0  # breaths/min, a resting adult's typical rate (12-20)


async def wait_done(fut: asyncio.Future[Any], timeout: float | None) -> bool:
    """Wait up to ``timeout`` s (None: without limit) for ``fut``; True if it is done.

    A timeout leaves ``fut`` running, and a cancellation of the waiting task always
    propagates. ``asyncio.wait_for(asyncio.shield(fut), t)``, used here before, loses the
    cancellation on Python 3.11 when ``fut`` completes in the same loop iteration as the
    cancel: it returns ``fut``'s result instead (CPython gh-86296; 3.12 rebuilt ``wait_for``
    on ``asyncio.timeout``, python/cpython#98518). A
    server's shutdown then failed to interrupt a session whose controller had just
    answered, and it ran on to its end.
    """
    done, _ = await asyncio.wait({fut}, timeout=timeout)
    return bool(done)


@dataclass(frozen=True, slots=True)
class SubjectInfo:
    """What the VO2 estimator needs to know about the subject.

    Attributes
    ----------
    age : float, years
    sex : str
    mass_kg : float, kg
    height_cm : float, cm
    vo2max, vo2rest : float or None, ml/min/kg
        Measured values; they replace the formulas when given.
    """

    age: float
    sex: str
    mass_kg: float
    height_cm: float
    vo2max: float | None = None
    vo2rest: float | None = None


@dataclass(slots=True)
class RunnerConfig:
    """What a runner needs to know about its session.

    Attributes
    ----------
    session_id : int
    exercise : str
    protocol : Protocol
    controller : str
        A name of :data:`cardiopace.science.registry.CONTROLLERS`.
    age : float, years
    hr_ceiling_bpm : float or None, bpm
    band : tuple of float or None, Hz
        Narrowed band (inside the exercise's); None for the exercise's own.
    time_scale : float
        Session seconds per wall second.
    loop_on : bool
        Cues go to the subject from the start (else advisory until switched on).
    t_start : float, s
        Session time to start from (a resumed session continues).
    hr_rest, resp_rest : float or None
        Already measured (a resumed session); then the rest phase is not repeated.
    theta0 : tuple of 4 float
        Model the controller starts from.
    flush_s : float, s (wall)
        Raw-sample batch period.
    controller_deadline_s : float, s (wall)
        Longest wait for one controller update (an H∞ redesign has its own 2-s deadline).
    device_id : int or None
        The registered device the session reads (None for an ad-hoc simulator).
    subject : SubjectInfo or None
        For the VO2 estimator (None: no VO2_est).
    vo2_model : HammersteinModel or None
        The subject's personal VO2 model; None for the exercise's thesis preset.
    stored_until : dict of str to float, s
        A resumed session's last stored sample time per stream (``hr``, ``rr``, ...),
        for a replaying device (the simulator) only: the runner before may have stored
        samples past its last logged tick, and this one starts from that tick and makes
        them again, so its samples up to these times are not stored again. Empty for a
        live device, whose every record is new.
    last_er_target : float or None, Hz
        A resumed or taken-over session's last cued ER_T (None: the session starts
        from rest, or was interrupted before its first cue). The supervisor limits the
        first cue against it, and the controller starts from it
        (``ControlContext.er_start``; ``Vo2ControlContext.er_start`` in a VO2 protocol).
    continued : str or None
        ``"resumed"`` (by a clinician, after an interruption) or ``"taken over"`` (by
        this process, in a cluster) for a session that continues; None for one that
        starts. A session that continues puts a marker at ``t_start`` on its timeline,
        by ``system``, so that its report shows where and how it went on.
    """

    session_id: int
    exercise: str
    protocol: Protocol
    controller: str
    age: float
    hr_ceiling_bpm: float | None = None
    band: tuple[float, float] | None = None
    time_scale: float = 1.0
    loop_on: bool = False
    t_start: float = 0.0
    hr_rest: float | None = None
    resp_rest: float | None = None
    theta0: tuple[float, float, float, float] = MEAN_MODEL
    flush_s: float = 0.5
    controller_deadline_s: float = 5.0
    device_id: int | None = None
    subject: SubjectInfo | None = None
    vo2_model: HammersteinModel | None = None
    stored_until: dict[str, float] = field(default_factory=dict)
    last_er_target: float | None = None
    continued: str | None = None


@dataclass(slots=True)
class _Buffers:
    rr: list[dict[str, Any]] = field(default_factory=list)
    acc: list[dict[str, Any]] = field(default_factory=list)
    resp: list[dict[str, Any]] = field(default_factory=list)
    hr: list[dict[str, Any]] = field(default_factory=list)
    er: list[dict[str, Any]] = field(default_factory=list)

    def take(self) -> dict[str, list[dict[str, Any]]]:
        out = {"rr": self.rr, "acc": self.acc, "resp": self.resp, "hr": self.hr, "er": self.er}
        self.rr, self.acc, self.resp, self.hr, self.er = [], [], [], [], []
        return out

    def put_back(self, rows: dict[str, list[dict[str, Any]]]) -> None:
        for k, v in rows.items():
            getattr(self, k)[:0] = v


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _first_design(ctrl: Controller, ctx: ControlContext, warm: bool) -> None:
    if warm:
        # a design does not wait for a synthesis worker that is (re)starting: after a
        # timed-out design killed it, the next attempt would fail the same way
        start_worker()
    ctrl.reset(ctx)


def _insert_log_row(row: dict[str, Any], db: Session) -> None:
    db.execute(sa.insert(m.ControlLogEntry), [row])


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
        self.fence = fence
        self.device = device
        self.writer = writer
        self.bus = bus
        self._controller_factory = controller_factory
        spec = exercise_spec(config.exercise)
        self.band = config.band or spec.band
        self.unit = spec.unit
        self.clock = SessionClock(config.time_scale, t0=config.t_start)
        # Records arrive in batches and the event loop may be late by a fraction of a
        # second of wall time: on a sped-up clock that is many session seconds, so the
        # estimators wait for late records that long, and the tick and the watchdog too.
        self._slack_s = _WALL_SLACK_S * config.time_scale
        self.pipeline = SignalPipeline(
            config.exercise, t0=config.t_start, hr_latency_s=_HR_LATENCY_S + self._slack_s
        )
        self._data_latency_s = _DATA_LATENCY_S + self._slack_s
        # How late a tick may start: half a tick, plus the wall slack, but always less
        # than a tick, so that two ticks never run back to back
        self._tick_grace_s = min(0.5 * TS + self._slack_s, 0.9 * TS)
        # wall s a control tick waits for its log row's commit before it cues: a commit
        # takes ms; a slow or failing store must not hold the cue up for long
        self._cue_log_wait_s = min(_CUE_LOG_WAIT_S, _CUE_LOG_WAIT_TICKS * TS / config.time_scale)
        # In HR protocols ER_T may fall by _MAX_FALL_HZ in one tick (30 steps, revolutions
        # or strokes per minute: about half the walking and cycling band, more than the
        # whole rowing band): a fall limited to _MAX_STEP_HZ held the cadence up while HR
        # overshot (docs/measured.md, "The service's rate limit, made one-sided"). It is not the
        # band's width: from the top, one tick may not cue the subject nearly to a halt
        # (abrupt stopping is what a cool-down avoids). The VO2 and PRBS protocols keep
        # the symmetric limit: their cadence targets were not measured so (the SBF rule's
        # target can start below the cadence the subject already has, and a free fall
        # would cue SLOW DOWN while VO2 is below its target).
        self._max_fall_hz: float | None = _MAX_FALL_HZ if config.protocol.mode == "hr" else None
        self.safety = sf.safety_init(
            sf.SafetyConfig(
                band=self.band,
                age=config.age,
                hr_ceiling_bpm=config.hr_ceiling_bpm,
                max_step_hz=_MAX_STEP_HZ,
                max_fall_hz=self._max_fall_hz,
                start_in_advisory=not config.loop_on,
            ),
            # a belt needs a few beats before its first HR: the no-HR watchdog starts later
            config.t_start + _START_GRACE_S,
            # a session that continues: its first cue is limited against its last one
            last_er_target=config.last_er_target,
        )
        self.sid = config.session_id
        self.clock_start = config.t_start
        self.state = "running"
        self.phase = ""
        self.hr_rest = config.hr_rest
        self.resp_rest = config.resp_rest
        self.controller: Controller | None = None
        self.cue: sf.SupervisedCue | None = None
        self.last_tick: dict[str, Any] | None = None
        self.received: dict[str, int] = {"rr": 0, "acc": 0, "resp": 0, "hr": 0, "cadence": 0}
        self.acknowledged: dict[str, int] = {"rr": 0, "acc": 0, "resp": 0, "hr": 0, "er": 0}
        self.faults = 0
        self.rejected: dict[str, int] = {}
        self.ticks = 0
        self.alarms: dict[str, dict[str, Any]] = {}
        self._buf = _Buffers()
        self._offset: float | None = None
        self._stop = asyncio.Event()
        self._stopped_by: str | None = None
        self._pending_update: asyncio.Future[float] | None = None
        self._last_fault_alarm = -math.inf
        self._recv_wall: float | None = None
        self._new_rr: list[tuple[float, float]] = []
        self._implausible: list[tuple[float, float]] = []
        self._tasks: set[asyncio.Future[Any]] = set()
        self._flush_inflight: asyncio.Future[None] | None = None
        self._ingested = 0  # the device's last batch all stored
        self._ingested_changed = asyncio.Event()
        # set once the session's last data are stored (also after a cancellation)
        self.finished = asyncio.Event()
        # another server process took the session over (its lease was lost): end here
        # without storing a final state or announcing the end, which belong to the new owner
        self.abandoned = False
        self._design_events = 0
        self.vo2_baseline: Vo2Baseline | None = None
        self._vo2: Vo2Estimator | None = None
        self._vo2_controller: SbfController | Vo2ModelController | None = None
        self._vo2_last: float | None = None
        self._control_started = False
        self._rest_closed = False
        self._control_ctx: ControlContext | None = None
        self._design: asyncio.Future[None] | None = None  # the first design, in flight
        self._design_ctrl: Controller | None = None
        self._design_er_start: float | None = None  # the er_start it was designed with
        self._design_attempts = 0
        self.ticks_missed = 0
        # device clock: each stream's last record in session time (restart detection)
        self._stream_last: dict[type[Sample], float] = {}
        # store: failures not yet made good
        self._samples_failing = False
        self._log_pending: list[dict[str, Any]] = []
        # each waiting row's outcome, by its tick (one row each): what the tick waits for
        self._log_outcome: dict[int, asyncio.Future[str]] = {}
        self._log_unconfirmed = 0  # control-log rows queued, not yet known stored
        self._log_lost = 0
        # ticks whose stored row must still be marked not delivered (the UPDATE failed),
        # and whether as held back (not sent at all)
        self._undeliver_waiting: dict[int, bool] = {}

    # -- the device sink ---------------------------------------------------------------

    def on_samples(self, samples: Sequence[Sample]) -> int:
        """Take a batch from the device (device clock), store and process it; the number
        of its records not taken.

        Records the estimators drop (not after their stream's previous record, a repeated
        time stamp included, or a value they cannot take) are not stored as good values:
        they are counted in :attr:`rejected` and raise a ``device_fault`` alarm. A batch
        that shows the device clock restarted maps the device clock afresh first (see the
        module docstring), with a ``device_fault`` alarm that says so.
        """
        if not samples:
            return 0
        now = self.clock.now()
        if self._offset is None:
            self._offset = now - max(s.t for s in samples)
        elif self._clock_restarted(samples, self._offset) or self._clock_jumped(
            samples, self._offset, now
        ):
            old = self._offset
            self._offset = now - max(s.t for s in samples)
            self._clock_restart_fault(self._offset - old, now)
        off = self._offset
        # a record stamped far ahead of the session (a garbled time stamp) is refused: it
        # would be stored as hours or years of session and end up in the report
        ahead = [s.t + off > now + _FUTURE_S for s in samples]
        taken = [s for s, a in zip(samples, ahead, strict=True) if not a] if any(ahead) else samples
        try:
            got: Sequence[str | None] = self.pipeline.add(taken, off)
        except ValueError as exc:  # a stream the estimators cannot take: keep the data
            got = [None] * len(taken)
            self._fault(DeviceFault("invalid-sample", f"records not processed: {exc}"))
        it = iter(got)
        verdicts = [FUTURE if a else next(it) for a in ahead]
        sid = self.sid
        buf = self._buf
        dropped: dict[str, int] = {}
        for s, why in zip(samples, verdicts, strict=True):
            t = s.t + off
            if why is not None:
                dropped[why] = dropped.get(why, 0) + 1
            else:
                kind = type(s)
                self._stream_last[kind] = max(t, self._stream_last.get(kind, -math.inf))
            if isinstance(s, AccSample):
                self.received["acc"] += 1
                if why is None:
                    buf.acc.append({"session_id": sid, "t": t, "ax": s.ax, "ay": s.ay, "az": s.az})
            elif isinstance(s, RrSample):
                self.received["rr"] += 1
                if why is None:
                    buf.rr.append({"session_id": sid, "t": t, "rr_s": s.rr_s})
                    self._new_rr.append((t, s.rr_s))
            elif isinstance(s, RespSample):
                self.received["resp"] += 1
                if why is None:
                    buf.resp.append({"session_id": sid, "t": t, "value": s.value})
            elif isinstance(s, HrSample):
                self.received["hr"] += 1
                if why is None:
                    buf.hr.append({"session_id": sid, "t": t, "bpm": s.bpm})
            elif isinstance(s, CadenceSample):
                self.received["cadence"] += 1
                if why is None:  # ER as it is (the pipeline takes it so too)
                    buf.er.append({"session_id": sid, "t": t, "er_hz": s.hz})
            if why is not None:
                self.rejected[why] = self.rejected.get(why, 0) + 1
        if self._recv_wall is None:
            self._recv_wall = time.time()
        for why, n in dropped.items():
            what = (
                "not after their stream's previous record (repeated or backward time stamps)"
                if why == OUT_OF_ORDER
                else f"stamped more than {_FUTURE_S:.0f} s ahead of the session clock"
                if why == FUTURE
                else "with values the estimators cannot take"
            )
            self._fault(DeviceFault(why, f"{n} records {what}: not stored nor processed"))
        return sum(dropped.values())

    def _clock_restarted(self, samples: Sequence[Sample], off: float) -> bool:
        """True if every record of the batch lies more than ``_CLOCK_RESTART_S`` behind
        its stream's last record (records of a stream not seen yet say nothing). One
        late record is a late record, not a restart: it takes two."""
        if len(samples) < 2:
            return False
        behind = 0
        for s in samples:
            last = self._stream_last.get(type(s))
            if last is None:
                continue
            if s.t + off >= last - _CLOCK_RESTART_S:
                return False
            behind += 1
        return behind >= 2

    @staticmethod
    def _clock_jumped(samples: Sequence[Sample], off: float, now: float) -> bool:
        """True if every record of a batch of two or more lies more than ``_FUTURE_S``
        ahead of the session clock: the device clock was set forward. One such record
        is a garbled time stamp, refused on its own."""
        return len(samples) >= 2 and all(s.t + off > now + _FUTURE_S for s in samples)

    def _clock_restart_fault(self, back_s: float, t: float) -> None:
        # not rate-limited like other device faults: the clinician must learn of this one
        self.faults += 1
        how = f"went back {back_s:.0f} s" if back_s >= 0 else f"went forward {-back_s:.0f} s"
        msg = (
            f"device clock restarted (it {how}: a sensor or gateway reboot, or its clock "
            "set?): its records are mapped to session time afresh"
        )
        _log.warning("session %s: %s", self.sid, msg)
        self._last_fault_alarm = t
        self._raise("device_fault", "low", f"clock-restart: {msg}", t, once=False)

    def on_fault(self, fault: DeviceFault) -> None:
        """Take a transport fault from the device."""
        self._fault(fault)

    def _fault(self, fault: DeviceFault) -> None:
        self.faults += 1
        _log.warning("session %s device fault (%s): %s", self.sid, fault.kind, fault.message)
        t = self.clock.now()
        if fault.fatal:
            self._raise("device_lost", "high", f"device stopped: {fault.message}", t)
        elif t - self._last_fault_alarm >= _FAULT_ALARM_EVERY_S:
            self._last_fault_alarm = t
            self._raise("device_fault", "low", f"{fault.kind}: {fault.message}", t, once=False)

    # -- alarms ------------------------------------------------------------------------

    def _raise(self, kind: str, priority: str, message: str, t: float, once: bool = True) -> None:
        if once and kind in self.alarms:
            return
        alarm = {"kind": kind, "priority": priority, "message": message, "t": t}
        self.alarms[kind] = alarm
        self.bus.publish(live_topic(self.sid), {"type": "alarm", "action": "raised", **alarm})
        sid = self.sid

        def job(db: Session) -> int:
            row = m.Alarm(session_id=sid, t=t, priority=priority, kind=kind, message=message)
            db.add(row)
            db.flush()
            return int(row.id)

        self._spawn(self._store_alarm(kind, t, job))

    async def _store_alarm(self, kind: str, t: float, job: Callable[[Session], int]) -> None:
        try:
            row_id = await self._submit(job)
        except Fenced:
            return
        except Exception:
            _log.exception("session %s: cannot store alarm %s", self.sid, kind)
            return
        # the acknowledge button needs the stored alarm's id
        self.bus.publish(
            live_topic(self.sid),
            {"type": "alarm", "action": "stored", "kind": kind, "t": t, "id": row_id},
        )

    def _clear(self, kind: str, message: str, t: float) -> None:
        if kind not in self.alarms:
            return
        # never before its raise: an alarm the watchdog raised at its clock's time can be
        # cleared by a record stamped earlier that came late (HR waits for late beats)
        t = max(t, float(self.alarms[kind]["t"]))
        del self.alarms[kind]
        self.bus.publish(
            live_topic(self.sid),
            {"type": "alarm", "action": "cleared", "kind": kind, "message": message, "t": t},
        )
        sid = self.sid

        # Jobs run in submission order, so the row of the raise is there by now.
        def job(db: Session) -> None:
            db.execute(
                sa.update(m.Alarm)
                .where(m.Alarm.session_id == sid, m.Alarm.kind == kind, m.Alarm.cleared_t.is_(None))
                .values(cleared_t=t)
            )

        self._spawn(self._submit_quiet(job))

    def _safety_events(self, events: Sequence[sf.SafetyEvent]) -> None:
        for ev in events:
            if ev.action is sf.EventAction.RAISED:
                self._raise(ev.kind.value, ev.priority.value, ev.message, ev.t)
            elif ev.action is sf.EventAction.CLEARED:
                self._clear(ev.kind.value, ev.message, ev.t)
            else:  # logged actions: stop, loop on / off, with who and when
                self._log_action(ev)
                if ev.kind is sf.EventKind.STOPPED:
                    # a stop may be the subject in distress: the clinician sees it at once
                    self._raise(ev.kind.value, ev.priority.value, ev.message, ev.t)

    def _log_action(self, ev: sf.SafetyEvent) -> None:
        sid, who = self.sid, ev.who or "system"
        detail = {"t": ev.t, "message": ev.message}
        self.bus.publish(
            live_topic(sid),
            {"type": "action", "kind": ev.kind.value, "who": who, "t": ev.t, "message": ev.message},
        )

        def job(db: Session) -> None:
            clinician_id = None
            if who.startswith("clinician:") and who[len("clinician:") :].isdigit():
                clinician_id = int(who[len("clinician:") :])
            db.add(
                m.AuditLogEntry(
                    who=who,
                    clinician_id=clinician_id,
                    action=f"session.{ev.kind.value}",
                    object_type="session",
                    object_id=str(sid),
                    detail=detail,
                )
            )

        self._spawn(self._submit_quiet(job))

    async def _submit(self, job: Callable[[Session], _T], *, rows: int = 1) -> _T:
        """Every store write of the session: through the writer, behind its fence (raises
        :class:`~cardiopace.runtime.writer.Fenced` when the write was dropped)."""
        return await self.writer.submit(job, fence=self.fence, rows=rows)

    async def _submit_quiet(self, job: Callable[[Session], None]) -> None:
        """A write nobody awaits: a fenced one is dropped without an exception."""
        with contextlib.suppress(Fenced):
            await self._submit(job)

    def _spawn(self, coro: Any) -> asyncio.Future[Any]:
        task: asyncio.Future[Any] = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # -- controls from the API ---------------------------------------------------------

    def loop_on(self, who: str) -> asyncio.Future[Any]:
        """Deliver cues to the subject from the next tick. Returns the store write of the
        loop's state (a runner that takes the session over reads it back)."""
        self.safety, events = sf.loop_on(self.safety, self.clock.now(), who)
        self._safety_events(events)
        return self._spawn(self._store_session(loop_on=True))

    def loop_off(self, who: str) -> asyncio.Future[Any]:
        """Back to advisory mode. Returns the store write, as :meth:`loop_on`."""
        self.safety, events = sf.loop_off(self.safety, self.clock.now(), who)
        self._safety_events(events)
        return self._spawn(self._store_session(loop_on=False))

    def stop(self, who: str) -> None:
        """End cues at once (STOP to the subject) and end the session."""
        t = self.clock.now()
        if self._stopped_by is None:
            self.safety, cue = sf.stop(self.safety, t, who)
            self._stopped_by = who
            self._send_cue(cue, t)
            self._safety_events(cue.events)
        self._stop.set()

    @property
    def loop_is_on(self) -> bool:
        """Cues are delivered to the subject."""
        return bool(self.safety.loop_on)

    # -- the main task -----------------------------------------------------------------

    async def run(self) -> str:
        """Run the session to its end; returns the final state."""
        # the loop's state is stored from the start (a session created with
        # loop_on_at_start is on without a loop_on call): a runner that continues the
        # session reads it back, and keeps delivering cues or not, as before
        self._spawn(self._store_session(state="running", started=True, loop_on=self.loop_is_on))
        if self.config.continued is not None:
            self._spawn(self._store_continued_marker())
        if "hinf" in self.config.controller:
            # warm the H∞ synthesis worker (about 1.2 s to start, its warm-up synthesis
            # included) during the rest phase, so the first design at the end of rest does
            # not wait for it
            self._spawn(asyncio.to_thread(start_worker))
        device_task = asyncio.ensure_future(self._run_device())
        flush_task = asyncio.ensure_future(self._flush_loop())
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
        with contextlib.suppress(Exception):
            self._advance_pipeline()
        inflight = self._flush_inflight
        if inflight is not None and not inflight.done():
            with contextlib.suppress(Exception):
                await inflight
        await self._flush()
        await self._settle()
        for _ in range(_FINISH_RETRIES):
            # what failed to store is still held: a few more tries before it is lost
            waiting = self._samples_failing or self._log_pending or self._undeliver_waiting
            if not waiting or self.abandoned:
                break
            await asyncio.sleep(_FINISH_RETRY_WAIT_S)
            await self._flush()
            if self._log_pending:
                await self._write_log()
            if self._undeliver_waiting:
                await self._write_undelivered()
            await self._settle()
        lost_rows = sum(len(v) for v in self._buf.take().values())
        if lost_rows or self._log_pending:
            self._log_lost += len(self._log_pending)
            _log.error(
                "session %s ends with %d sample(s) and %d control-log row(s) not stored",
                self.sid,
                lost_rows,
                len(self._log_pending),
            )
        if self._undeliver_waiting and not self.abandoned:
            _log.error(
                "session %s ends with control-log ticks %s stored as delivered, not sent",
                self.sid,
                sorted(self._undeliver_waiting),
            )
        if self.abandoned:
            self.finished.set()
            return
        await self._store_session(state=final, ended=True)
        self.bus.publish(live_topic(self.sid), {"type": "state", **self.snapshot()})
        self.bus.publish(live_topic(self.sid), {"type": "end", "state": final})
        self.bus.publish(cues_topic(self.sid), {"type": "end", "state": final})
        self.finished.set()

    async def _settle(self) -> None:
        """Wait for every write in flight, those they spawn included (an alarm)."""
        while self._tasks:
            await asyncio.gather(*tuple(self._tasks), return_exceptions=True)

    async def _run_device(self) -> None:
        try:
            await self.device.run(self)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a transport must not take the session down
            _log.exception("session %s device crashed", self.sid)
            self._fault(DeviceFault("crash", f"{type(exc).__name__}: {exc}", fatal=True))

    async def _store_session(
        self,
        *,
        state: str | None = None,
        started: bool = False,
        ended: bool = False,
        loop_on: bool | None = None,
    ) -> None:
        sid, phase = self.sid, self.phase or None
        hr_rest, resp_rest = _f(self.hr_rest), _f(self.resp_rest)
        resp_rest = resp_rest if resp_rest is None or 0 < resp_rest < 100 else None

        def job(db: Session) -> None:
            row = db.get(m.ExerciseSession, sid)
            if row is None:
                return
            now = dt.datetime.now(dt.UTC)
            if state is not None:
                row.state = state
            if started and row.started_at is None:
                row.started_at = now
            if ended:
                row.ended_at = now
            if loop_on is not None:
                row.loop_on = loop_on
            row.phase = phase
            if hr_rest is not None:
                row.hr_rest = hr_rest
                subj = db.get(m.Subject, row.subject_id)
                if subj is not None and subj.hr_rest is None:
                    subj.hr_rest = hr_rest
            if resp_rest is not None:
                row.resp_rest = resp_rest
                subj = db.get(m.Subject, row.subject_id)
                if subj is not None and subj.resp_rest is None:
                    subj.resp_rest = resp_rest

        await self._store_logged(job, "its state")

    async def _store_logged(self, job: Callable[[Session], _T], what: str) -> _T | None:
        """A store write the session goes on without: a fenced one is dropped, a failed
        one logged (both return None)."""
        try:
            return await self._submit(job)
        except Fenced:
            return None
        except Exception:
            _log.exception("session %s: cannot store %s", self.sid, what)
            return None

    async def _store_continued_marker(self) -> None:
        """The marker of a session that continues (``RunnerConfig.continued``)."""
        cfg = self.config
        how = cfg.continued or "resumed"
        t0 = cfg.t_start
        at = mmss(t0)
        if how == "taken over":
            note = f"Taken over at {at} by another server process"
        else:
            note = f"Resumed at {at} after an interruption, advisory until the loop is on"
        if cfg.last_er_target is not None:
            note += (
                f": the cues go on from the last one ({cfg.last_er_target:.2f} Hz), rate "
                "limited from it"
            )
        sid = self.sid

        def job(db: Session) -> int:
            marker = m.Marker(session_id=sid, t=t0, note=note, author="system")
            db.add(marker)
            db.flush()
            return marker.id

        marker_id = await self._store_logged(job, "its resume marker")
        if marker_id is not None:  # an open session page adds it to its timeline
            self.bus.publish(live_topic(sid), marker_message(marker_id, t0, note, "system"))

    # -- writer ------------------------------------------------------------------------

    async def _flush_loop(self) -> None:
        # A flush, once begun, is never cancelled: its rows are out of the buffer, and a
        # cancelled commit would lose them. The loop may be cancelled while it sleeps or
        # waits; _finish then awaits the flush in flight.
        while True:
            await asyncio.sleep(self.config.flush_s)
            self._flush_inflight = asyncio.ensure_future(self._flush())
            await asyncio.shield(self._flush_inflight)

    async def _flush(self) -> None:
        # every batch the device has handed over so far is in the buffer now (on_samples
        # buffers at once): once this commit is done, they are all stored
        delivered = getattr(self.device, "delivered", None)
        rows = self._buf.take()
        until = self.config.stored_until
        if until:
            rows = {
                k: [r for r in v if r["t"] > until[k]] if k in until else v for k, v in rows.items()
            }
        if not any(rows.values()):  # (nor any put back by a failed write)
            self._publish_stored(delivered)
            return

        def job(db: Session) -> dict[str, int]:
            return {k: insert_samples(db, k, v) for k, v in rows.items() if v}

        try:
            counts = await self._submit(job, rows=sum(len(v) for v in rows.values()))
        except Fenced:
            return  # dropped for good: the session's new owner stores its own
        except Exception as exc:
            self._buf.put_back(rows)
            self._samples_failing = True
            self._raise("store_error", "high", f"cannot store samples: {exc}", self.clock.now())
            return
        # the put-back rows were in this batch: no sample is waiting on a failure now
        self._samples_failing = False
        self._store_caught_up()
        for k, n in counts.items():
            self.acknowledged[k] += n
        self._publish_stored(delivered, always=True)

    def _publish_stored(self, delivered: int | None, *, always: bool = False) -> None:
        """Announce what is committed: the stored counts on the bus, and for a device that
        numbers its batches (:class:`~cardiopace.devices.websocket.WebSocketDevice`) the
        last batch whose records are all stored, to :meth:`until_ingested` (its endpoint
        answers ``accepted`` only then)."""
        if delivered is not None and delivered > self._ingested:
            self._ingested = delivered
            self._ingested_changed.set()
            self._ingested_changed = asyncio.Event()
        elif not always:
            return
        self.bus.publish(
            live_topic(self.sid), {"type": "stored", "acknowledged": dict(self.acknowledged)}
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
        deadline = time.monotonic() + timeout
        while self._ingested < batch:
            left = deadline - time.monotonic()
            if left <= 0 or self.finished.is_set():
                return False
            changed = self._ingested_changed
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(changed.wait(), timeout=min(left, 0.5))
        return True

    # -- watchdog: estimators, safety intake, live samples -----------------------------

    def _advance_pipeline(self) -> None:
        now = self.clock.now()
        out = self.pipeline.advance(now)
        # The safety rules take HR in time order. Implausible beats are known as they
        # arrive, the 1-Hz HR only hr_latency_s later: hold the beats back to merge them.
        horizon = now - self.pipeline.hr_latency_s
        self._implausible.extend(out.implausible)
        due = [x for x in self._implausible if x[0] <= horizon]
        self._implausible = [x for x in self._implausible if x[0] > horizon]
        for t, bpm in sorted([*due, *((t, v) for t, v in out.hr if math.isfinite(v))]):
            last = self.safety.last_sample_t
            if last is not None and t < last:
                continue  # a late record: the rules have moved past its time
            self.safety, ev = sf.on_hr_sample(self.safety, t, bpm)
            self._safety_events(ev)
        if self.received["rr"]:
            # HR from R-R beats is stored as the 1-Hz series; a device that sends HR
            # values has them stored as they came (on_samples)
            for t, bpm in out.hr:
                if math.isfinite(bpm):
                    self._buf.hr.append({"session_id": self.sid, "t": t, "bpm": bpm})
        # (cadence records were stored as they came, by on_samples)
        for t, hz in out.er[: len(out.er) - out.cadence]:
            self._buf.er.append({"session_id": self.sid, "t": t, "er_hz": hz})
        self.safety, ev = sf.check(self.safety, max(now - self._slack_s, self.clock_start))
        self._safety_events(ev)
        self._check_er(now - self._slack_s)
        rr, self._new_rr = self._new_rr, []
        if out.hr or out.er or out.resp or rr:
            recv, self._recv_wall = self._recv_wall, None
            self.bus.publish(
                live_topic(self.sid),
                {
                    "type": "samples",
                    "t": now,
                    "hr": [[t, _f(v)] for t, v in out.hr],
                    "er": [[t, v] for t, v in out.er],
                    "resp": [[t, v] for t, v in out.resp],
                    "rr": [[t, v] for t, v in rr],
                    "received_at": recv,
                    "published_at": time.time(),
                },
            )

    def _check_er(self, now: float) -> None:
        _, phase, _ = self.config.protocol.phase_at(now)
        if phase.is_rest:
            return
        last = self.pipeline.last_er_input_t
        if last is None or now - last > _ER_MISSING_S:
            self._raise("er_missing", "medium", "no cadence data for 5 s: ER unknown", now)
        else:
            self._clear("er_missing", "cadence data again", now)

    async def _watch_loop(self) -> None:
        t = math.floor(self.clock.now()) + 1.0
        while True:
            await self.clock.sleep_until(t)
            try:
                self._advance_pipeline()
            except Exception:
                _log.exception("session %s: the estimators failed on this batch", self.sid)
            t = max(t + 1.0, math.floor(self.clock.now()))

    # -- the control tick --------------------------------------------------------------

    def _due(self, k: int) -> float:
        """Session time at which tick ``k`` runs: its period's records are in by then."""
        return k * TS + self._data_latency_s

    async def _tick_loop(self) -> str:
        # Tick k at t = 10 k logs the period (t - 10, t] just ended and, while the
        # protocol lasts, cues the next one: phase_at(t) is the phase about to run.
        proto = self.config.protocol
        end = proto.duration_s
        k_end = math.ceil(end / TS - 1e-9)  # the final tick: never skipped
        k = math.floor(self.config.t_start / TS + 1e-9) + 1
        expected = k  # the next tick of the schedule
        last_end = -math.inf
        while True:
            # a tick that overran (held up inside) must not be followed at once by the next
            while k < k_end and self._due(k) < last_end + _MIN_TICK_GAP_S:
                k += 1
            t = k * TS
            # wait for the period's last records: they arrive in batches, and the 1-Hz HR
            # of a second is emitted hr_latency_s after it
            sleep = asyncio.ensure_future(self.clock.sleep_until(self._due(k)))
            stop = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait({sleep, stop}, return_when=asyncio.FIRST_COMPLETED)
            sleep.cancel()
            stop.cancel()
            if self._stop.is_set():
                return "stopped"
            now = self.clock.now()
            if k < k_end and now - self._due(k) > self._tick_grace_s:
                # woken too late (the event loop was held up): on to the first tick still
                # in time, one step, rather than one step for each tick missed
                first_in_time = math.ceil((now - self._tick_grace_s - self._data_latency_s) / TS)
                k = min(k_end, max(k + 1, first_in_time))
                continue
            self._advance_pipeline()
            if k > expected:
                self._missed_ticks(expected, k, now)
            else:
                self._clear("ticks_missed", "control ticks on time again", now)
            done = t >= end - 1e-9
            _, phase, left = proto.phase_at(min(t, end - 1e-6))
            if phase.name != self.phase:
                self.phase = phase.name
                self._spawn(self._store_session())
            if done:
                await self._final_tick(k, t, phase.name)
                return "finished"
            if phase.is_rest:
                await self._rest_tick(k, t, phase.name, left)
            else:
                if not self._control_started:
                    await self._start_control(t)
                await self._control_tick(k, t, phase, left, t - proto.rest_s)
            last_end = self.clock.now()
            k += 1
            expected = k

    def _missed_ticks(self, first: int, k: int, now: float) -> None:
        """Log ticks ``first`` to ``k - 1``, which were due but not run, and alarm.

        Each keeps its period's row (HR, ER, respiration, VO2_est, targets) with no cue
        and reason ``tick_missed``; no controller or safety step is taken for it.
        """
        proto = self.config.protocol
        n = k - first
        self.ticks_missed += n
        late = now - self._due(first)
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
            t_prof = t - proto.rest_s
            _, phase, _ = proto.phase_at(min(t, proto.duration_s - 1e-6))
            if not phase.is_rest:
                self._close_rest(t)
            hr, er = self.pipeline.hr_mean(t), self.pipeline.er_mean(t)
            resp = self.pipeline.resp_last(t)
            row = self._log_row(
                j,
                t,
                phase.name,
                hr=hr,
                resp=resp,
                target=self._period_target(t_prof),
                er=er,
                vo2=self._vo2_update(hr, er, resp),
                vo2_target=self._period_vo2_target(t_prof),
                prbs_bit=self._prbs_bit_logged(t_prof),
            )
            row["reason"] = "tick_missed"
            self._store_tick(row)
        self._raise(
            "ticks_missed",
            "medium",
            f"{n} control tick(s) missed from t = {first * TS:g} s (the loop was held up "
            f"{late:.0f} s): skipped, not replayed (ER_T held meanwhile)",
            now,
        )

    def _period_target(self, t_prof: float) -> float | None:
        """HR_T of the period (t - 10, t] that a tick logs (None in the rest phase)."""
        if t_prof - TS < -1e-9 or self.config.protocol.mode != "hr":
            return None
        return self.config.protocol.profile.target(t_prof - TS)

    async def _final_tick(self, k: int, t: float, phase: str) -> None:
        t_prof = t - self.config.protocol.rest_s
        hr, er = self.pipeline.hr_mean(t), self.pipeline.er_mean(t)
        resp = self.pipeline.resp_last(t)
        row = self._log_row(
            k,
            t,
            phase,
            hr=hr,
            resp=resp,
            target=self._period_target(t_prof),
            er=er,
            vo2=self._vo2_update(hr, er, resp),
            vo2_target=self._period_vo2_target(t_prof),
            prbs_bit=self._prbs_bit_logged(t_prof),
        )
        self._store_tick(row)

    async def _rest_tick(self, k: int, t: float, phase: str, left: float) -> None:
        hr = self.pipeline.hr_mean(t)
        resp = self.pipeline.resp_last(t)
        row = self._log_row(k, t, phase, hr=hr, resp=resp, er=self.pipeline.er_mean(t))
        self.bus.publish(
            cues_topic(self.sid),
            {
                "type": "cue",
                "cue": "rest",
                "er_target": None,
                "beep_period_s": None,
                "phase": phase,
                "phase_left_s": left,
                "unit": self.unit,
                "expires_in_s": self.safety.config.cue_ttl_s / self.clock.time_scale,
                "issued_at_unix": time.time(),
            },
        )
        self._store_tick(row)

    def _close_rest(self, t: float) -> None:
        """Once, at the first exercise tick, run or missed: HR_rest and RespR_rest from the
        rest's last 2 minutes (unless known), then the VO2 estimator. A missed first tick
        closes the rest too, so that its row, like every exercise row, has its VO2_est."""
        if self._rest_closed:
            return
        self._rest_closed = True
        if self.hr_rest is None:
            # the rest's last 2 minutes, even when the first exercise tick was missed
            t_rest = min(t, self.config.protocol.rest_s)
            vals = [
                v
                for tt, v in self.pipeline.hr_hist
                if t_rest - _REST_WINDOW_S < tt <= t_rest and math.isfinite(v)
            ]
            self.hr_rest = float(np.mean(vals)) if len(vals) >= 10 else None
            resp = [
                v for tt, v in self.pipeline.resp_hist if t_rest - _REST_WINDOW_S < tt <= t_rest
            ]
            self.resp_rest = float(np.mean(resp)) if resp else None
            if self.resp_rest is None and self.config.subject is not None:
                self._raise(
                    "resp_rest_unknown",
                    "low",
                    f"no respiratory rate in the rest phase: RespR_rest taken as "
                    f"{_RESP_REST_DEFAULT:g} breaths/min for the VO2 estimate",
                    t,
                )
            if self.hr_rest is None:
                self._raise(
                    "hr_rest_unknown",
                    "medium",
                    "no HR in the rest phase: HR_rest taken as 70 bpm until measured",
                    t,
                )
            self._spawn(self._store_session())
        self._start_vo2(t)

    async def _start_control(self, t: float) -> None:
        self._close_rest(t)
        self._control_started = True
        mode = self.config.protocol.mode
        if mode in ("vo2-sbf", "vo2-control"):
            if self._vo2 is None or self.vo2_baseline is None:
                self._raise(
                    "vo2_unavailable",
                    "high",
                    "no VO2 estimate for this exercise or subject: the VO2 protocol holds "
                    "ER_T at the band's midpoint",
                    t,
                )
                return
            vctl: SbfController | Vo2ModelController = (
                SbfController() if mode == "vo2-sbf" else Vo2ModelController()
            )
            try:
                vctx = Vo2ControlContext(
                    band=self.band,
                    ts=TS,
                    target=self._vo2_target_fn,
                    max_step_hz=_MAX_STEP_HZ,
                    model=self._vo2.model,
                    baseline=self.vo2_baseline,
                    # a resumed session's last cue: the controller goes on from it
                    er_start=self.safety.last_er_target,
                )
                vctl.reset(vctx)
            except Exception as exc:
                # the session goes on, as without a VO2 estimate: ER_T at the midpoint
                _log.exception("session %s: the VO2 controller could not start", self.sid)
                self._raise(
                    "vo2_unavailable",
                    "high",
                    f"the VO2 controller could not start ({exc}): the VO2 protocol holds "
                    "ER_T at the band's midpoint",
                    t,
                )
                return
            self._vo2_controller = vctl
            return
        if mode == "prbs":
            return  # open loop: ER_T is the bit's level
        self._control_ctx = ControlContext(
            band=self.band,
            hr_rest=self.hr_rest or 70.0,
            ts=TS,
            target=self.config.protocol.profile.target,
            max_step_hz=_MAX_STEP_HZ,
            max_fall_hz=self._max_fall_hz,  # as the supervisor's (above)
            theta0=self.config.theta0,
        )
        # the first design is made by the first control tick (_ensure_controller)

    async def _ensure_controller(self, t: float) -> bool:
        """Put a controller in charge if none is; True once one is.

        The first design (``controller.reset``: an H∞ synthesis for the H∞ controllers,
        after the synthesis worker is ready) runs in a worker thread, waited for
        ``controller_deadline_s`` and a third of a tick at most. A design that fails is
        made again from a fresh controller at the next tick; one that is late is left to
        finish and looked at again at each tick, without waiting (a design that never
        returns keeps the alarm on for the session: a second thread for the same design
        would only add to the load that made it late). Until then the high alarm
        ``controller_unavailable`` is active and the supervisor cues MAINTAIN at the
        band's lower edge (at the last ER_T in a resumed session). A design that came
        late goes on from the cue held meanwhile (``continue_from``).
        """
        if self.controller is not None:
            return True
        ctx = self._control_ctx
        assert ctx is not None
        held = self.safety.last_er_target  # the supervisor's hold (rule 3)
        if held is None:
            hold = f"ER_T held at {self.band[0]:g} Hz (the band's lower edge), cue MAINTAIN"
        else:
            hold = f"ER_T held at {held:g} Hz (the last ER_T), cue MAINTAIN"
        fut = self._design
        if fut is None:
            self._design_attempts += 1
            # the controller starts from the cue in force (a resumed session's last, or
            # the hold after a first design that failed), which the supervisor limits
            # its first cue from
            ctx = replace(ctx, er_start=held)
            try:
                ctrl = self._controller_factory(self.config.controller)
            except Exception as exc:
                return self._design_failed(exc, t, hold)
            self._design_ctrl = ctrl
            self._design_er_start = held
            warm = "hinf" in self.config.controller
            fut = self._design = asyncio.ensure_future(
                asyncio.to_thread(_first_design, ctrl, ctx, warm)
            )
            # a third of a tick at most: on a sped-up clock the wall deadline is many ticks
            wait: float | None = min(
                self.config.controller_deadline_s, self.clock.wall_seconds(0.3 * TS)
            )
        else:
            wait = None  # in flight since an earlier tick: no new wait
        if not fut.done():
            if wait is not None:
                # its outcome is read from fut below; a timeout leaves it running
                await wait_done(fut, wait)
            if not fut.done():
                self._raise(
                    "controller_unavailable",
                    "high",
                    f"no controller yet: its first design is still running; {hold} until "
                    "it answers",
                    t,
                )
                return False
        self._design = None
        err = fut.exception() if not fut.cancelled() else asyncio.CancelledError()
        if err is not None:
            return self._design_failed(err, t, hold)
        done = self._design_ctrl
        assert done is not None
        if held is not None and held != self._design_er_start:
            # a design that came late: the supervisor held a cue meanwhile, and the
            # controller goes on from it (a controller without continue_from is still
            # limited from it by the supervisor)
            go_on = getattr(done, "continue_from", None)
            if go_on is not None:
                try:
                    go_on(held)
                except Exception as exc:
                    self._design_ctrl = None
                    return self._design_failed(exc, t, hold)
        self.controller = done
        self._design_ctrl = None
        _log.info(
            "session %s: controller in charge (first design, attempt %d)",
            self.sid,
            self._design_attempts,
        )
        self._clear("controller_unavailable", "controller in charge", self.clock.now())
        return True

    def _design_failed(self, exc: BaseException, t: float, hold: str) -> bool:
        _log.error(
            "session %s: first controller design failed (attempt %d): %s: %s",
            self.sid,
            self._design_attempts,
            type(exc).__name__,
            exc,
            exc_info=exc if self._design_attempts == 1 else None,  # once is enough
        )
        self._design_ctrl = None
        self._raise(
            "controller_unavailable",
            "high",
            f"no controller: its first design failed ({type(exc).__name__}: {exc}); "
            f"{hold}; tried again at every tick",
            t,
        )
        return False

    def _vo2_target_fn(self, t_prof: float) -> float:
        v = self.config.protocol.vo2_target(t_prof)
        return float(v) if v is not None else math.nan

    def _start_vo2(self, t: float) -> None:
        """Build the VO2 estimator once HR_rest is known (no subject, no model: none)."""
        info = self.config.subject
        if info is None or self.hr_rest is None:
            return
        model = self.config.vo2_model
        if model is None:
            try:
                model = vo2_preset(self.config.exercise)
            except Exception:
                return  # walking: the thesis has no VO2 model
        try:
            self.vo2_baseline = vo2_baseline(
                age=info.age,
                sex=info.sex,
                mass_kg=info.mass_kg,
                height_cm=info.height_cm,
                hr_rest=self.hr_rest,
                resp_rest=self.resp_rest if self.resp_rest is not None else _RESP_REST_DEFAULT,
                vo2max_measured=info.vo2max,
                vo2rest_measured=info.vo2rest,
            )
            self._vo2 = Vo2Estimator(model, self.vo2_baseline)
        except Exception as exc:
            _log.warning("session %s: no VO2 estimator: %s", self.sid, exc)
            self._raise("vo2_unavailable", "low", f"no VO2 estimate: {exc}", t)

    def _vo2_update(self, hr: float, er: float, resp: float) -> float | None:
        if self._vo2 is None:
            return None
        try:
            v = self._vo2.update(
                hr=hr if math.isfinite(hr) else None,
                er_hz=er if math.isfinite(er) else None,
                resp=resp if math.isfinite(resp) else None,
            )
        except Exception:
            _log.exception("session %s: the VO2 estimator failed", self.sid)
            return None
        if self.vo2_baseline is not None and math.isfinite(v):
            v = max(v, self.vo2_baseline.vo2_rest)  # see the module docstring
        self._vo2_last = _f(v)
        return self._vo2_last

    def _period_vo2_target(self, t_prof: float) -> float | None:
        if t_prof - TS < -1e-9:
            return None
        return self.config.protocol.vo2_target(t_prof - TS)

    async def _controller_update(self, hr: float, er: float, t_prof: float) -> float | None:
        ctrl = self.controller
        assert ctrl is not None
        if self._pending_update is not None and not self._pending_update.done():
            self._raise("controller_late", "medium", "controller still busy: ER_T held", t_prof)
            return None
        fut: asyncio.Future[float] = asyncio.ensure_future(
            asyncio.to_thread(ctrl.update, hr, er, t_prof)
        )
        self._pending_update = fut
        if not await wait_done(fut, self.config.controller_deadline_s):
            self._raise(
                "controller_late",
                "medium",
                f"controller gave no ER_T within {self.config.controller_deadline_s:g} s: held",
                self.clock.now(),
            )
            return None
        try:
            u = fut.result()
        except Exception as exc:
            _log.exception("session %s controller failed", self.sid)
            self._raise("controller_error", "medium", f"controller failed: {exc}", t_prof)
            return None
        self._clear("controller_late", "controller answering again", self.clock.now())
        return float(u)

    async def _control_tick(
        self, k: int, t: float, phase: Phase, left: float, t_prof: float
    ) -> None:
        hr = self.pipeline.hr_mean(t)
        er = self.pipeline.er_mean(t)
        resp = self.pipeline.resp_last(t)
        vo2 = self._vo2_update(hr, er, resp)
        mode = self.config.protocol.mode
        hr_usable = sf.hr_is_usable(self.safety, t) and math.isfinite(hr)
        u: float | None = None
        control_ok = True
        if mode == "prbs":
            u = phase.er_hz
        elif mode in ("vo2-sbf", "vo2-control"):
            u = self._vo2_control(vo2, er, t_prof, hr, resp)
        elif await self._ensure_controller(t):
            u = await self._controller_update(hr if hr_usable else math.nan, er, t_prof)
        else:
            control_ok = False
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
        self._safety_events(cue.events)
        if mode == "hr":
            self._tell_controller(u, cue.er_target)
        elif mode in ("vo2-sbf", "vo2-control"):
            self._tell_vo2_controller(u, cue.er_target)
        self._check_designs(t)
        target = self._period_target(t_prof) if mode == "hr" else None
        row = self._log_row(
            k,
            t,
            phase.name,
            hr=hr,
            resp=resp,
            target=target,
            er=er,
            cue=cue,
            vo2=vo2,
            vo2_target=self._period_vo2_target(t_prof),
            prbs_bit=self._prbs_bit_logged(t_prof),
            publish=False,
        )
        # the row first, then the cue: a process that dies between the two has stored
        # every cue the subject saw, and a resumed run is rate limited from the one they
        # saw last. A slow store holds the cue up by _cue_log_wait_s at most.
        written = self._store_tick(row)
        send = functools.partial(
            self._send_tick_cue,
            cue,
            row,
            written,
            self.safety,
            phase=phase.name,
            left=left,
            prbs_bit=phase.bit if mode == "prbs" else None,
        )
        try:
            await wait_done(written, self._cue_log_wait_s)
        except asyncio.CancelledError:
            # the session is ending (a shutdown, a handover) while the row is on its way:
            # its cue goes out only once the row is stored (within the same bound), so
            # that a run going on from this log is limited from what the subject got
            with contextlib.suppress(asyncio.CancelledError):
                await wait_done(written, self._cue_log_wait_s)
            send(only_if_stored=True)
            raise
        send()

    def _send_tick_cue(
        self,
        cue: sf.SupervisedCue,
        row: dict[str, Any],
        written: asyncio.Future[str],
        before: sf.SafetyState,
        *,
        phase: str,
        left: float,
        prbs_bit: int | None,
        only_if_stored: bool = False,
    ) -> None:
        """Send a control tick's cue once its row is stored (or the wait for it is over),
        as things stand *now*: the wait lets the API run in between. ``before`` is the
        safety state the cue was made in. Then publish the tick to the clinician.

        - The lease is no longer held for sure (the fence failed) and the row is not
          known stored, or the row was dropped by the fence: not sent; the session's
          new owner cues.
        - ``only_if_stored`` (the session is being cancelled) and the row not stored:
          not sent.
        - The session was stopped meanwhile: not sent (the STOP went out already).
        - The loop was switched off meanwhile: sent as advisory.

        A cue not delivered after all has its row's ``delivered`` set false again (in
        the row still waiting, in the store, and in the tick the clinician sees).
        """
        outcome = written.result() if written.done() and not written.cancelled() else None
        fenced = outcome == "fenced" or (
            outcome != "stored" and self.fence is not None and not self.fence.is_valid()
        )
        now = self.safety
        stopped = now.stopped and not before.stopped
        loop_off = before.loop_on and not now.loop_on
        held_back = fenced or stopped or (only_if_stored and outcome != "stored")
        if cue.deliver_to_subject and cue.cue is not Cue.STOP and (held_back or loop_off):
            self._undeliver(row, in_store=not fenced, held_back=held_back)
            cue = replace(cue, deliver_to_subject=False)
        if not held_back:
            self._send_cue(cue, row["t"], phase=phase, left=left, prbs_bit=prbs_bit)
        self._publish_tick()

    def _undeliver(
        self, row: dict[str, Any], *, in_store: bool = True, held_back: bool = False
    ) -> None:
        """Mark a control-log row's cue as not delivered (``held_back``: not sent at all,
        not even as advisory): in the row (a row still waiting is written so), in the
        tick the clinician is shown, and (``in_store``) in the row already stored or
        being written."""
        marks = {"delivered": False, **({"sent": False} if held_back else {})}
        row.update(marks)
        if self.last_tick is not None and self.last_tick.get("tick") == row["tick"]:
            self.last_tick.update(marks)
        if not in_store:
            return  # fenced: nothing of this runner's reaches the store
        tick = int(row["tick"])
        self._undeliver_waiting[tick] = self._undeliver_waiting.get(tick, False) or held_back
        self._spawn(self._write_undelivered())

    async def _write_undelivered(self) -> None:
        """Mark the stored rows of :attr:`_undeliver_waiting` not delivered. A failure
        keeps them waiting, raises ``store_error`` and is tried again with the next
        control-log write, so the log never says a cue went out that did not."""
        marks = dict(self._undeliver_waiting)
        if not marks:
            return
        sid = self.sid
        log = m.ControlLogEntry

        def job(db: Session) -> None:
            for held_back in (False, True):
                ticks = sorted(k for k, h in marks.items() if h is held_back)
                if ticks:
                    values = {"delivered": False, **({"sent": False} if held_back else {})}
                    db.execute(
                        sa.update(log)
                        .where(log.session_id == sid, log.tick.in_(ticks))
                        .values(**values)
                    )

        def done() -> None:
            for k, h in marks.items():
                if self._undeliver_waiting.get(k) is h:
                    del self._undeliver_waiting[k]

        try:
            await self._submit(job)
        except Fenced:
            done()  # the new owner's log now
            return
        except Exception as exc:
            _log.exception("session %s: cannot mark cues not delivered", self.sid)
            self._raise(
                "store_error",
                "high",
                f"cannot mark {len(marks)} control-log cue(s) as not delivered (tried again "
                f"with every control-log write): {exc}",
                self.clock.now(),
            )
            return
        done()
        self._store_caught_up()

    def _tell_controller(self, asked: float | None, cued: float | None) -> None:
        """Give the controller the ER_T the rules cued when they changed its answer (a
        hold, the ceiling, the rate limit), so that it remembers what the subject was
        asked to do and does not wind up. Only after an update that answered: one still
        running in its thread must not be raced."""
        ctrl = self.controller
        tell = getattr(ctrl, "applied", None)
        if tell is None or asked is None or cued is None or cued == asked:
            return
        if self._pending_update is None or not self._pending_update.done():
            return
        try:
            tell(float(cued))
        except Exception:  # the cue is decided already; a controller's bug must not stop ticks
            _log.exception("session %s: controller.applied failed", self.sid)

    def _tell_vo2_controller(self, asked: float | None, cued: float | None) -> None:
        """As :meth:`_tell_controller`, for the VO2 controller (it runs on the event loop:
        nothing to race)."""
        ctl = self._vo2_controller
        if ctl is None or asked is None or cued is None or cued == asked:
            return
        try:
            ctl.applied(float(cued))
        except Exception:  # the cue is decided already; a controller's bug must not stop ticks
            _log.exception("session %s: the VO2 controller's applied failed", self.sid)

    def _prbs_bit_logged(self, t_prof: float) -> int | None:
        """The PRBS bit of the period (t - 10, t] a tick logs (None outside a PRBS
        protocol and for the rest's last period)."""
        proto = self.config.protocol
        if proto.mode != "prbs" or t_prof - TS < -1e-9:
            return None
        _, phase, _ = proto.phase_at(proto.rest_s + t_prof - TS)
        return phase.bit

    def _vo2_control(
        self, vo2: float | None, er: float, t_prof: float, hr: float, resp: float
    ) -> float | None:
        ctl = self._vo2_controller
        if ctl is None:
            lo, hi = self.band
            return 0.5 * (lo + hi)
        if vo2 is None or self.vo2_baseline is None:
            return None  # the supervisor holds the last ER_T
        try:
            inputs = vo2_inputs(self.vo2_baseline, hr=hr, er_hz=er, resp=resp)
            return float(ctl.update(vo2, er, t_prof, inputs=inputs))
        except Exception as exc:
            _log.exception("session %s VO2 controller failed", self.sid)
            self._raise("controller_error", "medium", f"VO2 controller failed: {exc}", t_prof)
            return None

    def _check_designs(self, t: float) -> None:
        events = getattr(self.controller, "events", None)
        if not events:
            return
        new = events[self._design_events :]
        self._design_events = len(events)
        for ev in new:
            if not getattr(ev, "accepted", True):
                self._raise(
                    "design_rejected",
                    "low",
                    f"redesign rejected, last good controller kept: {ev.reason}",
                    t,
                    once=False,
                )

    def _send_cue(
        self,
        cue: sf.SupervisedCue,
        t: float,
        *,
        phase: str | None = None,
        left: float = 0.0,
        prbs_bit: int | None = None,
    ) -> None:
        self.cue = cue
        deliver = cue.deliver_to_subject or cue.cue is Cue.STOP
        er_t = cue.er_target
        if deliver:
            self.device.command(er_t if cue.cue is not Cue.STOP else None, cue.cue.value)
        ttl_wall = (cue.expires_at - cue.issued_at) / self.clock.time_scale
        msg = {
            "type": "cue",
            "cue": cue.cue.value if deliver else "advisory",
            "er_target": er_t if deliver else None,
            "er_target_per_min": er_t * 60.0 if deliver and er_t is not None else None,
            "beep_period_s": cue.beep_period_s if deliver else None,
            "unit": self.unit,
            "phase": phase or self.phase,
            "phase_left_s": left,
            "t": t,
            "expires_at": cue.expires_at,
            "expires_in_s": ttl_wall,
            "issued_at_unix": time.time(),
        }
        if prbs_bit is not None:
            msg["prbs_bit"] = prbs_bit if deliver else None
        self.bus.publish(cues_topic(self.sid), msg)

    def _log_row(
        self,
        k: int,
        t: float,
        phase: str,
        *,
        hr: float,
        resp: float,
        target: float | None = None,
        er: float = math.nan,
        cue: sf.SupervisedCue | None = None,
        vo2: float | None = None,
        vo2_target: float | None = None,
        prbs_bit: int | None = None,
        publish: bool = True,
    ) -> dict[str, Any]:
        """The control-log row of tick ``k``, kept as :attr:`last_tick`; with
        ``publish``, sent to the clinician's live view (a control tick sends it once
        its cue is decided for good: :meth:`_send_tick_cue`)."""
        row: dict[str, Any] = {
            "session_id": self.sid,
            "tick": k,
            "t": t,
            "phase": phase,
            "hr": _f(hr),
            "d_hr": _f(hr - self.hr_rest) if self.hr_rest is not None else None,
            "hr_target": target,
            "er_target": cue.er_target if cue else None,
            "er_est": _f(er),
            "resp_rate": _f(resp),
            "cue": cue.cue.value if cue else None,
            "delivered": (cue.deliver_to_subject or cue.cue is Cue.STOP) if cue else None,
            # stored before the cue goes out; set false if it is held back after all
            "sent": True if cue else None,
            "reason": cue.reason.value if cue else None,
            "vo2_est": _f(vo2),
            "vo2_target": vo2_target,
            "prbs_bit": prbs_bit,
        }
        ctrl = self.controller
        theta = getattr(ctrl, "theta", None) if ctrl is not None else None
        if theta is not None:
            row.update(zip(("a1", "a2", "b1", "b2"), (_f(float(x)) for x in theta), strict=True))
        rls = getattr(ctrl, "rls", None)
        p = getattr(rls, "p", None)
        if p is not None:
            d = np.diag(np.asarray(p, dtype=np.float64))
            if d.size == 4:
                row.update(
                    zip(("p11", "p22", "p33", "p44"), (_f(x) for x in d.tolist()), strict=True)
                )
        events = getattr(ctrl, "events", None)
        design = getattr(ctrl, "design", None)
        if events and design is not None:
            last = events[-1]
            if last.accepted and abs(last.t - (t - self.config.protocol.rest_s)) < 1e-6:
                row["controller_num"] = [float(x) for x in np.ravel(design.num)]
                row["controller_den"] = [float(x) for x in np.ravel(design.den)]
                row["gamma"] = _f(float(design.gamma))
        self.ticks += 1
        self.last_tick = {
            **{k2: v for k2, v in row.items() if k2 != "session_id"},
            "alarms": list(self.alarms.values()),
            "loop_on": self.loop_is_on,
        }
        if publish:
            self._publish_tick()
        return row

    def _publish_tick(self) -> None:
        """The last tick made (:attr:`last_tick`) to the clinician's live view."""
        if self.last_tick is not None:
            self.bus.publish(live_topic(self.sid), {"type": "tick", **self.last_tick})

    def _store_tick(self, row: dict[str, Any]) -> asyncio.Future[str]:
        """Queue the tick's control-log row, and write it with any row still waiting.

        The write is a task of its own, not part of the tick: a cancelled session (server
        shutdown) does not cancel it, and :meth:`_finish` waits for it. A control tick
        waits for it a moment (``_cue_log_wait_s``) before it cues; the other ticks do
        not wait. Returns the row's own outcome, whichever write carries it: "stored",
        "fenced" (dropped for good) or "failed" (kept, and written again with the next
        tick's row).
        """
        outcome: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._log_outcome[row["tick"]] = outcome
        self._log_pending.append(row)
        self._log_unconfirmed += 1
        self._spawn(self._write_log())
        return outcome

    def _log_outcomes(self, rows: Sequence[dict[str, Any]], outcome: str) -> None:
        for row in rows:
            fut = self._log_outcome.pop(row["tick"], None)
            if fut is not None and not fut.done():
                fut.set_result(outcome)

    async def _write_log(self) -> None:
        rows, self._log_pending = self._log_pending, []
        if not rows:
            return

        def job(db: Session) -> None:
            db.execute(sa.insert(m.ControlLogEntry), rows)

        failed: list[dict[str, Any]] = []
        error: Exception | None = None
        try:
            await self._submit(job, rows=len(rows))
            self._log_outcomes(rows, "stored")
        except Fenced:
            # dropped for good: the session's new owner logs its own ticks
            self._log_outcomes(rows, "fenced")
        except Exception as exc:
            if len(rows) == 1:
                failed, error = rows, exc
            else:
                # one by one: a row the store refuses must not keep the others out
                for row in rows:
                    try:
                        await self._submit(functools.partial(_insert_log_row, row))
                        self._log_outcomes([row], "stored")
                    except Fenced:
                        self._log_outcomes([row], "fenced")
                    except Exception as exc_row:
                        failed.append(row)
                        error = exc_row
        self._log_unconfirmed -= len(rows) - len(failed)
        # a row that failed is kept for the next write; its tick does not wait for that
        self._log_outcomes(failed, "failed")
        if failed:
            self._log_pending[:0] = failed  # written again with the next tick's row
            self._raise(
                "store_error",
                "high",
                f"cannot store the control log ({len(self._log_pending)} row(s) waiting, "
                f"tried again every tick): {error}",
                self.clock.now(),
            )
        if self._undeliver_waiting and len(failed) < len(rows):
            # the store took a row again: mark the cues not delivered that waited on it
            await self._write_undelivered()
        if not failed:
            self._store_caught_up()

    def _store_caught_up(self) -> None:
        """Clear ``store_error`` once nothing waits on a failed write and nothing was lost."""
        if self._samples_failing or self._log_unconfirmed or self._log_lost:
            return
        if self._undeliver_waiting:
            return
        self._clear("store_error", "every sample and control-log row stored", self.clock.now())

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
            "device_clock_offset_s": self._offset,
            "device": getattr(self.device, "emitted", None),
            "rejected_designs": int(getattr(self.controller, "rejected_designs", 0) or 0),
        }
