"""The runtime's bounded wait for a future (cardiopace.runtime.session.wait_done)."""

from __future__ import annotations

import asyncio
import sys

import pytest

from cardiopace.runtime.session import wait_done


async def _cancel_as_it_completes(waiting: object) -> asyncio.Task[object]:
    """Start ``waiting(fut)``, then complete ``fut`` and cancel the waiter in the same
    loop iteration: the race of a server shutdown with a controller that just answered."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[float] = loop.create_future()
    task = asyncio.ensure_future(waiting(fut))  # type: ignore[operator]
    await asyncio.sleep(0)  # the waiter is now waiting
    fut.set_result(1.0)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    return task


def test_a_cancel_as_the_future_completes_is_not_lost() -> None:
    async def waiting(fut: asyncio.Future[float]) -> bool:
        return await wait_done(fut, 5.0)

    task = asyncio.run(_cancel_as_it_completes(waiting))
    assert task.cancelled()


def test_the_pattern_it_replaces_loses_that_cancel_on_this_python() -> None:
    # reference: CPython gh-86296 (wait_for returns the result of a future that is done
    # when its own cancellation arrives); 3.12 rebuilt wait_for and keeps the cancel
    async def waiting(fut: asyncio.Future[float]) -> float:
        return await asyncio.wait_for(asyncio.shield(fut), timeout=5.0)

    task = asyncio.run(_cancel_as_it_completes(waiting))
    if sys.version_info < (3, 12):
        assert not task.cancelled() and task.result() == 1.0
    else:
        assert task.cancelled()


def test_a_timeout_leaves_the_future_running_and_says_so() -> None:
    async def main() -> tuple[bool, bool, bool]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[float] = loop.create_future()
        timed_out = not await wait_done(fut, 0.01)
        running = not fut.done()
        fut.set_result(2.0)
        return timed_out, running, await wait_done(fut, 0.01)

    assert asyncio.run(main()) == (True, True, True)


def test_a_failed_future_is_done_and_keeps_its_exception() -> None:
    async def main() -> asyncio.Future[float]:
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        fut.set_exception(ValueError("design failed"))
        assert await wait_done(fut, None)
        return fut

    fut = asyncio.run(main())
    with pytest.raises(ValueError, match="design failed"):
        fut.result()
