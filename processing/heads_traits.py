"""One plant's leaves measured from every head of a several-head pushbroom station.

000_..., section 3.4: a top and a side hyperspectral camera, each with its depth sensor, "helps to
overcome overlapping". One head measures a leaf only where its depth sensor sees it
(:func:`processing.traits.leaf_traits`: each depth pixel's footprint on the leaf's fitted surface,
the hidden rest completed by :mod:`processing.occlusion`); here the heads' measurements of one
physical leaf are joined so that the part hidden from one head is measured from another, and the
surface two heads saw is counted once.

1. **Per head**: each head's cloud is segmented on its own depth grid and measured as a one-head
   cloud, with each leaf point's footprint (mm2) kept
   (:func:`processing.traits.leaf_traits_and_areas`).
2. **Identity** (:func:`identify_head_leaves`): the primary head's leaves are the first
   physical leaves; a later head's leaf point takes the physical leaf of the earlier head's pixel
   that covers it (step 3), its other points the leaf of the nearest covered point of their own
   segment unless that leaf is seen in front of them (a leaf does not hide itself: the segment
   joined a leaf hidden under it), and the rest of a segment no earlier head covers is a new
   physical leaf (one hidden from the top). The snapshot station's voxel vote (:func:`processing.leaf_identity.identify_leaves`)
   was tried first and does not fit two heads: with two views every voxel both see is a tie,
   which goes to the larger group, so a side segment spanning two top leaves joined them into
   one (a 51 cm2 and a 35 cm2 leaf read as one of 80 cm2 on a development plant); the points'
   heads' calibrated projections decide pixel by pixel instead.
3. **Coverage**: a leaf point of head ``j`` is *covered* by head ``i`` when, projected into head
   ``i``'s depth image (its calibrated pose and intrinsics, through the lens), the pixel it falls
   in is a leaf pixel of head ``i`` whose depth agrees with the point's along head ``i``'s ray
   (within ``tolerance_mm`` plus the depth step to the next pixel there: the two points are up
   to half a pixel apart on a sloping leaf). The nearest pixel is the one whose centre ray's
   footprint holds the point, the rule that decides a one-head leaf's outline, so a covered point
   is surface head ``i`` has counted already; so is a point on a background pixel next to one
   of head ``i``'s leaves (its free outline, whose pixels' centre-ray rule counted that part).
   A pixel of head ``i`` that sees a nearer surface there (an occluder) or has no point (no
   return, or a point its fusion dropped because its spectral camera could not see it) does not
   cover it: head ``i`` did not count that surface. Uncovered seams one pixel wide (the two
   lattices' outline rules and half a pixel of misregistration) count as covered
   (:func:`processing.leaf_union.thin_gaps_covered`).
4. **Union area**: the leaf's heads in the station's order (the primary, top head first: its
   view is the frontal one of most leaves, and the one-head figures are its); the first
   head's measured area, plus each other head's footprints of the leaf points no head before it
   covers (:func:`processing.leaf_union.union_leaf_areas`, as for the snapshot station's
   views). The whole-leaf estimate completes what no head saw: the
   first head's own completion (:mod:`processing.occlusion`) estimated its hidden part, the other
   heads measured some of it, so the estimate is ``max(union, first head's estimate)``;
   ``visible_fraction = union / estimate`` counts all heads.

Inclination and azimuth are of the footprint-weighted mean of the heads' leaf-plane normals (all
in the station frame), the centroid the footprint-weighted mean of the leaf's counted points (each
patch of the leaf once); the mean spectrum and NDVI are the primary head's when it saw the leaf (its spectra may
be reflectance; the other heads' are DN above their own dark), else the first head's that saw it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .cloud import SpectralCloud
from .leaf_union import coverage_matrix, union_estimate, union_leaf_areas
from .leaf_union import union_quality as _quality
from .segmentation import depth_frame_points
from .traits import LeafTraits, leaf_traits_and_areas

EY = np.array([0.0, 1.0, 0.0])

__all__ = [
    "HeadLeaves",
    "HeadsIdentity",
    "HeadsLeaf",
    "HeadsPlant",
    "coverage",
    "covering_labels",
    "identify_head_leaves",
    "leaves_over_heads",
    "heads_plant",
    "union_leaf_areas",
]


@dataclass
class HeadLeaves:
    """One head's segmented and measured cloud."""

    name: str
    cloud: SpectralCloud  # station frame, organised (grid_index), with depth pose and intrinsics
    labels: np.ndarray  # (N,) the head's own leaf labels, -1 none
    stage_mm: float  # stage position at the head's depth frame


