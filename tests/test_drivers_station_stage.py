"""The simulated pushbroom station drives its stage through the real Zaber driver and the
simulated controller on a pseudo-terminal."""

from __future__ import annotations

import asyncio
import gc
import os
from pathlib import Path

import numpy as np
import pytest

from drivers.clock import loop_time_of_ns
from drivers.sim.devices import SimLinearStage
from drivers.sim.timeloop import run
from drivers.zaber.stage import ZaberLinearStage
from plantfuse_station.config import load_station, parse_station
from plantfuse_station.acquisition.station import build_station

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"


def test_sim_station_stage_is_zaber_driven():
    cfg = load_station(CONFIG)
    gc.collect()  # a file an earlier test left to the collector must not close during this one
    before = len(os.listdir("/proc/self/fd"))

    async def main():
        station = build_station(cfg)
        assert isinstance(station.stage, ZaberLinearStage)
        await station.connect()
        try:
            stage, truth = station.stage, station.world.stage
            plan = cfg.capture
            await stage.move_to(plan.scan_start_mm)
            assert (await stage.position())[0] == pytest.approx(plan.scan_start_mm, abs=1e-4)
            await stage.move_at(plan.scan_speed_mm_s)
            polls = []
            for _ in range(20):
                await asyncio.sleep(1 / plan.position_poll_hz)
                polls.append(await stage.position())
            pos = np.array([p for p, _ in polls])
            t = np.array([loop_time_of_ns(s) for _, s in polls])
            assert np.all(np.diff(pos) > 0)
            # the world's stage (what the line camera renders) is where the driver says it is
            assert np.abs(pos - np.array([truth.position(x) for x in t])).max() < 0.05
            assert (await station.describe())["stage"]["controller"].startswith("simulated Zaber")
            moves = [what for _, what in station.world.events if what.startswith("stage ")]
            assert moves[0] == f"stage move_to {plan.scan_start_mm:.3f}"
            assert moves[1] == f"stage move_at {plan.scan_speed_mm_s:.3f}"
            assert await station.make_safe() == []
            await stage.wait_idle()
        finally:
            await station.close()

    run(main())
    gc.collect()
    assert (
        len(os.listdir("/proc/self/fd")) <= before
    )  # the pty and the controller's files are closed


def test_serial_false_keeps_the_in_process_stage():
    import yaml

    data = yaml.safe_load(CONFIG.read_text())
    data["devices"]["stage"]["serial"] = False
    station = build_station(parse_station(data, str(CONFIG)))
    assert isinstance(station.stage, SimLinearStage)
