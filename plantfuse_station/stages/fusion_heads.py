"""The ``fusion`` stage's part for a several-head pushbroom station (000_..., section 3.4).

Every other head's cloud is fused as the primary head's is (:func:`processing.fusion.fuse_pushbroom`)
with that head's section of the calibration file (:func:`calibration.gauge_heads.head_calibration`);
then all heads are merged in the station frame (:func:`processing.heads_merge.merge_heads`: the
better view's spectrum where two heads saw the same surface, per-point ``head`` and ``shared``).
Gives ``products.data.head_clouds`` and ``products.data.merged_cloud``, writes ``cloud_<head>.ply``
per other head and ``merged_cloud.ply`` (scalars ``head``, ``shared``, ``ndvi``), and reports the
points per head, where the merged spectra come from and the head-to-head disagreement on shared
surface (median distance along the normal) in the metrics.

Every other head's radiometry is its own: its dark lines, its white reference
(``<station_id>.<head>.white.npz``, ``plantfuse calibrate white``: flat field and dead pixels) and
its spectral calibration (``<station_id>.<head>.spectral.json``, ``plantfuse calibrate spectral``:
smile, keystone, bad pixels), and its spectra are in flat-white reflectance
(:func:`processing.flat_white.flat_white_reflectance`, per point ``flat_white`` = 1; the correction
stage replaces it by the light-field correction for a head with a reference model of its own). A
head without a white reference (or a capture without its dark lines) keeps DN above dark, with a
warning that names the command; the model stage then refuses to mix it with reflectance.
"""

from __future__ import annotations

import json

import numpy as np
from pydantic import JsonValue

from calibration.gauge_heads import head_calibration
from calibration.model import CalibrationError
from calibration.spectral import SpectralCalibration
from calibration.white import WhiteReference, panel_signal_per_ms
from plantfuse_station.stages.pipeline import CaptureInputs, Products
from processing.correction import cloud_normals
from processing.cloud import SpectralCloud
from processing.export import ply_sidecar_path, write_ply
from processing.flat_white import flat_white_reflectance
from processing.fusion import fuse_pushbroom
from processing.heads_merge import merge_heads
from processing.radiometry import Radiometry
from processing.segmentation import ndvi


def head_cloud(
    inputs: CaptureInputs, name: str, head: CaptureInputs
) -> tuple[SpectralCloud, SpectralCloud]:
    """Head ``name``'s cloud in the station frame with its calibration section: (in flat-white
    reflectance, or DN without a white reference or dark lines; its fused DN cloud)."""
    if inputs.calibration is None:
        raise CalibrationError(f"capture {inputs.capture_id}: no calibration for head {name}")
    where = f"capture {inputs.capture_id} calibration"
    cal = head_calibration(dict(inputs.calibration.document), name, where)
    if cal.station_id != inputs.station.station_id:
        raise CalibrationError(
            f"{where}: head {name}'s calibration is for station {cal.station_id!r}, "
            f"not {inputs.station.station_id!r}; refusing to use it"
        )
    if head.depth is None or head.cube is None or head.depth_stage_position_mm is None:
        raise ValueError(f"capture {inputs.capture_id}: head {name} has no depth frame or lines")
    dark = (
        f"mean of {head.dark_lines} dark lines of its own"
        if head.dark_frame is not None
        else "none in this capture (spectra keep the sensor's dark level)"
    )
    shape = head.cube.shape[1:]
    white, white_note = head_white_reference(inputs, name, (int(shape[0]), int(shape[1])))
    spectral, spectral_note = head_spectral_calibration(
        inputs, name, (int(shape[0]), int(shape[1]))
    )
    rad = Radiometry(
        head.dark_frame,
        None if white is None else white.gain,
        f"dark: {dark}; flat field: {white_note}",
    )
    dead = None if white is None else white.dead_mask()
    cloud = fuse_pushbroom(
        head.depth.depth_mm,
        head.depth.intrinsics,
        cal,
        head.depth_stage_position_mm,
        head.cube,
        head.line_positions_mm,
        head.wavelengths_nm,
        inputs.options.fusion,
        spectral,
        rad,
        dead,
    )
    cloud.meta.update(capture_id=inputs.capture_id, plant_id=inputs.plant_id, head=name)
    cloud.meta["radiometry"] = rad.note
    cloud.meta["spectral_correction"] = spectral_note
    if white is None or head.dark_frame is None:
        return cloud, cloud
    reflectance = flat_white_reflectance(
        cloud,
        panel_signal_per_ms(white),
        head_integration_ms(inputs, name),
        white.panel_reflectance,
        spectral,
        dead,
    )
    return reflectance, cloud


