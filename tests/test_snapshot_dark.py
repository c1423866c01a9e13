"""The snapshot capture's own dark (issue 15, part 3): every capture first takes
``capture.dark_frames`` spectral frames with the lamps off, records them on ``/snapshot/dark``,
fails with ``LampsNotDark`` when they see light, and the registration stage subtracts their mean
per pixel and band; the simulated snapshot sensor has a per-pixel dark (DSNU, dark current, hot
pixels) for it to remove; a recording without dark frames is processed with a warning."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import iter_messages, load_capture
from plantfuse_station.stages.pipeline import run_pipeline
from processing.registration.pointcloud import bilinear
from welded_light import WeldedLight

CONFIGS = Path(__file__).resolve().parent / "configs"
TINY = CONFIGS / "faults_snapshot.yaml"  # 40 x 24 x 5 bands, 3 views
REGISTRATION = CONFIGS / "registration_snapshot.yaml"  # big enough to register
DARK = {"dsnu_dn": 2.0, "dark_current_dn_per_ms": 0.1, "hot_pixel_fraction": 0.001}


def station(path: Path, tmp_path: Path, dark=DARK, ideal: bool = False, **capture):
    data = load_yaml(path)
    data["simulation"]["ideal"] = ideal
    data["simulation"]["imperfections"] = {"snapshot_camera": dict(dark)}
    data["capture"].update(capture)
    data["storage"] = {"output_dir": str(tmp_path), "min_free_mb": 1}
    return parse_station(data, str(path))


def test_every_snapshot_capture_records_its_dark_frames_before_the_lamps_go_on(tmp_path) -> None:
    cfg = station(TINY, tmp_path)
    st = build_station(cfg)
    res = run(capture_async(cfg, "p", tmp_path, process=False, station=st))
    o = res.outcome
    assert o.outcome == "completed", o.reason
    assert o.dark_frames == cfg.capture.dark_frames == 8
    msgs = list(
        iter_messages(
            res.mcap_path, {schemas.TOPIC_SNAPSHOT_DARK, schemas.TOPIC_EVENTS, schemas.TOPIC_LIGHTS}
        )
    )
    assert sum(t == schemas.TOPIC_SNAPSHOT_DARK for t, _ in msgs) == 8
    # the lamps are switched on only after the last dark frame
    order = [
        t if t != schemas.TOPIC_LIGHTS else ("on" if json.loads(m.data)["on"] else "off")
        for t, m in msgs
        if t != schemas.TOPIC_EVENTS
    ]
    assert order.index("on") > max(
        i for i, t in enumerate(order) if t == schemas.TOPIC_SNAPSHOT_DARK
    )
    events = [json.loads(m.data) for t, m in msgs if t == schemas.TOPIC_EVENTS]
    names = [e["event"] for e in events]
    assert names.index("dark_frames") < names.index("lights_on") < names.index("view_start")
    ev = events[names.index("dark_frames")]
    assert ev["how"] == "lamps off" and ev["p99_dn"] < ev["limit_dn"]
    # a Foxglove RawImage channel like /snapshot/cube (the schema a viewer decodes it with)
    from mcap.reader import make_reader

    with open(res.mcap_path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chans = {c.topic: c for c in summary.channels.values()}
    for topic in (schemas.TOPIC_SNAPSHOT_DARK, schemas.TOPIC_SNAPSHOT):
        assert chans[topic].message_encoding == "protobuf"
        assert summary.schemas[chans[topic].schema_id].name == "foxglove.RawImage"
    # the file says how many; replay averages them, per pixel and band
    from plantfuse_station.recordings.inspect import format_inspection, inspect_capture

    d = inspect_capture(res.mcap_path)
    assert d["views"]["dark"] == 8 and "8 dark frames" in format_inspection(d)
    inputs = load_capture(res.mcap_path)
    assert inputs.dark_frames == 8 and inputs.dark_frame.shape == inputs.views[
        0
    ].spectral.cube.shape == (24, 40, 5)
    cam = st.snapshot_camera
    truth = cam.dark_dn(
        0.0, cfg.devices.snapshot_camera.integration_ms
    )  # no warm-up here: constant in time
    assert np.std(truth) > 1.5  # DSNU, dark-current spread and hot pixels are on
    err = inputs.dark_frame - truth
    # read noise 1.5 DN / sqrt(8) frames, plus rounding
    assert np.sqrt(np.mean(err**2)) < 0.75 and np.abs(err).max() < 3.5


def test_a_welded_contact_fails_the_snapshot_capture_before_any_view(tmp_path) -> None:
    cfg = station(TINY, tmp_path)
    st = build_station(cfg)
    st.lights[0] = WeldedLight(st.lights[0])
    res = run(capture_async(cfg, "p", tmp_path, process=False, station=st))
    o = res.outcome
    assert o.outcome == "failed" and "LampsNotDark" in o.reason and "sees light" in o.reason, (
        o.reason
    )
    assert st.lights[0].name in o.fault_device and o.phase == "dark"
    assert o.views_recorded == 0 and o.dark_frames == cfg.capture.dark_frames
    # a configured dark level tightens the check; a dark station passes it
    data = load_yaml(TINY)
    data["devices"]["snapshot_camera"]["dark_level_dn"] = 16.0
    data["storage"] = {"output_dir": str(tmp_path), "min_free_mb": 1}
    res = run(capture_async(parse_station(data, str(TINY)), "q", tmp_path, process=False))
    assert res.outcome.outcome == "completed", res.outcome.reason


def test_no_dark_frames_is_what_old_recordings_look_like(tmp_path) -> None:
    cfg = station(TINY, tmp_path, dark_frames=0)
    res = run(capture_async(cfg, "p", tmp_path, process=False))
    assert res.outcome.outcome == "completed" and res.outcome.dark_frames == 0
    assert not list(iter_messages(res.mcap_path, {schemas.TOPIC_SNAPSHOT_DARK}))
    inputs = load_capture(res.mcap_path)
    assert inputs.dark_frame is None and inputs.dark_frames == 0


def test_ideal_sim_has_no_dark_non_uniformity(tmp_path) -> None:
    cfg = station(TINY, tmp_path, ideal=True)
    cam = build_station(cfg).snapshot_camera
    dark = cam.dark_dn(100.0, 25.0)
    assert np.all(dark == cfg.devices.snapshot_camera.dark_dn)
    # and the shipped snapshot sim config has it on
    from plantfuse_station.config import load_station

    shipped = load_station(Path(__file__).resolve().parents[1] / "configs" / "snapshot.sim.yaml")
    imp = shipped.simulation.imperfections.snapshot_camera
    assert not shipped.simulation.ideal and imp.dsnu_dn > 0 and imp.dark_current_dn_per_ms > 0


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("snapdark")
    cfg = station(REGISTRATION, tmp, views=1)
    st = build_station(cfg)
    res = run(capture_async(cfg, "p", tmp, process=False, station=st))
    assert res.outcome.outcome == "completed", res.outcome.reason
    inputs = load_capture(res.mcap_path)
    own = run_pipeline(inputs, tmp / "own", ["registration"])
    old = run_pipeline(
        dataclasses.replace(inputs, dark_frame=None, dark_frames=0), tmp / "old", ["registration"]
    )
    return cfg, st, inputs, own, old


def test_registration_subtracts_the_captures_dark_and_an_old_recording_warns(registered) -> None:
    _, _, _, own, old = registered
    assert not own.errors and not old.errors
    assert own.metrics["registration"]["dark"].startswith("capture's own: mean of 8 dark frames")
    assert not own.warnings.get("registration")
    assert any("no dark frames" in w for w in old.warnings["registration"])
    assert all(c.dark_frame_subtracted and c.dark_subtracted_dn == 0 for c in own.data.clouds)
    assert not any(c.dark_frame_subtracted for c in old.data.clouds)


def test_the_captures_dark_removes_what_a_per_band_dark_leaves(registered) -> None:
    """Per point: the spectra with the capture's dark off are the signal above the sensor's true
    dark to within the dark frames' noise; with a per-band dark level off (the reference model's
    form, what an old recording gets) they keep the DSNU, the dark-current spread and the hot
    pixels."""
    cfg, st, inputs, own, old = registered
    truth = st.snapshot_camera.dark_dn(0.0, cfg.devices.snapshot_camera.integration_ms)
    cloud_own, cloud_old = own.data.clouds[0], old.data.clouds[0]
    rows, cols = cloud_old.grid_index.T
    q = old.data.registrations[0].mapping()[rows, cols].astype(np.float64)
    signal = cloud_old.spectra - bilinear(truth, q)  # the spectra above the true dark
    per_band = np.median(inputs.dark_frame.reshape(-1, inputs.dark_frame.shape[2]), axis=0)
    err_own = cloud_own.spectra - signal
    err_band = (cloud_old.spectra - per_band) - signal
    rms_own, rms_band = np.sqrt(np.mean(err_own**2)), np.sqrt(np.mean(err_band**2))
    assert rms_own < 0.6, rms_own
    assert rms_band > 1.2, rms_band
    assert rms_band > 2.5 * rms_own
