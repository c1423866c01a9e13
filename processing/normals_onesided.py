"""Normals of a leaf's own points at its margin, and the edge test that goes with them (issue 23
item 9; 001_..., Discussion, "Normal vector estimation").

The paper's normal is a plane fitted to a window of the organised depth cloud (Fig. 2B;
:func:`processing.lightfield.normals_ray` fits it along the depth camera's rays). A window
centred on a point at a leaf's margin reaches past the margin: onto the background or another
leaf (a depth step; the plane then tilts toward the view ray) or, where the cloud holds only the
plant, onto nothing (half the window, still the leaf's own points). The correction used to flag
every point within two pixels of a missing or off-plane neighbour (``FLAG_EDGE``), which on the
snapshot station's small leaves was 46 % of the plant.

:func:`normals_ray_one_sided` fits the same ray-regression plane over the centred window and over
the eight windows shifted by half a window toward each side and corner (the point on the
shifted window's edge or corner: one-sided stencils, as ENO schemes pick the stencil that does not
cross a discontinuity), all read from one set of box-filtered sums. The centred window is kept
unless a shifted one with enough points fits its points markedly better (``prefer``): on a smooth
leaf interior the centred fit stands; where the centred window straddles a depth step, the shifted
window that lies on the point's own side wins. Each point also gets its own range offset from its
chosen plane: a mixed (flying) pixel at a margin lies off every plane, and is really unreliable.

:func:`margin_edges` then flags only what stays unreliable: points within ``radius`` pixels of a
neighbour on *another* surface (more than ``max_offset_mm`` off the point's tangent plane: the
spectral pixel may straddle two surfaces at different depths), points whose own range is off their
fitted plane, and points next to a missing neighbour only within ``missing_radius`` (the ring the
spectral sample's interpolation reaches over the margin).
"""

from __future__ import annotations

import numpy as np

from .lightfield import box_sum, check_grid

__all__ = ["normals_ray_one_sided", "margin_edges", "OneSidedNormals"]


class OneSidedNormals:
    """Normals (H, W, 3; facing the depth camera), the RMS range residual of each chosen window
    fit (mm, (H, W)), each point's own range offset from its plane (mm, (H, W)) and which window
    was chosen (H, W; 0 centred, 1-8 shifted, -1 none)."""

    def __init__(
        self, normals: np.ndarray, residual: np.ndarray, offset: np.ndarray, choice: np.ndarray
    ) -> None:
        self.normals = normals
        self.residual = residual
        self.offset = offset
        self.choice = choice


