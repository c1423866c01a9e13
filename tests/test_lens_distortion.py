"""Lens distortion in the simulator (issue 15, part 2) and its correction in the pushbroom gauge fit
(part 4): OpenCV's Brown-Conrady model on the area cameras, across-track radial distortion on the
pushbroom lens; on in the shipped sim configs, off with ``simulation.ideal``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import calibration_truth as truth
from drivers.geometry import LineCameraOptics, PinholeIntrinsics
from drivers.sim.configure import with_simulation
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture
from drivers.sim.truth import station_truth
from drivers.sim.world import SimWorld
from plantfuse_station.commands.calibrate import calibrate_inputs, gauge_station
from drivers.sim.settings import LensImperfections
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]


def test_brown_conrady_is_opencvs_model() -> None:
    intr = PinholeIntrinsics(
        512, 424, 365.2, 365.0, 257.1, 209.6, (0.095, -0.27, 4e-4, -3e-4, 0.09)
    )
    rng = np.random.default_rng(1)
    pts = rng.uniform([-700, -500, 800], [700, 500, 1200], (500, 3))
    ours = intr.project(pts)
    cv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.matrix(), intr.dist_coeffs())
    assert np.abs(ours - cv[:, 0]).max() < 1e-9
    rays = intr.rays_at(ours[:, 0], ours[:, 1])  # the inverse: back to the normalised point
    assert np.abs(rays[:, :2] - pts[:, :2] / pts[:, 2:]).max() < 1e-10
    # a round trip through the file keeps the lens; an ideal camera's file is unchanged
    assert PinholeIntrinsics.from_dict(intr.to_dict()) == intr
    assert "distortion" not in intr.undistorted().to_dict()
    line = LineCameraOptics(782, 2710.0, 388.4, -0.12, 0.01)
    x = np.linspace(-0.15, 0.15, 31)
    assert np.abs(line.undistort(line.distort(x)) - x).max() < 1e-12


def test_shipped_sim_stations_have_real_lenses_and_the_switches_turn_them_off() -> None:
    for name in ("pushbroom.sim.yaml", "snapshot.sim.yaml"):
        cfg = load_station(ROOT / "configs" / name)
        t = station_truth(cfg)
        assert t.depth_intrinsics.has_distortion
        corner = t.depth_intrinsics.project(
            t.depth_intrinsics.undistorted().rays_at(np.array([0.0]), np.array([0.0]))
        )
        shift = float(np.hypot(*(corner[0] - [0.0, 0.0])))
        assert 2.0 < shift < 60.0, shift  # a real lens: pixels at the corner, not a fisheye
        if cfg.devices.line_camera is not None:
            o = t.line_camera_optics
            end = abs(
                o.focal_length_px * (o.distort(391 / o.focal_length_px) - 391 / o.focal_length_px)
            )
            assert 0.3 < end < 2.5, end  # ~1 px at the line's ends
        if cfg.devices.snapshot_camera is not None:
            assert t.snapshot_intrinsics.has_distortion
        ideal = station_truth(with_simulation(cfg, ideal=True))
        assert not ideal.depth_intrinsics.has_distortion
        off = cfg.simulation.imperfections.model_copy(
            update={"lens": LensImperfections(depth=False)}
        )
        one = station_truth(with_simulation(cfg, imperfections=off))
        assert not one.depth_intrinsics.has_distortion
        if cfg.devices.snapshot_camera is not None:  # the other lenses stay as they were
            assert one.snapshot_intrinsics == t.snapshot_intrinsics
        if cfg.devices.line_camera is not None:
            assert one.line_camera_optics == t.line_camera_optics
            assert np.isclose(one.depth_pose.matrix(), t.depth_pose.matrix()).all()


def test_the_depth_sensor_images_through_its_lens() -> None:
    """The rendered depth image is the scene through the distorted lens: unprojected with the
    distortion the sensor reports (its factory calibration), every pixel lands on the surface the
    ray hit; with the pinhole model alone the corners are off by millimetres."""
    cfg = with_simulation(load_station(ROOT / "configs" / "pushbroom.sim.yaml"), scene="gauge")
    world = SimWorld.from_config(cfg)
    t = station_truth(cfg)
    intr, pose = t.depth_intrinsics, t.depth_pose
    out = world.depth_render(pose, intr, 0.0)
    hit = np.isfinite(out["depth_mm"])
    true_cam = pose.inverse().apply(world.carrier_pose(0.0).apply(out["point_platform"][hit]))
    lens = intr.unproject(out["depth_mm"])[hit]
    pinhole = intr.undistorted().unproject(out["depth_mm"])[hit]
    err_lens = np.linalg.norm(lens - true_cam, axis=1)
    err_pin = np.linalg.norm(pinhole - true_cam, axis=1)
    assert np.percentile(err_lens, 99) < 0.05
    assert np.percentile(err_pin, 99) > 2.0, np.percentile(err_pin, 99)


def test_gauge_fit_recovers_the_across_track_distortion() -> None:
    """The pushbroom lens's ~1 px across-track distortion (x2 here) is fitted by the gauge
    calibration: k1 within 25 % of the truth and f within 0.1 %; a pinhole fit of the same
    capture absorbs it into f and c_v and misses f by more."""
    base = gauge_station(load_station(ROOT / "configs" / "pushbroom.sim.yaml"))
    lc = base.devices.line_camera
    lc = lc.model_copy(update={"bands": lc.bands.model_copy(update={"count": 4})})
    cfg = base.model_copy(update={"devices": base.devices.model_copy(update={"line_camera": lc})})
    imp = cfg.simulation.imperfections.model_copy(update={"lens": LensImperfections(scale=2.0)})
    cfg = with_simulation(cfg, imperfections=imp)
    inputs = simulate_gauge_capture(cfg)
    _, f, _ = truth.true_camera(cfg)
    k1 = station_truth(cfg).line_camera_optics.k1
    with_k = calibrate_inputs(inputs, cfg).calibration
    pin = calibrate_inputs(inputs, cfg, distortion=False).calibration
    assert abs(with_k.across_track_distortion[0] / k1 - 1) < 0.25, (
        with_k.across_track_distortion,
        k1,
    )
    assert abs(with_k.focal_length_px / f - 1) <= 1e-3
    assert abs(pin.focal_length_px / f - 1) > abs(with_k.focal_length_px / f - 1)
    assert with_k.rms_v_px < pin.rms_v_px
    assert pin.across_track_distortion == (0.0, 0.0)


@pytest.mark.parametrize("kind", ["line", "area"])
def test_ideal_station_renders_with_ideal_lenses(kind) -> None:
    name = "pushbroom.sim.yaml" if kind == "line" else "snapshot.sim.yaml"
    t = station_truth(with_simulation(load_station(ROOT / "configs" / name), ideal=True))
    if kind == "line":
        assert (t.line_camera_optics.k1, t.line_camera_optics.k2) == (0.0, 0.0)
    else:
        assert not t.snapshot_intrinsics.has_distortion
