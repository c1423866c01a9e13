"""Leaf traits from a segmented spectral cloud: area, inclination, mean spectrum.

000_..., section 3.4 names leaf area and leaf inclination as what the hyperspectral 3-D model
gives (32.2 cm2 and 63.1 deg on its soybean leaf; it does not say how they were computed).
Here:

* **Area** (``area_measured_cm2``) is the one-sided area of the leaf's visible surface: each of
  its depth pixels stands for its footprint on a smooth surface fitted to the leaf's own points
  (:mod:`processing.leaf_surface`: plane + low-order height field), ``z^2 A / |n . q|`` (``A``
  the pixel's area on the normalised image plane, ``q`` its ray, ``n`` the fitted surface's
  normal; :func:`fitted_pixel_areas`), summed over the leaf's pixels. A pixel belongs to the
  leaf when its centre ray hits it, so the outline is measured without bias, and the fitted
  normals (not the noisy lattice's, nor triangles cut at jumps) keep steep and cupped leaves
  from reading low. The earlier rule (the lattice's own triangles around each pixel,
  :func:`pixel_surface_areas`) read 2-15 % low on leaves at 40-70 deg and on cupped blades.
  ``area_mesh_cm2`` is the fitted surface's mesh through the points, without the rim.
* **Hidden part** (:mod:`processing.occlusion`): the outline's pixels against a nearer surface
  or a dropout show where the leaf goes on out of sight; an ellipse fitted to the free margin
  completes it. ``area_cm2`` is the estimate of the whole leaf, ``area_cm2_low``/``_high`` its
  bounds, ``visible_fraction = area_measured_cm2 / area_cm2``, ``quality`` a flag ("ok",
  "partly_hidden", "at_image_edge", "small").
* **Azimuth** (``azimuth_deg``) of the leaf's normal's horizontal part, counter-clockwise from
  the station's +X, [0, 360); ``length_mm``/``width_mm`` along the fitted surface over the
  (completed) leaf's extent along its plane's major and minor axes.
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
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import ndimage

from .cloud import SpectralCloud
from .depthgrid import DEFAULT_MAX_STRETCH, grid_triangles, organise, triangle_areas
from .leaf_spectra import clean_points, leaf_spectrum
from .leaf_surface import LeafSurface, LeafSurfaceError, leaf_surface
from .occlusion import BoundaryClasses, Completion, classify_boundary, complete_leaf
from .segmentation import (
    depth_fx,
    depth_frame_points,
    depth_image_points,
    ndvi,
    unfused_leaf_pixels,
)


@dataclass
class LeafTraits:
    leaf_id: int
    points: int
    area_cm2: float  # best estimate of the whole leaf (measured + the completed hidden part)
    area_mesh_cm2: (
        float  # the fitted surface's mesh through the points (no rim), processing.leaf_surface
    )
    inclination_deg: float
    normal: list[float]
    centroid_mm: list[float]
    ndvi_mean: float
    mean_spectrum: list[float]
    area_measured_cm2: float = float("nan")  # the visible part, measured
    area_cm2_low: float = float("nan")
    area_cm2_high: float = float("nan")
    visible_fraction: float = float("nan")  # area_measured_cm2 / area_cm2
    azimuth_deg: float = float(
        "nan"
    )  # of the normal's horizontal part, CCW from station +X, [0, 360)
    length_mm: float = float("nan")  # along the fitted surface, major axis of the (completed) leaf
    width_mm: float = float("nan")  # along the fitted surface, minor axis
    quality: str = "ok"  # "ok", "partly_hidden", "at_image_edge", "small"
    clean_points: int = (
        -1
    )  # leaf points without correction flags that mean_spectrum averages; -1: unknown

    def __post_init__(self) -> None:
        if math.isnan(
            self.area_measured_cm2
        ):  # not given: the area is all measured, nothing completed
            self.area_measured_cm2 = self.area_cm2
            self.area_cm2_low = self.area_cm2

    def to_dict(self) -> dict:
        return asdict(self)


def plane_fit(
    points: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares plane: (centroid, unit normal with z >= 0)."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    c = (points * w[:, None]).sum(0) / w.sum()
    d = (points - c) * np.sqrt(w)[:, None]
    n = np.linalg.svd(d, full_matrices=False)[2][-1]
    return c, (n if n[2] >= 0 else -n)


def smooth_leaf_depth(
    grid: np.ndarray, mask: np.ndarray, sigma_px: float, support: np.ndarray | None = None
) -> np.ndarray:
    """Denoise a leaf's organised points along their rays by first-order normalized convolution
    (Knutsson & Westin): at each pixel, a Gaussian-weighted (``sigma_px``) least-squares plane
    ``z = a + b dc + c dr`` through the leaf's own pixels only, evaluated at the pixel. Exact for
    a plane, also at the leaf's rim (unlike a plain masked mean, which pulls rim depths inward
    on a tilted leaf), so it removes the ToF noise that would otherwise wrinkle the triangulated
    surface (a single frame's 1.4 mm noise on 2.5 mm pixels inflates the area by tens of %)
    while a gently curved blade is kept to well under a millimetre. ``support`` (default
    ``mask``): the pixels the planes are fitted to; the other pixels of ``mask`` get their
    neighbours' plane along their own rays (a mixed return's measured depth is not the leaf's)."""
    if sigma_px <= 0 or not mask.any():
        return grid
    fit = mask if support is None else (support & mask)
    z = np.where(fit, grid[..., 2], 0.0)
    m = fit.astype(float)
    r = int(np.ceil(3 * sigma_px))
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1].astype(float)
    g = np.exp(-(dr**2 + dc**2) / (2 * sigma_px**2))

    def conv(img: np.ndarray, k: np.ndarray) -> np.ndarray:
        return ndimage.correlate(img, k, mode="constant")

    # moments of the window around each pixel, offsets measured from that pixel
    s0, sc, sr = conv(m, g), conv(m, g * dc), conv(m, g * dr)
    scc, srr, scr = conv(m, g * dc * dc), conv(m, g * dr * dr), conv(m, g * dc * dr)
    t0, tc, tr = conv(z, g), conv(z, g * dc), conv(z, g * dr)
    a = np.stack(
        [np.stack([s0, sc, sr], -1), np.stack([sc, scc, scr], -1), np.stack([sr, scr, srr], -1)], -2
    )
    b = np.stack([t0, tc, tr], -1)
    out = grid.copy()
    sel = mask & (np.abs(np.linalg.det(a)) > 1e-9 * np.maximum(s0, 1e-12) ** 3)
    coef = np.linalg.solve(a[sel], b[sel][..., None])[..., 0]
    scale = coef[:, 0] / grid[sel][:, 2]
    out[sel] = grid[sel] * scale[:, None]  # move each point along its own ray
    return out


