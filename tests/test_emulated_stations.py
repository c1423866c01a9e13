"""The emulated stations: ``plantfuse capture`` with the line camera on the real pylon SDK
(pylon's camera emulation), in real time, the rest of the station simulated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plantfuse_station.recordings import schemas
from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings.replay import iter_messages

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def short_pushbroom(tmp_path: Path):
    """configs/pushbroom.emulated.yaml with a 40 mm scan and two depth frames (test time)."""
    path = CONFIGS / "pushbroom.emulated.yaml"
    data = load_yaml(path)
    data["capture"].update(scan_start_mm=20.32, scan_end_mm=60.32, depth_frames=2)
    data["storage"]["output_dir"] = str(tmp_path)
    for light in data["devices"]["lights"]:
        light["warmup_s"] = 0.2
    return parse_station(data, str(path))


def test_pushbroom_emulated_capture_records_every_line_with_positions(tmp_path):
    cfg = short_pushbroom(tmp_path)
    assert not cfg.is_simulated  # real time: the SDK's threads do not run on virtual time
    res = capture_once(cfg, "emu", tmp_path, process=True, virtual=True)
    o = res.outcome
    # the emulation is CPU-starved on a loaded machine and then misses software triggers; every
    # miss is counted (no line vanishes unseen: no gaps in the camera's block ids, no host overrun)
    assert o.index_gap_lines == 0 and o.lines_lost == o.device_dropped_lines
    assert o.lines_in_scan + o.lines_lost >= o.lines_expected - 1
    # how many it misses measures the machine's load (benchmarks/bench_emulated.py reports it), not
    # this code; half the lines lost would be a broken driver
    assert o.lines_lost < 0.5 * o.lines_expected, o.warnings
    if o.lines_lost == 0:
        assert o.outcome == "completed", o.reason
    else:
        assert o.outcome in (
            "completed",
            "incomplete",
        ) and f"{o.lines_lost} lines lost" in " ".join(o.warnings)
    assert any("pylon camera emulation" in w and "not of a plant" in w for w in o.warnings), (
        o.warnings
    )
    metas = [json.loads(m.data) for _, m in iter_messages(res.mcap_path, {schemas.TOPIC_LINE_META})]
    assert len(metas) == o.lines_recorded
    x = np.array([m["stage_position_mm"] for m in metas])
    assert np.all(np.diff(x) > 0)  # every line has its measured position, along the scan
    step = np.median(np.diff(x))
    assert abs(step - cfg.capture.scan_speed_mm_s / 60.0) < 0.02
    assert "preview_rgb" in res.product_files and not res.processing_errors


def test_snapshot_emulated_capture_through_pylon_and_realsense(tmp_path):
    path = CONFIGS / "snapshot.emulated.yaml"
    data = load_yaml(path)
    data["capture"].update(views=2, depth_frames=2)
    data["storage"]["output_dir"] = str(tmp_path)
    for light in data["devices"]["lights"]:
        light["warmup_s"] = 0.2
    cfg = parse_station(data, str(path))
    res = capture_once(cfg, "emu", tmp_path, process=True, virtual=True)
    o = res.outcome
    assert o.outcome == "completed", o.reason
    assert o.views_recorded == 2 and o.depth_frames == 4
    warned = " ".join(o.warnings)
    assert (
        "snapshot_camera: pylon camera emulation" in warned and "depth" not in warned
    )  # simulated, not a pattern
    snaps = list(iter_messages(res.mcap_path, {schemas.TOPIC_SNAPSHOT_META}))
    metas = [json.loads(m.data) for _, m in snaps]
    assert (
        [m["bands"] for m in metas] == [25, 25]
        and metas[0]["rows"] == 208
        and metas[0]["cols"] == 204
    )
    colors = list(iter_messages(res.mcap_path, {schemas.TOPIC_COLOR}))
    assert len(colors) == 4
    assert (
        "preview_rgb" in res.product_files and not res.processing_errors
    )  # the sheet of both views
