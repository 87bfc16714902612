"""Several server processes, one set of sessions: leases, shared views and commands on Redis.

With ``CARDIOPACE_REDIS_URL`` set, every ``cardiopace serve`` process that shares the database
and the Redis is one member of a cluster (each has a random :attr:`Cluster.instance_id`):

- **Leases.** A session runs in exactly one process: the one holding the Redis key
  ``<prefix>lease:<session id>``, set with ``SET NX PX`` to its instance id. The owner renews
  it every ``ttl_s / 4``; renewing and releasing are compare-and-set (a Lua script), so a
  process can never extend or drop a lease it no longer holds. When the owner dies (even by
  ``kill -9``), the key expires ``ttl_s`` after the last renewal, and another member, which
  scans for sessions marked ``running`` in the database with no lease, takes the lease and
  resumes the session from its last logged tick (the same path as *resume*, with the
  session's measured HR_rest and last model). With the defaults (ttl 8 s, scan every 2 s)
  a session is taken over within about 11 s of its owner's death.
- **Views.** The owner writes each of its sessions' live view (state, loop, phase, the
  session clock) to ``<prefix>view:<session id>`` every scan, with the lease's expiry, so
  ``GET /api/sessions/{id}`` in another process shows the same live values.
- **Commands.** Stop, loop on and loop off reach the owner through its request list
  ``<prefix>ctl:<instance id>`` (``BLPOP``); the owner answers on a one-off reply key. A
  command to a session no process holds fails as "not running".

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
import time
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

__all__ = ["DEFAULT_LEASE_TTL_S", "Cluster", "ClusterError", "RemoteCallError", "new_instance_id"]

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
  return redis.call('DEL', KEYS[1])
end
return 0
"""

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


class Cluster:
    """This process's membership of the cluster.

    Parameters
    ----------
    url : str
        ``redis://host:port/db``.
    instance_id : str, optional
        Default :func:`new_instance_id`.
    ttl_s : float, s
        Lease time to live; renewed every ``ttl_s / 4``.
    prefix : str
        Key prefix.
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
        self._client: Any = None
        self._sync: Any = None
        self._renew: Any = None
        self._release: Any = None
        self._serve_task: asyncio.Task[None] | None = None

    @property
    def period_s(self) -> float:
        """How often leases are renewed and orphans looked for, s."""
        return self.ttl_s / 4

    def _key(self, kind: str, ident: int | str) -> str:
        return f"{self.prefix}{kind}:{ident}"

    async def start(self, timeout: float = 10.0) -> None:
        """Connect.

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
            await asyncio.wait_for(self._client.ping(), timeout)
        except Exception as exc:
            await self._client.aclose()
            raise ClusterError(f"cannot reach Redis at {self.url}: {exc}") from exc
        self._sync = redis.Redis.from_url(self.url, socket_timeout=2.0, socket_connect_timeout=2.0)
        self._renew = self._client.register_script(_RENEW)
        self._release = self._client.register_script(_RELEASE)

    async def close(self) -> None:
        """Stop serving commands and disconnect (leases are left to the caller)."""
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
        """Take the session's lease if nobody holds it; True if it is now ours."""
        ok = await self._client.set(
            self._key("lease", session_id), self.instance_id, nx=True, px=int(self.ttl_s * 1000)
        )
        if ok:
            return True
        return bool(await self.owner(session_id) == self.instance_id)

    async def renew(self, session_ids: Iterable[int]) -> set[int]:
        """Renew our leases; the ids whose lease is no longer ours (lost)."""
        lost: set[int] = set()
        for sid in session_ids:
            held = await self._renew(
                keys=[self._key("lease", sid)], args=[self.instance_id, int(self.ttl_s * 1000)]
            )
            if not held:
                lost.add(sid)
        return lost

    async def release(self, session_id: int) -> None:
        """Drop our lease (no effect on a lease another process holds)."""
        await self._release(keys=[self._key("lease", session_id)], args=[self.instance_id])
        await self._client.delete(self._key("view", session_id))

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
                    answer: dict[str, Any]
                    try:
                        result = await handler(sid, op, dict(request.get("args") or {}))
                        answer = {"ok": True, "result": result}
                    except Exception as exc:
                        code = getattr(exc, "code", "invalid")
                        answer = {"ok": False, "code": code, "error": str(exc)}
                    pipe = client.pipeline(transaction=False)
                    pipe.rpush(reply_key, json.dumps(answer, default=str))
                    pipe.expire(reply_key, 30)
                    await pipe.execute()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                _log.warning("cluster command server: %s; retrying in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, 5.0)
            finally:
                with contextlib.suppress(Exception):
                    await client.aclose()