def pixel_surface_areas(
    grid: np.ndarray,
    mask: np.ndarray,
    fx: float,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    fill_holes_px: int = 4,
) -> tuple[np.ndarray, float, int]:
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
    per = np.where(
        mask & ~np.isfinite(per), median, per
    )  # isolated pixels: the leaf's typical area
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


def normalised_pixel_areas(rays: np.ndarray) -> np.ndarray:
    """Area (H, W) of each pixel on the normalised image plane ``z = 1``, from the lattice's
    unit-z rays (H, W, 3; :meth:`PinholeIntrinsics.pixel_rays`, through the lens distortion):
    ``|dq/dc x dq/dr|`` by central differences. ``1 / (fx fy)`` for a lens without distortion;
    with one, a pixel near the image's corner sees more or less of the plane (the realistic
    ToF's k1 = 0.09 changes it by ~2 % a third of the way out)."""
    dx_c = np.gradient(rays[..., 0], axis=1)
    dy_c = np.gradient(rays[..., 1], axis=1)
    dx_r = np.gradient(rays[..., 0], axis=0)
    dy_r = np.gradient(rays[..., 1], axis=0)
    return np.abs(dx_c * dy_r - dy_c * dx_r)


def fitted_pixel_areas(
    leaf_grid: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    fx: float,
    fy: float,
    max_incidence_deg: float = 85.0,
    pixel_area: np.ndarray | None = None,
) -> np.ndarray:
    """Surface area (mm2) of each masked pixel's footprint on the leaf: a pixel of the pinhole
    lattice spans ``1 / (fx fy)`` of the normalised image plane, and a surface point ``p = z q``
    (``q = (x/z, y/z, 1)``) with unit normal ``n`` takes ``z^2 / (fx fy |n . q|)`` of surface per
    pixel (the Jacobian of the ray map; ``z^2 / (fx fy)`` on a fronto-parallel plane). ``normals``
    (H, W, 3) are the fitted surface's, not the noisy lattice's, so the rule has no bias with
    inclination or curvature; incidences beyond ``max_incidence_deg`` are clipped there (a
    grazing pixel's footprint is unbounded and its depth unreliable). ``pixel_area`` (H, W): each
    pixel's area on the normalised image plane (:func:`normalised_pixel_areas`) in place of
    ``1 / (fx fy)``, for a lens with distortion."""
    z = leaf_grid[..., 2]
    q = leaf_grid / np.where(mask, z, 1.0)[..., None]
    cos = np.abs((normals * q).sum(-1)) / np.linalg.norm(q, axis=-1)
    cos = np.maximum(cos, np.cos(np.radians(max_incidence_deg)))
    unit = 1.0 / (fx * fy) if pixel_area is None else pixel_area
    per = z**2 * unit / (cos * np.linalg.norm(q, axis=-1))
    return np.where(mask & np.isfinite(per), per, 0.0)


