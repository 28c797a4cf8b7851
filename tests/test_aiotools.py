"""Cancellation-safe helpers: a cancel that coincides with a ready result must still end the task."""
from __future__ import annotations

import asyncio
import threading
import time

import pytest

from flightsw.adapters.aiotools import cancel_and_wait, run_in_daemon_thread, with_timeout


async def _cancel_as_item_arrives(get_one) -> int:
    """Start a consumer loop, make an item ready and cancel in the same loop turn; count survivors."""
    survivors = 0
    for _ in range(50):
        q: asyncio.Queue = asyncio.Queue()

        async def consumer():
            while True:
                await get_one(q)

        t = asyncio.create_task(consumer())
        await asyncio.sleep(0)
        q.put_nowait(1)          # an item arrives ...
        await asyncio.sleep(0)   # ... the inner get completes in this turn
        t.cancel()               # ... and the cancel comes before the consumer resumed
        done, _ = await asyncio.wait([t], timeout=0.2)
        if not done:
            survivors += 1
            await cancel_and_wait([t], 1.0)
    return survivors


def test_with_timeout_never_swallows_a_cancellation():
    assert asyncio.run(_cancel_as_item_arrives(lambda q: with_timeout(q.get(), 1.0, default=None))) == 0


def test_with_timeout_times_out_and_returns_in_time():
    async def body():
        q: asyncio.Queue = asyncio.Queue()
        t0 = time.monotonic()
        r = await with_timeout(q.get(), 0.05, default="none")
        with pytest.raises(TimeoutError):
            await with_timeout(q.get(), 0.05)
        q.put_nowait(7)
        return r, await with_timeout(q.get(), 1.0), time.monotonic() - t0
    r, v, took = asyncio.run(body())
    assert r == "none" and v == 7 and took < 1.0


def test_cancel_and_wait_recancels_and_is_bounded():
    async def body():
        async def absorbs_once():      # swallows the first cancellation, like 3.11's wait_for can
            try:
                await asyncio.sleep(10)
            except asyncio.CancelledError:
                pass
            await asyncio.sleep(10)

        release = asyncio.Event()

        async def never_ends():        # ignores every cancellation (until the test releases it)
            while not release.is_set():
                try:
                    await release.wait()
                except asyncio.CancelledError:
                    continue

        a = asyncio.create_task(absorbs_once(), name="absorbs-once")
        b = asyncio.create_task(never_ends(), name="never-ends")
        await asyncio.sleep(0)
        t0 = time.monotonic()
        left = await cancel_and_wait([a, b], 0.6, round_s=0.1)
        took = time.monotonic() - t0
        names = [t.get_name() for t in left]
        release.set()
        await b
        return a.cancelled(), names, took

    a_cancelled, names, took = asyncio.run(asyncio.wait_for(body(), 10))
    assert a_cancelled and names == ["never-ends"] and took < 2.0


def test_run_in_daemon_thread_bounded():
    ev = threading.Event()

    async def body():
        assert await run_in_daemon_thread(lambda x: x + 1, 1, timeout_s=2.0) == 2
        with pytest.raises(ZeroDivisionError):
            await run_in_daemon_thread(lambda: 1 / 0, timeout_s=2.0)
        t0 = time.monotonic()
        with pytest.raises(TimeoutError):
            await run_in_daemon_thread(ev.wait, 30.0, timeout_s=0.1)   # a call that blocks on
        return time.monotonic() - t0

    try:
        assert asyncio.run(body()) < 2.0
    finally:
        ev.set()