@dataclass
class HeadsLeaf:
    """A physical leaf measured from several heads, and where its area came from."""

    traits: LeafTraits
    heads: list[str] = field(default_factory=list)  # heads that saw it, first the base
    measured_by_head_cm2: dict[str, float] = field(default_factory=dict)  # each head alone
    added_by_head_cm2: dict[str, float] = field(default_factory=dict)  # each head's share
    shared_cm2: float = 0.0  # surface a later head saw that an earlier one had counted


@dataclass
class HeadsPlant:
    leaves: list[HeadsLeaf]
    identity: HeadsIdentity
    per_head: dict[str, list[LeafTraits]]  # each head's measurement of the physical leaves
    labels: dict[str, np.ndarray]  # per head (N,): physical leaf id of each point, -1 none
    counted: dict[str, np.ndarray]  # per head (N,) bool: the point's footprint is in the union


def _in_frame(points: np.ndarray, from_stage_mm: float, to_stage_mm: float) -> np.ndarray:
    """Station-frame points taken with the stage at ``from_stage_mm`` where they are with it at
    ``to_stage_mm`` (:func:`processing.heads_merge._to_reference`'s rule)."""
    return np.asarray(points, float) + (from_stage_mm - to_stage_mm) * EY


def _organised(head: HeadLeaves, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head's (H, W) physical-leaf label image (-1 none) and its depth-frame z image (NaN)."""
    cloud = head.cloud
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise ValueError(f"head {head.name}: the cloud has no grid_index/grid_shape")
    h, w = cloud.grid_shape
    lab = np.full((h, w), -1, np.int64)
    z = np.full((h, w), np.nan)
    gi = cloud.grid_index
    lab[gi[:, 0], gi[:, 1]] = labels
    z[gi[:, 0], gi[:, 1]] = depth_frame_points(cloud)[:, 2]
    return lab, z


def coverage(
    points_station_mm: np.ndarray,
    head: HeadLeaves,
    labels: np.ndarray,
    tolerance_mm: float = 2.0,
) -> np.ndarray:
    """Per point (station frame, stage at ``head.stage_mm``): does head ``head`` see it as leaf
    surface? See the module docstring, step 3 (:func:`covering_labels` >= 0)."""
    return covering_labels(points_station_mm, head, labels, tolerance_mm) >= 0


def covering_labels(
    points_station_mm: np.ndarray,
    head: HeadLeaves,
    labels: np.ndarray,
    tolerance_mm: float = 2.0,
) -> np.ndarray:
    """Per point (station frame, stage at ``head.stage_mm``): the leaf label (``labels``, per
    point of ``head.cloud``) of the head's pixel that covers it, -1 where none does. A pixel
    covers a point when its point is a leaf's at the same depth along the ray (within
    ``tolerance_mm`` plus the depth step to the pixel's neighbours), or when it is the leaf's
    free outline: a pixel next to that leaf that sees something farther (the head's centre-ray
    rule counted the part of its outline pixels there). A pixel with no point (no depth
    return, or a point fusion dropped because the head's spectral camera could not see it)
    covers nothing: that head did not count the surface there."""
    return _seen_by(points_station_mm, head, labels, tolerance_mm)[0]


def _seen_by(
    points_station_mm: np.ndarray, head: HeadLeaves, labels: np.ndarray, tolerance_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the covering leaf label (:func:`covering_labels`) and the label of a leaf the
    head sees in front of it (nearer along the ray by more than the tolerance; -1 none)."""
    cloud = head.cloud
    if cloud.depth_pose_station is None or cloud.depth_intrinsics is None:
        raise ValueError(f"head {head.name}: the cloud has no depth pose or intrinsics")
    lab, z = _organised(head, labels)
    h, w = lab.shape
    d = cloud.depth_pose_station.inverse().apply(np.asarray(points_station_mm, float))
    out = np.full(len(d), -1, np.int64)
    before = np.full(len(d), -1, np.int64)
    front = d[:, 2] > 1.0
    if not front.any():
        return out, before
    uv = cloud.depth_intrinsics.project(d[front])
    c, r = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inb = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    idx = np.flatnonzero(front)[inb]
    r, c = r[inb], c[inb]
    step = _depth_step(z)
    zr = z[r, c]
    tol = tolerance_mm + np.where(np.isfinite(step[r, c]), step[r, c], 0.0)
    finite = np.isfinite(zr)
    dz = np.where(finite, zr, 0.0) - d[idx, 2]
    same = (lab[r, c] >= 0) & finite & (np.abs(dz) <= tol)
    near = ndimage.grey_dilation(lab, size=(3, 3))  # a neighbouring leaf's label (-1 none)
    rim = (lab[r, c] < 0) & (near[r, c] >= 0) & finite & (dz > tol)
    out[idx] = np.where(same, lab[r, c], np.where(rim, near[r, c], -1))
    before[idx] = np.where((lab[r, c] >= 0) & finite & (dz < -tol), lab[r, c], -1)
    return out, before


def _depth_step(z: np.ndarray) -> np.ndarray:
    """Per pixel: the larger depth change to a 4-neighbour on the same surface (steps over
    20 mm are jumps between surfaces, not slope), NaN where none."""
    steps = []
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(z, shift, axis=axis)
            if shift == 1:
                edge = (slice(0, 1), slice(None)) if axis == 0 else (slice(None), slice(0, 1))
            else:
                edge = (
                    (slice(-1, None), slice(None)) if axis == 0 else (slice(None), slice(-1, None))
                )
            nb[edge] = np.nan
            dz = np.abs(nb - z)
            steps.append(np.where(dz < 20.0, dz, np.nan))
    stack = np.stack(steps)
    with np.errstate(all="ignore"):
        m = np.nanmax(np.where(np.isfinite(stack), stack, -np.inf), axis=0)
    return np.where(np.isfinite(m), m, np.nan)


def heads_plant(
    heads: list[HeadLeaves],
    per_head_traits: list[list[LeafTraits]],
    per_head_point_areas: list[np.ndarray],
    identity: HeadsIdentity,
    tolerance_mm: float = 2.0,
    opening_px: int = 2,
) -> HeadsPlant:
    """The physical leaves of ``identity`` measured over all heads (module docstring, steps 3-4).
    ``per_head_traits[k]``/``per_head_point_areas[k]``: head ``k`` measured with the physical
    ids ``identity.labels[k]`` (:func:`processing.traits.leaf_traits_and_areas`); head 0 is the
    primary one, whose stage position is the leaves' frame."""
    n = len(heads)
    if not (n == len(per_head_traits) == len(per_head_point_areas) == len(identity.labels)):
        raise ValueError("heads_plant: one cloud, traits, point areas and labels per head")
    # cov[j][i]: which of head j's points head i covers (leaf points only are ever used)
    cov = coverage_matrix(
        [h.cloud for h in heads],
        identity.labels,
        lambda j, i, pts: coverage(
            _in_frame(pts, heads[j].stage_mm, heads[i].stage_mm),
            heads[i],
            identity.labels[i],
            tolerance_mm,
        ),
        opening_px,
    )
    counted = {h.name: np.zeros(len(h.cloud), bool) for h in heads}
    leaves = []
    for leaf in range(identity.count):
        seen = [
            (k, t) for k, traits in enumerate(per_head_traits) for t in traits if t.leaf_id == leaf
        ]
        if not seen:
            continue
        merged = _leaf_over_heads(leaf, seen, heads, per_head_point_areas, identity, cov)
        for h in heads:
            sel = identity.labels[heads.index(h)] == leaf
            counted[h.name][sel] = merged[1].get(h.name, np.zeros(int(sel.sum()), bool))
        leaves.append(merged[0])
    return HeadsPlant(
        leaves,
        identity,
        {h.name: t for h, t in zip(heads, per_head_traits)},
        {h.name: lab for h, lab in zip(heads, identity.labels)},
        counted,
    )


def _leaf_over_heads(
    leaf: int,
    seen: list[tuple[int, LeafTraits]],
    heads: list[HeadLeaves],
    point_areas: list[np.ndarray],
    identity: HeadsIdentity,
    cov: list[list[np.ndarray | None]],
) -> tuple[HeadsLeaf, dict[str, np.ndarray]]:
    """The physical leaf ``leaf`` from the heads that saw it (``seen``: head index, traits)."""
    by_k = dict(seen)
    measured = {k: t.area_measured_cm2 for k, t in seen}
    order = sorted(measured)  # the station's order of heads: the primary head first
    sels = [identity.labels[k] == leaf for k in range(len(heads))]
    areas = [point_areas[k][sels[k]] for k in range(len(heads))]
    covered = [[None if c is None else c[sels[k]] for c in cov[k]] for k in range(len(heads))]
    _, added, shared, counted = union_leaf_areas(areas, covered, order)
    base = by_k[order[0]]
    # the base head's own measurement includes its filled dropouts; the others' added footprints
    union, estimate, high, visible = union_estimate(base, sum(added[k] for k in order[1:]))
    w = np.array([max(by_k[k].area_measured_cm2, 0.0) for k in order], float)
    w = w / w.sum() if w.sum() > 0 else np.full(len(order), 1.0 / len(order))
    normal = _mean_normal([by_k[k].normal for k in order], w)
    vertical = all(np.isfinite(by_k[k].inclination_deg) for k in order)
    centroid = _union_centroid(heads, sels, areas, counted, order)
    spec = by_k[0] if 0 in by_k else base  # the primary head's spectra when it saw the leaf
    traits = LeafTraits(
        leaf_id=leaf,
        points=int(sum(t.points for _, t in seen)),
        area_cm2=estimate / 100.0,
        area_mesh_cm2=base.area_mesh_cm2,
        inclination_deg=_inclination(normal) if vertical else float("nan"),
        normal=normal.tolist(),
        centroid_mm=[float(x) for x in centroid],
        ndvi_mean=spec.ndvi_mean,
        mean_spectrum=list(spec.mean_spectrum),
        area_measured_cm2=union / 100.0,
        area_cm2_low=union / 100.0,
        area_cm2_high=high / 100.0,
        visible_fraction=float(visible),
        azimuth_deg=_azimuth(normal),
        length_mm=base.length_mm,
        width_mm=base.width_mm,
        quality=_quality([by_k[k] for k in order], visible),
        clean_points=spec.clean_points,
    )
    names = [heads[k].name for k in order]
    record = HeadsLeaf(
        traits,
        names,
        {heads[k].name: round(float(measured[k]), 4) for k in order},
        {
            heads[k].name: round((base.area_measured_cm2 if pos == 0 else added[k] / 100.0), 4)
            for pos, k in enumerate(order)
        },
        round(shared / 100.0, 4),
    )
    return record, {heads[k].name: counted[k] for k in order}


def _union_centroid(
    heads: list[HeadLeaves],
    sels: list[np.ndarray],
    areas: list[np.ndarray],
    counted: list[np.ndarray],
    order: list[int],
) -> np.ndarray:
    """Footprint-weighted mean of the leaf's counted points (each patch once) in the station
    frame at the primary head's stage position."""
    ref = heads[0].stage_mm
    pts, w = [], []
    for k in order:
        p = _in_frame(heads[k].cloud.points_mm[sels[k]], heads[k].stage_mm, ref)
        pts.append(p[counted[k]])
        w.append(np.asarray(areas[k], float)[counted[k]])
    p, ww = np.concatenate(pts), np.concatenate(w)
    if not len(p):
        return np.full(3, np.nan)
    if ww.sum() <= 0:
        return p.mean(0)
    return (p * ww[:, None]).sum(0) / ww.sum()


def _mean_normal(normals: list[list[float]], w: np.ndarray) -> np.ndarray:
    """Unit ``w``-weighted mean of the heads' leaf-plane normals, each flipped up first."""
    ns = []
    for n in normals:
        v = np.asarray(n, float)
        ns.append(v if v[2] >= 0 else -v)
    m = (np.asarray(ns) * w[:, None]).sum(0)
    return m / max(float(np.linalg.norm(m)), 1e-12)


def _inclination(normal: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(normal[2]), 0.0, 1.0))))


