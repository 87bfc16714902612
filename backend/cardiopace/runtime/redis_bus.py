"""The live bus across server processes, on Redis publish/subscribe (redis-py asyncio).

:class:`RedisBus` is a :class:`~cardiopace.runtime.bus.Bus`: subscribers in this process get
their messages exactly as from the in-process bus (bounded queues, oldest dropped), and every
message published here is *also* sent to Redis, from where every other process delivers it
to its own subscribers. So a clinician connected to any process sees every session live,
whichever process runs it.

- **Publishing never blocks.** :meth:`RedisBus.publish` delivers locally and appends the
  message to a bounded outbox; a background task sends the outbox to Redis in pipelined
  batches. When Redis is slow or gone, the outbox drops its *oldest* messages (counted in
  :attr:`RedisBus.dropped_remote` and logged once per burst), as a slow subscriber does:
  a session never waits for the bus.
- **Channels.** A topic ``live:7`` travels on the Redis channel ``<prefix>live:7``; each
  process listens to ``<prefix>*`` with one pattern subscription and ignores its own
  messages (each carries its origin's instance id), which it has delivered locally already.
- **Encoding.** JSON; NaN and infinities pass through (the WebSocket layer turns them into
  ``null``), datetimes as ISO 8601 strings.
- **Lost connection.** Both tasks reconnect with a capped backoff and log it; meanwhile the
  process's own sessions and viewers go on unaffected.

This module holds no session logic: the leases that decide which process runs a session live
in :mod:`cardiopace.runtime.cluster`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
from typing import Any

from cardiopace.runtime.bus import Bus, Message

__all__ = ["DEFAULT_PREFIX", "RedisBus"]

_log = logging.getLogger(__name__)

DEFAULT_PREFIX = "cardiopace:bus:"
"""Prefix of the bus's Redis channels."""

_BATCH = 500
_BACKOFF_MAX_S = 5.0


def _default(x: Any) -> Any:
    if hasattr(x, "isoformat"):
        return x.isoformat()
    if hasattr(x, "item"):  # numpy scalars
        return x.item()
    return str(x)


def encode(origin: str, topic: str, message: Message) -> str:
    """The wire form of ``message`` on ``topic`` from ``origin``."""
    return json.dumps({"o": origin, "t": topic, "m": message}, default=_default)


def decode(data: bytes | str) -> tuple[str, str, Message]:
    """``(origin, topic, message)`` of a wire message.

    Raises
    ------
    ValueError
        If ``data`` is not a bus message.
    """
    obj = json.loads(data)
    if (
        not isinstance(obj, dict)
        or not isinstance(obj.get("o"), str)
        or not isinstance(obj.get("t"), str)
        or not isinstance(obj.get("m"), dict)
    ):
        raise ValueError("not a cardiopace bus message")
    return obj["o"], obj["t"], obj["m"]


