"""The Redis bus and the cluster's leases and commands, against a real Redis server."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import pytest

from cardiopace.bench.servers import RedisServer
from cardiopace.runtime.cluster import Cluster, RemoteCallError
from cardiopace.runtime.redis_bus import RedisBus, decode, encode
from tests.support.waiting import until


def _run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_wire_form_round_trips_and_refuses_foreign_messages() -> None:
    origin, topic, msg = decode(encode("p1", "live:3", {"x": float("nan"), "n": [1, 2]}))
    assert (origin, topic) == ("p1", "live:3")
    assert math.isnan(msg["x"]) and msg["n"] == [1, 2]
    for bad in ('{"o": 1, "t": "x", "m": {}}', "[1]", '{"o": "a", "t": "b", "m": 3}'):
        with pytest.raises(ValueError):
            decode(bad)


def test_messages_reach_the_other_process_once_and_this_one_at_once(redis: RedisServer) -> None:
    async def main() -> None:
        a = RedisBus(redis.url, "proc-a")
        b = RedisBus(redis.url, "proc-b")
        await a.start()
        await b.start()
        try:
            sub_a = a.subscribe("live:1")
            sub_b = b.subscribe("live:1")
            other = b.subscribe("live:2")
            for i in range(50):
                assert a.publish("live:1", {"type": "tick", "i": i}) == 1
            # local delivery is immediate, before any network round trip
            assert sub_a.queue.qsize() == 50
            await until(
                lambda: sub_b.queue.qsize() == 50, 10.0, "the 50 messages in the other process"
            )
            got = [sub_b.queue.get_nowait()["i"] for _ in range(50)]
            assert got == list(range(50))  # in order
            await asyncio.sleep(0.3)
            assert sub_a.queue.qsize() == 50  # its own messages are not delivered twice
            assert other.queue.empty()  # topics are kept apart
            assert b.received_remote == 50 and a.sent_remote == 50
        finally:
            await a.close()
            await b.close()

    _run(main())


def test_a_bus_that_cannot_send_drops_its_oldest_and_still_delivers_locally() -> None:
    async def main() -> None:
        bus = RedisBus("redis://127.0.0.1:1/0", "lonely", outbox=10)
        sub = bus.subscribe("live:1", maxsize=100)
        for i in range(25):
            bus.publish("live:1", {"i": i})
        assert sub.queue.qsize() == 25
        assert bus.dropped_remote == 15
        assert [m["i"] for _, m in bus._outbox] == list(range(15, 25))
        with pytest.raises(ConnectionError):
            await bus.start(timeout=1.0)

    _run(main())


def test_leases_are_exclusive_renewed_only_by_their_owner_and_expire(redis: RedisServer) -> None:
    async def main() -> None:
        a = Cluster(redis.url, "a", ttl_s=1.0, prefix="t1:")
        b = Cluster(redis.url, "b", ttl_s=1.0, prefix="t1:")
        await a.start()
        await b.start()
        try:
            assert await a.acquire(7)
            assert await a.acquire(7)  # already ours
            assert not await b.acquire(7)
            assert await b.renew([7]) == {7}  # b does not hold it
            await b.release(7)  # no effect on a's lease
            assert await a.owner(7) == "a"
            fence = a.fence(7)
            assert fence is not None and fence.is_valid() and b.fence(7) is None
            for _ in range(4):  # renewed (by a's thread and by hand), it outlives its ttl
                await asyncio.sleep(0.4)
                assert await a.renew([7]) == set()
                assert await b.owner(7) == "a" and fence.is_valid()
            assert await b.owners([7, 8]) == {7: "a", 8: None}
            t_dead = time.monotonic()
            await a.close()  # a dies without releasing: no more renewals
            await until(lambda: not fence.is_valid(), 5.0, "the dead owner's fence to lapse")
            while await b.owner(7) is not None:  # free again, ttl after the last renewal
                assert time.monotonic() - t_dead < 5.0, "the lease did not expire"
                await asyncio.sleep(0.05)
            assert time.monotonic() - t_dead > 0.5  # not before the ttl (less a period)
            assert await b.acquire(7)
            assert await b.renew([7]) == set()
            await b.release(7)
            assert await b.owner(7) is None
            assert b.fence(7) is None
        finally:
            await a.close()
            await b.close()

    _run(main())


def test_commands_reach_the_owner_and_carry_its_errors(redis: RedisServer) -> None:
    calls: list[tuple[int, str, dict[str, Any]]] = []

    async def handler(sid: int, op: str, args: dict[str, Any]) -> Any:
        calls.append((sid, op, args))
        if op == "boom":
            from cardiopace.runtime.manager import SessionError

            raise SessionError("conflict", "no can do")
        return {"done": op}

    async def main() -> None:
        owner = Cluster(redis.url, "owner", ttl_s=5.0, prefix="t2:")
        caller = Cluster(redis.url, "caller", ttl_s=5.0, prefix="t2:")
        await owner.start()
        await caller.start()
        owner.serve(handler)
        try:
            with pytest.raises(RemoteCallError) as err:
                await caller.call(3, "stop", {"who": "x"}, timeout=1.0)
            assert err.value.code == "unavailable"  # nobody holds session 3
            assert await owner.acquire(3)
            assert await caller.call(3, "stop", {"who": "x"}) == {"done": "stop"}
            with pytest.raises(RemoteCallError) as err:
                await caller.call(3, "boom")
            assert err.value.code == "conflict" and "no can do" in str(err.value)
            assert calls == [(3, "stop", {"who": "x"}), (3, "boom", {})]
            await owner.put_views({3: {"state": "running", "now": 12.0}})
            view = await asyncio.to_thread(caller.get_view, 3)
            assert view is not None and view["state"] == "running" and view["now"] == 12.0
            assert "written" in view
            # a process without the lease cannot delete the owner's view; the owner can
            await caller.release(3)
            assert await asyncio.to_thread(caller.get_view, 3) is not None
            assert await caller.owner(3) == "owner"
            await owner.release(3)
            assert await asyncio.to_thread(caller.get_view, 3) is None
            assert await caller.owner(3) is None
        finally:
            await owner.close()
            await caller.close()

    _run(main())
