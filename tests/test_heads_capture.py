"""A two-head pushbroom station: the simulator renders each head from its own pose, one capture
records every head's depth frames before the scan and every head's lines during the one scan (own
topics, own device times, measured stage positions), with 0 lines lost; replay reads each head."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.truth import station_truth
from drivers.sim.world import SimWorld
from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.config import load_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import CaptureFileError, iter_messages, load_capture

TINY = Path(__file__).resolve().parent / "configs" / "heads_tiny.yaml"


def test_truth_gives_each_head_its_own_pose_and_keeps_lamps() -> None:
    cfg = load_station(TINY)
    t = station_truth(cfg)
    assert list(t.heads) == ["top", "side"]
    top, side = t.heads["top"], t.heads["side"]
    assert t.line_camera_pose is top.line_camera_pose  # the primary head's is the one-head field
    # the side head looks 45 deg from the vertical (mounting errors are ~0.5 deg)
    down = np.array([0.0, 0.0, -1.0])
    tilt = np.degrees(np.arccos(side.line_camera_pose.rotation[:, 2] @ down))
    assert 42.0 < tilt < 48.0
    assert np.linalg.norm(side.line_camera_pose.translation - [693.0, -6.0, 570.0]) < 10.0
    # a head keeps its truth whichever head is first; the lamps are the station's
    t2 = station_truth(cfg.for_head("side"))
    assert np.allclose(t2.line_camera_pose.matrix(), side.line_camera_pose.matrix())
    assert np.allclose(t2.heads["top"].depth_pose.matrix(), top.depth_pose.matrix())
    assert np.allclose(t2.lamps["lamp"], t.lamps["lamp"])


def test_one_head_truth_is_unchanged_by_heads() -> None:
    """A one-head file's truth is as before: its one head is the station's line camera."""
    cfg = load_station(
        Path(__file__).resolve().parent / "configs" / "reprocess_pushbroom_tiny.yaml"
    )
    t = station_truth(cfg)
    assert list(t.heads) == ["top"]
    assert t.heads["top"].line_camera_pose is t.line_camera_pose


def test_sim_renders_each_head_from_its_own_pose() -> None:
    cfg = load_station(TINY)
    station = build_station(cfg)
    heads = station.heads()
    assert [h.name for h in heads] == ["top", "side"]
    assert [h.line_camera.name for h in heads] == ["line_camera", "side_line_camera"]
    assert [h.depth.name for h in heads] == ["depth", "side_depth"]
    assert set(station.devices()) >= {"side_line_camera", "side_depth"}
    world: SimWorld = station.world
    world.present_plant("p")
    for lamp in world.lamps.values():
        lamp.on = True
    top_cam, side_cam = heads[0].line_camera, heads[1].line_camera
    assert top_cam.truth.pose is world.truth.heads["top"].line_camera_pose
    assert side_cam.truth.pose is world.truth.heads["side"].line_camera_pose
    # the same stage moment seen by both heads: different pixels see the plant
    world.stage.move_abs(0.0, 115.0)
    a, _ = top_cam.render_line(1.0)
    b, _ = side_cam.render_line(1.0)
    assert a.shape == b.shape and not np.allclose(a, b)
    # each depth sensor ranges the scene from its own pose: the side one sees it farther away
    za = heads[0].depth._clean(1.0)["depth_mm"]
    zb = heads[1].depth._clean(1.0)["depth_mm"]
    assert np.isfinite(za).mean() > 0.5 and np.isfinite(zb).mean() > 0.3
    assert abs(np.nanmedian(za) - np.nanmedian(zb)) > 5.0


@pytest.fixture(scope="module")
def two_head_capture(tmp_path_factory):
    cfg = load_station(TINY)
    r = capture_once(cfg, "p1", tmp_path_factory.mktemp("heads"), process=False)
    return cfg, r


def test_two_head_capture_records_both_heads_with_no_line_lost(two_head_capture) -> None:
    cfg, r = two_head_capture
    o = r.outcome
    assert o.outcome == "completed", o.reason
    assert list(o.heads) == ["top", "side"]
    for name, h in o.heads.items():
        assert h["lines_lost"] == 0, name
        assert h["lines_recorded"] >= h["lines_expected"] > 0, name
        assert h["lines_in_scan"] >= h["lines_expected"] - 1, name
    assert o.depth_frames == 2 * cfg.capture.depth_frames
    topics = Counter(ch.topic for ch, _ in _channels(r.mcap_path))
    side_line = schemas.head_topic(schemas.TOPIC_LINE, "side")
    assert side_line == "/heads/side/line_camera/line"
    assert topics[schemas.TOPIC_LINE] == o.heads["top"]["lines_recorded"]
    assert topics[side_line] == o.heads["side"]["lines_recorded"]
    assert topics[schemas.head_topic(schemas.TOPIC_LINE_META, "side")] == topics[side_line]
    assert topics[schemas.head_topic(schemas.TOPIC_DEPTH, "side")] == cfg.capture.depth_frames
    assert topics[schemas.TOPIC_DEPTH] == cfg.capture.depth_frames
    # each head's own dark lines after the scan
    assert topics[schemas.TOPIC_DARK_LINE] == cfg.capture.dark_lines
    assert topics[schemas.head_topic(schemas.TOPIC_DARK_LINE, "side")] == cfg.capture.dark_lines


def _channels(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            yield channel, message


def test_replay_reads_each_head(two_head_capture) -> None:
    cfg, r = two_head_capture
    top = load_capture(r.mcap_path)
    side = load_capture(r.mcap_path, head="side")
    assert top.station.head_names() == ["top", "side"]
    assert side.station.head_names() == ["side", "top"]
    assert side.station.devices.line_camera == cfg.devices.head_list()[1].line_camera
    for inp in (top, side):
        assert inp.cube is not None and inp.cube.shape[0] == len(inp.line_positions_mm)
        assert np.all(np.diff(inp.line_positions_mm) > 0)  # measured, monotonic
        assert inp.depth is not None
        assert inp.dark_frame is not None and inp.dark_lines == cfg.capture.dark_lines
    # the heads' cubes differ (different views); their depth frames were taken at one position
    n = min(top.cube.shape[0], side.cube.shape[0])
    assert not np.array_equal(np.asarray(top.cube[:n]), np.asarray(side.cube[:n]))
    assert top.depth_stage_position_mm == side.depth_stage_position_mm
    assert not np.allclose(np.nan_to_num(top.depth.depth_mm), np.nan_to_num(side.depth.depth_mm))
    # each head's lines carry their own device times and indices (the simulated cameras start on
    # the same virtual-clock tick, so here the times coincide line for line)
    assert len(side.line_timestamps_ns) == len(side.line_indices) == side.cube.shape[0]
    assert np.all(np.diff(side.line_timestamps_ns) > 0)
    with pytest.raises(CaptureFileError, match=r"no head 'front' .*\['top', 'side'\]"):
        load_capture(r.mcap_path, head="front")


def test_replay_accepts_the_primary_heads_name(two_head_capture) -> None:
    _, r = two_head_capture
    plain = load_capture(r.mcap_path)
    named = load_capture(r.mcap_path, head="top")  # the primary head's own name: as without
    assert named.station.head_names() == ["top", "side"]
    assert list(named.heads) == ["side"]
    assert named.cube is not None and plain.cube is not None
    assert np.array_equal(np.asarray(named.cube), np.asarray(plain.cube))
    assert np.array_equal(named.line_positions_mm, plain.line_positions_mm)
    assert np.array_equal(np.nan_to_num(named.depth.depth_mm), np.nan_to_num(plain.depth.depth_mm))
    assert named.heads["side"].cube is not None


def test_events_name_the_side_heads_scan(two_head_capture) -> None:
    import json

    _, r = two_head_capture
    done = [
        json.loads(m.data)
        for _, m in iter_messages(r.mcap_path, {schemas.TOPIC_EVENTS})
        if json.loads(m.data)["event"] == "scan_done"
    ]
    assert [d.get("device") for d in done] == [None, "side_line_camera"]


def test_inspect_counts_each_heads_lines(two_head_capture) -> None:
    from plantfuse_station.recordings.inspect import format_inspection, inspect_capture

    _, r = two_head_capture
    d = inspect_capture(r.mcap_path)
    side = r.outcome.heads["side"]
    assert d["lines"]["recorded"] == r.outcome.heads["top"]["lines_recorded"]
    assert d["lines"]["heads"] == {
        "side": {"recorded": side["lines_recorded"], "lost": 0, "late": side["lines_late"]}
    }
    text = format_inspection(d)
    assert f"  head side  recorded {side['lines_recorded']} lines, lost 0, late" in text


def test_sigterm_mid_scan_of_two_heads_ends_safe_with_every_recorded_line(tmp_path) -> None:
    """SIGTERM while the stage carries the plant past both heads: aborted, every lamp off, the
    stage stopped mid-travel, and the file keeps each head's recorded lines, readable per head."""
    import asyncio
    import os
    import signal

    from drivers.sim.timeloop import run
    from plantfuse_station.acquisition.capture import capture_async
    from plantfuse_station.recordings.inspect import inspect_capture

    cfg = load_station(TINY)
    station = build_station(cfg)
    start, end = cfg.capture.scan_start_mm, cfg.capture.scan_end_mm
    stage = station.world.stage

    async def kill_mid_scan() -> None:
        loop = asyncio.get_running_loop()
        while not start + 0.4 * (end - start) < stage.position(loop.time()) < end:
            await asyncio.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)

    async def main():
        loop = asyncio.get_running_loop()
        killer = asyncio.ensure_future(kill_mid_scan())
        res = await capture_async(cfg, "sig", tmp_path, process=False, station=station)
        killer.cancel()
        await asyncio.sleep(0.5)  # the stage stays stopped, the lamps off
        lamps_off = not any(lamp.on for lamp in station.world.lamps.values())
        return res, lamps_off and not stage.busy(loop.time()), stage.position(loop.time())

    res, safe, pos = run(main())
    o = res.outcome
    assert o.outcome == "aborted" and o.reason == "SIGTERM", o.reason
    assert safe
    assert start < pos < end + 1.0  # stopped mid-travel, not run on to the end
    assert list(o.heads) == ["top", "side"]
    d = inspect_capture(res.mcap_path)
    assert d["complete"] and d["outcome"] == "aborted"
    for name, h in o.heads.items():
        assert 0 < h["lines_recorded"] < h["lines_expected"] + 1, (name, h)
        inputs = load_capture(res.mcap_path, head=None if name == "top" else name)
        assert inputs.cube.shape[0] == h["lines_recorded"], name  # nothing recorded was lost
        assert np.all(np.isfinite(inputs.line_positions_mm)), name
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
