"""``plantfuse calibrate gauge`` on a station with several pushbroom heads.

One gauge capture that every head sees (recorded by the capture sequence, replayed with
``--from``, or simulated directly with ``--direct-sim``); each head fitted on its own lines and
depth frames by the one-head gauge fit, every head in the one station frame the gauge and the stage
define (:mod:`calibration.gauge_heads`). Prints each head's fit and residuals and the head-to-head
consistency (the same gauge corners measured by two heads' depth sensors: distance between their
station-frame positions, median and max), and writes one calibration file with a section per head.
A head whose RMS exceeds the bound rejects the whole file (written beside it as
``*.rejected.json``; exit status 2), since the heads are used together.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from calibration.gauge_heads import HeadsCalibration, head_consistency
from calibration.model import CalibrationError

from plantfuse_station.commands.calibrate import (
    EXIT_ERROR,
    EXIT_REJECTED,
    acquire,
    calibrate_inputs,
    print_summary,
)
from plantfuse_station.config import StationConfig


def acquire_heads(
    cfg: StationConfig, from_mcap: str | None, direct_sim: bool, work_dir: Path
) -> dict[str, Any]:
    """Each head's part of one gauge capture (capture inputs by head name, the primary first)."""
    if direct_sim and not from_mcap:
        if not cfg.is_simulated:
            raise CalibrationError("--direct-sim drives simulated devices; this station is real")
        from plantfuse_station.acquisition.station import simulated_gauge_capture_heads

        return simulated_gauge_capture_heads(cfg)
    primary = acquire(cfg, from_mcap, False, work_dir)
    mcap = Path(from_mcap) if from_mcap else Path(primary.recording.mcap_path)
    from plantfuse_station.recordings.replay import load_capture

    names = cfg.head_names()
    out = {names[0]: primary}
    for name in names[1:]:
        try:
            out[name] = load_capture(mcap, head=name)
        except (ValueError, OSError) as e:
            raise CalibrationError(f"cannot read head {name!r} of the capture: {e}") from None
    return out


def fit_heads(
    cfg: StationConfig, inputs: dict[str, Any], model: str = "full"
) -> tuple[HeadsCalibration, dict[str, list[str]]]:
    """Every head's gauge fit and the head-to-head consistency; (calibration, notes by head)."""
    cals, notes, positions = {}, {}, {}
    for name, inp in inputs.items():
        try:
            fit = calibrate_inputs(inp, cfg.for_head(name), model)
        except CalibrationError as e:
            raise CalibrationError(f"head {name}: {e}") from None
        cals[name] = fit.calibration
        notes[name] = list(fit.notes)
        positions[name] = float(inp.depth_stage_position_mm)
    return HeadsCalibration(cals, head_consistency(cals, positions)), notes


def print_consistency(consistency: dict[str, dict[str, float]]) -> None:
    for pair, c in consistency.items():
        if c["n"]:
            print(
                f"head-to-head {pair}: {int(c['n'])} gauge corners seen by both depth sensors, "
                f"station-frame distance median {c['median_mm']:.3f} mm, max {c['max_mm']:.3f} mm, "
                f"RMS {c['rms_mm']:.3f} mm"
            )
        else:
            print(f"head-to-head {pair}: no gauge corner seen by both heads' depth sensors")


def save_or_reject_heads(heads: HeadsCalibration, out: Path, max_rms_px: float) -> int:
    """Save the several-head file if every head's RMS is within the bound, else beside it."""
    worst = {n: max(c.rms_u_px, c.rms_v_px) for n, c in heads.heads.items()}
    bad = {n: w for n, w in worst.items() if not math.isfinite(w) or w > max_rms_px}
    text = json.dumps(heads.to_dict(), indent=2) + "\n"
    if bad:
        rejected = out.with_name(
            (out.name[:-5] if out.name.endswith(".json") else out.name) + ".rejected.json"
        )
        rejected.parent.mkdir(parents=True, exist_ok=True)
        rejected.write_text(text)
        what = ", ".join(f"head {n} RMS {w:.3f} px" for n, w in bad.items())
        print(
            f"calibration REJECTED: {what} exceeds the bound {max_rms_px:.3f} px; written to "
            f"{rejected}, {out} left as it was",
            file=sys.stderr,
        )
        return EXIT_REJECTED
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(f"calibration saved: {out} (heads {', '.join(heads.heads)})")
    return 0


def register(sub: Any) -> None:
    """``calibrate gauge`` runs :func:`run_gauge_any`: the several-head form for a station with
    several heads, the one-head command otherwise."""
    from plantfuse_station.commands.calibrate import calibrate_group

    calibrate_group(sub).choices["gauge"].set_defaults(func=run_gauge_any)


def run_gauge_any(args: Any) -> int:
    """``calibrate gauge``: every head from one gauge capture on a several-head station, else the
    one-head command (:func:`plantfuse_station.commands.calibrate.run_gauge`)."""
    from plantfuse_station.commands.calibrate import gauge_station, run_gauge
    from plantfuse_station.config import ConfigError, load_station
    from plantfuse_station.exit_codes import Exit

    try:
        cfg = load_station(args.config)
    except ConfigError:
        return run_gauge(args)  # which says what is wrong with the file
    if not cfg.devices.multi_head:
        return run_gauge(args)
    out = Path(args.out)
    work = Path(args.work_dir) if args.work_dir else out.parent / f"{out.stem}-capture"
    try:
        cfg = gauge_station(cfg)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE
    return run_gauge_heads(cfg, args, out, work)


def run_gauge_heads(cfg: StationConfig, args: Any, out: Path, work: Path) -> int:
    """The several-head form of ``calibrate gauge`` (``cfg``: the station imaging the gauge)."""
    t0 = time.perf_counter()
    try:
        inputs = acquire_heads(cfg, args.from_mcap, args.direct_sim, work)
        heads, notes = fit_heads(cfg, inputs, args.model)
    except CalibrationError as e:
        print(f"calibration failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    from plantfuse_station import __version__

    for name, cal in heads.heads.items():
        cal.source = (
            f"gauge capture {args.from_mcap}, head {name}"
            if args.from_mcap
            else f"gauge capture of {cfg.station_id}, head {name}"
        )
        cal.software_version = __version__
        print(f"--- head {name}")
        for note in notes[name]:
            print(f"note: {note}")
        print_summary(cal)
    print_consistency(heads.consistency)
    print(f"({time.perf_counter() - t0:.1f} s)")
    bound = args.max_rms if args.max_rms is not None else cfg.calibration.max_rms_px
    return save_or_reject_heads(heads, out, bound)