def _local_frame(p: np.ndarray, valid: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Rows: a frame's axes with z from ``origin`` toward the valid points' centroid."""
    axis = p[valid].mean(0) - origin
    axis /= np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    ex = np.cross(helper, axis)
    ex /= np.linalg.norm(ex)
    return np.stack([ex, np.cross(axis, ex), axis])


def normals_ray_one_sided(
    points: np.ndarray,
    origin: np.ndarray,
    window: int = 7,
    mask: np.ndarray | None = None,
    min_points: int = 5,
    shifted_min_fraction: float = 0.5,
    prefer: float = 1.5,
) -> OneSidedNormals:
    """Ray-regression plane normals (the model of :func:`processing.lightfield.normals_ray`:
    ``1/z = c_a a + c_b b + c_1`` over the exact ray coordinates ``(a, b)``) with one-sided
    windows at margins (module doc).

    ``points`` (H, W, 3; NaN invalid) seen by a depth camera centred at ``origin`` (3,); ``mask``
    (H, W) the pixels that need a normal. The centred ``window`` x ``window`` fit needs
    ``min_points`` valid points; a window shifted by ``window // 2`` toward a side or corner
    needs ``shifted_min_fraction`` of its pixels valid and replaces the centred fit only when its
    RMS residual times ``prefer`` is below the centred one's."""
    p = check_grid(points)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd size >= 3, got {window}")
    if prefer < 1.0:
        raise ValueError(f"prefer must be >= 1 (a shifted window must fit better), got {prefer}")
    if not 0.0 < shifted_min_fraction <= 1.0:
        raise ValueError(f"shifted_min_fraction must be in (0, 1], got {shifted_min_fraction}")
    o = np.asarray(origin, float).reshape(3)
    h, w = p.shape[:2]
    valid = np.all(np.isfinite(p), axis=2)
    normals = np.full(p.shape, np.nan)
    resid = np.full((h, w), np.nan)
    offset = np.full((h, w), np.nan)
    choice = np.full((h, w), -1, np.int8)
    if not valid.any():
        return OneSidedNormals(normals, resid, offset, choice)
    rot = _local_frame(p, valid, o)
    q = (np.where(valid[..., None], p, 0.0) - o) @ rot.T
    z = q[..., 2]
    valid &= z > 0
    zs = np.where(valid, z, 1.0)
    scale = float(np.median(z[valid]))
    a, b, wv = q[..., 0] / zs, q[..., 1] / zs, scale / zs
    means = [float(v[valid].mean()) for v in (a, b, wv)]
    a, b, wv = (np.where(valid, v - m, 0.0) for v, m in zip((a, b, wv), means))
    stack = np.stack(
        [valid.astype(float), a, b, wv, a * a, a * b, b * b, a * wv, b * wv, wv * wv], -1
    )
    sums = box_sum(stack, window)
    need = valid if mask is None else valid & np.asarray(mask, bool)
    ys, xs = np.nonzero(need)
    r = window // 2
    shifts = [(0, 0)] + [(dy, dx) for dy in (-r, 0, r) for dx in (-r, 0, r) if (dy, dx) != (0, 0)]
    best_score = np.full(len(ys), np.inf)
    best = np.full(len(ys), -1)
    fits = []
    for k, (dy, dx) in enumerate(shifts):
        yy, xx = ys + dy, xs + dx
        inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        t = np.full((len(ys), 10), np.nan)
        t[inside] = sums[yy[inside], xx[inside]]
        fit = _ray_plane(t)
        count_ok = t[:, 0] >= (min_points if k == 0 else shifted_min_fraction * window * window)
        score = np.where(count_ok & np.isfinite(fit[2]), fit[2], np.inf)
        if k > 0:
            score = score * prefer
        better = score < best_score
        best_score[better] = score[better]
        best[better] = k
        fits.append(fit)
    ok = best >= 0
    chosen = np.empty((6, len(ys)))  # ca, cb, rms, mw, ma, mb of each point's chosen window
    for k, fit in enumerate(fits):
        sel = best == k
        chosen[:, sel] = np.asarray(fit)[:, sel]
    ys, xs = ys[ok], xs[ok]
    ca, cb, rms, mw, ma, mb = chosen[:, ok]
    # the plane (1/z = ca a + cb b + c1, scaled) in uncentred coordinates: normal (ca, cb, c1')
    c1u = (mw + means[2]) - ca * (ma + means[0]) - cb * (mb + means[1])
    nl = np.column_stack([ca, cb, c1u])
    nl /= np.linalg.norm(nl, axis=1, keepdims=True)
    nl[nl[:, 2] > 0] *= -1.0  # face the camera (the local z axis points away from it)
    normals[ys, xs] = nl @ rot
    zc = scale / (mw + means[2])  # range at the window, from its mean 1/z
    resid[ys, xs] = rms * zc * zc / scale  # d(1/z) -> dz
    w_hat = mw + ca * (a[ys, xs] - ma) + cb * (b[ys, xs] - mb)
    zp = z[ys, xs]
    offset[ys, xs] = np.abs(wv[ys, xs] - w_hat) * zp * zp / scale
    choice[ys, xs] = best[ok]
    return OneSidedNormals(normals, resid, offset, choice)


def _ray_plane(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """The regression ``w = mw + ca (a - ma) + cb (b - mb)`` of the box sums ``t`` (N, 10) of
    ``[1, a, b, w, aa, ab, bb, aw, bw, ww]``: (ca, cb, RMS residual of w, mw, ma, mb), the
    residual NaN where the window's rays do not span a plane."""
    n = t[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        ma, mb, mw = t[:, 1] / n, t[:, 2] / n, t[:, 3] / n
        saa = t[:, 4] / n - ma * ma
        sab = t[:, 5] / n - ma * mb
        sbb = t[:, 6] / n - mb * mb
        saw = t[:, 7] / n - ma * mw
        sbw = t[:, 8] / n - mb * mw
        sww = t[:, 9] / n - mw * mw
        det = saa * sbb - sab * sab
        ca = (sbb * saw - sab * sbw) / det
        cb = (saa * sbw - sab * saw) / det
        rms = np.sqrt(np.clip(sww - ca * saw - cb * sbw, 0.0, None))
    bad = ~(det > 0) | ~np.isfinite(ca) | ~np.isfinite(cb)
    rms[bad] = np.nan
    return ca, cb, rms, mw, ma, mb


def margin_edges(
    points: np.ndarray,
    normals: np.ndarray,
    offset_mm: np.ndarray | None = None,
    radius: int = 2,
    max_offset_mm: float = 3.0,
    missing_radius: int = 1,
    max_own_offset_mm: float = 2.0,
) -> np.ndarray:
    """True (H, W) for valid points whose correction is not trustworthy (module doc): a neighbour
    within ``radius`` px more than ``max_offset_mm`` off the point's tangent plane (another
    surface), a missing neighbour within ``missing_radius`` px (0: none; the spectral sample's
    reach over the margin), or (``offset_mm``, from :func:`normals_ray_one_sided`) the point's own
    range more than ``max_own_offset_mm`` off its fitted plane."""
    p = check_grid(points)
    n = np.asarray(normals, float)
    if n.shape != p.shape:
        raise ValueError(f"normals shape {n.shape} does not match points {p.shape}")
    if radius < 0 or missing_radius < 0:
        raise ValueError(f"radius ({radius}) and missing_radius ({missing_radius}) must be >= 0")
    h, w = p.shape[:2]
    r = max(radius, missing_radius)
    pad = np.pad(p, [(r, r), (r, r), (0, 0)], constant_values=np.nan)
    missing = ~np.isfinite(pad).all(-1)
    edge = np.zeros((h, w), bool)
    off = np.empty((h, w))
    tmp = np.empty((h, w))
    with np.errstate(invalid="ignore"):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                sl = (slice(r + dy, r + dy + h), slice(r + dx, r + dx + w))
                if max(abs(dy), abs(dx)) <= missing_radius:
                    edge |= missing[sl]
                if max(abs(dy), abs(dx)) <= radius:
                    np.subtract(pad[sl + (0,)], p[..., 0], out=off)
                    off *= n[..., 0]
                    for k in (1, 2):
                        np.subtract(pad[sl + (k,)], p[..., k], out=tmp)
                        tmp *= n[..., k]
                        off += tmp
                    np.abs(off, out=off)
                    edge |= off > max_offset_mm  # NaN (missing neighbour) compares False
        if offset_mm is not None:
            edge |= np.asarray(offset_mm, float) > max_own_offset_mm
    valid = np.isfinite(p).all(-1) & np.isfinite(n).all(-1)
    return edge & valid


def margin_ring(valid: np.ndarray, radius: int = 1) -> np.ndarray:
    """True (H, W) for valid pixels with an invalid pixel (or the image border) within ``radius``
    pixels: the outer ring of a masked cloud."""
    v = np.asarray(valid, bool)
    if radius < 1:
        return np.zeros(v.shape, bool)
    k = 2 * radius + 1
    return v & (box_sum(v.astype(float), k) < k * k - 0.5)


def mixed_margin(
    value: np.ndarray,
    ring: np.ndarray,
    trusted: np.ndarray,
    radius: int = 2,
    tolerance: float = 0.1,
) -> np.ndarray:
    """True (H, W) for ``ring`` pixels whose ``value`` (H, W; e.g. a point's band-mean corrected
    reflectance) departs by more than ``tolerance`` (relative) from the mean over the ``trusted``
    pixels (H, W) within ``radius`` px, or that have no trusted pixel there: a margin pixel whose
    spectral sample reaches over the margin reads as a mixture of the leaf and what lies beyond
    it, darker or brighter than the leaf next to it; one that reads as its neighbours is the
    leaf's own."""
    if tolerance <= 0:
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    v = np.asarray(value, float)
    t = np.asarray(trusted, bool) & np.isfinite(v)
    k = 2 * radius + 1
    n = box_sum(t.astype(float), k)
    s = box_sum(np.where(t, v, 0.0), k)
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = s / n
        bad = ~(np.abs(v / ref - 1.0) <= tolerance)
    return np.asarray(ring, bool) & bad