@dataclass
class LeafFootprints:
    """Where a cloud's leaf areas come from (:func:`leaf_traits_and_footprints`)."""

    point_mm2: np.ndarray  # (N,) each point's footprint on its leaf (0 off the leaves)
    unfused_mm2: np.ndarray  # (H, W) each counted unfused depth pixel's footprint (0 elsewhere)
    unfused_labels: np.ndarray  # (H, W) the leaf of each counted unfused pixel (-1 none)


@dataclass(frozen=True)
class _LeafContext:
    """What every leaf of one cloud shares: the lattice, its optics and the settings."""

    grid_index: np.ndarray
    grid_shape: tuple[int, int]
    fx: float
    fy: float
    pixel_area: np.ndarray | None
    depth_pts: np.ndarray
    grid: np.ndarray
    vi: np.ndarray
    clean: np.ndarray
    max_stretch: float
    fill_holes_px: int
    smooth_sigma_px: float
    small_points: int
    mixed: np.ndarray | None
    outline_grid: np.ndarray  # ``grid`` with the depth image's points where none was fused
    unfused: np.ndarray | None  # (H, W) leaf of each unfused depth pixel on a leaf (-1: none)


def leaf_traits(
    cloud: SpectralCloud,
    labels: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    ndvi_offset: float = 0.0,
    fill_holes_px: int = 4,
    smooth_sigma_px: float = 1.0,
    small_points: int = 30,
    plant: np.ndarray | None = None,
    mixed: np.ndarray | None = None,
    depth_mm: np.ndarray | None = None,
) -> list[LeafTraits]:
    """Traits of every leaf (label >= 0) of ``cloud`` (:func:`leaf_traits_and_areas` without the
    per-point footprints)."""
    return leaf_traits_and_areas(
        cloud,
        labels,
        fx,
        max_stretch,
        ndvi_offset,
        fill_holes_px,
        smooth_sigma_px,
        small_points,
        plant,
        mixed,
        depth_mm,
    )[0]


