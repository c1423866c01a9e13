"""Zaber serial driver over the pseudo-terminal: position queries per second.

Two figures per loop kind: host-side throughput (round trips per wall-clock second: the cost
of the driver, the protocol code and the simulated controller, with the serial line's own
timing modelled on virtual time and skipped) and, on a real-time loop, the round trip the
line itself imposes (at 115200 baud ~4.4 ms, so ~230 queries/s). The baseline is what a scan
needs: the pushbroom plan's position poll rate (20 Hz).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from benchmarks.common import Figure
from drivers.sim.mechanics import AxisMechanics
from drivers.sim.timeloop import run as run_loop
from drivers.sim.zaber_controller import SimZaberController, announce_writes
from drivers.zaber.stage import ZaberLinearStage
from plantfuse_station.config import load_station

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"


async def _queries(n: int) -> tuple[float, float]:
    """(wall seconds, loop seconds) for ``n`` position queries during a constant-speed move."""
    mech = AxisMechanics(0.0, 300.0, 50.0, 200.0)
    ctl = SimZaberController(mech, 0.000047625)
    stage = ZaberLinearStage("stage", ctl.start(), travel_mm=(0.0, 300.0))
    announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
    await stage.connect()
    try:
        await stage.move_at(14.04)
        loop = asyncio.get_running_loop()
        w0, t0 = time.perf_counter(), loop.time()
        for _ in range(n):
            await stage.position()
        return time.perf_counter() - w0, loop.time() - t0
    finally:
        await stage.close()
        ctl.close()


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    poll_hz = load_station(CONFIG).capture.position_poll_hz
    n = 50 if smoke else 300 if quick else 2000
    wall_v, loop_v = run_loop(_queries(n), virtual=True)
    n_rt = 20 if smoke else 100 if quick else 400
    wall_r, _ = run_loop(_queries(n_rt), virtual=False)
    virtual_rate = n / wall_v
    real_rate = n_rt / wall_r
    return [
        Figure("virtual_queries_per_wall_s", virtual_rate, "1/s"),
        Figure("virtual_round_trip_modelled_ms", loop_v / n * 1e3, "ms"),
        Figure("realtime_queries_per_s", real_rate, "1/s"),
        Figure("realtime_round_trip_ms", wall_r / n_rt * 1e3, "ms"),
        Figure("scan_poll_rate_hz", poll_hz, "Hz"),
        Figure("realtime_queries_ratio_to_poll_rate", real_rate / poll_hz, "x"),
        Figure("virtual_queries_ratio_to_poll_rate", virtual_rate / poll_hz, "x"),
    ]
