"""One owner per station: a second daemon, capture or calibration refuses at once, naming the
holder, with its own exit code, before any device is opened."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from plantfuse_station.acquisition.station_lock import StationBusy, lock_path, station_lock
from plantfuse_station.config import load_station
from plantfuse_station.exit_codes import Exit

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pushbroom.sim.yaml"

HOLD = """
import sys, time
from plantfuse_station.acquisition.station_lock import station_lock
with station_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


@pytest.fixture
def holder():
    """Another process that owns the station of configs/pushbroom.sim.yaml."""
    cfg = load_station(CONFIG)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen(
        [sys.executable, "-c", HOLD, cfg.station_id], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        yield cfg, p
    finally:
        p.kill()
        p.wait()


def test_lock_is_reentrant_in_process_and_released(tmp_path):
    with station_lock("lock-test") as path:
        with station_lock("lock-test"):
            assert path.exists()
        assert path.read_text().split()[0] == str(os.getpid())
    with station_lock("lock-test"):  # released: taken again
        pass


def test_second_owner_refused_naming_the_holder(holder):
    cfg, p = holder
    with pytest.raises(StationBusy) as e:
        with station_lock(cfg.station_id):
            pass
    assert e.value.pid == p.pid and f"pid {p.pid}" in str(e.value) and "-c" in str(e.value)
    assert str(lock_path(cfg.station_id)) in str(e.value)


def test_station_clock_refuses_before_the_coroutine_runs(holder):
    from plantfuse_station.acquisition.station import run_on_station_clock

    cfg, _ = holder
    ran = []

    async def main() -> None:
        ran.append(True)

    with pytest.raises(StationBusy):
        run_on_station_clock(cfg, main())
    assert ran == []  # nothing connected, nothing moved


def test_second_daemon_refuses_at_once(holder, tmp_path):
    from plantfuse_station.operation.daemon import Daemon

    cfg, p = holder
    d = Daemon(cfg, out_dir=tmp_path)
    t0 = time.monotonic()
    with pytest.raises(StationBusy):
        asyncio.run(d.run())
    assert time.monotonic() - t0 < 2.0
    assert d.station is None  # never built, let alone connected


@pytest.mark.parametrize(
    "argv",
    [
        ["capture", "--config", str(CONFIG), "--plant", "p-01", "--no-process"],
        ["run", "--config", str(CONFIG), "--max-captures", "1"],
        ["calibrate", "spectral", "--config", str(CONFIG)],
    ],
)
def test_cli_exits_busy_with_one_line(holder, tmp_path, argv):
    _, p = holder
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    argv = argv + [
        "--out",
        str(tmp_path / ("out" if argv[0] in ("capture", "run") else "spectral.json")),
    ]
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        cwd=tmp_path,
    )
    assert r.returncode == Exit.STATION_BUSY, (r.returncode, r.stdout, r.stderr)
    lines = [
        ln
        for ln in r.stderr.splitlines()
        if ln.strip() and "simulated station on virtual time" not in ln
    ]
    assert len(lines) == 1 and f"pid {p.pid}" in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not list((tmp_path / "out").glob("*.mcap")) if (tmp_path / "out").exists() else True
    assert time.monotonic() - t0 < 30
