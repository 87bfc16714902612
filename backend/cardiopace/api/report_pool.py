"""Session reports built off the server's process, bounded: worker processes, a short queue.

Building a report is CPU work of seconds: reading the session, plotly's figures, the HTML,
and for a PDF a chromium that prints it. Run in the server's own process, even on a thread,
it holds the GIL and delays every running session's tick and cue. Here each report is built
in one of ``workers`` worker processes (spawned, then kept warm), and at most ``workers +
queue`` reports are in hand at once; beyond that a request is refused at once
(:class:`ReportBusy`, a 503 with ``Retry-After``). A worker renders one PDF at a time, so at
most ``workers`` chromium browsers run.

A worker opens the store itself, from the service's database URL: it reads the session as
committed, and writes nothing (the request audits the download).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from sqlalchemy.orm import sessionmaker

__all__ = ["Format", "ReportBusy", "ReportFailed", "ReportPool"]

_log = logging.getLogger(__name__)

Format = Literal["html", "pdf", "csv", "tcx"]
"""The report formats a worker builds."""

_sessionmakers: dict[str, sessionmaker[Any]] = {}  # per worker process: one engine per URL


class ReportBusy(RuntimeError):
    """Every worker is busy and the queue is full: try again shortly."""


class ReportFailed(RuntimeError):
    """The report cannot be made (no data, no renderer): a worker's
    :class:`~cardiopace.reports.ReportError`, passed on without importing the reports
    package (plotly) into the server's process."""


def _exit_with_parent(parent: int) -> None:
    """In a worker: end it once the server that started it is gone (killed, say), rather
    than linger as an orphan holding memory."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="report-worker-parent", daemon=True).start()


def _sessionmaker(database_url: str) -> sessionmaker[Any]:
    from cardiopace.store.db import make_engine, make_sessionmaker

    if database_url not in _sessionmakers:
        _sessionmakers[database_url] = make_sessionmaker(make_engine(database_url, must_exist=True))
    return _sessionmakers[database_url]


def build_in_worker(database_url: str, session_id: int, fmt: Format) -> bytes:
    """Build one report in a worker process (module level, so that it can be pickled).

    Raises
    ------
    ReportFailed
        Where :func:`~cardiopace.reports.build_report` or a renderer raises ReportError.
    """
    from cardiopace import reports as rep

    try:
        with _sessionmaker(database_url)() as db:
            if fmt == "csv":
                return bytes(rep.session_csv_zip(db, session_id))
            report = rep.build_report(db, session_id)
        if fmt == "html":
            return str(rep.report_html(report)).encode("utf-8")
        if fmt == "pdf":
            return bytes(rep.report_pdf(report, keep_browser=True))  # a worker: kept
        return bytes(rep.report_tcx(report))
    except rep.ReportError as exc:
        raise ReportFailed(str(exc)) from None


class ReportPool:
    """Worker processes that build reports, with a bounded number in hand.

    Parameters
    ----------
    database_url : str
        The service's store.
    workers : int
        Worker processes, 1 to 8.
    queue : int
        Reports that may wait for a worker, 0 to 32.
    timeout_s : float, s
        Longest wait for one report.
    """

    def __init__(
        self, database_url: str, *, workers: int = 1, queue: int = 4, timeout_s: float = 300.0
    ) -> None:
        if not 1 <= workers <= 8:
            raise ValueError(f"workers must satisfy 1 <= workers <= 8, got {workers}")
        if not 0 <= queue <= 32:
            raise ValueError(f"queue must satisfy 0 <= queue <= 32, got {queue}")
        self.database_url = database_url
        self.workers = workers
        self.capacity = workers + queue
        self.timeout_s = timeout_s
        self.in_hand = 0
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None

    def _pool(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._executor is None:
            # spawned, not forked: the server's process has threads (the store's writer,
            # the H∞ design worker's), which a fork would copy mid-work
            self._executor = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_exit_with_parent,
                initargs=(os.getpid(),),
            )
        return self._executor

    async def build(self, session_id: int, fmt: Format) -> bytes:
        """The report's bytes, built in a worker.

        Raises
        ------
        ReportBusy
            When ``workers + queue`` reports are in hand already, when it took longer than
            ``timeout_s``, or when a worker died (the pool is started afresh).
        ReportFailed
            From the worker.
        """
        if self.in_hand >= self.capacity:
            raise ReportBusy(f"{self.in_hand} reports are being made; try again shortly")
        self.in_hand += 1
        try:
            future = self._pool().submit(build_in_worker, self.database_url, session_id, fmt)
            return await asyncio.wait_for(asyncio.wrap_future(future), self.timeout_s)
        except TimeoutError as exc:
            raise ReportBusy(f"the report took longer than {self.timeout_s:g} s") from exc
        except BrokenProcessPool as exc:
            _log.error("a report worker died (%s): starting the pool afresh", exc)
            self.close()
            raise ReportBusy("a report worker stopped; try again") from exc
        finally:
            self.in_hand -= 1

    def close(self) -> None:
        """Stop the workers (a report in hand is abandoned)."""
        executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)
