"""The simulated spectrograph's imperfections (issue 15, part 2) and their calibration and
correction (part 3): smile, keystone, gain and dark non-uniformity, dark current, bad pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.spectral import (
    HG_AR_LINES_NM,
    SpectralCalibration,
    load_spectral_calibration,
    measure_smile,
)
from drivers.sim.configure import with_simulation
from drivers.sim.imperfections import LineSensorModel, source_image, true_keystone_px, true_smile_px
from drivers.sim.timeloop import run
from plantfuse_station.commands.calibrate_spectral import measure, record_sources
from drivers.sim.settings import LineCameraImperfections
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import build_station
from processing.spectral import sample_corrected

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return load_station(ROOT / "configs" / "pushbroom.sim.yaml")


@pytest.fixture(scope="module")
def frames(cfg):
    station = build_station(cfg)

    async def go():
        await station.connect()
        try:
            return await record_sources(station, 16)
        finally:
            await station.close()

    return station, run(go())


@pytest.fixture(scope="module")
def measured(cfg, frames):
    _, fr = frames
    return measure(fr, cfg.station_id, cfg.devices.line_camera.bands.wavelengths(), "test")


def test_the_sim_shows_smile_keystone_and_non_uniformity(cfg, frames) -> None:
    station, fr = frames
    sensor = station.line_camera.sensor
    wl = cfg.devices.line_camera.bands.wavelengths()
    line = fr["hg_ar"] - fr["dark"]
    b546 = int(np.argmin(np.abs(wl - 546.074)))
    win = slice(b546 - 4, b546 + 5)
    centroid = (line[:, win] * np.arange(b546 - 4, b546 + 5)).sum(1) / line[:, win].sum(1)
    # the line's band at the ends of the slit moves by the smile (the sim records band b + 1.5 v^2)
    assert centroid[0] - centroid[391] == pytest.approx(-1.5, abs=0.15)
    assert centroid[-1] - centroid[391] == pytest.approx(-1.5, abs=0.15)
    # gain non-uniformity: the flat frame divided by its smooth profile scatters by ~1 %
    flat = (fr["flat"] - fr["dark"])[:, 300]
    smooth = np.convolve(flat, np.ones(15) / 15, mode="same")
    ratio = (flat / smooth)[20:-20]
    ratio = ratio[np.abs(ratio - 1) < 0.2]  # not the dead pixels
    assert 0.006 < np.std(ratio) < 0.02
    # dark signal non-uniformity, dark current growing with integration time and temperature
    assert 1.0 < np.std(fr["dark"][~sensor.hot]) < 4.0
    d6, d12 = sensor.dark_dn(32.0, 6.0, 0.0), sensor.dark_dn(32.0, 12.0, 0.0)
    assert 0.5 < float(np.mean(d12 - d6)) < 3.0
    later = sensor.dark_dn(32.0, 12.0, 3600.0)
    assert (
        float(np.mean(later - d12)) > 0.3
    )  # the sensor warmed by ~3.5 K: dark current up by ~40 %
    # hot pixels stand out in the dark frame
    assert sensor.hot.sum() >= 1 and np.all(fr["dark"][sensor.hot] > np.median(fr["dark"]) + 200)


def test_ideal_turns_every_imperfection_off(cfg) -> None:
    station = build_station(with_simulation(cfg, ideal=True))
    s = station.line_camera.sensor
    assert s.smile_px == 0 and s.keystone_px == 0 and not s.hot.any() and not s.dead.any()
    assert np.all(s.gain == 1) and np.all(s.dsnu_dn == 0) and np.all(s.dark_rate == 0)


def test_smile_keystone_and_bad_pixels_are_measured(cfg, frames, measured) -> None:
    station, _ = frames
    sensor = station.line_camera.sensor
    pixels, bands = sensor.pixels, sensor.bands
    v = np.arange(pixels)
    for b in (50, bands // 2, bands - 50):
        err = measured.smile(v, np.full(pixels, b)) + true_smile_px(sensor.smile_px, pixels)
        assert np.abs(err).max() < 0.1, (
            b,
            np.abs(err).max(),
        )  # issue 15: within 0.1 px of the truth
    vv, bb = np.meshgrid(v, np.arange(bands), indexing="ij")
    err = measured.keystone(vv, bb) + true_keystone_px(sensor.keystone_px, pixels, bands)
    assert np.abs(err).max() < 0.05
    # 582 bands resolve both: significant, applied, and the uncertainty covers the error
    for name, unit, true in (
        ("smile", "bands", -sensor.smile_px),
        ("keystone", "px", -sensor.keystone_px),
    ):
        m = measured.metrics[name]
        assert m["significant"] and m["applied"], m
        assert abs(m[f"effect_{unit}"] - true) < max(3 * m[f"effect_sigma_{unit}"], 0.02), (name, m)
    truth = set(map(tuple, np.argwhere(sensor.hot | sensor.dead)))
    assert set(map(tuple, measured.bad_pixels)) == truth


def test_the_calibration_file_round_trips_and_refuses_others(cfg, measured, tmp_path) -> None:
    from calibration.model import CalibrationError

    path = measured.save(tmp_path / "s.json")
    back = load_spectral_calibration(
        path, cfg.station_id, pixels=measured.pixels, bands=measured.bands
    )
    assert (
        np.allclose(back.smile_coef, measured.smile_coef)
        and back.created_utc == measured.created_utc
    )
    assert back.age_days() < 1
    with pytest.raises(CalibrationError, match="for station"):
        load_spectral_calibration(path, "elsewhere")
    with pytest.raises(CalibrationError, match="frame"):
        load_spectral_calibration(path, cfg.station_id, pixels=300)
    path.write_text('{"format": "plantfuse-spectral-calibration/1", "pixels": 3}')
    with pytest.raises(CalibrationError, match="missing field"):
        load_spectral_calibration(path)


def test_correction_recovers_the_ideal_spectra() -> None:
    """A synthetic scan through a spectrograph with smile and keystone: sampled with the
    measured displacements, the points' spectra are the ideal ones again."""
    pixels, bands, lines = 200, 120, 6
    wl = np.linspace(400, 1000, bands)
    rng = np.random.default_rng(1)
    settings = LineCameraImperfections(
        prnu=0, dsnu_dn=0, dark_current_dn_per_ms=0, hot_pixel_fraction=0, dead_pixel_fraction=0
    )
    sensor = LineSensorModel.draw(settings, pixels, bands, rng)
    # a smooth scene: spectra varying across the line
    x = np.arange(pixels)[:, None] / pixels
    ideal = (1000 * (1 + 0.5 * np.sin(6 * x)) * (1 + 0.3 * np.cos(wl[None, :] / 80.0))).astype(
        np.float32
    )
    cube = np.stack([sensor.optics(ideal)] * lines)
    cal = SpectralCalibration("t", pixels, bands, np.zeros(6), np.zeros(5), np.zeros((0, 2), int))
    # the measured displacements are the truth's negatives: fit them exactly from the truth
    from calibration.spectral import _keystone_terms, _norm, _smile_terms

    vv, bb = np.meshgrid(np.arange(pixels), np.arange(bands), indexing="ij")
    vn, bn = _norm(vv.ravel(), pixels), _norm(bb.ravel(), bands)
    cal.smile_coef = np.linalg.lstsq(
        _smile_terms(vn, bn), -np.repeat(true_smile_px(1.5, pixels), bands), rcond=None
    )[0]
    cal.keystone_coef = np.linalg.lstsq(
        _keystone_terms(vn, bn), -true_keystone_px(0.5, pixels, bands).ravel(), rcond=None
    )[0]

    def sample(u, v):
        return cube[np.rint(u).astype(int), np.rint(v).astype(int)].astype(np.float32)

    v = np.arange(10, pixels - 10, dtype=float)
    u = np.full(len(v), 2.0)
    raw = sample(u, v)
    fixed = sample_corrected(sample, u, v, pixels, bands, cal.smile, cal.keystone)
    want = ideal[v.astype(int)]
    inner = slice(3, bands - 3)
    raw_err = np.abs(raw - want)[:, inner].max()
    fixed_err = np.abs(fixed - want)[:, inner].max()
    assert fixed_err < 0.1 * raw_err, (raw_err, fixed_err)


