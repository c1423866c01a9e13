"""Ground truth of the simulated gauge capture, for calibration tests and benchmarks only
(product code never reads the sim devices' configured poses)."""

from __future__ import annotations

import numpy as np

from drivers.geometry import Pose
from drivers.sim.truth import station_truth


def true_camera(cfg) -> tuple[Pose, float, float]:
    truth = station_truth(cfg)
    return (
        truth.line_camera_pose,
        truth.line_camera_optics.focal_length_px,
        truth.line_camera_optics.principal_point_px,
    )


def true_depth_pose(cfg) -> Pose:
    return station_truth(cfg).depth_pose


def true_depth_to_camera(cfg) -> Pose:
    cam, _, _ = true_camera(cfg)
    return cam.inverse().compose(true_depth_pose(cfg))


def cube_uv(cfg, points_platform: np.ndarray, line_positions_mm: np.ndarray) -> np.ndarray:
    """True (u, v) of platform points in the scan."""
    pose, f, cv = true_camera(cfg)
    R, C = pose.rotation, pose.translation
    r2 = R[:, 1]
    p_star = (points_platform - C) @ r2 / r2[1]
    x = (points_platform - p_star[:, None] * np.array([0.0, 1.0, 0.0]) - C) @ R
    v = station_truth(cfg).line_camera_optics.v_of(
        x[:, 0] / x[:, 2]
    )  # through the lens's distortion
    u = np.interp(p_star, line_positions_mm, np.arange(len(line_positions_mm)))
    return np.column_stack([u, v])


def depth_rc(cfg, points_platform: np.ndarray, stage_position_mm: float) -> np.ndarray:
    """True (row, col) of platform points in the depth image."""
    pose = true_depth_pose(cfg)
    intr = station_truth(cfg).depth_intrinsics
    s = points_platform - np.array([0.0, stage_position_mm, 0.0])
    x = pose.inverse().apply(s)
    cr = intr.project(x)
    return cr[:, ::-1]
