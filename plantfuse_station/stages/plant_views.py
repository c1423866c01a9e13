"""The snapshot station's views as one plant, for the traits stage: each view's leaves given
their physical leaf ids (:func:`processing.leaf_identity.identify_leaves`) in the holder frame, and
the per-view measurements merged into one record per leaf (:mod:`processing.plant_traits`), its
area the union of the surfaces the views saw of it, shared surface counted once.

The holder frame is the multiview stage's (its ICP-refined per-view poses) when it ran on these
clouds, else the holder axis's nominal rotation by each view's angle (the station geometry file's
surveyed axis, or ``devices.rotation``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.geometry import Pose
from processing.cloud import SpectralCloud
from processing.leaf_identity import LeafIdentity, identify_leaves
from processing.multiview import holder_pose
from processing.plant_traits import MergedLeaf, ViewSurfaces, merge_view_leaves
from processing.traits import LeafTraits, leaf_traits_and_areas

from plantfuse_station.geometry import geometry_path, load_geometry
from plantfuse_station.stages.pipeline import CaptureInputs, Products

__all__ = ["holder_axis", "view_poses", "view_depth", "PlantOfViews", "plant_of_views"]


def holder_axis(inputs: CaptureInputs) -> tuple[np.ndarray, np.ndarray]:
    """(point, direction) of the holder's rotation axis in the station frame."""
    cfg = inputs.station
    gpath = geometry_path(cfg)
    ax = load_geometry(gpath, cfg.station_id).holder_axis if gpath.exists() else None
    if ax is not None:
        return np.asarray(ax.position_mm, float), np.asarray(ax.direction, float)
    if cfg.devices.rotation is not None:
        return np.asarray(cfg.devices.rotation.axis_position_mm, float), np.array([0.0, 0.0, 1.0])
    raise ValueError(
        f"station {cfg.station_id!r}: no holder axis (neither the geometry file {gpath} "
        "nor devices.rotation gives one)"
    )


def view_poses(
    inputs: CaptureInputs, products: Products, clouds: list[SpectralCloud]
) -> list[Pose]:
    """Per cloud: its frame -> the holder frame (see the module docstring)."""
    mv = products.data.multiview
    if mv is not None and len(mv.view_poses) == len(clouds):
        return list(mv.view_poses)
    point, direction = holder_axis(inputs)
    out = []
    for c in clouds:
        if not 0 <= c.view_id < len(inputs.views):
            raise ValueError(
                f"cloud view_id {c.view_id} has no holder angle ({len(inputs.views)} views captured)"
            )
        out.append(holder_pose(inputs.views[c.view_id].angle_deg, point, direction).inverse())
    return out


def view_depth(inputs: CaptureInputs, cloud: SpectralCloud) -> np.ndarray | None:
    """The RGB-D depth frame (mm, NaN or 0: no return) a view's cloud was made from, when its
    lattice is the cloud's: its leaves' outlines are then classified against what the sensor
    measured beyond them (:func:`processing.occlusion.classify_boundary`), not against the
    edge of the registration's plant mask (the cloud has no point past it, which read as a
    dropout wider than the gap looked through: a hidden margin on every leaf against the
    background). None otherwise."""
    if not 0 <= cloud.view_id < len(inputs.views):
        return None
    depth = np.asarray(inputs.views[cloud.view_id].rgbd.depth_mm, float)
    intr = cloud.depth_intrinsics
    lattice = None if intr is None else (intr.height, intr.width)
    if cloud.grid_shape is None or depth.shape != tuple(cloud.grid_shape) or lattice != depth.shape:
        return None
    return depth


@dataclass
class PlantOfViews:
    leaves: list[MergedLeaf]
    identity: LeafIdentity
    per_view: list[list[LeafTraits]]  # each view's measurement of the physical leaves it saw


def plant_of_views(
    inputs: CaptureInputs,
    products: Products,
    clouds: list[SpectralCloud],
    view_labels: list[np.ndarray],
    ndvi_offsets: list[float],
    min_leaf_area_mm2: float = 300.0,
    plant_masks: list[np.ndarray] | None = None,
) -> PlantOfViews:
    """Physical leaves of the views' segmentations (``view_labels[k]``: cloud ``k``'s own leaf
    labels) and their merged traits (leaves whose merged area is below ``min_leaf_area_mm2``
    dropped, the others numbered 0...; ``plant_masks[k]``: cloud ``k``'s plant mask, whose points
    give a leaf's spectrum); sets each cloud's ``leaf_id`` attribute to the physical id
    (``view_leaf_id`` keeps the view's own)."""
    poses = view_poses(inputs, products, clouds)
    identity = identify_leaves([p.apply(c.points_mm) for p, c in zip(poses, clouds)], view_labels)
    masks = plant_masks if plant_masks is not None else [None] * len(clouds)
    measured = [
        leaf_traits_and_areas(
            c,
            lab,
            ndvi_offset=off,
            plant=m,
            depth_mm=view_depth(inputs, c),
            measure_unfused=False,  # the union counts a surface by its points
        )
        for c, lab, off, m in zip(clouds, identity.labels, ndvi_offsets, masks)
    ]
    per_view = [m[0] for m in measured]
    surfaces = ViewSurfaces(list(clouds), poses, [m[1] for m in measured])
    leaves = merge_view_leaves(per_view, [p.rotation for p in poses], identity, surfaces)
    # a physical leaf no view measured a leaf's area of (slivers the vote left) is not a leaf
    keep = [m for m in leaves if m.traits.area_cm2 * 100.0 >= min_leaf_area_mm2]
    new_id = np.full(identity.count + 1, -1, np.int64)
    for k, m in enumerate(keep):
        new_id[m.traits.leaf_id] = k
        m.traits.leaf_id = k
    for c, lab, traits in zip(clouds, identity.labels, per_view):
        c.attributes["view_leaf_id"] = c.attributes.get("leaf_id", lab)
        c.attributes["leaf_id"] = new_id[lab]  # -1 stays -1 (the last entry)
        for t in traits:
            t.leaf_id = int(new_id[t.leaf_id])
    return PlantOfViews(keep, identity, per_view)
