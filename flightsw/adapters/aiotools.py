"""Cancellation-safe asyncio helpers for the adapters and the service.

Why not ``asyncio.wait_for``: on Python 3.11 it swallows a cancellation that
arrives while the awaited operation has just completed (it returns the result
instead of raising ``CancelledError``, CPython gh-86296, fixed in 3.12).  A loop
such as ``while True: await wait_for(queue.get(), 1.0)`` fed at 100 Hz then
survives ``task.cancel()`` and whoever awaits the task waits forever.
``asyncio.timeout`` (3.11+) counts cancellations and does not have that flaw;
:func:`cancel_and_wait` additionally re-cancels and gives up after a bound, so
a shutdown ends in bounded time whatever a task does.
"""
from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any, Awaitable, Callable, Iterable, TypeVar

log = logging.getLogger("flightsw.aio")

T = TypeVar("T")
_MISSING: Any = object()


async def with_timeout(aw: Awaitable[T], timeout_s: float | None, default: Any = _MISSING) -> T:
    """``await aw`` within ``timeout_s`` [s] (None: no bound); on timeout return ``default`` or raise TimeoutError.

    Unlike 3.11's ``wait_for`` a cancellation of the caller always propagates.
    """
    if timeout_s is None:
        return await aw
    try:
        async with asyncio.timeout(timeout_s):
            return await aw
    except TimeoutError:
        if default is _MISSING:
            raise
        return default


async def cancel_and_wait(tasks: Iterable[asyncio.Future], timeout_s: float, what: str = "tasks",
                          round_s: float = 0.5) -> list[asyncio.Future]:
    """Cancel ``tasks`` and wait at most ``timeout_s`` [s] for them to end; returns those still running.

    Each round re-cancels what is left, so a task that absorbed one cancellation
    (a library catching ``CancelledError``, 3.11's ``wait_for``) still ends; one
    that never ends is logged and left behind instead of blocking the caller.
    """
    pending = {t for t in tasks if not t.done()}
    loop = asyncio.get_running_loop()
    deadline = loop.time() + max(timeout_s, 0.0)
    while pending:
        for t in pending:
            t.cancel()
        left = deadline - loop.time()
        if left <= 0:
            break
        _done, pending = await asyncio.wait(pending, timeout=min(round_s, left))
    if pending:
        log.error("%d %s did not end within %.1f s of cancellation: %s", len(pending), what, timeout_s,
                  ", ".join(sorted(getattr(t, "get_name", lambda: repr(t))() for t in pending)))
    return list(pending)


async def run_in_daemon_thread(fn: Callable[..., T], *args: Any, timeout_s: float, name: str = "flightsw-call") -> T:
    """Run a blocking ``fn(*args)`` on a fresh daemon thread, waiting at most ``timeout_s`` [s].

    For calls that might block for ever (a library's destroy, a thread join):
    the event loop never blocks, and a stuck thread does not hold up
    interpreter exit.  Raises TimeoutError when ``fn`` has not returned in time
    (it goes on in its thread).
    """
    loop = asyncio.get_running_loop()
    fut: asyncio.Future = loop.create_future()

    def deliver(ok: bool, value: Any) -> None:
        if not fut.done():
            (fut.set_result if ok else fut.set_exception)(value)

    def body() -> None:
        try:
            r, ok = fn(*args), True
        except BaseException as exc:  # delivered to the awaiting side
            r, ok = exc, False
        try:
            loop.call_soon_threadsafe(deliver, ok, r)
        except RuntimeError:  # the loop closed meanwhile: nobody is waiting
            pass

    threading.Thread(target=body, name=name, daemon=True).start()
    try:
        async with asyncio.timeout(timeout_s):
            return await asyncio.shield(fut)
    except BaseException:  # timeout or cancelled: fetch the late outcome so asyncio does not complain
        fut.add_done_callback(lambda f: f.cancelled() or f.exception())
        raise
