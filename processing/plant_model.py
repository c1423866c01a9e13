"""The plant model: a triangle mesh of the plant with a spectrum on every vertex.

000_..., section 3.4 defines the hyperspectral 3-D plant model as "meshed point clouds with a
hyperspectral texture". This module builds it from the stations' spectral clouds: every vertex is
a plant point of the cloud and keeps all its bands, a display colour (the cloud's own, e.g. the
RGB-D frame's, else :func:`true_colour` of its spectra), its NDVI,
its normal, where it came from (``head``: which depth + spectral head saw it, 0 on a one-head
station; ``view``: which view) and its leaf (the traits stage's ``leaf_id``, -1 none).

How the surface is made, and why:

* **An organised cloud** (the pushbroom's fused cloud, one point per ToF depth pixel, with its
  ``grid_index``) is meshed by **triangulating its depth lattice** (:func:`lattice_mesh`): two
  triangles per 2 x 2 block of pixels, each head's (or view's) lattice on its own. The depth
  image already says which points are neighbours on the surface, so no neighbourhood has to be
  guessed: the mesh passes through the measured points and nothing else. A triangle is cut
  where the lattice crosses a depth jump (an edge longer than 4 pixel footprints,
  :func:`processing.depthgrid.grid_triangles`: a leaf over the soil or over another leaf) and
  wherever its three vertices are not all of one leaf, so no face bridges two leaves, even
  where they touch. Poisson reconstruction would close the surface over gaps and between
  leaves (it fits a watertight indicator function), and ball pivoting on a cloud whose spacing
  grows with depth and incidence leaves holes on steep leaves or, with a larger ball, bridges
  nearby leaves; neither knows the lattice. Each leaf's depths are first denoised along their
  rays inside the leaf (:func:`processing.traits.smooth_leaf_depth`, 1 pixel), as the leaf-area
  trait does, since triangulating raw ToF noise measures the noise's wrinkles.
* **An unorganised cloud** (the snapshot station's merged multiview model: one point per voxel
  of the holder frame, no lattice) is meshed by **ball pivoting** (:func:`pivot_mesh`; Bernardini
  et al. 1999, Open3D) with radii of 1, 1.5 and 2 times the cloud's own median point spacing:
  the voxel grid makes the spacing nearly uniform, which is what ball pivoting needs (the views'
  voxel means lie in a layer as thick as the views disagree, so each is first projected onto the
  plane of its 16 nearest points of its leaf, :func:`project_to_local_planes`; on the snapshot
  quick start this took the faces from 5,059 to 6,491 for 3,731 vertices, moving points
  0.27 mm at the median), and a ball
  of at most twice the spacing cannot roll across a gap wider than about four spacings, so
  separate leaves stay separate; faces across two leaves' labels, or with an edge over four
  spacings, are cut as above.

The page's viewer gets a lighter copy (:func:`viewer_mesh`): Open3D's quadric decimation down to
:data:`VIEWER_MAX_FACES` faces, each of its vertices tied to the nearest model vertex, whose bands
and NDVI it shows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .cloud import SpectralCloud
from .depthgrid import DEFAULT_MAX_STRETCH, grid_triangles, organise, triangle_areas
from .export import RGB_NM, cloud_rgb
from .segmentation import depth_frame_points, depth_fx, ndvi

VIEWER_MAX_FACES = 60_000  # the page's mesh: ~2 MB of GLB, drawn at once by any WebGL 1 device
PIVOT_RADII = (1.0, 1.5, 2.0)  # ball radii, in median point spacings
PIVOT_MAX_EDGE = 4.0  # a pivoted face with a longer edge (in spacings) is cut
SMOOTH_SIGMA_PX = 1.0  # each leaf's depth denoised along the rays (processing.traits)
PLANE_NEIGHBOURS = 16  # merged views: each point onto the plane of its 16 nearest of its leaf


class PlantModelError(ValueError):
    """The cloud cannot be meshed; the message names what is missing."""


@dataclass
class PlantModel:
    """A triangle mesh with per-vertex spectra (all bands) and per-vertex provenance.

    ``faces`` (F, 3) index ``vertices_mm`` (V, 3), wound so that their normal faces the sensor
    that saw them (lattice meshes); ``source_index`` (V,) is each vertex's point in the cloud
    it came from (the concatenation of the clouds, in order, for several)."""

    vertices_mm: np.ndarray  # (V, 3) float64, in ``frame``
    faces: np.ndarray  # (F, 3) int64
    normals: np.ndarray  # (V, 3) float32, unit (zero where a vertex has no face and no normal)
    spectra: np.ndarray  # (V, B) float32, DN or reflectance as ``quantity``
    wavelengths_nm: np.ndarray  # (B,)
    rgb: np.ndarray  # (V, 3) uint8
    ndvi: np.ndarray  # (V,) float32
    head: np.ndarray  # (V,) int16: the head that saw the vertex (0 on a one-head station)
    view: np.ndarray  # (V,) int16: the view it came from
    leaf_id: np.ndarray  # (V,) int32, -1: not a leaf
    source_index: np.ndarray  # (V,) int64
    frame: str = ""
    quantity: str = "dn"
    method: str = ""  # "depth lattice" or "ball pivoting"
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # more per-vertex scalars
    meta: dict[str, Any] = field(default_factory=dict)  # provenance (products.json)

    def __len__(self) -> int:
        return len(self.vertices_mm)

    def face_areas_mm2(self) -> np.ndarray:
        return triangle_areas(self.vertices_mm, self.faces)

    def leaf_areas_mm2(self) -> dict[int, float]:
        """Mesh area per leaf label (faces have one leaf: :func:`lattice_mesh` cuts the others)."""
        if not len(self.faces):
            return {}
        lab = self.leaf_id[self.faces[:, 0]]
        area = self.face_areas_mm2()
        return {int(k): float(area[lab == k].sum()) for k in np.unique(lab) if k >= 0}

    def scalars(self) -> dict[str, np.ndarray]:
        """The per-vertex scalars the PLY carries (besides position, normal, colour, bands)."""
        return {
            "ndvi": self.ndvi.astype(np.float32),
            "leaf_id": self.leaf_id.astype(np.int32),
            "head": self.head.astype(np.int32),
            "view": self.view.astype(np.int32),
            **self.extra,
        }

    def as_cloud(self) -> SpectralCloud:
        """The vertices as a :class:`SpectralCloud` (for the PLY writer)."""
        return SpectralCloud(
            self.vertices_mm,
            self.spectra,
            self.wavelengths_nm,
            normals=self.normals,
            quantity=self.quantity,
            view_id=-1,
            rgb=self.rgb,
            frame=self.frame,
        )


# ------------------------------------------------------------------------------ building blocks
def true_colour(
    spectra: np.ndarray, wavelengths_nm: np.ndarray, percentile: float = 99.0
) -> np.ndarray:
    """uint8 (N, 3) colour of spectra from the bands nearest 640/550/460 nm on one scale for the
    three (their joint ``percentile``-th value is white), with the sRGB display gamma (1/2.2):
    a green leaf stays green (a stretch per channel, as :func:`processing.export.spectra_rgb`
    makes for clouds, greys it out); points without a finite value grey."""
    wl = np.asarray(wavelengths_nm, float)
    idx = [int(np.argmin(np.abs(wl - t))) for t in RGB_NM]
    x = np.asarray(spectra, np.float64)[:, idx]
    out = np.full(x.shape, 128, np.uint8)
    ok = np.all(np.isfinite(x), 1)
    if not ok.any():
        return out
    scale = float(np.percentile(x[ok], percentile))
    if scale <= 0:
        return out
    out[ok] = np.rint(255.0 * np.clip(x[ok] / scale, 0.0, 1.0) ** (1 / 2.2)).astype(np.uint8)
    return out


def _orient(points: np.ndarray, faces: np.ndarray, toward: np.ndarray | None) -> np.ndarray:
    """``faces`` rewound so that each normal points toward ``toward`` (a point, or (F, 3))."""
    if toward is None or not len(faces):
        return faces
    v = points[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", n, np.asarray(toward) - v.mean(1)) < 0
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def vertex_normals(
    points: np.ndarray, faces: np.ndarray, fallback: np.ndarray | None = None
) -> np.ndarray:
    """Area-weighted mean of the incident faces' normals (unit); ``fallback`` (V, 3) where a
    vertex has no face, else zero there."""
    acc = np.zeros((len(points), 3))
    if len(faces):
        v = points[faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length: twice the area
        for k in range(3):
            np.add.at(acc, faces[:, k], n)
    length = np.linalg.norm(acc, axis=1)
    out = np.zeros((len(points), 3))
    ok = length > 0
    out[ok] = acc[ok] / length[ok, None]
    if fallback is not None:
        fb = np.asarray(fallback, float)
        fl = np.linalg.norm(fb, axis=1)
        use = ~ok & (fl > 0)
        out[use] = fb[use] / fl[use, None]
    return out.astype(np.float32)


def same_label_faces(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The faces whose three vertices carry one label (no face across two leaves)."""
    lab = np.asarray(labels)[faces]
    return faces[(lab[:, 0] == lab[:, 1]) & (lab[:, 1] == lab[:, 2])]


