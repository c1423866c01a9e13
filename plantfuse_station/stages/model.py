"""The ``model`` stage: the plant as a triangle mesh with per-vertex spectra
(:mod:`processing.plant_model`; 000_..., 3.4: "meshed point clouds with a hyperspectral texture").

Pushbroom: the fused (corrected, when the correction ran) cloud's plant points, its depth lattice
triangulated per head; on a several-head station also every other head's leaf surface that no
earlier head saw (:func:`heads_model_clouds`), per-vertex ``head`` provenance. Snapshot: the merged multiview model (``products.data.multiview``, holder
frame) meshed by ball pivoting, each vertex taking its leaf, colour and view from the nearest
view point. Run after ``traits`` so that vertices carry their leaf (``leaf_id``; -1 everywhere
when traits did not run) and the plant mask.

Writes ``plant_model.ply`` (binary PLY triangle mesh: ``x y z``, normals, colours, the scalars
``ndvi``, ``leaf_id``, ``head``, ``view``, on a several-head station ``flat_white`` (1: the
vertex's spectrum is flat-white reflectance, its head has no light-field correction) and every band
as ``scalar_band_NNN``; a several-head model is reflectance from every head, never DN beside
reflectance; wavelengths in
the comments and ``plant_model.bands.json``) and ``plant_model.glb`` (glTF 2.0, vertex colours,
the viewer's copy: at most :data:`processing.plant_model.VIEWER_MAX_FACES` faces, each vertex's
model vertex in ``_SOURCE_VERTEX``); gives ``products.data.model``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from drivers.geometry import Pose
from plantfuse_station.stages.fusion import StageInputError
from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from processing.cloud import SpectralCloud
from processing.export import ply_sidecar_path, write_ply
from processing.gltf import glb_bytes, write_glb
from processing.plant_model import (
    PlantModel,
    model_from_clouds,
    model_from_merged,
    viewer_mesh,
)


def ndvi_offset(inputs: CaptureInputs, cloud: SpectralCloud) -> float:
    """The DN offset taken off before NDVI (as the traits stage): the configured dark level less
    what the cloud's source already subtracted; 0 for reflectance or dark-frame-subtracted DN."""
    if cloud.quantity != "dn" or cloud.dark_frame_subtracted:
        return 0.0
    return float(inputs.options.dark_dn) - float(cloud.dark_subtracted_dn)


def build_model(inputs: CaptureInputs, products: Products) -> PlantModel:
    clouds = products.data.clouds
    if not clouds:
        raise StageInputError(
            f"capture {inputs.capture_id}: no point cloud to mesh: fusion (or registration) "
            "must run before the model stage"
        )
    if inputs.family == "snapshot":
        mv = products.data.multiview
        if mv is None:
            raise StageInputError(
                f"capture {inputs.capture_id}: the snapshot model is the merged views: the "
                "multiview stage must run before the model stage"
            )
        if len(mv.view_poses) != len(clouds):
            raise StageInputError(
                f"capture {inputs.capture_id}: {len(mv.view_poses)} view poses for "
                f"{len(clouds)} clouds"
            )
        points = [p.apply(c.points_mm) for p, c in zip(mv.view_poses, clouds)]
        return model_from_merged(mv.cloud, clouds, points, ndvi_offset(inputs, mv.cloud))
    if inputs.heads and products.data.head_clouds:
        parts = heads_model_clouds(inputs, products, clouds[0])
        return model_from_clouds(parts, [ndvi_offset(inputs, c) for c in parts])
    return model_from_clouds(clouds, [ndvi_offset(inputs, c) for c in clouds])


