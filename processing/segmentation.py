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
number of points, and it is deterministic. A part made of two blades joined by a narrow
bridge is split there (a watershed seeded by distance-transform maxima, :func:`_split_necks`).
The step rule's noise floor can also be read locally (``local_window``: a blade steep to the
ToF's rays returns less light and is noisier); it is off by default (see
:data:`DEFAULT_LOCAL_WINDOW`): it merges leaves. Instead, parts of one blade that the rule cut
apart are joined again where the boundary between them is smooth (:mod:`processing.seg_join`). Parts smaller than ``min_leaf_area_mm2`` of surface (the stem
seen end-on, specks) are not leaves.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from processing.depthgrid import basis_window, window_plane

from .cloud import SpectralCloud
from .seg_join import join_smooth_parts
from .depthgrid import (
    DEFAULT_MAX_KINK,
    DEFAULT_MAX_STRETCH,
    drop_lone_crossings,
    edge_ok,
    grid_triangles,
    organise,
    smooth_continuation,
    triangle_areas,
)


# the step rule's local noise floor (:func:`processing.depthgrid.smooth_continuation`
# ``local_window``; 9 x 9 pixels, ~14 mm at 0.6 m, is the size tried): off by default. Ablation
# on the development plants (traits-plant-01..16, e2e-plant-01..06, seg-plant-15/40, ship + real
# variants: 48 captures, 161 leaves >= 80 % visible), leaves found / merged / missed /
# labelled >= 98 %, and captures with a leaf split in two:
#   main (none of the three)             152 / 3 / 6 / 123, split 1
#   neck split + surface filter (this)   160 / 0 / 1 / 124, split 5 (51 cm2)
#   the same with the local floor        158 / 3 / 0 / 133, split 0
#   local floor alone                    155 / 4 / 2 / 132
#   neck split alone / filter alone      155 / 0 / 6 / 124 and 157 / 3 / 1 / 123
# The local floor keeps steep blades whole but lets real steps between leaves through (merges;
# the held-out plants of benchmarks/bench_plant_area.py lost leaves with it, ship 1.0 -> 0.966).
DEFAULT_LOCAL_WINDOW = 0
# the neck split (:func:`_split_necks`): bridges up to 2 x 2 + 1 = 5 pixels wide are cut
DEFAULT_NECK_PX = 2
# the local floor at most this many times the whole surface's (depthgrid.smooth_continuation)
DEFAULT_LOCAL_MAX_GAIN = 2.0
# parts joined across a smooth boundary (processing.seg_join.join_smooth_parts; None: off): on the
# same development plants, neck split + surface filter + this join (0.6 footprints; 0.8 gave the
# same) 160 / 0 / 1 / 128, split 1 (6.3 cm2, traits-plant-12 real): the splits of the steep
# blades gone without a merge. A rescue of shattered blades (leaf-sized jump-free sets of
# unlabelled points) found traits-plant-15 leaf 3 (real) but made 12-26 cm2 "leaves" of the
# black cloth (traits-plant-04), and with a depth-noise gate found nothing: not kept. Capping
# the local floor lower did not remove its merges (real: 1.25 and 1.5 times merged 2 leaves
# as 2 times did).
DEFAULT_JOIN_MAX_GAP: float | None = 0.6
DEFAULT_JOIN_MAX_ANGLE_DEG = 25.0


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
    local_window: int = DEFAULT_LOCAL_WINDOW,
    neck_px: int = DEFAULT_NECK_PX,
    local_max_gain: float = DEFAULT_LOCAL_MAX_GAIN,
    join_max_gap: float | None = DEFAULT_JOIN_MAX_GAP,
    join_max_angle_deg: float = DEFAULT_JOIN_MAX_ANGLE_DEG,
) -> np.ndarray:
    """Leaf label per point (-1: not a leaf), parts numbered by decreasing size.

    ``fx`` is the depth camera's focal length in pixels (default: the cloud's ``depth_intrinsics``); it sets the
    jump rule's pixel footprint. The size filter uses each point's surface area (the jump-free
    lattice triangles it is a corner of, :func:`_surface_per_point`), not its projected
    footprint ``(z / fx)^2``: a blade at 57 deg to the ray projects to half its area, and
    ``traits-plant-15`` leaf 3 (11.3 cm2, 119 points) fell under the filter whole.
    ``max_kink`` (pixel footprints; None: off) also cuts where the surface steps without a jump
    (:func:`processing.depthgrid.smooth_continuation`): leaves lying a few millimetres over one
    another, or meeting at the stem, are otherwise one part. ``local_window`` (pixels; 0: off,
    the default): that rule's noise floor is also read locally (steep blades are noisier: it
    labels more of their points, ``traits-plant-06`` leaf 2 0.54 -> 0.98 of them, but lets real
    steps between leaves through, merging them; :data:`DEFAULT_LOCAL_WINDOW`).
    ``neck_px`` (0: off): parts shaped like two blades joined by a bridge up to
    ``2 neck_px + 1`` pixels wide are split there (:func:`_split_necks`).
    ``join_max_gap`` (pixel footprints; None: off): before the size filter, parts that the step
    rule cut apart across a smooth boundary (the step between them, fitted from tens of
    pixels on either side, at most this; normals within ``join_max_angle_deg``) are joined
    (:func:`processing.seg_join.join_smooth_parts`): a steep blade whose own noise crossed the
    rule's floor is one leaf again, ``traits-plant-06`` leaf 2 0.54 -> 0.96 of its points, while
    a leaf over another (steps of 1.3-4 footprints on the development plants) stays apart.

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
        horiz, vert = smooth_continuation(
            grid,
            horiz,
            vert,
            fx,
            max_kink,
            local_window=local_window,
            local_max_gain=local_max_gain,
        )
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
    if max_kink is not None and join_max_gap is not None:
        comp = join_smooth_parts(comp, gi, grid, jump_free, fx, join_max_gap, join_max_angle_deg)
    footprint = _surface_per_point(grid, mask, gi, fx, max_stretch, (depth_pts[:, 2] / fx) ** 2)
    labels = np.full(n, -1, np.int64)
    ids = np.unique(comp[comp >= 0])
    areas = ndimage.sum_labels(footprint, comp, ids) if len(ids) else np.zeros(0)
    big = [(a, k) for a, k in zip(areas, ids) if a >= min_leaf_area_mm2]
    for new, (_, k) in enumerate(sorted(big, key=lambda t: -t[0])):
        labels[comp == k] = new
    if neck_px > 0 and len(big):
        labels = _split_necks(
            labels, gi, (h, w), grid, (horiz, vert), footprint, neck_px, min_leaf_area_mm2
        )
    if max_kink is not None:  # the pixels the step cut left alone go back to their nearest leaf
        labels = _reattach(labels, plant, grid, gi, jump_free)
    if rim_px > 0:  # the leaf's outermost pixels whose spectra missed the leaf
        valid = np.isfinite(depth_pts).all(1)
        every = np.zeros((h, w), bool)
        every[gi[valid, 0], gi[valid, 1]] = True
        ah, av, _ = edge_ok(grid, every, fx, max_stretch)
        if max_kink is not None:
            ah, av = drop_lone_crossings(
                (ah, av),
                smooth_continuation(
                    grid,
                    ah,
                    av,
                    fx,
                    max_kink,
                    local_window=local_window,
                    local_max_gain=local_max_gain,
                ),
            )
        labels = _reattach(labels, valid, grid, gi, (ah, av), rounds=rim_px)
    return labels


def _split_necks(
    labels: np.ndarray,
    gi: np.ndarray,
    shape: tuple[int, int],
    grid: np.ndarray,
    edges: tuple[np.ndarray, np.ndarray],
    footprint: np.ndarray,
    neck_px: int,
    min_leaf_area_mm2: float,
) -> np.ndarray:
    """Split each part at a neck, a watershed seeded by the distance transform: the part's
    pixels more than ``neck_px`` pixels from its outline (Euclidean distance transform of its
    mask, holes filled) are its cores (8-connected); where a part has two or more cores each
    of which grows back (through the part's kept edges ``edges``, nearest in 3-D first, as
    :func:`_reattach`) to at least ``min_leaf_area_mm2`` (``footprint``: mm2 per point), it is
    split between them, the largest piece keeping the part's label. Two blades that touch in
    the image over a few pixels (at a step the step rule leaks through, or at the same height)
    make one part shaped like two blobs joined by a bridge: ``traits-plant-16`` leaves 0 and 1,
    four pixel edges, one kept. A single blade, convex or nearly so, has one core. Labels are
    renumbered by decreasing area."""
    h, w = shape
    lab = np.full((h, w), -1, np.int64)
    lab[gi[:, 0], gi[:, 1]] = labels
    area = np.zeros((h, w))
    area[gi[:, 0], gi[:, 1]] = footprint
    horiz, vert = edges
    out = lab.copy()
    nxt = int(labels.max()) + 1
    for part, m in _connected_pieces(lab, int(labels.max()) + 1):
        rows, cols = np.nonzero(m)
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        inside = m[r0:r1, c0:c1]
        # holes (ToF dropouts, unfused pixels) are the blade's own: filled, so that they make
        # no false necks
        sub = np.pad(ndimage.binary_fill_holes(inside), 1)
        dist = ndimage.distance_transform_edt(sub)[1:-1, 1:-1]
        cores, k = ndimage.label(dist > neck_px, structure=np.ones((3, 3)))
        if k < 2:
            continue
        seed = np.where(inside & (cores > 0), cores - 1, -1)
        box = (slice(r0, r1), slice(c0, c1))
        sh = horiz[r0:r1, c0 : c1 - 1] & inside[:, :-1] & inside[:, 1:]
        sv = vert[r0 : r1 - 1, c0:c1] & inside[:-1, :] & inside[1:, :]
        cells = np.stack(np.nonzero(np.ones(inside.shape, bool)), 1)
        grown = _reattach(
            seed.ravel(),
            (inside & (seed < 0)).ravel(),
            grid[box],
            cells,
            (sh, sv),
            rounds=2 * (r1 - r0 + c1 - c0),
        ).reshape(inside.shape)
        sizes = ndimage.sum_labels(area[box], grown, np.arange(k))
        keep = sizes >= min_leaf_area_mm2
        if keep.sum() < 2:
            continue
        first = True
        region = out[box]
        for j in np.flatnonzero(keep)[np.argsort(-sizes[keep], kind="stable")]:
            sel = inside & (grown == j)
            region[sel] = part if first else nxt
            if not first:
                nxt += 1
            first = False
        # the pixels of the small cores (and any not reached) stay with the largest piece
        region[inside & ~np.isin(grown, np.flatnonzero(keep))] = part
    res = out[gi[:, 0], gi[:, 1]]
    # renumber by decreasing size
    ids = np.unique(res[res >= 0])
    sizes = ndimage.sum_labels(footprint, res, ids)
    order = ids[np.argsort(-sizes, kind="stable")]
    remap = np.full(int(res.max()) + 2, -1, np.int64)
    remap[order] = np.arange(len(order))
    return np.where(res >= 0, remap[np.maximum(res, 0)], -1)


def _connected_pieces(lab: np.ndarray, parts: int) -> list[tuple[int, np.ndarray]]:
    """(part, mask) for each 8-connected piece of each part ``0..parts-1`` of the label image
    ``lab``. A part joined across a smooth boundary (:func:`processing.seg_join.join_smooth_parts`)
    can be two pieces apart in the image, the fragments between them not yet reattached; the
    neck split looks at each piece, so that the gap between them is not taken for a neck."""
    out: list[tuple[int, np.ndarray]] = []
    for part in range(parts):
        whole = lab == part
        if not whole.any():
            continue
        pieces, k = ndimage.label(whole, structure=np.ones((3, 3)))
        out.extend((part, pieces == j) for j in range(1, k + 1))
    return out


def _surface_per_point(
    grid: np.ndarray,
    mask: np.ndarray,
    gi: np.ndarray,
    fx: float,
    max_stretch: float,
    footprint: np.ndarray,
) -> np.ndarray:
    """Surface area (mm2) each point stands for: the mean of twice the areas of the jump-free
    lattice triangles (:func:`processing.depthgrid.grid_triangles` over ``mask``) it is a corner
    of; its pixel footprint (``footprint``, the projected area) where it is in none."""
    h, w = mask.shape
    tris = grid_triangles(grid, mask, fx, max_stretch)
    total = np.zeros(h * w)
    count = np.zeros(h * w)
    if len(tris):
        areas = triangle_areas(grid.reshape(-1, 3), tris)
        for k in range(3):
            np.add.at(total, tris[:, k], 2.0 * areas)
            np.add.at(count, tris[:, k], 1.0)
    flat = gi[:, 0] * w + gi[:, 1]
    c = count[flat]
    return np.where(c > 0, total[flat] / np.maximum(c, 1.0), footprint)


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
    # (edge image, slice of this pixel, slice of its neighbour, their 3-D distance) for the four
    # neighbours; a pixel pair's distance is the same both ways and in every round
    s, e, a = slice(None), slice(None, -1), slice(1, None)
    d_row = np.linalg.norm(grid[s, e] - grid[s, a], axis=-1)
    d_col = np.linalg.norm(grid[e, s] - grid[a, s], axis=-1)
    steps = (
        (horiz, (s, e), (s, a), d_row),
        (horiz, (s, a), (s, e), d_row),
        (vert, (e, s), (a, s), d_col),
        (vert, (a, s), (e, s), d_col),
    )
    for _ in range(rounds):
        free = want & (lab < 0)
        if not free.any():
            break
        best = np.full((h, w), np.inf)
        new = lab.copy()
        for ok, me, nb, d in steps:
            take = ok & free[me] & (lab[nb] >= 0) & (d < best[me])
            best[me] = np.where(take, d, best[me])
            new[me] = np.where(take, lab[nb], new[me])
        if (new == lab).all():
            break
        lab = new
    return lab[gi[:, 0], gi[:, 1]]


def depth_image_points(cloud: SpectralCloud, depth_mm: np.ndarray) -> np.ndarray:
    """The depth image the cloud was fused from (H, W; z in mm along the depth sensor's axis, NaN
    or <= 0: no return) as organised points in the depth sensor's frame (H, W, 3; NaN where no
    return), through the cloud's ``depth_intrinsics`` (their lens distortion too)."""
    intr = cloud.depth_intrinsics
    if intr is None or cloud.grid_shape is None:
        raise SegmentationError("the cloud has no depth_intrinsics/grid_shape: cannot place pixels")
    z = np.asarray(depth_mm, float)
    if z.shape != tuple(cloud.grid_shape) or (intr.height, intr.width) != z.shape:
        raise SegmentationError(
            f"depth_mm must be the cloud's depth grid {tuple(cloud.grid_shape)} (intrinsics "
            f"{intr.height} x {intr.width}); got shape {z.shape}"
        )
    return intr.unproject(np.where(np.isfinite(z) & (z > 0), z, np.nan))


