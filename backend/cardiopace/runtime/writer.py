"""One writer thread for the store.

SQLite takes one writer at a time. Rather than let every session's task contend for the
lock, the runtime sends every write through :class:`StoreWriter`: a single worker thread
that runs each job in its own transaction and commits it. A job's ``await`` returns after
its commit, which with ``synchronous=FULL`` is when its rows are durable: that is the
moment a raw sample counts as *acknowledged*. Jobs run in submission order, so a session's
samples, control-log rows and state changes are stored in the order they happened.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy.orm import Session, sessionmaker

__all__ = ["StoreWriter"]

_log = logging.getLogger(__name__)

T = TypeVar("T")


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

    def _run(self, job: Callable[[Session], T]) -> T:
        with self._sessionmaker() as db:
            try:
                result = job(db)
                db.commit()
            except Exception:
                db.rollback()
                self.jobs_failed += 1
                raise
        self.jobs_done += 1
        return result

    async def submit(self, job: Callable[[Session], T]) -> T:
        """Run ``job(db)`` in the writer thread and commit; returns its result after the
        commit, or raises what it raised (after a rollback)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, self._run, job)

    def run_sync(self, job: Callable[[Session], T]) -> T:
        """Run a job from a thread that is not the event loop (start-up, shutdown)."""
        return self._pool.submit(self._run, job).result()

    def close(self) -> None:
        """Finish the queued jobs and stop the thread."""
        self._pool.shutdown(wait=True)
