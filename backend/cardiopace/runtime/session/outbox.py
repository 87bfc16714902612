"""The control-log outbox: each tick's row is stored before its cue is sent, and a cue
held back after all has its stored row marked so.

Every tick queues its row (:meth:`ControlLogOutbox.store`); the write is a task of its
own, not part of the tick: a cancelled session (server shutdown) does not cancel it, and
the session waits for it before it ends. A control tick waits for its row's outcome a
moment before it cues, so that a process that dies in between has stored every cue the
subject saw, and a resumed session is rate limited from the last of them. Rows whose
write failed are kept and written again with the next tick's row (one by one after a
batch failed, so that a row the store refuses does not keep the others out); marks of
cues not delivered that failed are written again with the next control-log write. The
high alarm ``store_error`` is cleared only once nothing waits and nothing was lost.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.writes import SessionWrites
from cardiopace.runtime.writer import Fenced
from cardiopace.store import models as m

__all__ = ["ControlLogOutbox", "delivery_marks"]

_log = logging.getLogger(__name__)


def _insert_log_row(row: dict[str, Any], db: Session) -> None:
    db.execute(sa.insert(m.ControlLogEntry), [row])


def delivery_marks(held_back: bool) -> dict[str, bool]:
    """The marks of a cue not delivered (``held_back``: not sent at all, not even as
    advisory)."""
    return {"delivered": False, **({"sent": False} if held_back else {})}


class ControlLogOutbox:
    """The control-log rows of one session on their way to the store.

    Parameters
    ----------
    writes : SessionWrites
    alarms : Alarms

    Attributes
    ----------
    pending : list of dict
        Rows queued and not yet written (a failed write puts its rows back here).
    undeliver_waiting : dict of int to bool
        Ticks whose stored row must still be marked not delivered (the UPDATE failed),
        and whether as held back (not sent at all).
    samples_failing : bool
        The last raw-sample write failed (its rows are kept): ``store_error`` stays.
    lost : int
        Rows never stored (``store_error`` is not cleared then).
    """

    def __init__(self, writes: SessionWrites, alarms: Alarms) -> None:
        self.writes = writes
        self.alarms = alarms
        self.sid = writes.sid
        self.pending: list[dict[str, Any]] = []
        self._outcome: dict[int, asyncio.Future[str]] = {}
        self._unconfirmed = 0  # rows queued, not yet known stored
        self.lost = 0
        self.undeliver_waiting: dict[int, bool] = {}
        self.samples_failing = False

    @property
    def waiting(self) -> bool:
        """Something failed to store and is still held."""
        return bool(self.samples_failing or self.pending or self.undeliver_waiting)

    def store(self, row: dict[str, Any]) -> asyncio.Future[str]:
        """Queue a tick's row and write it with any row still waiting.

        Returns the row's own outcome, whichever write carries it: "stored", "fenced"
        (dropped for good) or "failed" (kept, and written again with the next tick's row).
        """
        outcome: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._outcome[row["tick"]] = outcome
        self.pending.append(row)
        self._unconfirmed += 1
        self.writes.spawn(self.write())
        return outcome

    def _settle(self, rows: Sequence[dict[str, Any]], outcome: str) -> None:
        """Give each row's tick its outcome."""
        for row in rows:
            fut = self._outcome.pop(row["tick"], None)
            if fut is not None and not fut.done():
                fut.set_result(outcome)

    async def write(self) -> None:
        """Write every row queued; keep those that failed for the next write."""
        rows, self.pending = self.pending, []
        if not rows:
            return

        def job(db: Session) -> None:
            db.execute(sa.insert(m.ControlLogEntry), rows)

        failed: list[dict[str, Any]] = []
        error: Exception | None = None
        try:
            await self.writes.submit(job, rows=len(rows))
            self._settle(rows, "stored")
        except Fenced:
            # dropped for good: the session's new owner logs its own ticks
            self._settle(rows, "fenced")
        except Exception as exc:
            if len(rows) == 1:
                failed, error = rows, exc
            else:
                failed, error = await self._write_one_by_one(rows)
        self._unconfirmed -= len(rows) - len(failed)
        # a row that failed is kept for the next write; its tick does not wait for that
        self._settle(failed, "failed")
        if failed:
            self.pending[:0] = failed  # written again with the next tick's row
            self.alarms.raise_(
                "store_error",
                "high",
                f"cannot store the control log ({len(self.pending)} row(s) waiting, "
                f"tried again every tick): {error}",
                self.alarms.now(),
            )
        if self.undeliver_waiting and len(failed) < len(rows):
            # the store took a row again: mark the cues not delivered that waited on it
            await self.write_undelivered()
        if not failed:
            self.caught_up()

    async def _write_one_by_one(
        self, rows: Sequence[dict[str, Any]]
    ) -> tuple[list[dict[str, Any]], Exception | None]:
        """Write rows one by one (a row the store refuses must not keep the others out);
        the rows that failed and the last error."""
        failed: list[dict[str, Any]] = []
        error: Exception | None = None
        for row in rows:
            try:
                await self.writes.submit(functools.partial(_insert_log_row, row))
                self._settle([row], "stored")
            except Fenced:
                self._settle([row], "fenced")
            except Exception as exc_row:
                failed.append(row)
                error = exc_row
        return failed, error

    def undeliver(self, tick: int, *, held_back: bool) -> None:
        """Mark the stored (or being written) row of ``tick`` not delivered."""
        self.undeliver_waiting[tick] = self.undeliver_waiting.get(tick, False) or held_back
        self.writes.spawn(self.write_undelivered())

    async def write_undelivered(self) -> None:
        """Mark the stored rows of :attr:`undeliver_waiting` not delivered. A failure keeps
        them waiting, raises ``store_error`` and is tried again with the next control-log
        write, so the log never says a cue went out that did not."""
        marks = dict(self.undeliver_waiting)
        if not marks:
            return
        sid = self.sid
        log = m.ControlLogEntry

        def job(db: Session) -> None:
            for held_back in (False, True):
                ticks = sorted(k for k, h in marks.items() if h is held_back)
                if ticks:
                    db.execute(
                        sa.update(log)
                        .where(log.session_id == sid, log.tick.in_(ticks))
                        .values(**delivery_marks(held_back))
                    )

        def done() -> None:
            for k, h in marks.items():
                if self.undeliver_waiting.get(k) is h:
                    del self.undeliver_waiting[k]

        try:
            await self.writes.submit(job)
        except Fenced:
            done()  # the new owner's log now
            return
        except Exception as exc:
            _log.exception("session %s: cannot mark cues not delivered", self.sid)
            self.alarms.raise_(
                "store_error",
                "high",
                f"cannot mark {len(marks)} control-log cue(s) as not delivered (tried again "
                f"with every control-log write): {exc}",
                self.alarms.now(),
            )
            return
        done()
        self.caught_up()

    def caught_up(self) -> None:
        """Clear ``store_error`` once nothing waits on a failed write and nothing was lost."""
        if self.samples_failing or self._unconfirmed or self.lost:
            return
        if self.undeliver_waiting:
            return
        self.alarms.clear(
            "store_error", "every sample and control-log row stored", self.alarms.now()
        )

    async def retry(self) -> None:
        """Write again what is waiting: the rows, then the delivery marks."""
        if self.pending:
            await self.write()
        if self.undeliver_waiting:
            await self.write_undelivered()
