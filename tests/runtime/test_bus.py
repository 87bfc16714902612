"""The in-process bus's bounded subscriber queues (a client that never reads must
not grow the server's memory, and what it misses is dropped with a logged reason)."""

from __future__ import annotations

import asyncio
import logging

import pytest

from cardiopace.runtime.bus import Bus, Subscription, live_topic


def _drain(sub: Subscription) -> list[int]:
    out = []
    while not sub.queue.empty():
        out.append(sub.queue.get_nowait()["n"])
    return out


def test_a_full_queue_drops_its_oldest_messages_and_says_so_once_per_burst(
    caplog: pytest.LogCaptureFixture,
) -> None:
    async def main() -> None:
        bus = Bus(maxsize=2000)
        slow = bus.subscribe(live_topic(1), maxsize=3)
        other = bus.subscribe(live_topic(1), maxsize=100)
        with caplog.at_level(logging.WARNING, logger="cardiopace.runtime.bus"):
            for n in range(10):
                assert bus.publish(live_topic(1), {"n": n}) == 2
            # bounded: the newest three are kept, seven dropped, one warning with the topic
            assert slow.queue.qsize() == 3 and slow.dropped == 7
            warnings = [r.getMessage() for r in caplog.records]
            assert warnings == [
                "subscriber of live:1 is not keeping up: dropping its oldest messages"
            ]
            assert _drain(slow) == [7, 8, 9]
            # the other subscriber lost nothing
            assert _drain(other) == list(range(10))
            # the subscriber caught up: a new burst of overflow is logged again
            for n in range(10, 20):
                bus.publish(live_topic(1), {"n": n})
            assert len(caplog.records) == 2 and slow.dropped == 7 + 7
            assert _drain(slow) == [17, 18, 19]

    asyncio.run(main())


def test_publishing_never_blocks_and_memory_stays_bounded() -> None:
    async def main() -> None:
        bus = Bus()
        stalled = bus.subscribe(live_topic(2), maxsize=50)
        for n in range(100_000):  # a subscriber that never reads
            bus.publish(live_topic(2), {"n": n})
        assert stalled.queue.qsize() == 50 and stalled.dropped == 100_000 - 50
        assert _drain(stalled)[-1] == 99_999
        stalled.close()
        assert bus.subscribers(live_topic(2)) == 0
        assert bus.publish(live_topic(2), {"n": 0}) == 0

    asyncio.run(main())