def test_line_lamp_source_has_its_lines_where_the_wavelengths_say() -> None:
    wl = np.linspace(400, 1000, 582)
    img = source_image("hg_ar", 50, wl, 2000.0)
    coef, info = measure_smile(img, np.zeros_like(img), wl)
    assert len(info["lines_nm"]) >= 8 and np.abs(coef).max() < 0.02
    assert set(info["lines_nm"]) <= set(HG_AR_LINES_NM)


def test_fusion_applies_the_spectral_calibration(tmp_path, measured) -> None:
    """The fusion stage picks up <calibration folder>/<station_id>.spectral.json and says so."""
    import dataclasses

    from fusion_sim import cached_capture
    from plantfuse_station.stages.pipeline import run_pipeline

    cap = cached_capture("fusion_small.yaml")
    pixels, bands = cap.inputs.cube.shape[1:]
    cal = SpectralCalibration(
        cap.inputs.station.station_id,
        pixels,
        bands,
        np.zeros(6),
        np.zeros(5),
        np.zeros((0, 2), int),
        source="test",
    )
    path = cal.save(tmp_path / "s.json")
    plain = run_pipeline(cap.inputs, tmp_path / "a", ["fusion"])
    assert plain.metrics["fusion_spectral_correction"].startswith("none")
    inputs = dataclasses.replace(
        cap.inputs,
        options=dataclasses.replace(
            cap.inputs.options, spectral_calibration=path, export_cube=False
        ),
    )
    fixed = run_pipeline(inputs, tmp_path / "b", ["fusion"])
    assert fixed.errors == {} and str(path) in fixed.metrics["fusion_spectral_correction"]
    # zero displacements: the same spectra
    a, b = plain.data.clouds[0].spectra, fixed.data.clouds[0].spectra
    assert np.allclose(a, b, atol=1e-3)
