"""Several pushbroom heads' hyperspectral clouds merged into one model in the station frame.

Each head's cloud is fused as a one-head cloud (:func:`processing.fusion.fuse_pushbroom`, 000_...,
section 2.3) with that head's calibration; the calibrations put every head in the one station frame
(:mod:`calibration.gauge_heads`), so the merge is a union (000_..., section 3.4: a top and a side
camera "helps to overcome overlapping"). Where two heads saw the same surface, one spectrum is kept,
the better view's:

* a *shared* pair is a point of one head and its nearest point of another head closer than
  ``pair_radius_mm``, whose normals (each facing its own head's depth sensor) agree within
  ``max_normal_angle_deg`` (so the two faces of a thin leaf are not one surface) and whose
  distance along the normal is below ``surface_tolerance_mm``;
* a view's quality is ``cos(incidence) * reference_mm / distance``: the cosine between the
  surface normal and the direction to the spectral camera (a grazing view mixes the footprint
  over a long stretch of surface and sees the specular lobe), times the inverse distance (the
  footprint grows with it); a point whose spectrum is not finite everywhere (flagged) has
  quality -1;
* of a shared pair the worse point is dropped: its surface keeps the better head's spectrum.

The merged cloud says which head each point's spectrum comes from (``attributes["head"]``, the
head's index), whether its surface was seen by another head too (``attributes["shared"]``) and
whether its spectrum is flat-white reflectance without the light-field correction
(``attributes["flat_white"]``). The heads' clouds must be one quantity (all reflectance or all DN).
The head-to-head disagreement on shared surface is the distance along the normal between the
paired points (median, per pair of heads): what the merged model's surfaces would be doubled by.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .cloud import SpectralCloud

EY = np.array([0.0, 1.0, 0.0])

__all__ = ["HeadsMergeOptions", "MergedHeads", "merge_heads", "view_quality"]


@dataclass(frozen=True)
class HeadsMergeOptions:
    pair_radius_mm: float = 4.0  # about two depth-lattice steps at 0.7 m
    surface_tolerance_mm: float = 3.0  # a few ToF noise sigmas
    max_normal_angle_deg: float = 60.0
    reference_mm: float = 700.0  # the distance a quality of cos(incidence) refers to


@dataclass
class MergedHeads:
    """The merged cloud and what the merge did (figures for the products' metrics)."""

    cloud: SpectralCloud
    heads: list[str]
    points_per_head: dict[str, int]
    spectrum_from: dict[str, int]  # merged points by the head their spectrum comes from
    shared_points: int  # merged points whose surface another head saw too
    dropped_points: int  # points replaced by a better view of the same surface
    disagreement_mm: dict[str, dict[str, float]] = field(default_factory=dict)


def view_quality(
    normals: np.ndarray, view_origin_mm: np.ndarray, spectra: np.ndarray, reference_mm: float
) -> np.ndarray:
    """Per point: ``|cos(incidence)| * reference / distance`` to the spectral camera (centre
    ``view_origin_mm`` relative to the point); -1 where the spectrum is not finite."""
    v = np.asarray(view_origin_mm, float)
    if v.ndim == 1:
        v = np.broadcast_to(v, normals.shape)
    dist = np.linalg.norm(v, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", normals, v)) / np.maximum(dist, 1e-9)
    q = cos * reference_mm / np.maximum(dist, 1e-9)
    ok = np.isfinite(spectra).all(axis=1) & np.isfinite(q)
    return np.where(ok, q, -1.0)


def _to_reference(cloud: SpectralCloud, stage_mm: float, reference_stage_mm: float) -> np.ndarray:
    """The cloud's points (station frame with the stage at ``stage_mm``) where they are with the
    stage at ``reference_stage_mm``: a platform point q is at q - p Y."""
    return np.asarray(cloud.points_mm, float) + (stage_mm - reference_stage_mm) * EY


def merge_heads(
    clouds: list[SpectralCloud],
    names: list[str],
    normals: list[np.ndarray],
    depth_stage_positions_mm: list[float],
    options: HeadsMergeOptions = HeadsMergeOptions(),
) -> MergedHeads:
    """Merge the heads' clouds (the first head's stage position is the merged frame's); see the
    module docstring. ``normals``: each cloud's unit normals facing its depth sensor."""
    if not (len(clouds) == len(names) == len(normals) == len(depth_stage_positions_mm)):
        raise ValueError("merge_heads: one cloud, name, normals and stage position per head")
    if not clouds:
        raise ValueError("merge_heads: no head clouds")
    bands = {c.spectra.shape[1] for c in clouds}
    if len(bands) > 1:
        raise ValueError(f"merge_heads: the heads' clouds have different band counts {bands}")
    quantities = {n: c.quantity for n, c in zip(names, clouds)}
    if len(set(quantities.values())) > 1:
        raise ValueError(f"merge_heads: the heads' spectra are not one quantity {quantities}")
    ref = depth_stage_positions_mm[0]
    pts = [_to_reference(c, p, ref) for c, p in zip(clouds, depth_stage_positions_mm)]
    qual = [
        view_quality(
            n,
            c.view_origin_mm if c.view_origin_mm is not None else np.zeros(3),
            c.spectra,
            options.reference_mm,
        )
        for c, n in zip(clouds, normals)
    ]
    keep = [np.ones(len(c), bool) for c in clouds]
    shared = [np.zeros(len(c), bool) for c in clouds]
    disagreement: dict[str, dict[str, float]] = {}
    cos_max = np.cos(np.radians(options.max_normal_angle_deg))
    trees = [cKDTree(p) if len(p) else None for p in pts]
    for a in range(len(clouds)):
        for b in range(a + 1, len(clouds)):
            tb = trees[b]
            if tb is None or not len(pts[a]):
                disagreement[f"{names[a]}/{names[b]}"] = {"n": 0.0, "median_mm": float("nan")}
                continue
            d, j = tb.query(pts[a], distance_upper_bound=options.pair_radius_mm)
            i = np.flatnonzero(np.isfinite(d))
            j = j[i]
            agree = np.einsum("ij,ij->i", normals[a][i], normals[b][j]) > cos_max
            i, j = i[agree], j[agree]
            along = np.abs(np.einsum("ij,ij->i", pts[b][j] - pts[a][i], normals[a][i]))
            on = along < options.surface_tolerance_mm
            disagreement[f"{names[a]}/{names[b]}"] = {
                "n": float(on.sum()),
                "median_mm": float(np.median(along[on])) if on.any() else float("nan"),
                "p90_mm": float(np.percentile(along[on], 90)) if on.any() else float("nan"),
            }
            i, j = i[on], j[on]
            shared[a][i] = True
            shared[b][j] = True
            a_better = qual[a][i] >= qual[b][j]
            keep[b][j[a_better]] = False
            keep[a][i[~a_better]] = False
    merged = _concatenate(clouds, pts, normals, keep, shared)
    return MergedHeads(
        merged,
        list(names),
        {n: len(c) for n, c in zip(names, clouds)},
        {n: int(k.sum()) for n, k in zip(names, keep)},
        int(sum((s & k).sum() for s, k in zip(shared, keep))),
        int(sum((~k).sum() for k in keep)),
        disagreement,
    )


def _concatenate(
    clouds: list[SpectralCloud],
    pts: list[np.ndarray],
    normals: list[np.ndarray],
    keep: list[np.ndarray],
    shared: list[np.ndarray],
) -> SpectralCloud:
    """One station-frame cloud of the kept points with per-point ``head`` and ``shared``."""

    def cat(arrays: list[np.ndarray | None], width: int) -> np.ndarray | None:
        if any(a is None for a in arrays):
            return None
        out = []
        for a, k, c in zip(arrays, keep, clouds):
            a = np.asarray(a)
            if a.ndim == 1 and width > 1:  # one vector for the whole cloud
                a = np.broadcast_to(a, (len(c), width))
            out.append(a[k])
        return np.concatenate(out)

    first = clouds[0]
    head = np.concatenate([np.full(int(k.sum()), h, np.int32) for h, k in enumerate(keep)])
    flat = [np.asarray(c.attributes.get("flat_white", np.zeros(len(c))), np.uint8) for c in clouds]
    attributes = {
        "head": head,
        "shared": np.concatenate([s[k] for s, k in zip(shared, keep)]),
        # 1: the point's spectrum is flat-white reflectance, no light-field correction
        "flat_white": np.concatenate([f[k] for f, k in zip(flat, keep)]),
    }
    return SpectralCloud(
        points_mm=np.concatenate([p[k] for p, k in zip(pts, keep)]),
        spectra=np.concatenate([np.asarray(c.spectra)[k] for c, k in zip(clouds, keep)]),
        wavelengths_nm=first.wavelengths_nm,
        view_origin_mm=cat([c.view_origin_mm for c in clouds], 3),
        normals=np.concatenate([n[k] for n, k in zip(normals, keep)]),
        quantity=first.quantity,
        attributes=attributes,
        meta={"merged_heads": len(clouds)},
        frame="station",
        dark_subtracted_dn=first.dark_subtracted_dn,
        dark_frame_subtracted=all(c.dark_frame_subtracted for c in clouds),
        flat_fielded=all(c.flat_fielded for c in clouds),
        integration_ms=first.integration_ms,
        imaging_shift_mm=cat([c.imaging_shift_mm for c in clouds], 3),
    )
