"""Issue 27 item 2: the pushbroom capture overlaps what can overlap.

* the capture's dark lines are taken while the stage returns: every dark line exposed with every
  lamp off (switched off at the start of the return, ``LAMP_OFF_SETTLE_S`` before the first
  exposure), recorded on the dark topic, its exposure inside the return's motion, and the return
  ends with the stage at rest; the phase takes the longer of the two, not their sum;
* a two-head station takes both heads' dark lines at the same time;
* an interrupt or a stage fault during the overlapped return leaves the stage stopped, the lamps
  off and the cameras stopped, the file closed with what it had;
* the depth frames are taken during the lamps' warm-up, with the stage at rest at the scan start;
* an old recording whose dark lines came after the return replays exactly as the new order.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from drivers.clock import loop_time_of_ns
from drivers.errors import DeviceFault
from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.acquisition.capture_context import LAMP_OFF_SETTLE_S
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.inspect import inspect_capture
from plantfuse_station.recordings.replay import iter_messages, load_capture

CONFIGS = Path(__file__).resolve().parent / "configs"
ONE_HEAD = CONFIGS / "reprocess_pushbroom_tiny.yaml"
TWO_HEADS = CONFIGS / "heads_tiny.yaml"


def _cfg(path: Path, tmp_path: Path):
    """The tiny station with a 40 mm scan: its return (~1 s at 50 mm/s) is longer than the dark
    lines (0.3 s settle + 32 lines at 60 Hz), so all of them can fall inside it."""
    data = load_yaml(path)
    data["storage"]["output_dir"] = str(tmp_path)
    data["capture"]["scan_end_mm"] = 150.0
    return parse_station(data, str(path))


@dataclass
class Exposure:
    """One line the sim camera rendered: its exposure (loop time), the lamps and the stage then."""

    camera: str
    t0: float
    t1: float
    lamps_on: bool
    stage_moving: bool
    stage_mm: float


@dataclass
class Spy:
    """What the sim did, seen from the inside: every line's exposure, every lamp switch."""

    lines: list[Exposure] = field(default_factory=list)
    switches: list[tuple[float, bool]] = field(default_factory=list)


def _spy(station) -> Spy:
    """Wrap every head's sim camera and every sim lamp of ``station`` to log into a :class:`Spy`."""
    spy, world = Spy(), station.world
    for head in station.heads():
        cam = head.line_camera
        real = cam._produce

        def produce(t_mid, cam=cam, real=real):
            half = cam.integration_ms / 2000.0
            spy.lines.append(
                Exposure(
                    cam.name,
                    t_mid - half,
                    t_mid + half,
                    any(lamp.on for lamp in world.lamps.values()),
                    world.stage.busy(t_mid),
                    world.stage.position(t_mid),
                )
            )
            return real(t_mid)

        cam._produce = produce
    for lamp in world.lamps.values():
        real_switch = lamp.switch

        def switch(on, t, real_switch=real_switch):
            spy.switches.append((t, bool(on)))
            real_switch(on, t)

        lamp.switch = switch
    return spy


def _events(path: Path) -> list[dict]:
    return [json.loads(m.data) for _, m in iter_messages(path, {schemas.TOPIC_EVENTS})]


def _dark_stamps(path: Path, head: str | None = None) -> list[int]:
    """The device timestamps (exposure start, ns) of the dark lines recorded on ``head``'s topic."""
    topic = schemas.head_topic(schemas.TOPIC_DARK_LINE, head)
    return [
        schemas.stamp_ns(schemas.RawImage.FromString(m.data).timestamp)
        for _, m in iter_messages(path, {topic})
    ]


