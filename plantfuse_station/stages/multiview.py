"""The ``multiview`` stage (snapshot station): the per-view (reflectance) clouds merged into one
plant model in the holder frame (:func:`processing.multiview.merge_views`), with the spread between
views reported; writes ``multiview.ply`` and gives ``products.data.multiview``."""

from __future__ import annotations

import numpy as np

from processing.export import ply_sidecar_path, write_ply
from processing.multiview import merge_views

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from plantfuse_station.stages.plant_views import holder_axis


@register_stage(
    "multiview", families=("snapshot",), needs=("clouds", "views"), gives=("multiview",)
)
def multiview_stage(inputs: CaptureInputs, products: Products) -> None:
    if inputs.family != "snapshot":
        raise ValueError("the multiview stage is for the snapshot station (rotating holder)")
    clouds = products.data.clouds
    if not clouds:
        raise ValueError("no clouds to merge: multiview runs after registration/correction")
    point, direction = holder_axis(inputs)
    angles = []
    for c in clouds:
        if not 0 <= c.view_id < len(inputs.views):
            raise ValueError(
                f"cloud view_id {c.view_id} has no holder angle ({len(inputs.views)} views captured)"
            )
        angles.append(inputs.views[c.view_id].angle_deg)
    use = []
    for c in clouds:
        u = np.ones(len(c), bool) if c.plant_mask is None else np.asarray(c.plant_mask, bool)
        if c.reflectance_flags is not None:
            u = u & ~np.any(np.asarray(c.reflectance_flags) != 0, 1)
        use.append(u)
    res = merge_views(clouds, angles, point, direction, use=use)
    products.data.multiview = res
    views = np.zeros(len(res.cloud), int) if res.voxel_views is None else res.voxel_views
    ply = products.add_file(
        "multiview_ply",
        write_ply(products.path("multiview.ply"), res.cloud, {"views": views.astype(np.int32)}),
    )
    products.add_file("multiview_ply_bands", ply_sidecar_path(ply))
    products.metrics["multiview"] = {
        **res.spread,
        "views": len(clouds),
        "icp_rmse_mm": [float(x) for x in res.icp_rmse_mm],
    }
