"""One plant's traits from the views of a multiview capture.

Each view measures the leaves it sees (:func:`processing.traits.leaf_traits_and_areas` on its own
organised depth grid, with the physical leaf ids of
:func:`processing.leaf_identity.identify_leaves`); this module merges those per-view
measurements into one record per physical leaf, and the leaves into the plant's figures (001_...,
Fig. 3A: traits of the fused multiview model, not of each view):

* **area** (:func:`merge_view_leaves` with the views' surfaces, :class:`ViewSurfaces`): the area
  of the union of what the views saw of the leaf, the surface several views saw counted once
  (:mod:`processing.leaf_union`, the two-head station's rule): the views in decreasing order of
  what each measured of the leaf (the base first); the base's measured area plus each later
  view's footprints of the leaf points no earlier view covers, a point of view ``j`` covered by
  view ``i`` when, brought into view ``i``'s frame through the holder frame (view ``j``'s pose
  into it, view ``i``'s out of it), it falls on a leaf pixel of view ``i``'s depth image at the
  same depth (:func:`processing.heads_traits.coverage`). Summing the views would count a patch
  once per view that saw it (two views of one leaf overlap by most of it); the best view's area
  alone (:func:`union_leaf_area`, what this module gave before, and still gives without the
  surfaces) is a lower bound that read the snapshot plants 19 % low;
* **hidden part**: the part of the leaf no view saw is what is estimated: the estimate is
  ``max(union, base view's whole-leaf estimate)`` (:func:`processing.leaf_union.union_estimate`),
  ``visible_fraction = union / estimate`` over all views, ``quality`` from all views
  (:func:`processing.leaf_union.union_quality`);
* **inclination**: of the area-weighted mean of the views' leaf-plane normals, each turned into the
  holder frame (its z is the station's vertical: the holder turns about it), so every view's fit
  counts by the area it measured;
* **centroid**: the mean of the leaf's voxel centres in the holder frame (each patch of the leaf
  once, however many views saw it);
* **spectra and NDVI**: area-weighted means over the views.

The plant: the leaf count, the sum of the merged leaf areas, their area-weighted mean inclination
and NDVI, and the spectral indices (:func:`processing.indices.spectral_indices`) of the
area-weighted mean spectrum.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.geometry import Pose

from .cloud import SpectralCloud
from .heads_traits import HeadLeaves, coverage
from .indices import spectral_indices
from .leaf_identity import LeafIdentity
from .leaf_union import coverage_matrix, union_estimate, union_leaf_areas, union_quality
from .traits import LeafTraits

__all__ = [
    "MergedLeaf",
    "ViewSurfaces",
    "union_leaf_area",
    "merge_view_leaves",
    "plant_summary",
    "view_coverage",
]


@dataclass
class MergedLeaf:
    """A physical leaf and where its measurement came from."""

    traits: LeafTraits
    views: list[int] = field(default_factory=list)  # views that saw it
    area_by_view_cm2: list[float] = field(default_factory=list)
    area_view: int = -1  # the base view: the one that measured most of it
    added_by_view_cm2: list[float] = field(default_factory=list)  # each view's share of the union
    shared_cm2: float = 0.0  # surface a later view saw that an earlier one had counted
    union: bool = False  # the area is the views' union (else the best view's, a lower bound)


@dataclass
class ViewSurfaces:
    """What the union of the views' surfaces needs, per view: its organised cloud (with its
    depth sensor's pose and intrinsics), its pose from the cloud's frame into the holder frame,
    and each point's footprint on its leaf (mm2, :func:`processing.traits.leaf_traits_and_areas`
    with the physical leaf ids)."""

    clouds: list[SpectralCloud]
    poses: list[Pose]
    point_areas_mm2: list[np.ndarray]
    tolerance_mm: float = 2.0  # depth agreement along the covering view's ray (plus its step)
    opening_px: int = 2  # :func:`processing.leaf_union.thin_gaps_covered`

    def __post_init__(self) -> None:
        n = len(self.clouds)
        if not n == len(self.poses) == len(self.point_areas_mm2):
            raise ValueError(
                f"ViewSurfaces: {n} clouds, {len(self.poses)} poses and "
                f"{len(self.point_areas_mm2)} point-area arrays: one of each per view"
            )
        for k, (c, a) in enumerate(zip(self.clouds, self.point_areas_mm2)):
            if np.shape(a) != (len(c),):
                raise ValueError(
                    f"ViewSurfaces: view {k}'s point areas are {np.shape(a)}, its cloud has "
                    f"{len(c)} points"
                )


def union_leaf_area(
    areas_cm2: list[float], mesh_areas_cm2: list[float]
) -> tuple[float, float, int]:
    """(area, mesh area, index of the view used) of one physical leaf from its per-view
    measurements alone: the view that measured most of it, a lower bound of the union that never
    counts a patch twice (:func:`merge_view_leaves` without the views' surfaces; with them the
    area is the union's, module docstring)."""
    if not areas_cm2:
        raise ValueError("a physical leaf with no view measurement")
    k = int(np.argmax(areas_cm2))
    return float(areas_cm2[k]), float(mesh_areas_cm2[k]), k


def view_coverage(
    surfaces: ViewSurfaces, labels: list[np.ndarray]
) -> list[list[np.ndarray | None]]:
    """``cov[j][i]``: which of view ``j``'s leaf points (``labels[j] >= 0``, physical ids) view
    ``i`` covers (:func:`processing.leaf_union.coverage_matrix` with
    :func:`processing.heads_traits.coverage`): each point taken into the holder frame by view
    ``j``'s pose and out of it by view ``i``'s, then projected into view ``i``'s depth image."""
    if len(labels) != len(surfaces.clouds):
        raise ValueError(f"{len(surfaces.clouds)} view clouds but {len(labels)} label arrays")
    views = [
        HeadLeaves(f"view{k}", c, np.asarray(lab), 0.0)
        for k, (c, lab) in enumerate(zip(surfaces.clouds, labels))
    ]
    out_of_holder = [p.inverse() for p in surfaces.poses]

    def covers(j: int, i: int, pts: np.ndarray) -> np.ndarray:
        in_i = out_of_holder[i].apply(surfaces.poses[j].apply(pts))
        return coverage(in_i, views[i], views[i].labels, surfaces.tolerance_mm)

    return coverage_matrix(surfaces.clouds, labels, covers, surfaces.opening_px)


def merge_view_leaves(
    per_view: list[list[LeafTraits]],
    view_rotations: list[np.ndarray],
    identity: LeafIdentity,
    surfaces: ViewSurfaces | None = None,
) -> list[MergedLeaf]:
    """One :class:`MergedLeaf` per physical leaf (ids of ``identity``), from each view's leaf
    traits measured with the physical ids (``per_view[k]``), ``view_rotations[k]`` (3, 3) turning
    view ``k``'s cloud frame into the holder frame. With ``surfaces`` (the views' clouds, poses
    and per-point footprints) a leaf's area is the union of the views' surfaces (see the module
    docstring); without, the best view's (:func:`union_leaf_area`, a lower bound)."""
    if len(per_view) != len(view_rotations):
        raise ValueError(
            f"{len(per_view)} views of leaf traits but {len(view_rotations)} view rotations"
        )
    if surfaces is not None and len(surfaces.clouds) != len(per_view):
        raise ValueError(
            f"{len(per_view)} views of leaf traits but {len(surfaces.clouds)} view surfaces"
        )
    cov = view_coverage(surfaces, identity.labels) if surfaces is not None else None
    out = []
    for leaf in range(identity.count):
        seen = [(k, t) for k, traits in enumerate(per_view) for t in traits if t.leaf_id == leaf]
        if seen:
            m = _merge_leaf(leaf, seen, view_rotations, identity)
            if surfaces is not None and cov is not None:
                _union_of_views(m, seen, surfaces, identity, cov)
            out.append(m)
    return out


def _union_of_views(
    m: MergedLeaf,
    seen: list[tuple[int, LeafTraits]],
    surfaces: ViewSurfaces,
    identity: LeafIdentity,
    cov: list[list[np.ndarray | None]],
) -> None:
    """``m``'s area, bounds, visible fraction and quality from the union of its views' surfaces
    (module docstring): the base is the view that measured most of it."""
    leaf = m.traits.leaf_id
    by_k = dict(seen)
    order = sorted(by_k, key=lambda k: (-by_k[k].area_measured_cm2, k))
    n = len(surfaces.clouds)
    sels = [np.asarray(identity.labels[k]) == leaf for k in range(n)]
    areas = [np.asarray(surfaces.point_areas_mm2[k], float)[sels[k]] for k in range(n)]
    covered = [[None if c is None else c[sels[k]] for c in cov[k]] for k in range(n)]
    _, added, shared, _ = union_leaf_areas(areas, covered, order)
    base = by_k[order[0]]
    union, estimate, high, visible = union_estimate(base, sum(added[k] for k in order[1:]))
    t = m.traits
    t.area_measured_cm2 = union / 100.0
    t.area_cm2 = estimate / 100.0
    t.area_cm2_low = union / 100.0
    t.area_cm2_high = high / 100.0
    t.visible_fraction = visible
    t.quality = union_quality([by_k[k] for k in order], visible)
    t.area_mesh_cm2 = base.area_mesh_cm2
    t.length_mm, t.width_mm = base.length_mm, base.width_mm
    m.area_view = order[0]
    m.added_by_view_cm2 = [
        float(base.area_measured_cm2 if k == order[0] else added[k] / 100.0) for k, _ in seen
    ]
    m.shared_cm2 = shared / 100.0
    m.union = True


def _merge_leaf(
    leaf: int,
    seen: list[tuple[int, LeafTraits]],
    view_rotations: list[np.ndarray],
    identity: LeafIdentity,
) -> MergedLeaf:
    """The physical leaf ``leaf`` from the views that saw it (``seen``: view index, traits)."""
    areas = [t.area_measured_cm2 for _, t in seen]  # what each view measured of the leaf
    _, mesh, best = union_leaf_area(areas, [t.area_mesh_cm2 for _, t in seen])
    top = seen[best][1]  # the view that saw most of it: its whole-leaf estimate and shape
    w = np.asarray(areas, float)
    w = w / w.sum() if w.sum() > 0 else np.full(len(w), 1.0 / len(w))
    n_mean = _mean_holder_normal(seen, view_rotations, w)
    incl = (
        float(np.degrees(np.arccos(np.clip(n_mean[2], 0.0, 1.0))))
        if all(np.isfinite(t.inclination_deg) for _, t in seen)
        else float("nan")
    )
    vox = identity.voxel_leaf == leaf
    centroid = identity.voxel_centres_mm[vox].mean(0) if vox.any() else np.full(3, np.nan)
    spectra = np.asarray([t.mean_spectrum for _, t in seen], float)
    azimuth = (
        float(np.degrees(np.arctan2(n_mean[1], n_mean[0])) % 360.0)
        if np.hypot(n_mean[0], n_mean[1]) > 1e-6
        else float("nan")
    )
    merged = LeafTraits(
        leaf_id=leaf,
        points=int(sum(t.points for _, t in seen)),
        area_cm2=top.area_cm2,
        area_mesh_cm2=mesh,
        inclination_deg=incl,
        normal=n_mean.tolist(),
        centroid_mm=centroid.tolist(),
        ndvi_mean=float(np.sum(w * np.asarray([t.ndvi_mean for _, t in seen], float))),
        mean_spectrum=(spectra * w[:, None]).sum(0).tolist(),
        area_measured_cm2=top.area_measured_cm2,
        area_cm2_low=top.area_cm2_low,
        area_cm2_high=top.area_cm2_high,
        visible_fraction=top.visible_fraction,
        azimuth_deg=azimuth,
        length_mm=top.length_mm,
        width_mm=top.width_mm,
        quality=top.quality,
        clean_points=int(sum(max(t.clean_points, 0) for _, t in seen)),
    )
    return MergedLeaf(merged, [k for k, _ in seen], [float(a) for a in areas], seen[best][0])


def _mean_holder_normal(
    seen: list[tuple[int, LeafTraits]], view_rotations: list[np.ndarray], w: np.ndarray
) -> np.ndarray:
    """Unit ``w``-weighted mean of the views' leaf-plane normals turned into the holder frame,
    each flipped up (z >= 0) first."""
    normals = []
    for k, t in seen:
        n = np.asarray(view_rotations[k], float) @ np.asarray(t.normal, float)
        normals.append(n if n[2] >= 0 else -n)
    n_mean = (np.asarray(normals) * w[:, None]).sum(0)
    return n_mean / max(float(np.linalg.norm(n_mean)), 1e-12)


def plant_summary(leaves: list[LeafTraits], wavelengths_nm: np.ndarray) -> dict[str, float]:
    """The plant's figures from its (physical) leaves: count, total area (cm2), area-weighted
    mean inclination (deg) and NDVI, and the spectral indices of the area-weighted mean spectrum."""
    area = np.asarray([t.area_cm2 for t in leaves], float)
    out: dict[str, float] = {"leaf_count": float(len(leaves)), "plant_area_cm2": float(area.sum())}
    if not leaves or area.sum() <= 0:
        return {**out, "inclination_deg_mean": float("nan"), "ndvi_points_mean": float("nan")}
    w = area / area.sum()
    incl = np.asarray([t.inclination_deg for t in leaves], float)
    ok = np.isfinite(incl)
    out["inclination_deg_mean"] = (
        float(np.sum(w[ok] * incl[ok]) / w[ok].sum()) if ok.any() else float("nan")
    )
    out["ndvi_points_mean"] = float(np.sum(w * np.asarray([t.ndvi_mean for t in leaves], float)))
    spectrum = (np.asarray([t.mean_spectrum for t in leaves], float) * w[:, None]).sum(0)
    out.update(
        {
            k: float(v)
            for k, v in spectral_indices(np.asarray(wavelengths_nm, float), spectrum).items()
        }
    )
    return out