def _azimuth(normal: np.ndarray) -> float:
    if np.hypot(normal[0], normal[1]) <= 1e-6:
        return float("nan")
    return float(np.degrees(np.arctan2(normal[1], normal[0])) % 360.0)


@dataclass
class HeadsIdentity:
    """Physical leaf ids across the heads."""

    labels: list[np.ndarray]  # per head (N,): physical leaf id of each point, -1 not a leaf
    count: int
    new_in_head: list[int]  # per head: physical leaves no earlier head saw


def identify_head_leaves(heads: list[HeadLeaves], tolerance_mm: float = 2.0) -> HeadsIdentity:
    """Physical leaf ids across heads (module docstring, step 2): the primary head's leaves are
    the first physical leaves; each later head's leaf point takes the physical leaf of the pixel
    of an earlier head that covers it (:func:`covering_labels`), its other points the leaf of
    the nearest covered point of their own segment, and a segment no earlier head covers at all
    is a new physical leaf."""
    if not heads:
        raise ValueError("identify_head_leaves: no heads")
    first = np.asarray(heads[0].labels, np.int64)
    ids = np.unique(first[first >= 0])
    remap = np.full(int(first.max(initial=-1)) + 2, -1, np.int64)
    remap[ids] = np.arange(len(ids))
    labels = [remap[first]]
    count = len(ids)
    new = [count]
    for k in range(1, len(heads)):
        lab_k, added = _labels_from_earlier(heads, labels, k, count, tolerance_mm)
        labels.append(lab_k)
        new.append(added)
        count += added
    return HeadsIdentity(labels, count, new)


