"""A spectrograph displacement is applied only where it is larger than its uncertainty: at 60
bands (10 nm per band) the line lamp's lines are narrower than a band and some are blended, so
the smile (0.15 band in truth) cannot be measured; it is reported with its uncertainty and not
applied, while the keystone (0.5 px, measured from the comb) is."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.spectral import _smile_terms, coefficient_covariance, effect
from drivers.sim.timeloop import run
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.commands.calibrate_spectral import describe, measure, record_sources
from plantfuse_station.config import load_yaml, parse_station

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def coarse():
    data = load_yaml(ROOT / "configs" / "pushbroom.sim.yaml")
    data["devices"]["line_camera"]["bands"]["count"] = 60
    cfg = parse_station(data, str(ROOT / "configs" / "pushbroom.sim.yaml"))
    station = build_station(cfg)

    async def go():
        await station.connect()
        try:
            return await record_sources(station, 32)
        finally:
            await station.close()

    frames = run(go())
    return (
        cfg,
        station,
        measure(frames, cfg.station_id, cfg.devices.line_camera.bands.wavelengths(), "test"),
    )


def test_the_smile_below_its_uncertainty_is_not_applied(coarse) -> None:
    cfg, station, cal = coarse
    sm, km = cal.metrics["smile"], cal.metrics["keystone"]
    assert station.line_camera.sensor.smile_px == pytest.approx(
        0.15, abs=0.01
    )  # the truth: 1.5 nm, 10 nm bands
    # measured, but no larger than two of its uncertainties
    assert not sm["significant"] and not sm["applied"]
    assert abs(sm["effect_bands"]) <= 2 * sm["effect_sigma_bands"]
    assert np.any(np.array(sm["measured_coef"]) != 0)
    assert np.all(
        cal.smile_coef == 0
    )  # not applied: the fusion samples the recorded bands as they are
    assert np.all(cal.smile(np.arange(cal.pixels), np.full(cal.pixels, 30)) == 0)
    # the keystone is measured well from the comb and applied
    assert km["significant"] and km["applied"]
    assert km["effect_px"] == pytest.approx(-0.5, abs=0.03) and km["effect_sigma_px"] < 0.02
    text = "\n".join(describe(cal))
    assert "smile:" in text and "NOT significant" in text and "keystone:" in text


def test_a_bias_shared_by_a_lines_samples_is_not_averaged_away() -> None:
    """Each line's centroids share one bias (here +-0.3 band): the textbook covariance shrinks
    with the pixel count, the delete-one-line jackknife does not."""
    rng = np.random.default_rng(3)
    pixels, bands, lines = 500, 100, 6
    v = np.tile(np.arange(pixels), lines)
    b = np.repeat(np.linspace(10, 90, lines), pixels)
    group = np.repeat(np.arange(lines), pixels)
    bias = rng.uniform(-0.3, 0.3, lines)[group]
    vn, bn = (v - (pixels - 1) / 2) / ((pixels - 1) / 2), (b - (bands - 1) / 2) / ((bands - 1) / 2)
    y = 0.2 * vn**2 + bias + rng.normal(0, 0.01, len(v))
    t = _smile_terms(vn, bn)
    coef = np.linalg.lstsq(t, y, rcond=None)[0]
    keep = np.ones(len(y), bool)
    cov = coefficient_covariance(t, y, coef, keep, group)
    naive = coefficient_covariance(
        t, y, coef, keep, np.arange(len(y)) % 97
    )  # "groups" that share nothing
    assert np.trace(cov) > 10 * np.trace(naive)
    e = effect(coef, cov, _smile_terms, pixels, bands, "bands")
    assert e["effect_sigma_bands"] > 0.05
    # two lines cannot tell their bias from the smile: no uncertainty, so not significant
    two = group < 2
    c2 = np.linalg.lstsq(t[two], y[two], rcond=None)[0]
    inf = coefficient_covariance(t[two], y[two], c2, keep[two], group[two])
    e2 = effect(c2, inf, _smile_terms, pixels, bands, "bands")
    assert not e2["significant"] and e2["effect_sigma_bands"] is None
