"""The ``correction`` stage's part for a several-head pushbroom station (000_..., section 3.4).

The light-field correction (001_..., Fig. 3B) predicts, per point, what *its own camera* reads of
the reference material at the point's light-field features; a reference model is trained for one
camera (its response, its view geometry), so another head's does not apply. So:

* the primary head: its corrected cloud (the one-head stage's) becomes its entry in
  ``products.data.head_clouds``;
* every other head with a reference model of its own (``<station_id>.<head>.reference.json``,
  :func:`plantfuse_station.geometry.reference_model_path`): its DN cloud
  (``products.data.head_clouds_dn``) corrected with it, written as ``reflectance_<head>.ply``;
* every other head without one keeps the fusion's flat-white reflectance (per point
  ``flat_white`` = 1: :func:`processing.flat_white.flat_white_reflectance`), and the metrics say so.

Then the heads are merged again (:func:`plantfuse_station.stages.fusion_heads.merge_and_write`),
so ``merged_cloud.ply`` holds reflectance from every head.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from plantfuse_station.geometry import reference_model_path
from plantfuse_station.stages.fusion_heads import head_reflectance_method, merge_and_write
from plantfuse_station.stages.pipeline import CaptureInputs, Products
from processing.cloud import SpectralCloud
from processing.correction import AnnReference, CorrectionBounds, SearchReference, correct_cloud
from processing.export import ply_sidecar_path, write_ply

__all__ = ["correct_other_heads"]


def correct_other_heads(
    inputs: CaptureInputs, products: Products, primary: SpectralCloud, lamps: np.ndarray
) -> dict[str, str]:
    """Put the corrected primary cloud and every other head's reflectance in
    ``products.data.head_clouds``, merge again; returns per head what its reflectance is."""
    clouds = dict(products.data.head_clouds or {})
    dn = products.data.head_clouds_dn or {}
    names = inputs.station.head_names()
    clouds[names[0]] = primary
    notes = {names[0]: "light-field (the station's reference model)"}
    for name in names[1:]:
        if name not in clouds:
            continue
        path = reference_model_path(inputs.station, name)
        if not path.exists() or name not in dn:
            notes[name] = (
                f"{head_reflectance_method(clouds[name])} (no reference model of its own at "
                f"{path}: `plantfuse calibrate reference --head {name}` would make it)"
            )
            continue
        clouds[name] = _correct_head(inputs, products, name, dn[name], path, lamps)
        notes[name] = f"light-field ({path})"
    products.data.head_clouds = clouds
    merge_and_write(inputs, products)
    return notes


def _correct_head(
    inputs: CaptureInputs,
    products: Products,
    name: str,
    cloud: SpectralCloud,
    path: Path,
    lamps: np.ndarray,
) -> SpectralCloud:
    """Head ``name``'s DN cloud corrected with its own reference model at ``path``."""
    from calibration.reference_model import load_reference_model
    from plantfuse_station.stages.fusion_heads import head_integration_ms

    model = load_reference_model(path, inputs.station.station_id)
    if model.dark_dn is None or model.reference_reflectance is None:
        raise ValueError(f"{path}: the reference model lacks dark_dn or reference_reflectance")
    if len(cloud.wavelengths_nm) != len(model.wavelengths_nm):
        raise ValueError(
            f"head {name}: cloud bands do not match its reference model's "
            f"({len(cloud.wavelengths_nm)} vs {len(model.wavelengths_nm)})"
        )
    opt = inputs.options
    predictor = AnnReference(model) if opt.correction_method == "ann" else SearchReference(model)
    bit_depth = next(
        h.line_camera.bit_depth for h in inputs.station.devices.head_list() if h.name == name
    )
    dark = (
        np.zeros(len(cloud.wavelengths_nm))
        if cloud.dark_frame_subtracted
        else np.asarray(model.dark_dn, float)
    )
    rc, _ = correct_cloud(
        cloud,
        predictor,
        lamps,
        head_integration_ms(inputs, name),
        dark,
        model.reference_reflectance,
        (1 << bit_depth) - 1,
        CorrectionBounds(),
        model.y_max,
        edge_radius_px=int(opt.edge_radius_px),
        window=int(opt.normal_window),
        normal_residual_factor=opt.normal_residual_factor,
        keep=(),
    )
    rc = dataclasses.replace(
        rc, attributes={**rc.attributes, "flat_white": np.zeros(len(rc), np.uint8)}
    )
    flags = rc.reflectance_flags
    extra = (
        {}
        if flags is None
        else {"reflectance_flags": np.bitwise_or.reduce(flags, axis=1).astype(np.int32)}
    )
    ply = write_ply(products.path(f"reflectance_{name}.ply"), rc, extra)
    products.add_file(f"reflectance_{name}_ply", ply)
    products.add_file(f"reflectance_{name}_ply_bands", ply_sidecar_path(ply))
    return rc
