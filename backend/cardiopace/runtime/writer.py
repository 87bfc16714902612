"""One writer thread for the store.

SQLite takes one writer at a time. Rather than let every session's task contend for the
lock, the runtime sends every write through :class:`StoreWriter`: a single worker thread
that runs each job in its own transaction and commits it. A job's ``await`` returns after
its commit, which with ``synchronous=FULL`` is when its rows are durable: that is the
moment a raw sample counts as *acknowledged*. Jobs run in submission order, so a session's
samples, control-log rows and state changes are stored in the order they happened.

In a cluster, a session's jobs carry its lease's fence (:class:`FenceLike`, in practice a
:class:`~cardiopace.runtime.cluster.Fence`): the worker thread checks it after the job has
run and its rows are flushed, right before the commit, and drops (rolls back) the job of a
fenced session, logged at ERROR with the session and the number of rows, raising
:class:`Fenced` to its submitter. The check runs on the writer thread, not the event loop, so
a job queued or running when the lease went stale is still caught.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from collections.abc import Callable
from typing import Protocol, TypeVar

from sqlalchemy.orm import Session, sessionmaker

__all__ = ["FenceLike", "Fenced", "StoreWriter"]

_log = logging.getLogger(__name__)

T = TypeVar("T")


class FenceLike(Protocol):
    """What the writer needs of a fence: the session it guards and whether it holds."""

    @property
    def session_id(self) -> int:
        """The session whose writes the fence guards."""
        ...

    def is_valid(self) -> bool:
        """True while the process may still write for the session (thread-safe)."""
        ...


class Fenced(RuntimeError):
    """A job of a fenced session was dropped (rolled back, not committed).

    Attributes
    ----------
    session_id : int
    rows : int
        The rows the job would have written.
    """

    def __init__(self, session_id: int, rows: int) -> None:
        super().__init__(
            f"session {session_id} is fenced (its lease is not held for sure): "
            f"{rows} row(s) dropped"
        )
        self.session_id = session_id
        self.rows = rows


class StoreWriter:
    """Serialised, committed database jobs off the event loop.

    Parameters
    ----------
    sessionmaker : sqlalchemy.orm.sessionmaker
    """

    def __init__(self, sessionmaker: sessionmaker[Session]) -> None:
        self._sessionmaker = sessionmaker
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="cardiopace-store"
        )
        self.jobs_done = 0
        self.jobs_failed = 0
        self.jobs_fenced = 0

    def _fenced(self, fence: FenceLike, rows: int) -> Fenced:
        self.jobs_fenced += 1
        _log.error(
            "session %s: fenced (its lease is not held for sure): a write of %d row(s) "
            "dropped, not committed",
            fence.session_id,
            rows,
        )
        return Fenced(fence.session_id, rows)

    def _run(self, job: Callable[[Session], T], fence: FenceLike | None = None, rows: int = 1) -> T:
        if fence is not None and not fence.is_valid():
            raise self._fenced(fence, rows)  # not even run
        with self._sessionmaker() as db:
            try:
                result = job(db)
                if fence is not None:
                    db.flush()  # the slow part before the check: the commit right after it
                    if not fence.is_valid():
                        db.rollback()
                        raise self._fenced(fence, rows)
                db.commit()
            except Fenced:
                raise
            except Exception:
                db.rollback()
                self.jobs_failed += 1
                raise
        self.jobs_done += 1
        return result

    async def submit(
        self, job: Callable[[Session], T], *, fence: FenceLike | None = None, rows: int = 1
    ) -> T:
        """Run ``job(db)`` in the writer thread and commit; returns its result after the
        commit, or raises what it raised (after a rollback).

        Parameters
        ----------
        job : callable
            ``job(db)``; it must not commit.
        fence : FenceLike, optional
            The session's fence: checked in the writer thread right before the commit; a
            job whose fence fails is rolled back and :class:`Fenced` raised.
        rows : int
            The rows the job writes (for the log of a dropped job).
        """
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, self._run, job, fence, rows)

    def run_sync(self, job: Callable[[Session], T]) -> T:
        """Run a job from a thread that is not the event loop (start-up, shutdown)."""
        return self._pool.submit(self._run, job).result()

    def close(self) -> None:
        """Finish the queued jobs and stop the thread."""
        self._pool.shutdown(wait=True)
