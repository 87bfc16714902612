"""Publishing on the live bus from a route, async or not.

The bus is not thread-safe: it belongs to the event loop. A plain ``def`` route runs in a
worker thread of the server's pool, so from there the publication is handed to the loop
(``anyio.from_thread.run_sync``, which waits until it is done).
"""

from __future__ import annotations

import asyncio

import anyio.from_thread

from cardiopace.runtime.bus import Bus, Message

__all__ = ["publish_from_route"]


def publish_from_route(bus: Bus | None, topic: str, message: Message) -> None:
    """Publish ``message`` on ``topic``, on the event loop or from a sync route's worker
    thread alike. ``bus`` None (an app without the session runtime) does nothing."""
    if bus is None:
        return
    try:
        asyncio.get_running_loop()
    except RuntimeError:  # a sync route's worker thread
        anyio.from_thread.run_sync(bus.publish, topic, message)
    else:
        bus.publish(topic, message)
