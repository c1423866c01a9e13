"""An asyncio event loop on virtual time, so the simulated station runs much faster than real time.

The loop's clock (``loop.time()``) only advances when the loop would otherwise sleep: instead of
blocking until the next timer, it polls for ready I/O and, if there is none, jumps straight to
that timer. Real work the loop waits for (thread-pool jobs started with ``run_in_executor``, or
futures passed to :meth:`VirtualTimeLoop.track`) holds the jump: while any is outstanding the loop
blocks for real and advances its clock by the real time elapsed, so a thread that takes 5 ms
never sees a 2 s timeout expire under it.

In-loop I/O (a pseudo-terminal read with ``add_reader``, sockets) works, because the poll sees
bytes that are already waiting. Bytes just written are not always waiting yet: a pty hands them
to the other side through a kernel work queue, microseconds later. A writer whose peer lives on
the same loop therefore calls :func:`expect_io` after writing; until the next I/O event on
another fd (or a bounded real wait, generous because a loaded machine can delay the kernel's
work queue by milliseconds) the loop then waits for real before jumping over an idle gap. The
wait ends as soon as the bytes arrive, so it costs microseconds, not the bound, and it does not
advance virtual time (kernel delivery delay is not part of the simulation).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import selectors
import time
from typing import Any, Callable, Coroutine, TypeVar

T = TypeVar("T")


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """Selector event loop whose clock jumps over idle waits (see module docstring)."""

    _selector: selectors.BaseSelector  # asyncio's selector loop sets it (not declared in its stubs)

    def __init__(self, start_wall_ns: int | None = None, realtime: bool = False) -> None:
        super().__init__()
        self._virtual_s = 0.0
        self._outstanding = 0
        self._io_grace_until = 0.0  # real monotonic time until which in-flight bytes are awaited
        self._io_grace_writer: int | None = None  # events on the writer's own fd do not end it
        self.realtime = realtime
        self.simulates_time = not realtime  # drivers.clock.time_is_simulated
        self.wall_epoch_ns = start_wall_ns if start_wall_ns is not None else time.time_ns()
        real_select = self._selector.select

        def select(timeout: float | None = None):
            if self.realtime or self._outstanding > 0 or timeout is None or timeout <= 0:
                t0 = time.monotonic()
                events = real_select(timeout)
                if timeout is not None and timeout > 0:
                    self._virtual_s += time.monotonic() - t0
                return events
            events = real_select(0)
            if events:
                self._end_grace(events)
                return events
            grace = self._io_grace_until - time.monotonic()
            if grace > 0:
                # the kernel's delivery delay is not simulated time: the simulated devices model
                # their own line timing, so waiting for in-flight bytes leaves the clock alone
                events = real_select(grace)
                if events:
                    self._end_grace(events)
                    return events
                self._io_grace_until = 0.0
            self._virtual_s += timeout
            return []

        self._selector.select = select  # type: ignore[method-assign]

    def time(self) -> float:
        if self.realtime:
            return time.monotonic()
        return self._virtual_s

    # ---------------------------------------------------------------- real work that holds time
    def track(self, fut: "asyncio.Future[T] | concurrent.futures.Future[T]") -> "asyncio.Future[T]":
        """Hold virtual time while ``fut`` (real work outside the loop) is outstanding."""
        afut = (
            asyncio.wrap_future(fut, loop=self)
            if isinstance(fut, concurrent.futures.Future)
            else fut
        )
        self._outstanding += 1

        def _done(_: Any) -> None:
            self._outstanding -= 1

        afut.add_done_callback(_done)
        return afut

    def expect_io(self, real_s: float = 0.25, writer_fd: int | None = None) -> None:
        """Bytes were just written (on ``writer_fd``) to a peer on this loop: wait up to
        ``real_s`` real seconds for an event on another fd before letting virtual time jump
        (see module docstring)."""
        now = time.monotonic()
        if self._io_grace_until > now and self._io_grace_writer != writer_fd:
            writer_fd = None  # two writers in flight: any event ends the wait
        self._io_grace_until = max(self._io_grace_until, now + real_s)
        self._io_grace_writer = writer_fd

    def _end_grace(self, events) -> None:
        if self._io_grace_until and any(key.fd != self._io_grace_writer for key, _ in events):
            self._io_grace_until = 0.0

    def run_in_executor(self, executor, func, *args):  # type: ignore[override]
        return self.track(super().run_in_executor(executor, func, *args))


def hold_time(fut: "concurrent.futures.Future[T] | asyncio.Future[T]") -> "asyncio.Future[T]":
    """Await real work without virtual time jumping past it; a no-op wrapper on a normal loop."""
    loop = asyncio.get_running_loop()
    if isinstance(loop, VirtualTimeLoop):
        return loop.track(fut)
    return asyncio.wrap_future(fut) if isinstance(fut, concurrent.futures.Future) else fut


def expect_io(real_s: float = 0.25, writer_fd: int | None = None) -> None:
    """Call after writing bytes that an in-loop peer will read; a no-op off the virtual loop."""
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        return
    if isinstance(loop, VirtualTimeLoop) and not loop.realtime:
        loop.expect_io(real_s, writer_fd)


def run(
    main: Coroutine[Any, Any, T], *, virtual: bool = True, start_wall_ns: int | None = None
) -> T:
    """Run ``main`` on a :class:`VirtualTimeLoop` (``virtual=False``: paced like real time)."""
    with asyncio.Runner(
        loop_factory=lambda: VirtualTimeLoop(start_wall_ns, realtime=not virtual)
    ) as runner:
        return runner.run(main)


def loop_factory(virtual: bool) -> Callable[[], asyncio.AbstractEventLoop]:
    return (lambda: VirtualTimeLoop()) if virtual else asyncio.new_event_loop


async def sleep_until(when: float) -> None:
    loop = asyncio.get_running_loop()
    await asyncio.sleep(max(0.0, when - loop.time()))


__all__ = ["VirtualTimeLoop", "hold_time", "expect_io", "run", "loop_factory", "sleep_until"]
