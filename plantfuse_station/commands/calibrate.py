"""``plantfuse calibrate ...``: calibration commands (a command group; other modules add their
own subcommands through :func:`calibrate_group`, e.g. ``calibrate reference``).

* ``calibrate gauge --config STATION --out CALIB.json [--from FILE.mcap]``: capture (or replay)
  a scan of the reference gauge with its depth frame and fit the pushbroom model and the
  depth-to-camera transform (000_..., section 2.3; :mod:`calibration.gauge_fit`);
* ``calibrate points POINTS.csv --out CALIB.json``: fit hand-measured correspondences (columns
  u, v, x, y, z), as 000_...'s users did (:func:`calibration.fit.fit_from_points`).

A calibration whose reprojection RMS (u or v) exceeds the bound (``calibration.max_rms_px`` of
the station, or ``--max-rms``) is not saved as current: it is written beside it as
``*.rejected.json`` and the command exits with status 2, saying why.
"""

from __future__ import annotations

import argparse
import csv
import inspect
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from calibration.model import CalibrationError, PushbroomCalibration

from plantfuse_station import __version__
from plantfuse_station.exit_codes import Exit
from plantfuse_station.config import ConfigError, StationConfig, load_station

EXIT_REJECTED = 2
EXIT_ERROR = 1


