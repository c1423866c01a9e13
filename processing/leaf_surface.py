"""A smooth surface fitted to one leaf's points, and its one-sided area.

A leaf blade is a thin sheet that bends gently: over its own least-squares plane it is a
single-valued height field. :func:`leaf_surface` fits that plane (SVD of the centred points),
then a low-order bivariate polynomial height ``h(s, t)`` over the plane's coordinates (robustly:
points more than 3.5 robust sigmas off the first fit are left out of the second), and
triangulates the points in the plane (Delaunay), with each point lifted onto the fitted
surface, so the measurement noise does not wrinkle the mesh.

The input is any point set in a common frame: one organised depth view's leaf, or the union of
several registered views of the same leaf (a multiview merge), where the points overlap and
their spacing varies. Nothing here uses a pixel lattice.

**Area.** The mesh through the points stops at the outermost points, short of the leaf's
margin by half the point spacing all round (a lattice region of ``n`` points encloses
``n - B/2 - 1`` cells, Pick). Every triangle on the mesh's boundary has its boundary edge
along the rim and its height one spacing inward, so adding the boundary triangles' area once
more adds the half-spacing band along the rim: the area of the cells the points stand for,
an unbiased measure of the outline (a point belongs to the leaf when its ray hits the leaf).
``area_mm2`` is that; ``mesh_area_mm2`` is the mesh alone.

Triangles that bridge a gap (a notch of the outline, a hole, the far side of a concave margin)
are left out: a Delaunay triangle whose longest edge exceeds ``max_edge_factor`` times the
median longest edge of all triangles (the spacing of the points along their sparsest
direction, so a steep leaf's stretched lattice is kept whole).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay


class LeafSurfaceError(ValueError):
    pass


def _monomials(degree: int) -> list[tuple[int, int]]:
    return [(i, k - i) for k in range(degree + 1) for i in range(k, -1, -1)]


def default_degree(n_points: int) -> int:
    """Polynomial degree of the height field: enough points per coefficient (>= 10) for the
    fit to average the noise, at most 4 (a cupped and arched blade: quadratic across, quadratic
    along, and their product)."""
    for degree, need in ((4, 150), (3, 100), (2, 60), (1, 0)):
        if n_points >= need:
            return degree
    return 1


@dataclass
class LeafSurface:
    """A fitted leaf surface: plane (``origin_mm``, in-plane axes ``axes[0]`` (major), ``axes[1]``
    (minor), normal ``axes[2]``) plus the height field ``h(s, t) = sum coef * s^i t^j`` (s, t in mm
    along the axes, divided by ``scale_mm`` inside the polynomial for conditioning)."""

    origin_mm: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows: major axis, minor axis, plane normal
    degree: int
    coef: np.ndarray  # (n_monomials,)
    scale_mm: float
    vertices_mm: np.ndarray  # (N, 3) the input points lifted onto the surface
    triangles: np.ndarray  # (M, 3) indices into vertices_mm
    point_areas_mm2: np.ndarray  # (N,) the surface area each point stands for (its sum is area_mm2)
    area_mm2: float  # one-sided area, with the half-spacing rim (module docstring)
    mesh_area_mm2: float  # the mesh through the points alone
    residual_mm: float  # robust RMS of the points' heights about the surface
    inliers: np.ndarray  # (N,) bool, the points the final fit used

    # ------------------------------------------------------------------ coordinates
    def plane_coords(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3): s, t along the plane's axes and the height over the plane."""
        return (np.asarray(points_mm, float) - self.origin_mm) @ self.axes.T

    def height(self, st: np.ndarray) -> np.ndarray:
        st = np.asarray(st, float) / self.scale_mm
        return _design(st, self.degree) @ self.coef

    def gradient(self, st: np.ndarray) -> np.ndarray:
        """(N, 2): dh/ds, dh/dt at plane coordinates ``st``."""
        x = np.asarray(st, float) / self.scale_mm
        gs = np.zeros(len(x))
        gt = np.zeros(len(x))
        for c, (i, j) in zip(self.coef, _monomials(self.degree)):
            if i:
                gs += c * i * x[:, 0] ** (i - 1) * x[:, 1] ** j
            if j:
                gt += c * j * x[:, 0] ** i * x[:, 1] ** (j - 1)
        return np.stack([gs, gt], 1) / self.scale_mm

    def lift(self, st: np.ndarray) -> np.ndarray:
        """Points of the surface (the common frame) over plane coordinates ``st`` (N, 2)."""
        st = np.asarray(st, float)
        h = self.height(st)
        return (
            self.origin_mm
            + st[:, :1] * self.axes[0]
            + st[:, 1:2] * self.axes[1]
            + h[:, None] * self.axes[2]
        )

    def normals_at(self, points_mm: np.ndarray) -> np.ndarray:
        """Unit normals of the fitted surface under ``points_mm`` (N, 3), on the side of the
        plane normal ``axes[2]``: ``(-dh/ds, -dh/dt, 1)`` in plane coordinates."""
        st = self.plane_coords(points_mm)[:, :2]
        g = self.gradient(st)
        local = np.stack([-g[:, 0], -g[:, 1], np.ones(len(g))], 1)
        local /= np.linalg.norm(local, axis=1, keepdims=True)
        return local @ self.axes

    def stretch(self, st: np.ndarray) -> np.ndarray:
        """Surface area per plane area, ``sqrt(1 + |grad h|^2)``, at ``st``."""
        g = self.gradient(st)
        return np.sqrt(1.0 + (g**2).sum(1))

    def arc_length(self, axis: int, lo_mm: float, hi_mm: float, n: int = 200) -> float:
        """Length along the surface of the plane line through the origin along ``axes[axis]``
        from ``lo_mm`` to ``hi_mm`` (the midrib's length over an arched blade)."""
        x = np.linspace(lo_mm, hi_mm, n)
        st = np.zeros((n, 2))
        st[:, axis] = x
        p = self.lift(st)
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _design(x: np.ndarray, degree: int) -> np.ndarray:
    return np.stack([x[:, 0] ** i * x[:, 1] ** j for i, j in _monomials(degree)], 1)