def unfused_leaf_pixels(
    cloud: SpectralCloud,
    labels: np.ndarray,
    depth_mm: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    max_kink: float | None = DEFAULT_MAX_KINK,
    rounds: int = 40,
) -> np.ndarray:
    """The leaf (H, W labels, -1: none) of each depth pixel that has a return but no fused point
    and continues a leaf's surface: the depth sensor saw the leaf there, the spectral camera did
    not (the point was hidden from it by the leaf itself or a neighbour, 000_... section 2.3's
    occlusion test, or lay outside its scan or line), so the fusion dropped it with its spectrum.
    Its depth still measures the leaf's area and outline (:func:`processing.traits.leaf_traits`
    ``depth_mm``).

    The same edge rules as :func:`label_leaves` on the depth image's own points (jump-free and,
    with ``max_kink``, smooth continuations, lone crossings cut), the leaves grown from their
    labelled points into the unfused pixels only, ``rounds`` pixels deep at most, each pixel
    taking its nearest (3-D) labelled 4-neighbour; fused pixels are never relabelled. On held-out
    generated plants on the realistic sim 3.7 % of the leaves' depth pixels had no fused point
    (up to 35 % of a leaf; ``benchmarks/bench_plant_area.py``)."""
    fx = depth_fx(cloud) if fx is None else fx
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise SegmentationError(
            "the cloud has no grid_index/grid_shape: leaves need the organised depth grid"
        )
    labels = np.asarray(labels)
    if labels.shape != (len(cloud),):
        raise SegmentationError(f"labels must be ({len(cloud)},); got shape {labels.shape}")
    if rounds < 0:
        raise SegmentationError(f"rounds must be >= 0; got {rounds}")
    h, w = cloud.grid_shape
    gi = cloud.grid_index
    grid = depth_image_points(cloud, depth_mm)
    fused = np.zeros((h, w), bool)
    fused[gi[:, 0], gi[:, 1]] = True
    grid[fused] = organise(depth_frame_points(cloud), gi, (h, w))[fused]
    valid = np.isfinite(grid).all(-1)
    horiz, vert, _ = edge_ok(grid, valid, fx, max_stretch)
    if max_kink is not None:
        horiz, vert = drop_lone_crossings(
            (horiz, vert), smooth_continuation(grid, horiz, vert, fx, max_kink)
        )
    lab = np.full((h, w), -1, np.int64)
    lab[gi[:, 0], gi[:, 1]] = labels
    every = np.stack(np.nonzero(np.ones((h, w), bool)), 1)
    grown = _reattach(
        lab.ravel(), (valid & ~fused).ravel(), grid, every, (horiz, vert), rounds=rounds
    ).reshape(h, w)
    return np.where(fused, -1, grown)


