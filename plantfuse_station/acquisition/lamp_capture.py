"""Capture for the lamp-position calibration (:mod:`calibration.lamps`,
:mod:`calibration.lamp_pose`): the reference hemispheres at a few rig positions, each lamp alone,
depth averaged and the spectral frame auto-exposed, so each lamp's shading is seen without the
others'."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from calibration.lamp_pose import HemisphereView
from calibration.lamps import ShadingSamples, find_spheres, sphere_samples
from drivers.geometry import PinholeIntrinsics, Pose
from plantfuse_station.acquisition.reference_capture import ReferenceRig, _auto_exposure, _depth_average
from plantfuse_station.acquisition.station import Station


async def capture_hemisphere_views(station: Station, rig: ReferenceRig, positions: list[int], radius_mm: float,
                                   depth_frames: int = 5) -> tuple[dict[str, list[HemisphereView]], list[dict[str, Any]]]:
    """Per lamp name, the snapshot camera's view of the hemispheres at every rig position (linear
    signal above dark per ms, NaN where saturated; hemispheres from the averaged depth); and a
    report per position."""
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
            depth, dintr = await _depth_average(station, depth_frames)
            spheres = find_spheres(depth, dintr, radius_mm)
            entry: dict[str, Any] = {"rig_position": k, "spheres": len(spheres),
                                     "sphere_rms_mm": [round(s.rms_mm, 3) for s in spheres]}
            board = spheres[0].board_normal if spheres and spheres[0].board_normal is not None else np.array([0.0, 0.0, -1.0])
            for light, lcfg in zip(station.lights, cfg.devices.lights):
                for other in station.lights:
                    await other.set_on(other is light)
                await asyncio.sleep(lcfg.warmup_s)
                frame = await _auto_exposure(station, scfg.integration_ms, max_dn, 0.8, np.array([dark]))
                img = (frame.cube.astype(float).mean(axis=2) - dark) / frame.exposure_ms
                img[frame.cube.max(axis=2) >= max_dn - 2] = np.nan  # saturated
                out[light.name].append(HemisphereView(img, spheres, board, g))
            report.append(entry)
    finally:
        for light in station.lights:
            await light.set_on(False)
    return out, report


def shading_samples(views: list[HemisphereView], camera_pose: Pose, camera_intrinsics: PinholeIntrinsics
                    ) -> list[ShadingSamples]:
    """The hemisphere pixels of each view for :func:`calibration.lamps.fit_lamp`, with the camera
    at ``camera_pose`` (snapshot camera -> depth frame)."""
    return [sphere_samples(v.image, camera_intrinsics, camera_pose, v.spheres, v.group) for v in views]


async def capture_lamp_samples(station: Station, rig: ReferenceRig, positions: list[int], radius_mm: float,
                               camera_pose: Pose, camera_intrinsics: PinholeIntrinsics | None = None,
                               depth_frames: int = 5) -> tuple[dict[str, list[ShadingSamples]], list[dict[str, Any]]]:
    """Per lamp name, the shading samples of every rig position (depth frame); and a report.
    ``camera_pose``: the snapshot camera -> depth frame (the registration camera model)."""
    views, report = await capture_hemisphere_views(station, rig, positions, radius_mm, depth_frames)
    intr = camera_intrinsics or station.snapshot_camera.intrinsics  # type: ignore[union-attr]
    out = {name: shading_samples(v, camera_pose, intr) for name, v in views.items()}
    for entry, g in zip(report, range(len(report))):
        for name in out:
            entry[f"{name}_pixels"] = len(out[name][g].intensity)
    return out, report