def leaf_traits_and_areas(
    cloud: SpectralCloud,
    labels: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    ndvi_offset: float = 0.0,
    fill_holes_px: int = 4,
    smooth_sigma_px: float = 1.0,
    small_points: int = 30,
    plant: np.ndarray | None = None,
    mixed: np.ndarray | None = None,
    depth_mm: np.ndarray | None = None,
    measure_unfused: bool = True,
) -> tuple[list[LeafTraits], np.ndarray]:
    """Traits of every leaf and each point's footprint (mm2) on its leaf
    (:func:`leaf_traits_and_footprints` without the unfused pixels' footprints)."""
    traits, fp = leaf_traits_and_footprints(
        cloud,
        labels,
        fx,
        max_stretch,
        ndvi_offset,
        fill_holes_px,
        smooth_sigma_px,
        small_points,
        plant,
        mixed,
        depth_mm,
        measure_unfused,
    )
    return traits, fp.point_mm2


def leaf_traits_and_footprints(
    cloud: SpectralCloud,
    labels: np.ndarray,
    fx: float | None = None,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    ndvi_offset: float = 0.0,
    fill_holes_px: int = 4,
    smooth_sigma_px: float = 1.0,
    small_points: int = 30,
    plant: np.ndarray | None = None,
    mixed: np.ndarray | None = None,
    depth_mm: np.ndarray | None = None,
    measure_unfused: bool = True,
) -> tuple[list[LeafTraits], LeafFootprints]:
    """Traits of every leaf (label >= 0) of ``cloud`` and the footprints their area sums
    (:class:`LeafFootprints`: each point's on its leaf's fitted surface, (N,) mm2, 0 off the
    leaves, and each counted unfused depth pixel's, (H, W); together what ``area_measured_cm2``
    sums, less the filled holes), for measuring a leaf over several heads (:mod:`processing.heads_traits`); the leaf's depth is first denoised by
    :func:`smooth_leaf_depth` (``smooth_sigma_px = 0`` to measure the raw points). The measured
    area is :func:`fitted_pixel_areas` over the leaf's pixels (small holes filled at the leaf's
    median pixel area); the hidden part and the bounds are :mod:`processing.occlusion`'s.
    ``plant``: the plant mask; a leaf's mean spectrum and NDVI use only its points on it (its
    rim points off the mask carry background spectra). ``mixed`` (per point, bool): the leaf
    points whose depth is a mixed return, not the leaf's
    (:func:`processing.segmentation.claim_mixed_rims`): they are read at the leaf's denoised
    surface along their rays (:func:`smooth_leaf_depth` ``support``), left out of the surface
    fit, and counted at their neighbours' footprint (:func:`neighbour_footprints`).
    ``depth_mm`` (H, W; the grid's shape): the depth image the cloud was fused from (z along the
    depth sensor's axis, mm; NaN or 0: no return). The outline's neighbours that carry no fused
    point (outside the spectral scan or line, hidden from the spectral camera, a removed mixed
    return) are then told nearer or farther by their measured depth
    (:func:`processing.occlusion.classify_boundary`) instead of counting as dropouts, and those
    that continue a leaf's surface (:func:`processing.segmentation.unfused_leaf_pixels`) are
    measured with it: the depth sensor saw the leaf there, only its spectrum is missing.
    ``measure_unfused=False``: the depth image only classifies the outline, the leaf is its
    fused points (whose footprints are the whole measured area: a union over several depth
    images, :mod:`processing.leaf_union`, counts a surface by its points)."""
    if cloud.grid_index is None or cloud.grid_shape is None:
        raise ValueError(
            "the cloud has no grid_index/grid_shape: leaf area needs the organised depth grid"
        )
    fx = depth_fx(cloud) if fx is None else fx
    depth_pts = depth_frame_points(cloud)
    grid = organise(depth_pts, cloud.grid_index, cloud.grid_shape)
    ctx = _LeafContext(
        grid_index=cloud.grid_index,
        grid_shape=cloud.grid_shape,
        fx=fx,
        fy=float(cloud.depth_intrinsics.fy) if cloud.depth_intrinsics is not None else fx,
        pixel_area=_distorted_pixel_area(cloud),
        depth_pts=depth_pts,
        grid=grid,
        vi=ndvi(cloud.spectra, cloud.wavelengths_nm, offset=ndvi_offset),
        clean=clean_points(cloud),
        max_stretch=max_stretch,
        fill_holes_px=fill_holes_px,
        smooth_sigma_px=smooth_sigma_px,
        small_points=small_points,
        mixed=_point_mask(mixed, len(cloud), "mixed"),
        outline_grid=grid if depth_mm is None else _outline_grid(cloud, grid, depth_mm),
        unfused=(
            None
            if depth_mm is None or not measure_unfused
            else unfused_leaf_pixels(cloud, labels, depth_mm, fx)
        ),
    )
    areas = np.zeros(len(cloud))
    unfused_mm2 = np.zeros(cloud.grid_shape)
    unfused_labels = np.full(cloud.grid_shape, -1, np.int64)
    out = []
    for leaf in np.unique(labels[labels >= 0]):
        sel = labels == leaf
        traits, per_point, (rc, per_px) = _one_leaf_traits(cloud, sel, int(leaf), ctx, plant)
        areas[sel] = per_point
        unfused_mm2[rc[:, 0], rc[:, 1]] = per_px
        unfused_labels[rc[:, 0], rc[:, 1]] = int(leaf)
        out.append(traits)
    return out, LeafFootprints(areas, unfused_mm2, unfused_labels)


