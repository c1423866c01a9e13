"""One plant's leaves measured from every head of a several-head pushbroom station.

000_..., section 3.4: a top and a side hyperspectral camera, each with its depth sensor, "helps to
overcome overlapping". One head measures a leaf only where its depth sensor sees it
(:func:`processing.traits.leaf_traits`: each depth pixel's footprint on the leaf's fitted surface,
the hidden rest completed by :mod:`processing.occlusion`); here the heads' measurements of one
physical leaf are joined so that the part hidden from one head is measured from another, and the
surface two heads saw is counted once.

1. **Per head**: each head's cloud is segmented on its own depth grid and measured as a one-head
   cloud, with each leaf point's footprint (mm2) kept
   (:func:`processing.traits.leaf_traits_and_footprints`); with the head's own depth frame
   (``HeadLeaves.depth_mm``) the depth pixels on a leaf that its line camera missed (fusion
   dropped them) are measured with the leaf as on a one-head station
   (:func:`processing.segmentation.unfused_leaf_pixels`), placed in the station frame through
   the head's calibrated depth pose (:func:`head_pixels`), and take part in steps 3-4 as the
   head's points do: a surface only the side's depth sensor saw is counted, and one the top's
   depth saw but not its camera is not counted again from the side.
2. **Identity** (:func:`identify_head_leaves`): the primary head's leaves are the first
   physical leaves; a later head's leaf point takes the physical leaf of the earlier head's pixel
   that covers it (step 3), its other points the leaf of the nearest covered point of their own
   segment unless that leaf is seen in front of them (a leaf does not hide itself: the segment
   joined a leaf hidden under it) or the earlier head sees the point as no leaf, and the
   connected parts left are new physical leaves (hidden from the top, or not segmented there)
   when large enough, else slivers of the leaf they border (:func:`_labels_from_earlier`); the
   earlier head's plant points a new leaf covers (and its own unfiltered pieces of that surface)
   join the new leaf, so it is measured from every head that saw it (:func:`_adopt_new_leaves`). The snapshot station's voxel vote (:func:`processing.leaf_identity.identify_leaves`)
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
   ``visible_fraction = union / estimate`` counts all heads. The first head's upper bound
   (``area_cm2_high``: its outline bounds what it could not see) caps what the others add:
   more is another leaf's surface joined to this one.

Inclination and azimuth are of the footprint-weighted mean of the heads' leaf-plane normals (all
in the station frame), the centroid the footprint-weighted mean of the leaf's counted points (each
patch of the leaf once); the mean spectrum and NDVI are the primary head's when it saw the leaf (its spectra may
be reflectance; the other heads' are DN above their own dark), else the first head's that saw it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .cloud import SpectralCloud
from .leaf_union import thin_gaps_covered as _thin_gaps_covered
from .leaf_union import union_estimate, union_leaf_areas
from .leaf_union import union_quality as _quality
from .segmentation import depth_frame_points, depth_image_points, label_leaves
from .traits import LeafFootprints, LeafTraits, leaf_traits_and_footprints

EY = np.array([0.0, 1.0, 0.0])
# a covering pixel's depth tolerance: ``tolerance_mm`` plus this share of the depth step to its
# neighbours (the point is up to half a pixel from the pixel's centre ray on a sloping leaf).
# On traits-plant-01..03 (the benchmark's first three plants; 04-06 were not looked at): the
# whole step 10.5 % all-leaves error, half 10.0 %, none 14.1 % (a steep leaf's own points
# uncovered by its own pixels)
STEP_SHARE = 0.5


__all__ = [
    "HeadLeaves",
    "HeadsIdentity",
    "HeadsLeaf",
    "HeadsPlant",
    "HeadPixels",
    "head_pixels",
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
    depth_mm: np.ndarray | None = None  # (H, W) the depth frame the cloud was fused from
    mixed: np.ndarray | None = None  # (N,) leaf points whose depth is a mixed return


@dataclass
class HeadPixels:
    """One head's measured pixels: its cloud's points (first, in the cloud's order) and the
    unfused depth pixels its leaves were measured with (:class:`processing.traits.LeafFootprints`:
    the depth sensor saw the leaf there, the head's spectral camera did not)."""

    rc: np.ndarray  # (M, 2) lattice indices
    points_mm: np.ndarray  # (M, 3) station frame, stage at the head's depth frame
    depth_z_mm: np.ndarray  # (M,) z along the head's depth sensor's axis
    labels: np.ndarray  # (M,) physical leaf id, -1 none
    areas_mm2: np.ndarray  # (M,) footprint on the leaf (0 off the leaves)
    fused: int  # the first ``fused`` entries are the cloud's points

    def unfused(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The unfused pixels' lattice indices, labels and depth z."""
        f = self.fused
        return self.rc[f:], self.labels[f:], self.depth_z_mm[f:]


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


Unfused = tuple[np.ndarray, np.ndarray, np.ndarray]  # a head's unfused pixels: rc, labels, z


def _organised(
    head: HeadLeaves, labels: np.ndarray, unfused: Unfused | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Head's (H, W) physical-leaf label image (-1 none) and its depth-frame z image (NaN),
    with ``unfused`` (lattice indices, labels, z of the unfused pixels the head measured its
    leaves with) on pixels that have no point."""
    cloud = head.cloud
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise ValueError(f"head {head.name}: the cloud has no grid_index/grid_shape")
    h, w = cloud.grid_shape
    lab = np.full((h, w), -1, np.int64)
    z = np.full((h, w), np.nan)
    if unfused is not None and len(unfused[0]):
        rc, ul, uz = unfused
        lab[rc[:, 0], rc[:, 1]] = ul
        z[rc[:, 0], rc[:, 1]] = uz
    gi = cloud.grid_index
    lab[gi[:, 0], gi[:, 1]] = labels
    z[gi[:, 0], gi[:, 1]] = depth_frame_points(cloud)[:, 2]
    return lab, z


def head_pixels(head: HeadLeaves, labels: np.ndarray, footprints: LeafFootprints) -> HeadPixels:
    """Head ``head``'s measured pixels (:class:`HeadPixels`) from its physical ``labels`` (per
    point) and its leaves' footprints; the unfused pixels are placed from ``head.depth_mm``
    through the head's calibrated depth pose and intrinsics."""
    cloud = head.cloud
    if cloud.grid_index is None or cloud.depth_pose_station is None:
        raise ValueError(f"head {head.name}: the cloud has no grid_index or depth pose")
    pa = np.asarray(footprints.point_mm2, float)
    if pa.shape != (len(cloud),):
        raise ValueError(
            f"head {head.name}: point footprints must be ({len(cloud)},); got {pa.shape}"
        )
    rc = [np.asarray(cloud.grid_index, np.int64)]
    pts = [np.asarray(cloud.points_mm, float)]
    z = [depth_frame_points(cloud)[:, 2]]
    lab = [np.asarray(labels, np.int64)]
    area = [pa]
    extra = np.argwhere(np.asarray(footprints.unfused_labels) >= 0)
    if len(extra) and head.depth_mm is not None:
        d = depth_image_points(cloud, head.depth_mm)[extra[:, 0], extra[:, 1]]
        ok = np.isfinite(d).all(axis=1)
        extra, d = extra[ok], d[ok]
        rc.append(extra)
        pts.append(cloud.depth_pose_station.apply(d))
        z.append(d[:, 2])
        lab.append(np.asarray(footprints.unfused_labels)[extra[:, 0], extra[:, 1]])
        area.append(np.asarray(footprints.unfused_mm2, float)[extra[:, 0], extra[:, 1]])
    return HeadPixels(
        np.concatenate(rc),
        np.concatenate(pts),
        np.concatenate(z),
        np.concatenate(lab),
        np.concatenate(area),
        len(cloud),
    )


def coverage(
    points_station_mm: np.ndarray,
    head: HeadLeaves,
    labels: np.ndarray,
    tolerance_mm: float = 2.0,
    unfused: Unfused | None = None,
) -> np.ndarray:
    """Per point (station frame, stage at ``head.stage_mm``): does head ``head`` see it as leaf
    surface? See the module docstring, step 3 (:func:`covering_labels` >= 0)."""
    return covering_labels(points_station_mm, head, labels, tolerance_mm, unfused) >= 0


def covering_labels(
    points_station_mm: np.ndarray,
    head: HeadLeaves,
    labels: np.ndarray,
    tolerance_mm: float = 2.0,
    unfused: Unfused | None = None,
) -> np.ndarray:
    """Per point (station frame, stage at ``head.stage_mm``): the leaf label (``labels``, per
    point of ``head.cloud``; ``unfused``: the unfused pixels the head measured its leaves with,
    their lattice indices, labels and depth z) of the head's pixel that covers it, -1 where
    none does. A pixel
    covers a point when its point is a leaf's at the same depth along the ray (within
    ``tolerance_mm`` plus the depth step to the pixel's neighbours), or when it is the leaf's
    free outline: a pixel next to that leaf that sees something farther (the head's centre-ray
    rule counted the part of its outline pixels there). A pixel with no point (no depth
    return, or a point fusion dropped because the head's spectral camera could not see it)
    covers nothing: that head did not count the surface there."""
    return _seen_by(points_station_mm, head, labels, tolerance_mm, unfused)[0]


def _seen_by(
    points_station_mm: np.ndarray,
    head: HeadLeaves,
    labels: np.ndarray,
    tolerance_mm: float,
    unfused: Unfused | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: the covering leaf label (:func:`covering_labels`), the label of a leaf the
    head sees in front of it (nearer along the ray by more than the tolerance; -1 none) and
    whether the head sees it, at its depth, as surface that is no leaf of its own (a plant part
    its segmentation left out, or the soil)."""
    cloud = head.cloud
    if cloud.depth_pose_station is None or cloud.depth_intrinsics is None:
        raise ValueError(f"head {head.name}: the cloud has no depth pose or intrinsics")
    lab, z = _organised(head, labels, unfused)
    h, w = lab.shape
    d = cloud.depth_pose_station.inverse().apply(np.asarray(points_station_mm, float))
    out = np.full(len(d), -1, np.int64)
    before = np.full(len(d), -1, np.int64)
    plain = np.zeros(len(d), bool)
    front = d[:, 2] > 1.0
    if not front.any():
        return out, before, plain
    uv = cloud.depth_intrinsics.project(d[front])
    c, r = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inb = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    idx = np.flatnonzero(front)[inb]
    r, c = r[inb], c[inb]
    step = _depth_step(z)
    zr = z[r, c]
    tol = tolerance_mm + STEP_SHARE * np.where(np.isfinite(step[r, c]), step[r, c], 0.0)
    finite = np.isfinite(zr)
    dz = np.where(finite, zr, 0.0) - d[idx, 2]
    same = (lab[r, c] >= 0) & finite & (np.abs(dz) <= tol)
    near = ndimage.grey_dilation(lab, size=(3, 3))  # a neighbouring leaf's label (-1 none)
    rim = (lab[r, c] < 0) & (near[r, c] >= 0) & finite & (dz > tol)
    out[idx] = np.where(same, lab[r, c], np.where(rim, near[r, c], -1))
    before[idx] = np.where((lab[r, c] >= 0) & finite & (dz < -tol), lab[r, c], -1)
    plain[idx] = (lab[r, c] < 0) & finite & (np.abs(dz) <= tol) & ~rim
    return out, before, plain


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
    per_head_point_areas: Sequence[np.ndarray | LeafFootprints],
    identity: HeadsIdentity,
    tolerance_mm: float = 2.0,
    opening_px: int = 2,
) -> HeadsPlant:
    """The physical leaves of ``identity`` measured over all heads (module docstring, steps 3-4).
    ``per_head_traits[k]``/``per_head_point_areas[k]``: head ``k`` measured with the physical
    ids ``identity.labels[k]`` (:func:`processing.traits.leaf_traits_and_footprints`: with its
    unfused pixels' footprints, or each point's footprint alone); head 0 is the primary one,
    whose stage position is the leaves' frame."""
    n = len(heads)
    if not (n == len(per_head_traits) == len(per_head_point_areas) == len(identity.labels)):
        raise ValueError("heads_plant: one cloud, traits, point areas and labels per head")
    pix = [
        head_pixels(h, identity.labels[k], _footprints(h, a))
        for k, (h, a) in enumerate(zip(heads, per_head_point_areas))
    ]
    unf = [p.unfused() for p in pix]
    # cov[j][i]: which of head j's pixels head i covers (leaf pixels only are ever used)
    cov: list[list[np.ndarray | None]] = [[None] * n for _ in range(n)]
    for j, hj in enumerate(heads):
        on = pix[j].labels >= 0
        for i, hi in enumerate(heads):
            if i == j:
                continue
            c = np.zeros(len(on), bool)
            if on.any():
                pts = _in_frame(pix[j].points_mm[on], hj.stage_mm, hi.stage_mm)
                c[on] = coverage(pts, hi, identity.labels[i], tolerance_mm, unf[i])
            shape = hj.cloud.grid_shape
            cov[j][i] = (
                c
                if shape is None
                else _thin_gaps_covered(
                    pix[j].rc, (int(shape[0]), int(shape[1])), on, c, opening_px
                )
            )
    counted = {h.name: np.zeros(len(h.cloud), bool) for h in heads}
    leaves = []
    for leaf in range(identity.count):
        seen = [
            (k, t) for k, traits in enumerate(per_head_traits) for t in traits if t.leaf_id == leaf
        ]
        if not seen:
            continue
        merged = _leaf_over_heads(leaf, seen, heads, pix, cov)
        for k, h in enumerate(heads):
            sel = pix[k].labels == leaf
            got = merged[1].get(h.name, np.zeros(int(sel.sum()), bool))
            fused = sel[: pix[k].fused]
            counted[h.name][fused] = got[: int(fused.sum())]
        leaves.append(merged[0])
    return HeadsPlant(
        leaves,
        identity,
        {h.name: t for h, t in zip(heads, per_head_traits)},
        {h.name: lab for h, lab in zip(heads, identity.labels)},
        counted,
    )


def _footprints(head: HeadLeaves, areas: np.ndarray | LeafFootprints) -> LeafFootprints:
    """``areas`` as :class:`processing.traits.LeafFootprints` (points' footprints alone: no
    unfused pixels)."""
    if isinstance(areas, LeafFootprints):
        return areas
    shape = head.cloud.grid_shape or (0, 0)
    return LeafFootprints(np.asarray(areas, float), np.zeros(shape), np.full(shape, -1, np.int64))


def _leaf_over_heads(
    leaf: int,
    seen: list[tuple[int, LeafTraits]],
    heads: list[HeadLeaves],
    pix: list[HeadPixels],
    cov: list[list[np.ndarray | None]],
) -> tuple[HeadsLeaf, dict[str, np.ndarray]]:
    """The physical leaf ``leaf`` from the heads that saw it (``seen``: head index, traits);
    ``pix[k]``: head ``k``'s measured pixels, ``cov[j][i]``: which of them head ``i`` covers.
    Also returns, per head, which of the leaf's pixels its union area counts."""
    by_k = dict(seen)
    measured = {k: t.area_measured_cm2 for k, t in seen}
    order = sorted(measured)  # the station's order of heads: the primary head first
    sels = [p.labels == leaf for p in pix]
    areas = [p.areas_mm2[sels[k]] for k, p in enumerate(pix)]
    covered = [[None if c is None else c[sels[k]] for c in cov[k]] for k in range(len(heads))]
    _, added, shared, counted = union_leaf_areas(areas, covered, order)
    base = by_k[order[0]]
    high_mm2 = base.area_cm2_high * 100.0
    more = sum(added[k] for k in order[1:])
    room = high_mm2 - base.area_measured_cm2 * 100.0
    if np.isfinite(high_mm2) and more > max(room, 0.0):
        # the base head's outline bounds what it did not see (processing.occlusion's upper
        # bound): more than that from the other heads is surface of another leaf
        scale = max(room, 0.0) / more
        for k in order[1:]:
            shared += added[k] * (1.0 - scale)
            added[k] *= scale
    # the base head's own measurement includes its filled dropouts; the others' added footprints
    union, estimate, high, visible = union_estimate(base, sum(added[k] for k in order[1:]))
    w = np.array([max(by_k[k].area_measured_cm2, 0.0) for k in order], float)
    w = w / w.sum() if w.sum() > 0 else np.full(len(order), 1.0 / len(order))
    normal = _mean_normal([by_k[k].normal for k in order], w)
    vertical = all(np.isfinite(by_k[k].inclination_deg) for k in order)
    centroid = _union_centroid(heads, pix, sels, areas, counted, order)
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
    pix: list[HeadPixels],
    sels: list[np.ndarray],
    areas: list[np.ndarray],
    counted: list[np.ndarray],
    order: list[int],
) -> np.ndarray:
    """Footprint-weighted mean of the leaf's counted pixels (each patch once) in the station
    frame at the primary head's stage position."""
    ref = heads[0].stage_mm
    pts, w = [], []
    for k in order:
        p = _in_frame(pix[k].points_mm[sels[k]], heads[k].stage_mm, ref)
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


def identify_head_leaves(
    heads: list[HeadLeaves],
    tolerance_mm: float = 2.0,
    min_new_leaf_mm2: float = 300.0,
    plant_masks: list[np.ndarray | None] | None = None,
) -> HeadsIdentity:
    """Physical leaf ids across heads (module docstring, step 2): the primary head's leaves are
    the first physical leaves; each later head's leaf point takes the physical leaf of the pixel
    of an earlier head that covers it (:func:`covering_labels`), its other points the leaf of
    the nearest covered point of their own segment, and the connected parts of a segment no
    earlier head covers are new physical leaves when larger than ``min_new_leaf_mm2``
    (projected on the head's image: a lower bound of their area) and else join that nearest
    leaf (:func:`_labels_from_earlier`). An earlier head's points that are no leaf of its own
    but plant (``plant_masks[i]``, all points when None) and that a later head's new leaf
    covers take that leaf (:func:`_adopt_new_leaves`): the earlier head saw the leaf and its
    segmentation left it out (a steep leaf broken into slivers by its depth steps), so it
    measures it there too."""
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
        lab_k, added = _labels_from_earlier(heads, labels, k, count, tolerance_mm, min_new_leaf_mm2)
        labels.append(lab_k)
        new.append(added)
        if added:
            masks = plant_masks if plant_masks is not None else [None] * len(heads)
            for i in range(k):
                labels[i] = _adopt_new_leaves(
                    heads[i], labels[i], masks[i], heads[k], lab_k, count, tolerance_mm
                )
        count += added
    return HeadsIdentity(labels, count, new)


def _adopt_new_leaves(
    head: HeadLeaves,
    labels: np.ndarray,
    plant: np.ndarray | None,
    later: HeadLeaves,
    later_labels: np.ndarray,
    first_new: int,
    tol: float,
) -> np.ndarray:
    """``labels`` (head ``head``'s physical ids) with its points that are no leaf but plant
    (``plant``; None: any) given the new leaf (id >= ``first_new``) of ``later`` that covers
    them (:func:`covering_labels` with ``later``'s labels, new leaves only)."""
    free = (np.asarray(labels) < 0) & (np.ones(len(labels), bool) if plant is None else plant)
    idx = np.flatnonzero(free)
    if not len(idx):
        return labels
    only_new = np.where(np.asarray(later_labels) >= first_new, later_labels, -1)
    pts = _in_frame(head.cloud.points_mm[idx], head.stage_mm, later.stage_mm)
    got = _seen_by(pts, later, only_new, tol)[0]
    out = np.array(labels, copy=True)
    out[idx] = np.where(got >= first_new, got, out[idx])
    if not (got >= first_new).any():
        return out
    # the head's own pieces of that surface (its segmentation's parts without the size
    # filter, on the free points): a piece the new leaf covers in part is that leaf's whole
    pieces = label_leaves(head.cloud, free, min_leaf_area_mm2=0.0)
    for piece in np.unique(pieces[idx[got >= first_new]]):
        if piece < 0:
            continue
        in_piece = pieces == piece
        taken = out[in_piece & (out >= first_new)]
        out[in_piece] = np.bincount(taken).argmax()
    return out


def _labels_from_earlier(
    heads: list[HeadLeaves],
    labels: list[np.ndarray],
    k: int,
    first_new: int,
    tol: float,
    min_new_leaf_mm2: float = 300.0,
) -> tuple[np.ndarray, int]:
    """Head ``k``'s points' physical leaves from the heads before it (``labels``), and how many
    new physical leaves (numbered from ``first_new``) its uncovered parts are.

    A point an earlier head covers takes that head's leaf. Of a segment's other points, one
    joins the leaf of the segment's nearest covered point unless an earlier head sees that leaf
    in front of it (a leaf does not hide itself: the segment joined a leaf hidden under it) or
    sees the point itself, at its depth, as no leaf (the earlier head's segmentation left that
    surface out: it is another leaf the segment ran into, not the covered leaf's hidden part;
    on the benchmark's development plants a side segment across a steep leaf the top did not
    segment and the leaf beside it gave that leaf 7.5 cm2 of the other's area). The points
    left are split into their connected parts on the head's lattice (8-neighbours); a part
    whose projected area (``z^2 / (fx fy)`` per pixel, a lower bound of its area) is at least
    ``min_new_leaf_mm2`` is a new physical leaf (a leaf hidden from the earlier heads, or one
    they did not segment), a smaller one is a sliver of the segment's leaf (a noisy or
    misregistered stretch of its margin) and joins the nearest covered leaf, when there is one."""
    from scipy.spatial import cKDTree

    hk = heads[k]
    own = np.asarray(hk.labels, np.int64)
    out = np.full(len(own), -1, np.int64)
    behind = np.full(len(own), -1, np.int64)  # the earlier head's leaf seen in front of it
    plain = np.zeros(len(own), bool)  # an earlier head sees it as no leaf of its own
    on = np.flatnonzero(own >= 0)
    for i in range(k):
        todo = on[out[on] < 0]
        if not len(todo):
            break
        pts = _in_frame(hk.cloud.points_mm[todo], hk.stage_mm, heads[i].stage_mm)
        cover, front, seen_plain = _seen_by(pts, heads[i], labels[i], tol)
        out[todo] = cover
        behind[todo] = np.where(behind[todo] >= 0, behind[todo], front)
        plain[todo] |= seen_plain & (cover < 0)
    px_mm2 = _projected_pixel_mm2(hk.cloud)
    added = 0
    for seg in np.unique(own[on]):
        m = own == seg
        got = np.flatnonzero(m & (out >= 0))
        rest = np.flatnonzero(m & (out < 0))
        near = np.full(len(rest), -1, np.int64)
        if len(got) and len(rest):
            _, nn = cKDTree(hk.cloud.points_mm[got]).query(hk.cloud.points_mm[rest])
            near = out[got[nn]]
            ok = (near != behind[rest]) & ~plain[rest]
            out[rest[ok]] = near[ok]
            rest, near = rest[~ok], near[~ok]
        for part in _connected_parts(hk.cloud, rest):
            if px_mm2[rest[part]].sum() >= min_new_leaf_mm2 or not (near[part] >= 0).any():
                out[rest[part]] = first_new + added  # a leaf hidden from the earlier heads
                added += 1
            else:  # a sliver of the segment's leaf: the one it borders most
                out[rest[part]] = _bordering_leaf(hk.cloud, rest[part], got, out, near[part])
    return out, added


def _bordering_leaf(
    cloud: SpectralCloud, part: np.ndarray, got: np.ndarray, out: np.ndarray, near: np.ndarray
) -> int:
    """The physical leaf of the covered points ``got`` (of the same segment) that border the
    points ``part`` most on the lattice (8-neighbours), else the commonest of their nearest
    covered points' leaves ``near``."""
    if cloud.grid_index is not None and cloud.grid_shape is not None and len(got):
        gi = cloud.grid_index
        mask = np.zeros(cloud.grid_shape, bool)
        mask[gi[part, 0], gi[part, 1]] = True
        ring = ndimage.binary_dilation(mask, np.ones((3, 3), bool)) & ~mask
        touching = got[ring[gi[got, 0], gi[got, 1]]]
        if len(touching):
            return int(np.bincount(out[touching]).argmax())
    return int(np.bincount(near[near >= 0]).argmax())


def _projected_pixel_mm2(cloud: SpectralCloud) -> np.ndarray:
    """Per point: its pixel's area projected at its depth, ``z^2 / (fx fy)`` (mm2)."""
    if cloud.depth_intrinsics is None:
        raise ValueError("the cloud has no depth intrinsics: cannot size its pixels")
    z = depth_frame_points(cloud)[:, 2]
    return z**2 / (float(cloud.depth_intrinsics.fx) * float(cloud.depth_intrinsics.fy))


def _connected_parts(cloud: SpectralCloud, idx: np.ndarray) -> list[np.ndarray]:
    """The points ``idx`` of ``cloud`` split into their 8-connected parts on its lattice, as
    positions in ``idx``."""
    if not len(idx):
        return []
    if cloud.grid_index is None or cloud.grid_shape is None:
        return [np.arange(len(idx))]
    gi = cloud.grid_index[idx]
    mask = np.zeros(cloud.grid_shape, bool)
    mask[gi[:, 0], gi[:, 1]] = True
    comp, n = ndimage.label(mask, np.ones((3, 3), bool))
    at = comp[gi[:, 0], gi[:, 1]]
    return [np.flatnonzero(at == c) for c in range(1, n + 1) if (at == c).any()]


def leaves_over_heads(
    heads: list[HeadLeaves],
    ndvi_offsets: list[float] | None = None,
    plant_masks: list[np.ndarray | None] | None = None,
    tolerance_mm: float = 2.0,
    min_new_leaf_mm2: float = 300.0,
) -> HeadsPlant:
    """Steps 2-4 of the module docstring on the heads' own segmentations (``heads[k].labels``):
    physical ids (:func:`identify_head_leaves`), each head's measurement of them
    (:func:`processing.traits.leaf_traits_and_areas`; ``ndvi_offsets[k]``, ``plant_masks[k]``
    as :func:`processing.traits.leaf_traits` takes them) and their union (:func:`heads_plant`)."""
    offsets = ndvi_offsets if ndvi_offsets is not None else [0.0] * len(heads)
    masks = plant_masks if plant_masks is not None else [None] * len(heads)
    if not len(heads) == len(offsets) == len(masks):
        raise ValueError("leaves_over_heads: one NDVI offset and plant mask per head")
    identity = identify_head_leaves(heads, tolerance_mm, min_new_leaf_mm2, list(masks))
    measured = [
        leaf_traits_and_footprints(
            h.cloud,
            identity.labels[k],
            ndvi_offset=off,
            plant=m,
            mixed=h.mixed,
            depth_mm=h.depth_mm,
        )
        for k, (h, off, m) in enumerate(zip(heads, offsets, masks))
    ]
    return heads_plant(
        heads, [m[0] for m in measured], [m[1] for m in measured], identity, tolerance_mm
    )
