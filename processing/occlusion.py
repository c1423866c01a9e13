"""How much of a leaf was hidden, and the whole leaf's area, from one organised depth view.

**The leaf's boundary against occluders.** Each pixel on a leaf's outline (a leaf pixel with a
4-neighbour off the leaf) is classified by what lies beyond it: a *free margin* when every such
neighbour is a farther surface (the soil, a lower leaf) or a surface at the leaf's own depth
that is not on the plant; *occluded* when one of them is a nearer surface (beyond a tolerance of
half a pixel footprint): the leaf may go on under it; *at the image edge* when it is on the image
border. A depth dropout beyond the outline (no return, a removed mixed pixel, a point outside
the spectral scan) is looked through along the same row or column, up to ``gap_px`` pixels: the
ToF's mixed returns, removed by the fusion (:func:`processing.depthgrid.flying_pixels`), leave a
gap of one to three pixels around *every* leaf, whatever lies behind it. The first surface
beyond the gap decides as above (a nearer one hides the leaf, a farther one or the leaf itself
does not); a gap wider than ``gap_px`` (nothing measured there) counts as occluded, since the
leaf may go on in it, unless another of the pixel's directions sees past the outline (a row
crosses a narrow gap along a shallow edge over many pixels). Counting every dropout as an occluder (the earlier rule) made fully
visible leaves 40-60 % "occluded" on the realistic ToF and had their outline "completed" by up
to +137 % (``benchmarks/bench_plant_area.py``).

**The hidden part.** A leaf blade's outline is modelled, in the leaf's own plane (the fitted
:class:`processing.leaf_surface.LeafSurface`), as an ellipse: symmetric about its midrib,
widest in the middle; no generator's outline is assumed beyond that. The ellipse is fitted to
the free-margin pixels only (Fitzgibbon's direct least-squares ellipse, OpenCV
``fitEllipseDirect``), so the occluded stretches do not pull it in; the hidden area is the part
of the ellipse the visible leaf does not cover and that lies behind an occluded stretch of the
outline (its nearest outline pixel is an occluded one, not a free margin: the leaf would have been
seen beyond a free margin), carried onto the surface by the visible part's surface-per-plane
ratio. (Taking every connected part of the ellipse outside the leaf that touched an occluded
pixel let one occluded corner add the whole misfit of an ellipse along a long free margin; that
larger area is kept as a floor of the upper bound.) The fit is trusted only when the free margin is at least five pixels,
the ellipse covers the visible leaf (>= 90 % of it within one spacing) and it does not claim a
leaf more than ``max_completion`` times the visible one; otherwise nothing is completed and the
bounds say how little is known (upper bound: the visible area scaled up by the whole outline
over its free part). The bounds of a completion are the 5th and 95th percentiles over fits to
the free margin with one to three of its eight arcs left out, widened to at least the hidden
stretch of the outline times the free margin's own radial misfit to the ellipse (1.96 RMS), and
the upper one to at least the model-free bound above.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .leaf_surface import LeafSurface


@dataclass
class BoundaryClasses:
    boundary: np.ndarray  # (H, W) bool: the leaf's outline pixels
    occluded: np.ndarray  # (H, W) bool: outline pixels against a nearer surface or a dropout
    image_edge: np.ndarray  # (H, W) bool: outline pixels on the image border

    @property
    def free(self) -> np.ndarray:
        return self.boundary & ~self.occluded & ~self.image_edge

    @property
    def occluded_share(self) -> float:
        n = int(self.boundary.sum())
        return float((self.occluded | self.image_edge).sum() / n) if n else 0.0


def classify_boundary(
    grid: np.ndarray,
    leaf: np.ndarray,
    fx: float,
    tolerance_px: float = 0.5,
    gap_px: int = 4,
) -> BoundaryClasses:
    """Outline pixels of ``leaf`` (H, W bool) on the organised depth grid (H, W, 3; depth frame,
    NaN where no depth), classified as in the module docstring. ``tolerance_px``: how much
    nearer (in pixel footprints at the leaf's depth) a neighbour must be to hide the leaf;
    ``gap_px``: how wide a dropout beyond the outline is looked through (0: every dropout
    hides the leaf)."""
    if gap_px < 0:
        raise ValueError(f"gap_px must be >= 0; got {gap_px}")
    h, w = leaf.shape
    z = grid[..., 2]
    valid = np.isfinite(z)
    boundary = np.zeros_like(leaf)
    occluded = np.zeros_like(leaf)
    edge = np.zeros_like(leaf)
    edge[0, :], edge[-1, :], edge[:, 0], edge[:, -1] = True, True, True, True
    edge &= leaf
    reach = gap_px + 1
    zp = np.pad(np.where(valid, z, np.nan), reach, constant_values=np.nan)
    inside = np.pad(np.ones_like(leaf), reach, constant_values=False)
    lp = np.pad(leaf, reach, constant_values=False)
    tol = tolerance_px * np.where(valid, z, 0.0) / fx

    def shifted(img: np.ndarray, dr: int, dc: int, k: int) -> np.ndarray:
        return img[reach + k * dr : reach + k * dr + h, reach + k * dc : reach + k * dc + w]

    blind = np.zeros_like(leaf)  # a dropout beyond the outline with nothing within the gap
    seen_free = np.zeros_like(leaf)  # a direction that saw a farther surface (or the leaf)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        off = leaf & ~shifted(lp, dr, dc, 1)
        boundary |= off
        # the first measured pixel (or the leaf again) along the direction, within the gap
        seen_z = np.full((h, w), np.nan)
        seen_leaf = np.zeros((h, w), bool)
        pending = off & shifted(inside, dr, dc, 1)
        for k in range(1, reach + 1):
            nz = shifted(zp, dr, dc, k)
            nl = shifted(lp, dr, dc, k) & (k > 1)
            hit = pending & (np.isfinite(nz) | nl)
            seen_z = np.where(hit, nz, seen_z)
            seen_leaf |= hit & nl
            pending &= ~hit
            if k < reach:
                pending &= shifted(inside, dr, dc, k + 1)
        with np.errstate(invalid="ignore"):
            nearer = ~seen_leaf & (seen_z < z - tol)
        unseen = off & shifted(inside, dr, dc, 1) & ~np.isfinite(seen_z) & ~seen_leaf
        occluded |= off & nearer
        blind |= unseen
        seen_free |= off & ~nearer & ~unseen
    # a gap seen through in no direction hides the leaf only where no other direction saw past
    # the outline: along a shallow edge a row crosses a 2-px gap over many pixels
    occluded |= blind & ~seen_free
    return BoundaryClasses(boundary, occluded & ~edge, edge & boundary)


@dataclass
class Completion:
    measured_mm2: float
    estimate_mm2: float
    low_mm2: float
    high_mm2: float
    completed: bool  # whether the outline model was fitted and used
    extent_st_mm: tuple[
        float, float, float, float
    ]  # s_lo, s_hi, t_lo, t_hi of the (completed) leaf in its plane


def _raster(st: np.ndarray, spacing: float, margin: float) -> tuple[np.ndarray, float, np.ndarray]:
    cell = spacing / 4.0
    lo = st.min(0) - margin
    hi = st.max(0) + margin
    shape = np.ceil((hi - lo) / cell).astype(int) + 1
    img = np.zeros((int(shape[1]), int(shape[0])), np.uint8)  # rows: t, cols: s
    ij = np.round((st - lo) / cell).astype(int)
    img[ij[:, 1], ij[:, 0]] = 1
    return img, cell, lo


def _visible_region(st: np.ndarray, spacing: float) -> tuple[np.ndarray, float, np.ndarray]:
    img, cell, lo = _raster(st, spacing, 6 * spacing + 1.0)
    r = int(np.ceil(0.75 * spacing / cell))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    img = cv2.dilate(img, disk)
    img = ndimage.binary_fill_holes(img).astype(np.uint8)
    e = int(round(0.25 * spacing / cell))
    if e:
        img = cv2.erode(img, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * e + 1, 2 * e + 1)))
    return img, cell, lo


def complete_leaf(
    surface: LeafSurface,
    leaf_points_mm: np.ndarray,
    free_points_mm: np.ndarray,
    occluded_points_mm: np.ndarray,
    measured_mm2: float,
    occluded_share: float,
    spacing_mm: float,
    max_completion: float = 4.0,
    bootstrap: int = 24,
    seed: int = 0,
) -> Completion:
    """The whole leaf's area from its visible points (N, 3) and its free-margin points (the
    same frame as ``surface``), as the module docstring says. ``measured_mm2``: the visible
    area; ``occluded_share``: the share of the outline against occluders or the image edge."""
    st = surface.plane_coords(leaf_points_mm)[:, :2]
    vis_img, cell, lo = _visible_region(st, spacing_mm)
    vis_plane = float(vis_img.sum()) * cell**2
    ratio = measured_mm2 / vis_plane if vis_plane > 0 else 1.0
    s_idx = np.flatnonzero(vis_img.any(0))
    t_idx = np.flatnonzero(vis_img.any(1))
    extent = (
        (
            float(lo[0] + s_idx[0] * cell),
            float(lo[0] + s_idx[-1] * cell),
            float(lo[1] + t_idx[0] * cell),
            float(lo[1] + t_idx[-1] * cell),
        )
        if len(s_idx)
        else (0.0, 0.0, 0.0, 0.0)
    )
    if occluded_share <= 0.0:
        return Completion(measured_mm2, measured_mm2, measured_mm2, measured_mm2, False, extent)
    free = surface.plane_coords(free_points_mm)[:, :2] if len(free_points_mm) else np.zeros((0, 2))
    hid = (
        surface.plane_coords(occluded_points_mm)[:, :2]
        if len(occluded_points_mm)
        else np.zeros((0, 2))
    )
    fallback_high = measured_mm2 / max(1.0 - occluded_share, 1.0 / max_completion)
    fallback = Completion(measured_mm2, measured_mm2, measured_mm2, fallback_high, False, extent)
    if len(free) < 5:
        return fallback

    def hidden(points: np.ndarray) -> tuple[float, np.ndarray, float] | None:
        try:
            (cx, cy), (a, b), ang = cv2.fitEllipseDirect(points.astype(np.float32))
        except cv2.error:
            return None
        if not (np.isfinite([cx, cy, a, b, ang]).all() and a > 0 and b > 0):
            return None
        if np.pi * a * b / 4.0 > max_completion * vis_plane:
            return None
        # the ellipse's outline passes through the free margin's pixel centres, half a spacing in
        # from the leaf's edge (the visible region's convention, module docstring of leaf_surface)
        a2, b2 = a + spacing_mm, b + spacing_mm
        ell = np.zeros_like(vis_img)
        centre = ((cx - lo[0]) / cell, (cy - lo[1]) / cell)
        axes_px = (0.5 * a2 / cell, 0.5 * b2 / cell)
        if max(axes_px) > 4 * max(vis_img.shape):
            return None
        # the raster may be too small for the ellipse: grow it first
        pad = int(np.ceil(max(axes_px))) + 2
        big = np.zeros((vis_img.shape[0] + 2 * pad, vis_img.shape[1] + 2 * pad), np.uint8)
        big[pad:-pad, pad:-pad] = vis_img
        ell = np.zeros_like(big)
        cv2.ellipse(
            ell, ((centre[0] + pad, centre[1] + pad), (2 * axes_px[0], 2 * axes_px[1]), ang), 1, -1
        )
        near = cv2.dilate(ell, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9)))
        if (big & near).sum() < 0.9 * big.sum():
            return None  # the ellipse does not cover the visible leaf: not its outline
        # only what lies behind the occluded stretches of the outline is hidden: a part of the
        # ellipse whose nearest outline pixel is a free margin would have been seen there (the
        # ellipse passing a free margin is the model's misfit, not leaf)
        extra = (ell > 0) & (big == 0)
        reach = 0.0  # every part of the ellipse beyond the leaf that reaches behind an occluder
        if extra.any() and len(hid):
            rows, cols = np.nonzero(extra)
            st_cells = lo + (np.stack([cols, rows], 1) - pad) * cell
            outline = np.concatenate([free, hid])
            _, nearest = cKDTree(outline).query(st_cells)
            behind = nearest >= len(free)
            parts, _ = ndimage.label(extra)
            touched = np.unique(parts[rows[behind], cols[behind]])
            reach = float(np.isin(parts, touched[touched > 0]).sum() * cell**2)
            extra[rows[~behind], cols[~behind]] = False
        else:
            extra[:] = False
        union = big | extra.astype(np.uint8)
        return float(extra.sum() * cell**2), union, reach

    first = hidden(free)
    if first is None:
        return fallback
    h0, union, reach0 = first
    s_idx = np.flatnonzero(union.any(0))
    t_idx = np.flatnonzero(union.any(1))
    pad = (union.shape[1] - vis_img.shape[1]) // 2
    extent = (
        float(lo[0] + (s_idx[0] - pad) * cell),
        float(lo[0] + (s_idx[-1] - pad) * cell),
        float(lo[1] + (t_idx[0] - pad) * cell),
        float(lo[1] + (t_idx[-1] - pad) * cell),
    )
    draws = [
        got[0]
        for got in (hidden(sub) for sub in _margin_arcs(free, bootstrap, seed))
        if got is not None
    ]
    if len(draws) < bootstrap // 2:
        lo_h, hi_h = 0.0, max(h0 * 2.0, fallback_high / ratio - measured_mm2 / ratio)
    else:
        lo_h, hi_h = float(np.percentile(draws, 5)), float(np.percentile(draws, 95))
        band = _outline_misfit_band(free, occluded_share)
        lo_h, hi_h = max(0.0, min(lo_h, h0 - band)), max(hi_h, h0 + band)
    # the upper bound reaches at least as far as the ellipse does behind the occluded stretches
    # (the nearest-outline rule keeps the estimate from a free margin's misfit, but a leaf hidden
    # under an occluder may go on past where its visible outline's nearest pixel is free) and as
    # the model-free bound (the visible area scaled by the whole outline over its free part): on
    # the leaf_geometry benchmark's hidden leaves the ellipse's own spread held the truth for
    # 27-60 % of them, nearly all of the others above it
    lo_h = min(lo_h, h0)
    hi_h = max(hi_h, h0, reach0, (fallback_high - measured_mm2) / ratio)
    return Completion(
        measured_mm2,
        measured_mm2 + h0 * ratio,
        measured_mm2 + lo_h * ratio,
        measured_mm2 + hi_h * ratio,
        True,
        extent,
    )


def _margin_arcs(
    free: np.ndarray, draws: int, seed: int, arcs: int = 8, max_drop: int = 3
) -> list[np.ndarray]:
    """Subsets of the free margin (M, 2, in the leaf's plane) for the bounds: each leaves out one
    to ``max_drop`` contiguous arcs of ``arcs`` around the margin's centre (the margin's points
    ordered by angle). Neighbouring margin pixels are not independent draws of the outline, so
    resampling them one by one says how well the ellipse is pinned by pixels it already has;
    dropping arcs says how much it depends on which stretch of the outline happened to be seen,
    which is what an occluder decides."""
    rng = np.random.default_rng(seed)
    angle = np.arctan2(*(free - free.mean(0)).T[::-1])
    arc = np.minimum((np.argsort(np.argsort(angle, kind="stable")) * arcs) // len(free), arcs - 1)
    out = []
    for _ in range(draws):
        start, length = int(rng.integers(0, arcs)), int(rng.integers(1, max_drop + 1))
        drop = np.isin(arc, (start + np.arange(length)) % arcs)
        if (~drop).sum() >= 5:
            out.append(free[~drop])
    return out


def _outline_misfit_band(free: np.ndarray, occluded_share: float) -> float:
    """Area (mm2, in the leaf's plane) by which the hidden part may differ from the ellipse's:
    the hidden stretch of the outline (``occluded_share`` of the ellipse's perimeter, Ramanujan's
    approximation) times 1.96 x the RMS radial misfit of the free margin to the ellipse fitted to
    all of it. A blade whose visible outline is not an ellipse is no ellipse where it is hidden
    either: the free margin's own misfit says by how much the model can be wrong there."""
    try:
        (cx, cy), (a, b), ang = cv2.fitEllipseDirect(free.astype(np.float32))
    except cv2.error:
        return 0.0
    if not (np.isfinite([cx, cy, a, b, ang]).all() and a > 0 and b > 0):
        return 0.0
    ra, rb = a / 2.0, b / 2.0
    c, s = np.cos(np.radians(ang)), np.sin(np.radians(ang))
    d = free - (cx, cy)
    u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    rho = np.hypot(u / ra, v / rb)  # 1 on the ellipse
    radial = (rho - 1.0) * np.hypot(u, v) / np.maximum(rho, 1e-9)  # along the ray from the centre
    rms = float(np.sqrt(np.mean(radial**2)))
    h = ((ra - rb) / (ra + rb)) ** 2
    perimeter = np.pi * (ra + rb) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    return float(occluded_share * perimeter * 1.96 * rms)
