"""The recording's header: capture, software, station file, calibration and device metadata."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from drivers.clock import now_ns

from plantfuse_station.acquisition.capture_context import CaptureContext
from plantfuse_station.stages.stage_files import CalibrationCheck
from plantfuse_station.acquisition.viewer_records import record_frame_tree
from plantfuse_station.recordings import schemas


def _capture_metadata(ctx: CaptureContext) -> dict[str, object]:
    o, cfg = ctx.outcome, ctx.cfg
    return {
        "capture_id": o.capture_id,
        "station_id": cfg.station_id,
        "plant_id": ctx.plant_id,
        "family": cfg.family,
        "started_ns": o.started_ns,
        "position": ctx.position or "",
        "lines_expected": cfg.expected_lines() if cfg.family == "pushbroom" else 0,
        "views_expected": getattr(cfg.capture, "views", 0),
    }


def _write_files(ctx: CaptureContext, calibration: CalibrationCheck) -> None:
    """The station file (as validated and as written) and the calibration, as attachments."""
    from plantfuse_station import __version__

    rec, cfg = ctx.recorder, ctx.cfg
    t = now_ns()
    cfg_json = cfg.model_dump_json(indent=2)
    rec.metadata("software", {"plantfuse_station": __version__, "python": sys.version.split()[0]})
    rec.metadata("station_config", {"json": cfg_json, "source_path": cfg.source_path or ""})
    rec.attachment("station_config.json", "application/json", cfg_json.encode(), t)
    if cfg.source_path and Path(cfg.source_path).exists():
        rec.attachment(
            "station_config.yaml", "application/yaml", Path(cfg.source_path).read_bytes(), t
        )
    if calibration.data is not None:
        rec.attachment(
            "calibration.json",
            "application/json",
            json.dumps(calibration.data, indent=2).encode(),
            t,
        )
        rec.metadata("calibration", {"path": str(calibration.path), "status": "ok"})
    else:
        rec.metadata(
            "calibration",
            {
                "path": str(calibration.path or ""),
                "status": "missing",
                "problem": calibration.problem,
            },
        )


async def write_header(ctx: CaptureContext, calibration: CalibrationCheck) -> None:
    """Metadata ``capture``, ``software``, ``station_config``, ``calibration`` and ``devices``;
    a device that says its images are not of the scene (a camera emulation's test pattern) is
    warned about and remembered in ``ctx.not_the_scene``."""
    record_frame_tree(ctx.recorder, ctx.cfg, now_ns())
    ctx.recorder.metadata("capture", _capture_metadata(ctx))
    _write_files(ctx, calibration)
    try:
        devices = await ctx.station.describe()
    except Exception as e:  # noqa: BLE001
        devices = {"error": repr(e)}
    ctx.recorder.metadata("devices", {"json": schemas.json_bytes(devices).decode()})
    for name, desc in devices.items():  # e.g. a camera emulation's test pattern
        if isinstance(desc, dict) and desc.get("not_the_scene"):
            ctx.outcome.warnings.append(f"{name}: {desc['not_the_scene']}")
            ctx.not_the_scene[name] = str(desc["not_the_scene"])
