"""The organised depth grid: triangulation with depth-jump cuts, and its neighbour graph.

A depth image gives a point per pixel on a regular lattice, so its surface is a triangle mesh
for free: every 2 x 2 block of pixels is two triangles. Where the lattice crosses a depth
discontinuity (a leaf edge over the soil, one leaf over another) the triangle would be a
"curtain" that does not exist; it is cut. The rule is scale-free: an edge is a jump when its
3-D length exceeds ``max_stretch`` times its footprint on the lattice (the pixel spacing at that
depth times the lattice distance), i.e. the surface would have to be inclined more than
``arccos(1 / max_stretch)`` to the viewing ray (75.5 deg for the default 4). Noise on averaged
ToF depth (a few tenths of a millimetre against a 2-3 mm pixel) never reaches that.
"""

from __future__ import annotations

import warnings

import numpy as np

DEFAULT_MAX_STRETCH = 4.0


def _footprint(points: np.ndarray, fx: float) -> np.ndarray:
    """Pixel spacing (mm) at each pixel's depth."""
    return np.abs(points[..., 2]) / fx


def edge_ok(
    points: np.ndarray, mask: np.ndarray, fx: float, max_stretch: float = DEFAULT_MAX_STRETCH
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which lattice edges join two surface points without a jump.

    Returns boolean images for the horizontal (r, c)-(r, c+1), vertical (r, c)-(r+1, c) and
    diagonal (r, c)-(r+1, c+1) edges, shapes (H, W-1), (H-1, W), (H-1, W-1).
    """
    fp = _footprint(points, fx)

    def ok(a: tuple[slice, slice], b: tuple[slice, slice], lattice: float) -> np.ndarray:
        both = mask[a] & mask[b]
        with np.errstate(invalid="ignore"):
            length = np.linalg.norm(points[a] - points[b], axis=-1)
            limit = max_stretch * lattice * 0.5 * (fp[a] + fp[b])
            return both & (length <= limit)

    s, e, a = slice(None), slice(None, -1), slice(1, None)
    horiz = ok((s, e), (s, a), 1.0)
    vert = ok((e, s), (a, s), 1.0)
    diag = ok((e, e), (a, a), np.sqrt(2.0))
    return horiz, vert, diag


def grid_triangles(
    points: np.ndarray, mask: np.ndarray, fx: float, max_stretch: float = DEFAULT_MAX_STRETCH
) -> np.ndarray:
    """Triangles (M, 3) of flat pixel indices over the masked grid, without jump triangles.

    Each 2 x 2 block (a b / c d) gives triangles (a, c, d) and (a, d, b) across the a-d diagonal;
    a triangle is kept when all three of its edges are jump-free.
    """
    h, w = mask.shape
    horiz, vert, diag = edge_ok(points, mask, fx, max_stretch)
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    # (a, c, d): edges a-c (vert[:, :-1]), c-d (horiz[1:, :]), a-d (diag)
    t1 = vert[:, :-1] & horiz[1:, :] & diag
    # (a, d, b): edges a-d (diag), d-b (vert[:, 1:]), a-b (horiz[:-1, :])
    t2 = diag & vert[:, 1:] & horiz[:-1, :]
    tri1 = np.stack([a[t1], c[t1], d[t1]], -1)
    tri2 = np.stack([a[t2], d[t2], b[t2]], -1)
    return np.concatenate([tri1, tri2]).astype(np.int64)


def triangle_areas(points_flat: np.ndarray, tris: np.ndarray) -> np.ndarray:
    v = points_flat[tris]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def organise(
    values: np.ndarray, grid_index: np.ndarray, grid_shape: tuple[int, int], fill=np.nan
) -> np.ndarray:
    """Scatter per-point values (N, ...) back onto the depth grid (H, W, ...)."""
    values = np.asarray(values)
    out = np.full(
        tuple(grid_shape) + values.shape[1:],
        fill,
        dtype=np.result_type(values.dtype, np.asarray(fill)),
    )
    out[grid_index[:, 0], grid_index[:, 1]] = values
    return out


# 0.6 footprints: on 20 captures of 8 generated plants (small test station: ideal and realistic,
# plants 1-6; realistic with the shipped 512 x 424 ToF, plants 1-8) 0.8 left 4 of 71 leaves seen
# >= 80 % merged with a neighbour lying 1-2 mm over or under it, 0.6 one; the leaves' mean labelled
# share fell by 0.2 % (the scorer of benchmarks/bench_leaf_geometry.py)
DEFAULT_MAX_KINK = 0.6


def smooth_continuation(
    points: np.ndarray,
    horiz: np.ndarray,
    vert: np.ndarray,
    fx: float,
    max_kink: float = DEFAULT_MAX_KINK,
    noise_sigmas: float = 1.5,
    local_window: int = 0,
    local_max_gain: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop the lattice edges where the surface does not continue smoothly: a *step* smaller than
    the jump rule's (one leaf lying a few millimetres over another, two leaves meeting near the
    stem at nearly the same height).

    Along a row (or column), the edge ``i -> i+1`` has the step vector ``d_i = p_{i+1} - p_i``.
    On a smooth surface it changes little from its neighbours ``d_{i-1}`` and ``d_{i+1}`` (by the
    curvature times the pixel spacing squared: 0.1 mm for a blade cupped 8 mm over 25 mm at
    1.6 mm pixels); at a step it differs from both by about the step's height. An edge is cut
    when ``|d_i - d_{i-1}|`` or ``|d_i - d_{i+1}|`` exceeds ``max_kink`` pixel footprints, so the
    edges on either side of a step go too (each side's rim pixels stay joined to their own leaf
    across the other axis); a boundary that runs obliquely through the lattice then leaks far
    less than with the step's own edge cut alone (on the generated plants, ideal sim,
    three plants: 25 % mean leaf-area error at 0.8, 34 % with only the step's edge cut, 101 %
    with neither; leaves that touch, within a millimetre, stay one part). This
    is the second-difference (curvature) test of smoothness-constrained region growing
    (Rabbani et al. 2006, ISPRS Archives XXXVI-5) on the organised grid. The limit is never
    below ``noise_sigmas`` times the depth noise seen in those differences (robustly: their
    median over the surface, which is mostly smooth, over 0.6745; 1.5 of them by default: 0.9 mm
    on the ideal sim's 20-frame average, 1.4 mm on the realistic one's, under the 0.8-footprint
    limit of 1.2 mm or near it), so a noisy depth image (one ToF frame, 1.4 mm on 2 mm pixels) is
    not shattered into pixels: there the cut is weaker, and only larger steps are found.

    ``local_window`` (pixels, odd; 0: off): the noise floor is also read locally, per pixel, from
    the second differences in a ``local_window`` x ``local_window`` window around it (their
    median over 0.6745, along the same axis; at least :data:`LOCAL_MIN_SAMPLES` of them), and
    an edge's floor is the larger of the whole surface's and its two pixels' local ones. A ToF
    pixel's depth noise is not the same everywhere: it grows as the return's amplitude falls,
    and a blade inclined 55-65 deg to the ray returns a fraction of a flat one's light and
    spreads a 3 mm depth range over each pixel, so its second differences are 1.5-2 times the
    plant's median (traits-plant-03 leaf 4, 56 deg: 0.63/0.83 mm against 0.57 mm), and the
    whole-surface floor cut 17-38 % of its edges, shattering it into ~60 parts each smaller
    than a leaf. A step between leaves is a line: it holds a minority of any window's
    differences, so the window's median stays that of the surface's noise. The local floor is
    at most ``local_max_gain`` times the whole surface's: a blade at the jump rule's steepest
    (75.5 deg) returns cos 75.5 deg = 0.25 of a flat one's light, and amplitude-limited noise
    grows as 1 / sqrt(amplitude), so 2 times; a surface noisier than that is not a leaf that
    the grid keeps (the black cloth under the plant, whose points carry a leaf's spectrum where
    the spectral camera sees a leaf above them: 3.6-5.6 times, traits-plant-04 and -09; left
    unbounded it stayed whole and became a 13 cm2 "leaf").
    ``horiz``/``vert`` are :func:`edge_ok`'s edges; returns the edges kept.
    """
    fp = _footprint(points, fx)

    def along(ok: np.ndarray, axis: int) -> np.ndarray:
        d = np.diff(points, axis=axis)  # d[i] = p[i+1] - p[i], the shape of ok (+3)
        n = d.shape[axis]

        def sl(a: int | None, b: int | None) -> tuple[slice, ...]:
            return tuple(slice(a, b) if ax == axis else slice(None) for ax in range(2))

        with np.errstate(invalid="ignore"):
            change = np.linalg.norm(
                d[sl(1, None)] - d[sl(0, n - 1)], axis=-1
            )  # |d_i - d_{i-1}|, i >= 1
        change = np.where(ok[sl(1, None)] & ok[sl(0, n - 1)], change, 0.0)
        most = np.zeros(ok.shape)
        most[sl(1, None)] = change
        most[sl(0, n - 1)] = np.maximum(most[sl(0, n - 1)], change)
        spacing = 0.5 * (fp[sl(0, -1)] + fp[sl(1, None)])
        limit = max_kink * spacing
        both = ok[sl(1, None)] & ok[sl(0, n - 1)]
        if noise_sigmas:  # never below the depth noise's own second differences
            measured = change[both]
            if len(measured) >= 20:
                sigma = float(np.median(measured)) / 0.6745  # |N(0, s)| has median 0.6745 s
                limit = np.maximum(limit, noise_sigmas * sigma)
            if local_window > 0:
                # each difference |d_i - d_{i-1}| belongs to the pixel between its two edges
                px = np.full(fp.shape, np.nan)
                px[sl(1, n)] = np.where(both, change, np.nan)
                local = _local_sigma(px, local_window)
                if len(measured) >= 20:
                    local = np.minimum(local, local_max_gain * sigma)
                edge_sigma = np.fmax(local[sl(0, -1)], local[sl(1, None)])
                with np.errstate(invalid="ignore"):
                    limit = np.where(
                        np.isfinite(edge_sigma),
                        np.maximum(limit, noise_sigmas * edge_sigma),
                        limit,
                    )
        with np.errstate(invalid="ignore"):
            return ok & ~(most > limit)

    return along(horiz, 1), along(vert, 0)


# the fewest second differences a local noise floor is read from (a 9 x 9 window over a leaf
# holds ~70; along a leaf's rim fewer)
LOCAL_MIN_SAMPLES = 15


def _local_sigma(values: np.ndarray, window: int) -> np.ndarray:
    """Per pixel, the robust SD (median over 0.6745) of the finite ``values`` in the
    ``window`` x ``window`` window around it; NaN where the pixel's own value is not finite or
    fewer than :data:`LOCAL_MIN_SAMPLES` are."""
    if window < 3 or window % 2 == 0:
        raise ValueError(f"local_window must be an odd number >= 3; got {window}")
    r = window // 2
    out = np.full(values.shape, np.nan)
    rows, cols = np.nonzero(np.isfinite(values))
    if not len(rows):
        return out
    padded = np.pad(values, r, constant_values=np.nan)
    dr, dc = (a.ravel() for a in np.mgrid[-r : r + 1, -r : r + 1])
    for start in range(0, len(rows), 20000):  # bounded memory on a full ToF image
        rr, cc = rows[start : start + 20000], cols[start : start + 20000]
        win = padded[rr[:, None] + r + dr[None, :], cc[:, None] + r + dc[None, :]]
        count = np.isfinite(win).sum(1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(win, axis=1)
        out[rr, cc] = np.where(count >= LOCAL_MIN_SAMPLES, med / 0.6745, np.nan)
    return out


def drop_lone_crossings(
    jump_free: tuple[np.ndarray, np.ndarray], kept: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Cut a kept lattice edge whose two parallel neighbours (the same edge one row over, for a
    horizontal edge; one column over, for a vertical one) were both cut by the step rule
    (:func:`smooth_continuation`: jump-free, not smooth). Such an edge lies alone across a
    step line: on one realistic ToF frame the step's noise-floor limit (1.5 sigma of the second
    differences, 1.6 mm) is near the height of a step between leaves lying 1-2 mm apart, so now
    and then one edge of a boundary passes the test by chance, and one edge is enough to make
    two leaves one part (e2e-plant-01's leaves 2 and 4, 1 of 7 boundary edges
    kept; three leaves measured as one, two lost). Inside a leaf the step rule cuts edges only
    where the noise happens to exceed its limit (8-20 % of them), so both parallel neighbours
    are cut for ~1-4 % of edges, far too few to break a leaf apart; a leaf's own edges along
    its rim, where the neighbour is missing (not jump-free), are never cut by this. ``jump_free``
    and ``kept`` are (horizontal, vertical) edge images as :func:`edge_ok` gives them; returns
    the edges kept."""
    (jh, jv), (kh, kv) = jump_free, kept
    sh, sv = jh & ~kh, jv & ~kv  # stepped: cut by the step rule only
    lone_h = np.zeros_like(kh)
    lone_h[1:-1, :] = sh[:-2, :] & sh[2:, :]
    lone_v = np.zeros_like(kv)
    lone_v[:, 1:-1] = sv[:, :-2] & sv[:, 2:]
    return kh & ~lone_h, kv & ~lone_v


def flying_pixels(
    depth_mm: np.ndarray, fx: float, max_stretch: float = DEFAULT_MAX_STRETCH
) -> np.ndarray:
    """Depth pixels that lie between two surfaces: a ToF pixel over a depth jump mixes the near
    and the far return (a "flying pixel", and averaging frames does not remove it: the average
    of mixed returns is mixed too). A pixel is flagged when its 3 x 3 neighbourhood spans more
    than two jumps and its depth is more than one jump (the jump rule's limit for a diagonal
    neighbour, ``max_stretch * sqrt(2)`` pixel footprints) from both the nearest and the farthest
    depth around it, and fewer than four of its eight neighbours lie within a jump of it. A
    genuine rim pixel is near one end of the range (its own surface's neighbours are within a
    jump); a pixel of a middle surface where three meet has four or more neighbours on its own
    surface; a run of mixed pixels along an edge has mostly two or three (the run's own). On
    the realistic sim (ToF flying pixels at half the edge pixels of each frame, 20 frames
    averaged) this takes the plant points' mean error from 1.4-1.7 mm to 0.5-0.6 mm; on the
    ideal sim's default plant it drops 9 of some 8000 pixels and no leaf area changes. Boolean
    image, False where the depth is invalid."""
    from scipy import ndimage

    z = np.asarray(depth_mm, float)
    valid = np.isfinite(z) & (z > 0)
    lo = ndimage.minimum_filter(np.where(valid, z, np.inf), size=3, mode="nearest")
    hi = ndimage.maximum_filter(np.where(valid, z, -np.inf), size=3, mode="nearest")
    jump = max_stretch * np.sqrt(2.0) * np.where(valid, z, 0.0) / fx
    with np.errstate(invalid="ignore"):
        between = valid & (hi - lo > 2 * jump) & (z - lo > jump) & (hi - z > jump)
        if not between.any():
            return between
        padded = np.pad(np.where(valid, z, np.nan), 1, constant_values=np.nan)
        h, w = z.shape
        near = np.zeros(z.shape, int)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    nb = padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
                    near += np.abs(nb - z) <= jump
        return between & (near < 4)


def repair_flying_pixels(
    depth_mm: np.ndarray,
    fly: np.ndarray,
    fx: float,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    window: int = 5,
) -> np.ndarray:
    """Give each flying pixel (:func:`flying_pixels`) back to the surface it mostly sees, at that
    surface's depth; NaN where that cannot be told.

    A ToF pixel over a depth edge integrates both surfaces, so its depth lies between them, and
    nearer the one that fills more of its footprint: the one its centre ray meets. Dropping it
    (what a mixed return is for point accuracy) takes the leaf's outermost row of pixels with
    it, and the leaf-area rule counts each pixel of the outline in full
    (:func:`processing.traits.pixel_surface_areas`): on the realistic sim (half the edge
    pixels of every frame mixed, 20 frames averaged) 9-13 % of every leaf's pixels were dropped,
    and every leaf seen whole came out 9-17 % small. The surfaces around a flying pixel are
    read from the pixels of its ``window`` x ``window`` neighbourhood that are not flagged and
    lie within a jump of the nearest or the farthest depth of their own 3 x 3 (a pixel along an
    edge can be mixed without being flagged, when its neighbours are mixed alike). Its side is the nearer of the nearest and
    the farthest of those depths (NaN when it lies exactly midway, or no such pixel is there),
    and its depth is that side's surface evaluated at the pixel: a least-squares plane
    ``z = a + b dc + c dr`` through those pixels within one jump (the jump rule's diagonal
    limit, as :func:`flying_pixels`) of the side's depth; their median where they are fewer than
    three or collinear. Returns the depth image with the flying pixels repaired or NaN (the
    other pixels unchanged)."""
    from scipy import ndimage

    z = np.asarray(depth_mm, float)
    out = z.copy()
    rows, cols = np.nonzero(fly)
    if not len(rows):
        return out
    h, w = z.shape
    valid = np.isfinite(z) & (z > 0)
    # the surfaces are read from pixels that lie on one: within a jump of the nearest or the
    # farthest depth around them (one between both can be mixed without being flagged, when
    # its neighbours along the edge are mixed alike)
    lo3 = ndimage.minimum_filter(np.where(valid, z, np.inf), size=3, mode="nearest")
    hi3 = ndimage.maximum_filter(np.where(valid, z, -np.inf), size=3, mode="nearest")
    jump_px = max_stretch * np.sqrt(2.0) * np.where(valid, z, 0.0) / fx
    with np.errstate(invalid="ignore"):
        between = (z - lo3 > jump_px) & (hi3 - z > jump_px)
    good = valid & ~fly & ~between
    r = window // 2
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    dr, dc = dr.ravel(), dc.ravel()
    rr, cc = rows[:, None] + dr[None, :], cols[:, None] + dc[None, :]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    rr, cc = np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)
    nz = np.where(inside & good[rr, cc], z[rr, cc], np.nan)  # (n, window^2) the surfaces around
    with np.errstate(invalid="ignore"):
        lo = np.nanmin(np.where(np.isfinite(nz), nz, np.inf), axis=1)
        hi = np.nanmax(np.where(np.isfinite(nz), nz, -np.inf), axis=1)
    zp = z[rows, cols]
    jump = max_stretch * np.sqrt(2.0) * zp / fx
    ok = np.isfinite(lo) & np.isfinite(hi)
    with np.errstate(invalid="ignore"):
        side = np.where(zp - lo < hi - zp, lo, np.where(zp - lo > hi - zp, hi, np.nan))
        member = np.isfinite(nz) & (np.abs(nz - side[:, None]) <= jump[:, None])
    ok &= np.isfinite(side) & member.any(axis=1)
    est = np.where(ok, window_plane(nz, member, basis_window(dr, dc)), np.nan)
    # a plane fit far outside its members' depths (an extrapolation gone wrong) is not trusted
    with np.errstate(invalid="ignore"):
        span_lo = np.nanmin(np.where(member, nz, np.inf), axis=1) - jump
        span_hi = np.nanmax(np.where(member, nz, -np.inf), axis=1) + jump
        est = np.where((est >= span_lo) & (est <= span_hi), est, np.nan)
    out[rows, cols] = est
    return out


def basis_window(dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """The plane basis ``(1, dc, dr)`` of a window's offsets, (K, 3)."""
    return np.stack([np.ones_like(dc), dc, dr], 1).astype(float)


def window_plane(nz: np.ndarray, member: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Per row of ``nz`` (N, K window depths), the least-squares plane ``z = a + b dc + c dr``
    (``basis``: :func:`basis_window`) through the ``member`` entries, evaluated at the window's
    centre (``a``): the normal equations per row, weights 0/1. The members' median where they
    do not span a plane, NaN with none."""
    member = member & np.isfinite(nz)
    has = member.any(1)
    m = member.astype(float)
    a = np.einsum("nk,ki,kj->nij", m, basis, basis)
    b = np.einsum("nk,ki,nk->ni", m, basis, np.nan_to_num(nz))
    solvable = has & (np.abs(np.linalg.det(a)) > 1e-6)
    out = np.full(len(nz), np.nan)
    if solvable.any():
        out[solvable] = np.linalg.solve(a[solvable], b[solvable][..., None])[:, 0, 0]
    few = has & ~solvable
    if few.any():
        out[few] = np.nanmedian(np.where(member[few], nz[few], np.nan), axis=1)
    return out
