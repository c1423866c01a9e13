"""``plantfuse calibrate reference --config STATION``: capture the hemisphere references at the rig
positions, train the reference model (001_..., "ANN modeling") and save it beside the station
calibration (``<station_id>.reference.json`` + ``.pt`` + ``.npz``).

It joins the ``plantfuse calibrate`` group (:func:`plantfuse_station.commands.calibrate.calibrate_group`);
without that module it registers as ``plantfuse calibrate-reference``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from plantfuse_station.config import ConfigError, load_station


def register(sub: argparse._SubParsersAction) -> None:
    text = "capture the hemisphere references and train the reference model"
    try:
        from plantfuse_station.commands.calibrate import calibrate_group
    except ImportError:
        p = sub.add_parser("calibrate-reference", help=text, description=text)
    else:
        p = calibrate_group(sub).add_parser("reference", help=text, description=text)
    add_arguments(p)
    p.set_defaults(func=run_reference)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="station file")
    p.add_argument("--geometry", help="station geometry file (default: beside the calibration)")
    p.add_argument(
        "--out", help="model JSON (default: processing.reference_model or beside the calibration)"
    )
    p.add_argument("--positions", type=int, help="use only the first N rig positions")
    p.add_argument(
        "--stride",
        type=int,
        default=1,
        help="use every K-th rig position (covers all heights with fewer captures)",
    )
    p.add_argument(
        "--database-samples",
        type=int,
        default=200_000,
        help="reference samples kept for the search method (the .npz beside the model)",
    )
    p.add_argument("--dataset", help="also save the training samples (.npz)")
    p.add_argument("--from-dataset", help="train from saved samples instead of capturing")
    p.add_argument("--epochs", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)


def _snapshot_camera_from_data(cfg):
    """The snapshot camera's pose in the RGB-D frame (the registration camera model of the
    calibration) and its calibrated lens (the intrinsics file), each None where not calibrated
    (the geometry file's surveyed values are used then)."""
    from calibration.intrinsics import load_area_intrinsics
    from drivers.geometry import Pose
    from plantfuse_station.geometry import intrinsics_path
    from processing.registration.camera_model import camera_model_from_calibration

    pose = None
    path = cfg.resolve(cfg.processing.calibration)
    if path is not None and path.exists():
        model = camera_model_from_calibration(json.loads(path.read_text()))
        if model is not None:
            rvec, tvec = model.pose
            pose = Pose.from_rotvec(rvec, tvec).inverse()  # snapshot -> RGB-D
    intr = load_area_intrinsics(intrinsics_path(cfg), cfg.station_id).get("snapshot")
    return pose, intr


def run_reference(args: argparse.Namespace) -> int:
    from calibration.reference_model import ReferenceDataset, train_reference_model

    from plantfuse_station.geometry import (
        default_output,
        geometry_path,
        keep_previous,
        load_geometry,
        reference_model_path,
    )
    from plantfuse_station.acquisition.reference_capture import (
        OperatorRig,
        capture_pushbroom_references,
        capture_snapshot_references,
    )
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_reference_rig,
    )

    try:
        cfg = load_station(args.config)
        geo = load_geometry(args.geometry or geometry_path(cfg), cfg.station_id)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    if args.from_dataset:
        ds = ReferenceDataset.load_npz(args.from_dataset)
    else:
        calibration = None
        if cfg.family == "pushbroom":
            from calibration.model import CalibrationError, load_calibration

            try:
                calibration = load_calibration(
                    cfg.resolve(cfg.processing.calibration) or "", cfg.station_id
                )
            except CalibrationError as e:
                print(
                    f"pushbroom reference capture needs the station calibration: {e}",
                    file=sys.stderr,
                )
                return 2
        station = build_station(cfg)
        rig = simulated_reference_rig(station) if station.world is not None else OperatorRig(70)
        positions = list(
            range(0, min(args.positions or rig.positions, rig.positions), max(1, args.stride))
        )

        async def go():
            async with station.connected():
                if calibration is not None:
                    return await capture_pushbroom_references(
                        station, geo, rig, calibration, positions
                    )
                pose, intr = _snapshot_camera_from_data(cfg)
                return await capture_snapshot_references(
                    station, geo, rig, positions, spectral_in_depth=pose, spectral_intrinsics=intr
                )

        ds, report = run_on_station_clock(cfg, go())
        print(f"captured {len(ds)} reference samples at {len(positions)} rig positions")
        if args.dataset:
            ds.save_npz(args.dataset)
    model = train_reference_model(
        ds,
        station_id=cfg.station_id,
        max_epochs=args.epochs,
        seed=args.seed,
        lr=1e-2,
        max_train_samples=300_000,
        database_samples=args.database_samples,
    )
    out = Path(args.out) if args.out else reference_model_path(cfg)
    if not args.out:
        out, note = default_output(cfg, out)
        if note:
            print(note)
    for part in (out, out.with_suffix(".npz"), out.with_suffix(".pt")):
        kept = keep_previous(part)
        if kept:
            print(f"previous kept: {kept}")
    model.save(out)
    t = model.metrics["test"]
    print(
        json.dumps(
            {
                "model": str(out),
                "test_r2_mean": t["r2_mean"],
                "test_rmse_norm_mean": t["rmse_norm_mean"],
                "epochs": model.metrics["epochs"],
                "split": model.metrics["split"],
            }
        )
    )
    return 0