def plane_axes(
    points: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares plane: (centroid, rows major axis, minor axis, normal), the normal
    turned to +Z of the frame (a right-handed set)."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    c = (points * w[:, None]).sum(0) / w.sum()
    vt = np.linalg.svd((points - c) * np.sqrt(w)[:, None], full_matrices=False)[2]
    n = vt[2] if vt[2][2] >= 0 else -vt[2]
    major = vt[0]
    minor = np.cross(n, major)
    return c, np.stack([major, minor, n])


def leaf_surface(
    points_mm: np.ndarray,
    degree: int | None = None,
    weights: np.ndarray | None = None,
    max_edge_factor: float = 2.0,
    outlier_sigmas: float = 3.5,
) -> LeafSurface:
    """Fit a :class:`LeafSurface` to one leaf's points (N, 3), in mm in any common frame.

    ``degree``: of the height field (default :func:`default_degree` of the point count);
    ``weights``: per point, for the plane (e.g. the area each point stands for);
    ``max_edge_factor``: triangles with a longer edge than this times the median longest edge
    are gaps, not leaf (module docstring). Raises :class:`LeafSurfaceError` for fewer than
    6 finite points or points that do not span a surface."""
    p = np.asarray(points_mm, float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise LeafSurfaceError(f"points_mm must be (N, 3); got shape {p.shape}")
    if not np.isfinite(p).all():
        raise LeafSurfaceError(
            f"points_mm has {int((~np.isfinite(p)).any(1).sum())} non-finite points"
        )
    if len(p) < 6:
        raise LeafSurfaceError(f"a leaf surface needs at least 6 points; got {len(p)}")
    origin, axes = plane_axes(p, weights)
    local = (p - origin) @ axes.T
    st, z = local[:, :2], local[:, 2]
    spread = np.ptp(st, axis=0)
    if spread.min() <= 0:
        raise LeafSurfaceError(
            f"the points do not span a surface (extent {spread.tolist()} mm in the plane)"
        )
    degree = default_degree(len(p)) if degree is None else int(degree)
    scale = float(0.5 * spread.max())
    a = _design(st / scale, degree)
    keep = np.ones(len(p), bool)
    coef = np.zeros(a.shape[1])
    sigma = 0.0
    for _ in range(2):  # fit, leave out the outliers, fit again
        coef = np.linalg.lstsq(a[keep], z[keep], rcond=None)[0]
        res = z - a @ coef
        sigma = float(1.4826 * np.median(np.abs(res[keep] - np.median(res[keep]))))
        if sigma <= 0:
            break
        keep = np.abs(res) <= outlier_sigmas * sigma + 1e-9
        if keep.sum() < a.shape[1] + 3:
            keep[:] = True
            break
    surface = LeafSurface(
        origin,
        axes,
        degree,
        coef,
        scale,
        np.zeros((0, 3)),
        np.zeros((0, 3), np.int64),
        np.zeros(len(p)),
        0.0,
        0.0,
        sigma,
        keep,
    )
    surface.vertices_mm = surface.lift(st)
    tris = _triangulate(st, max_edge_factor)
    surface.triangles = tris
    if len(tris):
        v = surface.vertices_mm
        areas = 0.5 * np.linalg.norm(
            np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]]), axis=1
        )
        surface.mesh_area_mm2 = float(areas.sum())
        rim = _rim_triangles(tris)
        surface.area_mm2 = float(areas.sum() + areas[rim].sum())
        surface.point_areas_mm2 = point_areas(tris, areas, rim, len(v))
    return surface


