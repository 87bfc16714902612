"""The raw records and the session row on their way to the store.

Every ``flush_s`` of wall time the raw records buffered go to the store in one committed
transaction; only then are they *acknowledged* (counted, and announced on the bus), and a
device that numbers its batches learns the last batch whose records are all stored (the
ingest-after-commit rule, docs/decisions/0003). Records whose write failed are kept and
written at the next flush. A flush, once begun, is never cancelled.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import time
from collections.abc import Callable

from sqlalchemy.orm import Session

from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus, live_topic, marker_message
from cardiopace.runtime.clock import mmss
from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import RunnerConfig, finite_or_none
from cardiopace.runtime.session.intake import Buffers
from cardiopace.runtime.session.outbox import ControlLogOutbox
from cardiopace.runtime.session.writes import SessionWrites
from cardiopace.runtime.writer import Fenced
from cardiopace.store import models as m
from cardiopace.store.db import insert_samples

__all__ = ["SessionRecords"]

_log = logging.getLogger(__name__)


class SessionRecords:
    """A session's raw records and its session row.

    Parameters
    ----------
    config : RunnerConfig
    device : DeviceClient
    writes : SessionWrites
    alarms : Alarms
    outbox : ControlLogOutbox
        Told whether raw records wait on a failed write (``store_error``).
    bus : Bus
    session_row : callable
        ``() -> (phase, HR_rest, RespR_rest)`` as they stand, for the session row.

    Attributes
    ----------
    buf : Buffers
        Rows waiting for the next flush.
    acknowledged : dict of str to int
        Rows stored, by table.
    flush_inflight : Future or None
        The flush under way.
    """

    def __init__(
        self,
        config: RunnerConfig,
        device: DeviceClient,
        writes: SessionWrites,
        alarms: Alarms,
        outbox: ControlLogOutbox,
        bus: Bus,
        session_row: Callable[[], tuple[str | None, float | None, float | None]],
    ) -> None:
        self.config = config
        self.device = device
        self.writes = writes
        self.alarms = alarms
        self.outbox = outbox
        self.bus = bus
        self._session_row = session_row
        self.sid = config.session_id
        self.buf = Buffers()
        self.acknowledged: dict[str, int] = {"rr": 0, "acc": 0, "resp": 0, "hr": 0, "er": 0}
        self.flush_inflight: asyncio.Future[None] | None = None
        self._ingested = 0  # the device's last batch all stored
        self._ingested_changed = asyncio.Event()

    async def flush_loop(self) -> None:
        """Flush every ``flush_s`` of wall time."""
        # A flush, once begun, is never cancelled: its rows are out of the buffer, and a
        # cancelled commit would lose them. The loop may be cancelled while it sleeps or
        # waits; the session's end then awaits the flush in flight.
        while True:
            await asyncio.sleep(self.config.flush_s)
            self.flush_inflight = asyncio.ensure_future(self.flush())
            await asyncio.shield(self.flush_inflight)

    async def flush(self) -> None:
        """Store the rows buffered in one transaction; keep them if it fails."""
        # every batch the device has handed over so far is in the buffer now (on_samples
        # buffers at once): once this commit is done, they are all stored
        delivered = getattr(self.device, "delivered", None)
        rows = self.buf.take()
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
            counts = await self.writes.submit(job, rows=sum(len(v) for v in rows.values()))
        except Fenced:
            return  # dropped for good: the session's new owner stores its own
        except Exception as exc:
            self.buf.put_back(rows)
            self.outbox.samples_failing = True
            self.alarms.raise_(
                "store_error", "high", f"cannot store samples: {exc}", self.alarms.now()
            )
            return
        # the put-back rows were in this batch: no sample is waiting on a failure now
        self.outbox.samples_failing = False
        self.outbox.caught_up()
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

    async def until_ingested(self, batch: int, timeout: float, finished: asyncio.Event) -> bool:
        """Wait until the device's batches up to ``batch`` are stored (True), or for
        ``timeout`` s of wall time, or ``finished`` (False)."""
        deadline = time.monotonic() + timeout
        while self._ingested < batch:
            left = deadline - time.monotonic()
            if left <= 0 or finished.is_set():
                return False
            changed = self._ingested_changed
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(changed.wait(), timeout=min(left, 0.5))
        return True

    async def store_session(
        self,
        *,
        state: str | None = None,
        started: bool = False,
        ended: bool = False,
        loop_on: bool | None = None,
    ) -> None:
        """Store the session row: its phase and rest measurements as they stand, and those
        given (the rest measurements go to the subject too where it has none)."""
        sid = self.sid
        phase, hr_rest, resp_rest = self._session_row()
        hr_rest, resp_rest = finite_or_none(hr_rest), finite_or_none(resp_rest)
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

        await self.writes.logged(job, "its state")

    def report_lost(self, *, abandoned: bool) -> None:
        """Log what the session ends without having stored (its rows are counted lost)."""
        outbox = self.outbox
        lost_rows = sum(len(v) for v in self.buf.take().values())
        if lost_rows or outbox.pending:
            outbox.lost += len(outbox.pending)
            _log.error(
                "session %s ends with %d sample(s) and %d control-log row(s) not stored",
                self.sid,
                lost_rows,
                len(outbox.pending),
            )
        if outbox.undeliver_waiting and not abandoned:
            _log.error(
                "session %s ends with control-log ticks %s stored as delivered, not sent",
                self.sid,
                sorted(outbox.undeliver_waiting),
            )

    async def store_continued_marker(self) -> None:
        """The marker of a session that continues (``RunnerConfig.continued``), at
        ``t_start`` by ``system``, so that its report shows where and how it went on."""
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

        marker_id = await self.writes.logged(job, "its resume marker")
        if marker_id is not None:  # an open session page adds it to its timeline
            self.bus.publish(live_topic(sid), marker_message(marker_id, t0, note, "system"))
