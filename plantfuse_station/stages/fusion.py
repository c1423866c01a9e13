"""The ``fusion`` stage: pushbroom cube + depth -> hyperspectral point cloud (000_..., 2.3, 3.4).

Needs the station's pushbroom calibration (``inputs.calibration``); refuses one made for another
station. Gives ``products.data.clouds`` (one cloud per view: the pushbroom has one) for correction
and traits, and writes ``cloud.ply`` (spectra per point), ``cube.hdr``/``cube.raw`` (ENVI, BIL;
skipped with ``inputs.options.export_cube = False``, since it doubles the capture's size) and
``quicklook.png``. ``inputs.options.fusion`` (:class:`processing.fusion.FusionOptions`) and
``inputs.options.dark_dn`` (DN offset for the NDVI of the quick look and PLY, for a capture without
dark lines) set the rest.

Radiometry: the capture's own dark frame (``inputs.dark_frame``, from its dark lines) is
subtracted per pixel and band and the white reference's flat field divides it out
(:mod:`processing.radiometry`); the cloud's ``dark_frame_subtracted`` says whether the spectra are
DN above dark. ``inputs.options.white_reference`` overrides the white reference's path.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from calibration.model import CalibrationError, PushbroomCalibration
from calibration.spectral import SpectralCalibration
from calibration.white import WhiteReference
from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from processing.export import ply_sidecar_path, write_envi, write_ply
from processing.figures import Caption, depth_figure, plant_figure
from processing.fusion import fuse_pushbroom
from processing.radiometry import Radiometry
from processing.segmentation import ndvi


class StageInputError(ValueError):
    """A stage cannot run on this capture; the message says which input is missing or wrong."""


def pushbroom_calibration(inputs: CaptureInputs) -> PushbroomCalibration:
    station_id = inputs.station.station_id
    if inputs.calibration is None:
        raise CalibrationError(
            f"capture {inputs.capture_id}: no calibration; run `plantfuse calibrate gauge` "
            f"for station {station_id!r} (processing.calibration in the station file)"
        )
    cal = inputs.calibration.pushbroom(f"capture {inputs.capture_id} calibration")
    if cal.station_id != station_id:
        raise CalibrationError(
            f"capture {inputs.capture_id}: calibration is for station {cal.station_id!r}, "
            f"not {station_id!r}; refusing to use it"
        )
    return cal


def spectral_calibration(inputs: CaptureInputs) -> tuple[SpectralCalibration | None, str]:
    """(the station's spectral calibration or None, a note saying which): from
    ``inputs.options.spectral_calibration`` (a path), else ``<calibration folder>/<station_id>.spectral.json``
    when it exists (``plantfuse calibrate spectral``). A file that exists but is broken or made for
    another station or frame is an error, not silently skipped."""
    from calibration.spectral import load_spectral_calibration
    from plantfuse_station.geometry import spectral_calibration_path

    cfg = inputs.station
    path = inputs.options.spectral_calibration
    if path is None:
        path = spectral_calibration_path(cfg)
    if path is None or not Path(path).exists():
        return None, f"none (no spectral calibration at {path}; run `plantfuse calibrate spectral`)"
    cube = inputs.cube
    if cube is None:
        spectral = load_spectral_calibration(path, cfg.station_id)
    else:
        spectral = load_spectral_calibration(
            path, cfg.station_id, pixels=cube.shape[1], bands=cube.shape[2]
        )
    return (
        spectral,
        f"smile, keystone, {len(spectral.bad_pixels)} bad pixels from {path} ({spectral.created_utc})",
    )


def white_reference(inputs: CaptureInputs) -> tuple[WhiteReference | None, str]:
    """(the station's white reference or None, a note): ``inputs.options.white_reference`` (a path),
    else ``<calibration folder>/<station_id>.white.npz`` when it exists (``plantfuse calibrate white``);
    a broken one, or one of another station or frame, is an error."""
    from calibration.white import load_white_reference

    cfg = inputs.station
    path = inputs.options.white_reference
    if path is None:
        from plantfuse_station.geometry import white_reference_path

        path = white_reference_path(cfg)
    if path is None or not Path(path).exists():
        return None, f"none (no white reference at {path}; run `plantfuse calibrate white`)"
    cube = inputs.cube
    shape = {} if cube is None else {"pixels": cube.shape[1], "bands": cube.shape[2]}
    ref = load_white_reference(path, cfg.station_id, **shape)
    return ref, f"{path} ({ref.created_utc}, {len(ref.dead)} dead pixels)"


def radiometry(
    inputs: CaptureInputs, products: Products
) -> tuple[Radiometry, WhiteReference | None]:
    """(:class:`processing.radiometry.Radiometry`, white reference or None): the capture's own dark
    frame (its dark lines) and the white reference's flat field. A recording without dark lines
    (made before captures took them) keeps its DN; the correction stage then subtracts the
    reference model's dark level, and the products say so."""
    white, white_note = white_reference(inputs)
    if inputs.dark_frame is not None:
        dark_note = f"capture's own: mean of {inputs.dark_lines} dark lines"
    else:
        dark_note = (
            "none in this capture: the correction stage uses the reference model's dark level"
        )
        products.warn(
            "fusion",
            f"capture {inputs.capture_id} has no dark lines (recorded before captures took "
            f"them, or capture.dark_lines: 0): spectra keep the sensor's dark level; the "
            f"correction stage subtracts the reference model's, which misses this capture's "
            f"dark current and per-pixel offsets",
        )
    rad = Radiometry(
        inputs.dark_frame,
        None if white is None else white.gain,
        f"dark: {dark_note}; flat field: {white_note}",
    )
    return rad, white


def backlash_corrected(inputs: CaptureInputs) -> tuple[np.ndarray | None, str]:
    """The line positions, those of a reverse scan shifted by the stage's ``backlash_mm``: the
    depth frame and a forward scan are taken with the play taken up in the + direction (the
    stage arrives at the scan start moving +), a reverse scan with it taken up the other way, so
    its carriage is ``backlash_mm`` ahead of where the motor position says, relative to them."""
    pos = inputs.line_positions_mm
    cfg = inputs.station
    b = (
        float(getattr(cfg.devices.stage, "backlash_mm", 0.0) or 0.0)
        if cfg.devices.stage is not None
        else 0.0
    )
    if pos is None or not b or getattr(cfg.capture, "direction", "forward") != "reverse":
        return pos, "none" if not b else "none (a forward scan)"
    return np.asarray(
        pos, float
    ) + b, f"reverse scan: positions + {b:g} mm (devices.stage.backlash_mm)"


@register_stage(
    "fusion",
    families=("pushbroom",),
    needs=("calibration", "depth", "cube", "depth_stage_position_mm", "line_positions_mm"),
    uses=("wavelengths_nm",),
    gives=("clouds",),
)
def fusion_stage(inputs: CaptureInputs, products: Products) -> None:
    depth, cube, depth_x = inputs.depth, inputs.cube, inputs.depth_stage_position_mm
    if depth is None or cube is None or depth_x is None:  # checked by the pipeline (needs)
        raise StageInputError(
            f"capture {inputs.capture_id}: fusion needs depth, cube and depth_stage_position_mm"
        )
    cal = pushbroom_calibration(inputs)
    spectral, spectral_note = spectral_calibration(inputs)
    rad, white = radiometry(inputs, products)
    positions, backlash_note = backlash_corrected(inputs)
    t0 = time.perf_counter()
    # the depth camera's lens: the station's calibrated intrinsics (plantfuse calibrate intrinsics
    # --camera depth) where it has them, else the factory calibration the sensor reports
    from plantfuse_station.stages.stage_files import area_intrinsics

    depth_intr = area_intrinsics(inputs.station).get("depth", depth.intrinsics)
    cloud = fuse_pushbroom(
        depth.depth_mm,
        depth_intr,
        cal,
        depth_x,
        cube,
        positions,
        inputs.wavelengths_nm,
        inputs.options.fusion,
        spectral,
        rad,
        None if white is None else white.dead_mask(),
    )
    seconds = time.perf_counter() - t0
    cloud.meta.update(capture_id=inputs.capture_id, plant_id=inputs.plant_id)
    products.data.clouds = [cloud]

    offset = 0.0 if cloud.dark_frame_subtracted else float(inputs.options.dark_dn)
    cloud.meta["radiometry"] = rad.note  # provenance (products.json), read by no other stage
    vi = ndvi(cloud.spectra, cloud.wavelengths_nm, offset=offset) if len(cloud) else np.zeros(0)
    ply = products.add_file(
        "cloud_ply", write_ply(products.path("cloud.ply"), cloud, {"ndvi": vi.astype(np.float32)})
    )
    products.add_file("cloud_ply_bands", ply_sidecar_path(ply))
    if inputs.options.export_cube:
        hdr, raw = write_envi(
            products.path("cube"),
            cube,
            inputs.wavelengths_nm,
            extra={"plantfuse capture": inputs.capture_id},
        )
        products.add_file("cube_hdr", hdr)
        products.add_file("cube_raw", raw)
    # top views in mm (colour composite, height, NDVI) and the depth frame with its colour bar
    caption = Caption(inputs.capture_id, inputs.plant_id, family="pushbroom")
    products.add_file(
        "quicklook_png",
        plant_figure(
            products.path("quicklook.png"),
            cloud,
            vi,
            offset=offset,
            caption=caption,
            title=f"fused cloud seen from above, {len(cloud)} points",
        ),
    )
    products.add_file(
        "depth_png",
        depth_figure(
            products.path("depth.png"),
            depth.depth_mm,
            title=f"depth frame (mean of {depth.frames_averaged} frames)"
            if depth.frames_averaged > 1
            else "depth frame",
            caption=caption,
        ),
    )
    if inputs.heads:  # a several-head station: every head fused and merged
        from plantfuse_station.stages.fusion_heads import fuse_other_heads

        fuse_other_heads(inputs, products, cloud, white, spectral)
    counts = cloud.meta["counts"]
    products.metrics.update(
        {
            "fusion_points": counts["fused"],
            "fusion_seconds": seconds,
            "fusion_dropped": {
                k: v for k, v in counts.items() if k not in ("fused", "depth_pixels")
            },
            "fusion_frame": cloud.frame,
            "fusion_positions_smoothed": cloud.meta["positions_smoothed"],
            "fusion_spectral_correction": spectral_note,
            "fusion_radiometry": rad.note,
            "fusion_backlash": backlash_note,
        }
    )