def _capture(cfg, station, tmp_path: Path):
    """One capture on virtual time; also the loop-time of every recorded event and dark line."""
    out: dict = {}

    async def main():
        res = await capture_async(cfg, "p", tmp_path, process=False, station=station)
        loop = asyncio.get_running_loop()
        out["ev"] = {e["event"]: loop_time_of_ns(e["time_ns"]) for e in _events(res.mcap_path)}
        out["dark"] = {
            h.topic_head: [loop_time_of_ns(t) for t in _dark_stamps(res.mcap_path, h.topic_head)]
            for h in station.heads()
        }
        out["now"], out["stage_idle"] = loop.time(), not station.world.stage.busy(loop.time())
        return res

    return run(main()), out


def _dark_exposures(spy: Spy, camera: str, stamps: list[float]) -> list[Exposure]:
    """The spy's exposures of ``camera`` that the recorded dark lines are (by exposure start)."""
    mine = [e for e in spy.lines if e.camera == camera]
    found = []
    for t in stamps:
        near = min(mine, key=lambda e: abs(e.t0 - t))
        assert abs(near.t0 - t) < 1e-3, f"no exposure of {camera} at {t}"
        found.append(near)
    return found


def test_dark_lines_are_taken_during_the_return_with_the_lamps_off(tmp_path: Path) -> None:
    cfg = _cfg(ONE_HEAD, tmp_path)
    station = build_station(cfg)
    spy = _spy(station)
    res, out = _capture(cfg, station, tmp_path)
    o, ev = res.outcome, out["ev"]
    assert o.outcome == "completed", o.reason
    n = cfg.capture.dark_lines
    stamps = out["dark"][None]
    assert len(stamps) == n == 32
    dark = _dark_exposures(spy, station.line_camera.name, stamps)
    # every lamp was switched off once, at the start of the return, and stayed off
    offs = [t for t, on in spy.switches if not on]
    ns = 1e-6  # the events' stamps are whole nanoseconds of the loop's time
    t_off = min(t for t in offs if t >= ev["return_start"] - ns)
    assert ev["return_start"] - ns <= t_off <= ev["lights_off"] + ns < min(stamps)
    assert not any(on and t > t_off for t, on in spy.switches)
    # lamps off at every dark exposure, and the filament's glow let go first
    assert not any(e.lamps_on for e in dark)
    assert min(e.t0 for e in dark) >= t_off + LAMP_OFF_SETTLE_S - ns
    # the dark lines were exposed while the stage was moving back, all of them
    assert all(e.stage_moving for e in dark)
    assert dark[0].stage_mm - dark[-1].stage_mm > 5.0  # moving towards its rest position
    assert ev["scan_done"] <= ev["return_start"] < min(stamps) and max(stamps) < ev["done"]
    # the return ends with the stage at rest where the depth frames were taken, lamps off
    assert out["stage_idle"]
    assert station.world.stage.position(out["now"]) == pytest.approx(
        o.depth_stage_position_mm, abs=0.1
    )
    assert not any(lamp.on for lamp in station.world.lamps.values())
    # the phase took the return's time, not the return's and the dark lines' in turn
    back_s = (150.0 - 110.0 + 2.0) / 50.0 + 50.0 / 400.0
    dark_s = LAMP_OFF_SETTLE_S + n / cfg.devices.line_camera.frame_rate_hz
    assert ev["done"] - ev["return_start"] < back_s + 0.25 < back_s + dark_s
    # and they are the dark level: replay's per-pixel dark is the sensor's own
    cam = station.line_camera
    truth = cam.sensor.dark_dn(cam.cfg.dark_dn, cfg.devices.line_camera.integration_ms, 0.0)
    inputs = load_capture(res.mcap_path)
    assert inputs.dark_lines == n
    assert np.sqrt(np.mean((inputs.dark_frame - truth) ** 2)) < 0.5