def head_integration_ms(inputs: CaptureInputs, name: str) -> float:
    """Head ``name``'s line camera integration time (ms), from the station file."""
    for h in inputs.station.devices.head_list():
        if h.name == name:
            return float(h.line_camera.integration_ms)
    raise ValueError(f"station {inputs.station.station_id!r} has no head {name!r}")


def head_white_reference(
    inputs: CaptureInputs, name: str, shape: tuple[int, int]
) -> tuple[WhiteReference | None, str]:
    """(head ``name``'s white reference or None, a note): ``<station_id>.<head>.white.npz``. A
    broken one, or one made for another station, head or frame, is an error; the primary head's
    is never used for another head (its pixels' response is another sensor's)."""
    from pathlib import Path

    from calibration.white import load_white_reference
    from plantfuse_station.geometry import white_reference_path

    path = white_reference_path(inputs.station, name)
    if not Path(path).exists():
        return None, (
            f"none (no white reference at {path}; run `plantfuse calibrate white --head {name}`)"
        )
    ref = load_white_reference(path, inputs.station.station_id, shape[0], shape[1], head=name)
    return ref, f"{path} ({ref.created_utc}, {len(ref.dead)} dead pixels)"


def head_spectral_calibration(
    inputs: CaptureInputs, name: str, shape: tuple[int, int]
) -> tuple[SpectralCalibration | None, str]:
    """(head ``name``'s spectral calibration or None, a note): ``<station_id>.<head>.spectral.json``
    (``plantfuse calibrate spectral --head NAME``); a broken one is an error."""
    from pathlib import Path

    from calibration.spectral import load_spectral_calibration
    from plantfuse_station.geometry import spectral_calibration_path

    path = spectral_calibration_path(inputs.station, name)
    if not Path(path).exists():
        return None, (
            f"none (no spectral calibration at {path}; run `plantfuse calibrate spectral "
            f"--head {name}`): the nominal band centres"
        )
    cal = load_spectral_calibration(
        path, inputs.station.station_id, pixels=shape[0], bands=shape[1]
    )
    made_for = cal.metrics.get("head")
    if made_for is not None and made_for != name:
        raise CalibrationError(
            f"{path}: spectral calibration is for head {made_for!r}, not {name!r}"
        )
    return cal, f"smile, keystone, {len(cal.bad_pixels)} bad pixels from {path} ({cal.created_utc})"


def fuse_other_heads(
    inputs: CaptureInputs,
    products: Products,
    primary: SpectralCloud,
    primary_white: WhiteReference | None = None,
    primary_spectral: SpectralCalibration | None = None,
) -> None:
    """Fuse every other head, merge all heads, write their files and metrics. The primary head's
    entry in ``products.data.head_clouds`` is its flat-white reflectance when it has a white
    reference (its DN cloud stays ``products.data.clouds[0]`` for the correction stage, which
    replaces the entry by the light-field corrected cloud)."""
    names = inputs.station.head_names()
    first = primary
    if primary_white is not None and primary.dark_frame_subtracted:
        first = flat_white_reflectance(
            primary,
            panel_signal_per_ms(primary_white),
            head_integration_ms(inputs, names[0]),
            primary_white.panel_reflectance,
            primary_spectral,
            primary_white.dead_mask(),
        )
    clouds = {names[0]: first}
    dn = {names[0]: primary}
    for name, head in inputs.heads.items():
        clouds[name], dn[name] = head_cloud(inputs, name, head)
        if clouds[name].quantity == "dn":
            products.warn(
                "fusion",
                f"head {name}: {clouds[name].meta.get('radiometry', '')}: its spectra stay DN "
                f"above dark, not reflectance; the plant model refuses to mix them with "
                f"reflectance (run `plantfuse calibrate white --config STATION --head {name}`)",
            )
        ply = products.add_file(
            f"cloud_{name}_ply", write_ply(products.path(f"cloud_{name}.ply"), clouds[name])
        )
        products.add_file(f"cloud_{name}_ply_bands", ply_sidecar_path(ply))
    products.data.head_clouds = clouds
    products.data.head_clouds_dn = dn
    merge_and_write(inputs, products)


