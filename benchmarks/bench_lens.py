"""Lens distortion and the geometric calibrations of issue 15, scored against the sim's truth.

* pushbroom: the gauge fit's across-track k1 against the truth, and the focal-length error with k1
  fitted and with a pinhole fit of the same capture (4 bands; lens x1 and x2);
* area cameras: ``calibrate intrinsics`` on 20 target views (16 fitted, 4 held out) of the snapshot
  camera and of the ToF's IR image: held-out reprojection RMS and how far the fitted camera images
  the true camera's rays (``pixel_map_difference_px``, raw and up to a turn of the camera), with the
  nominal pinhole for comparison;
* lamps (snapshot station): the lamp from the hemispheres' images at ``calibrate lamps``' rig
  positions and depth frames, fitted with the snapshot camera's pose (``calibrate lamps``:
  from the registration model and the intrinsics file); for comparison the same data with the pose
  held at the registration model's and, as a ceiling, at the sim's true pose and lens.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from calibration.intrinsics import (
    TargetSpec,
    calibrate_intrinsics,
    load_area_intrinsics,
    pixel_map_difference_px,
)
from calibration.lamps import fit_lamp
from drivers.geometry import Pose
from drivers.sim.configure import with_simulation
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture
from drivers.sim.truth import station_truth
from calibration.lamp_pose import fit_lamp_and_pose
from plantfuse_station.acquisition.lamp_capture import capture_hemisphere_views, shading_samples
from plantfuse_station.acquisition.station import (
    build_station,
    run_on_station_clock,
    simulated_reference_rig,
    simulated_target_holder,
)
from plantfuse_station.acquisition.target_capture import capture_target_views
from plantfuse_station.commands.calibrate import calibrate_inputs, gauge_station
from plantfuse_station.commands.calibrate_lamps import DEFAULT_DEPTH_FRAMES, DEFAULT_POSITIONS
from drivers.sim.settings import LensImperfections
from plantfuse_station.config import load_station
from plantfuse_station.geometry import intrinsics_path
from processing.registration.camera_model import camera_model_from_calibration

ROOT = Path(__file__).resolve().parents[1]


def _pushbroom(figs: list[Figure], scales: tuple[float, ...] = (1.0, 2.0)) -> None:
    base = gauge_station(load_station(ROOT / "configs" / "pushbroom.sim.yaml"))
    lc = base.devices.line_camera
    lc = lc.model_copy(update={"bands": lc.bands.model_copy(update={"count": 4})})
    base = base.model_copy(update={"devices": base.devices.model_copy(update={"line_camera": lc})})
    for scale in scales:
        imp = base.simulation.imperfections.model_copy(
            update={"lens": LensImperfections(scale=scale)}
        )
        cfg = with_simulation(base, imperfections=imp)
        inputs = simulate_gauge_capture(cfg)
        optics = station_truth(cfg).line_camera_optics
        tag = f"lens_x{scale:g}"
        figs.append(Figure(f"pushbroom_{tag}_true_k1", optics.k1))
        for fit_k1 in (True, False):
            cal = calibrate_inputs(inputs, cfg, distortion=fit_k1).calibration
            name = f"pushbroom_{tag}_{'k1_fit' if fit_k1 else 'pinhole_fit'}"
            figs.append(
                Figure(
                    f"{name}_focal_error",
                    100 * (cal.focal_length_px / optics.focal_length_px - 1),
                    "%",
                )
            )
            figs.append(Figure(f"{name}_rms_v", cal.rms_v_px, "px"))
            if fit_k1:
                figs.append(Figure(f"{name}_k1", cal.across_track_distortion[0]))


def _area(figs: list[Figure], config: str, camera: str, views: int = 20) -> None:
    cfg = load_station(ROOT / "configs" / config)
    station = build_station(cfg)
    holder = simulated_target_holder(station, camera, views)

    async def go():
        await station.connect()
        try:
            return await capture_target_views(station, holder, camera)
        finally:
            await station.make_safe()
            await station.close()

    images, reported = run_on_station_clock(cfg, go())
    target = TargetSpec(tuple(cfg.calibration.target_squares), cfg.calibration.target_square_mm)  # type: ignore[arg-type]
    fit = calibrate_intrinsics(images, target, reported.undistorted(), held_out=max(2, views // 5))
    t = station_truth(cfg)
    true = t.snapshot_intrinsics if camera == "snapshot" else t.depth_intrinsics
    name = "snapshot" if camera == "snapshot" else "tof_ir"
    figs += [
        Figure(f"{name}_views_missed", float(len(fit.missed))),
        Figure(f"{name}_fit_rms", fit.rms_px, "px"),
        Figure(f"{name}_held_out_rms", float(fit.held_out_rms_px or np.nan), "px"),
        Figure(f"{name}_ray_map_error", pixel_map_difference_px(true, fit.intrinsics), "px"),
        Figure(
            f"{name}_ray_map_error_up_to_turn",
            pixel_map_difference_px(true, fit.intrinsics, up_to_rotation=True),
            "px",
        ),
        Figure(
            f"{name}_nominal_pinhole_ray_map_error",
            pixel_map_difference_px(true, reported.undistorted(), up_to_rotation=True),
            "px",
        ),
        Figure(f"{name}_focal_error", 100 * (fit.intrinsics.fx / true.fx - 1), "%"),
    ]


def _lamps(
    figs: list[Figure],
    positions_csv: str = DEFAULT_POSITIONS,
    depth_frames: int = DEFAULT_DEPTH_FRAMES,
) -> None:
    cfg = load_station(ROOT / "configs" / "snapshot.sim.yaml")
    truth = station_truth(cfg)
    cal = json.loads(cfg.resolve(cfg.processing.calibration).read_text())
    rvec, tvec = camera_model_from_calibration(cal).pose  # type: ignore[union-attr]
    reg_pose = Pose.from_rotvec(np.asarray(rvec), np.asarray(tvec)).inverse()
    lens = load_area_intrinsics(intrinsics_path(cfg), cfg.station_id)["snapshot"]
    light = cfg.devices.lights[0]
    true_depth = truth.depth_pose.inverse().apply(truth.lamps[light.name])
    nominal = truth.depth_pose.inverse().apply(np.asarray(light.position_mm, float))
    figs.append(Figure("lamp_nominal_error", float(np.linalg.norm(nominal - true_depth)), "mm"))
    positions = [int(x) for x in positions_csv.split(",")]
    station = build_station(cfg)
    rig = simulated_reference_rig(station)

    async def go():
        async with station.connected():
            return await capture_hemisphere_views(station, rig, positions, 50.0, depth_frames)

    views, _ = run_on_station_clock(cfg, go())
    v = views[light.name]
    # what calibrate lamps does: lamp and snapshot pose fitted together from the registration model
    joint = fit_lamp_and_pose(v, lens, reg_pose, nominal)
    figs.append(
        Figure("lamp_from_data_error", float(np.linalg.norm(joint.position - true_depth)), "mm")
    )
    true_pose = truth.depth_pose.inverse().compose(truth.snapshot_pose)
    figs.append(
        Figure(
            "lamp_from_data_camera_error",
            float(np.linalg.norm(joint.camera_pose.translation - true_pose.translation)),
            "mm",
        )
    )
    # the same data with the camera pose held at the registration model's (the fit before the joint one)
    fixed = fit_lamp(shading_samples(v, reg_pose, lens), nominal)
    figs.append(
        Figure(
            "lamp_registration_pose_error", float(np.linalg.norm(fixed.position - true_depth)), "mm"
        )
    )
    # ceiling: the sim's true snapshot camera pose and lens, held
    ceiling = fit_lamp(shading_samples(v, true_pose, truth.snapshot_intrinsics), nominal)  # type: ignore[arg-type]
    figs.append(
        Figure(
            "lamp_ceiling_true_camera_error",
            float(np.linalg.norm(ceiling.position - true_depth)),
            "mm",
        )
    )


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: one lens scale, 10 target views of the snapshot camera only, the lamp from 2 rig
    positions and 2 depth frames."""
    figs: list[Figure] = []
    if smoke:
        _pushbroom(figs, (1.0,))
        _area(figs, "snapshot.sim.yaml", "snapshot", views=10)
        _lamps(figs, "3,45", 2)
        return figs
    _pushbroom(figs)
    _area(figs, "snapshot.sim.yaml", "snapshot")
    _area(figs, "pushbroom.sim.yaml", "depth")
    if not quick:
        _lamps(figs)
    return figs