class RedisBus(Bus):
    """The live bus shared by every process connected to one Redis.

    Parameters
    ----------
    url : str
        ``redis://host:port/db``.
    instance_id : str
        This process's id (the cluster's), so that its own messages are not delivered twice.
    maxsize : int
        Default queue bound per local subscriber (messages).
    outbox : int
        Bound of the outgoing queue to Redis (messages).
    prefix : str
        Channel prefix (several services may share one Redis).
    """

    def __init__(
        self,
        url: str,
        instance_id: str,
        *,
        maxsize: int = 2000,
        outbox: int = 20000,
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        super().__init__(maxsize)
        if outbox < 1:
            raise ValueError(f"outbox must be >= 1, got {outbox}")
        self.url = url
        self.instance_id = instance_id
        self.prefix = prefix
        self._outbox: collections.deque[tuple[str, Message]] = collections.deque()
        self._outbox_max = outbox
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self.dropped_remote = 0
        self.received_remote = 0
        self.sent_remote = 0
        self._warned = False
        self._subscribed = asyncio.Event()

    # -- lifecycle ---------------------------------------------------------------------

    async def start(self, timeout: float = 10.0) -> None:
        """Connect and start the two background tasks; returns once this process listens.

        Raises
        ------
        ConnectionError
            If Redis does not answer within ``timeout`` seconds.
        """
        import redis.asyncio as aioredis

        probe = aioredis.Redis.from_url(self.url, socket_connect_timeout=timeout)
        try:
            async with asyncio.timeout(timeout):  # not wait_for: see session.wait_done
                await probe.ping()
        except Exception as exc:
            raise ConnectionError(f"cannot reach Redis at {self.url}: {exc}") from exc
        finally:
            await probe.aclose()
        self._tasks = [
            asyncio.ensure_future(self._listen()),
            asyncio.ensure_future(self._send()),
        ]
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                await self._subscribed.wait()
        if not self._subscribed.is_set():
            await self.close()
            raise ConnectionError(f"cannot subscribe to Redis at {self.url}")

    async def close(self) -> None:
        """Send what is queued (for up to 2 s), then stop the background tasks."""
        if self._tasks and self._outbox:
            self._wake.set()
            for _ in range(40):
                if not self._outbox:
                    break
                await asyncio.sleep(0.05)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []

    # -- publishing --------------------------------------------------------------------

    def publish(self, topic: str, message: Message) -> int:
        """Deliver ``message`` here at once and queue it for the other processes; returns
        the number of local subscribers."""
        n = super().publish(topic, message)
        if len(self._outbox) >= self._outbox_max:
            self._outbox.popleft()
            self.dropped_remote += 1
            if not self._warned:
                _log.warning(
                    "the Redis bus is not keeping up (outbox of %d full): dropping its oldest "
                    "messages",
                    self._outbox_max,
                )
                self._warned = True
        elif self._warned and len(self._outbox) < self._outbox_max // 2:
            self._warned = False
        self._outbox.append((topic, message))
        self._wake.set()
        return n

    async def _send(self) -> None:
        import redis.asyncio as aioredis

        backoff = 0.1
        while True:
            client = aioredis.Redis.from_url(self.url)
            try:
                while True:
                    await self._wake.wait()
                    self._wake.clear()
                    while self._outbox:
                        pipe = client.pipeline(transaction=False)
                        batch = [
                            self._outbox.popleft() for _ in range(min(_BATCH, len(self._outbox)))
                        ]
                        for topic, message in batch:
                            pipe.publish(
                                self.prefix + topic, encode(self.instance_id, topic, message)
                            )
                        try:
                            await pipe.execute()
                        except Exception:
                            # put the batch back in front (the outbox bound still holds)
                            self._outbox.extendleft(reversed(batch))
                            while len(self._outbox) > self._outbox_max:
                                self._outbox.popleft()
                                self.dropped_remote += 1
                            raise
                        self.sent_remote += len(batch)
                    backoff = 0.1
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                _log.warning("Redis bus publisher: %s; retrying in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, _BACKOFF_MAX_S)
                self._wake.set()
            finally:
                with contextlib.suppress(Exception):
                    await client.aclose()

    # -- receiving ---------------------------------------------------------------------

    async def _listen(self) -> None:
        import redis.asyncio as aioredis

        backoff = 0.1
        while True:
            client = aioredis.Redis.from_url(self.url)
            pubsub = client.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.psubscribe(self.prefix + "*")
                self._subscribed.set()
                backoff = 0.1
                while True:
                    item = await pubsub.get_message(timeout=1.0)
                    if item is None or item.get("type") != "pmessage":
                        continue
                    try:
                        origin, topic, message = decode(item["data"])
                    except ValueError:
                        _log.warning("Redis bus: ignoring a malformed message")
                        continue
                    if origin == self.instance_id:
                        continue
                    self.received_remote += 1
                    Bus.publish(self, topic, message)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                _log.warning("Redis bus listener: %s; reconnecting in %.1f s", exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, _BACKOFF_MAX_S)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()
                with contextlib.suppress(Exception):
                    await client.aclose()
