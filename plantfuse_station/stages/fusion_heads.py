"""The ``fusion`` stage's part for a several-head pushbroom station (000_..., section 3.4).

Every other head's cloud is fused as the primary head's is (:func:`processing.fusion.fuse_pushbroom`)
with that head's section of the calibration file (:func:`calibration.gauge_heads.head_calibration`);
then all heads are merged in the station frame (:func:`processing.heads_merge.merge_heads`: the
better view's spectrum where two heads saw the same surface, per-point ``head`` and ``shared``).
Gives ``products.data.head_clouds`` and ``products.data.merged_cloud``, writes ``cloud_<head>.ply``
per other head and ``merged_cloud.ply`` (scalars ``head``, ``shared``, ``ndvi``), and reports the
points per head, where the merged spectra come from and the head-to-head disagreement on shared
surface (median distance along the normal) in the metrics.

The other heads' spectra are their own dark lines' DN above dark (the station's spectral and white
calibrations are the primary line camera's, so none is applied to them); the metrics say so.
"""

from __future__ import annotations

import json

import numpy as np
from pydantic import JsonValue

from calibration.gauge_heads import head_calibration
from calibration.model import CalibrationError
from plantfuse_station.stages.pipeline import CaptureInputs, Products
from processing.correction import cloud_normals
from processing.cloud import SpectralCloud
from processing.export import ply_sidecar_path, write_ply
from processing.fusion import fuse_pushbroom
from processing.heads_merge import merge_heads
from processing.radiometry import Radiometry
from processing.segmentation import ndvi


def head_cloud(inputs: CaptureInputs, name: str, head: CaptureInputs) -> SpectralCloud:
    """Head ``name``'s DN cloud in the station frame, with its calibration section."""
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
    rad = Radiometry(head.dark_frame, None, f"dark: {dark}; flat field: none")
    cloud = fuse_pushbroom(
        head.depth.depth_mm,
        head.depth.intrinsics,
        cal,
        head.depth_stage_position_mm,
        head.cube,
        head.line_positions_mm,
        head.wavelengths_nm,
        inputs.options.fusion,
        None,
        rad,
    )
    cloud.meta.update(capture_id=inputs.capture_id, plant_id=inputs.plant_id, head=name)
    cloud.meta["radiometry"] = rad.note
    return cloud


def fuse_other_heads(inputs: CaptureInputs, products: Products, primary: SpectralCloud) -> None:
    """Fuse every other head, merge all heads, write their files and metrics."""
    names = inputs.station.head_names()
    clouds = {names[0]: primary}
    for name, head in inputs.heads.items():
        clouds[name] = head_cloud(inputs, name, head)
        ply = products.add_file(
            f"cloud_{name}_ply", write_ply(products.path(f"cloud_{name}.ply"), clouds[name])
        )
        products.add_file(f"cloud_{name}_ply_bands", ply_sidecar_path(ply))
    order = [n for n in names if n in clouds]
    stage_at = {names[0]: inputs.depth_stage_position_mm}
    stage_at.update({n: h.depth_stage_position_mm for n, h in inputs.heads.items()})
    positions = [float(stage_at[n] or 0.0) for n in order]  # head_cloud checked each is set
    normals = [cloud_normals(clouds[n]) for n in order]
    merged = merge_heads([clouds[n] for n in order], order, normals, positions)
    products.data.head_clouds = clouds
    products.data.merged_cloud = merged.cloud
    m = merged.cloud
    offset = 0.0 if m.dark_frame_subtracted else float(inputs.options.dark_dn)
    vi = ndvi(m.spectra, m.wavelengths_nm, offset=offset) if len(m) else np.zeros(0)
    ply = products.add_file(
        "merged_cloud_ply",
        write_ply(
            products.path("merged_cloud.ply"),
            m,
            {
                "head": m.attributes["head"],
                "shared": m.attributes["shared"].astype(np.uint8),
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
                "fusion_merged_spectrum_from": merged.spectrum_from,
                "fusion_merged_shared_points": merged.shared_points,
                "fusion_merged_dropped_points": merged.dropped_points,
                "fusion_head_disagreement_mm": merged.disagreement_mm,
                "fusion_heads_radiometry": {
                    n: clouds[n].meta.get("radiometry", "") for n in inputs.heads
                },
            }
        )
    )
    products.metrics.update(figures)
