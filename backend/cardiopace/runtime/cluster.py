"""Several server processes, one set of sessions: leases, shared views and commands on Redis.

With ``CARDIOPACE_REDIS_URL`` set, every ``cardiopace serve`` process that shares the database
and the Redis is one member of a cluster (each has a random :attr:`Cluster.instance_id`):

- **Leases.** A session runs in exactly one process: the one holding the Redis key
  ``<prefix>lease:<session id>``, set with ``SET NX PX`` to its instance id. The owner renews
  it every ``ttl_s / 4`` from a thread of its own (a blocking redis-py client, so a saturated
  event loop cannot make a renewal late); renewing and releasing are compare-and-set (a Lua
  script), so a process can never extend or drop a lease it no longer holds. When the owner
  dies (even by ``kill -9``), the key expires ``ttl_s`` after the last renewal, and another
  member, which scans for sessions marked ``running`` in the database with no lease, takes
  the lease and resumes the session from its last logged tick (the same path as *resume*,
  with the session's measured HR_rest and last model). With the defaults (ttl 8 s, scan
  every 2 s) a session is taken over within about 11 s of its owner's death.
- **Fences.** Each lease this process holds has a :class:`Fence`, which says whether the
  process may still act for the session. It is valid while the last *successful* renewal
  (timed when it was sent) is younger than :attr:`Cluster.fence_margin_s` (``ttl_s / 2``),
  and never again once the lease was found in another's hands or the margin passed. The
  store writer consults it in its own thread right before each commit of the session's
  rows (:meth:`~cardiopace.runtime.writer.StoreWriter.submit`): a fenced session's writes
  are dropped, and its runner is abandoned, the session left ``running`` for a member
  (another, or this one once its renewals succeed again) to take over.
- **Views.** The owner writes each of its sessions' live view (state, loop, phase, the
  session clock) to ``<prefix>view:<session id>`` every scan, with the lease's expiry, so
  ``GET /api/sessions/{id}`` in another process shows the same live values.
- **Commands.** Stop, loop on and loop off reach the owner through its request list
  ``<prefix>ctl:<instance id>`` (``BLPOP``); the owner answers on a one-off reply key. A
  command to a session no process holds fails as "not running".

Why the old owner has stopped writing before the taker starts. Let ``s`` be the time
(owner's monotonic clock) at which the owner *sent* its last successful renewal or its
acquisition. Redis ran it at some time ``>= s`` and set the key to expire ``ttl_s`` later,
so the key lives at least until ``s + ttl_s``; a taker's ``SET NX`` cannot succeed before,
and it reads the last tick and writes only after that. The owner commits a write only if its
fence is valid right before the commit, i.e. at a time ``c < s + ttl_s / 2``; the commit
ends at ``c + d``. So the owner's last commit ends before the taker can start as long as a
commit takes ``d < ttl_s / 2`` (4 s with the default ttl). This assumes only that the owner's
monotonic clock and the clock Redis expires keys by run at the same rate (to far better than
the 2:1 the margin allows) and that neither jumps; it assumes nothing about the taker's
clock, which only waits for the key to be gone. A commit stalled in the database for longer
than ``ttl_s / 2`` is the one case the fence cannot cover. The margin ``ttl_s / 2`` is two
renewal periods: a healthy owner's last renewal is at most ``ttl_s / 4`` (plus a round trip)
old, and a failed round is retried every ``ttl_s / 16``, so one lost or slow round trip does
not fence a session; a longer outage does, which costs a takeover (a pause of about
``ttl_s``), never data.

Keys carry the prefix, so several services may share one Redis. The live samples and ticks
travel on :class:`~cardiopace.runtime.redis_bus.RedisBus`; this module only coordinates.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

__all__ = [
    "DEFAULT_LEASE_TTL_S",
    "Cluster",
    "ClusterError",
    "Fence",
    "RemoteCallError",
    "new_instance_id",
]

_log = logging.getLogger(__name__)

DEFAULT_LEASE_TTL_S = 8.0
"""Lease time to live, s: a dead owner's sessions are free this long after its last renewal."""

_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
end
return 0
"""

_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1], KEYS[2])
end
return 0
"""
# the lease (KEYS[1]) and the live view (KEYS[2]) go together, and only from their owner:
# a process that lost the lease must not delete the view its taker publishes

