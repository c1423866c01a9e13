"""Preflight: refuse a capture that cannot succeed before anything moves or a file is written.

A device that is unhealthy (after one reconnect), a stage whose position cannot be read, an
unknown position, too little disk for the capture and its processing, or (with
``processing.require_calibration``) no usable calibration: :class:`PreflightError` names each.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from drivers.aio import wait_for

from plantfuse_station.acquisition.capture_context import CaptureContext, PreflightError
from plantfuse_station.acquisition.disk_reserve import reserve_bytes
from plantfuse_station.config import PushbroomPlan, StationConfig
from plantfuse_station.stages.stage_files import CalibrationCheck, check_calibration


def calibration_age_warnings(cfg: StationConfig) -> list[str]:
    """A warning for each radiometric / spectral calibration of a pushbroom station older than
    ``calibration.max_age_days`` of its kind (spectral: smile, keystone, bad pixels; white: the
    flat field), every head's on a several-head station. A missing or unreadable file is not warned about here: the fusion stage says
    what it applied."""
    if cfg.family != "pushbroom":
        return []
    from calibration.provenance import age_days
    from plantfuse_station.geometry import spectral_calibration_path, white_reference_path

    out = []
    commands = {"spectral": "plantfuse calibrate spectral", "white": "plantfuse calibrate white"}
    heads: list[str | None] = list(cfg.head_names()) if cfg.devices.multi_head else [None]
    for kind, path in (  # every head's own files on a several-head station
        (kind, path)
        for head in heads
        for kind, path in (
            ("spectral", spectral_calibration_path(cfg, head)),
            ("white", white_reference_path(cfg, head)),
        )
    ):
        limit = cfg.calibration.max_age_days.get(kind)
        if limit is None or not path.exists():
            continue
        try:
            created = _created_utc(path)
        except (OSError, ValueError, KeyError) as e:
            out.append(f"{kind} calibration {path} cannot be read for its date: {e}")
            continue
        age = age_days(created)
        if age > limit:
            when = f"{age:.0f} days old (made {created})" if np.isfinite(age) else "undated"
            out.append(
                f"{kind} calibration {path} is {when}, older than calibration.max_age_days.{kind} "
                f"({limit:g}); run `{commands[kind]} --config ...`"
            )
    return out


def _created_utc(path: Path) -> str:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
    else:
        meta = json.loads(path.read_text())
    if not isinstance(meta, dict):
        raise ValueError("not a JSON object")
    return str(meta.get("provenance", {}).get("created_utc") or meta.get("created_utc", ""))


def _line_cube_bytes(cfg: StationConfig, extra_lines: int = 0) -> int:
    """Bytes of a pushbroom cube of the expected lines plus 15 % (run-up/out) and ``extra_lines``."""
    lc = cfg.devices.line_camera
    assert lc is not None
    return (int(cfg.expected_lines() * 1.15) + extra_lines) * lc.pixels * lc.bands.count * 2


def estimate_capture_bytes(cfg: StationConfig) -> int:
    """Uncompressed size of one capture's data (the recorder may compress; assume it does not)."""
    d = cfg.devices
    di = d.depth.intrinsics.to_intrinsics()
    depth_frame = di.width * di.height * (4 + (4 if d.depth.kind.endswith("tof") else 3))
    if isinstance(cfg.capture, PushbroomPlan):
        return (
            _line_cube_bytes(cfg, extra_lines=64 + cfg.capture.dark_lines)  # 64: slack
            + cfg.capture.depth_frames * depth_frame
        )
    assert d.snapshot_camera is not None
    si = d.snapshot_camera.intrinsics.to_intrinsics()
    spectral = si.width * si.height * d.snapshot_camera.bands.count * 2
    view = spectral + cfg.capture.depth_frames * depth_frame
    return cfg.capture.views * view + cfg.capture.dark_frames * spectral


def estimate_processing_bytes(cfg: StationConfig) -> tuple[int, int]:
    """Disk the processing of one capture needs beyond the capture itself: (products beside the
    capture, scratch). Pushbroom: the replayed cube's scratch file (one cube, see
    :mod:`plantfuse_station.recordings.replay`) and, with the ``fusion`` stage, its ENVI export (another
    cube); the clouds and pictures are small next to a cube, 5 % covers them. Snapshot frames
    are small: the capture size again covers the products."""
    stages = list(cfg.processing.stages)
    if not stages:
        return 0, 0
    if isinstance(cfg.capture, PushbroomPlan):
        cube = _line_cube_bytes(cfg)
        products = (cube if "fusion" in stages else 0) + cube // 20
        return products, cube
    return estimate_capture_bytes(cfg), 0


