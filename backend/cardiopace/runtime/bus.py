"""The live bus: in-process publish/subscribe with bounded queues.

Each subscriber has its own queue of at most ``maxsize`` messages. A subscriber that does
not keep up loses its *oldest* messages (a live view wants the newest), and the loss is
counted on the subscription and logged once per burst, so one slow browser neither grows
the server's memory nor slows the session or the other viewers. Publishing never blocks.

Topics are strings; the runtime uses ``live:<session id>`` (every sample and tick, for
clinicians) and ``cues:<session id>`` (what the subject screen shows).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import defaultdict
from typing import Any

__all__ = ["Bus", "Subscription", "cues_topic", "live_topic", "marker_message"]

_log = logging.getLogger(__name__)

Message = dict[str, Any]


def live_topic(session_id: int) -> str:
    """The clinician topic of a session."""
    return f"live:{session_id}"


def cues_topic(session_id: int) -> str:
    """The subject-cue topic of a session."""
    return f"cues:{session_id}"


def marker_message(marker_id: int, t: float, note: str, author: str) -> Message:
    """The live-topic message of a marker just stored (a clinician's, or the runtime's
    ``system`` one on a resume): an open session page adds it to its timeline."""
    return {"type": "marker", "id": marker_id, "t": t, "note": note, "author": author}


class Subscription:
    """One subscriber's bounded queue; use as an async iterator or call :meth:`get`."""

    def __init__(self, bus: Bus, topic: str, maxsize: int) -> None:
        self.bus = bus
        self.topic = topic
        self.queue: asyncio.Queue[Message] = asyncio.Queue(maxsize=maxsize)
        self.dropped = 0
        self._warned = False

    def offer(self, message: Message) -> None:
        """Queue ``message``, dropping the oldest one if full (never blocks)."""
        if self.queue.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
            self.dropped += 1
            if not self._warned:
                _log.warning(
                    "subscriber of %s is not keeping up: dropping its oldest messages",
                    self.topic,
                )
                self._warned = True
        else:
            self._warned = False
        self.queue.put_nowait(message)

    async def get(self) -> Message:
        """The next message."""
        return await self.queue.get()

    def close(self) -> None:
        """Unsubscribe."""
        self.bus.unsubscribe(self)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Message:
        return await self.get()


class Bus:
    """In-process publish/subscribe.

    Parameters
    ----------
    maxsize : int
        Default queue bound per subscriber (messages).
    """

    def __init__(self, maxsize: int = 2000) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._subs: defaultdict[str, set[Subscription]] = defaultdict(set)

    def subscribe(self, topic: str, maxsize: int | None = None) -> Subscription:
        """A new subscription to ``topic``."""
        sub = Subscription(self, topic, maxsize or self.maxsize)
        self._subs[topic].add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        """Remove ``sub`` (no error if already gone)."""
        subs = self._subs.get(sub.topic)
        if subs is not None:
            subs.discard(sub)
            if not subs:
                del self._subs[sub.topic]

    def publish(self, topic: str, message: Message) -> int:
        """Offer ``message`` to every subscriber of ``topic``; returns how many."""
        subs = self._subs.get(topic)
        if not subs:
            return 0
        for sub in tuple(subs):
            sub.offer(message)
        return len(subs)

    def subscribers(self, topic: str) -> int:
        """How many subscribe to ``topic``."""
        return len(self._subs.get(topic, ()))
