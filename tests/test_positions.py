"""Positions: a positioner (a second linear axis: gantry over a bench, conveyor) brings the station
to named positions; schedules list positions as well as plants, and a capture at a position
moves there first (before lamps and depth) and records where it stopped."""

from __future__ import annotations

import asyncio
import json
from datetime import datetime, timezone
from pathlib import Path

import pytest
import yaml

from drivers.sim.timeloop import run
from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.operation.daemon import Daemon
from plantfuse_station.recordings.replay import scan_capture
from plantfuse_station.operation.scheduler import Schedule, check_positions, load_schedule

CONFIGS = Path(__file__).parent / "configs"
S = 1_000_000_000
T0 = int(datetime(2026, 6, 1, 8, 0, 0, tzinfo=timezone.utc).timestamp()) * S
POSITIONS = {"bench-1": 400.0, "bench-2": 1300.0}


def station_file(
    tmp_path: Path, positioner: dict | None = None, positions: dict | None = None
) -> Path:
    data = yaml.safe_load((CONFIGS / "daemon_pushbroom.yaml").read_text())
    if positioner is not None:
        data["devices"]["positioner"] = positioner
    if positions is not None:
        data["devices"]["positions"] = positions
    p = tmp_path / "station.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


POSITIONER = {
    "kind": "sim",
    "serial": True,
    "travel_mm": [0.0, 2000.0],
    "max_speed_mm_s": 250.0,
    "accel_mm_s2": 500.0,
}


def test_positions_need_a_positioner_within_its_travel(tmp_path):
    with pytest.raises(ConfigError, match=r"positions \['bench-1', 'bench-2'\] need a positioner"):
        load_station(station_file(tmp_path, None, POSITIONS))
    with pytest.raises(
        ConfigError, match=r"position 'far' at 2500.0 mm is outside the positioner's travel"
    ):
        load_station(station_file(tmp_path, POSITIONER, {"far": 2500.0}))
    cfg = load_station(station_file(tmp_path, POSITIONER, POSITIONS))
    assert cfg.devices.positions == POSITIONS


def test_schedule_entries_name_plants_or_positions(tmp_path, capsys):
    s = Schedule.model_validate(
        {
            "entries": [
                {"name": "a", "every": "10s", "positions": ["bench-1", "bench-2"]},
                {"name": "b", "every": "10s", "plants": ["p1"]},
            ]
        }
    )
    assert s.entries[0].targets == [("bench-1", "bench-1"), ("bench-2", "bench-2")]
    assert s.entries[1].targets == [("p1", None)]
    for entry in (
        {"name": "x", "every": "10s"},
        {"name": "x", "every": "10s", "plants": ["p"], "positions": ["q"]},
    ):
        with pytest.raises(ValueError, match="give exactly one of plants or positions"):
            Schedule.model_validate({"entries": [entry]})
    bad = tmp_path / "s.yaml"
    bad.write_text("entries:\n  - {name: a, every: 10s, positions: [bench-1, bench-9]}\n")
    with pytest.raises(ConfigError) as e:
        check_positions(
            load_schedule(bad), load_station(station_file(tmp_path, POSITIONER, POSITIONS)).devices
        )
    assert "entries.0.positions" in str(e.value) and "unknown position 'bench-9'" in str(e.value)
    with pytest.raises(ConfigError, match="bench-9"):
        Daemon(
            load_station(station_file(tmp_path, POSITIONER, POSITIONS)),
            load_schedule(bad),
            out_dir=tmp_path / "c",
            socket=tmp_path / "d.sock",
            status=tmp_path / "st.json",
        )
    from plantfuse_station.cli import main

    station = station_file(tmp_path, POSITIONER, POSITIONS)
    assert (
        main(["run", "--config", str(station), "--schedule", str(bad), "--max-captures", "1"]) == 2
    )
    assert "unknown position 'bench-9'" in capsys.readouterr().err  # before the daemon starts


