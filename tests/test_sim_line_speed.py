"""The simulated line camera's faster render (issue 27 item 2) renders what it rendered before,
up to float32 rounding: each precomputed or fused step against its slow definition (kept here),
and one full-size line of the shipped pushbroom sim against values saved from main at 4bac865
(tests/data/sim_line_main_4bac865.json, written by the same code path there)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.devices import ELECTRONS_PER_DN, NoiseBank, SimLineCamera, sensor_dn
from drivers.sim.world import SimWorld, _line_dirs
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
SAVED = ROOT / "tests" / "data" / "sim_line_main_4bac865.json"


@pytest.fixture(scope="module")
def cam() -> SimLineCamera:
    cfg = load_station(ROOT / "configs" / "pushbroom.sim.yaml")
    world = SimWorld.from_config(cfg)
    for lamp in world.lamps.values():
        lamp.on = True
    return SimLineCamera("line_camera", cfg.devices.line_camera, world)


def _scan_middle(cam: SimLineCamera) -> float:
    world = cam.world
    assert world.stage is not None
    plan = world.config.capture
    t0 = world.stage.move_abs(0.0, plan.scan_start_mm)
    t1 = world.stage.move_abs(t0, plan.scan_end_mm, plan.scan_speed_mm_s, ripple=True)
    return float(t0 + 0.5 * (t1 - t0))


def _dark_reference(sensor, base_dn: float, integration_ms: float, t_s: float) -> np.ndarray:
    """main's definition: offset + DSNU + dark current, then hot pixels on top."""
    factor = 2.0 ** (sensor.temperature_rise_k(t_s) / sensor.dark_doubling_k)
    dark = (
        np.float32(base_dn)
        + sensor.dsnu_dn
        + sensor.dark_rate * np.float32(integration_ms * factor)
    )
    return np.where(sensor.hot, dark + np.float32(sensor.hot_dn), dark).astype(np.float32)


def _sensor_dn_reference(expected, noise, dark_dn, read_noise_dn, max_dn):
    """main's sensor_dn, step by step in float64 (the same noise draw)."""
    sig = np.maximum(expected.astype(np.float64), 0.0)
    draw = noise.draw(sig.shape).astype(np.float64)
    x = sig + np.sqrt(sig / ELECTRONS_PER_DN + read_noise_dn**2) * draw + dark_dn + 0.5
    saturated = float(np.count_nonzero(x >= max_dn + 0.5)) / x.size
    return np.clip(x, 0.0, max_dn + 0.25).astype(np.uint16), saturated


def test_record_is_optics_then_response(cam: SimLineCamera) -> None:
    """One sparse product with the gains folded in = smile/keystone resampling, then gains."""
    s = cam.sensor
    assert s.smile_px != 0 and s.keystone_px != 0  # the shipped sim has both
    image = np.random.default_rng(3).uniform(0, 3000, s.gain.shape).astype(np.float32)
    image[100:140, 200:260] = 0.0  # an edge, where the taps straddle a step
    slow = s.response(s.optics(image))
    fast = s.record(image)
    assert fast.dtype == np.float32 and fast.shape == slow.shape
    np.testing.assert_allclose(fast, slow, rtol=2e-6, atol=2e-3)
    assert np.all(fast[s.dead] == 0.0)
    with pytest.raises(ValueError, match="image shape"):
        s.record(image[:10])


def test_dark_level_equals_main_definition(cam: SimLineCamera) -> None:
    s = cam.sensor
    assert s.hot.any()
    for t in (0.0, 30.0, 900.0):
        np.testing.assert_allclose(
            s.dark_dn(cam.cfg.dark_dn, cam.integration_ms, t),
            _dark_reference(s, cam.cfg.dark_dn, cam.integration_ms, t),
            rtol=0,
            atol=1e-3,
        )