def _leaf_window(
    ctx: _LeafContext, sel: np.ndarray, leaf: int
) -> tuple[_LeafContext, np.ndarray, np.ndarray]:
    """The context cut to the leaf's bounding box on the lattice and a margin wider than every
    neighbourhood the leaf's measurement looks at (the denoising kernel, the footprint window,
    the outline's 4-neighbours), the leaf's lattice indices in it and the window's origin: the same figures as on
    the whole lattice, without convolving the whole sensor image once per leaf. The box is
    clipped to the image, so the leaf meets the window's border only at the image's."""
    gi = ctx.grid_index[sel]
    h, w = ctx.grid_shape
    margin = int(np.ceil(3 * ctx.smooth_sigma_px)) + 3
    span = gi
    if ctx.unfused is not None:  # the leaf's unfused pixels are measured with it
        extra = np.argwhere(ctx.unfused == leaf)
        span = np.concatenate([gi, extra]) if len(extra) else gi
    r0, c0 = np.maximum(span.min(0) - margin, 0)
    r1, c1 = np.minimum(span.max(0) + margin + 1, (h, w))
    cut = (slice(int(r0), int(r1)), slice(int(c0), int(c1)))
    window = replace(
        ctx,
        grid_shape=(int(r1 - r0), int(c1 - c0)),
        grid=ctx.grid[cut],
        outline_grid=ctx.outline_grid[cut],
        unfused=None if ctx.unfused is None else ctx.unfused[cut],
        pixel_area=None if ctx.pixel_area is None else ctx.pixel_area[cut],
    )
    origin = np.array([r0, c0])
    return window, gi - origin, origin


