"""Lamp positions from the reference hemispheres' images (issue 15, part 4), from the shipped
registration camera model and snapshot intrinsics (both fitted from data), never from the station
file's or the sim's poses. The issue's bar is 10 mm: with the snapshot pose held at the
registration model's (~2.6 mm off) the lamp lands 11-12 mm off; ``calibrate lamps`` fits the pose
with the lamp (:mod:`calibration.lamp_pose`) and lands 0.7 mm off at 4 rig positions x 5 depth
frames (``python -m benchmarks lens``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration.intrinsics import load_area_intrinsics
from calibration.lamp_pose import HemisphereView, fit_lamp_and_pose
from calibration.lamps import Sphere, find_spheres, fit_lamp, sphere_samples
from calibration.model import CalibrationError
from drivers.geometry import PinholeIntrinsics, Pose
from drivers.sim.configure import with_simulation
from drivers.sim.scene import white_panel_scene
from drivers.sim.truth import station_truth
from plantfuse_station.acquisition.lamp_capture import capture_hemisphere_views
from plantfuse_station.acquisition.station import (
    build_station,
    run_on_station_clock,
    simulated_reference_rig,
)
from plantfuse_station.commands.calibrate_lamps import DEFAULT_DEPTH_FRAMES, DEFAULT_POSITIONS
from plantfuse_station.config import load_station
from plantfuse_station.geometry import intrinsics_path
from processing.registration.camera_model import camera_model_from_calibration

ROOT = Path(__file__).resolve().parents[1]


def _views(cfg, positions: list[int], depth_frames: int) -> tuple[list[HemisphereView], list[dict]]:
    station = build_station(cfg)
    rig = simulated_reference_rig(station)

    async def go():
        async with station.connected():
            return await capture_hemisphere_views(station, rig, positions, 50.0, depth_frames)

    views, report = run_on_station_clock(cfg, go())
    return views[cfg.devices.lights[0].name], report


def test_lamp_and_snapshot_pose_from_hemispheres_within_10_mm() -> None:
    """What ``calibrate lamps`` does on the realistic sim (its default 4 rig positions, 5 depth
    frames): measured 0.7 mm; the registration pose held: 11.6 mm."""
    cfg = load_station(ROOT / "configs" / "snapshot.sim.yaml")
    cal = json.loads(cfg.resolve(cfg.processing.calibration).read_text())
    rvec, tvec = camera_model_from_calibration(cal).pose
    reg_pose = Pose.from_rotvec(np.asarray(rvec), np.asarray(tvec)).inverse()
    intr = load_area_intrinsics(intrinsics_path(cfg), cfg.station_id)["snapshot"]
    views, report = _views(
        cfg, [int(x) for x in DEFAULT_POSITIONS.split(",")], DEFAULT_DEPTH_FRAMES
    )
    assert all(r["spheres"] == 4 for r in report), report
    truth = station_truth(cfg)  # the scorer's truth
    light = cfg.devices.lights[0]
    true_depth = truth.depth_pose.inverse().apply(truth.lamps[light.name])
    nominal_depth = truth.depth_pose.inverse().apply(np.asarray(light.position_mm, float))
    fit = fit_lamp_and_pose(views, intr, reg_pose, nominal_depth)
    err = float(np.linalg.norm(fit.position - true_depth))
    assert err < 5.0, (err, fit.position - true_depth)  # the bar is 10 mm
    assert err < float(np.linalg.norm(nominal_depth - true_depth))  # better than the tape (8.4 mm)
    assert fit.pose_shift_mm < 10.0 and fit.pose_turn_deg < 1.0
    assert fit.rms_relative < 0.05


def test_lamp_ceiling_with_the_true_snapshot_camera() -> None:
    """Ceiling (the sim's true snapshot pose and lens as inputs, held): the method itself, 2.1 mm
    at these 4 rig positions with 20 depth frames (3.5-4.4 mm with 5)."""
    cfg = load_station(ROOT / "configs" / "snapshot.sim.yaml")
    truth = station_truth(cfg)
    cam_pose = truth.depth_pose.inverse().compose(truth.snapshot_pose)
    views, _ = _views(cfg, [3, 24, 45, 66], 20)
    samples = [
        sphere_samples(v.image, truth.snapshot_intrinsics, cam_pose, v.spheres, v.group)
        for v in views
    ]
    light = cfg.devices.lights[0]
    true_depth = truth.depth_pose.inverse().apply(truth.lamps[light.name])
    fit = fit_lamp(samples, truth.depth_pose.inverse().apply(np.asarray(light.position_mm, float)))
    assert float(np.linalg.norm(fit.position - true_depth)) < 5.0


def test_no_hemisphere_is_a_clear_error() -> None:
    """A rig with no references on it (a flat board): the depth shows no hemisphere, the capture
    reports none, and the fit says so."""
    cfg = with_simulation(load_station(ROOT / "configs" / "snapshot.sim.yaml"), ideal=True)
    station = build_station(cfg)

    class EmptyRig:
        positions = 1

        async def move_to(self, index: int) -> dict:
            station.world.set_scene(white_panel_scene((0.0, 0.0, 0.0), size_mm=300.0))
            return {"index": index}

    async def go():
        async with station.connected():
            return await capture_hemisphere_views(station, EmptyRig(), [0], 50.0, 1)

    views, report = run_on_station_clock(cfg, go())
    assert report[0]["spheres"] == 0
    truth = station_truth(cfg)
    with pytest.raises(CalibrationError, match="no hemisphere was found"):
        fit_lamp_and_pose(
            views[cfg.devices.lights[0].name],
            truth.snapshot_intrinsics,
            truth.depth_pose.inverse().compose(truth.snapshot_pose),
            np.zeros(3),
        )


def test_sphere_and_lamp_on_synthetic_shading() -> None:
    """Noise-free check of the geometry: a sphere in a synthetic depth image is found to 0.1 mm,
    and a lamp shading it (Lambertian, inverse square) is found from a camera beside the depth
    sensor; too few pixels is an error naming the count."""
    intr = PinholeIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    centre = np.array([20.0, -10.0, 700.0])
    r = 50.0
    rays = intr.pixel_rays()
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    b = d @ centre
    disc = b**2 - (centre @ centre - r**2)
    t = b - np.sqrt(np.where(disc > 0, disc, np.nan))
    board_z = centre[2] + 0.0  # the board through the centre (a hemisphere on it)
    z_board = board_z * np.ones(d.shape[:2])
    z_sphere = t * d[..., 2]
    depth = np.where(np.isfinite(z_sphere) & (z_sphere < z_board), z_sphere, z_board)
    spheres = find_spheres(depth, intr, r)
    assert len(spheres) == 1 and np.linalg.norm(spheres[0].centre - centre) < 0.1
    lamp = np.array([300.0, -250.0, 300.0])
    cam = Pose.from_euler_deg((60.0, 0.0, 0.0), (0.0, -4.0, 0.0))
    s0 = sphere_samples(np.ones((240, 320)), intr, cam, spheres, 0)
    v = lamp - s0.points
    s0.intensity = (
        5.0
        * np.clip(np.einsum("ij,ij->i", s0.normals, v), 0, None)
        / np.linalg.norm(v, axis=1) ** 3
    )
    fit = fit_lamp([s0], lamp + [30.0, -20.0, 25.0])
    assert np.linalg.norm(fit.position - lamp) < 1.0
    with pytest.raises(CalibrationError, match="hemisphere pixels"):
        fit_lamp(
            [sphere_samples(np.ones((240, 320)), intr, cam, [Sphere(centre * 9, r, 0.0, 0)], 0)],
            lamp,
        )


def test_hemisphere_clusters_label_one_hemisphere_per_rig_position():
    """The lamp fit's covariance clusters: samples of one rig position within one hemisphere-sized
    cell share a label; another position or another cell is another label."""
    from calibration.lamps import HEMISPHERE_CELL_MM, ShadingSamples, hemisphere_clusters

    c = HEMISPHERE_CELL_MM
    pts = np.array([[10.0, 10.0, 600.0], [40.0, 30.0, 620.0], [10.0 + c, 10.0, 600.0]] * 2)
    s = ShadingSamples(pts, np.zeros_like(pts), np.ones(6), np.array([0, 0, 0, 1, 1, 1]))
    lab = hemisphere_clusters(s)
    assert lab[0] == lab[1] and len({lab[0], lab[2], lab[3], lab[5]}) == 4
