"""Leaf traits from a segmented spectral cloud: area, inclination, mean spectrum.

000_..., section 3.4 names leaf area and leaf inclination as what the hyperspectral 3-D model
gives (32.2 cm2 and 63.1 deg on its soybean leaf; it does not say how they were computed).
Here:

* **Area** is the area of the leaf's surface, from the organised depth grid triangulated inside
  the leaf mask without jump triangles (:func:`processing.depthgrid.grid_triangles`), not a
  projected footprint. The raw mesh through the pixel centres stops half a pixel short of the
  leaf's outline all round (Pick: a region of ``n`` lattice points encloses ``n - B/2 - 1``
  pixel areas, ``B`` on its border), a 5-8 % loss on a 25 cm2 leaf at 2 mm pixels. So each
  pixel is given the surface area per lattice area of the triangles around it (the mean of
  ``2 * triangle area``), and the leaf area is the sum over its pixels: equal to the mesh area
  in the interior, while the border pixels count in full, as they do in the image (a pixel
  belongs to the leaf when its centre ray hits the leaf, an unbiased measure of the outline).
  ``area_mesh_cm2`` keeps the raw mesh area.
* **Inclination** is the angle between the normal of the leaf's least-squares plane (SVD of the
  area-weighted, centred points) and the vertical (the station's +Z); NaN for a cloud in the
  depth sensor's frame, which has no vertical.
* **Noise**: before both, the leaf's depth is denoised along the rays by a first-order
  normalized convolution inside the leaf mask (:func:`smooth_leaf_depth`, sigma 1 pixel):
  triangulating raw ToF noise measures the noise's wrinkles, not the leaf.
* **Mean spectrum** is the mean of the spectra of the leaf's points without correction flags
  (DN or reflectance, as the cloud; :mod:`processing.leaf_spectra`), and ``ndvi_mean`` the mean
  NDVI over the same points.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from .cloud import SpectralCloud
from .depthgrid import DEFAULT_MAX_STRETCH, grid_triangles, organise, triangle_areas
from .leaf_spectra import clean_points, leaf_spectrum
from .segmentation import depth_frame_points, depth_fx, ndvi


@dataclass
class LeafTraits:
    leaf_id: int
    points: int
    area_cm2: float
    area_mesh_cm2: float
    inclination_deg: float
    normal: list[float]
    centroid_mm: list[float]
    ndvi_mean: float
    mean_spectrum: list[float]
    # -- whole-leaf estimate, occlusion, shape and quality -------------------------------------
    # Placeholders until the occlusion estimate and the leaf-shape fit fill them: the measured
    # area is the area, nothing is completed (no hidden part estimated), shape unknown.
    area_measured_cm2: float = float("nan")
    area_cm2_low: float = float("nan")
    area_cm2_high: float = float("nan")
    visible_fraction: float = float("nan")
    azimuth_deg: float = float("nan")
    length_mm: float = float("nan")
    width_mm: float = float("nan")
    quality: str = "ok"
    # -- spectrum provenance (processing.leaf_spectra) -----------------------------------------
    clean_points: int = -1  # leaf points without correction flags that mean_spectrum averages; -1: unknown

    def __post_init__(self) -> None:
        if math.isnan(self.area_measured_cm2):  # not given: nothing completed yet
            self.area_measured_cm2 = self.area_cm2
            self.area_cm2_low = self.area_cm2

    def to_dict(self) -> dict:
        return asdict(self)


def plane_fit(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares plane: (centroid, unit normal with z >= 0)."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    c = (points * w[:, None]).sum(0) / w.sum()
    d = (points - c) * np.sqrt(w)[:, None]
    n = np.linalg.svd(d, full_matrices=False)[2][-1]
    return c, (n if n[2] >= 0 else -n)


def smooth_leaf_depth(grid: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Denoise a leaf's organised points along their rays by first-order normalized convolution
    (Knutsson & Westin): at each pixel, a Gaussian-weighted (``sigma_px``) least-squares plane
    ``z = a + b dc + c dr`` through the leaf's own pixels only, evaluated at the pixel. Exact for
    a plane, also at the leaf's rim (unlike a plain masked mean, which pulls rim depths inward
    on a tilted leaf), so it removes the ToF noise that would otherwise wrinkle the triangulated
    surface (a single frame's 1.4 mm noise on 2.5 mm pixels inflates the area by tens of %)
    while a gently curved blade is kept to well under a millimetre."""
    if sigma_px <= 0 or not mask.any():
        return grid
    z = np.where(mask, grid[..., 2], 0.0)
    m = mask.astype(float)
    r = int(np.ceil(3 * sigma_px))
    dr, dc = np.mgrid[-r:r + 1, -r:r + 1].astype(float)
    g = np.exp(-(dr**2 + dc**2) / (2 * sigma_px**2))

    def conv(img: np.ndarray, k: np.ndarray) -> np.ndarray:
        return ndimage.correlate(img, k, mode="constant")

    # moments of the window around each pixel, offsets measured from that pixel
    s0, sc, sr = conv(m, g), conv(m, g * dc), conv(m, g * dr)
    scc, srr, scr = conv(m, g * dc * dc), conv(m, g * dr * dr), conv(m, g * dc * dr)
    t0, tc, tr = conv(z, g), conv(z, g * dc), conv(z, g * dr)
    a = np.stack([np.stack([s0, sc, sr], -1), np.stack([sc, scc, scr], -1), np.stack([sr, scr, srr], -1)], -2)
    b = np.stack([t0, tc, tr], -1)
    out = grid.copy()
    sel = mask & (np.abs(np.linalg.det(a)) > 1e-9 * np.maximum(s0, 1e-12) ** 3)
    coef = np.linalg.solve(a[sel], b[sel][..., None])[..., 0]
    scale = coef[:, 0] / grid[sel][:, 2]
    out[sel] = grid[sel] * scale[:, None]  # move each point along its own ray
    return out