def test_depth_frames_are_taken_while_the_lamps_warm_up_with_the_stage_at_rest(
    tmp_path: Path,
) -> None:
    data = load_yaml(ONE_HEAD)
    data["storage"]["output_dir"] = str(tmp_path)
    data["devices"]["lights"][0]["warmup_s"] = 3.0
    cfg = parse_station(data, str(ONE_HEAD))
    station = build_station(cfg)
    res, out = _capture(cfg, station, tmp_path)
    ev = out["ev"]
    assert res.outcome.outcome == "completed", res.outcome.reason
    assert ev["lights_on"] < ev["depth_start"] < ev["depth_done"] < ev["lights_on"] + 3.0
    # the scan starts when the warm-up is over, not a depth series after it
    assert ev["lights_on"] + 3.0 <= ev["scan_start"] < ev["lights_on"] + 3.2
    assert res.outcome.depth_frames == cfg.capture.depth_frames


def test_two_heads_take_their_dark_lines_at_the_same_time_during_the_return(
    tmp_path: Path,
) -> None:
    cfg = _cfg(TWO_HEADS, tmp_path)
    station = build_station(cfg)
    spy = _spy(station)
    res, out = _capture(cfg, station, tmp_path)
    assert res.outcome.outcome == "completed", res.outcome.reason
    top, side = station.heads()
    n = cfg.capture.dark_lines
    a, b = out["dark"][top.topic_head], out["dark"][side.topic_head]
    assert len(a) == len(b) == n
    assert min(a) < max(b) and min(b) < max(a)  # the two series overlap in time
    for head, stamps in ((top, a), (side, b)):
        dark = _dark_exposures(spy, head.line_camera.name, stamps)
        assert not any(e.lamps_on for e in dark) and all(e.stage_moving for e in dark)
    ev = out["ev"]
    back_s = (150.0 - 110.0 + 2.0) / 50.0 + 50.0 / 400.0
    assert ev["done"] - ev["return_start"] < back_s + 0.25
    assert out["stage_idle"] and not any(lamp.on for lamp in station.world.lamps.values())


def _wait_for_dark_lines(spy: Spy, camera: str, t_scan_end: list[float], k: int):
    """Until ``camera`` has exposed ``k`` lines after the scan (the dark lines)."""

    async def wait() -> None:
        while (
            not t_scan_end
            or sum(e.camera == camera and e.t0 > t_scan_end[0] for e in spy.lines) < k
        ):
            await asyncio.sleep(0.005)

    return wait()


@pytest.mark.parametrize("config", [ONE_HEAD, TWO_HEADS])
def test_an_interrupt_during_the_overlapped_return_ends_safe(tmp_path: Path, config) -> None:
    cfg = _cfg(config, tmp_path)
    station = build_station(cfg)
    spy = _spy(station)
    cams = [h.line_camera for h in station.heads()]
    scan_end: list[float] = []
    real_move = station.stage.move_to

    async def move_to(target, *a, **kw):  # the return is the move after the scan
        if station.stage is not None and cams[0]._task is None and spy.lines:
            scan_end.append(asyncio.get_running_loop().time())
        return await real_move(target, *a, **kw)

    station.stage.move_to = move_to

    async def main():
        loop = asyncio.get_running_loop()
        task = asyncio.ensure_future(
            capture_async(cfg, "p", tmp_path, process=False, station=station)
        )
        await _wait_for_dark_lines(spy, cams[0].name, scan_end, 5)
        moving_then = station.world.stage.busy(loop.time())
        task.cancel("SIGINT")
        res = await asyncio.wait_for(task, 30.0)
        safe = not station.world.stage.busy(loop.time())
        x = station.world.stage.position(loop.time())
        await asyncio.sleep(1.0)  # stopped, not resuming the return
        still = x == station.world.stage.position(loop.time())
        return res, moving_then, safe and still

    res, moving_then, still = run(main())
    o = res.outcome
    assert moving_then  # the interrupt came during the return's motion, dark lines under way
    assert o.outcome == "aborted" and o.signal == "SIGINT" and o.phase == "return", o.phase
    assert still and not any(lamp.on for lamp in station.world.lamps.values())
    assert all(cam._task is None for cam in cams)  # every camera stopped streaming
    assert inspect_capture(res.mcap_path)["outcome"] == "aborted"
    for head in station.heads():
        assert 0 < len(_dark_stamps(res.mcap_path, head.topic_head)) < cfg.capture.dark_lines