def merge_and_write(inputs: CaptureInputs, products: Products) -> None:
    """Merge ``products.data.head_clouds`` (:func:`processing.heads_merge.merge_heads`), write
    ``merged_cloud.ply`` and the merge's metrics. Heads whose spectra are not one quantity (a head
    left in DN beside reflectance) are not merged: a warning says which."""
    clouds = products.data.head_clouds or {}
    names = inputs.station.head_names()
    order = [n for n in names if n in clouds]
    quantities = {n: clouds[n].quantity for n in order}
    if len(set(quantities.values())) > 1:
        products.data.merged_cloud = None
        products.warn(
            "fusion",
            f"the heads' spectra are not one quantity ({quantities}): merged_cloud.ply not "
            f"written (calibrate every head's white reference)",
        )
        return
    stage_at = {names[0]: inputs.depth_stage_position_mm}
    stage_at.update({n: h.depth_stage_position_mm for n, h in inputs.heads.items()})
    positions = [float(stage_at[n] or 0.0) for n in order]  # head_cloud checked each is set
    normals = [cloud_normals(clouds[n]) for n in order]
    merged = merge_heads([clouds[n] for n in order], order, normals, positions)
    products.data.merged_cloud = merged.cloud
    m = merged.cloud
    offset = 0.0 if m.quantity != "dn" or m.dark_frame_subtracted else float(inputs.options.dark_dn)
    vi = ndvi(m.spectra, m.wavelengths_nm, offset=offset) if len(m) else np.zeros(0)
    ply = products.add_file(
        "merged_cloud_ply",
        write_ply(
            products.path("merged_cloud.ply"),
            m,
            {
                "head": m.attributes["head"],
                "shared": m.attributes["shared"].astype(np.uint8),
                "flat_white": m.attributes["flat_white"].astype(np.uint8),
                "ndvi": vi.astype(np.float32),
            },
        ),
    )
    products.add_file("merged_cloud_ply_bands", ply_sidecar_path(ply))
    figures: dict[str, JsonValue] = json.loads(
        json.dumps(
            {
                "fusion_heads": order,
                "fusion_head_points": merged.points_per_head,
                "fusion_merged_points": len(m),
                "fusion_merged_quantity": m.quantity,
                "fusion_merged_spectrum_from": merged.spectrum_from,
                "fusion_merged_shared_points": merged.shared_points,
                "fusion_merged_dropped_points": merged.dropped_points,
                "fusion_head_disagreement_mm": merged.disagreement_mm,
                "fusion_heads_radiometry": {
                    n: clouds[n].meta.get("radiometry", "") for n in inputs.heads
                },
                "fusion_heads_reflectance": {n: head_reflectance_method(clouds[n]) for n in order},
            }
        )
    )
    products.metrics.update(figures)


def head_reflectance_method(cloud: SpectralCloud) -> str:
    """What a head's spectra are: ``light-field``, ``flat-white`` or ``dn``."""
    if cloud.quantity == "dn":
        return "dn"
    fw = cloud.attributes.get("flat_white")
    return "flat-white" if fw is not None and len(fw) and bool(np.all(fw)) else "light-field"
