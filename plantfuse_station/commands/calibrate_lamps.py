"""``plantfuse calibrate lamps --config STATION``: the lamp positions from the reference
hemispheres' images (:mod:`calibration.lamp_pose`), written into the station geometry file with
their provenance.

Snapshot stations: the hemispheres at ``--positions`` rig positions (4 by default, spread over
the rig's heights and across it), each lamp alone, depth averaged over ``--depth-frames``. The
snapshot camera's lens is the intrinsics file's (``plantfuse calibrate intrinsics --camera
snapshot``); its pose in the RGB-D frame starts from the registration camera model (``plantfuse
calibrate registration``) and is refined with the lamp, from the hemispheres' outlines in the
snapshot image (their centres are known in the depth frame), so the lamps are measured in the
RGB-D frame from data and placed in the station frame through the geometry file's RGB-D pose.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from plantfuse_station.config import ConfigError, load_station

EXIT_ERROR = 1
DEFAULT_POSITIONS = "3,24,45,66"
DEFAULT_DEPTH_FRAMES = 5


def register(sub: argparse._SubParsersAction) -> None:
    from plantfuse_station.commands.calibrate import calibrate_group

    text = "measure the lamp positions from the shading of the reference hemispheres"
    p = calibrate_group(sub).add_parser("lamps", help=text, description=text)
    p.add_argument("--config", required=True, help="snapshot station file")
    p.add_argument("--positions", default=DEFAULT_POSITIONS, help="rig positions (comma-separated)")
    p.add_argument("--depth-frames", type=int, default=DEFAULT_DEPTH_FRAMES, help="depth frames averaged per rig position")
    p.add_argument("--hemisphere-diameter-mm", type=float, default=100.0, help="the references' diameter")
    p.add_argument("--geometry", help="geometry file to update (default: beside the calibration)")
    p.add_argument("--dry-run", action="store_true", help="print the positions, change no file")
    p.set_defaults(func=run_lamps)


def run_lamps(args: argparse.Namespace) -> int:
    from calibration.intrinsics import load_area_intrinsics
    from calibration.lamp_pose import fit_lamp_and_pose
    from calibration.model import CalibrationError
    from calibration.provenance import make_provenance
    from drivers.geometry import Pose
    from plantfuse_station import __version__
    from plantfuse_station.acquisition.lamp_capture import capture_hemisphere_views
    from plantfuse_station.acquisition.reference_capture import OperatorRig
    from plantfuse_station.acquisition.station import build_station, run_on_station_clock, simulated_reference_rig
    from plantfuse_station.geometry import LampPosition, geometry_path, intrinsics_path, load_geometry, write_geometry
    from processing.registration.camera_model import CameraModelError, camera_model_from_calibration

    try:
        cfg = load_station(args.config)
        gpath = args.geometry or geometry_path(cfg)
        geo = load_geometry(gpath, cfg.station_id)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return EXIT_ERROR
    if cfg.family != "snapshot":
        print(f"calibrate lamps is for snapshot stations; {cfg.station_id} is {cfg.family!r}", file=sys.stderr)
        return EXIT_ERROR
    try:
        positions = [int(x) for x in str(args.positions).split(",") if x.strip()]
    except ValueError:
        print(f"calibrate lamps: --positions {args.positions!r} is not a comma-separated list of integers", file=sys.stderr)
        return EXIT_ERROR
    if not positions or args.depth_frames < 1:
        print("calibrate lamps: give at least one rig position and one depth frame", file=sys.stderr)
        return EXIT_ERROR
    try:
        cal_path = cfg.resolve(cfg.processing.calibration)
        calibration = json.loads(cal_path.read_text()) if cal_path is not None and cal_path.exists() else None
        model = camera_model_from_calibration(calibration)
        intr = load_area_intrinsics(intrinsics_path(cfg), cfg.station_id).get("snapshot")
    except (CameraModelError, CalibrationError, OSError, ValueError) as e:
        print(f"calibrate lamps: {e}", file=sys.stderr)
        return EXIT_ERROR
    if model is None:
        print("calibrate lamps needs the registration camera model (plantfuse calibrate registration)", file=sys.stderr)
        return EXIT_ERROR
    rvec, tvec = model.pose
    cam_pose = Pose.from_rotvec(np.asarray(rvec, float), np.asarray(tvec, float)).inverse()  # snapshot -> RGB-D
    station = build_station(cfg)
    rig = simulated_reference_rig(station) if station.world is not None else OperatorRig(max(positions) + 1)

    async def go():
        async with station.connected():
            return await capture_hemisphere_views(station, rig, positions, args.hemisphere_diameter_mm / 2,
                                                  args.depth_frames)

    views, report = run_on_station_clock(cfg, go())
    empty = [r["rig_position"] for r in report if r["spheres"] == 0]
    if len(empty) == len(report):
        print(f"calibrate lamps: no hemisphere of {args.hemisphere_diameter_mm:g} mm found in the depth image at any "
              f"rig position ({args.positions}); are the references on the rig?", file=sys.stderr)
        return EXIT_ERROR
    if empty:
        print(f"calibrate lamps: no hemisphere at rig positions {empty}; fitting the others", file=sys.stderr)
    lens = intr or station.snapshot_camera.intrinsics  # type: ignore[union-attr]
    depth_pose = geo.depth_pose()
    names, nominal = geo.lamp_positions(cfg)
    lamps = []
    result = {}
    command = "plantfuse calibrate lamps " + " ".join(sys.argv[3:] if sys.argv[1:3] == ["calibrate", "lamps"] else [])
    for name, start in zip(names, nominal):
        try:
            fit = fit_lamp_and_pose(views[name], lens, cam_pose, depth_pose.inverse().apply(start))
        except (CalibrationError, KeyError) as e:
            print(f"lamp {name}: {e}", file=sys.stderr)
            return EXIT_ERROR
        pos = depth_pose.apply(fit.position)
        figures = {"moved_mm": round(float(np.linalg.norm(pos - start)), 2),
                   "depth_frame_mm": [round(float(x), 2) for x in fit.position], "pixels": fit.pixels,
                   "rms_relative": round(fit.rms_relative, 4), "camera_shift_mm": round(fit.pose_shift_mm, 2),
                   "camera_turn_deg": round(fit.pose_turn_deg, 3), "rig_positions": positions,
                   "depth_frames": args.depth_frames}
        prov = make_provenance(command.strip(), cfg.model_dump_json(), __version__) | {"method": "hemisphere images, "
                               "lamp and snapshot pose fitted together (calibration.lamp_pose)", "fit": figures}
        lamps.append(LampPosition(name=name, position_mm=(float(pos[0]), float(pos[1]), float(pos[2])), provenance=prov))
        result[name] = {"position_mm": [round(float(x), 2) for x in pos]} | figures
    print(json.dumps({"lamps": result, "positions": report}))
    if not args.dry_run:
        write_geometry(geo.model_copy(update={"lamps": lamps}), gpath)
        print(f"lamp positions written to {gpath}")
    return 0
