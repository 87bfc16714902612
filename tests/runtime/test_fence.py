"""Fenced leases: a session's store writes stop once its process can no longer be
sure it holds the session's lease, and the lease outlives a blocked event loop.

Against a real Redis; the store is a real SQLite file or PostgreSQL database. A
:class:`_Proxy` between a member and Redis stands for a network partition (``cut``) that
can be healed; a :class:`_Member` is a :class:`SessionManager` on its own event loop in its
own thread, so that blocking one member's loop leaves the other running, as two processes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import socket
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest
import redis as redis_lib
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.bench.servers import RedisServer
from cardiopace.runtime.bus import Bus
from cardiopace.runtime.cluster import Cluster, Fence
from cardiopace.runtime.manager import SessionManager
from cardiopace.runtime.writer import Fenced, FenceLike, StoreWriter
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head
from tests.support.waiting import until, wait_until

T = TypeVar("T")

_meta = sa.MetaData()
_rows = sa.Table(
    "fence_rows",
    _meta,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("sid", sa.Integer, nullable=False),
)


class _Proxy:
    """A TCP forwarder to Redis that can be cut (every connection closed, new ones refused)
    and healed again, on the same port."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream = upstream_port
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._listener: socket.socket | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def heal(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self) -> None:
        with self._lock:
            socks, self._socks = self._socks, []
            listener, self._listener = self._listener, None
        for s in [*socks, *([listener] if listener is not None else [])]:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                down, _ = listener.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(("127.0.0.1", self.upstream), timeout=5)
            except OSError:
                down.close()
                continue
            with self._lock:
                if self._listener is not listener:  # cut meanwhile
                    down.close()
                    up.close()
                    continue
                self._socks += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)


@pytest.fixture
def proxy(redis: RedisServer) -> Iterator[_Proxy]:
    port = int(redis.url.rsplit(":", 1)[1].split("/")[0])
    p = _Proxy(port)
    p.heal()
    try:
        yield p
    finally:
        p.cut()


def _count(sm: sessionmaker[Session]) -> int:
    with sm() as db:
        return int(db.scalar(sa.select(sa.func.count()).select_from(_rows)) or 0)


def _insert(n: int, sid: int) -> Callable[[Session], None]:
    def job(db: Session) -> None:
        db.execute(sa.insert(_rows), [{"sid": sid} for _ in range(n)])

    return job


def _dropped_logs(caplog: pytest.LogCaptureFixture, sid: int) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.name == "cardiopace.runtime.writer"
        and r.levelno == logging.ERROR
        and f"session {sid}:" in r.getMessage()
    ]


# -- the fence alone -----------------------------------------------------------------------


def test_a_fence_holds_for_its_margin_then_never_again() -> None:
    fence = Fence(3, margin_s=0.3, renewed_at=time.monotonic())
    assert fence.is_valid() and fence.reason is None
    fence.renewed(time.monotonic())  # a renewal moves the horizon on
    t = fence.renewed_at
    time.sleep(max(0.0, t + 0.3 - time.monotonic()) + 0.01)
    assert not fence.is_valid()
    assert fence.reason is not None and "no successful lease renewal" in fence.reason
    fence.renewed(time.monotonic())  # too late: a fence does not come back
    assert not fence.is_valid()
    lost = Fence(4, margin_s=60.0, renewed_at=time.monotonic())
    lost.revoke("lease lost")
    lost.renewed(time.monotonic())
    assert not lost.is_valid() and lost.reason == "lease lost"