def heads_model_clouds(
    inputs: CaptureInputs, products: Products, primary: SpectralCloud
) -> list[SpectralCloud]:
    """A several-head station's model: the primary head's plant points, and of every other head
    the leaf points whose footprint the traits stage counted in their leaf's union area (surface
    no earlier head saw: :mod:`processing.heads_traits`), each head's on its own lattice, moved
    to the primary head's stage position, with its ``head`` index on every vertex. So the
    model's surface, like the leaf areas, holds each patch once."""
    from plantfuse_station.stages.heads_traits import head_stage_positions

    head_clouds = products.data.head_clouds or {}
    names = inputs.station.head_names()
    stage = head_stage_positions(inputs)
    own = head_clouds.get(names[0])
    if primary.quantity == "dn" and own is not None and own.quantity != "dn":
        # no correction ran: the primary head's flat-white reflectance (the same points)
        primary = replace(own, attributes={**own.attributes, **primary.attributes})
    dn = [n for n in names[1:] if n in head_clouds and head_clouds[n].quantity == "dn"]
    if dn and primary.quantity != "dn":
        raise StageInputError(
            f"capture {inputs.capture_id}: head(s) {dn} have no white reference, so their spectra "
            f"are DN beside the {names[0]} head's reflectance; the model does not mix them: run "
            f"`plantfuse calibrate white --config STATION --head {dn[0]}` and reprocess"
        )
    parts = [replace(primary, attributes={**primary.attributes, "head": np.zeros(len(primary))})]
    for k, name in enumerate(names[1:], start=1):
        c = head_clouds[name]
        counted = c.attributes.get("leaf_area_counted")
        if counted is None:
            raise StageInputError(
                f"capture {inputs.capture_id}: on a several-head station the model meshes what "
                "the traits stage counted of each head: traits must run before model"
            )
        shift = (stage[name] - stage[names[0]]) * np.array([0.0, 1.0, 0.0])
        pose = c.depth_pose_station
        parts.append(
            replace(
                c,
                points_mm=np.asarray(c.points_mm, float) + shift,
                depth_pose_station=None
                if pose is None
                else Pose(pose.rotation, pose.translation + shift),
                attributes={
                    **c.attributes,
                    "plant": np.asarray(counted, bool),
                    "head": np.full(len(c), k),
                },
            )
        )
    return parts


@register_stage("model", needs=("clouds",), uses=("multiview", "traits"), gives=("model",))
def model_stage(inputs: CaptureInputs, products: Products) -> None:
    t0 = time.perf_counter()
    model = build_model(inputs, products)
    if not len(model.faces):
        raise StageInputError(
            f"capture {inputs.capture_id}: the plant model has no faces ({len(model)} plant "
            "vertices): nothing to mesh"
        )
    products.data.model = model
    ply = products.add_file(
        "plant_model_ply",
        write_ply(
            products.path("plant_model.ply"),
            model.as_cloud(),
            model.scalars(),
            rgb=model.rgb,
            faces=model.faces,
        ),
    )
    products.add_file("plant_model_ply_bands", ply_sidecar_path(ply))
    view = viewer_mesh(model)
    glb = glb_bytes(
        view.vertices_mm,
        view.faces,
        view.normals,
        view.rgb,
        {"_SOURCE_VERTEX": view.source.astype(np.float32)},
        extras={
            "capture_id": inputs.capture_id,
            "plant_id": inputs.plant_id,
            "frame": model.frame,
            "model_vertices": len(model),
            "model_faces": len(model.faces),
        },
    )
    products.add_file("plant_model_glb", write_glb(products.path("plant_model.glb"), glb))
    heads = np.unique(model.head)
    products.metrics["plant_model"] = {
        "method": model.method,
        "frame": model.frame,
        "vertices": len(model),
        "faces": len(model.faces),
        "area_cm2": round(float(model.face_areas_mm2().sum()) / 100.0, 3),
        "leaf_area_cm2": {str(k): round(v / 100.0, 3) for k, v in model.leaf_areas_mm2().items()},
        "heads": [int(h) for h in heads],
        "viewer_vertices": len(view.vertices_mm),
        "viewer_faces": len(view.faces),
        "viewer_decimation": round(len(view.faces) / len(model.faces), 4),
        "glb_bytes": len(glb),
        "seconds": round(time.perf_counter() - t0, 3),
        **{k: v for k, v in model.meta.items() if isinstance(v, (int, float, str))},
    }