def calibrate_group(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """The subcommands of ``plantfuse calibrate``, created by whichever module asks first."""
    parser = sub.choices.get("calibrate")
    if parser is None:
        parser = sub.add_parser(
            "calibrate",
            help="calibrate the station (gauge, hand-measured points, ...)",
            description="Calibrate the station: reference gauge, hand-measured points, ...",
        )
        parser._calibrate_actions = parser.add_subparsers(
            dest="calibrate_command", required=True, metavar="WHAT"
        )
    return parser._calibrate_actions


def register(sub: argparse._SubParsersAction) -> None:
    group = calibrate_group(sub)
    g = group.add_parser(
        "gauge", help="capture (or replay) a reference-gauge scan and fit the pushbroom model"
    )
    g.add_argument("--config", required=True, metavar="STATION", help="station file")
    g.add_argument("--out", required=True, metavar="CALIB.json", help="calibration file to write")
    g.add_argument(
        "--from", dest="from_mcap", metavar="FILE.mcap", help="replay a recorded gauge capture"
    )
    g.add_argument(
        "--model",
        choices=("full", "axis_aligned"),
        default="full",
        help="full 6-DoF (default) or 000_...'s axis-aligned model",
    )
    g.add_argument("--max-rms", type=float, metavar="PX", help="override calibration.max_rms_px")
    g.add_argument(
        "--direct-sim",
        action="store_true",
        help="simulated station: drive the sim devices directly (no daemon, no recording)",
    )
    g.add_argument(
        "--work-dir", metavar="DIR", help="where a live capture is recorded (default: beside --out)"
    )
    g.set_defaults(func=run_gauge)
    p = group.add_parser(
        "points", help="fit hand-measured correspondences (CSV columns u, v, x, y, z)"
    )
    p.add_argument("points", metavar="POINTS.csv")
    p.add_argument("--out", required=True, metavar="CALIB.json")
    p.add_argument("--station-id", default=None, metavar="ID")
    p.add_argument(
        "--config", metavar="STATION", help="take the station id and RMS bound from this file"
    )
    p.add_argument(
        "--line-pixels", type=int, metavar="N", help="pixels per line (default: from the points)"
    )
    p.add_argument("--max-rms", type=float, metavar="PX", help="RMS bound in pixels (default 1.0)")
    p.add_argument(
        "--motion",
        choices=("free", "orthogonal"),
        default="free",
        help="stage travel direction: fitted (11 parameters) or along the camera's y axis (9)",
    )
    p.set_defaults(func=run_points)


# ------------------------------------------------------------------------------ outcome
def save_or_reject(cal: PushbroomCalibration, out: Path, max_rms_px: float) -> int:
    """Save ``cal`` as ``out`` if its RMS is within the bound, else beside it as rejected."""
    worst = max(cal.rms_u_px, cal.rms_v_px)
    if not np.isfinite(worst) or worst > max_rms_px:
        rejected = out.with_name(
            out.name[:-5] + ".rejected.json"
            if out.name.endswith(".json")
            else out.name + ".rejected.json"
        )
        cal.save(rejected)
        print(
            f"calibration REJECTED: reprojection RMS u {cal.rms_u_px:.3f} px, v {cal.rms_v_px:.3f} px "
            f"exceeds the bound {max_rms_px:.3f} px; written to {rejected}, {out} left as it was",
            file=sys.stderr,
        )
        return EXIT_REJECTED
    cal.save(out)
    print(f"calibration saved: {out}")
    return 0


def print_summary(cal: PushbroomCalibration) -> None:
    print(
        f"station {cal.station_id}  model {cal.model}  f {cal.focal_length_px:.2f} px  "
        f"c_v {cal.principal_point_px:.2f} px  k1 {cal.across_track_distortion[0]:.4f}  "
        f"scan step {cal.scan_step_mm:.4f} mm/line"
    )
    t = cal.depth_to_camera.translation
    print(
        f"depth -> camera: t [{t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}] mm, "
        f"rotation {np.degrees(np.linalg.norm(cal.depth_to_camera.as_rotvec())):.3f} deg"
    )
    print(f"reprojection RMS u {cal.rms_u_px:.3f} px, v {cal.rms_v_px:.3f} px")
    if cal.uncertainty:
        from calibration.uncertainty import describe

        print(
            "standard uncertainties (neighbouring corners' shared errors and the depth range offset included; "
            "an error the model lacks is not):"
        )
        for line in describe(cal.uncertainty):
            print(line)
    for plane, s in cal.per_plane.items():
        extra = ""
        if "fusion_rms_u_px" in s:
            extra = f"; depth->cube u {s['fusion_rms_u_px']:.3f} v {s['fusion_rms_v_px']:.3f} px"
        print(
            f"  {plane:6s} n {int(s.get('n', 0)):4d}  RMS u {s.get('rms_u_px', float('nan')):.3f} "
            f"v {s.get('rms_v_px', float('nan')):.3f} px{extra}"
        )


# ------------------------------------------------------------------------------ gauge
def gauge_station(cfg: StationConfig) -> StationConfig:
    """A simulated station imaging the gauge (its scene switched to ``gauge``); a real one as it is."""
    if not cfg.is_simulated:
        return cfg
    from plantfuse_station.acquisition.station import simulated_scene

    return simulated_scene(cfg, "gauge")


def _run_maybe_async(value: Any, cfg: StationConfig) -> Any:
    if inspect.iscoroutine(value):
        from plantfuse_station.acquisition.station import run_on_station_clock

        return run_on_station_clock(cfg, value)
    return value


def acquire(
    cfg: StationConfig,
    from_mcap: str | None,
    direct_sim: bool,
    work_dir: Path,
    plant_id: str = "gauge",
):
    """The calibration capture's :class:`~plantfuse_station.stages.pipeline.CaptureInputs` (the gauge's,
    unless ``plant_id`` says otherwise): replayed from an MCAP, captured by the daemon's capture
    sequence, or (simulated pushbroom stations) directly."""
    if from_mcap:
        try:
            from plantfuse_station.recordings.replay import load_capture
        except ImportError as e:
            raise CalibrationError(
                f"replaying an MCAP needs plantfuse_station.recordings.replay ({e})"
            ) from None
        return _load_recorded(load_capture, from_mcap)
    if not cfg.is_simulated:
        from plantfuse_station.operation.control import daemon_listening, socket_path

        sock = socket_path(cfg)
        if daemon_listening(sock):
            raise CalibrationError(
                f"the daemon is running this station ({sock}) and owns its hardware: capture "
                f"through it (plantfuse capture --config STATION --plant {plant_id}) and pass "
                "the recording with --from"
            )
    capture_once: Callable[..., Any] | None = None
    if not direct_sim:
        try:
            from plantfuse_station.acquisition import capture as capture_module

            capture_once = capture_module.capture_once
        except ImportError:
            capture_once = None
    if capture_once is not None:
        proc = cfg.processing
        if getattr(proc, "require_calibration", False):  # calibrating is how a station gets one
            cfg = cfg.model_copy(
                update={"processing": proc.model_copy(update={"require_calibration": False})}
            )
        # the gauge capture averages calibration.depth_frames depth frames
        cfg = cfg.model_copy(
            update={
                "capture": cfg.capture.model_copy(
                    update={"depth_frames": cfg.calibration.depth_frames}
                )
            }
        )
        result = _run_maybe_async(capture_once(cfg, plant_id, work_dir, process=False), cfg)
        mcap = getattr(result, "mcap_path", result)
        if mcap is None:
            outcome = getattr(result, "outcome", None)
            raise CalibrationError(f"the gauge capture produced no recording ({outcome})")
        from plantfuse_station.recordings.replay import load_capture

        return _load_recorded(load_capture, mcap)
    if not cfg.is_simulated:
        raise CalibrationError(
            "capturing a real station needs the daemon's capture sequence "
            "(plantfuse_station.acquisition.capture), which is not installed"
        )
    from plantfuse_station.acquisition.station import simulated_gauge_capture

    return simulated_gauge_capture(cfg)


def _load_recorded(load_capture, path):
    """``load_capture(path)``, its file errors (not an MCAP, truncated, missing) as calibration
    failures, so the command says what is wrong with the file instead of a traceback."""
    try:
        return load_capture(path)
    except (ValueError, OSError) as e:
        raise CalibrationError(f"cannot read the capture: {e}") from None


def calibrate_inputs(inputs, cfg: StationConfig, model: str = "full", distortion: bool = True):
    """Fit a gauge capture; returns the :class:`calibration.fit.GaugeFit`."""
    from calibration.gauge import Gauge
    from calibration.gauge_fit import calibrate_gauge

    missing = [
        n
        for n in ("cube", "line_positions_mm", "depth", "depth_stage_position_mm")
        if getattr(inputs, n) is None
    ]
    if missing:
        raise CalibrationError(f"the gauge capture lacks {missing}")
    d = inputs.depth
    fit = calibrate_gauge(
        inputs.cube,
        inputs.line_positions_mm,
        d.depth_mm,
        d.amplitude,
        d.intrinsics,
        float(inputs.depth_stage_position_mm),
        Gauge.from_settings(cfg.calibration),
        cfg.station_id,
        model=model,
        distortion=distortion,
    )
    fit.calibration.software_version = __version__
    return fit


def run_gauge(args: argparse.Namespace) -> int:
    try:
        cfg = gauge_station(load_station(args.config))
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE  # a mistake in the station file or a file it names
    out = Path(args.out)
    work = Path(args.work_dir) if args.work_dir else out.parent / f"{out.stem}-capture"
    if cfg.devices.multi_head:  # plantfuse_station.commands.calibrate_heads runs these
        print(
            f"{args.config} has several heads: `plantfuse calibrate gauge` calibrates them "
            "together (plantfuse_station.commands.calibrate_heads.run_gauge_any)",
            file=sys.stderr,
        )
        return Exit.USAGE
    t0 = time.perf_counter()
    try:
        inputs = acquire(cfg, args.from_mcap, args.direct_sim, work)
        fit = calibrate_inputs(inputs, cfg, args.model)
    except CalibrationError as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    cal = fit.calibration
    cal.source = (
        f"gauge capture {args.from_mcap}"
        if args.from_mcap
        else f"gauge capture of {cfg.station_id}"
    )
    for note in fit.notes:
        print(f"note: {note}")
    print_summary(cal)
    print(f"({time.perf_counter() - t0:.1f} s)")
    bound = args.max_rms if args.max_rms is not None else cfg.calibration.max_rms_px
    return save_or_reject(cal, out, bound)


# ------------------------------------------------------------------------------ points
def read_points_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns u, v, x, y, z of a CSV file (header row; other columns ignored)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise CalibrationError(
            f"{path}: not a text CSV file (byte {e.start} is not UTF-8)"
        ) from None
    rows = list(
        csv.reader(
            line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")
        )
    )
    if not rows:
        raise CalibrationError(f"{path}: empty file")
    header = [h.strip().lower() for h in rows[0]]
    need = ["u", "v", "x", "y", "z"]
    missing = [c for c in need if c not in header]
    if missing:
        raise CalibrationError(f"{path}: missing column(s) {missing}; the header is {rows[0]}")
    cols = {c: header.index(c) for c in need}
    out = {c: np.empty(len(rows) - 1) for c in need}
    for r, row in enumerate(rows[1:], start=2):
        for c, k in cols.items():
            try:
                out[c][r - 2] = float(row[k])
            except (IndexError, ValueError):
                value = row[k] if k < len(row) else "<missing>"
                raise CalibrationError(
                    f"{path}: line {r}, column {c!r}: not a number ({value!r})"
                ) from None
            if not np.isfinite(out[c][r - 2]):
                raise CalibrationError(f"{path}: line {r}, column {c!r}: not finite ({row[k]!r})")
    return out


def run_points(args: argparse.Namespace) -> int:
    from calibration.fit import fit_from_points

    station_id, bound = args.station_id, 1.0
    if args.config:
        try:
            cfg = load_station(args.config)
        except ConfigError as e:
            print(e, file=sys.stderr)
            return Exit.USAGE  # a mistake in the station file or a file it names
        station_id = station_id or cfg.station_id
        bound = cfg.calibration.max_rms_px
    if args.max_rms is not None:
        bound = args.max_rms
    try:
        pts = read_points_csv(args.points)
        cal = fit_from_points(
            pts["u"],
            pts["v"],
            np.column_stack([pts["x"], pts["y"], pts["z"]]),
            station_id=station_id or "unknown",
            line_pixels=args.line_pixels,
            motion=args.motion,
        )
    except CalibrationError as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    cal.software_version = __version__
    cal.source = f"hand-measured points {args.points}"
    print_summary(cal)
    return save_or_reject(cal, Path(args.out), bound)