def free_bytes(path: Path) -> tuple[Path, int]:
    probe = path
    while not probe.exists():
        probe = probe.parent
    return probe, shutil.disk_usage(probe).free


def _same_disk(a: Path, b: Path) -> bool:
    return os.stat(a).st_dev == os.stat(b).st_dev


def check_disk(cfg: StationConfig, out_dir: Path, *, process: bool = True) -> str:
    """'' if there is room for a full capture, its processing (products and scratch, see
    :func:`estimate_processing_bytes`; not counted with ``process=False``, a capture that will
    not be processed), the recording's reserve (:func:`~.disk_reserve.reserve_bytes`) plus
    ``storage.min_free_mb``, else the refusal. The scratch is counted on
    its own disk when ``$PLANTFUSE_CACHE_DIR`` puts it elsewhere."""
    probe, free = free_bytes(out_dir)
    capture = estimate_capture_bytes(cfg)
    products, scratch = estimate_processing_bytes(cfg) if process else (0, 0)
    reserve = int(cfg.storage.min_free_mb * 1e6)
    held = reserve_bytes()  # the recording's reserve for a disk that fills (disk_reserve.py)
    env = os.environ.get("PLANTFUSE_CACHE_DIR")
    if env and scratch:
        sprobe, sfree = free_bytes(Path(env))
        if not _same_disk(sprobe, probe):
            if sfree < scratch:
                return (
                    f"not enough free disk in PLANTFUSE_CACHE_DIR={env}: {sfree / 1e6:.0f} MB free, processing "
                    f"needs {scratch / 1e6:.0f} MB of scratch"
                )
            scratch = 0
    need = capture + products + scratch + reserve + held
    if free < need:
        what = (
            f"its processing {(products + scratch) / 1e6:.0f} MB (stages {', '.join(cfg.processing.stages)})"
            if process
            else "no processing (--no-process)"
        )
        return (
            f"not enough free disk in {out_dir}: {free / 1e6:.0f} MB free, a capture needs "
            f"{capture / 1e6:.0f} MB, {what}, the recording's reserve {held / 1e6:.0f} MB, plus "
            f"storage.min_free_mb ({cfg.storage.min_free_mb:.0f} MB)"
        )
    return ""


async def device_problems(ctx: CaptureContext) -> list[str]:
    """Each device's health (one reconnect attempt when unhealthy) and the stage's position."""
    problems: list[str] = []
    for name, dev in ctx.station.devices().items():
        try:
            health = await wait_for(dev.health(), 5.0)
            if not health.ok:
                await wait_for(dev.connect(), 10.0)  # one reconnect attempt
                health = await wait_for(dev.health(), 5.0)
            if not health.ok:
                problems.append(f"device {name} unhealthy: {health.detail or 'no detail'}")
        except Exception as e:  # noqa: BLE001
            problems.append(f"device {name}: {e}")
    if ctx.station.stage is not None:
        try:
            await ctx.station.stage.position()
        except Exception as e:  # noqa: BLE001
            problems.append(f"device {ctx.station.stage.name}: cannot read position: {e}")
    return problems


def calibration_problems(ctx: CaptureContext, calibration: CalibrationCheck) -> list[str]:
    """A refusal when a calibration is required and missing; else warnings on the outcome for
    the stages that will fail without one, and for calibrations past their age."""
    o, cfg = ctx.outcome, ctx.cfg
    problems: list[str] = []
    if calibration.problem:
        o.calibration_problem = calibration.problem
        if cfg.processing.require_calibration:
            problems.append(f"calibration required: {calibration.problem}")
        else:
            from plantfuse_station.stages.pipeline import stages_needing_calibration

            needing = stages_needing_calibration(list(cfg.processing.stages))
            if needing:
                o.warnings.append(
                    f"processing stages {needing} need a calibration and will fail: "
                    f"{calibration.problem}"
                )
    else:
        o.calibration = str(calibration.path)
    o.warnings += calibration_age_warnings(cfg)
    return problems


async def preflight(ctx: CaptureContext, *, process: bool = True) -> CalibrationCheck:
    """Refuse a capture that cannot succeed: unhealthy device, no disk, or (when
    ``processing.require_calibration``) no usable calibration. Returns the calibration check
    (recorded in the header). ``process=False``: the disk check counts the acquisition only."""
    problems = await device_problems(ctx)
    if ctx.position is not None and ctx.cfg.devices.position_problem(ctx.position):
        problems.append(ctx.cfg.devices.position_problem(ctx.position))
    disk = check_disk(ctx.cfg, ctx.out_dir, process=process)
    if disk:
        problems.append(disk)
    calibration = check_calibration(ctx.cfg)
    problems += calibration_problems(ctx, calibration)
    if problems:
        raise PreflightError("; ".join(problems))
    return calibration
