"""Test-only helpers that read the simulation's ground truth (product code never does)."""

from __future__ import annotations

import numpy as np

from calibration.model import PushbroomCalibration
from drivers.geometry import Pose
from drivers.sim.configure import with_simulation
from drivers.sim.truth import station_truth


def truth_calibration(cfg) -> PushbroomCalibration:
    """The exact calibration of a simulated pushbroom station, composed from the sim truth."""
    lc = cfg.devices.line_camera
    truth = station_truth(cfg)
    cam: Pose = truth.line_camera_pose
    depth: Pose = truth.depth_pose
    optics = truth.line_camera_optics
    d2c = cam.inverse().compose(depth)
    m = cam.rotation.T @ np.array([0.0, -1.0, 0.0])
    step = cfg.capture.scan_speed_mm_s / lc.frame_rate_hz
    return PushbroomCalibration(
        cfg.station_id,
        optics.focal_length_px,
        optics.principal_point_px,
        step,
        d2c,
        m,
        lc.pixels,
        camera_pose_station=cam,
        depth_pose_station=depth,
        depth_intrinsics=truth.depth_intrinsics,
        model="truth",
        source="sim truth",
        across_track_distortion=(optics.k1, optics.k2),
    )


def with_scene(cfg, scene: str, **sim_updates):
    return with_simulation(cfg, scene=scene, **sim_updates)
