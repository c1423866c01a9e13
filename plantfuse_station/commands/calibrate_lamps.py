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

Pushbroom stations: at each rig position, one recorded scan per lamp alone (the capture sequence,
``--bands`` bands, ``--depth-frames`` depth frames); the hemispheres from the mean of the
position's depth frames, each hemisphere point read in the scan through the gauge calibration's
pushbroom projection (:mod:`calibration.pushbroom_lamps`), and the lamp fitted to the diffuse
shading (:func:`calibration.lamps.fit_lamp`) in the calibration's station frame, with the
calibration's camera and depth poses held (their error is ~1 mm: it moves the lamp by about as
much, unlike the snapshot camera's pose, whose error the image outline magnifies).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from plantfuse_station.exit_codes import Exit
from plantfuse_station.config import ConfigError, load_station

EXIT_ERROR = 1
DEFAULT_POSITIONS = "3,24,45,66"
DEFAULT_DEPTH_FRAMES = 5
DEFAULT_PUSHBROOM_BANDS = 8


def register(sub: argparse._SubParsersAction) -> None:
    from plantfuse_station.commands.calibrate import calibrate_group

    text = "measure the lamp positions from the shading of the reference hemispheres"
    p = calibrate_group(sub).add_parser("lamps", help=text, description=text)
    p.add_argument("--config", required=True, help="snapshot or pushbroom station file")
    p.add_argument("--positions", default=DEFAULT_POSITIONS, help="rig positions (comma-separated)")
    p.add_argument(
        "--depth-frames",
        type=int,
        default=DEFAULT_DEPTH_FRAMES,
        help="depth frames averaged per rig position",
    )
    p.add_argument(
        "--bands",
        type=int,
        default=DEFAULT_PUSHBROOM_BANDS,
        help="pushbroom: spectral bands read per scan (over the camera's range; their mean is fitted)",
    )
    p.add_argument(
        "--hemisphere-diameter-mm", type=float, default=100.0, help="the references' diameter"
    )
    p.add_argument("--geometry", help="geometry file to update (default: beside the calibration)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print what would be measured and written; measure nothing, change no file",
    )
    p.set_defaults(func=run_lamps)


def _any_hemisphere(report: list[dict], args: argparse.Namespace) -> bool:
    """False (with the error printed) when no rig position showed a hemisphere; names the
    positions that showed none."""
    empty = [r["rig_position"] for r in report if r["spheres"] == 0]
    if len(empty) == len(report):
        print(
            f"calibrate lamps: no hemisphere of {args.hemisphere_diameter_mm:g} mm found in the depth image at any "
            f"rig position ({args.positions}); are the references on the rig?",
            file=sys.stderr,
        )
        return False
    if empty:
        print(
            f"calibrate lamps: no hemisphere at rig positions {empty}; fitting the others",
            file=sys.stderr,
        )
    return True


def _report_and_write(
    lamps: list, result: dict, report: list[dict], geo, gpath, dry_run: bool
) -> int:
    """Print the fitted lamps and the per-position report (one JSON line); write the lamps into the
    geometry file unless ``dry_run``."""
    from plantfuse_station.geometry import write_geometry

    print(json.dumps({"lamps": result, "positions": report}))
    if not dry_run:
        write_geometry(geo.model_copy(update={"lamps": lamps}), gpath)
        print(f"lamp positions written to {gpath}")
    return 0