def pixel_surface_areas(grid: np.ndarray, mask: np.ndarray, fx: float, max_stretch: float = DEFAULT_MAX_STRETCH,
                        fill_holes_px: int = 4) -> tuple[np.ndarray, float, int]:
    """Surface area (mm2) each masked pixel stands for, the raw mesh area (mm2) and the number
    of hole pixels filled (holes of at most ``fill_holes_px`` pixels: ToF dropouts inside a leaf,
    counted at the leaf's median per-pixel area)."""
    h, w = mask.shape
    tris = grid_triangles(grid, mask, fx, max_stretch)
    flat = grid.reshape(-1, 3)
    areas = triangle_areas(flat, tris) if len(tris) else np.zeros(0)
    total = np.zeros(h * w)
    count = np.zeros(h * w)
    for k in range(3):
        np.add.at(total, tris[:, k], 2.0 * areas)
        np.add.at(count, tris[:, k], 1.0)
    per = np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(h, w)
    median = float(np.nanmedian(per[mask])) if np.any(np.isfinite(per[mask])) else float("nan")
    per = np.where(mask & ~np.isfinite(per), median, per)  # isolated pixels: the leaf's typical area
    filled = 0
    if fill_holes_px > 0:
        holes = ndimage.binary_fill_holes(mask) & ~mask
        lab, n = ndimage.label(holes)
        if n:
            sizes = ndimage.sum_labels(np.ones_like(lab), lab, np.arange(1, n + 1))
            small = np.isin(lab, 1 + np.flatnonzero(sizes <= fill_holes_px))
            filled = int(small.sum())
            per = np.where(small, median, per)
    return np.where(np.isfinite(per), per, 0.0), float(areas.sum()), filled


def leaf_traits(cloud: SpectralCloud, labels: np.ndarray, fx: float | None = None,
                max_stretch: float = DEFAULT_MAX_STRETCH, ndvi_offset: float = 0.0,
                fill_holes_px: int = 4, smooth_sigma_px: float = 1.0) -> list[LeafTraits]:
    """Traits of every leaf (label >= 0) of ``cloud``; the leaf's depth is first denoised by
    :func:`smooth_leaf_depth` (``smooth_sigma_px = 0`` to measure the raw points)."""
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise ValueError("the cloud has no grid_index/grid_shape: leaf area needs the organised depth grid")
    fx = depth_fx(cloud) if fx is None else fx
    depth_pts = depth_frame_points(cloud)
    grid = organise(depth_pts, cloud.grid_index, cloud.grid_shape)
    vi = ndvi(cloud.spectra, cloud.wavelengths_nm, offset=ndvi_offset)
    vertical = cloud.frame == "station"
    clean = clean_points(cloud)
    out: list[LeafTraits] = []
    for leaf in np.unique(labels[labels >= 0]):
        sel = labels == leaf
        gi = cloud.grid_index[sel]
        mask = np.zeros(cloud.grid_shape, bool)
        mask[gi[:, 0], gi[:, 1]] = True
        leaf_grid = smooth_leaf_depth(np.where(mask[..., None], grid, np.nan), mask, smooth_sigma_px)
        per, mesh_mm2, _ = pixel_surface_areas(leaf_grid, mask, fx, max_stretch, fill_holes_px)
        weights = per[gi[:, 0], gi[:, 1]]
        # the plane fit uses the same (denoised) surface, in the cloud's frame
        scale = leaf_grid[gi[:, 0], gi[:, 1], 2] / depth_pts[sel, 2]
        pts = _to_cloud_frame(cloud, depth_pts[sel] * scale[:, None])
        centroid, normal = plane_fit(pts, np.maximum(weights, 1e-9))
        incl = float(np.degrees(np.arccos(np.clip(abs(normal[2]), 0.0, 1.0)))) if vertical else float("nan")
        spec = leaf_spectrum(cloud, sel, clean)
        out.append(LeafTraits(int(leaf), int(sel.sum()), float(per.sum() / 100.0), mesh_mm2 / 100.0, incl,
                              normal.tolist(), centroid.tolist(), float(vi[spec.points].mean()),
                              spec.mean.tolist(), clean_points=spec.clean_points))
    return out


def _to_cloud_frame(cloud: SpectralCloud, depth_points: np.ndarray) -> np.ndarray:
    if cloud.frame == "depth":
        return depth_points
    if cloud.depth_pose_station is None:
        raise ValueError(f"the cloud is in the {cloud.frame!r} frame but has no depth_pose_station")
    return cloud.depth_pose_station.apply(depth_points)
