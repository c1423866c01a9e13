"""Capture for the lamp-position calibration (:mod:`calibration.lamps`,
:mod:`calibration.lamp_pose`): the reference hemispheres at a few rig positions, each lamp alone,
depth averaged and the spectral frame auto-exposed, so each lamp's shading is seen without the
others'."""

from __future__ import annotations

import asyncio
import dataclasses
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.lamp_pose import HemisphereView
from calibration.lamps import ShadingSamples, Sphere, find_spheres, sphere_samples
from calibration.model import PushbroomCalibration
from drivers.geometry import PinholeIntrinsics, Pose
from plantfuse_station.acquisition.reference_capture import (
    ReferenceRig,
    auto_exposure,
    depth_average,
)
from plantfuse_station.acquisition.station import Station


async def capture_hemisphere_views(
    station: Station,
    rig: ReferenceRig,
    positions: list[int],
    radius_mm: float,
    depth_frames: int = 5,
) -> tuple[dict[str, list[HemisphereView]], list[dict[str, Any]]]:
    """Per lamp name, the snapshot camera's view of the hemispheres at every rig position (linear
    signal above the dark taken right after it at the same exposure, per ms, NaN where saturated;
    hemispheres from the averaged depth); and a report per position."""
    cfg = station.config
    cam = station.snapshot_camera
    if cam is None or cfg.devices.snapshot_camera is None:
        raise ValueError(f"station {cfg.station_id!r} has no snapshot camera")
    scfg = cfg.devices.snapshot_camera
    max_dn = (1 << scfg.bit_depth) - 1
    for light in station.lights:
        await light.set_on(False)
    dark_frame = await cam.capture(scfg.integration_ms)
    dark = float(np.median(dark_frame.cube))
    out: dict[str, list[HemisphereView]] = {light.name: [] for light in station.lights}
    report: list[dict[str, Any]] = []
    try:
        for g, k in enumerate(positions):
            await rig.move_to(k)
            depth, dintr = await depth_average(station, depth_frames)
            spheres = find_spheres(depth, dintr, radius_mm)
            entry: dict[str, Any] = {
                "rig_position": k,
                "spheres": len(spheres),
                "sphere_rms_mm": [round(s.rms_mm, 3) for s in spheres],
            }
            board = (
                spheres[0].board_normal
                if spheres and spheres[0].board_normal is not None
                else np.array([0.0, 0.0, -1.0])
            )
            for light, lcfg in zip(station.lights, cfg.devices.lights):
                for other in station.lights:
                    await other.set_on(other is light)
                await asyncio.sleep(lcfg.warmup_s)
                frame = await auto_exposure(
                    station, scfg.integration_ms, max_dn, 0.8, np.array([dark])
                )
                # the dark at this exposure, per pixel: the sensor's dark signal varies across pixels
                # and grows with the exposure the auto-exposure chose
                await light.set_on(False)
                dark_now = await cam.capture(frame.exposure_ms)
                img = (
                    frame.cube.astype(float).mean(axis=2) - dark_now.cube.astype(float).mean(axis=2)
                ) / frame.exposure_ms
                img[frame.cube.max(axis=2) >= max_dn - 2] = np.nan  # saturated
                out[light.name].append(HemisphereView(img, spheres, board, g))
            report.append(entry)
    finally:
        for light in station.lights:
            await light.set_on(False)
    return out, report


def shading_samples(
    views: list[HemisphereView], camera_pose: Pose, camera_intrinsics: PinholeIntrinsics
) -> list[ShadingSamples]:
    """The hemisphere pixels of each view for :func:`calibration.lamps.fit_lamp`, with the camera
    at ``camera_pose`` (snapshot camera -> depth frame)."""
    return [
        sphere_samples(v.image, camera_intrinsics, camera_pose, v.spheres, v.group) for v in views
    ]


async def capture_lamp_samples(
    station: Station,
    rig: ReferenceRig,
    positions: list[int],
    radius_mm: float,
    camera_pose: Pose,
    camera_intrinsics: PinholeIntrinsics | None = None,
    depth_frames: int = 5,
) -> tuple[dict[str, list[ShadingSamples]], list[dict[str, Any]]]:
    """Per lamp name, the shading samples of every rig position (depth frame); and a report.
    ``camera_pose``: the snapshot camera -> depth frame (the registration camera model)."""
    views, report = await capture_hemisphere_views(station, rig, positions, radius_mm, depth_frames)
    intr = camera_intrinsics or station.snapshot_camera.intrinsics  # type: ignore[union-attr]
    out = {name: shading_samples(v, camera_pose, intr) for name, v in views.items()}
    for entry, g in zip(report, range(len(report))):
        for name in out:
            entry[f"{name}_pixels"] = len(out[name][g].intensity)
    return out, report


@dataclass
class PushbroomScan:
    """One lamp's scan of the hemispheres at one rig position (:mod:`calibration.pushbroom_lamps`)."""

    image: (
        np.ndarray
    )  # (lines, pixels): mean over the bands of DN above dark per ms; NaN where saturated
    line_positions_mm: np.ndarray  # the recorded stage position of each line
    depth_stage_position_mm: float
    spheres: list[Sphere]  # depth frame, from the rig position's averaged depth
    group: int