def run_lamps(args: argparse.Namespace) -> int:
    from plantfuse_station.geometry import geometry_path, load_geometry

    try:
        cfg = load_station(args.config)
        gpath = args.geometry or geometry_path(cfg)
        geo = load_geometry(gpath, cfg.station_id)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE  # a mistake in the station file or a file it names
    positions = _rig_positions(args)
    if positions is None:
        return EXIT_ERROR
    if args.dry_run:
        return _plan(cfg, geo, gpath, positions, args)
    if cfg.family == "pushbroom":
        return _run_pushbroom(args, cfg, geo, gpath, positions)
    if cfg.family != "snapshot":
        print(
            f"calibrate lamps is for snapshot and pushbroom stations; {cfg.station_id} is {cfg.family!r}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    return _run_snapshot(args, cfg, geo, gpath, positions)


def _rig_positions(args: argparse.Namespace) -> list[int] | None:
    """The rig positions of ``--positions`` (None, with the error printed, when they or
    ``--depth-frames`` are unusable)."""
    try:
        positions = [int(x) for x in str(args.positions).split(",") if x.strip()]
    except ValueError:
        print(
            f"calibrate lamps: --positions {args.positions!r} is not a comma-separated list of integers",
            file=sys.stderr,
        )
        return None
    if not positions or args.depth_frames < 1:
        print(
            "calibrate lamps: give at least one rig position and one depth frame", file=sys.stderr
        )
        return None
    return positions


def _snapshot_camera(cfg):
    """The snapshot camera's pose in the RGB-D frame (from the registration camera model) and its
    lens (the intrinsics file's, None if it has none); None, with the error printed, when the
    calibration files do not give them."""
    from calibration.intrinsics import load_area_intrinsics
    from calibration.model import CalibrationError
    from drivers.geometry import Pose
    from plantfuse_station.geometry import intrinsics_path
    from processing.registration.camera_model import CameraModelError, camera_model_from_calibration

    try:
        cal_path = cfg.resolve(cfg.processing.calibration)
        calibration = (
            json.loads(cal_path.read_text()) if cal_path is not None and cal_path.exists() else None
        )
        model = camera_model_from_calibration(calibration)
        intr = load_area_intrinsics(intrinsics_path(cfg), cfg.station_id).get("snapshot")
    except (CameraModelError, CalibrationError, OSError, ValueError) as e:
        print(f"calibrate lamps: {e}", file=sys.stderr)
        return None
    if model is None:
        print(
            "calibrate lamps needs the registration camera model (plantfuse calibrate registration)",
            file=sys.stderr,
        )
        return None
    rvec, tvec = model.pose
    cam_pose = Pose.from_rotvec(
        np.asarray(rvec, float), np.asarray(tvec, float)
    ).inverse()  # snapshot -> RGB-D
    return cam_pose, intr


def _run_snapshot(args: argparse.Namespace, cfg, geo, gpath, positions: list[int]) -> int:
    """The snapshot path (see the module docstring)."""
    from plantfuse_station.acquisition.lamp_capture import capture_hemisphere_views
    from plantfuse_station.acquisition.reference_capture import OperatorRig
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_reference_rig,
    )

    camera = _snapshot_camera(cfg)
    if camera is None:
        return EXIT_ERROR
    cam_pose, intr = camera
    station = build_station(cfg)
    rig = (
        simulated_reference_rig(station)
        if station.world is not None
        else OperatorRig(max(positions) + 1)
    )

    async def go():
        async with station.connected():
            return await capture_hemisphere_views(
                station, rig, positions, args.hemisphere_diameter_mm / 2, args.depth_frames
            )

    views, report = run_on_station_clock(cfg, go())
    if not _any_hemisphere(report, args):
        return EXIT_ERROR
    lens = intr or station.snapshot_camera.intrinsics  # type: ignore[union-attr]
    fitted = _fit_snapshot_lamps(views, lens, cam_pose, cfg, geo, positions, args)
    if fitted is None:
        return EXIT_ERROR
    return _report_and_write(*fitted, report, geo, gpath, args.dry_run)


