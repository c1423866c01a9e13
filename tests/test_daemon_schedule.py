"""Schedules: slot arithmetic (unit) and the daemon running a schedule on virtual time, with an
overlap, a downtime, a retry and a manual capture queued through the control socket."""

from __future__ import annotations

import asyncio
import json
import stat
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.timeloop import run
from plantfuse_station.operation import control
from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.operation.daemon import Daemon
from plantfuse_station.operation.scheduler import (
    Schedule,
    SlotPlanner,
    load_schedule,
    next_slot_ns,
    parse_duration_s,
)

CONFIGS = Path(__file__).parent / "configs"
S = 1_000_000_000
T0 = int(datetime(2026, 6, 1, 8, 0, 0, tzinfo=timezone.utc).timestamp()) * S  # a Monday, 08:00 UTC


def sched(**kw) -> Schedule:
    return Schedule.model_validate(
        {"entries": [{"name": "e", "every": "10s", "plants": ["a"]}], **kw}
    )


# ------------------------------------------------------------------------------ unit
def test_durations_and_validation(tmp_path):
    assert (
        parse_duration_s("90s") == 90
        and parse_duration_s("15min") == 900
        and parse_duration_s("2h") == 7200
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "entries:\n  - {name: x, cron: '61 * * * *', plants: [a]}\n  - {name: y, plants: [b]}\n"
        "overlap: maybe\n"
    )
    with pytest.raises(ConfigError) as e:
        load_schedule(bad)
    msg = str(e.value)
    assert "entries.0.cron" in msg and "not a valid cron expression" in msg
    assert "give exactly one of cron or every" in msg and "overlap" in msg
    assert load_schedule(Path(__file__).parents[1] / "configs" / "schedule.example.yaml").entries


def test_cron_and_window_in_timezone():
    s = Schedule.model_validate(
        {
            "timezone": "Europe/Amsterdam",
            "entries": [
                {
                    "name": "c",
                    "cron": "0 * * * *",
                    "window": {"start": "09:00", "end": "11:00"},
                    "plants": ["a"],
                }
            ],
        }
    )
    e = s.entries[0]
    t = next_slot_ns(
        e, T0, s.tz
    )  # 08:00 UTC = 10:00 CEST: next is 11:00 local -> outside; then 09:00 next day
    assert datetime.fromtimestamp(t / S, tz=s.tz).hour == 9
    assert next_slot_ns(e, t, s.tz) - t == 3600 * S


def test_daylight_saving_change_cron_keeps_wall_clock_every_keeps_elapsed_time():
    from plantfuse_station.operation.scheduler import slots_between

    s = Schedule.model_validate(
        {
            "timezone": "Europe/Amsterdam",
            "entries": [
                {"name": "c", "cron": "0 8 * * *", "plants": ["a"]},
                {
                    "name": "e",
                    "every": "6h",
                    "anchor": "2026-10-24T08:00:00+02:00",
                    "plants": ["a"],
                },
            ],
        }
    )
    cron, every = s.entries
    start = (
        int(datetime(2026, 10, 24, 0, 0, tzinfo=timezone.utc).timestamp()) * S
    )  # CEST -> CET on the 25th
    end = start + 3 * 86400 * S
    days = slots_between(cron, start, end, s.tz)
    assert [datetime.fromtimestamp(t / S, tz=s.tz).hour for t in days] == [8, 8, 8]
    assert days[1] - days[0] == 25 * 3600 * S  # the day the clocks go back is 25 h long
    slots = slots_between(every, start, end, s.tz)
    assert set(np.diff(slots)) == {6 * 3600 * S}
    local = [datetime.fromtimestamp(t / S, tz=s.tz).hour for t in slots]
    assert local[:4] == [8, 14, 20, 2] and 1 in local  # after the change: 01:00, 07:00, ...


def test_downtime_fires_only_latest_slot_within_grace():
    s = sched(missed_grace_s=30)
    p = SlotPlanner(s, T0)
    fired = p.due(T0 + 3600 * S + 3 * S)  # an hour down, woke 3 s after a slot
    assert len(fired) == 1 and fired[0].due_ns == T0 + 3600 * S
    assert len(p.missed) == 359
    p2 = SlotPlanner(sched(missed_grace_s=2), T0)
    assert p2.due(T0 + 3600 * S + 5 * S) == [] and len(p2.missed) == 360
    hourly = Schedule.model_validate(
        {"catch_up": "none", "entries": [{"name": "h", "every": "1h", "plants": ["a"]}]}
    )
    p3 = SlotPlanner(hourly, T0)
    assert p3.due(T0 + 3600 * S + 5 * S)  # 5 s late counts as on time (< 60 s)...
    assert p3.due(T0 + 4 * 3600 * S + 95 * S) == []  # ...95 s late after downtime does not
    assert len(p3.missed) == 3
    assert [x.due_ns for x in p3.due(T0 + 5 * 3600 * S)] == [T0 + 5 * 3600 * S]


# ------------------------------------------------------------------------------ integration
def _schedule_file(tmp_path: Path, body: str) -> Schedule:
    p = tmp_path / "schedule.yaml"
    p.write_text(body)
    return load_schedule(p)


def _daemon(tmp_path, schedule, **kw) -> Daemon:
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    return Daemon(
        cfg,
        schedule,
        out_dir=tmp_path / "captures",
        socket=tmp_path / "d.sock",
        status=tmp_path / "status.json",
        process=False,
        **kw,
    )