def test_scheduled_positions_move_the_positioner_before_each_capture(tmp_path):
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(station_file(tmp_path, POSITIONER, POSITIONS))
    sched = tmp_path / "s.yaml"
    sched.write_text(
        "timezone: UTC\nentries:\n  - {name: benches, every: 60s, positions: [bench-1, bench-2]}\n"
    )
    d = Daemon(
        cfg,
        load_schedule(sched),
        out_dir=tmp_path / "captures",
        socket=tmp_path / "d.sock",
        status=tmp_path / "status.json",
        process=False,
        max_captures=2,
    )
    d.station = build_station(cfg)

    async def main():
        code = await d.run()
        t = asyncio.get_running_loop().time()
        return code, d.station.world.positioner.position(t), d.station.world.positioner.busy(t)

    code, final_mm, moving = run(main(), start_wall_ns=T0 + S // 2)
    assert code == 0 and not moving
    hist = [h.to_wire() for h in d.history]  # the daemon keeps messages.CaptureRecord
    assert [(h["plant_id"], h["outcome"]) for h in hist] == [
        ("bench-1", "completed"),
        ("bench-2", "completed"),
    ]
    assert final_mm == pytest.approx(POSITIONS["bench-2"], abs=0.01)
    for h in hist:
        lg = scan_capture(h["mcap"])
        assert lg.metadata["capture"]["position"] == h["plant_id"]
        outcome = (
            json.loads(lg.metadata["outcome"]["json"])
            if "json" in lg.metadata["outcome"]
            else lg.metadata["outcome"]
        )
        assert outcome["position"] == h["plant_id"]
        assert float(outcome["position_mm"]) == pytest.approx(POSITIONS[h["plant_id"]], abs=0.01)
    # the moves are in the station's event log, before the lamps went on for that capture
    log = [e for _, e in d.station.world.events]
    lamp_on = f"{cfg.devices.lights[0].name} on"
    first_move = next(i for i, e in enumerate(log) if e.startswith("positioner") and "400" in e)
    assert lamp_on in log and first_move < log.index(lamp_on), log[:20]


def test_manual_capture_at_a_position_and_its_refusals(tmp_path, capsys):
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.cli import main

    path = station_file(tmp_path, POSITIONER, POSITIONS)
    cfg = load_station(path)
    res = capture_once(cfg, "walk-up", tmp_path / "out", process=False, position="bench-2")
    assert res.outcome.outcome == "completed" and res.outcome.position == "bench-2"
    assert res.outcome.position_mm == pytest.approx(1300.0, abs=0.01)
    assert main(["capture", "--config", str(path), "--position", "bench-7", "--no-progress"]) == 2
    assert "unknown position 'bench-7'" in capsys.readouterr().err
    assert main(["capture", "--config", str(path), "--no-progress"]) == 2
    assert "give --plant" in capsys.readouterr().err
    # a station without a positioner refuses a capture at a position, naming why
    plain = load_station(CONFIGS / "daemon_pushbroom.yaml")
    refused = capture_once(plain, "p", tmp_path / "out2", process=False, position="bench-1")
    assert refused.outcome.outcome == "refused" and "has no positioner" in refused.outcome.reason


def test_a_positioner_that_stops_short_fails_the_capture_safely(tmp_path):
    from plantfuse_station.acquisition.capture import capture_async
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(station_file(tmp_path, POSITIONER, POSITIONS))
    station = build_station(cfg)
    real_position = station.positioner.position

    async def short_position(timeout: float = 5.0):
        x, t = await real_position(timeout)
        return x - 3.0, t  # a slipped belt: 3 mm short

    station.positioner.position = short_position

    async def go():
        res = await capture_async(
            cfg, "p", tmp_path / "out", process=False, station=station, position="bench-1"
        )
        return res, any(lamp.on for lamp in station.world.lamps.values())

    res, lamp_on = run(go())
    assert res.outcome.outcome == "failed" and "not at position 'bench-1'" in res.outcome.reason
    assert res.outcome.fault_device == "positioner" and not lamp_on
    assert scan_capture(res.mcap_path).complete  # the file is closed with its outcome


def test_abort_while_positioning_stops_the_positioner(tmp_path):
    """SIGTERM (a cancelled capture) in the middle of a positioner move: the positioner is
    stopped by the same safe-state path as the scanning stage, and the file is closed."""
    from plantfuse_station.acquisition.capture import capture_async
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(station_file(tmp_path, POSITIONER, POSITIONS))
    station = build_station(cfg)

    async def go():
        task = asyncio.ensure_future(
            capture_async(
                cfg, "p", tmp_path / "out", process=False, station=station, position="bench-2"
            )
        )
        await asyncio.sleep(2.0)  # 1300 mm at 250 mm/s: still moving
        assert station.world.positioner.busy(asyncio.get_running_loop().time())
        task.cancel("SIGTERM")
        res = await task
        t = asyncio.get_running_loop().time()
        return res, station.world.positioner.busy(t), station.world.positioner.position(t)

    res, moving, where = run(go())
    assert res.outcome.outcome == "aborted" and not moving and 0.0 < where < POSITIONS["bench-2"]
    assert scan_capture(res.mcap_path).complete