def _outline_grid(cloud: SpectralCloud, grid: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """The organised points with, where the cloud has none, the depth image's own points
    (:func:`processing.segmentation.depth_image_points`): what the outline's classification
    reads beyond a leaf, and where an unfused leaf pixel is."""
    raw = depth_image_points(cloud, depth_mm)
    return np.where(np.isfinite(grid[..., 2])[..., None], grid, raw)


def _distorted_pixel_area(cloud: SpectralCloud) -> np.ndarray | None:
    """Each pixel's area on the normalised image plane when the depth lens has distortion and
    the cloud's lattice is the sensor's; None for ``1 / (fx fy)``."""
    intr = cloud.depth_intrinsics
    if (
        intr is not None
        and intr.has_distortion
        and cloud.grid_shape is not None
        and (intr.height, intr.width) == tuple(cloud.grid_shape)
    ):
        return normalised_pixel_areas(intr.pixel_rays())
    return None


def _one_leaf_traits(
    cloud: SpectralCloud,
    sel: np.ndarray,
    leaf: int,
    ctx: _LeafContext,
    plant: np.ndarray | None,
) -> tuple[LeafTraits, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Traits of the leaf whose points are ``sel``: denoise, fit, measure, complete, flag; the
    footprint (mm2) of each of its points, in the order of ``sel``'s points; and the lattice
    indices (K, 2) and footprints (K,) of the unfused pixels measured with it."""
    ctx, gi, origin = _leaf_window(ctx, sel, leaf)
    counted_rc = np.zeros((0, 2), np.int64)
    counted_mm2 = np.zeros(0)
    mask = np.zeros(ctx.grid_shape, bool)
    mask[gi[:, 0], gi[:, 1]] = True
    off_pts = ctx.mixed[sel] if ctx.mixed is not None else np.zeros(len(gi), bool)
    if off_pts.all():  # nothing measured on the leaf itself: read every point as measured
        off_pts = np.zeros(len(gi), bool)
    off = np.zeros(ctx.grid_shape, bool)
    off[gi[off_pts, 0], gi[off_pts, 1]] = True
    leaf_grid = smooth_leaf_depth(
        np.where(mask[..., None], ctx.grid, np.nan),
        mask,
        ctx.smooth_sigma_px,
        support=(mask & ~off) if off.any() else None,
    )
    own = leaf_grid[gi[:, 0], gi[:, 1]]
    surface = _fit_surface(own[~off_pts])  # the surface from the points measured on it
    normals = _surface_normals(surface, ctx.grid.shape, gi, own)
    per = fitted_pixel_areas(leaf_grid, mask, normals, ctx.fx, ctx.fy, pixel_area=ctx.pixel_area)
    if off.any():
        per = neighbour_footprints(per, mask & ~off, off)
    if ctx.unfused is not None and surface is not None:  # the leaf the spectral camera missed
        extra = _on_surface(surface, ctx.outline_grid, ctx.unfused == leaf, ctx.fx)
        if extra.any():
            leaf_grid[extra] = ctx.outline_grid[extra]
            per = neighbour_footprints(per, mask & ~off, extra)
            mask = mask | extra
            own = leaf_grid[mask]
            counted_rc = np.argwhere(extra) + origin
            counted_mm2 = per[extra]
    measured = float(per.sum()) + _filled_holes(mask, per, ctx.fill_holes_px)
    centroid, normal = _leaf_plane(
        cloud, ctx.depth_pts[sel], leaf_grid[gi[:, 0], gi[:, 1], 2], per[gi[:, 0], gi[:, 1]]
    )
    incl, azimuth = _orientation(normal, cloud.frame == "station")
    classes = classify_boundary(ctx.outline_grid, mask, ctx.fx)
    if surface is not None:
        done, length, width, mesh_mm2 = _completed_extent(
            surface, own, leaf_grid, classes, measured, float(np.median(own[:, 2])) / ctx.fx
        )
    else:
        done = complete_leaf_none(measured)
        length = width = float("nan")
        mesh_mm2 = pixel_surface_areas(leaf_grid, mask, ctx.fx, ctx.max_stretch, 0)[1]
    visible = measured / done.estimate_mm2 if done.estimate_mm2 > 0 else float("nan")
    quality = _quality(int(sel.sum()) < ctx.small_points, classes, visible, done)
    # the leaf's spectrum: its points on the plant mask (not the rim rejoined by depth) without
    # correction flags (processing.leaf_spectra), as every picture and table shows it
    spec = leaf_spectrum(
        cloud, sel & plant if plant is not None and (sel & plant).any() else sel, ctx.clean
    )
    traits = LeafTraits(
        leaf,
        int(sel.sum()),
        done.estimate_mm2 / 100.0,
        mesh_mm2 / 100.0,
        incl,
        normal.tolist(),
        centroid.tolist(),
        float(ctx.vi[spec.points].mean()),
        spec.mean.tolist(),
        clean_points=spec.clean_points,
        area_measured_cm2=measured / 100.0,
        area_cm2_low=done.low_mm2 / 100.0,
        area_cm2_high=done.high_mm2 / 100.0,
        visible_fraction=float(visible),
        azimuth_deg=azimuth,
        length_mm=float(length),
        width_mm=float(width),
        quality=quality,
    )
    return traits, per[gi[:, 0], gi[:, 1]], (counted_rc, counted_mm2)


def neighbour_footprints(
    per: np.ndarray, core: np.ndarray, off: np.ndarray, window: int = 5
) -> np.ndarray:
    """Each ``off`` pixel (a mixed return) counted at the mean footprint of the ``core`` pixels
    of its ``window`` x ``window`` neighbourhood, at most the leaf's median footprint: its own
    depth is not the leaf's, and the fitted surface's normal past the margin's measured points
    is an extrapolation, so its own footprint there is not measured."""
    k = np.ones((window, window))
    total = ndimage.correlate(np.where(core, per, 0.0), k, mode="constant")
    count = ndimage.correlate(core.astype(float), k, mode="constant")
    median = float(np.median(per[core])) if core.any() else 0.0
    fill = np.where(count > 0, total / np.maximum(count, 1.0), median)
    return np.where(off, np.minimum(fill, median), per)


def _point_mask(values: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    """A per-point boolean mask checked against the cloud's length, or None."""
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.shape != (n,) or arr.dtype != bool:
        raise ValueError(
            f"{name} must be a boolean mask of the cloud's {n} points; got {arr.dtype} {arr.shape}"
        )
    return arr


def _leaf_plane(
    cloud: SpectralCloud, depth_pts: np.ndarray, smoothed_z: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The leaf's area-weighted plane (:func:`plane_fit`) through the same denoised surface as
    the area (its points moved along their rays to ``smoothed_z``), in the cloud's frame."""
    scale = smoothed_z / depth_pts[:, 2]
    pts = _to_cloud_frame(cloud, depth_pts * scale[:, None])
    return plane_fit(pts, np.maximum(weights, 1e-9))


def _completed_extent(
    surface: LeafSurface,
    own: np.ndarray,
    leaf_grid: np.ndarray,
    classes: BoundaryClasses,
    measured: float,
    spacing: float,
) -> tuple[Completion, float, float, float]:
    """The completed leaf (:func:`processing.occlusion.complete_leaf`), its length and width
    along the fitted surface (plus one pixel spacing) and the surface's mesh area (mm2)."""
    free = leaf_grid[classes.free]
    hidden_by = leaf_grid[classes.occluded | classes.image_edge]
    done = complete_leaf(surface, own, free, hidden_by, measured, classes.occluded_share, spacing)
    s_lo, s_hi, t_lo, t_hi = done.extent_st_mm
    length = surface.arc_length(0, s_lo, s_hi) + spacing
    width = surface.arc_length(1, t_lo, t_hi) + spacing
    return done, length, width, surface.mesh_area_mm2


def _on_surface(
    surface: LeafSurface, points: np.ndarray, candidates: np.ndarray, fx: float
) -> np.ndarray:
    """The ``candidates`` (H, W bool) whose point (``points`` H, W, 3) lies on the leaf's fitted
    surface: within 3 x its robust residual or three pixel footprints (``z / fx``; the raw
    depth of one pixel, not denoised, spread to 2-7 footprints about the surface on held-out
    generated plants, background pixels reached through a smooth join 5-28), whichever is larger,
    of its height field. A leaf grown into unfused pixels
    (:func:`processing.segmentation.unfused_leaf_pixels`) through a smooth join onto another
    surface (the soil, the stem) keeps only its own. Each kept pixel is counted at its
    neighbours' footprint (:func:`neighbour_footprints`): its own depth is one noisy return and
    the surface's normal there an extrapolation."""
    out = candidates.copy()
    if not out.any():
        return out
    p = points[out]
    st = surface.plane_coords(p)
    off = np.abs(st[:, 2] - surface.height(st[:, :2]))
    tol = np.maximum(3.0 * surface.residual_mm, 3.0 * p[:, 2] / fx)
    out[out] = np.isfinite(off) & (off <= tol)
    return out


def _fit_surface(own: np.ndarray) -> LeafSurface | None:
    """The leaf's fitted surface (:mod:`processing.leaf_surface`), None for too few points."""
    try:
        return leaf_surface(own)
    except LeafSurfaceError:
        return None


def _surface_normals(
    surface: LeafSurface | None, shape: tuple[int, ...], gi: np.ndarray, own: np.ndarray
) -> np.ndarray:
    """The fitted surface's normals at the leaf's pixels (H, W, 3); +Z where none was fitted."""
    normals = np.zeros(shape)
    if surface is not None:
        normals[gi[:, 0], gi[:, 1]] = surface.normals_at(own)
    else:
        normals[..., 2] = 1.0
    return normals


def _orientation(normal: np.ndarray, vertical: bool) -> tuple[float, float]:
    """Inclination from the vertical and azimuth (CCW from +X, [0, 360)) of a plane's normal,
    degrees; NaN without a vertical (depth frame) or, for the azimuth, a level leaf."""
    incl = (
        float(np.degrees(np.arccos(np.clip(abs(normal[2]), 0.0, 1.0))))
        if vertical
        else float("nan")
    )
    azimuth = (
        float(np.degrees(np.arctan2(normal[1], normal[0])) % 360.0)
        if vertical and np.hypot(normal[0], normal[1]) > 1e-6
        else float("nan")
    )
    return incl, azimuth


def _quality(small: bool, classes: BoundaryClasses, visible: float, done: Completion) -> str:
    """The leaf's flag: "small", "at_image_edge", "partly_hidden" or "ok", first that holds."""
    if small:
        return "small"
    if classes.image_edge.any():
        return "at_image_edge"
    if visible < 0.95 or (not done.completed and classes.occluded_share > 0.25):
        return "partly_hidden"
    return "ok"


def complete_leaf_none(measured_mm2: float) -> Completion:
    """No surface could be fitted (too few points): the measured area, bounds unknown above."""
    return Completion(
        measured_mm2, measured_mm2, measured_mm2, float("nan"), False, (0.0, 0.0, 0.0, 0.0)
    )


def _filled_holes(mask: np.ndarray, per: np.ndarray, fill_holes_px: int) -> float:
    """Area of the leaf's holes of at most ``fill_holes_px`` pixels (ToF dropouts inside a leaf),
    at the leaf's median pixel area."""
    if fill_holes_px <= 0 or not mask.any():
        return 0.0
    holes = ndimage.binary_fill_holes(mask) & ~mask
    lab, n = ndimage.label(holes)
    if not n:
        return 0.0
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, np.arange(1, n + 1))
    small = int(sizes[sizes <= fill_holes_px].sum())
    return small * float(np.median(per[mask]))


def _to_cloud_frame(cloud: SpectralCloud, depth_points: np.ndarray) -> np.ndarray:
    if cloud.frame == "depth":
        return depth_points
    if cloud.depth_pose_station is None:
        raise ValueError(f"the cloud is in the {cloud.frame!r} frame but has no depth_pose_station")
    return cloud.depth_pose_station.apply(depth_points)