def _triangulate(st: np.ndarray, max_edge_factor: float) -> np.ndarray:
    # QJ (joggle): points on one spot (two views of it) or in straight rows still triangulate
    try:
        tri = Delaunay(st, qhull_options="QJ")
    except Exception as err:  # noqa: BLE001 - qhull raises its own error type
        raise LeafSurfaceError(
            f"the points could not be triangulated in their plane: {err}"
        ) from err
    simplices = tri.simplices.astype(np.int64)
    e = np.stack(
        [
            np.linalg.norm(st[simplices[:, k]] - st[simplices[:, (k + 1) % 3]], axis=1)
            for k in range(3)
        ],
        1,
    )
    longest = e.max(1)
    limit = max_edge_factor * float(np.median(longest))
    # slivers: the joggled hull's flat triangles along a straight row of rim points (they would
    # make the row's middle points look inner); a triangle whose height over its longest edge
    # is under a tenth of the typical one joins nothing
    u = st[simplices[:, 1]] - st[simplices[:, 0]]
    w = st[simplices[:, 2]] - st[simplices[:, 0]]
    height = np.abs(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]) / np.maximum(longest, 1e-12)
    fat = height >= 0.1 * float(np.median(height))
    return simplices[(longest <= limit) & fat]


def _rim_triangles(tris: np.ndarray) -> np.ndarray:
    """Triangles with an edge no other triangle shares, once per such edge (a corner triangle
    with two rim edges counts twice)."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(tris)), 3)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    return owner[counts[inverse.ravel()] == 1]


def point_areas(
    tris: np.ndarray, tri_areas: np.ndarray, rim: np.ndarray, n_points: int
) -> np.ndarray:
    """The surface area each point stands for: a third of each triangle around it, and a third
    of each rim triangle's copy (the rim band, module docstring) again; they sum to
    ``area_mm2``. A point in no triangle stands for nothing."""
    cell = np.zeros(n_points)
    for k in range(3):
        np.add.at(cell, tris[:, k], tri_areas / 3.0)
        np.add.at(cell, tris[rim, k], tri_areas[rim] / 3.0)
    return cell


def leaf_normals(
    points_mm: np.ndarray,
    labels: np.ndarray,
    toward_mm: np.ndarray | None = None,
    min_points: int = 6,
) -> np.ndarray:
    """Unit normals (N, 3) of each labelled point from its own leaf's fitted surface
    (:func:`leaf_surface` per label >= 0), NaN for unlabelled points and leaves too small to fit.
    A leaf's margin gets the blade's normal, not a window straddling the margin (a local plane
    fit there mixes the leaf with whatever lies beyond it). ``toward_mm`` (3,) or (N, 3): turn
    each normal to face it (the viewer); else the plane normal's side (+Z of the frame)."""
    p = np.asarray(points_mm, float)
    lab = np.asarray(labels)
    if lab.shape != (len(p),):
        raise LeafSurfaceError(f"labels must be ({len(p)},); got shape {lab.shape}")
    out = np.full(p.shape, np.nan)
    for leaf in np.unique(lab[lab >= 0]):
        sel = lab == leaf
        if sel.sum() < min_points:
            continue
        try:
            out[sel] = leaf_surface(p[sel]).normals_at(p[sel])
        except LeafSurfaceError:
            continue
    if toward_mm is not None:
        to = np.broadcast_to(np.asarray(toward_mm, float), p.shape) - p
        flip = (out * to).sum(1) < 0
        out[flip] *= -1.0
    return out