def test_the_writer_checks_the_fence_after_the_job_right_before_the_commit(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="cardiopace.runtime.writer")
    engine = make_engine(f"sqlite:///{tmp_path / 'fence.db'}")
    _meta.create_all(engine)
    sm = make_sessionmaker(engine)
    writer = StoreWriter(sm)
    fence = Fence(9, margin_s=60.0, renewed_at=time.monotonic())

    def goes_stale_while_running(db: Session) -> None:
        _insert(2, 9)(db)
        fence.revoke("the lease went stale while the job ran")

    async def main() -> None:
        await writer.submit(_insert(1, 9), fence=fence)  # valid: committed
        assert _count(sm) == 1
        with pytest.raises(Fenced) as err:
            await writer.submit(goes_stale_while_running, fence=fence, rows=2)
        assert err.value.session_id == 9 and err.value.rows == 2
        assert _count(sm) == 1  # rolled back, not committed
        with pytest.raises(Fenced):  # and every later write of the session
            await writer.submit(_insert(5, 9), fence=fence, rows=5)
        assert _count(sm) == 1
        await writer.submit(_insert(1, 10))  # unfenced writes are untouched
        assert _count(sm) == 2

    try:
        asyncio.run(main())
    finally:
        writer.close()
        engine.dispose()
    assert writer.jobs_fenced == 2 and writer.jobs_failed == 0
    logs = _dropped_logs(caplog, 9)
    assert len(logs) == 2 and "2 row(s) dropped" in logs[0] and "5 row(s) dropped" in logs[1]


# -- leases, fences and the renewal thread, on a real Redis --------------------------------


@pytest.mark.slow
def test_the_renewal_thread_keeps_the_lease_while_the_event_loop_is_blocked(
    redis: RedisServer,
) -> None:
    ttl = 1.5
    tries: list[tuple[float, bool]] = []  # (when, got it) of the other member
    stop = threading.Event()

    def other_member() -> None:
        async def probe() -> None:
            b = Cluster(redis.url, "b", ttl_s=ttl, prefix="f1:")
            await b.start()
            try:
                while not stop.is_set():
                    got = await b.acquire(1)
                    tries.append((time.monotonic(), got))
                    await asyncio.sleep(0.05)
            finally:
                await b.close()

        asyncio.run(probe())

    async def main() -> None:
        a = Cluster(redis.url, "a", ttl_s=ttl, prefix="f1:")
        await a.start()
        probe = threading.Thread(target=other_member)
        try:
            assert await a.acquire(1)
            fence = a.fence(1)
            assert fence is not None
            probe.start()
            await until(lambda: tries, 10, "the other member's first try")
            t0 = time.monotonic()
            time.sleep(2 * ttl)  # blocks this event loop: nothing of a's runs on it
            t1 = time.monotonic()
            await until(lambda: tries and tries[-1][0] > t1, 10, "a try after the block")
            stop.set()
            await asyncio.to_thread(probe.join, 10)
            during = [got for t, got in tries if t0 < t < t1]
            assert len(during) >= 5, during  # the other member kept trying meanwhile
            assert not any(got for _, got in tries)  # and never got the lease
            assert await a.owner(1) == "a"
            assert fence.is_valid() and a.fence(1) is fence
        finally:
            stop.set()
            await a.close()

    asyncio.run(main())


@pytest.mark.slow
def test_a_lease_lost_to_another_owner_fences_its_writes_at_once(
    redis: RedisServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="cardiopace.runtime")
    ttl = 4.0  # period 1 s, margin 2 s: the renewal round finds the loss well before
    engine = make_engine(f"sqlite:///{tmp_path / 'fence.db'}")
    _meta.create_all(engine)
    sm = make_sessionmaker(engine)
    writer = StoreWriter(sm)
    r = redis_lib.Redis.from_url(redis.url)
    key = "f2:lease:5"
    fenced: list[FenceLike] = []

    async def main() -> None:
        a = Cluster(redis.url, "a", ttl_s=ttl, prefix="f2:")
        await a.start()
        a.on_fenced = fenced.append  # called from the renewal thread
        try:
            assert await a.acquire(5)
            fence = a.fence(5)
            assert fence is not None
            await writer.submit(_insert(1, 5), fence=fence)
            assert _count(sm) == 1
            # right after one of a's renewals, another process overwrites the lease
            before = fence.renewed_at
            await until(lambda: fence.renewed_at > before, 10, "a renewal")
            r.set(key, "intruder", px=int(ttl * 1000))
            await until(lambda: fenced, 10, "the renewal thread to report the fence")
            assert fenced == [fence] and not fence.is_valid()
            assert fence.reason is not None and fence.reason.startswith("lease lost"), fence
            assert a.fence(5) is None and a.held() == {}
            with pytest.raises(Fenced):
                await writer.submit(_insert(3, 5), fence=fence, rows=3)
            assert _count(sm) == 1  # dropped, not committed
            assert r.get(key) == b"intruder"  # a never touches the other's lease
            # once fenced, for good: a lease of ours again does not bring it back, and a
            # neither renews it nor takes it back before it expires
            r.set(key, "a", px=int(ttl * 1000))
            assert not await a.acquire(5)
            await asyncio.sleep(1.5 * a.period_s)
            assert not fence.is_valid() and a.fence(5) is None
            assert 0 < int(r.pttl(key)) < int(ttl * 1000) - 1000  # not renewed by a
        finally:
            await a.close()

    try:
        asyncio.run(main())
    finally:
        writer.close()
        engine.dispose()
    assert [x for x in _dropped_logs(caplog, 5) if "3 row(s) dropped" in x]


