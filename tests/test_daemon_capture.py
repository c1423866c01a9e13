"""Integration: full captures on the simulated stations (virtual time), recorded and read back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.timeloop import run
from plantfuse_station.recordings import schemas
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.config import load_station
from plantfuse_station.recordings.inspect import inspect_capture
from plantfuse_station.recordings.replay import (
    average_depth,
    iter_messages,
    load_capture,
    scan_capture,
)
from plantfuse_station.acquisition.station import build_station

CONFIGS = Path(__file__).parent / "configs"


def _record_lines(station):
    """Wrap the sim line camera so the test sees every line it produced, with the true stage
    position at mid-exposure (ground truth for the measured positions); the dark lines taken
    with the lamps off after the scan (their own topic) are not scan lines."""
    cam, world = station.line_camera, station.world
    produced: list[tuple[np.ndarray, float]] = []
    orig = cam._produce

    def produce(t_mid):
        data, sat = orig(t_mid)
        if any(lamp.on for lamp in world.lamps.values()):
            produced.append((data, world.stage_position(t_mid)))
        return data, sat

    cam._produce = produce
    return produced


@pytest.fixture(scope="module")
def pushbroom_capture(tmp_path_factory):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    station = build_station(cfg)
    produced = _record_lines(station)
    out = tmp_path_factory.mktemp("pb")
    events: list[tuple[str, float]] = []

    async def main():
        res = await capture_async(
            cfg,
            "plant-7",
            out,
            process=True,
            station=station,
            progress=lambda p, f, d: events.append((p, f)),
        )
        loop_t = __import__("asyncio").get_running_loop().time()
        return res, station.world.stage.busy(loop_t)

    res, moving = run(main())
    return cfg, station, produced, res, moving, events


def test_pushbroom_capture_completes_and_records_every_line(pushbroom_capture):
    cfg, station, produced, res, moving, events = pushbroom_capture
    o = res.outcome
    assert o.outcome == "completed", o.reason
    assert res.mcap_path.name.startswith("daemon-pb_plant-7_") and res.mcap_path.name.endswith(
        "Z-sim.mcap"
    )  # virtual time
    assert o.lines_lost == 0 and o.lines_late == 0
    assert o.lines_recorded == len(produced)
    assert o.lines_recorded >= cfg.expected_lines()
    # hardware safe afterwards
    assert not any(lamp.on for lamp in station.world.lamps.values())
    assert not moving
    assert events[-1][0] in ("processing", "done") and any(p == "scan" for p, _ in events)


def test_recorded_cube_is_lossless_with_measured_positions(pushbroom_capture):
    cfg, station, produced, res, _, _ = pushbroom_capture
    inputs = load_capture(res.mcap_path)
    assert isinstance(inputs.cube, np.memmap)
    assert not list((res.mcap_path.parent / ".cache").iterdir())  # scratch unlinked once mapped
    assert inputs.cube.shape == (len(produced), 64, 8)
    truth = np.stack([d for d, _ in produced])
    np.testing.assert_array_equal(np.asarray(inputs.cube), truth)
    true_pos = np.array([x for _, x in produced])
    # positions were polled at 20 Hz and interpolated to mid-exposure: within 5 um of the truth
    # during cruise (the run-up acceleration bends the curve between polls)
    err = np.abs(inputs.line_positions_mm - true_pos)
    assert np.median(err) < 0.005 and err.max() < 0.1
    assert np.all(np.diff(inputs.line_positions_mm) > 0)
    assert inputs.line_positions_mm[0] <= cfg.capture.scan_start_mm
    assert inputs.line_positions_mm[-1] >= cfg.capture.scan_end_mm
    assert np.all(np.diff(inputs.line_indices) == 1)
    assert np.all(np.diff(inputs.line_timestamps_ns) > 0)
    # depth averaged over the configured frames, taken with the stage still
    assert inputs.depth is not None and inputs.depth.frames_averaged == cfg.capture.depth_frames
    assert inputs.depth.depth_mm.shape == (53, 64) and inputs.depth.valid_fraction > 0.2
    raw = [
        schemas.decode_raw_image(schemas.RawImage.FromString(m.data))
        for _, m in iter_messages(res.mcap_path, {schemas.TOPIC_DEPTH})
    ]
    assert len(raw) == cfg.capture.depth_frames
    np.testing.assert_array_equal(inputs.depth.depth_mm, average_depth(raw))
    valid = np.isfinite(inputs.depth.depth_mm)
    with np.errstate(all="ignore"), __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("ignore")
        mean = np.nanmean(np.stack(raw), axis=0)
    np.testing.assert_allclose(inputs.depth.depth_mm[valid], mean[valid], rtol=1e-5)
    assert inputs.depth.amplitude is not None
    assert abs(inputs.depth_stage_position_mm - inputs.line_positions_mm[0]) < 2.0
    assert inputs.calibration is None and "no calibration" in inputs.recording.calibration_problem
    assert inputs.station.station_id == "daemon-pb"


def test_depth_comes_before_the_first_line_and_timestamps(pushbroom_capture):
    _, _, _, res, _, _ = pushbroom_capture
    msgs = list(iter_messages(res.mcap_path))
    topics = [t for t, _ in msgs]
    first_line = topics.index(schemas.TOPIC_LINE)
    depth_idx = [k for k, t in enumerate(topics) if t == schemas.TOPIC_DEPTH]
    assert depth_idx and max(depth_idx) < first_line
    for t, m in msgs:
        if t == schemas.TOPIC_LINE:
            img = schemas.RawImage.FromString(m.data)
            dev = schemas.stamp_ns(img.timestamp)
            assert m.publish_time == dev and m.log_time >= dev  # device time vs host receive time
    lights = [json.loads(m.data) for t, m in msgs if t == schemas.TOPIC_LIGHTS]
    assert lights[0]["on"] and not lights[-1]["on"]


def test_metadata_attachments_and_inspect(pushbroom_capture):
    _, _, _, res, _, _ = pushbroom_capture
    lg = scan_capture(res.mcap_path)
    assert lg.complete and not lg.truncated
    assert {"capture", "software", "station_config", "calibration", "devices", "outcome"} <= set(
        lg.metadata
    )
    assert "station_config.json" in lg.attachments
    d = inspect_capture(res.mcap_path)
    assert d["outcome"] == "completed"
    assert d["lines"]["expected"] == 120 and d["lines"]["recorded"] == res.outcome.lines_recorded
    assert d["lines"]["with_position"] == d["lines"]["recorded"]
    topics = {c["topic"] for c in d["channels"]}
    assert {
        schemas.TOPIC_LINE,
        schemas.TOPIC_DEPTH,
        schemas.TOPIC_AMPLITUDE,
        schemas.TOPIC_STAGE,
        schemas.TOPIC_DEPTH_CAL,
        schemas.TOPIC_EVENTS,
        schemas.TOPIC_LIGHTS,
    } <= topics


def test_processing_wrote_preview_and_products_mcap(pushbroom_capture):
    _, _, _, res, _, _ = pushbroom_capture
    assert res.processing_errors == {}
    assert res.products_dir == res.mcap_path.with_suffix("")
    assert res.product_files["preview_rgb"].exists() and res.product_files["preview_depth"].exists()
    import cv2

    rgb = cv2.imread(
        str(res.product_files["preview_rgb"])
    )  # a titled figure of the scan's composite
    assert rgb.shape[0] > 400 and rgb.shape[1] > 500 and rgb.std() > 5
    lg = scan_capture(res.products_mcap)
    assert "preview_rgb.png" in lg.attachments and lg.counts.get("/products/preview_rgb") == 1
    # the products sit on the capture's timeline (its start, on the capture file's clock)
    from mcap.reader import make_reader

    with open(res.products_mcap, "rb") as f:
        stamps = {m.log_time for _, _, m in make_reader(f).iter_messages()}
    assert stamps == {res.outcome.started_ns} and res.outcome.started_ns > 0


def test_snapshot_capture_all_views(tmp_path):
    cfg = load_station(CONFIGS / "daemon_snapshot.yaml")
    station = build_station(cfg)
    shots = []
    orig = station.snapshot_camera._shoot

    def shoot(t, integration_ms):
        cube = orig(t, integration_ms)
        shots.append(cube)
        return cube

    station.snapshot_camera._shoot = shoot
    res = run(capture_async(cfg, "snap-1", tmp_path, process=True, station=station))
    o = res.outcome
    assert o.outcome == "completed", o.reason
    assert o.views_recorded == o.views_expected == 15
    assert not any(lamp.on for lamp in station.world.lamps.values())
    inputs = load_capture(res.mcap_path)
    assert len(inputs.views) == 15
    angles = [v.angle_deg for v in inputs.views]
    np.testing.assert_allclose(angles, np.arange(15) * 24.0, atol=1e-6)
    assert len(shots) == cfg.capture.dark_frames + 15  # the capture's dark frames come first
    for v, shot in zip(inputs.views, shots[cfg.capture.dark_frames :]):
        np.testing.assert_array_equal(v.spectral.cube, shot)  # band-sequential layout is lossless
        assert v.spectral.cube.shape == (26, 48, 25) and v.spectral.wavelengths_nm.shape == (25,)
        assert v.rgbd.color is not None and v.rgbd.color.shape == (36, 64, 3)
        assert v.rgbd.frames_averaged == 3
    assert res.processing_errors == {}
    # one preview sheet of all views each (composite, depth), not a file per view
    assert {k for k in res.product_files if k.startswith("preview")} == {
        "preview_rgb",
        "preview_depth",
    }
    d = inspect_capture(res.mcap_path)
    assert d["views"] == {"expected": 15, "recorded": 15, "dark": cfg.capture.dark_frames}


def test_snapshot_capture_turns_the_holder_through_the_zaber_driver(tmp_path):
    """``rotation.serial: true``: the real Zaber rotary driver turns the simulated holder over
    a pty; every view is taken at its angle (to a microstep) and the holder ends where it began."""
    from drivers.sim.zaber_controller import SimSerialZaberRotation

    cfg = load_station(CONFIGS / "daemon_snapshot.yaml")
    d = cfg.devices
    cfg = cfg.model_copy(
        update={
            "devices": d.model_copy(
                update={"rotation": d.rotation.model_copy(update={"serial": True})}
            )
        }
    )
    station = build_station(cfg)
    assert isinstance(station.rotation, SimSerialZaberRotation)
    res = run(capture_async(cfg, "snap-serial", tmp_path, process=False, station=station))
    o = res.outcome
    assert o.outcome == "completed", o.reason
    assert o.views_recorded == 15
    step = cfg.devices.rotation.deg_per_microstep
    inputs = load_capture(res.mcap_path)
    np.testing.assert_allclose([v.angle_deg for v in inputs.views], np.arange(15) * 24.0, atol=step)
    moves = [line for _, line in station.rotation.controller.received if b"move abs" in line]
    assert len(moves) >= 16  # start, 15 views (the first at the start angle), back to the start
    assert station.world.rotation.position(station.world.rotation.segments[-1].t0) == pytest.approx(
        0.0, abs=step
    )
    assert not any(lamp.on for lamp in station.world.lamps.values())


def test_line_positions_through_the_zaber_driver_are_unbiased(tmp_path):
    """Through the real Zaber driver on its simulated controller (serial), at 42.5 mm/s: the
    lines' measured positions carry no bias from the position polls' time stamps (the middle of
    the round trip read every position 0.56 ms late: 0.024 mm along the scan)."""
    import yaml

    data = yaml.safe_load((CONFIGS / "daemon_pushbroom.yaml").read_text())
    data["devices"]["stage"]["serial"] = True
    data["capture"]["scan_speed_mm_s"] = 42.5
    data["capture"]["scan_end_mm"] = 150.0
    path = tmp_path / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_station(path)
    station = build_station(cfg)
    produced = _record_lines(station)

    async def main():
        return await capture_async(cfg, "plant-7", tmp_path / "out", process=False, station=station)

    res = run(main())
    inputs = load_capture(res.mcap_path)
    true_pos = np.array([x for _, x in produced])
    assert len(inputs.line_positions_mm) == len(true_pos)
    err = inputs.line_positions_mm - true_pos
    assert abs(np.median(err)) < 0.004
    assert np.abs(err).max() < 0.1