def test_sensor_dn_equals_float64_definition() -> None:
    """float32 in place against float64: the same DN but where a value sits on a rounding edge."""
    rng = np.random.default_rng(5)
    expected = rng.uniform(-5, 4200, (300, 200)).astype(np.float32)
    dark = rng.uniform(30, 40, (300, 200)).astype(np.float32)
    a, sat_a = sensor_dn(expected, NoiseBank(np.random.default_rng(9)), dark, 2.5, 4095)
    b, sat_b = _sensor_dn_reference(expected, NoiseBank(np.random.default_rng(9)), dark, 2.5, 4095)
    diff = np.abs(a.astype(int) - b.astype(int))
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 1e-3 * diff.size
    assert sat_a > 0 and abs(sat_a - sat_b) <= 1e-3


def test_line_directions_are_cached_and_unchanged(cam: SimLineCamera) -> None:
    truth = cam.truth
    optics = truth.optics
    f = optics.focal_length_px
    vv = np.arange(optics.pixels, dtype=float)[:, None, None] + np.array([-0.25, 0.25])[:, None]
    dc = np.stack(
        [
            optics.undistort((vv - optics.principal_point_px) / f),
            np.zeros_like(vv),
            np.ones_like(vv),
        ],
        -1,
    )
    dc /= np.linalg.norm(dc, axis=-1, keepdims=True)
    dirs = _line_dirs(truth, 2, 1)
    np.testing.assert_allclose(dirs, dc @ truth.pose.rotation.T, rtol=0, atol=1e-12)
    assert _line_dirs(truth, 2, 1) is dirs and not dirs.flags.writeable
    assert _line_dirs(truth, 3, 1).shape == (optics.pixels, 3, 1, 3)


def test_full_size_line_matches_main(cam: SimLineCamera) -> None:
    """782 px x 582 bands at mid-scan, fresh world: per-band and per-pixel means of the
    noise-free DN within float32 rounding of main's, the dark level equal, the noisy DN equal
    but for values on a rounding edge (one DN in a few of the 455,124 values)."""
    saved = json.loads(SAVED.read_text())
    cfg = load_station(ROOT / "configs" / "pushbroom.sim.yaml")
    world = SimWorld.from_config(cfg)  # the same seed and noise stream as main's run
    for lamp in world.lamps.values():
        lamp.on = True
    fresh = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    t = _scan_middle(fresh)
    assert t == pytest.approx(saved["t_s"], abs=1e-12)
    e = fresh.expected_dn(t)
    d = fresh.dark_level(t)
    dn, sat = fresh._produce(t)
    assert e.shape == (782, 582)
    np.testing.assert_allclose(
        e.mean(0, dtype=np.float64), saved["expected_dn_band_mean"], rtol=1e-6, atol=1e-4
    )
    np.testing.assert_allclose(
        e.mean(1, dtype=np.float64), saved["expected_dn_pixel_mean"], rtol=1e-6, atol=1e-4
    )
    np.testing.assert_allclose(
        np.asarray(d).mean(0, dtype=np.float64), saved["dark_dn_band_mean"], atol=1e-4
    )
    band_dn = np.asarray(saved["dn_band_mean"])
    flips = np.abs(dn.mean(0, dtype=np.float64) - band_dn) * dn.shape[0]  # DN moved per band
    assert flips.max() <= 3.01 and flips.sum() <= 60
    assert sat == pytest.approx(saved["saturated"], abs=1e-5)


def test_record_of_an_ideal_and_a_small_sensor() -> None:
    """No smile or keystone: the gains only (here none); a small distorted sensor: the taps."""
    from drivers.sim.imperfections import LineSensorModel
    from drivers.sim.settings import LineCameraImperfections

    rng = np.random.default_rng(1)
    image = rng.uniform(0, 100, (40, 16)).astype(np.float32)
    ideal = LineSensorModel.draw(LineCameraImperfections(), 40, 16, rng, ideal=True)
    np.testing.assert_array_equal(ideal.record(image), image)
    real = LineSensorModel.draw(LineCameraImperfections(), 40, 16, rng, band_step_nm=10.0)
    assert real.smile_px != 0
    np.testing.assert_allclose(
        real.record(image), real.response(real.optics(image)), rtol=2e-6, atol=1e-4
    )
