"""``wait_for`` that never loses a cancellation.

On Python 3.11, :func:`asyncio.wait_for` swallows a ``Task.cancel()`` that arrives while the
awaited future has already completed but the waiting task has not yet resumed: it returns the
result instead of raising ``CancelledError`` (CPython gh-86296, fixed in 3.12 by rewriting it
over :func:`asyncio.timeout`). A reader that loops ``await wait_for(queue.get(), t)`` over a
queue with lines waiting in it hits that window almost every time, so a cancelled line reader
kept reading: that was the Ctrl-C that left a station scanning. This
version awaits in the calling task under :func:`asyncio.timeout`, so a cancellation always
raises.
"""

from __future__ import annotations

import asyncio
from typing import Awaitable, TypeVar

T = TypeVar("T")


async def wait_for(aw: Awaitable[T], timeout: float | None) -> T:
    """Await ``aw``; ``TimeoutError`` after ``timeout`` seconds (loop time); cancellable always."""
    if timeout is None:
        return await aw
    async with asyncio.timeout(timeout):
        return await aw


__all__ = ["wait_for"]
