"""``plantfuse calibrate intrinsics --config STATION --camera snapshot|depth|color [--views N]``: an
area camera's intrinsics with lens distortion from a chessboard held in several poses
(:mod:`calibration.intrinsics`, OpenCV's ``calibrateCamera``).

``color`` is an RGB-D sensor's colour camera (``depth`` on an RGB-D station is the same camera:
its depth is registered to colour); its target views are taken with the colour auto-exposure
(:mod:`plantfuse_station.acquisition.target_capture`). Its fit is stored as the file's ``depth``
entry, the one the snapshot registration undistorts the RGB-D frames through (without it: the
factory calibration the sensor reports with every frame).

The target is ``calibration.target_squares`` x ``target_square_mm``. A simulated station places
it itself; on a real station the operator holds it in each pose and presses Enter. The last
``--held-out`` views that show the board are not fitted: their reprojection RMS with only the
board pose solved is what the calibration predicts for images it has not seen. The result is
written into ``<station_id>.intrinsics.json`` in the calibration folder (``--out``), keeping the
other cameras' entries; a fit whose held-out RMS exceeds ``calibration.max_rms_px`` goes to
``*.rejected.json`` and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from plantfuse_station.exit_codes import Exit
from plantfuse_station.config import ConfigError, load_station

EXIT_ERROR = 1
EXIT_REJECTED = 2


def register(sub: argparse._SubParsersAction) -> None:
    from plantfuse_station.commands.calibrate import calibrate_group

    text = "fit an area camera's intrinsics and lens distortion from a chessboard in several poses"
    p = calibrate_group(sub).add_parser("intrinsics", help=text, description=text)
    p.add_argument("--config", required=True, help="station file")
    p.add_argument(
        "--camera",
        required=True,
        choices=["snapshot", "depth", "color"],
        help="snapshot: the snapshot camera; depth: the ToF's IR image or the RGB-D's colour image; "
        "color: the RGB-D's colour camera (stored as the depth entry)",
    )
    p.add_argument("--views", type=int, help="target poses (default: calibration.target_views)")
    p.add_argument("--held-out", type=int, default=4, help="views kept out of the fit to check it")
    p.add_argument(
        "--out", help="intrinsics file (default: <calibration folder>/<station_id>.intrinsics.json)"
    )
    p.set_defaults(func=run_intrinsics)


def run_intrinsics(args: argparse.Namespace) -> int:
    from calibration.intrinsics import TargetSpec, calibrate_intrinsics, save_area_intrinsics
    from calibration.model import CalibrationError

    from plantfuse_station import __version__
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_target_holder,
    )
    from plantfuse_station.acquisition.target_capture import OperatorHolder, capture_target_views
    from plantfuse_station.geometry import intrinsics_path

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE  # a mistake in the station file or a file it names
    if args.camera == "snapshot" and cfg.devices.snapshot_camera is None:
        print(f"station {cfg.station_id} has no snapshot camera", file=sys.stderr)
        return EXIT_ERROR
    if args.camera == "color" and cfg.devices.depth.kind in ("sim_tof", "kinect_v2"):
        print(
            f"station {cfg.station_id} has a ToF depth sensor ({cfg.devices.depth.kind}): no colour camera; "
            "use --camera depth for its IR image",
            file=sys.stderr,
        )
        return EXIT_ERROR
    entry = (
        "depth" if args.camera == "color" else args.camera
    )  # the RGB-D's depth is registered to colour
    views = int(args.views or cfg.calibration.target_views)
    cols, rows = cfg.calibration.target_squares
    target = TargetSpec((int(cols), int(rows)), float(cfg.calibration.target_square_mm))
    station = build_station(cfg)
    holder = (
        simulated_target_holder(station, args.camera, views)
        if station.world is not None
        else OperatorHolder(views)
    )

    async def go():
        async with station.connected():
            return await capture_target_views(station, holder, args.camera)

    images, reported = run_on_station_clock(cfg, go())
    try:
        fit = calibrate_intrinsics(
            images, target, reported.undistorted(), held_out=max(0, args.held_out)
        )
    except CalibrationError as e:
        print(f"intrinsics calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    out = Path(args.out) if args.out else intrinsics_path(cfg)
    held = fit.held_out_rms_px if fit.held_out_rms_px is not None else fit.rms_px
    rejected = held > cfg.calibration.max_rms_px
    if rejected:
        out = out.with_name(out.stem + ".rejected.json")
    save_area_intrinsics(out, cfg.station_id, entry, fit, target, __version__)
    i = fit.intrinsics
    print(
        json.dumps(
            {
                "camera": args.camera,
                "entry": entry,
                "file": str(out),
                "views": len(fit.views),
                "missed": fit.missed,
                "rms_px": round(fit.rms_px, 4),
                "held_out_rms_px": None
                if fit.held_out_rms_px is None
                else round(fit.held_out_rms_px, 4),
                "fx": round(i.fx, 3),
                "fy": round(i.fy, 3),
                "cx": round(i.cx, 3),
                "cy": round(i.cy, 3),
                "distortion": [round(x, 6) for x in i.distortion],
                "uncertainty": fit.uncertainty,
            }
        )
    )
    if rejected:
        print(
            f"held-out RMS {held:.3f} px exceeds calibration.max_rms_px {cfg.calibration.max_rms_px}: "
            f"not saved as current ({out})",
            file=sys.stderr,
        )
        return EXIT_REJECTED
    return 0
