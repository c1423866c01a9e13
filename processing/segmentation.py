"""Plant versus background, and leaves as connected parts, on a fused spectral cloud.

Plant: NDVI from the bands nearest 670 nm and 800 nm (chlorophyll absorption against the
near-infrared plateau; the leaf's red edge lies between), on DN or reflectance, optionally
combined with the axis-aligned box threshold of 000_..., section 3.2 (the paper segmented its
soybean leaf with -90 < X < 20, 35 < Y < 121.9, 590 < Z < 630 mm, set by hand; kept here as
``box_mm``, in the cloud's frame).

Leaves: connected components of the plant mask on the organised depth grid (4-neighbours),
with the edges cut where the depth jumps (:func:`processing.depthgrid.edge_ok`), so that a leaf
over another leaf or over the soil, touching it only in the image, is its own part, and where
the surface steps by less than a jump but does not continue smoothly
(:func:`processing.depthgrid.smooth_continuation`: a leaf lying a few millimetres over another,
two leaves meeting near the stem), and where an edge crosses such a step line alone, its two
parallel neighbours cut (:func:`processing.depthgrid.drop_lone_crossings`: one edge that
passes the step test by chance would join two leaves); the rim pixels those cuts isolate go
back to their nearest leaf. This was
chosen over Open3D's DBSCAN: the grid already gives each point its true neighbours, so there is
no radius to tune against the point spacing (which grows with depth), it is linear in the
number of points, and it is deterministic. Parts smaller than ``min_leaf_area_mm2`` (the stem
seen end-on, specks) are not leaves.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .cloud import SpectralCloud
from .depthgrid import (
    DEFAULT_MAX_KINK,
    DEFAULT_MAX_STRETCH,
    drop_lone_crossings,
    edge_ok,
    organise,
    smooth_continuation,
)


class SegmentationError(ValueError):
    pass


def band_index(wavelengths_nm: np.ndarray, target_nm: float, max_distance_nm: float = 30.0) -> int:
    wl = np.asarray(wavelengths_nm, float)
    k = int(np.argmin(np.abs(wl - target_nm)))
    if abs(wl[k] - target_nm) > max_distance_nm:
        raise SegmentationError(
            f"no band within {max_distance_nm} nm of {target_nm} nm "
            f"(nearest is {wl[k]:.1f} nm); cannot compute the vegetation index"
        )
    return k


def ndvi(
    spectra: np.ndarray,
    wavelengths_nm: np.ndarray,
    red_nm: float = 670.0,
    nir_nm: float = 800.0,
    offset: float = 0.0,
) -> np.ndarray:
    """(NIR - red) / (NIR + red) per point; ``offset`` (e.g. the dark level in DN) is removed first."""
    red = spectra[:, band_index(wavelengths_nm, red_nm)].astype(np.float64) - offset
    nir = spectra[:, band_index(wavelengths_nm, nir_nm)].astype(np.float64) - offset
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (nir - red) / (nir + red)
    return np.where(np.isfinite(out), out, 0.0)


def plant_mask(
    cloud: SpectralCloud,
    ndvi_threshold: float = 0.5,
    box_mm: np.ndarray | None = None,
    use_ndvi: bool = True,
    offset: float = 0.0,
) -> np.ndarray:
    """Points that belong to the plant: NDVI above the threshold and (if given) inside
    ``box_mm = [[xmin, xmax], [ymin, ymax], [zmin, zmax]]``."""
    mask = np.ones(len(cloud), bool)
    if use_ndvi:
        mask &= ndvi(cloud.spectra, cloud.wavelengths_nm, offset=offset) > ndvi_threshold
    if box_mm is not None:
        box = np.asarray(box_mm, float)
        if box.shape != (3, 2) or np.any(box[:, 1] <= box[:, 0]):
            raise SegmentationError(
                f"box_mm must be [[xmin, xmax], [ymin, ymax], [zmin, zmax]]; got {box.tolist()}"
            )
        p = cloud.points_mm
        mask &= np.all((p > box[:, 0]) & (p < box[:, 1]), axis=1)
    return mask


def label_leaves(
    cloud: SpectralCloud,
    plant: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    min_leaf_area_mm2: float = 300.0,
    max_kink: float | None = DEFAULT_MAX_KINK,
    rim_px: int = 2,
) -> np.ndarray:
    """Leaf label per point (-1: not a leaf), parts numbered by decreasing size.

    ``fx`` is the depth camera's focal length in pixels (default: the cloud's ``depth_intrinsics``); it sets the
    jump rule's pixel footprint, and the size filter uses each point's footprint ``(z / fx)^2``.
    ``max_kink`` (pixel footprints; None: off) also cuts where the surface steps without a jump
    (:func:`processing.depthgrid.smooth_continuation`): leaves lying a few millimetres over one
    another, or meeting at the stem, are otherwise one part.

    ``rim_px``: points off the plant mask that continue a leaf's surface smoothly (joined to it
    by an edge that is jump-free and, with ``max_kink``, smooth) join that leaf, up to ``rim_px``
    pixels deep. They are the leaf's own margin whose fused spectra are not the leaf's (the
    spectral pixel there is mixed with, or registered onto, the background, so its NDVI falls
    under the threshold: on generated plants on the realistic sim, 1-2 % of every leaf's points,
    all of them on the rim); the depth says they are leaf. A few pixels deep at most, so a leaf
    tip resting on the soil does not grow into it. Their spectra stay unused for the leaf's mean
    spectrum (:func:`processing.traits.leaf_traits` ``plant``).
    """
    fx = depth_fx(cloud) if fx is None else fx
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise SegmentationError(
            "the cloud has no grid_index/grid_shape: leaves need the organised depth grid"
        )
    h, w = cloud.grid_shape
    gi = cloud.grid_index
    depth_pts = depth_frame_points(cloud)
    grid = organise(depth_pts, gi, (h, w))
    mask = np.zeros((h, w), bool)
    mask[gi[plant, 0], gi[plant, 1]] = True
    horiz, vert, _ = edge_ok(grid, mask, fx, max_stretch)
    jump_free = (horiz, vert)
    if max_kink is not None:
        horiz, vert = smooth_continuation(grid, horiz, vert, fx, max_kink)
        horiz, vert = drop_lone_crossings(jump_free, (horiz, vert))
    node = np.full((h, w), -1, np.int64)
    node[gi[:, 0], gi[:, 1]] = np.arange(len(cloud))
    r, c = np.nonzero(horiz)
    r2, c2 = np.nonzero(vert)
    src = np.concatenate([node[r, c], node[r2, c2]])
    dst = np.concatenate([node[r, c + 1], node[r2 + 1, c2]])
    n = len(cloud)
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    comp = np.where(plant, comp, -1)
    footprint = (depth_pts[:, 2] / fx) ** 2
    labels = np.full(n, -1, np.int64)
    ids = np.unique(comp[comp >= 0])
    areas = ndimage.sum_labels(footprint, comp, ids) if len(ids) else np.zeros(0)
    big = [(a, k) for a, k in zip(areas, ids) if a >= min_leaf_area_mm2]
    for new, (_, k) in enumerate(sorted(big, key=lambda t: -t[0])):
        labels[comp == k] = new
    if max_kink is not None:  # the pixels the step cut left alone go back to their nearest leaf
        labels = _reattach(labels, plant, grid, gi, jump_free)
    if rim_px > 0:  # the leaf's outermost pixels whose spectra missed the leaf
        valid = np.isfinite(depth_pts).all(1)
        every = np.zeros((h, w), bool)
        every[gi[valid, 0], gi[valid, 1]] = True
        ah, av, _ = edge_ok(grid, every, fx, max_stretch)
        if max_kink is not None:
            ah, av = drop_lone_crossings((ah, av), smooth_continuation(grid, ah, av, fx, max_kink))
        labels = _reattach(labels, valid, grid, gi, (ah, av), rounds=rim_px)
    return labels


def _reattach(
    labels: np.ndarray,
    plant: np.ndarray,
    grid: np.ndarray,
    gi: np.ndarray,
    edges: tuple[np.ndarray, np.ndarray],
    rounds: int = 3,
) -> np.ndarray:
    """Give each plant pixel left without a leaf (a rim pixel next to a step loses its edges on
    both sides along a row or column, and a corner pixel can be cut off whole) the label of the
    nearest (3-D) labelled 4-neighbour that a jump-free edge joins it to; ``rounds`` times, so
    fragments a few pixels wide are absorbed from their rim inward."""
    h, w = grid.shape[:2]
    lab = np.full((h, w), -1, np.int64)
    lab[gi[:, 0], gi[:, 1]] = labels
    want = np.zeros((h, w), bool)
    want[gi[plant, 0], gi[plant, 1]] = True
    horiz, vert = edges
    for _ in range(rounds):
        free = want & (lab < 0)
        if not free.any():
            break
        best = np.full((h, w), np.inf)
        new = lab.copy()
        # (edge image, slice of this pixel, slice of its neighbour) for the four neighbours
        s, e, a = slice(None), slice(None, -1), slice(1, None)
        for ok, me, nb in (
            (horiz, (s, e), (s, a)),
            (horiz, (s, a), (s, e)),
            (vert, (e, s), (a, s)),
            (vert, (a, s), (e, s)),
        ):
            d = np.linalg.norm(grid[me] - grid[nb], axis=-1)
            take = ok & free[me] & (lab[nb] >= 0) & (d < best[me])
            best[me] = np.where(take, d, best[me])
            new[me] = np.where(take, lab[nb], new[me])
        if (new == lab).all():
            break
        lab = new
    return lab[gi[:, 0], gi[:, 1]]


def depth_frame_points(cloud: SpectralCloud) -> np.ndarray:
    """Points in the depth sensor's frame (the jump rule and footprints are about its rays)."""
    frame = cloud.frame
    if frame == "depth" or frame.startswith("camera"):  # an RGB-D camera frame is its depth frame
        return cloud.points_mm
    if cloud.depth_pose_station is None:
        raise SegmentationError("the cloud is in the station frame but has no depth_pose_station")
    return cloud.depth_pose_station.inverse().apply(cloud.points_mm)


def depth_fx(cloud: SpectralCloud) -> float:
    if cloud.depth_intrinsics is None:
        raise SegmentationError("the cloud has no depth_intrinsics (fx): cannot size its pixels")
    return float(cloud.depth_intrinsics.fx)
