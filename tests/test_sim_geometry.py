"""The simulation's geometry agrees with the camera models: a gauge corner at a known station
position lands on the pixel the model predicts, in the line camera and in the depth sensor."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.sim.world import LineCameraTruth, SimWorld
from sim_truth import truth_calibration, with_scene

DEPTH_STAGE_MM = 0.0


@pytest.fixture(scope="module")
def gauge_world():
    from plantfuse_station.config import load_station
    from conftest import CONFIGS

    cfg = with_scene(load_station(CONFIGS / "pushbroom.sim.yaml"), "gauge")
    world = SimWorld.from_config(cfg)
    for lamp in world.lamps.values():
        lamp.on = True
    return cfg, world


def refine(img: np.ndarray, guess_xy: np.ndarray, half: int) -> np.ndarray:
    img8 = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    pts = np.asarray(guess_xy, np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-3)
    cv2.cornerSubPix(img8, pts, (half, half), (-1, -1), crit)
    return pts.reshape(-1, 2)


@pytest.mark.parametrize("plane,index", [("upper", 40), ("upper", 0), ("lower", 3), ("lower", 200)])
def test_line_camera_corner_lands_where_the_model_predicts(gauge_world, plane, index) -> None:
    cfg, world = gauge_world
    cal = truth_calibration(cfg)
    q = world.scene.gauge_corners[plane][index]  # platform frame
    depth_pose = world.truth.depth_pose
    p_depth = depth_pose.inverse().apply(q - np.array([0.0, DEPTH_STAGE_MM, 0.0]))
    p_star, v, _ = cal.project(p_depth[None], DEPTH_STAGE_MM)
    truth = LineCameraTruth(world.truth.line_camera_pose, world.truth.line_camera_optics)
    step = cal.scan_step_mm
    half_lines = 24
    positions = p_star[0] + step * (np.arange(2 * half_lines + 1) - half_lines)
    patch = np.stack([world.line_radiance(truth, np.array([600.0]), [p])[:, 0] for p in positions])
    found = refine(patch, [v[0], half_lines], 8)[0]
    assert abs(found[0] - v[0]) < 0.15, f"v: found {found[0]:.3f}, model {v[0]:.3f}"
    assert abs(found[1] - half_lines) < 0.15, f"u: found {found[1]:.3f}, model {half_lines}"


@pytest.mark.parametrize("plane,index", [("upper", 40), ("lower", 10), ("lower", 230)])
def test_depth_sensor_corner_lands_where_the_model_predicts(gauge_world, plane, index) -> None:
    cfg, world = gauge_world
    pose, intr = world.truth.depth_pose, world.truth.depth_intrinsics
    q = world.scene.gauge_corners[plane][index]
    predicted = intr.project(pose.inverse().apply(q - np.array([0.0, DEPTH_STAGE_MM, 0.0])))
    out = world.depth_render(pose, intr, 0.0)
    found = refine(out["amplitude"], predicted, 2)[0]
    assert np.hypot(*(found - predicted)) < 0.2, f"found {found}, predicted {predicted}"
    # and the depth at that pixel is the corner's z-depth
    r, c = np.round(predicted[::-1]).astype(int)
    z_true = pose.inverse().apply(q)[2]
    assert abs(out["depth_mm"][r, c] - z_true) < 0.5