def _fit_snapshot_lamps(
    views, lens, cam_pose, cfg, geo, positions: list[int], args: argparse.Namespace
) -> tuple[list, dict] | None:
    """Each lamp fitted with the snapshot camera's pose (:func:`calibration.lamp_pose.fit_lamp_and_pose`)
    from its hemisphere views, in the station frame, with its provenance; None (the error printed)
    when a lamp's fit fails."""
    from calibration.lamp_pose import fit_lamp_and_pose
    from calibration.model import CalibrationError
    from calibration.provenance import make_provenance
    from plantfuse_station import __version__
    from plantfuse_station.geometry import LampPosition

    depth_pose = geo.depth_pose()
    names, nominal = geo.lamp_positions(cfg)
    lamps = []
    result = {}
    command = _command_line()
    for name, start in zip(names, nominal):
        try:
            fit = fit_lamp_and_pose(views[name], lens, cam_pose, depth_pose.inverse().apply(start))
        except (CalibrationError, KeyError) as e:
            print(f"lamp {name}: {e}", file=sys.stderr)
            return None
        pos = depth_pose.apply(fit.position)
        figures = {
            "moved_mm": round(float(np.linalg.norm(pos - start)), 2),
            "depth_frame_mm": [round(float(x), 2) for x in fit.position],
            "pixels": fit.pixels,
            "rms_relative": round(fit.rms_relative, 4),
            "camera_shift_mm": round(fit.pose_shift_mm, 2),
            "camera_turn_deg": round(fit.pose_turn_deg, 3),
            "rig_positions": positions,
            "depth_frames": args.depth_frames,
            "position_sigma_depth_frame_mm": _sigma(fit.position_sigma_mm),
        }
        prov = make_provenance(command.strip(), cfg.model_dump_json(), __version__) | {
            "method": "hemisphere images, "
            "lamp and snapshot pose fitted together (calibration.lamp_pose)",
            "fit": figures,
        }
        lamps.append(
            LampPosition(
                name=name,
                position_mm=(float(pos[0]), float(pos[1]), float(pos[2])),
                provenance=prov,
            )
        )
        result[name] = {"position_mm": [round(float(x), 2) for x in pos]} | figures
    return lamps, result


def _plan(cfg, geo, gpath, positions: list[int], args: argparse.Namespace) -> int:
    """The dry run: what the measurement would do, from the files alone."""
    names, nominal = geo.lamp_positions(cfg)
    scans = (
        f"{len(positions) * len(names)} scans ({len(positions)} rig positions x {len(names)} lamps, "
        f"{args.bands} bands)"
        if cfg.family == "pushbroom"
        else f"{len(positions)} rig positions, each lamp alone"
    )
    print(
        f"calibrate lamps (dry run, nothing measured): {cfg.station_id}, {cfg.family}; {scans}, "
        f"{args.depth_frames} depth frames per position, hemispheres {args.hemisphere_diameter_mm:g} mm"
    )
    for name, start in zip(names, nominal):
        print(f"  {name}: now at [{', '.join(f'{x:.1f}' for x in start)}] mm")
    print(f"would write the lamp positions into {gpath}")
    return 0


def _sigma(sd) -> list[float] | None:
    """A lamp's standard uncertainty per axis (mm), rounded; None where the fit could not give it."""
    return None if sd is None else [round(float(x), 3) for x in sd]


def _command_line() -> str:
    return "plantfuse calibrate lamps " + " ".join(
        sys.argv[3:] if sys.argv[1:3] == ["calibrate", "lamps"] else []
    )


def _run_pushbroom(args: argparse.Namespace, cfg, geo, gpath, positions: list[int]) -> int:
    """The pushbroom path (see the module docstring)."""
    from calibration.model import CalibrationError
    from plantfuse_station.acquisition.lamp_capture import capture_pushbroom_hemisphere_scans
    from plantfuse_station.acquisition.reference_capture import OperatorRig
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_reference_rig,
    )

    lcfg = cfg.devices.line_camera
    if lcfg is None:
        print(f"calibrate lamps: station {cfg.station_id} has no line camera", file=sys.stderr)
        return EXIT_ERROR
    if args.bands < 1:
        print(f"calibrate lamps: --bands {args.bands} must be at least 1", file=sys.stderr)
        return EXIT_ERROR
    loaded = _gauge_calibration(cfg)
    if loaded is None:
        return EXIT_ERROR
    calibration, cal_path = loaded
    # few bands and the requested depth frames: each lamp's scan only needs the shading
    bands = lcfg.bands.model_copy(update={"count": min(args.bands, lcfg.bands.count)})
    scan_cfg = cfg.model_copy(
        update={
            "devices": cfg.devices.model_copy(
                update={"line_camera": lcfg.model_copy(update={"bands": bands})}
            ),
            "capture": cfg.capture.model_copy(update={"depth_frames": args.depth_frames}),
        }
    )
    station = build_station(scan_cfg)
    rig = (
        simulated_reference_rig(station)
        if station.world is not None
        else OperatorRig(max(positions) + 1)
    )

    async def go():
        async with station.connected():
            return await capture_pushbroom_hemisphere_scans(
                station, rig, calibration, positions, args.hemisphere_diameter_mm / 2
            )

    try:
        scans, report = run_on_station_clock(scan_cfg, go())
    except (RuntimeError, ValueError, CalibrationError) as e:
        print(f"calibrate lamps: {e}", file=sys.stderr)
        return EXIT_ERROR
    if not _any_hemisphere(report, args):
        return EXIT_ERROR
    fitted = _fit_pushbroom_lamps(
        scans, calibration, str(cal_path), cfg, geo, positions, args, bands.count
    )
    if fitted is None:
        return EXIT_ERROR
    return _report_and_write(*fitted, report, geo, gpath, args.dry_run)