def test_schedule_with_overlap_wait_manual_request_and_downtime(tmp_path):
    # two plants every 10 s; one small capture takes ~5.3 s, so each slot overlaps the next
    schedule = _schedule_file(tmp_path, textwrap_schedule("wait"))
    d = _daemon(tmp_path, schedule, max_captures=5)
    manual: dict = {}

    async def client():
        await asyncio.sleep(17.0)  # while the slot-10 s p2 capture runs
        sock = tmp_path / "d.sock"
        manual["mode"] = stat.S_IMODE(sock.stat().st_mode)
        manual["status"] = await control.request(sock, {"cmd": "status"})
        manual["reply"] = await control.request(
            sock, {"cmd": "capture", "plant_id": "walk-up", "process": False}
        )

    async def main():
        c = asyncio.ensure_future(client())
        code = await d.run()
        await asyncio.gather(c, return_exceptions=True)
        return code

    assert run(main(), start_wall_ns=T0 + S // 2) == 0
    hist = [h.to_wire() for h in d.history]  # the daemon keeps messages.CaptureRecord
    # max_captures counts the 5 scheduled captures; the manual one comes on top
    assert [h["outcome"] for h in hist] == ["completed"] * 6
    assert [h["source"] for h in hist].count("manual") == 1
    # one hardware owner: capture intervals never overlap
    spans = sorted((h["started_utc"], h["ended_utc"]) for h in hist)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
    plants = [h["plant_id"] for h in hist]
    assert plants[:2] == ["p1", "p2"] and "walk-up" in plants
    # the manual request was queued ahead of the waiting scheduled slot, and answered
    assert manual["reply"]["ok"] and manual["reply"]["result"]["outcome"]["plant_id"] == "walk-up"
    assert manual["mode"] == 0o600 and manual["status"]["status"]["state"] in ("capturing", "idle")
    assert plants.index("walk-up") == 2
    # slot at 10 s waited (overlap: wait) rather than being dropped
    waited = [h for h in hist if h["source"] == "schedule" and h["started_utc"] > h["due_utc"]]
    assert waited
    st = json.loads((tmp_path / "status.json").read_text())
    assert st["state"] == "stopped" and "max captures" in st["stop_reason"]
    assert st["next"] and st["last"][-1]["capture_id"] == hist[-1]["capture_id"]
    assert not (tmp_path / "d.sock").exists()

    # downtime: the daemon comes back an hour later; only the latest missed slot fires
    d2 = _daemon(tmp_path, schedule, max_captures=2)
    restart = T0 + 3600 * S + 3 * S
    assert run(d2.run(), start_wall_ns=restart) == 0
    assert d2.stats.missed >= 300
    first = d2.history[0].to_wire()
    assert first["source"] == "schedule" and first["due_ns"] == T0 + 3600 * S


def textwrap_schedule(overlap: str, extra: str = "") -> str:
    return (
        f"timezone: UTC\noverlap: {overlap}\nmax_wait_s: 60\nmissed_grace_s: 30\n{extra}"
        "entries:\n  - {name: bench, every: 10s, plants: [p1, p2]}\n"
    )


def test_overlap_skip_and_retry_with_backoff(tmp_path):
    schedule = _schedule_file(
        tmp_path, textwrap_schedule("skip", "retry: {attempts: 1, backoff_s: 3s}\n")
    )
    d = _daemon(tmp_path, schedule, until_ns=T0 + 40 * S)
    d.station = __import__(
        "plantfuse_station.acquisition.station", fromlist=["build_station"]
    ).build_station(d.cfg)
    orig = d.station.depth.capture
    state = {"failed": False}

    async def first_fails(timeout: float = 5.0):
        if not state["failed"]:
            state["failed"] = True
            from drivers.errors import DeviceFault

            raise DeviceFault("depth", "simulated sensor fault")
        return await orig(timeout)

    d.station.depth.capture = first_fails
    assert run(d.run(), start_wall_ns=T0 + S // 2) == 0
    hist = [h.to_wire() for h in d.history]  # the daemon keeps messages.CaptureRecord
    assert hist[0]["outcome"] == "failed" and "simulated sensor fault" in hist[0]["reason"]
    retry = [h for h in hist if h["source"] == "retry"]
    assert (
        retry and retry[0]["plant_id"] == hist[0]["plant_id"] and retry[0]["outcome"] == "completed"
    )
    assert d.stats.skipped >= 1  # slots arriving while busy were skipped, not queued
    assert any("overlap: skip" in s.reason for s in d.skipped)
    assert "until" in d.stop_reason


def test_sigterm_stops_daemon_mid_scan_safely(tmp_path):
    import os
    import signal

    schedule = _schedule_file(tmp_path, textwrap_schedule("wait"))
    d = _daemon(tmp_path, schedule)
    from plantfuse_station.acquisition.station import build_station

    d.station = build_station(d.cfg)

    async def main():
        loop = asyncio.get_running_loop()
        loop.call_later(9.5 + 3.2, os.kill, os.getpid(), signal.SIGTERM)  # slot at 10 s, mid-scan
        code = await d.run()
        t = loop.time()
        return (
            code,
            any(lamp.on for lamp in d.station.world.lamps.values()),
            d.station.world.stage.busy(t),
        )

    code, lamp_on, moving = run(main(), start_wall_ns=T0 + S // 2)
    assert code == 0 and not lamp_on and not moving
    assert d.stop_reason == "SIGTERM"
    assert [h.outcome for h in d.history] == ["aborted"]
    st = json.loads((tmp_path / "status.json").read_text())
    assert st["state"] == "stopped" and st["last"][0]["outcome"] == "aborted"
    from plantfuse_station.recordings.inspect import inspect_capture

    assert inspect_capture(d.history[0].mcap)["outcome"] == "aborted"