@pytest.mark.slow
def test_renewals_that_cannot_reach_redis_fence_the_writes_within_the_margin(
    proxy: _Proxy, pg_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="cardiopace.runtime")
    ttl = 1.5
    engine = make_engine(pg_url)
    _meta.create_all(engine)
    sm = make_sessionmaker(engine)
    writer = StoreWriter(sm)
    fenced: list[FenceLike] = []
    direct = redis_lib.Redis(host="127.0.0.1", port=proxy.upstream)

    async def main() -> None:
        a = Cluster(proxy.url, "a", ttl_s=ttl, prefix="f3:")
        await a.start()
        a.on_fenced = fenced.append
        try:
            assert await a.acquire(6)
            fence = a.fence(6)
            assert fence is not None
            await asyncio.sleep(2 * a.period_s)
            await writer.submit(_insert(2, 6), fence=fence, rows=2)
            assert _count(sm) == 2
            t_cut = time.monotonic()
            proxy.cut()  # a's Redis is gone: its renewals fail from now on
            # the last successful renewal was sent before the cut, so by t_cut + margin the
            # fence has failed, whatever the renewal thread is doing
            await asyncio.sleep(max(0.0, t_cut + a.fence_margin_s - time.monotonic()) + 0.01)
            assert not fence.is_valid()
            with pytest.raises(Fenced):
                await writer.submit(_insert(4, 6), fence=fence, rows=4)
            assert _count(sm) == 2
            await until(lambda: fenced, 10, "the renewal thread to report the fence")
            assert fenced == [fence] and a.fence(6) is None
            # the lease itself outlives the fence by the other half of the ttl, then expires
            await until(lambda: direct.get("f3:lease:6") is None, 10, "the lease to expire")
            assert time.monotonic() - fence.renewed_at >= ttl - 0.05
        finally:
            await a.close()

    try:
        asyncio.run(main())
    finally:
        writer.close()
        engine.dispose()
    assert [x for x in _dropped_logs(caplog, 6) if "4 row(s) dropped" in x]


# -- two managers on one PostgreSQL and one Redis ------------------------------------------

_TTL = 2.0
_TIME_SCALE = 10.0
_PHASES = [
    {"name": "rest", "duration_s": 600.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 60.0, "target_bpm": 105.0},
]


