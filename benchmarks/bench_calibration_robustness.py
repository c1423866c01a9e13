"""Gauge calibration over station variants a lab could build (a small form: a few variants).

Each variant is the small test station (tests/configs/calibration_small.yaml, 8 bands, the
realistic ToF; 400 pixels instead of 300, so the gauge stays in view) with the line camera turned within +-5 deg per axis, raised or lowered within
+-150 mm, a lens within +-10 % of the nominal focal length and a line rate in 20-100 Hz, drawn with
a fixed seed; the gauge is simulated and calibrated (``calibrate_inputs``, what ``calibrate gauge``
runs) and compared with the simulator's truth (a scorer: the calibration never reads it).

Figures: the share of variants that calibrate; the 95th percentile of the focal-length error (%),
of the depth pose's and of the depth-to-camera translation's error (mm); and the share of the
checked quantities (focal length, principal point, camera centre and depth position per axis)
whose error lies inside the reported 95 % interval (1.96 standard uncertainties).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture
from drivers.sim.truth import station_truth
from plantfuse_station.commands.calibrate import calibrate_inputs
from plantfuse_station.config import load_yaml, parse_station

SMALL = Path(__file__).resolve().parents[1] / "tests" / "configs" / "calibration_small.yaml"
VARIANTS = int(os.environ.get("PLANTFUSE_ROBUSTNESS_VARIANTS", "6"))


def variant(rng: np.random.Generator) -> tuple[dict, dict]:
    data = load_yaml(SMALL)
    lc = data["devices"]["line_camera"]
    rx, ry, rz = lc["pose"]["rotation_deg"]
    turn = rng.uniform(-5.0, 5.0, 3)
    lift = float(rng.uniform(-150.0, 150.0))
    lens = float(rng.uniform(0.9, 1.1))
    rate = float(rng.uniform(20.0, 100.0))
    x, y, z = lc["pose"]["position_mm"]
    lc["pose"] = {"position_mm": [x, y, z + lift], "rotation_deg": [rx + turn[0], ry + turn[1], rz + turn[2]]}
    lc["optics"]["focal_length_px"] = lc["optics"]["focal_length_px"] * lens
    lc["frame_rate_hz"] = rate
    # 400 pixels (not the small station's 300): the 240 px gauge stays in view with the camera turned
    # 5 deg across the line (~60 mm at 750 mm) and the shortest lens
    lc["pixels"] = 400
    # a camera pitched 5 deg images the gauge ~65 mm earlier or later along the travel: the scan covers it
    data["devices"]["stage"]["travel_mm"] = [-100.0, 400.0]
    data["capture"]["scan_start_mm"], data["capture"]["scan_end_mm"] = -60.0, 320.0
    lc["optics"]["principal_point_px"] = lc["optics"]["principal_point_px"] + 50.0
    lc["integration_ms"] = min(float(lc["integration_ms"]), 900.0 / rate)
    return data, {"turn_deg": turn.round(2).tolist(), "lift_mm": round(lift, 1), "lens": round(lens, 3),
                  "rate_hz": round(rate, 1)}


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 variants (the form CI can run), ``quick``: 3."""
    rng = np.random.default_rng(24)
    ok, f_err, depth_err, d2c_err, inside, total = 0, [], [], [], 0, 0
    n = 2 if smoke else 3 if quick else VARIANTS
    for k in range(n):
        data, desc = variant(rng)
        cfg = parse_station(data, str(SMALL))
        try:
            cal = calibrate_inputs(simulate_gauge_capture(cfg), cfg).calibration
        except Exception as e:  # a failed variant is a figure, not a crash
            print(f"variant {k} {desc}: FAILED: {e}")
            continue
        ok += 1
        t = station_truth(cfg)
        f_true, cv_true = t.line_camera_optics.focal_length_px, t.line_camera_optics.principal_point_px
        d2c = t.line_camera_pose.inverse().compose(t.depth_pose)
        f_err.append(abs(cal.focal_length_px / f_true - 1) * 100)
        depth_err.append(float(np.linalg.norm(cal.depth_pose_station.translation - t.depth_pose.translation)))
        d2c_err.append(float(np.linalg.norm(cal.depth_to_camera.translation - d2c.translation)))
        u = cal.uncertainty
        errs = np.concatenate([[cal.focal_length_px - f_true, cal.principal_point_px - cv_true],
                               cal.camera_pose_station.translation - t.line_camera_pose.translation,
                               cal.depth_pose_station.translation - t.depth_pose.translation])
        sds = np.concatenate([[u["focal_length_px"], u["principal_point_px"]], u["camera_centre_mm"],
                              u["depth_translation_mm"]])
        inside += int((np.abs(errs) <= 1.96 * sds).sum())
        total += len(errs)
        print(f"variant {k} {desc}: f {f_err[-1]:.3f} %, depth pose {depth_err[-1]:.2f} mm, "
              f"depth->camera {d2c_err[-1]:.2f} mm, |err|/sigma {np.round(np.abs(errs) / sds, 1).tolist()}")

    def p95(a: list[float]) -> float:
        return float(np.percentile(a, 95)) if a else float("nan")

    return [Figure("variants", float(n)),
            Figure("pushbroom_success_fraction", ok / max(n, 1)),
            Figure("focal_length_error_pct_p95", p95(f_err), "%"),
            Figure("depth_pose_error_mm_p95", p95(depth_err), "mm"),
            Figure("depth_to_camera_error_mm_p95", p95(d2c_err), "mm"),
            Figure("coverage_95pct_interval", inside / max(total, 1))]