def _gauge_calibration(cfg):
    """The station's gauge calibration and its path; None (the error printed) when it is missing or
    lacks the station poses or the depth intrinsics."""
    from calibration.model import CalibrationError, load_calibration

    try:
        cal_path = cfg.resolve(cfg.processing.calibration)
        if cal_path is None:
            raise CalibrationError("processing.calibration is not set (plantfuse calibrate gauge)")
        calibration = load_calibration(cal_path, cfg.station_id)
    except CalibrationError as e:
        print(f"calibrate lamps needs the station's gauge calibration: {e}", file=sys.stderr)
        return None
    if (
        calibration.depth_pose_station is None
        or calibration.camera_pose_station is None
        or calibration.depth_intrinsics is None
    ):
        print(
            f"calibrate lamps: {cal_path} lacks the station poses or depth intrinsics "
            "(re-run plantfuse calibrate gauge)",
            file=sys.stderr,
        )
        return None
    return calibration, cal_path


def _fit_pushbroom_lamps(
    scans,
    calibration,
    cal_path: str,
    cfg,
    geo,
    positions: list[int],
    args: argparse.Namespace,
    bands: int,
) -> tuple[list, dict] | None:
    """Each lamp fitted to the shading its scans show on the hemispheres
    (:func:`calibration.lamps.fit_lamp`), with its provenance; None (the error printed) when a
    lamp's fit fails."""
    from calibration.lamps import fit_lamp
    from calibration.model import CalibrationError
    from calibration.provenance import make_provenance
    from calibration.pushbroom_lamps import pushbroom_sphere_samples
    from plantfuse_station import __version__
    from plantfuse_station.geometry import LampPosition

    names, nominal = geo.lamp_positions(cfg)
    lamps, result = [], {}
    for name, start in zip(names, nominal):
        try:
            samples = [
                pushbroom_sphere_samples(
                    s.image,
                    s.line_positions_mm,
                    calibration,
                    s.depth_stage_position_mm,
                    s.spheres,
                    s.group,
                )
                for s in scans[name]
            ]
            fit = fit_lamp(samples, start)
        except (CalibrationError, KeyError) as e:
            print(f"lamp {name}: {e}", file=sys.stderr)
            return None
        pos = fit.position
        figures = _pushbroom_figures(fit, start, positions, args.depth_frames, bands)
        prov = make_provenance(_command_line().strip(), cfg.model_dump_json(), __version__) | {
            "method": "pushbroom hemisphere scans, each lamp alone, read through the gauge calibration "
            "(calibration.pushbroom_lamps, calibration.lamps.fit_lamp)",
            "calibration": cal_path,
            "fit": figures,
        }
        lamps.append(
            LampPosition(
                name=name,
                position_mm=(float(pos[0]), float(pos[1]), float(pos[2])),
                provenance=prov,
            )
        )
        result[name] = {"position_mm": [round(float(x), 2) for x in pos]} | figures
    return lamps, result


def _pushbroom_figures(fit, start, positions: list[int], depth_frames: int, bands: int) -> dict:
    """The figures of one pushbroom lamp fit, as the geometry file's provenance and the report keep them."""
    return {
        "moved_mm": round(float(np.linalg.norm(fit.position - start)), 2),
        "samples": fit.samples,
        "position_sigma_mm": _sigma(fit.position_sigma_mm),
        "rms_relative": round(fit.rms_relative, 4),
        "rig_positions": positions,
        "depth_frames": depth_frames,
        "bands": bands,
    }
