"""The ``fusion`` stage: pushbroom cube + depth -> hyperspectral point cloud (000_..., 2.3, 3.4).

Needs ``inputs.calibration`` (the station's pushbroom calibration as a dict); refuses a missing
one or one made for another station. Leaves the cloud in ``products.data["clouds"]`` (a list,
one cloud per view: the pushbroom has one) for correction and traits, and writes ``cloud.ply``
(spectra per point), ``cube.hdr``/``cube.raw`` (ENVI, BIL; skipped with
``inputs.extra["export_cube"] = False``, since it doubles the capture's size) and
``quicklook.png``. ``inputs.extra["fusion_options"]`` (a dict of
:class:`processing.fusion.FusionOptions` fields) and ``inputs.extra["dark_dn"]`` (DN offset for
the NDVI of the quick look and PLY) are optional.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from calibration.model import CalibrationError, PushbroomCalibration
from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from processing.export import ply_sidecar_path, write_envi, write_ply
from processing.figures import depth_figure, plant_figure
from processing.fusion import FusionOptions, fuse_pushbroom
from processing.segmentation import ndvi


class StageInputError(ValueError):
    """A stage cannot run on this capture; the message says which input is missing or wrong."""


def pushbroom_calibration(inputs: CaptureInputs) -> PushbroomCalibration:
    station_id = getattr(inputs.station, "station_id", None)
    if inputs.calibration is None:
        raise CalibrationError(f"capture {inputs.capture_id}: no calibration; run `plantfuse calibrate gauge` "
                               f"for station {station_id!r} (processing.calibration in the station file)")
    cal = PushbroomCalibration.from_dict(inputs.calibration, source=f"capture {inputs.capture_id} calibration")
    if station_id is not None and cal.station_id != station_id:
        raise CalibrationError(f"capture {inputs.capture_id}: calibration is for station {cal.station_id!r}, "
                               f"not {station_id!r}; refusing to use it")
    return cal


def spectral_calibration(inputs: CaptureInputs):
    """(the station's spectral calibration or None, a note saying which): from
    ``inputs.extra["spectral_calibration"]`` (a path), else ``<calibration folder>/<station_id>.spectral.json``
    when it exists (``plantfuse calibrate spectral``). A file that exists but is broken or made for
    another station or frame is an error, not silently skipped."""
    from calibration.spectral import load_spectral_calibration

    cfg = inputs.station
    path = inputs.extra.get("spectral_calibration")
    if path is None and cfg is not None and getattr(cfg, "processing", None) is not None:
        from plantfuse_station.geometry import spectral_calibration_path

        path = spectral_calibration_path(cfg)
    if path is None or not Path(path).exists():
        return None, f"none (no spectral calibration at {path}; run `plantfuse calibrate spectral`)"
    cube = inputs.cube
    shape = {} if cube is None else {"pixels": cube.shape[1], "bands": cube.shape[2]}
    spectral = load_spectral_calibration(path, getattr(cfg, "station_id", None), **shape)
    return spectral, f"smile, keystone, {len(spectral.bad_pixels)} bad pixels from {path} ({spectral.created_utc})"


def _require(inputs: CaptureInputs, *names: str) -> None:
    missing = [n for n in names if getattr(inputs, n) is None]
    if missing:
        raise StageInputError(f"capture {inputs.capture_id}: fusion needs {missing} (not in this capture)")


@register_stage("fusion", needs_calibration=True)
def fusion_stage(inputs: CaptureInputs, products: Products) -> None:
    if inputs.family != "pushbroom":
        raise StageInputError(f"capture {inputs.capture_id}: the fusion stage is for the pushbroom family, "
                              f"not {inputs.family!r} (the snapshot station registers its views instead)")
    _require(inputs, "depth", "cube", "depth_stage_position_mm", "line_positions_mm")
    cal = pushbroom_calibration(inputs)
    assert inputs.depth is not None and inputs.cube is not None and inputs.depth_stage_position_mm is not None
    options = FusionOptions(**inputs.extra.get("fusion_options", {}))
    spectral, spectral_note = spectral_calibration(inputs)
    t0 = time.perf_counter()
    # the depth camera's lens: the station's calibrated intrinsics (plantfuse calibrate intrinsics
    # --camera depth) where it has them, else the factory calibration the sensor reports
    from plantfuse_station.stages.stage_files import area_intrinsics

    depth_intr = area_intrinsics(inputs.station).get("depth", inputs.depth.intrinsics)
    cloud = fuse_pushbroom(inputs.depth.depth_mm, depth_intr, cal, inputs.depth_stage_position_mm,
                           inputs.cube, inputs.line_positions_mm, inputs.wavelengths_nm, options, spectral)
    seconds = time.perf_counter() - t0
    cloud.meta.update(capture_id=inputs.capture_id, plant_id=inputs.plant_id)
    products.data["clouds"] = [cloud]

    offset = float(inputs.extra.get("dark_dn", 0.0))
    vi = ndvi(cloud.spectra, cloud.wavelengths_nm, offset=offset) if len(cloud) else np.zeros(0)
    ply = products.add_file("cloud_ply", write_ply(products.path("cloud.ply"), cloud, {"ndvi": vi.astype(np.float32)}))
    products.add_file("cloud_ply_bands", ply_sidecar_path(ply))
    if inputs.extra.get("export_cube", True):
        hdr, raw = write_envi(products.path("cube"), inputs.cube, inputs.wavelengths_nm,
                             extra={"plantfuse capture": inputs.capture_id})
        products.add_file("cube_hdr", hdr)
        products.add_file("cube_raw", raw)
    # top views in mm (colour composite, height, NDVI) and the depth frame with its colour bar
    products.add_file("quicklook_png", plant_figure(
        products.path("quicklook.png"), cloud, vi, offset=offset,
        title=f"{inputs.capture_id} · plant {inputs.plant_id} · fused cloud, {len(cloud)} points"))
    products.add_file("depth_png", depth_figure(products.path("depth.png"), inputs.depth.depth_mm,
                                                title=f"depth frame (mean of {inputs.depth.frames_averaged} frames)"
                                                if inputs.depth.frames_averaged > 1 else "depth frame"))
    counts = cloud.meta["counts"]
    products.metrics.update({
        "fusion_points": counts["fused"], "fusion_seconds": seconds,
        "fusion_dropped": {k: v for k, v in counts.items() if k not in ("fused", "depth_pixels")},
        "fusion_frame": cloud.meta["frame"], "fusion_positions_smoothed": cloud.meta["positions_smoothed"],
        "fusion_spectral_correction": spectral_note})