def _labels_from_earlier(
    heads: list[HeadLeaves], labels: list[np.ndarray], k: int, first_new: int, tol: float
) -> tuple[np.ndarray, int]:
    """Head ``k``'s points' physical leaves from the heads before it (``labels``), and how many
    new physical leaves (numbered from ``first_new``) its uncovered segments are."""
    from scipy.spatial import cKDTree

    hk = heads[k]
    own = np.asarray(hk.labels, np.int64)
    out = np.full(len(own), -1, np.int64)
    behind = np.full(len(own), -1, np.int64)  # the earlier head's leaf seen in front of it
    on = np.flatnonzero(own >= 0)
    for i in range(k):
        todo = on[out[on] < 0]
        if not len(todo):
            break
        pts = _in_frame(hk.cloud.points_mm[todo], hk.stage_mm, heads[i].stage_mm)
        cover, front = _seen_by(pts, heads[i], labels[i], tol)
        out[todo] = cover
        behind[todo] = np.where(behind[todo] >= 0, behind[todo], front)
    added = 0
    for seg in np.unique(own[on]):
        m = own == seg
        got = np.flatnonzero(m & (out >= 0))
        rest = np.flatnonzero(m & (out < 0))
        if len(got) and len(rest):
            _, nn = cKDTree(hk.cloud.points_mm[got]).query(hk.cloud.points_mm[rest])
            near = out[got[nn]]
            # a leaf does not hide itself: a point under the leaf it would join is another leaf
            ok = near != behind[rest]
            out[rest[ok]] = near[ok]
            rest = rest[~ok]
        if len(rest):  # the segment's part no earlier head saw: a leaf hidden from them
            out[rest] = first_new + added
            added += 1
    return out, added