def test_a_stage_fault_during_the_overlapped_return_ends_safe(tmp_path: Path) -> None:
    cfg = _cfg(ONE_HEAD, tmp_path)
    station = build_station(cfg)
    spy = _spy(station)
    cam, stage = station.line_camera, station.stage
    real_move = stage.move_to

    async def move_to(target, *a, **kw):
        if cam._task is None and spy.lines:  # the return (after the scan's lines)
            await real_move(target, speed_mm_s=kw.get("speed_mm_s"), wait=False)
            await asyncio.sleep(0.5)  # under way, the dark lines too
            assert station.world.stage.busy(asyncio.get_running_loop().time())
            raise DeviceFault(stage.name, "encoder error during the return")
        return await real_move(target, *a, **kw)

    stage.move_to = move_to
    res, out = _capture(cfg, station, tmp_path)
    o = res.outcome
    assert o.outcome == "failed" and o.phase == "return" and o.fault_device == stage.name
    assert "encoder error" in o.reason
    assert out["stage_idle"] and not any(lamp.on for lamp in station.world.lamps.values())
    assert cam._task is None
    assert inspect_capture(res.mcap_path)["outcome"] == "failed"
    assert 0 < len(_dark_stamps(res.mcap_path)) < cfg.capture.dark_lines


def _rewrite_with_dark_last(src: Path, dst: Path) -> None:
    """``src`` rewritten in the order recordings had before the overlap: every dark line after
    the return (logged after every other message), everything else as it was."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    dark_topics = {schemas.TOPIC_DARK_LINE, schemas.head_topic(schemas.TOPIC_DARK_LINE, "side")}
    with open(src, "rb") as f:
        reader = make_reader(f)
        msgs = list(reader.iter_messages())
        meta = list(reader.iter_metadata())
        attachments = list(reader.iter_attachments())
    rest = [m for m in msgs if m[1].topic not in dark_topics]
    dark = [m for m in msgs if m[1].topic in dark_topics]
    assert dark and rest
    last = max(m.log_time for _, _, m in rest)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test: old order")
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        for k, (schema, channel, message) in enumerate(rest + dark):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in chan_ids:
                chan_ids[channel.id] = w.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schema_ids.get(schema.id, 0) if schema is not None else 0,
                    dict(channel.metadata),
                )
            t = message.log_time if k < len(rest) else last + 1_000_000 * (k - len(rest) + 1)
            w.add_message(
                chan_ids[channel.id], t, message.data, message.publish_time, message.sequence
            )
        for m in meta:
            w.add_metadata(m.name, dict(m.metadata))
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()


def test_an_old_recording_with_its_dark_lines_after_the_return_replays_the_same(
    tmp_path: Path,
) -> None:
    cfg = _cfg(ONE_HEAD, tmp_path)
    res, _ = _capture(cfg, build_station(cfg), tmp_path)
    assert res.outcome.outcome == "completed", res.outcome.reason
    old = tmp_path / "old-order" / res.mcap_path.name
    old.parent.mkdir()
    _rewrite_with_dark_last(res.mcap_path, old)
    new_inputs, old_inputs = load_capture(res.mcap_path), load_capture(old)
    assert old_inputs.dark_lines == new_inputs.dark_lines == cfg.capture.dark_lines
    for name in ("dark_frame", "cube", "line_positions_mm", "line_timestamps_ns", "line_indices"):
        np.testing.assert_array_equal(getattr(old_inputs, name), getattr(new_inputs, name))
    assert old_inputs.depth_stage_position_mm == new_inputs.depth_stage_position_mm
    np.testing.assert_array_equal(old_inputs.depth.depth_mm, new_inputs.depth.depth_mm)
