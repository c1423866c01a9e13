"""The radiometric workflow (issue 15, part 3): every pushbroom capture records its own dark lines
and fusion subtracts them per pixel and band; ``plantfuse calibrate white`` measures the flat
field from the sim's PTFE panel and fusion divides it out; calibrations carry their provenance
and the preflight warns when one is older than ``calibration.max_age_days``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from calibration.provenance import age_days, make_provenance
from calibration.white import WhiteReference, load_white_reference, measure_white
from drivers.sim.devices import SimLineCamera
from drivers.sim.timeloop import run
from drivers.sim.world import SimWorld
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.acquisition.sequence import calibration_age_warnings
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import iter_messages, load_capture
from processing.radiometry import Radiometry

CONFIGS = Path(__file__).resolve().parent / "configs"
TINY = CONFIGS / "reprocess_pushbroom_tiny.yaml"


def tiny(tmp_path: Path, **line_camera):
    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["devices"]["line_camera"].update(line_camera)
    data["processing"]["calibration"] = str(
        tmp_path / "cal" / "none.json"
    )  # the calibration folder
    return parse_station(data, str(TINY))


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dark")
    cfg = tiny(tmp)
    station = build_station(cfg)
    res = run(capture_async(cfg, "p", tmp, process=False, station=station))
    return cfg, station, res


def test_every_capture_records_its_dark_lines_and_replay_averages_them(captured) -> None:
    cfg, station, res = captured
    assert res.outcome.outcome == "completed", res.outcome.reason
    msgs = list(iter_messages(res.mcap_path, {schemas.TOPIC_DARK_LINE, schemas.TOPIC_EVENTS}))
    assert sum(t == schemas.TOPIC_DARK_LINE for t, _ in msgs) == cfg.capture.dark_lines
    events = [json.loads(m.data) for t, m in msgs if t == schemas.TOPIC_EVENTS]
    names = [e["event"] for e in events]
    assert names.index("lights_off") < names.index("dark_lines") < names.index("done")
    assert [e for e in events if e["event"] == "dark_lines"][0]["how"] == "lamps off"
    inputs = load_capture(res.mcap_path)
    assert inputs.dark_lines == cfg.capture.dark_lines and inputs.dark_frame.shape == (48, 6)
    from plantfuse_station.recordings.inspect import format_inspection, inspect_capture

    d = inspect_capture(res.mcap_path)
    assert d["lines"]["dark"] == cfg.capture.dark_lines and "32 dark lines" in format_inspection(d)
    # the per-pixel dark the sim's sensor has (offset, DSNU, dark current at 12 ms, hot pixels)
    cam = station.line_camera
    truth = cam.sensor.dark_dn(cam.cfg.dark_dn, cfg.devices.line_camera.integration_ms, 0.0)
    err = inputs.dark_frame - truth
    assert np.std(truth) > 1.0  # DSNU and dark-current spread are on
    assert np.sqrt(np.mean(err**2)) < 0.5 and np.abs(err).max() < 2.0


def test_capture_without_dark_lines_is_what_old_recordings_look_like(tmp_path) -> None:
    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["capture"]["dark_lines"] = 0
    cfg = parse_station(data, str(TINY))
    res = run(capture_async(cfg, "p", tmp_path, process=False))
    assert res.outcome.outcome == "completed"
    assert not list(iter_messages(res.mcap_path, {schemas.TOPIC_DARK_LINE}))
    assert load_capture(res.mcap_path).dark_frame is None


def test_shutter_camera_takes_its_dark_with_the_shutter_closed(tmp_path) -> None:
    cfg = tiny(tmp_path, shutter=True)
    station = build_station(cfg)
    res = run(capture_async(cfg, "p", tmp_path, process=False, station=station))
    assert res.outcome.outcome == "completed", res.outcome.reason
    ev = [json.loads(m.data) for _, m in iter_messages(res.mcap_path, {schemas.TOPIC_EVENTS})]
    assert [e for e in ev if e["event"] == "dark_lines"][0]["how"] == "shutter closed"
    assert not station.line_camera.shutter_closed  # opened again


def _lines(cam: SimLineCamera, world: SimWorld, lamps: bool, n: int, t0: float = 1.0) -> np.ndarray:
    for lamp in world.lamps.values():
        lamp.on = lamps
    return np.stack([cam._produce(t0 + k / cam.frame_rate_hz)[0].astype(float) for k in range(n)])


def test_the_captures_dark_removes_what_a_per_band_dark_leaves(tmp_path) -> None:
    """Lit lines minus the capture's per-pixel dark are the sensor's signal to within the noise;
    minus a per-band dark (the reference model's form) they keep the DSNU, the dark-current
    spread and the hot pixels."""
    cfg = tiny(tmp_path)
    world = SimWorld.from_config(cfg)
    world.stage.move_abs(0.0, 115.0)
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    dark = _lines(cam, world, False, 256).mean(0)
    lit = _lines(cam, world, True, 256, t0=6.0).mean(
        0
    )  # many lines: the fixed pattern, not the shot noise
    signal = np.mean([cam.expected_dn(6.0 + k / cam.frame_rate_hz) for k in range(256)], 0)
    per_pixel = lit - dark - signal
    per_band = lit - np.median(dark, 0)[None, :] - signal
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    assert rms(per_pixel) < 0.5 * rms(per_band), (rms(per_pixel), rms(per_band))


def test_radiometry_subtracts_dark_and_divides_gain_at_the_recorded_pixel() -> None:
    rng = np.random.default_rng(0)
    pixels, bands = 40, 5
    signal = rng.uniform(100, 1000, (pixels, bands))
    gain = 1 + 0.02 * rng.standard_normal((pixels, bands))
    dark = 30 + 2 * rng.standard_normal((pixels, bands))
    cube = np.stack([signal * gain + dark] * 3)  # (lines, pixels, bands)
    from processing.fusion import sample_cube

    rad = Radiometry(dark, gain)
    v = np.arange(pixels, dtype=float)
    out = rad.wrap(lambda uu, vv: sample_cube(cube, uu, vv))(np.full(pixels, 1.0), v)
    assert np.allclose(out, signal, rtol=1e-5)
    with pytest.raises(ValueError, match="differ in shape"):
        Radiometry(dark, gain[:, :3])
    with pytest.raises(ValueError, match="positive"):
        Radiometry(None, np.zeros((2, 2)))


def test_fusion_uses_the_captures_dark_and_correction_then_subtracts_none(tmp_path) -> None:
    from fusion_sim import cached_capture
    from plantfuse_station.stages.pipeline import StageOptions, run_pipeline

    cap = cached_capture("fusion_small.yaml")
    plain = run_pipeline(cap.inputs, tmp_path / "a", ["fusion"])
    assert not plain.data.clouds[0].dark_frame_subtracted
    assert any("no dark lines" in w for w in plain.warnings["fusion"])  # an old recording: said
    pixels, bands = cap.inputs.cube.shape[1:]
    dark = np.full((pixels, bands), cap.dark_dn, np.float32)
    inputs = dataclasses.replace(
        cap.inputs, dark_frame=dark, dark_lines=32, options=StageOptions(export_cube=False)
    )
    fixed = run_pipeline(inputs, tmp_path / "b", ["fusion"])
    c = fixed.data.clouds[0]
    assert fixed.errors == {} and "fusion" not in fixed.warnings
    assert c.dark_frame_subtracted and "32 dark lines" in fixed.metrics["fusion_radiometry"]
    assert np.allclose(c.spectra, plain.data.clouds[0].spectra - cap.dark_dn, atol=1e-3)


def test_measure_white_recovers_the_pixel_gain_and_dead_pixels() -> None:
    rng = np.random.default_rng(1)
    pixels, bands = 200, 8
    v = np.linspace(-1, 1, pixels)[:, None]
    light = (
        2000 * (1 - 0.3 * v**2) * np.linspace(0.6, 1.0, bands)[None, :]
    )  # lamps and lens: smooth
    gain = 1 + 0.01 * rng.standard_normal((pixels, bands))
    gain[17, 3] = 0.0  # dead
    dark = 32 + rng.standard_normal((pixels, bands))
    rate, g, dead, m = measure_white(light * gain + dark, dark, 10.0)
    live = gain > 0
    assert dead.tolist() == [[17, 3]] and g[17, 3] == 1.0
    assert (
        np.sqrt(np.mean((g[live] - gain[live]) ** 2)) < 0.003
    )  # a tenth of the variance left (PRNU 1 %)
    assert m["prnu_rms"] == pytest.approx(0.01, abs=0.002)
    assert rate[100, 0] == pytest.approx((light * gain)[100, 0] / 10.0)


def test_calibrate_white_on_the_sim_panel_gives_the_sensors_gain_and_fusion_applies_it(
    tmp_path,
) -> None:
    from plantfuse_station.cli import main

    cfg_path = tmp_path / "station.yaml"
    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["processing"]["calibration"] = "cal/none.json"
    cfg_path.write_text(json.dumps(data))
    assert main(["calibrate", "white", "--config", str(cfg_path)]) == 0
    out = tmp_path / "cal" / "reprocess-tiny.white.npz"
    ref = load_white_reference(out, "reprocess-tiny", 48, 6)
    p = ref.provenance
    assert p["command"].startswith("plantfuse calibrate white") and p["config_digest"].startswith(
        "sha256:"
    )
    assert p["software"] and age_days(p["created_utc"]) < 1
    cfg = parse_station(data, str(cfg_path))
    truth = build_station(cfg).line_camera.sensor.gain
    err = ref.gain - truth / np.median(truth)
    assert np.std(truth) > 0.005 and np.sqrt(np.mean(err**2)) < 0.35 * np.std(truth), (
        np.sqrt(np.mean(err**2)),
        np.std(truth),
    )
    with pytest.raises(Exception, match="not 'other'"):
        load_white_reference(out, "other")


def test_preflight_warns_about_old_calibrations(tmp_path) -> None:
    cfg = tiny(tmp_path)
    cal = tmp_path / "cal"
    assert (
        calibration_age_warnings(cfg) == []
    )  # none there: nothing to say (fusion says what it applied)
    old = make_provenance("test", "{}", "0", created_utc="2020-01-01T00:00:00+00:00")
    WhiteReference(
        cfg.station_id, np.ones((48, 6)), np.ones((48, 6)), np.zeros((0, 2), int), 12.0, 0.99, old
    ).save(cal / f"{cfg.station_id}.white.npz")
    (cal / f"{cfg.station_id}.spectral.json").write_text(
        json.dumps({"created_utc": make_provenance("t", "{}", "0")["created_utc"]})
    )
    w = calibration_age_warnings(cfg)
    assert len(w) == 1 and "white calibration" in w[0] and "max_age_days.white" in w[0]
    assert "plantfuse calibrate white" in w[0]
    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["processing"]["calibration"] = str(cal / "none.json")
    data["calibration"] = {"max_age_days": {"white": 1e6}}
    assert calibration_age_warnings(parse_station(data, str(TINY))) == []
    data["calibration"] = {"max_age_days": {"flat": 3}}
    with pytest.raises(Exception, match="unknown calibration kind"):
        parse_station(data, str(TINY))
    res = run(capture_async(cfg, "p", tmp_path, process=False))
    assert any("older than calibration.max_age_days.white" in x for x in res.outcome.warnings)


def test_keystone_and_smile_hold_with_gain_ripples_and_many_dead_pixels() -> None:
    """1 % pixel gains make ripples on the comb's dark bars and dead pixels dent its slots: the
    slot finder keeps only bright slots and bad pixels are filled from their neighbours first."""
    from drivers.sim.imperfections import (
        LineSensorModel,
        source_image,
        true_keystone_px,
        true_smile_px,
    )
    from plantfuse_station.commands.calibrate_spectral import measure
    from drivers.sim.settings import LineCameraImperfections

    pixels, wl = 160, np.linspace(500.0, 900.0, 401)
    settings = LineCameraImperfections(
        smile_nm=1.5,
        keystone_px=0.5,
        prnu=0.01,
        dead_pixel_fraction=2e-3,
        hot_pixel_fraction=0.0,
        dsnu_dn=0.0,
        dark_current_dn_per_ms=0.0,
    )
    s = LineSensorModel.draw(settings, pixels, len(wl), np.random.default_rng(3), band_step_nm=1.0)
    dark = np.full((pixels, len(wl)), 32.0)
    frames = {
        n: s.response(s.optics(source_image(n, pixels, wl, 2000.0))) + dark
        for n in ("hg_ar", "comb", "flat")
    }
    cal = measure({**frames, "dark": dark}, "x", wl, "test")
    vv, bb = np.meshgrid(np.arange(pixels), np.arange(len(wl)), indexing="ij")
    assert s.dead.sum() > 50 and set(map(tuple, cal.bad_pixels)) == set(
        map(tuple, np.argwhere(s.dead))
    )
    assert (
        np.abs(cal.keystone(vv, bb) + true_keystone_px(s.keystone_px, pixels, len(wl))).max() < 0.05
    )
    v = np.arange(pixels)
    assert (
        np.abs(cal.smile(v, np.full(pixels, 200)) + true_smile_px(s.smile_px, pixels)).max() < 0.1
    )


def test_fusion_replaces_the_white_references_dead_pixels_without_a_spectral_calibration(
    tmp_path,
) -> None:
    from fusion_sim import cached_capture
    from plantfuse_station.stages.pipeline import StageOptions, run_pipeline

    cap = cached_capture("fusion_small.yaml")
    pixels, bands = cap.inputs.cube.shape[1:]
    cube = np.array(cap.inputs.cube)
    cube[:, 80, 5] = 0  # a dead pixel
    dead = np.array([[80, 5]])
    path = WhiteReference(
        cap.inputs.station.station_id,
        np.ones((pixels, bands)),
        np.ones((pixels, bands)),
        dead,
        12.0,
        0.99,
    ).save(tmp_path / "w.npz")
    base = StageOptions(export_cube=False, spectral_calibration=tmp_path / "none.json")
    plain = run_pipeline(
        dataclasses.replace(cap.inputs, cube=cube, options=base), tmp_path / "a", ["fusion"]
    )
    fixed = run_pipeline(
        dataclasses.replace(
            cap.inputs, cube=cube, options=dataclasses.replace(base, white_reference=path)
        ),
        tmp_path / "b",
        ["fusion"],
    )
    a, b = plain.data.clouds[0], fixed.data.clouds[0]
    near = np.abs(a.attributes["v"] - 80) < 1
    assert near.sum() > 10 and "1 dead pixels" in fixed.metrics["fusion_radiometry"]
    ref = run_pipeline(
        dataclasses.replace(cap.inputs, options=base), tmp_path / "c", ["fusion"]
    ).data.clouds[0]
    err_plain = np.abs(a.spectra[near, 5] - ref.spectra[near, 5]).mean()
    err_fixed = np.abs(b.spectra[near, 5] - ref.spectra[near, 5]).mean()
    assert err_fixed < 0.3 * err_plain, (err_plain, err_fixed)