def _new_session(url: str) -> int:
    upgrade_to_head(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as db:
            c = m.Clinician(email="fence@example.org", password_hash="not-a-login")
            db.add(c)
            db.flush()
            s = m.Subject(
                owner_id=c.id, name="fence", age=40, sex="male", mass_kg=75, height_cm=178
            )
            db.add(s)
            db.flush()
            row = m.ExerciseSession(
                subject_id=s.id,
                owner_id=c.id,
                exercise="cycling",
                protocol="custom",
                controller="pi",
                params={
                    "device": {"kind": "simulated", "subject": "S1", "exercise": "cycling"},
                    "phases": _PHASES,
                    "time_scale": _TIME_SCALE,
                },
            )
            db.add(row)
            db.commit()
            return int(row.id)
    finally:
        engine.dispose()


_SESSION_JOBS = "cardiopace.runtime.session."
"""The module prefix of every store job a session runner submits."""


class _RecordingWriter(StoreWriter):
    """A store writer that notes when each committed job's commit returned."""

    def __init__(self, sm: sessionmaker[Session]) -> None:
        super().__init__(sm)
        self.commits: list[tuple[str, float]] = []

    def _run(self, job: Callable[[Session], T], fence: FenceLike | None = None, rows: int = 1) -> T:
        result = super()._run(job, fence, rows)
        self.commits.append((f"{job.__module__}:{job.__qualname__}", time.monotonic()))
        return result


class _Member:
    """One cluster member: a SessionManager on its own event loop in its own thread."""

    def __init__(
        self, name: str, db_url: str, redis_url: str, prefix: str, ttl_s: float = _TTL
    ) -> None:
        self.name = f"{name}-{secrets.token_hex(4)}"
        self.ttl_s = ttl_s
        self.db_url = db_url
        self.redis_url = redis_url
        self.prefix = prefix
        self.acquired: list[tuple[int, float, dict[str, int]]] = []  # sid, when, max ids
        self.mgr: SessionManager
        self.loop: asyncio.AbstractEventLoop
        self._ready = threading.Event()
        self._stop: asyncio.Event
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self._error: BaseException | None = None

    def __enter__(self) -> _Member:
        self._thread.start()
        assert self._ready.wait(30), f"member {self.name} did not start"
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        assert not self._thread.is_alive(), f"member {self.name} did not stop"

    def call(self, coro: Coroutine[Any, Any, T], timeout: float = 30.0) -> T:
        """Run ``coro`` on the member's loop and wait for its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    async def _main(self) -> None:
        try:
            self._engine = make_engine(self.db_url)
            sm = make_sessionmaker(self._engine)
            cluster = Cluster(self.redis_url, self.name, ttl_s=self.ttl_s, prefix=self.prefix)
            await cluster.start()
            acquire = cluster.acquire

            async def recorded(sid: int) -> bool:
                when = time.monotonic()
                ok = await acquire(sid)
                if ok:
                    ids = {
                        table: int(self._max_id(table, sid))
                        for table in ("control_log", "hr_samples", "er_samples", "rr_samples")
                    }
                    self.acquired.append((sid, when, ids))
                return ok

            cluster.acquire = recorded  # type: ignore[method-assign]
            self.mgr = SessionManager(sm, Bus(maxsize=100_000), cluster=cluster)
            self.mgr.writer.close()
            self.writer = _RecordingWriter(sm)
            self.mgr.writer = self.writer
            await self.mgr.startup()
            self.loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            raise
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            await self.mgr.shutdown()
            self._engine.dispose()

    def _max_id(self, table: str, sid: int) -> int:
        with self._engine.connect() as conn:
            got = conn.execute(
                sa.text(f"SELECT coalesce(max(id), 0) FROM {table} WHERE session_id = :sid"),
                {"sid": sid},
            ).scalar()
        return int(got or 0)


def _sql(url: str, query: str, **params: Any) -> list[tuple[Any, ...]]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(sa.text(query), params)]
    finally:
        engine.dispose()


def _ticks(url: str, sid: int) -> list[tuple[int, int, float]]:
    """(id, tick, t) of the session's control log, by tick."""
    return [
        (int(i), int(k), float(t))
        for i, k, t in _sql(
            url,
            "SELECT id, tick, t FROM control_log WHERE session_id = :sid ORDER BY tick",
            sid=sid,
        )
    ]


def _assert_ticks_whole(url: str, sid: int) -> list[tuple[int, int, float]]:
    ticks = _ticks(url, sid)
    assert [k for _, k, _ in ticks] == list(range(1, len(ticks) + 1)), ticks  # no gap, no twin
    assert all(abs(t - 10.0 * k) < 1e-6 for _, k, t in ticks)
    return ticks


def _duplicates(url: str, sid: int, table: str, where: str = "") -> list[tuple[Any, ...]]:
    return _sql(
        url,
        f"SELECT t, count(*) FROM {table} WHERE session_id = :sid {where} "
        "GROUP BY t HAVING count(*) > 1",
        sid=sid,
    )


def _block(seconds: float | None = None, until: Callable[[], bool] | None = None) -> Any:
    """A coroutine that blocks its event loop (a saturated loop, to the extreme)."""

    async def block() -> float:
        t0 = time.monotonic()
        if seconds is not None:
            time.sleep(seconds)
        if until is not None:
            wait_until(until, 60, "the condition to end the block")
        return time.monotonic() - t0

    return block()


@pytest.mark.slow
def test_a_blocked_event_loop_keeps_the_session_in_its_owner(
    pg_url: str, redis: RedisServer
) -> None:
    sid = _new_session(pg_url)
    r = redis_lib.Redis.from_url(redis.url)
    prefix = f"fence-{secrets.token_hex(4)}:"
    # a longer lease than the other members': the renewal thread must not miss its
    # 1-s margin (TTL 2 s) to a loaded machine's scheduling while b's loop and the
    # writers share the process (a CI run fenced it that way); the block still outlasts
    # the lease 2.5 times
    ttl = 2 * _TTL
    a_member, b_member = (_Member(n, pg_url, redis.url, prefix, ttl) for n in ("a", "b"))
    with a_member as a, b_member as b:
        runner = a.call(a.mgr.start(sid))
        wait_until(lambda: len(_ticks(pg_url, sid)) >= 2, 30, "two ticks")
        future = asyncio.run_coroutine_threadsafe(_block(seconds=2.5 * ttl), a.loop)
        owners = []
        while not future.done():  # b's loop runs on meanwhile, and scans for orphans
            owners.append(r.get(f"{prefix}lease:{sid}"))
            time.sleep(0.05)
        assert future.result() >= 2.5 * ttl
        last = max(t for _, _, t in _ticks(pg_url, sid))
        wait_until(lambda: max(t for _, _, t in _ticks(pg_url, sid)) >= last + 20, 30, "more ticks")
        assert a.call(a.mgr.stop(sid, "test")) == "stopped"
        assert len(owners) >= 20 and set(owners) == {a.name.encode()}, set(owners)
        assert b.acquired == [] and b.mgr.takeovers == 0 and not b.mgr.runners
        assert runner.fence is not None and not runner.abandoned
        assert a.writer.jobs_fenced == 0
        acked = dict(runner.acknowledged)
    assert _sql(pg_url, "SELECT state FROM sessions WHERE id = :sid", sid=sid) == [("stopped",)]
    _assert_ticks_whole(pg_url, sid)
    for stream in ("hr", "er", "rr"):
        assert _duplicates(pg_url, sid, f"{stream}_samples") == [], stream
        [(n,)] = _sql(
            pg_url, f"SELECT count(*) FROM {stream}_samples WHERE session_id = :sid", sid=sid
        )
        assert n == acked[stream] > 0, (stream, n, acked)


@pytest.mark.slow
def test_a_partitioned_owner_is_fenced_and_the_taker_runs_the_session_alone(
    pg_url: str, redis: RedisServer, proxy: _Proxy, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="cardiopace.runtime")
    sid = _new_session(pg_url)
    prefix = f"fence-{secrets.token_hex(4)}:"
    a_member, b_member = (
        _Member("a", pg_url, proxy.url, prefix),
        _Member("b", pg_url, redis.url, prefix),
    )
    with a_member as a, b_member as b:
        old = a.call(a.mgr.start(sid))
        wait_until(lambda: len(_ticks(pg_url, sid)) >= 2, 30, "two ticks")

        def taken_over() -> bool:
            new = b.mgr.runners.get(sid)
            return new is not None and new.ticks >= 2

        # a's loop is blocked and a cut off from Redis: its lease expires, b takes the
        # session over and runs it while a's loop is still blocked
        proxy.cut()
        future = asyncio.run_coroutine_threadsafe(_block(until=taken_over), a.loop)
        future.result(90)
        # a's loop runs again: its runner catches up on the lost time and tries to store
        # it, all of which the fence drops, and is abandoned
        wait_until(lambda: not a.mgr.runners, 30, "a to let the session go")
        new = b.mgr.runners[sid]
        ticks_then = new.ticks
        wait_until(lambda: new.ticks >= ticks_then + 2, 30, "b's ticks after a woke up")
        assert b.call(b.mgr.stop(sid, "test")) == "stopped"
        proxy.heal()
        assert old.abandoned and a.mgr.takeovers == 0 and b.mgr.takeovers == 1
        [(taken_sid, t_acquired, max_ids)] = b.acquired
        assert taken_sid == sid
        t_start = new.config.t_start  # the takeover point: the last tick a stored
        old_acked, new_acked = dict(old.acknowledged), dict(new.acknowledged)
        # the session's own writes (cardiopace.runtime.session.*), not the manager's
        a_commits = [(name, t) for name, t in a.writer.commits if name.startswith(_SESSION_JOBS)]
        assert a_commits, "a stored nothing before the partition"
        # exactly one process at a time: each of a's commits returned before b took the lease
        late = [(name, t - t_acquired) for name, t in a_commits if t >= t_acquired]
        assert late == [], late
        assert a.writer.jobs_fenced >= 1
    dropped = [x for x in _dropped_logs(caplog, sid) if "row(s) dropped" in x]
    assert dropped, "no write of a was dropped"
    assert _sql(pg_url, "SELECT state FROM sessions WHERE id = :sid", sid=sid) == [("stopped",)]
    ticks = _assert_ticks_whole(pg_url, sid)
    # no stored tick of the old owner later than the takeover point (its rows: ids up to
    # those stored when b took the lease), and b resumed from a's last stored tick
    assert max(t for i, _, t in ticks if i <= max_ids["control_log"]) == t_start
    assert min(t for i, _, t in ticks if i > max_ids["control_log"]) == t_start + 10.0
    for stream in ("hr", "er", "rr"):
        table = f"{stream}_samples"
        # each owner's samples are once each; the new owner's all after the takeover point
        # (the old one's past its last tick and the new one's re-run of that span overlap
        # in time: the resume semantics, not a second writer)
        boundary = max_ids[table]
        assert _duplicates(pg_url, sid, table, f"AND id <= {boundary}") == [], stream
        assert _duplicates(pg_url, sid, table, f"AND id > {boundary}") == [], stream
        [(first_new,)] = _sql(
            pg_url,
            f"SELECT min(t) FROM {table} WHERE session_id = :sid AND id > {boundary}",
            sid=sid,
        )
        assert first_new is not None and first_new > t_start, (stream, first_new, t_start)
        # every stored row was acknowledged by the runner that stored it: none of the
        # dropped batches got in
        [(n,)] = _sql(pg_url, f"SELECT count(*) FROM {table} WHERE session_id = :sid", sid=sid)
        assert n == old_acked[stream] + new_acked[stream], (stream, n, old_acked, new_acked)


@pytest.mark.slow
def test_a_fenced_session_stays_running_and_its_member_takes_it_back(
    pg_url: str, proxy: _Proxy
) -> None:
    sid = _new_session(pg_url)
    direct = redis_lib.Redis(host="127.0.0.1", port=proxy.upstream)
    prefix = f"fence-{secrets.token_hex(4)}:"
    with _Member("a", pg_url, proxy.url, prefix) as a:
        old = a.call(a.mgr.start(sid))
        wait_until(lambda: len(_ticks(pg_url, sid)) >= 2, 30, "two ticks")
        proxy.cut()  # the event loop runs on: the fence alone stops the session here
        wait_until(lambda: not a.mgr.runners, 30, "a to let the session go")
        assert old.abandoned
        state = _sql(pg_url, "SELECT state FROM sessions WHERE id = :sid", sid=sid)
        assert state == [("running",)]  # not interrupted: to be taken over
        wait_until(lambda: direct.get(f"{prefix}lease:{sid}") is None, 30, "the lease to expire")
        stored = len(_ticks(pg_url, sid))
        proxy.heal()
        wait_until(lambda: a.mgr.takeovers == 1, 30, "a to take the session back")
        new = a.mgr.runners[sid]
        assert new is not old and new.fence is not None and new.fence is not old.fence
        wait_until(lambda: len(_ticks(pg_url, sid)) >= stored + 2, 30, "ticks of the resumed run")
        assert a.call(a.mgr.stop(sid, "test")) == "stopped"
    assert _sql(pg_url, "SELECT state FROM sessions WHERE id = :sid", sid=sid) == [("stopped",)]
    _assert_ticks_whole(pg_url, sid)