def leaves_over_heads(
    heads: list[HeadLeaves],
    ndvi_offsets: list[float] | None = None,
    plant_masks: list[np.ndarray | None] | None = None,
    tolerance_mm: float = 2.0,
) -> HeadsPlant:
    """Steps 2-4 of the module docstring on the heads' own segmentations (``heads[k].labels``):
    physical ids (:func:`identify_head_leaves`), each head's measurement of them
    (:func:`processing.traits.leaf_traits_and_areas`; ``ndvi_offsets[k]``, ``plant_masks[k]``
    as :func:`processing.traits.leaf_traits` takes them) and their union (:func:`heads_plant`)."""
    offsets = ndvi_offsets if ndvi_offsets is not None else [0.0] * len(heads)
    masks = plant_masks if plant_masks is not None else [None] * len(heads)
    if not len(heads) == len(offsets) == len(masks):
        raise ValueError("leaves_over_heads: one NDVI offset and plant mask per head")
    identity = identify_head_leaves(heads, tolerance_mm)
    measured = [
        leaf_traits_and_areas(h.cloud, identity.labels[k], ndvi_offset=off, plant=m)
        for k, (h, off, m) in enumerate(zip(heads, offsets, masks))
    ]
    return heads_plant(
        heads, [m[0] for m in measured], [m[1] for m in measured], identity, tolerance_mm
    )
