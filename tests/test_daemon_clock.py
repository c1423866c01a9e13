"""The daemon says which clock it stamps with: the wall clock (a simulated station paced in real
time, the default of ``plantfuse run``) or the simulator's virtual clock (``--virtual-time``)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from drivers.sim.timeloop import run
from plantfuse_station.commands.status import format_status
from plantfuse_station.config import load_station
from plantfuse_station.operation.daemon import Daemon

CONFIGS = Path(__file__).parent / "configs"


@pytest.mark.parametrize("virtual, clock", [(False, "wall"), (True, "simulated")])
def test_status_names_the_clock(tmp_path, virtual, clock):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    d = Daemon(
        cfg,
        out_dir=tmp_path,
        socket=tmp_path / "d.sock",
        status=tmp_path / "st.json",
        until_ns=time.time_ns() + int(0.5e9),
    )
    t0 = time.time_ns()
    assert run(d.run(), virtual=virtual) == 0
    st = json.loads((tmp_path / "st.json").read_text())  # written as it stopped
    assert st["clock"] == clock and st["simulated_time"] is virtual
    if not virtual:  # on the wall clock: the status agrees with the clock on the wall
        assert abs(st["updated_ns"] - time.time_ns()) < 5e9 and st["updated_ns"] >= t0
    text = format_status(st, live=False)
    assert ("clock: wall clock" if clock == "wall" else "clock: simulated") in text


def test_status_says_the_schedule_is_paused():
    st = {
        "station_id": "s",
        "state": "paused",
        "updated_utc": "now",
        "clock": "wall",
        "paused": "disk full in /data (resumes when a capture fits again)",
        "stats": {},
        "last": [],
    }
    text = format_status(st, live=True)
    assert "station s: paused" in text and "schedule paused: disk full in /data" in text
