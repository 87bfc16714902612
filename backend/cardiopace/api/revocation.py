"""Closing the sockets of a replaced token: share tokens (cue screen), device tokens, and
clinicians' access tokens once signed out (the live view).

A WebSocket checks its token once, at the handshake. When a clinician rotates a session's
share token or a device's ingest token (or deletes the device), the sockets opened with the
old one must stop too, or a leaked link keeps working for as long as its socket stays open.

How: the route that replaces a token announces the *old* token's hash on the live bus
(:func:`announce_revoked`), on a topic of the session or the device. Every socket opened
with a token watches its topic through a :class:`TokenWatch`, and closes with 4401 once
its own hash is announced. The bus carries the message to every server process (Redis,
with several), and a socket opened with the new token is left alone: the announcement
names the old hash, not "whatever is open". Per message a socket only looks at its
watch's queue (:attr:`TokenWatch.revoked`: no database, no network), and in one process the
announcement is queued before the rotating request returns, so the old socket's next
message is refused even if its close has not gone out yet.

The Redis bus may drop a message when Redis is slow or down (it never blocks a session);
so a watch also re-reads its token's hash from the database every :data:`RECHECK_S`
seconds, and a socket whose announcement was lost is closed then.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any

from cardiopace.api.publish import publish_from_route
from cardiopace.runtime.bus import Bus, Subscription

__all__ = [
    "RECHECK_S",
    "TokenWatch",
    "access_token_topic",
    "announce_revoked",
    "device_token_topic",
    "share_token_topic",
]

RECHECK_S = 30.0
"""How often, in s, an open socket's token hash is re-read from the database."""

_REVOKED = "token-revoked"
_QUEUE = 16  # announcements are rare: a few per rotation at most

StillValid = Callable[[], Awaitable[bool]]


def access_token_topic(clinician_id: int) -> str:
    """The bus topic announcing a signed-out access token of clinician ``clinician_id``."""
    return f"token:access:{clinician_id}"


def share_token_topic(session_id: int) -> str:
    """The bus topic announcing a replaced share token of session ``session_id``."""
    return f"token:share:{session_id}"


def device_token_topic(device_id: int) -> str:
    """The bus topic announcing a replaced ingest token of device ``device_id``."""
    return f"token:device:{device_id}"


def announce_revoked(bus: Bus | None, topic: str, old_hash: str | None) -> None:
    """Tell every socket opened with the token of hash ``old_hash`` to close.

    Call it after the commit that replaced the hash. It works on the event loop (an
    ``async`` route) and in the worker thread of a plain ``def`` route alike: the bus is not
    thread-safe, so from a worker thread the publication is handed to the loop.

    Parameters
    ----------
    bus : Bus or None
        ``app.state.manager.bus``; None (an app without the session runtime) does nothing.
    topic : str
        :func:`share_token_topic` or :func:`device_token_topic`.
    old_hash : str or None
        sha256 hex of the replaced token; None (there was none) does nothing.
    """
    if old_hash is None:
        return
    publish_from_route(bus, topic, {"type": _REVOKED, "token_hash": old_hash})


class TokenWatch:
    """Whether the token an open socket was authorised with has been replaced.

    Parameters
    ----------
    bus : Bus
        Where :func:`announce_revoked` publishes.
    topic : str
        The session's or device's topic.
    token_hash : str
        sha256 hex of the socket's token.
    still_valid : callable, optional
        ``await still_valid()`` answers whether the database still holds ``token_hash``;
        called every ``recheck_s`` (see the module docstring).
    recheck_s : float, s
        Period of that check, > 0 (default :data:`RECHECK_S`).
    """

    def __init__(
        self,
        bus: Bus,
        topic: str,
        token_hash: str,
        *,
        still_valid: StillValid | None = None,
        recheck_s: float = RECHECK_S,
    ) -> None:
        if not recheck_s > 0:
            raise ValueError(f"recheck_s must be > 0 s, got {recheck_s!r}")
        self.token_hash = token_hash
        self._sub: Subscription = bus.subscribe(topic, maxsize=_QUEUE)
        self._still_valid = still_valid
        self._recheck_s = recheck_s
        self._event = asyncio.Event()

    def _take(self, message: dict[str, Any]) -> None:
        if message.get("type") == _REVOKED and message.get("token_hash") == self.token_hash:
            self._event.set()

    @property
    def revoked(self) -> bool:
        """True once this socket's token was announced replaced (never waits)."""
        while not self._event.is_set() and not self._sub.queue.empty():
            self._take(self._sub.queue.get_nowait())
        return self._event.is_set()

    async def wait(self) -> None:
        """Return once the token is replaced: announced, or found gone from the database."""
        while not self.revoked:
            get = asyncio.ensure_future(self._sub.get())
            flag = asyncio.ensure_future(self._event.wait())
            try:
                done, _ = await asyncio.wait(
                    {get, flag}, timeout=self._recheck_s, return_when=asyncio.FIRST_COMPLETED
                )
            finally:
                for task in (get, flag):
                    task.cancel()
            if get in done and not get.cancelled():
                self._take(get.result())
            elif not done and self._still_valid is not None and not await self._still_valid():
                self._event.set()

    def close(self) -> None:
        """Stop watching (unsubscribe). Safe to call more than once."""
        with contextlib.suppress(Exception):
            self._sub.close()
