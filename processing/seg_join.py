"""Join the parts of one leaf that the step rule cut apart across a smooth boundary.

The step rule (:func:`processing.depthgrid.smooth_continuation`) cuts a lattice edge where one
second difference of the surface exceeds the depth noise's floor. A blade steep to the ToF's
rays is noisier than the plant's median (its return is weaker), so its own noise crosses that
floor along lines and it falls into two or more parts (``traits-plant-03`` leaf 4 and
``traits-plant-06`` leaf 2, 56-62 deg). Reading the floor locally keeps such blades whole but
also lets real steps between leaves through (the held-out plants of
``benchmarks/bench_plant_area.py`` lost leaves to merges with it).

This module tests the *boundary* between two parts instead of single edges. The step rule cuts
the edges on both sides of a step, so two parts of one blade face each other across a line of
fragments one to a few pixels wide (:func:`_facing_pixels`: along a row or column, every edge
between them jump-free). Near the pixels where they face each other, each part's own pixels are
fitted with a quadratic surface, apart and jointly with an offset between the two
(:func:`pair_test`), the test of smoothness-constrained region growing (Rabbani et al. 2006,
ISPRS Archives XXXVI-5) applied to regions rather than pixels: the offset is the step between
the parts, estimated from tens of pixels instead of one second difference, and the apart fits'
normals say whether the two surfaces meet at an angle. On a blade cut by its own noise the
offset is a fraction of a pixel footprint; where one leaf lies over another it is the step's
height. On the development plants (traits-plant-01..16, e2e-plant-01..06, seg-plant-15/40,
shipped and realistic ToF) pairs of parts of one leaf had offsets of 0.01-0.50 footprints,
residual ratios 0.97-1.24 and normal angles 0-18 deg; pairs of two leaves offsets of 1.29-4.2
footprints. Parts are joined when the offset is at most ``max_gap`` footprints, the joint fit's
residual at most ``max_ratio`` times the apart fits' and the normals within ``max_angle_deg``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

# the fewest pixels of one part a boundary fit is made from (a plane needs three; six keeps a
# fit off a sliver of rim pixels)
MIN_MEMBERS = 6


def _facing_pixels(
    lab: np.ndarray, jump_free: tuple[np.ndarray, np.ndarray], span: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel pairs (p, q), (M, 2) each, of two different parts (``lab`` >= 0) that face each
    other along a row or a column ``1..span`` pixels apart, every lattice edge between them
    jump-free (``jump_free``: horizontal (H, W-1), vertical (H-1, W)) and every pixel between
    them in no part (-1). The step rule cuts the edges on both sides of a step, so the pixels
    along a cut line are fragments of their own, and two parts of one blade face each other
    across them rather than touching."""
    h, w = lab.shape
    ps, qs = [], []
    for axis, ok in ((1, jump_free[0]), (0, jump_free[1])):
        n = lab.shape[axis]
        for k in range(1, span + 1):
            if k >= n:
                break

            def sl(a: int, b: int, axis: int = axis) -> tuple[slice, ...]:
                return tuple(slice(a, b) if ax == axis else slice(None) for ax in range(2))

            good = (lab[sl(0, n - k)] >= 0) & (lab[sl(k, n)] >= 0)
            good &= lab[sl(0, n - k)] != lab[sl(k, n)]
            for j in range(k):  # edge j -> j+1 along the way, and the pixels between
                good &= ok[sl(j, n - k + j)]
                if j:
                    good &= lab[sl(j, n - k + j)] < 0
            r, c = np.nonzero(good)
            ps.append(np.stack([r, c], 1))
            qs.append(np.stack([r + k * (axis == 0), c + k * (axis == 1)], 1))
    return np.concatenate(ps), np.concatenate(qs)