_SOCKET_TIMEOUT_S = 30.0  # longer than any blocking read below (commands wait at most 10 s)

Handler = Callable[[int, str, dict[str, Any]], Awaitable[Any]]


class ClusterError(RuntimeError):
    """The cluster cannot be reached or set up."""


class RemoteCallError(RuntimeError):
    """A command to another process failed; ``code`` is a SessionError code or
    ``"unavailable"`` (no owner, or no answer in time)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def new_instance_id() -> str:
    """A process's cluster id: host, pid and 6 random bytes (unique across restarts)."""
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(6)}"


class Fence:
    """Whether this process may still act for one session it holds the lease of.

    Thread-safe: the renewal thread keeps it up to date, the store writer's thread reads it
    right before each commit, the event loop when it abandons a runner. Valid while the last
    successful renewal was sent less than ``margin_s`` ago (monotonic clock) and the lease
    was not found lost; once invalid, it stays so (a new acquisition makes a new fence).

    Parameters
    ----------
    session_id : int
    margin_s : float, s
        How long after the last successful renewal the lease is still taken as ours.
    renewed_at : float, s
        ``time.monotonic()`` when the acquisition (or a renewal) was sent.
    """

    def __init__(self, session_id: int, margin_s: float, renewed_at: float) -> None:
        self.session_id = int(session_id)
        self.margin_s = float(margin_s)
        self._renewed_at = float(renewed_at)
        self._reason: str | None = None
        self._lock = threading.Lock()

    def _check(self, now: float) -> bool:
        # with the lock held
        if self._reason is not None:
            return False
        age = now - self._renewed_at
        if age < self.margin_s:
            return True
        self._reason = f"no successful lease renewal for {age:.2f} s"
        return False

    def is_valid(self) -> bool:
        """True while the lease is known to be ours (see the class docstring)."""
        with self._lock:
            return self._check(time.monotonic())

    def renewed(self, sent_at: float) -> None:
        """A renewal sent at ``sent_at`` (monotonic) succeeded; no effect once invalid."""
        with self._lock:
            if self._check(time.monotonic()):
                self._renewed_at = max(self._renewed_at, float(sent_at))

    def revoke(self, reason: str) -> None:
        """Invalidate the fence for good (lease lost or released)."""
        with self._lock:
            if self._reason is None:
                self._reason = reason

    @property
    def renewed_at(self) -> float:
        """``time.monotonic()`` when the last successful renewal was sent."""
        with self._lock:
            return self._renewed_at

    @property
    def reason(self) -> str | None:
        """Why the fence is invalid (None while it is valid)."""
        with self._lock:
            self._check(time.monotonic())
            return self._reason

    def __repr__(self) -> str:
        return f"Fence(session={self.session_id}, invalid={self.reason!r})"


