"""Lamp state sensed by the camera: with ``dark_level_dn`` set, a capture first takes dark lines
with the lamps switched off; a lamp that reads back off but is lit (a welded relay contact)
fails the capture on the lamps before any line is recorded."""

from __future__ import annotations

import json
from pathlib import Path

from drivers.sim.timeloop import run
from plantfuse_station.recordings import schemas
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings.replay import iter_messages
from plantfuse_station.acquisition.station import build_station
from welded_light import WeldedLight

CFG = Path(__file__).resolve().parent / "configs" / "foundation_pushbroom_small.yaml"


def cfg_with_dark(tmp_path):
    data = load_yaml(CFG)
    data["devices"]["line_camera"]["dark_level_dn"] = 32.0  # the sim camera's dark level (dark_dn)
    data.setdefault("storage", {})["output_dir"] = str(tmp_path)
    return parse_station(data, str(CFG))


def test_dark_lines_at_the_dark_level_pass(tmp_path):
    cfg = cfg_with_dark(tmp_path)
    res = run(capture_async(cfg, "p", tmp_path, process=False))
    assert res.outcome.outcome == "completed", res.outcome.reason
    events = [json.loads(m.data) for _, m in iter_messages(res.mcap_path, {schemas.TOPIC_EVENTS})]
    dark = [e for e in events if e.get("event") == "dark_check"]
    assert len(dark) == 1 and abs(dark[0]["mean_dn"] - 32.0) < 3.0


def test_a_welded_contact_fails_the_capture_on_the_lamps(tmp_path):
    cfg = cfg_with_dark(tmp_path)
    station = build_station(cfg)
    station.lights[0] = WeldedLight(station.lights[0])
    res = run(capture_async(cfg, "p", tmp_path, process=False, station=station))
    o = res.outcome
    assert o.outcome == "failed" and "LampsNotDark" in o.reason and "sees light" in o.reason
    assert station.lights[0].name in o.fault_device
    assert o.lines_recorded == 0  # refused before the scan
