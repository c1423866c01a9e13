"""The ``fusion`` stage: pushbroom cube + depth -> hyperspectral point cloud (000_..., 2.3, 3.4).

Needs ``inputs.calibration`` (the station's pushbroom calibration as a dict); refuses a missing
one or one made for another station. Leaves the cloud in ``products.data["clouds"]`` (a list,
one cloud per view: the pushbroom has one) for correction and traits, and writes ``cloud.ply``
(spectra per point), ``cube.hdr``/``cube.raw`` (ENVI, BIL; skipped with
``inputs.extra["export_cube"] = False``, since it doubles the capture's size) and
``quicklook.png``. ``inputs.extra["fusion_options"]`` (a dict of
:class:`processing.fusion.FusionOptions` fields) and ``inputs.extra["dark_dn"]`` (DN offset for
the NDVI of the quick look and PLY, for a capture without dark lines) are optional.

Radiometry (issue 15): the capture's own dark frame (``inputs.dark_frame``, from its dark lines) is
subtracted per pixel and band and the white reference's flat field divides it out
(:mod:`processing.radiometry`); the cloud's ``meta["dark_subtracted"]`` says whether the spectra
are DN above dark. ``inputs.extra["white_reference"]`` overrides the white reference's path.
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


def white_reference(inputs: CaptureInputs):
    """(the station's white reference or None, a note): ``inputs.extra["white_reference"]`` (a path),
    else ``<calibration folder>/<station_id>.white.npz`` when it exists (``plantfuse calibrate white``);
    a broken one, or one of another station or frame, is an error."""
    from calibration.white import load_white_reference

    cfg = inputs.station
    path = inputs.extra.get("white_reference")
    if path is None and cfg is not None and getattr(cfg, "processing", None) is not None:
        from plantfuse_station.geometry import white_reference_path

        path = white_reference_path(cfg)
    if path is None or not Path(path).exists():
        return None, f"none (no white reference at {path}; run `plantfuse calibrate white`)"
    cube = inputs.cube
    shape = {} if cube is None else {"pixels": cube.shape[1], "bands": cube.shape[2]}
    ref = load_white_reference(path, getattr(cfg, "station_id", None), **shape)
    return ref, f"{path} ({ref.created_utc}, {len(ref.dead)} dead pixels)"


def radiometry(inputs: CaptureInputs, products: Products):
    """(:class:`processing.radiometry.Radiometry`, white reference or None): the capture's own dark
    frame (its dark lines) and the white reference's flat field. A recording without dark lines
    (made before captures took them) keeps its DN; the correction stage then subtracts the
    reference model's dark level, and the products say so."""
    from processing.radiometry import Radiometry

    white, white_note = white_reference(inputs)
    if inputs.dark_frame is not None:
        dark_note = f"capture's own: mean of {inputs.dark_lines} dark lines"
    else:
        dark_note = "none in this capture: the correction stage uses the reference model's dark level"
        products.warn("fusion", f"capture {inputs.capture_id} has no dark lines (recorded before captures took "
                                f"them, or capture.dark_lines: 0): spectra keep the sensor's dark level; the "
                                f"correction stage subtracts the reference model's, which misses this capture's "
                                f"dark current and per-pixel offsets")
    rad = Radiometry(inputs.dark_frame, None if white is None else white.gain,
                     f"dark: {dark_note}; flat field: {white_note}")
    return rad, white


def backlash_corrected(inputs: CaptureInputs) -> tuple[np.ndarray | None, str]:
    """The line positions, those of a reverse scan shifted by the stage's ``backlash_mm``: the
    depth frame and a forward scan are taken with the play taken up in the + direction (the
    stage arrives at the scan start moving +), a reverse scan with it taken up the other way, so
    its carriage is ``backlash_mm`` ahead of where the motor position says, relative to them."""
    pos = inputs.line_positions_mm
    cfg = inputs.station
    stage = getattr(getattr(cfg, "devices", None), "stage", None)
    plan = getattr(cfg, "capture", None)
    b = float(getattr(stage, "backlash_mm", 0.0) or 0.0)
    if pos is None or not b or getattr(plan, "direction", "forward") != "reverse":
        return pos, "none" if not b else "none (a forward scan)"
    return np.asarray(pos, float) + b, f"reverse scan: positions + {b:g} mm (devices.stage.backlash_mm)"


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
    rad, white = radiometry(inputs, products)
    positions, backlash_note = backlash_corrected(inputs)
    t0 = time.perf_counter()
    cloud = fuse_pushbroom(inputs.depth.depth_mm, inputs.depth.intrinsics, cal, inputs.depth_stage_position_mm,
                           inputs.cube, positions, inputs.wavelengths_nm, options, spectral,
                           rad, None if white is None else white.dead_mask())
    seconds = time.perf_counter() - t0
    cloud.meta.update(capture_id=inputs.capture_id, plant_id=inputs.plant_id)
    products.data["clouds"] = [cloud]

    offset = 0.0 if cloud.meta["dark_subtracted"] else float(inputs.extra.get("dark_dn", 0.0))
    cloud.meta["radiometry"] = rad.note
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
        "fusion_spectral_correction": spectral_note, "fusion_radiometry": rad.note,
        "fusion_backlash": backlash_note})