def leaf_depth_noise(z: np.ndarray, lab: np.ndarray) -> dict[int, float]:
    """Each leaf's depth noise (mm, robust SD) from its own pixels: a pixel's depth less the mean
    of its four labelled neighbours (exact on any plane, so the leaf's tilt does not count),
    1.4826 x the median absolute value, scaled by ``1 / sqrt(1 + 1/4)`` for the neighbours' own
    noise. Leaves with fewer than 8 such pixels get the median of the others (or 0)."""
    h, w = lab.shape
    total = np.zeros((h, w))
    count = np.zeros((h, w))
    zz = np.where(lab >= 0, z, 0.0)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = np.full((h, w), -2, np.int64)
        nz = np.zeros((h, w))
        src_r = slice(max(dr, 0), h + min(dr, 0))
        src_c = slice(max(dc, 0), w + min(dc, 0))
        dst_r = slice(max(-dr, 0), h + min(-dr, 0))
        dst_c = slice(max(-dc, 0), w + min(-dc, 0))
        nb[dst_r, dst_c] = lab[src_r, src_c]
        nz[dst_r, dst_c] = zz[src_r, src_c]
        ok = (nb == lab) & (lab >= 0)
        total += np.where(ok, nz, 0.0)
        count += ok
    same = count == 4
    resid = np.where(same, zz - total / np.maximum(count, 1), np.nan)
    out: dict[int, float] = {}
    for leaf in np.unique(lab[lab >= 0]):
        r = resid[(lab == leaf) & same]
        if len(r) >= 8:
            out[int(leaf)] = float(1.4826 * np.median(np.abs(r)) / np.sqrt(1.25))
    fallback = float(np.median(list(out.values()))) if out else 0.0
    return {int(k): out.get(int(k), fallback) for k in np.unique(lab[lab >= 0])}


