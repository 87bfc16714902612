"""The store writes of one session: through its writer, behind its fence, as tasks the
session waits for before it ends."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from sqlalchemy.orm import Session

from cardiopace.runtime.writer import Fenced, FenceLike, StoreWriter

__all__ = ["SessionWrites"]

_log = logging.getLogger(__name__)
_T = TypeVar("_T")


class SessionWrites:
    """Every store write of a session, and the tasks that carry them.

    Parameters
    ----------
    sid : int
        The session.
    writer : StoreWriter
    fence : FenceLike or None
        In a cluster, the session's lease fence: every write is committed only while it
        holds (checked by the writer thread); a dropped write is not retried.
    """

    def __init__(self, sid: int, writer: StoreWriter, fence: FenceLike | None) -> None:
        self.sid = sid
        self.writer = writer
        self.fence = fence
        self.tasks: set[asyncio.Future[Any]] = set()

    async def submit(self, job: Callable[[Session], _T], *, rows: int = 1) -> _T:
        """One write: raises :class:`~cardiopace.runtime.writer.Fenced` when the fence
        dropped it."""
        return await self.writer.submit(job, fence=self.fence, rows=rows)

    async def quiet(self, job: Callable[[Session], None]) -> None:
        """A write nobody awaits: a fenced one is dropped without an exception."""
        with contextlib.suppress(Fenced):
            await self.submit(job)

    async def logged(self, job: Callable[[Session], _T], what: str) -> _T | None:
        """A write the session goes on without: a fenced one is dropped, a failed one
        logged (both return None)."""
        try:
            return await self.submit(job)
        except Fenced:
            return None
        except Exception:
            _log.exception("session %s: cannot store %s", self.sid, what)
            return None

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Future[Any]:
        """Run ``coro`` as a task of the session (:meth:`settle` waits for it)."""
        task: asyncio.Future[Any] = asyncio.ensure_future(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)
        return task

    async def settle(self) -> None:
        """Wait for every write in flight, those they spawn included (an alarm)."""
        while self.tasks:
            await asyncio.gather(*tuple(self.tasks), return_exceptions=True)