def _smoothed_depth_points(grid: np.ndarray, labels_img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Each leaf's organised depth-frame points denoised along their rays inside the leaf."""
    from .traits import smooth_leaf_depth

    out = grid.copy()
    if sigma_px <= 0:
        return out
    for k in np.unique(labels_img[labels_img >= 0]):
        m = labels_img == k
        out[m] = smooth_leaf_depth(grid, m, sigma_px)[m]
    return out


def lattice_mesh(
    cloud: SpectralCloud,
    keep: np.ndarray,
    labels: np.ndarray,
    groups: np.ndarray,
    max_stretch: float = DEFAULT_MAX_STRETCH,
    smooth_sigma_px: float = SMOOTH_SIGMA_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """(vertex positions (N, 3) in the cloud's frame, faces (F, 3) of cloud point indices) of
    the points ``keep`` of an organised cloud: each group's depth lattice (``groups``, e.g. the
    head) triangulated on its own, jump triangles and triangles across labels cut (see the
    module's docstring). Leaf points (label >= 0) are denoised along their rays; the others keep
    their measured positions."""
    if cloud.grid_index is None:
        raise PlantModelError("the cloud has no grid_index: not an organised depth cloud")
    fx = depth_fx(cloud)
    depth_pts = depth_frame_points(cloud)
    gi = np.asarray(cloud.grid_index, np.int64)
    positions = np.asarray(cloud.points_mm, float).copy()
    faces: list[np.ndarray] = []
    for g in np.unique(groups[keep]):
        sel = np.nonzero(keep & (groups == g))[0]
        rc = gi[sel]
        lo = rc.min(0)
        rc = rc - lo
        shape = (int(rc[:, 0].max()) + 1, int(rc[:, 1].max()) + 1)
        index_img = organise(sel, rc, shape, fill=-1).astype(np.int64)
        grid = organise(depth_pts[sel], rc, shape)
        lab_img = organise(np.asarray(labels)[sel], rc, shape, fill=-1).astype(np.int64)
        mask = index_img >= 0
        smooth = _smoothed_depth_points(grid, lab_img, smooth_sigma_px)
        tris = grid_triangles(smooth, mask, fx, max_stretch)  # flat pixel indices
        tris = index_img.ravel()[tris]
        tris = same_label_faces(tris, labels)
        new = smooth[rc[:, 0], rc[:, 1]]
        positions[sel] = (
            new
            if cloud.frame in ("depth",) or cloud.frame.startswith("camera")
            else _depth_to_cloud(cloud, new)
        )
        faces.append(_orient(positions, tris, _sensor_centre(cloud)))
    out = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    return positions, out.astype(np.int64)


def _depth_to_cloud(cloud: SpectralCloud, depth_points: np.ndarray) -> np.ndarray:
    if cloud.depth_pose_station is None:
        raise PlantModelError(
            f"the cloud is in the {cloud.frame!r} frame but has no depth_pose_station"
        )
    return cloud.depth_pose_station.apply(depth_points)


def _sensor_centre(cloud: SpectralCloud) -> np.ndarray | None:
    """The depth sensor's centre in the cloud's frame (faces are wound toward it)."""
    if cloud.frame == "depth" or cloud.frame.startswith("camera"):
        return np.zeros(3)
    if cloud.depth_pose_station is not None:
        return np.asarray(cloud.depth_pose_station.translation, float)
    if cloud.depth_origin_mm is not None:
        return np.asarray(cloud.depth_origin_mm, float)
    return None


def project_to_local_planes(
    points: np.ndarray, labels: np.ndarray, k: int = PLANE_NEIGHBOURS
) -> np.ndarray:
    """Each point moved onto the least-squares plane of its ``k`` nearest points of its own label
    (principal component analysis of the neighbourhood; Hoppe et al. 1992's tangent plane): the
    merged views' voxel means lie in a layer as thick as the views' disagreement, where ball
    pivoting leaves holes; projected, they lie on one surface."""
    from scipy.spatial import cKDTree

    x = np.asarray(points, float)
    kk = min(k, len(x))
    if kk < 4:
        return x.copy()
    _, idx = cKDTree(x).query(x, k=kk)
    lab = np.asarray(labels)
    w = (lab[idx] == lab[:, None]).astype(float)  # neighbours of the same leaf only
    nb = x[idx]
    c = np.einsum("nk,nki->ni", w, nb) / w.sum(1)[:, None]
    q = nb - c[:, None, :]
    cov = np.einsum("nki,nkj,nk->nij", q, q, w)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]  # the smallest principal axis: the plane's normal
    enough = w.sum(1) >= 4
    out = x.copy()
    out[enough] -= np.einsum("ij,ij->i", (x - c)[enough], n[enough])[:, None] * n[enough]
    return out


def median_spacing(points: np.ndarray) -> float:
    """Median distance from a point to its nearest neighbour."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        raise PlantModelError(f"{len(points)} point(s): no spacing to measure")
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def pivot_mesh(
    points: np.ndarray,
    labels: np.ndarray,
    normals: np.ndarray | None = None,
    radii: Sequence[float] = PIVOT_RADII,
    max_edge: float = PIVOT_MAX_EDGE,
) -> tuple[np.ndarray, float]:
    """(faces (F, 3) into ``points``, the median spacing used) of an unorganised cloud by
    Open3D's ball pivoting with ``radii`` times its median spacing; faces across labels or with
    an edge over ``max_edge`` spacings cut. Normals are estimated (and oriented consistently)
    where none are given."""
    import open3d as o3d

    pts = np.asarray(points, float)
    spacing = median_spacing(pts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if normals is not None and np.all(np.isfinite(normals)):
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * spacing, max_nn=30))
        pcd.orient_normals_consistent_tangent_plane(12)
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pcd, o3d.utility.DoubleVector([r * spacing for r in radii])
    )
    got = np.asarray(mesh.vertices)
    if len(got) != len(pts) or not np.allclose(got, pts):
        raise PlantModelError("ball pivoting reordered the vertices")  # Open3D keeps them
    faces = np.asarray(mesh.triangles, np.int64)
    if len(faces):
        v = pts[faces]
        edge = np.max(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2), axis=1)  # longest edge
        faces = faces[edge <= max_edge * spacing]
    return same_label_faces(faces, labels), spacing


# ------------------------------------------------------------------------------ models
def _plant_points(cloud: SpectralCloud) -> np.ndarray:
    """The points that are plant: the traits stage's ``plant`` attribute, else the cloud's plant
    mask, else every point."""
    if "plant" in cloud.attributes:
        return np.asarray(cloud.attributes["plant"], bool)
    if cloud.plant_mask is not None:
        return np.asarray(cloud.plant_mask, bool)
    return np.ones(len(cloud), bool)


def _attribute(cloud: SpectralCloud, name: str, default: int) -> np.ndarray:
    a = cloud.attributes.get(name)
    return np.full(len(cloud), default, np.int64) if a is None else np.asarray(a, np.int64)


def model_from_clouds(
    clouds: Sequence[SpectralCloud],
    ndvi_offsets: Sequence[float] | None = None,
    smooth_sigma_px: float = SMOOTH_SIGMA_PX,
) -> PlantModel:
    """The plant model of organised clouds (the pushbroom's fused cloud; each cloud's plant
    points, meshed on their own lattice, per ``head`` attribute when the cloud has one).
    ``ndvi_offsets``: per cloud, the DN offset taken off before NDVI (0 for reflectance)."""
    if not clouds:
        raise PlantModelError("no cloud to mesh")
    nb = clouds[0].spectra.shape[1]
    quantities = [c.quantity for c in clouds]
    if len(set(quantities)) > 1:
        raise PlantModelError(
            f"the clouds' spectra are not one quantity ({quantities}): a model does not mix DN "
            "with reflectance"
        )
    # 1 on a vertex whose spectrum is flat-white reflectance only (no light-field correction)
    flat_white = any("flat_white" in c.attributes for c in clouds)
    parts = []
    for k, c in enumerate(clouds):
        if c.spectra.shape[1] != nb:
            raise PlantModelError(f"cloud {k} has {c.spectra.shape[1]} bands, cloud 0 {nb}")
        keep = _plant_points(c)
        labels = _attribute(c, "leaf_id", -1)
        heads = _attribute(c, "head", 0)
        positions, faces = lattice_mesh(c, keep, labels, heads, smooth_sigma_px=smooth_sigma_px)
        idx = np.nonzero(keep)[0]
        remap = np.full(len(c), -1, np.int64)
        remap[idx] = np.arange(len(idx))
        off = 0.0 if ndvi_offsets is None else float(ndvi_offsets[k])
        sub = c.subset(keep)
        parts.append(
            dict(
                vertices=positions[idx],
                faces=remap[faces],
                spectra=np.asarray(sub.spectra, np.float32),
                rgb=cloud_rgb(sub)
                if sub.rgb is not None
                else true_colour(sub.spectra, sub.wavelengths_nm),
                ndvi=ndvi(sub.spectra, sub.wavelengths_nm, offset=off).astype(np.float32)
                if len(sub)
                else np.zeros(0, np.float32),
                head=heads[idx],
                view=np.full(len(idx), c.view_id),
                leaf=labels[idx],
                source=idx + sum(len(x) for x in clouds[:k]),
                fallback=None if c.normals is None else np.asarray(c.normals)[idx],
                centre=_sensor_centre(c),
            )
        )
        if flat_white:
            parts[-1]["flat_white"] = _attribute(c, "flat_white", 0)[idx].astype(np.uint8)
            parts[-1]["extra_keys"] = ["flat_white"]
    return _assemble(parts, clouds[0], "depth lattice", {"smooth_sigma_px": smooth_sigma_px})


def _assemble(
    parts: list[dict[str, Any]], first: SpectralCloud, method: str, meta: dict[str, Any]
) -> PlantModel:
    offsets = np.cumsum([0] + [len(p["vertices"]) for p in parts])
    verts = np.concatenate([p["vertices"] for p in parts])
    faces = np.concatenate([p["faces"] + o for p, o in zip(parts, offsets)]).astype(np.int64)
    normals = []
    for p in parts:
        fallback = p["fallback"]
        if fallback is None and p["centre"] is not None:
            fallback = p["centre"] - p["vertices"]  # a vertex without faces faces its sensor
        normals.append(vertex_normals(p["vertices"], p["faces"], fallback))
    return PlantModel(
        vertices_mm=verts,
        faces=faces,
        normals=np.concatenate(normals),
        spectra=np.concatenate([p["spectra"] for p in parts]),
        wavelengths_nm=np.asarray(first.wavelengths_nm, float),
        rgb=np.concatenate([p["rgb"] for p in parts]).astype(np.uint8),
        ndvi=np.concatenate([p["ndvi"] for p in parts]).astype(np.float32),
        head=np.concatenate([p["head"] for p in parts]).astype(np.int16),
        view=np.concatenate([p["view"] for p in parts]).astype(np.int16),
        leaf_id=np.concatenate([p["leaf"] for p in parts]).astype(np.int32),
        source_index=np.concatenate([p["source"] for p in parts]).astype(np.int64),
        frame=first.frame,
        quantity=first.quantity,
        method=method,
        extra={k: np.concatenate([p[k] for p in parts]) for k in parts[0].get("extra_keys", [])},
        meta=meta,
    )


def nearest_source(
    points: np.ndarray, sources: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each of ``points``: (the source cloud index, the point index in it, the distance) of
    its nearest point among ``sources`` (clouds already in the points' frame)."""
    from scipy.spatial import cKDTree

    if not sources or not sum(len(s) for s in sources):
        raise PlantModelError("no source points to transfer labels from")
    allp = np.concatenate([np.asarray(s, float) for s in sources])
    which = np.concatenate([np.full(len(s), k) for k, s in enumerate(sources)])
    local = np.concatenate([np.arange(len(s)) for s in sources])
    d, i = cKDTree(allp).query(np.asarray(points, float), k=1)
    return which[i], local[i], d


def model_from_merged(
    merged: SpectralCloud,
    views: Sequence[SpectralCloud],
    view_points: Sequence[np.ndarray],
    ndvi_offset: float = 0.0,
) -> PlantModel:
    """The plant model of an unorganised merged cloud (the snapshot station's multiview model,
    holder frame), meshed by ball pivoting. ``views`` are the per-view clouds the merge came
    from and ``view_points`` their points in the merged cloud's frame: each vertex takes the
    leaf label, colour (the view's ``rgb``, e.g. the RGB-D frame's), view and head of its
    nearest view point that is plant."""
    if len(views) != len(view_points):
        raise PlantModelError(f"{len(views)} views but {len(view_points)} point sets")
    plant = [_plant_points(v) for v in views]
    srcs = [np.asarray(p)[m] for p, m in zip(view_points, plant)]
    which, local, _ = nearest_source(merged.points_mm, srcs)
    idx = [np.nonzero(m)[0] for m in plant]
    point = np.array([idx[w][j] for w, j in zip(which, local)], np.int64)
    labels = np.array(
        [_attribute(views[w], "leaf_id", -1)[p] for w, p in zip(which, point)], np.int64
    )
    heads = np.array([_attribute(views[w], "head", 0)[p] for w, p in zip(which, point)], np.int64)
    if all(v.rgb is not None for v in views):  # the views' own colour (the RGB-D frame's)
        colours = [cloud_rgb(v) for v in views]
        rgb = np.array([colours[w][p] for w, p in zip(which, point)], np.uint8)
    else:
        rgb = true_colour(merged.spectra, merged.wavelengths_nm)
    vertices = project_to_local_planes(merged.points_mm, labels)
    faces, spacing = pivot_mesh(vertices, labels, merged.normals)
    views_seen = merged.attributes.get("views")
    part = dict(
        vertices=vertices,
        faces=faces,
        spectra=np.asarray(merged.spectra, np.float32),
        rgb=rgb,
        ndvi=ndvi(merged.spectra, merged.wavelengths_nm, offset=ndvi_offset).astype(np.float32),
        head=heads,
        view=np.array([views[w].view_id for w in which], np.int64),
        leaf=labels,
        source=np.arange(len(merged)),
        fallback=merged.normals,
        centre=None,
        extra_keys=["views"] if views_seen is not None else [],
        views=None if views_seen is None else np.asarray(views_seen, np.int32),
    )
    return _assemble([part], merged, "ball pivoting", {"spacing_mm": spacing})


# ------------------------------------------------------------------------------ the viewer's copy
@dataclass
class ViewerMesh:
    """A lighter copy of a model for the page: ``source`` (V,) the model vertex each vertex
    shows (its bands, NDVI)."""

    vertices_mm: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    normals: np.ndarray  # (V, 3)
    rgb: np.ndarray  # (V, 3) uint8
    source: np.ndarray  # (V,) int64


def viewer_mesh(model: PlantModel, max_faces: int = VIEWER_MAX_FACES) -> ViewerMesh:
    """The model itself when it has at most ``max_faces`` faces, else Open3D's quadric
    decimation to ``max_faces``, each new vertex tied to its nearest model vertex. Vertices
    without a face are left out (a mesh viewer draws faces)."""
    used = np.unique(model.faces) if len(model.faces) else np.zeros(0, np.int64)
    if len(model.faces) <= max_faces:
        remap = np.full(len(model), -1, np.int64)
        remap[used] = np.arange(len(used))
        return ViewerMesh(
            model.vertices_mm[used],
            remap[model.faces],
            model.normals[used],
            model.rgb[used],
            used,
        )
    import open3d as o3d
    from scipy.spatial import cKDTree

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(model.vertices_mm), o3d.utility.Vector3iVector(model.faces)
    )
    small = mesh.simplify_quadric_decimation(int(max_faces))
    small.remove_unreferenced_vertices()
    small.compute_vertex_normals()
    v = np.asarray(small.vertices)
    _, src = cKDTree(model.vertices_mm[used]).query(v, k=1)
    src = used[src]
    n = np.asarray(small.vertex_normals, np.float32)
    flip = np.einsum("ij,ij->i", n, model.normals[src]) < 0  # the model's side of the surface
    n[flip] *= -1
    return ViewerMesh(v, np.asarray(small.triangles, np.int64), n, model.rgb[src], src)
