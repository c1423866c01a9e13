"""One plant's traits from the views of a multiview capture.

Each view measures the leaves it sees (:func:`processing.traits.leaf_traits` on its own organised
depth grid, with the physical leaf ids of :func:`processing.leaf_identity.identify_leaves`); this
module merges those per-view measurements into one record per physical leaf, and the leaves into
the plant's figures (001_..., Fig. 3A: traits of the fused multiview model, not of each view):

* **area**: :func:`union_leaf_area` - the area of what the views saw of the leaf together. Here the
  best view's area (the view that saw most of it): a lower bound of the union that never counts a
  patch twice, which summing views would (two views of one leaf overlap by most of it);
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

from .indices import spectral_indices
from .leaf_identity import LeafIdentity
from .traits import LeafTraits

__all__ = ["MergedLeaf", "union_leaf_area", "merge_view_leaves", "plant_summary"]


@dataclass
class MergedLeaf:
    """A physical leaf and where its measurement came from."""

    traits: LeafTraits
    views: list[int] = field(default_factory=list)  # views that saw it
    area_by_view_cm2: list[float] = field(default_factory=list)
    area_view: int = -1  # the view whose measurement gave the area


def union_leaf_area(
    areas_cm2: list[float], mesh_areas_cm2: list[float]
) -> tuple[float, float, int]:
    """(area, mesh area, index of the view used) of one physical leaf from its per-view
    measurements: the view that measured most of it (see the module docstring). The one place
    to put a surface fitted to the union of the views' points."""
    if not areas_cm2:
        raise ValueError("a physical leaf with no view measurement")
    k = int(np.argmax(areas_cm2))
    return float(areas_cm2[k]), float(mesh_areas_cm2[k]), k


def merge_view_leaves(
    per_view: list[list[LeafTraits]], view_rotations: list[np.ndarray], identity: LeafIdentity
) -> list[MergedLeaf]:
    """One :class:`MergedLeaf` per physical leaf (ids of ``identity``), from each view's leaf
    traits measured with the physical ids (``per_view[k]``), ``view_rotations[k]`` (3, 3) turning
    view ``k``'s cloud frame into the holder frame."""
    if len(per_view) != len(view_rotations):
        raise ValueError(
            f"{len(per_view)} views of leaf traits but {len(view_rotations)} view rotations"
        )
    out = []
    for leaf in range(identity.count):
        seen = [(k, t) for k, traits in enumerate(per_view) for t in traits if t.leaf_id == leaf]
        if seen:
            out.append(_merge_leaf(leaf, seen, view_rotations, identity))
    return out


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