class Cluster:
    """This process's membership of the cluster.

    Parameters
    ----------
    url : str
        ``redis://host:port/db``.
    instance_id : str, optional
        Default :func:`new_instance_id`.
    ttl_s : float, s
        Lease time to live; renewed every ``ttl_s / 4`` by the renewal thread.
    prefix : str
        Key prefix.

    Attributes
    ----------
    on_fenced : callable or None
        ``on_fenced(fence)``, called *from the renewal thread* when a held lease's fence
        becomes invalid (lost, or not renewed within the margin); the lease is then no longer
        renewed. The session manager hands it to its event loop.
    """

    def __init__(
        self,
        url: str,
        instance_id: str | None = None,
        *,
        ttl_s: float = DEFAULT_LEASE_TTL_S,
        prefix: str = "cardiopace:",
    ) -> None:
        if not ttl_s > 0.5:
            raise ValueError(f"ttl_s must be > 0.5 s, got {ttl_s}")
        self.url = url
        self.instance_id = instance_id or new_instance_id()
        self.ttl_s = float(ttl_s)
        self.prefix = prefix
        self.on_fenced: Callable[[Fence], None] | None = None
        self._client: Any = None
        self._sync: Any = None
        self._renew: Any = None
        self._release: Any = None
        self._serve_task: asyncio.Task[None] | None = None
        self._commands: set[asyncio.Future[None]] = set()
        self._held: dict[int, Fence] = {}
        self._held_lock = threading.Lock()
        self._stop_renewing = threading.Event()
        self._renewer: threading.Thread | None = None

    @property
    def period_s(self) -> float:
        """How often leases are renewed and orphans looked for, s."""
        return self.ttl_s / 4

    @property
    def fence_margin_s(self) -> float:
        """How long after its last successful renewal a lease is still taken as ours, s
        (``ttl_s / 2``; see the module docstring)."""
        return self.ttl_s / 2

    @property
    def _retry_s(self) -> float:
        return self.ttl_s / 16

    @property
    def _renew_timeout_s(self) -> float:
        # well under the margin: a renewal stuck on the network is given up and retried
        return max(0.1, min(1.0, self.ttl_s / 8))

    def _key(self, kind: str, ident: int | str) -> str:
        return f"{self.prefix}{kind}:{ident}"

    async def start(self, timeout: float = 10.0) -> None:
        """Connect and start the renewal thread.

        Raises
        ------
        ClusterError
            If Redis does not answer within ``timeout`` seconds.
        """
        import redis
        import redis.asyncio as aioredis

        # redis-py's socket timeout (5 s by default) must outlast the blocking reads
        self._client = aioredis.Redis.from_url(
            self.url, socket_connect_timeout=timeout, socket_timeout=_SOCKET_TIMEOUT_S
        )
        try:
            async with asyncio.timeout(timeout):  # not wait_for: see session.wait_done
                await self._client.ping()
        except Exception as exc:
            await self._client.aclose()
            raise ClusterError(f"cannot reach Redis at {self.url}: {exc}") from exc
        self._sync = redis.Redis.from_url(self.url, socket_timeout=2.0, socket_connect_timeout=2.0)
        self._renew = self._client.register_script(_RENEW)
        self._release = self._client.register_script(_RELEASE)
        self._stop_renewing.clear()
        self._renewer = threading.Thread(
            target=self._renew_loop, name=f"cardiopace-lease-{self.instance_id}", daemon=True
        )
        self._renewer.start()

    async def close(self) -> None:
        """Stop renewing and serving commands, and disconnect (leases are left to the
        caller: those not released expire ``ttl_s`` after their last renewal)."""
        self._stop_renewing.set()
        if self._renewer is not None:
            await asyncio.to_thread(self._renewer.join, 5.0)
            self._renewer = None
        if self._serve_task is not None:
            self._serve_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._serve_task
            self._serve_task = None
        if self._client is not None:
            await self._client.aclose()
        if self._sync is not None:
            self._sync.close()

    # -- leases ------------------------------------------------------------------------

    async def acquire(self, session_id: int) -> bool:
        """Take the session's lease if nobody holds it; True if it is now ours (then
        :meth:`fence` gives its fence and the renewal thread keeps it).

        A lease of ours whose fence was lost is not taken back: it is left to expire.
        """
        key, ttl_ms = self._key("lease", session_id), int(self.ttl_s * 1000)
        sent = time.monotonic()
        ok = await self._client.set(key, self.instance_id, nx=True, px=ttl_ms)
        if not ok:
            with self._held_lock:
                mine = self._held.get(session_id)
            if mine is None or not mine.is_valid():
                return False
            # already ours and held: extend it (compare-and-set), as a renewal
            if not await self._renew(keys=[key], args=[self.instance_id, ttl_ms]):
                return False
            mine.renewed(sent)
            return mine.is_valid()
        fence = Fence(session_id, self.fence_margin_s, sent)
        if not fence.is_valid():  # the answer came too late to be sure: let it expire
            _log.error("session %s: lease taken too late to be sure of it; left", session_id)
            return False
        with self._held_lock:
            self._held[session_id] = fence
        return True

    def fence(self, session_id: int) -> Fence | None:
        """The fence of a lease this process holds (None: not held, or fenced)."""
        with self._held_lock:
            return self._held.get(session_id)

    def held(self) -> dict[int, Fence]:
        """The leases this process holds and renews, with their fences (a copy)."""
        with self._held_lock:
            return dict(self._held)

    async def renew(self, session_ids: Iterable[int]) -> set[int]:
        """Renew our leases once, now (the renewal thread does it on its own); the ids
        whose lease is no longer ours (lost: their fences are revoked)."""
        lost: set[int] = set()
        for sid in session_ids:
            sent = time.monotonic()
            held = await self._renew(
                keys=[self._key("lease", sid)], args=[self.instance_id, int(self.ttl_s * 1000)]
            )
            fence = self.fence(sid)
            if held:
                if fence is not None:
                    fence.renewed(sent)
                continue
            lost.add(sid)
            if fence is not None:
                fence.revoke("lease lost: another process holds it, or it expired")
                self._drop(sid, fence)
        return lost

    async def release(self, session_id: int) -> None:
        """Drop our lease and our live view (no effect on a lease another process holds,
        or on its view)."""
        with self._held_lock:
            fence = self._held.pop(session_id, None)
        if fence is not None:
            fence.revoke("lease released")
        await self._release(
            keys=[self._key("lease", session_id), self._key("view", session_id)],
            args=[self.instance_id],
        )

    async def owner(self, session_id: int) -> str | None:
        """The instance id holding the session's lease, or None."""
        value = await self._client.get(self._key("lease", session_id))
        return value.decode() if isinstance(value, bytes) else value

    async def owners(self, session_ids: Iterable[int]) -> dict[int, str | None]:
        """The lease holder of each session (None: free)."""
        ids = list(session_ids)
        if not ids:
            return {}
        values = await self._client.mget([self._key("lease", s) for s in ids])
        return {
            s: (v.decode() if isinstance(v, bytes) else v) for s, v in zip(ids, values, strict=True)
        }

    # -- the renewal thread ------------------------------------------------------------

    def _drop(self, session_id: int, fence: Fence) -> None:
        """Stop renewing a fenced lease (it expires on its own) and tell the owner."""
        with self._held_lock:
            if self._held.get(session_id) is not fence:
                return  # released, or already dropped
            del self._held[session_id]
        _log.error(
            "session %s: fenced (%s): this process stops acting for it; its lease is left to "
            "expire",
            session_id,
            fence.reason,
        )
        callback = self.on_fenced
        if callback is not None:
            try:
                callback(fence)
            except Exception:
                _log.exception("session %s: the fence callback failed", session_id)

    def _renew_loop(self) -> None:
        """The renewal thread: every ``ttl_s / 4`` (``ttl_s / 16`` after a failed round)
        renew every held lease in one pipelined round trip."""
        import redis

        timeout = self._renew_timeout_s
        client = redis.Redis.from_url(
            self.url, socket_timeout=timeout, socket_connect_timeout=timeout
        )
        script = client.register_script(_RENEW)
        failing = False
        try:
            next_at = time.monotonic()
            while not self._stop_renewing.wait(max(0.0, next_at - time.monotonic())):
                started = time.monotonic()
                try:
                    ok = self._renew_round(client, script)
                except Exception:  # never let the thread die
                    _log.exception("lease renewal round failed")
                    ok = False
                if not ok and not failing:
                    _log.warning("lease renewal failed; retrying every %.2f s", self._retry_s)
                elif ok and failing:
                    _log.warning("lease renewal works again")
                failing = not ok
                next_at = started + (self.period_s if ok else self._retry_s)
        finally:
            client.close()

    def _renew_round(self, client: Any, script: Any) -> bool:
        """One renewal of every held lease; False when Redis could not be reached."""
        held = self.held()
        if not held:
            return True
        ttl_ms = int(self.ttl_s * 1000)
        sent = time.monotonic()
        results: list[Any] | None
        try:
            pipe = client.pipeline(transaction=False)
            for sid in held:
                script(keys=[self._key("lease", sid)], args=[self.instance_id, ttl_ms], client=pipe)
            results = list(pipe.execute())
        except Exception as exc:
            _log.debug("lease renewal: %s", exc)
            results = None
        for i, (sid, fence) in enumerate(held.items()):
            if results is not None:
                if results[i] == 1:
                    fence.renewed(sent)
                else:
                    fence.revoke("lease lost: another process holds it, or it expired")
            if not fence.is_valid():
                self._drop(sid, fence)
        return results is not None

    # -- views -------------------------------------------------------------------------

    async def put_views(self, views: dict[int, dict[str, Any]]) -> None:
        """Publish the live views of our sessions (they expire with the leases)."""
        if not views:
            return
        pipe = self._client.pipeline(transaction=False)
        now = time.time()
        for sid, view in views.items():
            body = json.dumps({**view, "written": now}, default=str)
            pipe.set(self._key("view", sid), body, px=int(self.ttl_s * 1000))
        await pipe.execute()

    def get_view(self, session_id: int) -> dict[str, Any] | None:
        """The last published view of a session another process runs (blocking; a loopback
        round trip), or None."""
        try:
            raw = self._sync.get(self._key("view", session_id))
        except Exception as exc:
            _log.warning("cannot read the view of session %s from Redis: %s", session_id, exc)
            return None
        if raw is None:
            return None
        view = json.loads(raw)
        return view if isinstance(view, dict) else None

    # -- commands ----------------------------------------------------------------------

    async def call(
        self, session_id: int, op: str, args: dict[str, Any] | None = None, timeout: float = 10.0
    ) -> Any:
        """Run ``op`` on the process that owns the session; its result.

        Raises
        ------
        RemoteCallError
            ``unavailable`` when no process holds the session or none answers in time;
            otherwise the owner's SessionError code and message.
        """
        if not 0 < timeout <= 20:
            raise ValueError(f"timeout must be in (0, 20] s, got {timeout}")
        owner = await self.owner(session_id)
        if owner is None:
            raise RemoteCallError("unavailable", f"session {session_id} is not running")
        rid = secrets.token_hex(8)
        reply = self._key("reply", rid)
        request = {"id": rid, "sid": session_id, "op": op, "args": args or {}, "reply": reply}
        await self._client.rpush(self._key("ctl", owner), json.dumps(request))
        got = await self._client.blpop([reply], timeout=timeout)
        if got is None:
            raise RemoteCallError(
                "unavailable", f"the process running session {session_id} did not answer"
            )
        answer = json.loads(got[1])
        if not answer.get("ok"):
            raise RemoteCallError(str(answer.get("code", "invalid")), str(answer.get("error")))
        return answer.get("result")

    @staticmethod
    async def _answer(
        client: Any, handler: Handler, sid: int, op: str, request: dict[str, Any], reply_key: str
    ) -> None:
        answer: dict[str, Any]
        try:
            result = await handler(sid, op, dict(request.get("args") or {}))
            answer = {"ok": True, "result": result}
        except Exception as exc:
            code = getattr(exc, "code", "invalid")
            answer = {"ok": False, "code": code, "error": str(exc)}
        try:
            pipe = client.pipeline(transaction=False)
            pipe.rpush(reply_key, json.dumps(answer, default=str))
            pipe.expire(reply_key, 30)
            await pipe.execute()
        except Exception as exc:  # the caller times out and says so
            _log.warning("cannot answer cluster command %s for session %s: %s", op, sid, exc)

    def serve(self, handler: Handler) -> None:
        """Answer the commands sent to this process with ``handler(sid, op, args)``."""
        self._serve_task = asyncio.ensure_future(self._serve(handler))

    async def _serve(self, handler: Handler) -> None:
        import redis.asyncio as aioredis

        queue = self._key("ctl", self.instance_id)
        backoff = 0.1
        while True:
            client = aioredis.Redis.from_url(self.url, socket_timeout=_SOCKET_TIMEOUT_S)
            try:
                while True:
                    got = await client.blpop([queue], timeout=2)
                    if got is None:
                        continue
                    backoff = 0.1
                    try:
                        request = json.loads(got[1])
                        sid, op = int(request["sid"]), str(request["op"])
                        reply_key = str(request["reply"])
                    except (ValueError, KeyError, TypeError):
                        _log.warning("ignoring a malformed cluster command")
                        continue
                    # each command in a task of its own: one that waits (a device message
                    # answered once stored) holds up no other session's
                    command = asyncio.ensure_future(
                        self._answer(client, handler, sid, op, request, reply_key)
                    )
                    self._commands.add(command)
                    command.add_done_callback(self._commands.discard)
            except asyncio.CancelledError:
                for running in tuple(self._commands):
                    running.cancel()
                raise
            except Exception as exc:
                _log.warning("cluster command server: %s; retrying in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, 5.0)
            finally:
                with contextlib.suppress(Exception):
                    await client.aclose()
