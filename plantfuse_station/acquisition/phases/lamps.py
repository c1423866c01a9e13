"""Lamps on and warm-up, with a move made meanwhile (the stage to its start, the holder to its
first angle), so the warm-up costs no extra time."""

from __future__ import annotations

import asyncio
from typing import Awaitable, Callable

from plantfuse_station.acquisition.capture_context import CaptureContext


async def warm_up(
    ctx: CaptureContext, move_planned_s: float, meanwhile: Callable[[], Awaitable[None]]
) -> None:
    """Every lamp on, then ``meanwhile()`` (a move planned to take ``move_planned_s``), then the
    rest of the longest lamp warm-up; phase ``warm-up`` under the watchdog."""
    warmup = ctx.warmup_s()
    async with ctx.watch("warm-up", max(warmup, move_planned_s)):
        ctx.progress("warm-up", 0.02, f"lamps on, {warmup:.1f} s")
        await ctx.lights(True)
        ctx.event("lights_on", warmup_s=warmup)
        loop = asyncio.get_running_loop()
        t_warm = loop.time() + warmup
        await meanwhile()
        await asyncio.sleep(max(0.0, t_warm - loop.time()))
