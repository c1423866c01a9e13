"""Time as devices see it.

All drivers take time from the running asyncio loop (``loop.time()``), so the same code runs
on real time and on the simulation's virtual time (:mod:`drivers.sim.timeloop`). Wall-clock
nanosecond stamps are derived from the loop clock against an epoch taken once per loop, so a
simulated run produces plausible UTC stamps that advance with simulated time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
import weakref
from typing import Any, Protocol, TypeVar

T = TypeVar("T")

_epochs: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, tuple[float, int]]" = (
    weakref.WeakKeyDictionary()
)


def monotonic() -> float:
    """Seconds on the running loop's clock (virtual on the simulated loop)."""
    return asyncio.get_running_loop().time()


def now_ns(loop: asyncio.AbstractEventLoop | None = None) -> int:
    """UTC nanoseconds, advancing with the loop's clock."""
    loop = loop or asyncio.get_running_loop()
    epoch = _epochs.get(loop)
    if epoch is None:
        start = getattr(loop, "wall_epoch_ns", None) or time.time_ns()
        epoch = (loop.time(), int(start))
        _epochs[loop] = epoch
    t0, wall0 = epoch
    return wall0 + int(round((loop.time() - t0) * 1e9))


class HoldsTime(Protocol):
    """A loop that keeps its own clock (the simulator's virtual time) and must not let it run
    past real work it is waiting for: it is told of that work with ``track``."""

    def track(self, fut: Any) -> asyncio.Future[Any]: ...


def hold(fut: concurrent.futures.Future[T] | asyncio.Future[T]) -> asyncio.Future[T]:
    """Await work running off the loop (a thread or process future). The clock is the running
    loop, which whoever runs the code chose (asyncio's own on hardware, the simulator's
    virtual-time loop on a simulated station): a loop that keeps its own time
    (:class:`HoldsTime`) holds it while the work runs; on any other this only wraps the future."""
    loop = asyncio.get_running_loop()
    track = getattr(loop, "track", None)
    if track is not None:
        return track(fut)
    return asyncio.wrap_future(fut) if isinstance(fut, concurrent.futures.Future) else fut


def time_is_simulated(loop: asyncio.AbstractEventLoop | None = None) -> bool:
    """Does the loop keep simulated time (the simulator's virtual clock, not paced like real
    time)? Loops say so with a true ``simulates_time`` attribute; off any loop: False."""
    try:
        loop = loop or asyncio.get_running_loop()
    except RuntimeError:
        return False
    return bool(getattr(loop, "simulates_time", False))


def loop_time_of_ns(stamp_ns: int, loop: asyncio.AbstractEventLoop | None = None) -> float:
    """Inverse of :func:`now_ns`: the loop time of a wall-clock stamp."""
    loop = loop or asyncio.get_running_loop()
    now_ns(loop)
    t0, wall0 = _epochs[loop]
    return t0 + (stamp_ns - wall0) / 1e9
