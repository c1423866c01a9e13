"""Fault tests: SIGTERM, cancellation and device failure mid-scan; preflight refusals.

Each must leave the hardware safe (every lamp off, stage not moving), the MCAP readable and
the outcome recorded in it.
"""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceTimeout
from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async, run_capture
from plantfuse_station.config import load_station
from plantfuse_station.recordings.inspect import inspect_capture
from plantfuse_station.recordings.replay import load_capture
from plantfuse_station.acquisition.station import build_station

CONFIGS = Path(__file__).parent / "configs"


def _cfg(**storage):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    if storage:
        cfg = cfg.model_copy(update={"storage": cfg.storage.model_copy(update=storage)})
    return cfg


def _mid_scan_delay(cfg) -> float:
    # warm-up (2 s, overlapping the run to the start) + 4 depth frames + half the 2 s scan
    return 2.0 + 4 / 30 + 1.0


def _safe(station, loop_t: float) -> bool:
    return not any(
        lamp.on for lamp in station.world.lamps.values()
    ) and not station.world.stage.busy(loop_t)


@pytest.mark.parametrize("config", ["daemon_pushbroom.yaml", "daemon_pushbroom_serial.yaml"])
def test_sigterm_mid_scan_leaves_station_safe_and_file_readable(tmp_path, config):
    cfg = load_station(CONFIGS / config)
    station = build_station(cfg)

    async def main():
        loop = asyncio.get_running_loop()
        loop.call_later(_mid_scan_delay(cfg), os.kill, os.getpid(), signal.SIGTERM)
        res = await capture_async(cfg, "sig", tmp_path, process=False, station=station)
        safe_now = _safe(station, loop.time())
        await asyncio.sleep(1.0)  # the stage must stay stopped, not resume
        return (
            res,
            safe_now and _safe(station, loop.time()),
            station.world.stage.position(loop.time()),
        )

    res, safe, pos = run(main())
    o = res.outcome
    assert o.outcome == "aborted" and o.reason == "SIGTERM"
    assert safe
    assert 0 < o.lines_recorded < cfg.expected_lines()
    assert cfg.capture.scan_start_mm < pos < cfg.capture.scan_end_mm + 1.0  # stopped mid-travel
    d = inspect_capture(res.mcap_path)
    assert d["complete"] and d["outcome"] == "aborted" and d["reason"] == "SIGTERM"
    inputs = load_capture(res.mcap_path)
    assert inputs.cube.shape[0] == o.lines_recorded
    assert np.all(np.isfinite(inputs.line_positions_mm))
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handler removed afterwards


def test_cancel_mid_scan_reraises_and_records_aborted(tmp_path):
    cfg = _cfg()
    station = build_station(cfg)
    seen = {}

    async def main():
        await station.connect()
        task = asyncio.ensure_future(
            run_capture(
                station, "cx", tmp_path, process=False, started=lambda s: seen.update(seq=s)
            )
        )
        await asyncio.sleep(_mid_scan_delay(cfg))
        task.cancel("operator cancel")
        with pytest.raises(asyncio.CancelledError):
            await task
        return _safe(station, asyncio.get_running_loop().time())

    assert run(main())
    seq = seen["seq"]
    assert seq.outcome.outcome == "aborted" and seq.outcome.reason == "operator cancel"
    assert inspect_capture(seq.mcap_path)["outcome"] == "aborted"


def test_stage_failure_mid_scan_marks_capture_failed(tmp_path):
    cfg = _cfg()
    station = build_station(cfg)
    orig = station.stage.position
    calls = {"n": 0}

    async def flaky(timeout: float = 5.0):
        calls["n"] += 1
        loop_t = asyncio.get_running_loop().time()
        if loop_t > _mid_scan_delay(cfg):
            raise DeviceTimeout("stage", "no reply within 5.0 s")
        return await orig(timeout)

    station.stage.position = flaky

    async def main():
        res = await capture_async(cfg, "flaky", tmp_path, process=False, station=station)
        return res, _safe(station, asyncio.get_running_loop().time())

    res, safe = run(main())
    assert res.outcome.outcome == "failed"
    assert "DeviceTimeout" in res.outcome.reason and "stage" in res.outcome.reason
    assert safe
    assert inspect_capture(res.mcap_path)["outcome"] == "failed"


def test_preflight_refuses_without_disk_space(tmp_path):
    cfg = _cfg(min_free_mb=1e12)
    res = run(capture_async(cfg, "nodisk", tmp_path, process=True))
    assert res.outcome.outcome == "refused"
    assert "not enough free disk" in res.outcome.reason and "min_free_mb" in res.outcome.reason
    assert res.mcap_path is None and not list(tmp_path.glob("*.mcap"))


def test_missing_calibration_refuses_only_when_required(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    cfg = cfg.model_copy(
        update={
            "processing": cfg.processing.model_copy(
                update={"calibration": str(tmp_path / "nope.json"), "require_calibration": True}
            )
        }
    )
    res = run(capture_async(cfg, "nocal", tmp_path, process=False))
    assert res.outcome.outcome == "refused" and "nope.json" in res.outcome.reason


def test_unhealthy_device_refused(tmp_path):
    cfg = _cfg()
    station = build_station(cfg)

    async def broken():
        from drivers.base import DeviceHealth

        return DeviceHealth(False, "lens cap on")

    station.depth.health = broken
    res = run(capture_async(cfg, "sick", tmp_path, process=False, station=station))
    assert (
        res.outcome.outcome == "refused"
        and "device depth unhealthy: lens cap on" in res.outcome.reason
    )