def _quad_basis(rc: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Quadratic surface basis (1, c, r, c^2, c r, r^2) of pixel positions ``rc`` (M, 2) about
    ``centre``, in pixels."""
    r, c = (rc - centre).T.astype(float)
    return np.stack([np.ones_like(r), c, r, c * c, c * r, r * r], 1)


def pair_test(
    lab: np.ndarray,
    z: np.ndarray,
    a: int,
    b: int,
    facing: np.ndarray,
    fx: float,
    radius: int = 5,
) -> tuple[float, float, float]:
    """How one smooth surface explains parts ``a`` and ``b`` (``lab``: H x W part ids) near
    where they face each other (``facing``: (M, 2) pixels of either part along that boundary).
    Each part's pixels within ``radius`` (Chebyshev) of the facing pixels are fitted with a
    quadratic surface in depth ``z`` (mm) over the pixel lattice, apart and jointly with an
    offset for ``b`` (``z = q(r, c) + delta [b]``, the step between the two). Returns
    (``|delta|`` in pixel footprints ``z / fx``, joint residual RMS over the apart fits' pooled
    RMS, angle in degrees between the apart fits' normals at the facing pixels' centroid); NaN
    where a part has fewer than :data:`MIN_MEMBERS` pixels there. A blade cut by its own noise
    gives a small step and a ratio near 1; a leaf over another a step the height of the gap; a
    crease where two blades meet a large angle and ratio."""
    h, w = lab.shape
    r0, c0 = np.maximum(facing.min(0) - radius, 0)
    r1, c1 = np.minimum(facing.max(0) + radius + 1, (h, w))
    near = np.zeros((r1 - r0, c1 - c0), bool)
    near[facing[:, 0] - r0, facing[:, 1] - c0] = True
    near = ndimage.binary_dilation(near, np.ones((3, 3), bool), iterations=radius)
    sub_lab, sub_z = lab[r0:r1, c0:c1], z[r0:r1, c0:c1]
    ina = near & (sub_lab == a) & np.isfinite(sub_z)
    inb = near & (sub_lab == b) & np.isfinite(sub_z)
    nan = (float("nan"),) * 3
    if ina.sum() < MIN_MEMBERS or inb.sum() < MIN_MEMBERS:
        return nan
    centre = facing.mean(0) - (r0, c0)
    pa, pb = np.argwhere(ina), np.argwhere(inb)
    za, zb = sub_z[ina], sub_z[inb]
    ba, bb = _quad_basis(pa, centre), _quad_basis(pb, centre)
    # too few pixels for a quadratic: a plane
    k = 6 if min(len(za), len(zb)) >= 12 else 3
    ca, ra, *_ = np.linalg.lstsq(ba[:, :k], za, rcond=None)
    cb, rb, *_ = np.linalg.lstsq(bb[:, :k], zb, rcond=None)
    sep = np.concatenate([za - ba[:, :k] @ ca, zb - bb[:, :k] @ cb])
    joint_basis = np.concatenate(
        [
            np.concatenate([ba[:, :k], np.zeros((len(za), 1))], 1),
            np.concatenate([bb[:, :k], np.ones((len(zb), 1))], 1),
        ]
    )
    zz = np.concatenate([za, zb])
    cj, *_ = np.linalg.lstsq(joint_basis, zz, rcond=None)
    joint = zz - joint_basis @ cj
    dof_sep, dof_joint = max(len(zz) - 2 * k, 1), max(len(zz) - k - 1, 1)
    s_sep = np.sqrt(np.sum(sep**2) / dof_sep)
    s_joint = np.sqrt(np.sum(joint**2) / dof_joint)
    fp = float(np.median(np.abs(zz))) / fx
    # normals of z(x, y), x and y in mm (one pixel = one footprint): (-dz/dx, -dz/dy, 1)
    na = np.array([-ca[1] / fp, -ca[2] / fp, 1.0])
    nb = np.array([-cb[1] / fp, -cb[2] / fp, 1.0])
    cos = float(na @ nb / (np.linalg.norm(na) * np.linalg.norm(nb)))
    angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    ratio = float(s_joint / s_sep) if s_sep > 0 else float("inf")
    return abs(float(cj[k])) / fp, ratio, angle


def boundary_pairs(
    lab: np.ndarray,
    z: np.ndarray,
    jump_free: tuple[np.ndarray, np.ndarray],
    fx: float,
    radius: int = 5,
    span: int = 3,
    min_edges: int = 3,
) -> dict[tuple[int, int], tuple[int, float, float, float]]:
    """For every pair of parts (``lab``: H x W part ids, -1 none) that face each other across
    jump-free lattice edges (:func:`_facing_pixels`, up to ``span`` pixels apart) at
    ``min_edges`` pixel pairs or more: (pixel pairs, then :func:`pair_test`'s step in
    footprints, residual ratio and normal angle). ``z``: depth (mm) per pixel."""
    if radius < 1 or span < 1:
        raise ValueError(f"radius and span must be >= 1; got {radius}, {span}")
    p, q = _facing_pixels(lab, jump_free, span)
    if not len(p):
        return {}
    la, lb = lab[p[:, 0], p[:, 1]], lab[q[:, 0], q[:, 1]]
    lo, hi = np.minimum(la, lb), np.maximum(la, lb)
    base = int(lab.max()) + 1
    keys = lo * base + hi
    out: dict[tuple[int, int], tuple[int, float, float, float]] = {}
    for key in np.unique(keys):
        sel = keys == key
        if sel.sum() < min_edges:
            continue
        a, b = divmod(int(key), base)
        facing = np.concatenate([p[sel], q[sel]])
        out[(a, b)] = (int(sel.sum()), *pair_test(lab, z, a, b, facing, fx, radius))
    return out


def join_smooth_parts(
    comp: np.ndarray,
    gi: np.ndarray,
    grid: np.ndarray,
    jump_free: tuple[np.ndarray, np.ndarray],
    fx: float,
    max_gap: float = 0.6,
    max_angle_deg: float = 25.0,
    max_ratio: float = 1.5,
    min_edges: int = 3,
    radius: int = 5,
    span: int = 5,
    min_part_px: int = 10,
) -> np.ndarray:
    """Part id per point (``comp``, -1: none; ``gi`` its grid pixel) after joining the parts of
    at least ``min_part_px`` pixels whose boundary is smooth (:func:`boundary_pairs` across the
    ``jump_free`` lattice edges: at least ``min_edges`` facing pixel pairs, median gap <=
    ``max_gap`` footprints, median normal angle <= ``max_angle_deg``); each joined set takes
    its smallest id, the fragments between them (smaller parts) are left as they are.
    ``grid``: the organised points (H, W, 3) in the depth sensor's frame."""
    if max_gap < 0 or not 0 <= max_angle_deg <= 180 or min_edges < 1:
        raise ValueError(
            f"max_gap must be >= 0, max_angle_deg in [0, 180], min_edges >= 1; got "
            f"{max_gap}, {max_angle_deg}, {min_edges}"
        )
    h, w = grid.shape[:2]
    lab = np.full((h, w), -1, np.int64)
    sizes = np.bincount(comp[comp >= 0]) if (comp >= 0).any() else np.zeros(0, np.int64)
    big = np.where(comp >= 0, sizes[np.maximum(comp, 0)] >= min_part_px, False)
    lab[gi[big, 0], gi[big, 1]] = comp[big]
    pairs = boundary_pairs(lab, grid[..., 2], jump_free, fx, radius, span, min_edges)
    if not pairs:
        return comp
    parent = np.arange(int(comp.max()) + 1)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for (a, b), (_, gap, ratio, angle) in pairs.items():
        if gap <= max_gap and ratio <= max_ratio and angle <= max_angle_deg:
            ra, rb = root(a), root(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(len(parent))])
    return np.where(comp >= 0, roots[np.maximum(comp, 0)], -1)
