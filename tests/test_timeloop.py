"""The virtual-time loop: idle waits jump, real work holds the clock."""

from __future__ import annotations

import asyncio
import time

from drivers.clock import loop_time_of_ns, now_ns
from drivers.sim.timeloop import VirtualTimeLoop, hold_time, run


def test_sleeps_take_no_real_time() -> None:
    async def main() -> float:
        loop = asyncio.get_running_loop()
        await asyncio.gather(*(asyncio.sleep(s) for s in (5.0, 30.0, 3600.0)))
        return loop.time()

    t0 = time.monotonic()
    virtual = run(main())
    assert virtual >= 3600.0
    assert time.monotonic() - t0 < 1.0


def test_timers_fire_in_order_at_their_virtual_times() -> None:
    async def main() -> list[tuple[str, float]]:
        loop = asyncio.get_running_loop()
        seen: list[tuple[str, float]] = []

        async def at(name: str, delay: float) -> None:
            await asyncio.sleep(delay)
            seen.append((name, loop.time()))

        await asyncio.gather(at("b", 2.0), at("a", 1.0), at("c", 2.5))
        return seen

    seen = run(main())
    assert [n for n, _ in seen] == ["a", "b", "c"]
    assert [round(t, 6) for _, t in seen] == [1.0, 2.0, 2.5]


def test_thread_work_holds_virtual_time() -> None:
    async def main() -> bool:
        loop = asyncio.get_running_loop()
        # the thread needs 50 ms of real time; a 0.5 s virtual timeout must not expire first
        await asyncio.wait_for(loop.run_in_executor(None, time.sleep, 0.05), timeout=0.5)
        return True

    assert run(main())


def test_hold_time_on_a_concurrent_future() -> None:
    import concurrent.futures

    async def main() -> tuple[int, float]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            fut = pool.submit(lambda: (time.sleep(0.03), 7)[1])
            # while held, virtual time advances with real time, so this timeout cannot jump
            value = await asyncio.wait_for(hold_time(fut), timeout=5.0)
        return value, loop.time() - t0

    value, elapsed = run(main())
    assert value == 7
    # virtual time moves by the real time the loop waits in select while the work is held, not
    # by the 5 s timeout; the loop's own work before it waits (ms on a loaded host) is not counted
    assert 0.01 <= elapsed < 1.0


def test_wall_clock_stamps_follow_virtual_time() -> None:
    async def main() -> tuple[int, int, float]:
        a = now_ns()
        await asyncio.sleep(10.0)
        b = now_ns()
        return a, b, loop_time_of_ns(b)

    a, b, t = run(main(), start_wall_ns=1_700_000_000_000_000_000)
    assert b - a == 10_000_000_000
    assert a == 1_700_000_000_000_000_000
    assert abs(t - 10.0) < 1e-6


def test_realtime_mode_paces_like_a_normal_loop() -> None:
    async def main() -> None:
        await asyncio.sleep(0.05)

    t0 = time.monotonic()
    run(main(), virtual=False)
    assert time.monotonic() - t0 >= 0.05
    loop = VirtualTimeLoop(realtime=True)
    try:
        assert abs(loop.time() - time.monotonic()) < 1.0
    finally:
        loop.close()