def claim_mixed_rims(
    cloud: SpectralCloud,
    labels: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    window: int = 5,
    rounds: int = 2,
    noise_sigmas: float = 3.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Give a leaf the unlabelled depth points at its outline that are its mixed returns:
    ``(labels, claimed)``, ``claimed`` the points given (per point, bool).

    A ToF pixel over a leaf's edge mixes the leaf's return with the one behind (or before) it, so
    its depth lies between the two surfaces (a "flying pixel", :func:`processing.depthgrid.
    flying_pixels`; those the fusion could not give back to a surface stay where they were
    measured). Its edges to the leaf fail the jump test, and its fused spectrum, sampled at that
    depth, is the background's, so neither the plant mask nor the grid's parts take it.

    Each unlabelled point with a leaf ``L`` among its 8-neighbours is tested against every
    surface of its ``window`` x ``window`` neighbourhood: each leaf ``M`` there (``L`` too) is a
    least-squares plane ``z = a + b dc + c dr`` through ``M``'s points (those labelled before the
    claim) evaluated at the pixel, along its ray; the unlabelled points that lie on a surface
    (within a jump of the nearest or farthest depth of their 3 x 3) are the background. The
    point goes to ``L`` when either

    * it lies on ``L``'s plane within ``noise_sigmas`` x ``L``'s depth noise
      (:func:`leaf_depth_noise`) and nearer it than any other leaf's plane: ``L``'s own pixel, its
      edges cut by noise; or
    * it lies between ``L``'s plane and a background surface more than a jump behind or before
      it (background points beyond the point, seen from ``L``, by more than a pixel footprint),
      nearer ``L`` than that surface and than every other leaf's plane, and no other leaf's
      plane lies on its far side within a jump of it or beyond: a mix of ``L`` and the background
      whose centre ray (the larger share of the return) is on ``L``.

    A point between two leaves' planes is a mix of two leaves whose share cannot be told from
    its depth: it is left unlabelled, as is one with two or more unlabelled 8-neighbours within
    a pixel footprint of its depth (it lies on a surface of its own: the stem at the leaf's
    base). ``rounds``: repeated, so a mixed run two pixels deep is taken from the leaf outward
    (the planes stay those of the points labelled before the claim)."""
    fx = depth_fx(cloud) if fx is None else fx
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise SegmentationError(
            "the cloud has no grid_index/grid_shape: leaves need the organised depth grid"
        )
    labels = np.asarray(labels)
    if labels.shape != (len(cloud),):
        raise SegmentationError(f"labels must be ({len(cloud)},); got shape {labels.shape}")
    h, w = cloud.grid_shape
    gi = cloud.grid_index
    grid = organise(depth_frame_points(cloud), gi, (h, w))
    z = grid[..., 2]
    valid = np.isfinite(z)
    lab = np.full((h, w), -1, np.int64)
    lab[gi[:, 0], gi[:, 1]] = labels
    core = lab.copy()  # the planes are fitted to these
    noise = leaf_depth_noise(np.where(valid, z, 0.0), core)
    zs = np.where(valid, z, np.nan)
    lo3 = ndimage.minimum_filter(np.where(valid, z, np.inf), size=3, mode="nearest")
    hi3 = ndimage.maximum_filter(np.where(valid, z, -np.inf), size=3, mode="nearest")
    jump_img = max_stretch * np.sqrt(2.0) * np.where(valid, z, 0.0) / fx
    with np.errstate(invalid="ignore"):
        on_surface = valid & ~((z - lo3 > jump_img) & (hi3 - z > jump_img))
    r = window // 2
    dr, dc = (a.ravel() for a in np.mgrid[-r : r + 1, -r : r + 1])
    ring = (np.abs(dr) <= 1) & (np.abs(dc) <= 1) & ((dr != 0) | (dc != 0))
    basis = basis_window(dr, dc)
    for _ in range(rounds):
        near_leaf = ndimage.maximum_filter(lab, size=3, mode="constant", cval=-1) >= 0
        rows, cols = np.nonzero(valid & (lab < 0) & near_leaf)
        if not len(rows):
            break
        rr, cc = rows[:, None] + dr[None, :], cols[:, None] + dc[None, :]
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        rr, cc = np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)
        nz = np.where(inside, zs[rr, cc], np.nan)
        nl = np.where(inside, lab[rr, cc], -1)  # adjacency: the labels so far
        nc = np.where(inside, core[rr, cc], -1)  # planes: the labels before the claim
        zp = z[rows, cols]
        footprint = zp / fx
        jump = max_stretch * np.sqrt(2.0) * footprint
        with np.errstate(invalid="ignore"):
            own = (ring[None, :] & (nl < 0) & (np.abs(nz - zp[:, None]) <= footprint[:, None])).sum(
                1
            )
            back = inside & on_surface[rr, cc] & (nl < 0) & ((dr != 0) | (dc != 0))[None, :]
        leaves = np.unique(nc[nc >= 0])
        planes = np.full((len(rows), len(leaves)), np.nan)
        for k, leaf in enumerate(leaves):
            planes[:, k] = window_plane(nz, nc == leaf, basis)
        adjacent = (
            np.stack([(ring[None, :] & (nl == leaf)).any(1) for leaf in leaves], 1)
            if len(leaves)
            else np.zeros((len(rows), 0), bool)
        )
        take = np.full(len(rows), -1, np.int64)
        best = np.full(len(rows), np.inf)
        for k, leaf in enumerate(leaves):
            zl = planes[:, k]
            d_leaf = np.abs(zp - zl)
            others = np.delete(planes, k, axis=1)
            with np.errstate(invalid="ignore"):
                d_others = (
                    np.nanmin(
                        np.where(np.isfinite(others), np.abs(others - zp[:, None]), np.inf), axis=1
                    )
                    if others.shape[1]
                    else np.full(len(rows), np.inf)
                )
                side = np.sign(zp - zl)
                # another leaf's plane on the far side of the point from L (or within a jump of it)
                beyond = (
                    (
                        np.isfinite(others)
                        & (
                            (np.sign(others - zp[:, None]) == side[:, None])
                            | (np.abs(others - zp[:, None]) <= jump[:, None])
                        )
                    ).any(1)
                    if others.shape[1]
                    else np.zeros(len(rows), bool)
                )
                # the background: surface points beyond the point, seen from L
                bg = (
                    back
                    & (np.abs(nz - zl[:, None]) > jump[:, None])
                    & (np.sign(nz - zp[:, None]) == side[:, None])
                    & (np.abs(nz - zp[:, None]) > footprint[:, None])
                )
                d_bg = np.nanmin(np.where(bg, np.abs(nz - zp[:, None]), np.inf), axis=1)
                on_leaf = d_leaf <= noise_sigmas * noise.get(int(leaf), 0.0)
                mixed = np.isfinite(d_bg) & (d_leaf < d_bg) & ~beyond
                ok = (
                    adjacent[:, k]
                    & np.isfinite(zl)
                    & (d_leaf < d_others)
                    & (own < 2)
                    & (on_leaf | mixed)
                    & (d_leaf < best)
                )
            best = np.where(ok, d_leaf, best)
            take = np.where(ok, leaf, take)
        if not (take >= 0).any():
            break
        lab[rows[take >= 0], cols[take >= 0]] = take[take >= 0]
    out = lab[gi[:, 0], gi[:, 1]]
    return out, (out >= 0) & (labels < 0)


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
