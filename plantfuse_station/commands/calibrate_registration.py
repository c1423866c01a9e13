"""``plantfuse calibrate registration --config STATION [--target [--views N]] [--from CAPTURE.mcap]
[--out CALIB.json]``: the snapshot station's registration camera model
(:mod:`processing.registration.camera_model`).

Two ways to fit it:

* ``--target`` (recommended): the chessboard target of ``calibrate intrinsics`` held in ``--views``
  poses in front of the snapshot camera, seen at the same time by the RGB-D's colour camera; the
  pose comes from both cameras' corners (:mod:`calibration.camera_pair`, ``stereoCalibrate`` with
  each camera's intrinsics fixed: the calibrated ones from ``<station_id>.intrinsics.json`` where
  ``calibrate intrinsics`` wrote them, else what the cameras report). The board goes near and far
  in turn (at one distance the pair's rotation trades against its translation). A fit whose
  held-out transfer RMS exceeds ``calibration.max_rms_px`` is rejected.
* without it: a multi-view capture of any plant on the holder (or ``--from`` a recorded one);
  every view is registered (001_..., "Multimodal image registration") and one camera model is
  fitted to all of them (:func:`processing.registration.register.consolidate_views`). No object
  is needed, but the fit is poorly constrained for a small, distant plant (rotation trades
  against translation: ~40 mm off on the end-to-end sim). A fit from fewer than ``--min-views``
  registered views is rejected.

The model is written under ``snapshot_registration`` into the station's calibration JSON
(``processing.calibration``, or ``--out``), keeping the file's other keys. A rejected fit goes to
``*.rejected.json`` beside it and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import sys
import time
from pathlib import Path

import numpy as np

from plantfuse_station.exit_codes import Exit
from plantfuse_station.config import ConfigError, load_station

EXIT_ERROR = 1
EXIT_REJECTED = 2


def register(sub: argparse._SubParsersAction) -> None:
    from plantfuse_station.commands.calibrate import calibrate_group

    text = "fit the snapshot camera's pose relative to the RGB-D camera from a multi-view capture"
    p = calibrate_group(sub).add_parser("registration", help=text, description=text)
    p.add_argument("--config", required=True, help="snapshot station file")
    p.add_argument(
        "--target",
        action="store_true",
        help="fit from the chessboard target seen by both cameras (default: a multi-view plant capture)",
    )
    p.add_argument(
        "--views", type=int, help="--target: target poses (default: calibration.target_views)"
    )
    p.add_argument(
        "--held-out", type=int, default=3, help="--target: poses kept out of the fit to check it"
    )
    p.add_argument(
        "--from", dest="from_mcap", help="use this recorded capture instead of capturing"
    )
    p.add_argument(
        "--out", help="calibration JSON to update (default: the station's processing.calibration)"
    )
    p.add_argument(
        "--min-views",
        type=int,
        default=8,
        help="registered views a fit needs to be saved (joint fits over fewer are unreliable)",
    )
    p.add_argument("--work-dir", help="where the capture is recorded (default: beside --out)")
    p.set_defaults(func=run_registration)


def run_registration(args: argparse.Namespace) -> int:
    from calibration.model import CalibrationError

    from plantfuse_station.commands.calibrate import acquire

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE  # a mistake in the station file or a file it names
    if cfg.family != "snapshot":
        print(
            f"calibrate registration is for snapshot stations; {cfg.station_id} is {cfg.family!r}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    out = Path(args.out) if args.out else cfg.resolve(cfg.processing.calibration)
    if out is None:
        print(
            "no --out and no processing.calibration in the station file: where should the model go?",
            file=sys.stderr,
        )
        return EXIT_ERROR
    try:
        existing = _read_existing(out, cfg.station_id)
    except ValueError as e:
        print(e, file=sys.stderr)
        return EXIT_ERROR
    if args.target:
        if args.from_mcap:
            print("--target captures the target; it does not take --from", file=sys.stderr)
            return EXIT_ERROR
        return _run_target(cfg, args, out, existing)
    work = Path(args.work_dir) if args.work_dir else out.parent / f"{out.stem}-registration-capture"
    t0 = time.perf_counter()
    try:
        inputs = acquire(cfg, args.from_mcap, False, work, plant_id="registration")
    except CalibrationError as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    if not inputs.views:
        print("calibration failed: the capture has no snapshot views", file=sys.stderr)
        return EXIT_ERROR
    from plantfuse_station.stages.registration import undistort_views
    from plantfuse_station.stages.stage_files import area_intrinsics

    # the lenses out first, as the registration stage does (its camera model is of pinhole images)
    views, undistorted = undistort_views(inputs.views, area_intrinsics(cfg))
    if undistorted:
        print(f"undistorted: {', '.join(f'{k} ({v})' for k, v in sorted(undistorted.items()))}")
    model, report = fit_camera_model(views)
    source = f"capture {args.from_mcap}" if args.from_mcap else f"capture of {cfg.station_id}"
    where = f" (recorded under {work.resolve()})" if not args.from_mcap else ""
    print(
        f"{report['registered']} of {len(inputs.views)} views registered ({time.perf_counter() - t0:.1f} s){where}"
    )
    for line in report["failed"]:
        print(f"  {line}")
    if model is None:
        print(f"calibration failed: {report['reason']}", file=sys.stderr)
        return EXIT_ERROR
    info = {
        "views": report["registered"],
        "inliers": report["inliers"],
        "ecc": report["ecc"],
        "per_view_spread_px": report["per_view_spread_px"],
        "source": source,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
    model = dataclasses.replace(model, info=info)
    angle = float(np.degrees(np.linalg.norm(model.rvec)))
    print(
        f"snapshot camera in the RGB-D frame: centre {np.round(report['centre_mm'], 1).tolist()} mm, "
        f"rotation {angle:.2f} deg; per-view fits within {report['per_view_spread_px']:.2f} px of it (median)"
    )

    rejection = (
        f"{report['registered']} registered views < --min-views {args.min_views}"
        if report["registered"] < args.min_views
        else None
    )
    return _save_model(out, existing, cfg.station_id, model, rejection)


def _save_model(out: Path, existing: dict, station_id: str, model, rejection: str | None) -> int:
    """Write the camera model into the calibration ``out`` (beside what it already holds); when
    ``rejection`` says why the fit is not good enough, into ``<out>.rejected.json`` instead,
    leaving ``out`` as it was."""
    from plantfuse_station import __version__
    from processing.registration.camera_model import KEY

    data = dict(existing)
    data.update({"station_id": station_id, KEY: model.to_dict(), "software_version": __version__})
    if rejection is not None:
        rejected = out.with_name(out.stem + ".rejected.json")
        rejected.write_text(json.dumps(data, indent=2) + "\n")
        print(
            f"calibration REJECTED: {rejection}; written to {rejected}, {out} left as it was",
            file=sys.stderr,
        )
        return EXIT_REJECTED
    _save(out, data)
    print(f"calibration saved: {out.resolve()} ({KEY})")
    return 0


def _save(out: Path, data: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(out)


PAIR_HINT = (
    "; near and far in turn: from where the board fills most of the snapshot camera's view to "
    "where it fills a quarter of it"
)


def _run_target(cfg, args: argparse.Namespace, out: Path, existing: dict) -> int:
    """``--target``: the pose from the chessboard seen by both cameras (:mod:`calibration.camera_pair`)."""
    from calibration.camera_pair import fit_camera_pair
    from calibration.intrinsics import TargetSpec
    from calibration.model import CalibrationError

    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_target_holder,
    )
    from plantfuse_station.acquisition.target_capture import OperatorHolder, capture_target_pairs
    from plantfuse_station.stages.stage_files import area_intrinsics
    from processing.registration.camera_model import CameraModel

    views = int(args.views or cfg.calibration.target_views)
    target = TargetSpec(
        tuple(cfg.calibration.target_squares), float(cfg.calibration.target_square_mm)
    )
    try:
        calibrated = area_intrinsics(cfg)
    except (ValueError, CalibrationError) as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    t0 = time.perf_counter()
    station = build_station(cfg)
    # the snapshot camera sees less: the board is held where it fills its view
    # ... near and far: at one distance the pair's rotation trades against its translation
    holder = (
        simulated_target_holder(station, "snapshot", views, pair=True)
        if station.world is not None
        else OperatorHolder(views, hint=PAIR_HINT)
    )

    async def go():
        async with station.connected():
            return await capture_target_pairs(station, holder)

    colour, snapshot, rep_c, rep_s = run_on_station_clock(cfg, go())
    # the lenses as the registration stage knows them (undistort_views): calibrated, else reported
    ci, si = calibrated.get("depth") or rep_c, calibrated.get("snapshot") or rep_s
    d = cfg.devices
    assert d.snapshot_camera is not None  # checked by the caller (snapshot family)
    nominal = d.snapshot_camera.pose.to_pose().inverse().compose(d.depth.pose.to_pose()).rotation
    try:
        fit = fit_camera_pair(
            colour, snapshot, target, ci, si, nominal, held_out=max(0, args.held_out)
        )
    except CalibrationError as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    held = (
        fit.held_out_transfer_rms_px
        if fit.held_out_transfer_rms_px is not None
        else fit.transfer_rms_px
    )
    info = {
        "source": "target",
        "poses": len(fit.poses),
        "held_out_poses": len(fit.held_out_poses),
        "missed_poses": fit.missed,
        "rms_px": fit.rms_px,
        "transfer_rms_px": fit.transfer_rms_px,
        "held_out_transfer_rms_px": fit.held_out_transfer_rms_px,
        "uncertainty": fit.uncertainty,
        "intrinsics": {
            "rgbd": "intrinsics file" if "depth" in calibrated else "reported by the sensor",
            "snapshot": "intrinsics file" if "snapshot" in calibrated else "reported by the camera",
        },
        "target": {"squares": list(target.squares), "square_mm": target.square_mm},
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
    model = CameraModel(fit.rvec, fit.tvec_mm, ci.undistorted(), si.undistorted(), info)
    angle = float(np.degrees(np.linalg.norm(fit.rvec)))
    print(
        f"target seen by both cameras in {len(fit.poses) + len(fit.held_out_poses)} of {len(colour)} poses "
        f"({time.perf_counter() - t0:.1f} s); RMS {fit.rms_px:.3f} px, transfer colour -> snapshot "
        f"{fit.transfer_rms_px:.3f} px fitted, {held:.3f} px held out"
    )
    print(
        f"snapshot camera in the RGB-D frame: centre {np.round(fit.centre_mm, 1).tolist()} mm, "
        f"rotation {angle:.2f} deg"
    )
    if fit.uncertainty:
        u = fit.uncertainty
        print(
            f"  +- centre {np.round(u['centre_mm'], 3).tolist()} mm, rotation {np.round(u['rotation_deg'], 4).tolist()} "
            f"deg (standard uncertainty, {u['method']})"
        )
    rejection = (
        f"held-out transfer RMS {held:.3f} px exceeds calibration.max_rms_px {cfg.calibration.max_rms_px}"
        if held > cfg.calibration.max_rms_px
        else None
    )
    return _save_model(out, existing, cfg.station_id, model, rejection)


def _read_existing(path: Path, station_id: str) -> dict:
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: not JSON ({e.msg} at line {e.lineno}, column {e.colno}); not overwriting it"
        ) from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, not overwriting it")
    if data.get("station_id", station_id) != station_id:
        raise ValueError(
            f"{path}: calibration is for station {data.get('station_id')!r}, not {station_id!r}"
        )
    return data


def fit_camera_model(views):
    """Register every view and fit one camera model; returns (CameraModel or None, report)."""
    import cv2

    from plantfuse_station.stages.registration import register_views
    from processing.registration import RegistrationParams
    from processing.registration.camera_model import CameraModel, mapping_drift_px
    from processing.registration.register import consolidate_views

    params = RegistrationParams()
    entries, registered = register_views(views, params)
    done = [vr for _, _, vr in registered if vr.geometry is not None]
    failed = [f"view {e['view']}: {e['error']}" for e in entries if "error" in e]
    failed += [f"view {i}: no depth" for i, _, vr in registered if vr.geometry is None]
    report = {"registered": len(done), "failed": failed}
    if len(done) < 2:
        return None, {
            **report,
            "reason": f"{len(done)} view(s) registered with depth; a camera model needs at least 2",
        }
    _, joint = consolidate_views(done, params)
    if not joint.get("joint"):
        return None, {**report, "reason": joint.get("reason", "joint camera fit failed")}
    pose = (
        np.asarray(joint["moving_pose"]["rvec"], float),
        np.asarray(joint["moving_pose"]["tvec_mm"], float),
    )
    spread = [
        mapping_drift_px(
            geo,
            (
                np.asarray(v.registration.info["moving_pose"]["rvec"]),
                np.asarray(v.registration.info["moving_pose"]["tvec_mm"]),
            ),
            pose,
            v.prepared.fixed_mask,
        )
        for v in done
        if (geo := v.geometry) is not None and "moving_pose" in v.registration.info
    ]
    r, _ = cv2.Rodrigues(pose[0])
    g = done[0].geometry
    assert g is not None  # done keeps the views with depth geometry
    model = CameraModel(pose[0], pose[1], g.fixed, g.moving)
    return model, {
        **report,
        "inliers": joint.get("inliers"),
        "ecc": joint.get("ecc"),
        "per_view_spread_px": float(np.median(spread)) if spread else float("nan"),
        "centre_mm": (-r.T @ pose[1]).tolist(),
    }
