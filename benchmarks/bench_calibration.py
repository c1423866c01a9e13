"""Gauge calibration of the simulated pushbroom station: time and accuracy against the sim truth.

The cube is rendered once at full size (configs/pushbroom.sim.yaml, gauge scene); the depth
frame is re-simulated for each ToF noise level (sigma at 0.7 m; 20 frames averaged, as the
capture does, and single frames for comparison). Figures per noise level: focal-length error (%), depth-to-camera translation
(mm) and rotation (deg) errors, reprojection RMS (u, v) and the depth-to-cube (fusion) RMS as
000_...'s Table 3 measures it (paper: 0.99 px lower plane, 0.77 px upper). The baseline,
measured in the same run, is 000_...'s axis-aligned model fitted to the same data.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks.common import Figure, cpu_seconds
from calibration.model import PushbroomCalibration
from drivers.sim.truth import station_truth
from plantfuse_station.commands.calibrate import calibrate_inputs, gauge_station
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"


def _with(cfg, bands: int | None = None, noise: float | None = None):
    d = cfg.devices
    lc, dep = d.line_camera, d.depth
    if bands is not None:
        lc = lc.model_copy(update={"bands": lc.bands.model_copy(update={"count": bands})})
    if noise is not None:
        dep = dep.model_copy(update={"noise_mm_at_700": noise})
    return cfg.model_copy(
        update={"devices": d.model_copy(update={"line_camera": lc, "depth": dep})}
    )


def _truth(cfg):
    truth = station_truth(cfg)
    cam, dep = truth.line_camera_pose, truth.depth_pose
    return cam, dep, cam.inverse().compose(dep), truth.line_camera_optics.focal_length_px


def _angle(a, b) -> float:
    return float(np.degrees(Rotation.from_matrix(a.T @ b).magnitude()))


def _volume_error(cal, cfg, true_cal) -> tuple[float, float]:
    """Max and RMS (px, u and v pooled) difference between the calibration's and the truth's
    projection of a plant-sized volume (platform x 60..250, y 20..220, z 0..150 mm) seen by the
    depth sensor at the scan start: what fusion would get wrong."""
    x, y, z = np.meshgrid(
        np.linspace(60, 250, 9), np.linspace(20, 220, 9), np.linspace(0, 150, 6), indexing="ij"
    )
    p = cfg.capture.scan_start_mm
    pts = (
        station_truth(cfg)
        .depth_pose.inverse()
        .apply(np.column_stack([x.ravel(), y.ravel() - p, z.ravel()]))
    )
    ps, vs, _ = cal.project(pts, p)
    pt, vt, _ = true_cal.project(pts, p)
    d = np.concatenate([(ps - pt) / true_cal.scan_step_mm, vs - vt])
    return float(np.abs(d).max()), float(np.sqrt(np.mean(d**2)))


def _true_calibration(cfg) -> PushbroomCalibration:
    cam, dep, d2c, f = _truth(cfg)
    lc = cfg.devices.line_camera
    return PushbroomCalibration(
        cfg.station_id,
        f,
        station_truth(cfg).line_camera_optics.principal_point_px,
        cfg.capture.scan_speed_mm_s / lc.frame_rate_hz,
        d2c,
        cam.rotation.T @ np.array([0.0, -1.0, 0.0]),
        lc.pixels,
    )


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: the quick form's two noise levels on 4 bands."""
    base = gauge_station(load_station(CONFIG))
    bands = 4 if smoke else 32 if quick else base.devices.line_camera.bands.count
    quick = quick or smoke
    # (noise sigma at 0.7 m, depth frames averaged): the capture averages 20; one frame shows
    # what the averaging buys
    noises = (
        [(0.0, 20), (1.5, 20)]
        if quick
        else [(0.0, 20), (0.75, 20), (1.5, 20), (3.0, 20), (1.5, 1), (6.0, 1)]
    )
    t0, c0 = time.perf_counter(), cpu_seconds()
    scan = simulate_gauge_capture(_with(base, bands=bands, noise=0.0))
    figs = [
        Figure("sim_gauge_capture_seconds", time.perf_counter() - t0, "s"),
        Figure("sim_gauge_capture_cpu_seconds", cpu_seconds() - c0, "s"),
        Figure("cube_bands", float(bands)),
    ]
    cam_t, dep_t, d2c_t, f_t = _truth(base)
    true_cal = _true_calibration(base)
    for noise, frames in noises:
        cfg = _with(base, bands=bands, noise=noise)
        depth_only = simulate_gauge_capture(_with(base, bands=4, noise=noise), depth_frames=frames)
        scan.depth = depth_only.depth
        tag = f"noise{noise:g}mm" + ("" if frames == 20 else f"_{frames}frame")
        t1, c1 = time.perf_counter(), cpu_seconds()
        fit = calibrate_inputs(scan, cfg)
        seconds, cpu = time.perf_counter() - t1, cpu_seconds() - c1
        cal = fit.calibration
        pp = cal.per_plane
        vmax, vrms = _volume_error(cal, base, true_cal)
        figs += [
            Figure(f"volume_projection_error_max_px_{tag}", vmax, "px"),
            Figure(f"volume_projection_error_rms_px_{tag}", vrms, "px"),
            Figure(f"calibration_seconds_{tag}", seconds, "s"),
            Figure(f"calibration_cpu_seconds_{tag}", cpu, "s"),
            Figure(f"focal_error_pct_{tag}", 100 * abs(cal.focal_length_px / f_t - 1), "%"),
            Figure(
                f"d2c_translation_error_mm_{tag}",
                float(np.linalg.norm(cal.depth_to_camera.translation - d2c_t.translation)),
                "mm",
            ),
            Figure(
                f"d2c_rotation_error_deg_{tag}",
                _angle(cal.depth_to_camera.rotation, d2c_t.rotation),
                "deg",
            ),
            Figure(
                f"depth_pose_error_mm_{tag}",
                float(np.linalg.norm(cal.depth_pose_station.translation - dep_t.translation)),
                "mm",
            ),
            Figure(f"reprojection_rms_u_px_{tag}", cal.rms_u_px, "px"),
            Figure(f"reprojection_rms_v_px_{tag}", cal.rms_v_px, "px"),
            Figure(
                f"fusion_rms_lower_px_{tag}",
                float(np.hypot(pp["lower"]["fusion_rms_u_px"], pp["lower"]["fusion_rms_v_px"])),
                "px",
            ),
            Figure(
                f"fusion_rms_upper_px_{tag}",
                float(np.hypot(pp["upper"]["fusion_rms_u_px"], pp["upper"]["fusion_rms_v_px"])),
                "px",
            ),
        ]
        if noise == 1.5 and frames == 20:
            aa = calibrate_inputs(scan, cfg, model="axis_aligned").calibration
            figs.append(
                Figure(
                    "axis_aligned_volume_projection_error_max_px_noise1.5mm",
                    _volume_error(aa, base, true_cal)[0],
                    "px",
                )
            )
            err_full = np.linalg.norm(cal.depth_to_camera.translation - d2c_t.translation)
            err_aa = np.linalg.norm(aa.depth_to_camera.translation - d2c_t.translation)
            figs += [
                Figure("axis_aligned_d2c_translation_error_mm_noise1.5mm", float(err_aa), "mm"),
                Figure(
                    "axis_aligned_fusion_rms_lower_px_noise1.5mm",
                    float(
                        np.hypot(
                            aa.per_plane["lower"]["fusion_rms_u_px"],
                            aa.per_plane["lower"]["fusion_rms_v_px"],
                        )
                    ),
                    "px",
                ),
                Figure("full_over_axis_aligned_d2c_error_ratio", float(err_full / err_aa), "x"),
                Figure(
                    "fusion_rms_lower_ratio_to_paper_0.99px",
                    float(
                        np.hypot(pp["lower"]["fusion_rms_u_px"], pp["lower"]["fusion_rms_v_px"])
                        / 0.99
                    ),
                    "x",
                ),
                Figure(
                    "fusion_rms_upper_ratio_to_paper_0.77px",
                    float(
                        np.hypot(pp["upper"]["fusion_rms_u_px"], pp["upper"]["fusion_rms_v_px"])
                        / 0.77
                    ),
                    "x",
                ),
            ]
    return figs
