"""The simulated depth sensors' imperfections (issue 15, part 2): temporally correlated and
amplitude-dependent ToF noise, distance-dependent error, multipath, flying pixels; RGB-D
disparity quantisation and holes at edges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim.configure import with_simulation
from drivers.sim.imperfections import DepthNoiseModel
from drivers.sim.settings import DepthImperfections, Imperfections
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import build_station

ROOT = Path(__file__).resolve().parents[1]
OFF = dict(
    temporal_correlation=0.0,
    amplitude_noise=False,
    wiggle_mm=0.0,
    multipath_gain=0.0,
    flying_pixel_probability=0.0,
    disparity_subpixel=0.0,
    edge_hole_probability=0.0,
)


def depth_sensor(name: str, **depth):
    cfg = load_station(ROOT / "configs" / name)
    cfg = with_simulation(
        cfg, imperfections=Imperfections(depth=DepthImperfections(**{**OFF, **depth}))
    )
    station = build_station(cfg)
    for lamp in station.world.lamps.values():
        lamp.on = True
    return station.depth


def averaged_gain(rho: float, n: int) -> float:
    """sqrt of the variance reduction of the mean of n AR(1) samples with correlation rho."""
    factor = (1 + 2 * sum((1 - k / n) * rho**k for k in range(1, n))) / n
    return float(np.sqrt(1 / factor))


@pytest.mark.parametrize("rho", [0.0, 0.6])
def test_averaging_gains_less_than_sqrt_n_by_the_configured_correlation(rho) -> None:
    d = depth_sensor("pushbroom.sim.yaml", temporal_correlation=rho)
    z = d._clean(0.0)["depth_mm"]
    n = 16
    frames = np.stack([d._frame(0.0)["depth"] for _ in range(n)])
    ok = np.isfinite(frames).all(0) & np.isfinite(z)
    single = np.std((frames[0] - z)[ok])
    mean = np.std((frames.mean(0) - z)[ok])
    gain = single / mean
    assert gain == pytest.approx(averaged_gain(rho, n), rel=0.1), (gain, averaged_gain(rho, n))
    if rho:
        assert gain < 0.7 * np.sqrt(n)


def test_tof_noise_grows_where_the_ir_amplitude_is_low() -> None:
    d = depth_sensor("pushbroom.sim.yaml", amplitude_noise=True)
    clean = d._clean(0.0)
    z, amp = clean["depth_mm"], clean["amplitude"]
    err = np.stack([d._frame(0.0)["depth"] - z for _ in range(6)])
    ok = np.isfinite(err).all(0)
    lo, hi = np.percentile(amp[ok], [10, 90])

    def robust_sd(e):
        return 1.4826 * np.median(np.abs(e - np.median(e)))

    dark = robust_sd(err[:, ok & (amp <= lo)])
    bright = robust_sd(err[:, ok & (amp >= hi)])
    assert dark > 1.3 * bright, (dark, bright)


def test_distance_dependent_error_and_multipath_bias_the_depth() -> None:
    model = DepthNoiseModel(
        DepthImperfections(**{**OFF, "wiggle_mm": 1.0, "multipath_gain": 0.2}),
        "tof",
        365.0,
        np.random.default_rng(0),
        1.0,
    )
    # a V-shaped trough (concave toward the camera) in a plane at 700 mm
    x = np.abs(np.arange(101) - 50.0)
    z = np.tile(700.0 + np.clip(400 - 10 * x, 0, None), (60, 1))
    bias = model.systematic(z)
    wiggle = np.sin(2 * np.pi * z / 900.0)
    multipath = bias - wiggle
    assert multipath[:, 50].mean() > 2.0  # the trough's bottom reads farther
    assert np.abs(multipath[:, :5]).max() < 1e-9  # the flat part does not
    assert np.abs(bias[:, :5] - wiggle[:, :5]).max() < 1e-9 and np.abs(wiggle).max() > 0.3


def test_flying_pixels_on_depth_edges_and_rgbd_holes() -> None:
    z = np.full((40, 40), 700.0)
    z[:, 20:] = 800.0
    s = DepthImperfections(**{**OFF, "flying_pixel_probability": 1.0, "edge_hole_probability": 1.0})
    tof = DepthNoiseModel(s, "tof", 365.0, np.random.default_rng(1), 1.0)
    out = tof.edges(z, z.copy())
    between = (out > 705) & (out < 795)
    assert (
        between[:, 19:21].mean() > 0.8 and not between[:, :18].any() and not between[:, 22:].any()
    )
    rgbd = DepthNoiseModel(s, "rgbd", 640.0, np.random.default_rng(1), 1.0)
    holes = np.isnan(rgbd.edges(z, z.copy()))
    assert holes[:, 19:21].all() and not holes[:, :17].any()


def test_rgbd_depth_is_quantised_in_disparity_so_its_step_grows_with_z_squared() -> None:
    s = DepthImperfections(**{**OFF, "disparity_subpixel": 1 / 16, "baseline_mm": 50.0})
    m = DepthNoiseModel(s, "rgbd", 640.0, np.random.default_rng(0), 1.0)
    steps = []
    for z0 in (500.0, 1000.0):
        z = np.linspace(z0, z0 + 20, 2001)
        q = np.unique(np.round(m.quantise(z), 6))
        steps.append(np.median(np.diff(q)))
    assert steps[1] / steps[0] == pytest.approx(4.0, rel=0.15)
    assert steps[0] == pytest.approx(500.0**2 / (640 * 50) / 16, rel=0.1)


def test_ideal_depth_is_the_old_gaussian_sensor() -> None:
    cfg = with_simulation(load_station(ROOT / "configs" / "pushbroom.sim.yaml"), ideal=True)
    d = build_station(cfg).depth
    z = d._clean(0.0)["depth_mm"]
    a, b = d._frame(0.0)["depth"], d._frame(0.0)["depth"]
    ok = np.isfinite(a) & np.isfinite(b)
    assert abs(np.corrcoef((a - z)[ok], (b - z)[ok])[0, 1]) < 0.02  # independent frames
    assert np.all(d.errors.systematic(z) == 0)


def _rng_state(d):
    return (
        d.rng.bit_generator.state,
        d.errors.rng.bit_generator.state,
        None if d.errors._state is None else d.errors._state.copy(),
    )


def _set_rng_state(d, state) -> None:
    d.rng.bit_generator.state, d.errors.rng.bit_generator.state = state[0], state[1]
    d.errors._state = None if state[2] is None else state[2].copy()


@pytest.mark.parametrize(
    "name, depth",
    [
        (
            "pushbroom.sim.yaml",
            dict(
                temporal_correlation=0.5,
                amplitude_noise=True,
                wiggle_mm=2.0,
                multipath_gain=0.2,
                flying_pixel_probability=0.5,
            ),
        ),
        (
            "snapshot.sim.yaml",
            dict(temporal_correlation=0.3, disparity_subpixel=0.125, edge_hole_probability=0.5),
        ),
    ],
)
def test_frames_of_a_still_scene_share_their_noise_free_part_without_changing_a_value(
    name, depth
) -> None:
    """The sigma, bias, depth jumps and out-of-range mask of one clean render are computed once
    for all its frames (the reference rig averages 20 frames per position): every frame equals
    the one computed from scratch with the same random state."""
    d = depth_sensor(name, **depth)
    d._frame(0.0)  # computes and keeps the still part
    assert "still" in d._clean(0.0)
    for _ in range(3):
        state = _rng_state(d)
        kept = d._frame(0.0)
        _set_rng_state(d, state)
        np.testing.assert_array_equal(kept["depth"], _frame_from_scratch(d, d._clean(0.0)))


def _frame_from_scratch(d, clean) -> np.ndarray:
    """One noisy depth frame with every step computed from the clean render (the sensor's
    frame before it kept the still part)."""
    z, cfg, e = clean["depth_mm"], d.cfg, d.errors
    sigma = (
        cfg.noise_mm_at_700
        * (np.nan_to_num(z, nan=700.0) / 700.0) ** 2
        * e.sigma_gain(clean.get("amplitude"))
    )
    noisy = e.quantise(e.edges(z, z + e.systematic(z) + sigma * e.unit_noise(z.shape)))
    invalid = (
        ~np.isfinite(z)
        | (z < cfg.min_range_mm)
        | (z > cfg.max_range_mm)
        | (clean["incidence_deg"] > cfg.max_incidence_deg)
        | (d.rng.random(z.shape) < cfg.dropout_fraction)
    )
    return np.where(invalid, np.nan, noisy).astype(np.float32)
