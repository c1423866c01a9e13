"""The shipped sim calibration: made by ``plantfuse calibrate gauge`` from configs/pushbroom.sim.yaml.

Regenerating it at full size takes ~30 s on this machine (582 bands); the test regenerates it
with the same geometry and 16 bands (the corners do not depend on the band count) and compares.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

import calibration_truth as truth
from calibration.model import load_calibration
from plantfuse_station.commands.calibrate import calibrate_inputs, gauge_station
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pushbroom.sim.yaml"


def _angle(a, b) -> float:
    return float(np.degrees(Rotation.from_matrix(a.T @ b).magnitude()))


def test_shipped_calibration_is_current_and_accurate():
    cfg = load_station(CONFIG)
    path = cfg.resolve(cfg.processing.calibration)
    shipped = load_calibration(path, cfg.station_id)  # refuses another station's file
    _, f, cv = truth.true_camera(cfg)
    d2c = truth.true_depth_to_camera(cfg)
    assert abs(shipped.focal_length_px / f - 1) < 1e-3
    # 1.4 mm when the rigid depth fit absorbed the ToF's distance error (1.3 mm of it); with the range
    # offset fitted beside the pose (calibration/depth_range.py) and the corners at the cuboid's base
    # left out 0.35 mm, mostly the camera centre's z (0.33 mm); the depth pose 1.10 -> 0.17 mm
    assert np.linalg.norm(shipped.depth_to_camera.translation - d2c.translation) < 0.6
    assert (
        np.linalg.norm(
            shipped.depth_pose_station.translation - truth.true_depth_pose(cfg).translation
        )
        < 0.3
    )
    assert shipped.depth_range_offset_mm < 0 and shipped.uncertainty["depth_range_offset_mm"] > 0
    assert _angle(shipped.depth_to_camera.rotation, d2c.rotation) < 0.1
    assert shipped.rms_u_px <= 0.3 and shipped.rms_v_px <= 0.3
    assert shipped.line_pixels == cfg.devices.line_camera.pixels


def test_regenerated_calibration_matches_the_shipped_file():
    cfg = load_station(CONFIG)
    shipped = load_calibration(cfg.resolve(cfg.processing.calibration), cfg.station_id)
    lc = cfg.devices.line_camera
    fewer = lc.model_copy(update={"bands": lc.bands.model_copy(update={"count": 16})})
    cfg32 = gauge_station(cfg).model_copy(
        update={"devices": cfg.devices.model_copy(update={"line_camera": fewer})}
    )
    cal = calibrate_inputs(simulate_gauge_capture(cfg32), cfg32).calibration
    # keystone (issue 15: 0.5 px at the frame's corners) makes the magnification band-dependent by up to
    # +-0.13 %, and the fit uses the 12 bands of most contrast, which differ between 16 and 582 bands
    assert abs(cal.focal_length_px / shipped.focal_length_px - 1) < 1e-3
    # 0.5 px before the across-track k1 (issue 15) entered the fit: k1 and c_v trade a little more
    # with the band choice (measured 0.66 px: 387.42 at 16 bands, 386.77 shipped; true 387.58)
    assert abs(cal.principal_point_px - shipped.principal_point_px) < 1.0
    # the median recorded step of one capture: 0.2339975 mm in the shipped (daemon) capture, 0.2340000
    # in this one (was < 1e-6 by luck of the draw; 1e-5 mm is 0.004 % of the step)
    assert abs(cal.scan_step_mm - shipped.scan_step_mm) < 1e-5
    # (and the depth-to-camera distance moves with the focal length: 0.1 % of ~700 mm is 0.7 mm)
    assert (
        np.linalg.norm(cal.depth_to_camera.translation - shipped.depth_to_camera.translation) < 0.7
    )
    assert _angle(cal.depth_to_camera.rotation, shipped.depth_to_camera.rotation) < 0.05
    assert (
        abs(cal.rms_v_px - shipped.rms_v_px) < 0.05 and abs(cal.rms_u_px - shipped.rms_u_px) < 0.1
    )


def test_shipped_calibration_projects_like_the_truth_over_the_working_volume():
    """What fusion gets: depth-frame points of a plant-sized volume (platform x 60..250, y 20..220,
    z 0..150 mm) projected by the shipped calibration and by the sim truth."""
    from sim_truth import truth_calibration

    cfg = load_station(CONFIG)
    shipped = load_calibration(cfg.resolve(cfg.processing.calibration), cfg.station_id)
    true = truth_calibration(cfg)
    x, y, z = np.meshgrid(
        np.linspace(60, 250, 9), np.linspace(20, 220, 9), np.linspace(0, 150, 6), indexing="ij"
    )
    p_depth = cfg.capture.scan_start_mm
    station = np.column_stack([x.ravel(), y.ravel() - p_depth, z.ravel()])
    pts = truth.true_depth_pose(cfg).inverse().apply(station)
    # what the ToF sensor measures for them: z-depth with its distance-dependent systematic error
    # (issue 15), corrected by the range offset the calibration measured, as fusion does (depth_points)
    w = cfg.simulation.imperfections.depth
    z = pts[:, 2]
    measured = pts * ((z + w.wiggle_mm * np.sin(2 * np.pi * z / w.wiggle_period_mm)) / z)[:, None]
    ps, vs, _ = shipped.project(shipped.depth_points(measured), p_depth)
    pt, vt, _ = true.project(pts, p_depth)
    du = (ps - pt) / true.scan_step_mm
    dv = vs - vt
    inside = (vt >= 0) & (vt < cfg.devices.line_camera.pixels)
    assert inside.sum() > 200
    # 0.5 px max / 0.25 px RMS with an ideal ToF sensor; its multipath (issue 15) biases the depth of the
    # gauge's corners near the cuboid's base, which no correction here removes yet: 0.73 px max measured
    assert np.abs(du[inside]).max() < 1.0 and np.abs(dv[inside]).max() < 1.0
    assert np.sqrt(np.mean(du[inside] ** 2)) < 0.5 and np.sqrt(np.mean(dv[inside] ** 2)) < 0.5