def _scan_image(
    mcap: Path, max_dn: int, integration_ms: float
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """The linear band-mean image, line positions, depth stage position and depth of a recorded scan."""
    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(mcap)
    if inputs.depth is None or inputs.cube is None or inputs.line_positions_mm is None:
        raise RuntimeError(
            f"{mcap}: the hemisphere scan has no depth frame, lines or line positions"
        )
    cube = np.asarray(inputs.cube)
    dark = (
        inputs.dark_frame if inputs.dark_frame is not None else np.zeros(cube.shape[1:], np.float32)
    )
    img = (cube.astype(np.float32) - dark[None]).mean(axis=2) / float(integration_ms)
    img[cube.max(axis=2) >= max_dn - 2] = np.nan
    return (
        img,
        np.asarray(inputs.line_positions_mm, float),
        float(inputs.depth_stage_position_mm or 0.0),
        np.asarray(inputs.depth.depth_mm, float),
    )


async def capture_pushbroom_hemisphere_scans(
    station: Station,
    rig: ReferenceRig,
    calibration: PushbroomCalibration,
    positions: list[int],
    radius_mm: float,
    work_dir: Path | None = None,
) -> tuple[dict[str, list[PushbroomScan]], list[dict[str, Any]]]:
    """Per lamp name, a recorded scan of the hemispheres at every rig position with that lamp
    alone (the capture sequence, ``station.config.capture.depth_frames`` depth frames each; the
    hemispheres from the mean of the position's depth frames, with the calibration's depth
    intrinsics); and a report per position."""
    cfg = station.config
    lcfg = cfg.devices.line_camera
    if station.line_camera is None or lcfg is None:
        raise ValueError(f"station {cfg.station_id!r} has no line camera")
    if calibration.depth_intrinsics is None:
        raise ValueError(
            "the pushbroom calibration lacks depth_intrinsics (plantfuse calibrate gauge writes them)"
        )
    own_dir = work_dir is None
    out_dir = Path(tempfile.mkdtemp(prefix="plantfuse-lamps-")) if own_dir else Path(work_dir)  # type: ignore[arg-type]
    out: dict[str, list[PushbroomScan]] = {light.name: [] for light in station.lights}
    report: list[dict[str, Any]] = []
    try:
        for g, k in enumerate(positions):
            await rig.move_to(k)
            got = await _scan_each_lamp(station, k, out_dir, keep=not own_dir)
            spheres = _spheres_of_position(
                [d for *_, d in got], calibration.depth_intrinsics, radius_mm
            )
            report.append(
                {
                    "rig_position": k,
                    "spheres": len(spheres),
                    "sphere_rms_mm": [round(s.rms_mm, 3) for s in spheres],
                }
            )
            for light, (img, pos, pd, _) in zip(station.lights, got):
                out[light.name].append(PushbroomScan(img, pos, pd, spheres, g))
    finally:
        for light in station.lights:
            await light.set_on(False)
        if own_dir:
            shutil.rmtree(out_dir, ignore_errors=True)
    return out, report


async def _scan_each_lamp(
    station: Station, k: int, out_dir: Path, keep: bool
) -> list[tuple[np.ndarray, np.ndarray, float, np.ndarray]]:
    """At rig position ``k``: one recorded scan per lamp with that lamp alone (the capture
    sequence switches only the lamps it is given), read back as :func:`_scan_image` does; the
    MCAP files are deleted unless ``keep``."""
    from plantfuse_station.acquisition.capture import run_capture

    lcfg = station.config.devices.line_camera
    assert lcfg is not None
    max_dn = (1 << lcfg.bit_depth) - 1
    loop = asyncio.get_running_loop()
    got = []
    for light in station.lights:
        for other in station.lights:
            await other.set_on(False)
        alone = dataclasses.replace(station, lights=[light])
        result, _ = await run_capture(alone, f"lamps-{k:02d}-{light.name}", out_dir, process=False)
        if not result.ok or result.mcap_path is None:
            raise RuntimeError(
                f"rig position {k}, lamp {light.name}: hemisphere scan "
                f"{result.outcome.outcome}: {result.outcome.reason}"
            )
        mcap = result.mcap_path
        got.append(
            await loop.run_in_executor(None, _scan_image, mcap, max_dn, float(lcfg.integration_ms))
        )
        if not keep:
            mcap.unlink(missing_ok=True)
    return got


def _spheres_of_position(
    depth_frames: list[np.ndarray], intrinsics: PinholeIntrinsics, radius_mm: float
) -> list[Sphere]:
    """The hemispheres found in the mean of a rig position's depth frames (a pixel missing from
    any frame is left out)."""
    depths = np.stack(depth_frames)
    with np.errstate(invalid="ignore"):
        depth = np.where(np.isfinite(depths).all(0), depths.mean(0), np.nan)
    return find_spheres(depth, intrinsics, radius_mm)
