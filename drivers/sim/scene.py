"""Scenes of the simulated world: triangle meshes with materials, in the platform (carrier) frame.

Three scenes come from the papers: the reference gauge of 000_... (section 2.1.3: a 20 x 20 cm
lower plane with a 10 x 10 x 5 cm cuboid, both covered by a 1 cm chessboard), a plant with
leaves of known geometry and spectra, and the Teflon hemisphere references of 001_... (four
hemispheres of 100 mm diameter on a reference rig of 70 positions).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.geometry import Pose

from .spectra import SPECTRA


@dataclass(frozen=True)
class Checker:
    """A chessboard printed in the plane of ``frame`` (local x, y; z is the plane normal):
    square (i, j) is ``white`` when i + j is even, counting from the frame origin."""

    frame: Pose
    square_mm: float
    white: str = "paper_white"
    black: str = "ink_black"


@dataclass(frozen=True)
class Material:
    spectrum: str  # key of spectra.SPECTRA; ignored where a checker prints over it
    kd: float = 1.0
    ks: float = 0.0
    roughness: float = 0.5
    f0: float = 0.04
    checker: Checker | None = None


@dataclass
class SceneObject:
    name: str
    vertices: np.ndarray  # (n, 3) float, platform frame, mm
    triangles: np.ndarray  # (m, 3) int
    material: Material
    leaf_id: int = -1  # >= 0 for plant leaves
    is_plant: bool = False
    vertex_normals: np.ndarray | None = None

    def area_mm2(self) -> float:
        v = self.vertices[self.triangles]
        return float(
            0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        )

    def plane_normal(self) -> np.ndarray:
        """Unit normal of the area-weighted least-squares plane through the mesh, pointing up."""
        v = self.vertices[self.triangles]
        cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        centres = v.mean(axis=1)
        mean = (centres * area[:, None]).sum(0) / area.sum()
        d = (centres - mean) * np.sqrt(area)[:, None]
        n = np.linalg.svd(d, full_matrices=False)[2][-1]
        return n if n[2] >= 0 else -n


@dataclass
class Scene:
    objects: list[SceneObject] = field(default_factory=list)
    gauge_corners: dict[str, np.ndarray] = field(
        default_factory=dict
    )  # plane -> (n, 3) platform mm
    gauge_corner_ids: dict[str, np.ndarray] = field(default_factory=dict)  # plane -> (n, 2) (i, j)

    def add(self, obj: SceneObject) -> SceneObject:
        self.objects.append(obj)
        return obj

    def spectra_names(self) -> list[str]:
        names: list[str] = []
        for o in self.objects:
            m = o.material
            for n in [m.checker.white, m.checker.black] if m.checker else [m.spectrum]:
                if n not in names:
                    names.append(n)
        return names

    def leaves(self) -> list[SceneObject]:
        return sorted((o for o in self.objects if o.leaf_id >= 0), key=lambda o: o.leaf_id)

    def leaf_truth(self) -> list[dict[str, float]]:
        """True area (cm^2) and inclination (degrees between the leaf plane's normal and
        vertical) of every leaf."""
        out = []
        for leaf in self.leaves():
            n = leaf.plane_normal()
            out.append(
                {
                    "leaf_id": leaf.leaf_id,
                    "area_cm2": leaf.area_mm2() / 100.0,
                    "inclination_deg": float(np.degrees(np.arccos(np.clip(n[2], -1, 1)))),
                    "centroid_mm": leaf.vertices.mean(0).tolist(),
                }
            )
        return out


# ------------------------------------------------------------------------------ mesh helpers
def grid_mesh(
    fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    nu: int,
    nv: int,
    u_range: tuple[float, float] = (0.0, 1.0),
    v_range: tuple[float, float] = (0.0, 1.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated parametric surface ``fn(u, v) -> (..., 3)`` on an nu x nv grid."""
    u, v = np.meshgrid(np.linspace(*u_range, nu), np.linspace(*v_range, nv), indexing="ij")
    verts = fn(u, v).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return verts.astype(float), tris.astype(np.int32)


def box_mesh(lo: np.ndarray, hi: np.ndarray, top_subdiv: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box, triangles facing outward."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array(
        [
            [lo[0], lo[1], lo[2]],
            [hi[0], lo[1], lo[2]],
            [hi[0], hi[1], lo[2]],
            [lo[0], hi[1], lo[2]],
            [lo[0], lo[1], hi[2]],
            [hi[0], lo[1], hi[2]],
            [hi[0], hi[1], hi[2]],
            [lo[0], hi[1], hi[2]],
        ]
    )
    faces = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ],
        np.int32,
    )
    return corners, faces


def plane_mesh(
    x0: float, y0: float, x1: float, y1: float, z: float
) -> tuple[np.ndarray, np.ndarray]:
    verts = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return verts, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def cylinder_mesh(
    centre: np.ndarray, radius: float, z0: float, z1: float, n: int = 48, cap: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    def f(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        a = 2 * np.pi * v
        return np.stack(
            [centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), z0 + (z1 - z0) * u], -1
        )

    verts, tris = grid_mesh(f, 2, n + 1)
    if cap:
        ring = np.arange(n + 1) + (n + 1)  # top ring
        c = len(verts)
        verts = np.vstack([verts, [[centre[0], centre[1], z1]]])
        cap_tris = np.stack([np.full(n, c), ring[:-1], ring[1:]], -1)
        tris = np.vstack([tris, cap_tris.astype(np.int32)])
    return verts, tris


def hemisphere_mesh(
    centre: np.ndarray, radius: float, n_lat: int = 40, n_lon: int = 96
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper hemisphere; returns vertices, triangles and exact vertex normals."""

    def f(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        el = u * np.pi / 2  # 0 at the equator, pi/2 at the pole
        az = v * 2 * np.pi
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)

    unit, tris = grid_mesh(f, n_lat, n_lon)
    return centre + radius * unit, tris, unit


# ------------------------------------------------------------------------------ scenes
PAPER = Material("paper_white", kd=1.0, ks=0.02, roughness=0.7)
CLOTH = Material("black_cloth", kd=1.0, ks=0.0, roughness=0.9)
PLATFORM = Material("platform", kd=1.0, ks=0.01, roughness=0.8)
TEFLON = Material("ptfe", kd=1.0, ks=0.03, roughness=0.6)
LEAF = Material("leaf", kd=1.0, ks=0.06, roughness=0.35)


def gauge_scene(
    origin_mm: tuple[float, float, float] = (53.0, 20.0, 0.0),
    board_mm: float = 3.0,
    with_platform: bool = True,
) -> Scene:
    """The reference gauge (000_..., section 2.1.3 and Fig. 2): lower plane 200 x 200 mm, a
    100 x 100 x 50 mm cuboid centred on it, 10 mm chessboard on both planes.

    ``origin_mm`` is the lower plane's (x-min, y-min) corner on the platform; the lower plane's
    surface is ``board_mm`` above the platform. The gauge's inner chessboard corners are stored
    in ``scene.gauge_corners`` (lower plane: 19 x 19 grid less those under the cuboid; upper
    plane: the 9 x 9 inner corners).
    """
    o = np.asarray(origin_mm, float)
    scene = Scene()
    z_low = o[2] + board_mm
    z_up = z_low + 50.0
    if with_platform:
        scene.add(
            SceneObject(
                "platform",
                *plane_mesh(o[0] - 600, o[1] - 600, o[0] + 800, o[1] + 800, o[2]),
                PLATFORM,
            )
        )
    low_frame = Pose(np.eye(3), np.array([o[0], o[1], z_low]))
    up_frame = Pose(np.eye(3), np.array([o[0] + 50.0, o[1] + 50.0, z_up]))
    lower = Material(
        "paper_white", kd=1.0, ks=0.02, roughness=0.7, checker=Checker(low_frame, 10.0)
    )
    upper = Material("paper_white", kd=1.0, ks=0.02, roughness=0.7, checker=Checker(up_frame, 10.0))
    scene.add(SceneObject("gauge_lower", *box_mesh(o + [0, 0, 0], o + [200, 200, board_mm]), lower))
    cub_v, cub_t = box_mesh(o + [50, 50, board_mm], o + [150, 150, board_mm + 50.0])
    # split the cuboid: the top face carries the upper chessboard, the sides are plain paper
    top = np.array([[4, 5, 6], [4, 6, 7]], np.int32)
    sides = np.array([t for t in cub_t.tolist() if t not in top.tolist()], np.int32)
    scene.add(SceneObject("gauge_upper", cub_v, top, upper))
    scene.add(SceneObject("gauge_sides", cub_v, sides, PAPER))

    ij = np.array(
        [(i, j) for i in range(1, 20) for j in range(1, 20) if not (5 <= i <= 15 and 5 <= j <= 15)]
    )
    scene.gauge_corners["lower"] = np.column_stack(
        [o[0] + 10.0 * ij[:, 0], o[1] + 10.0 * ij[:, 1], np.full(len(ij), z_low)]
    )
    scene.gauge_corner_ids["lower"] = ij
    ij_up = np.array([(i, j) for i in range(1, 10) for j in range(1, 10)])
    scene.gauge_corners["upper"] = np.column_stack(
        [o[0] + 50 + 10.0 * ij_up[:, 0], o[1] + 50 + 10.0 * ij_up[:, 1], np.full(len(ij_up), z_up)]
    )
    scene.gauge_corner_ids["upper"] = ij_up
    return scene


def leaf_mesh(
    length: float, width: float, curvature: float, n_s: int = 40, n_w: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    """An elliptic blade in its local frame: midrib along +x from the base (0, 0, 0), width
    along y, cupped by ``curvature`` mm at the margins (z down)."""

    def f(s: np.ndarray, w: np.ndarray) -> np.ndarray:
        x = s * length
        half = 0.5 * width * np.sqrt(np.clip(1.0 - (2.0 * s - 1.0) ** 2, 0.0, 1.0))
        y = w * half
        z = -curvature * (w**2) * np.sin(np.pi * s) ** 0.5
        return np.stack([x, y, z], -1)

    verts, tris = grid_mesh(f, n_s, n_w, (0.0, 1.0), (-1.0, 1.0))
    return verts, tris


def plant_scene(
    centre_mm: tuple[float, float, float],
    leaves: int = 3,
    seed: int = 0,
    leaf_length_mm: tuple[float, float] = (60.0, 90.0),
    leaf_width_mm: tuple[float, float] = (35.0, 50.0),
    inclination_deg: tuple[float, float] = (15.0, 55.0),
    curvature_mm: float = 4.0,
    height_mm: float = 120.0,
    pot_diameter_mm: float = 90.0,
    with_platform: bool = True,
) -> Scene:
    """A potted plant: a pot with soil, a stem, and ``leaves`` blades spread around it.

    Leaves radiate from the stem at evenly spaced azimuths (with jitter), each tilted up by its
    inclination; their true area and inclination are in :meth:`Scene.leaf_truth`.
    """
    rng = np.random.default_rng(seed)
    c = np.asarray(centre_mm, float)
    scene = Scene()
    if with_platform:
        # the station base under black cloth, large enough to fill the depth sensor's view
        scene.add(
            SceneObject(
                "platform", *plane_mesh(c[0] - 700, c[1] - 700, c[0] + 700, c[1] + 700, c[2]), CLOTH
            )
        )
    pot_h = 0.45 * height_mm
    r = pot_diameter_mm / 2
    pv, pt = cylinder_mesh(c, r, c[2], c[2] + pot_h, cap=False)
    scene.add(SceneObject("pot", pv, pt, Material("pot", ks=0.03, roughness=0.5)))
    sv, st = cylinder_mesh(c, r * 0.97, c[2], c[2] + pot_h - 8.0, cap=True)
    scene.add(SceneObject("soil", sv, st, Material("soil", roughness=0.9)))
    stem_top = c[2] + height_mm
    stv, stt = cylinder_mesh(c, 2.5, c[2] + pot_h - 8.0, stem_top, n=12)
    scene.add(
        SceneObject("stem", stv, stt, Material("leaf", ks=0.02, roughness=0.5), is_plant=True)
    )
    az0 = rng.uniform(0, 360)
    for k in range(leaves):
        length = rng.uniform(*leaf_length_mm)
        width = rng.uniform(*leaf_width_mm)
        incl = rng.uniform(*inclination_deg)
        az = az0 + 360.0 * k / leaves + rng.uniform(-12, 12)
        lv, lt = leaf_mesh(length, width, curvature_mm)
        base_height = stem_top - 6.0 - 14.0 * k / max(1, leaves - 1) * 2
        # tilt about the local y axis (midrib rises by ``incl``), then turn to the azimuth
        pose = Pose.from_euler_deg((c[0], c[1], base_height), (0.0, -incl, az), order="xyz")
        offset = np.array([4.0, 0.0, 0.0])
        verts = pose.apply(lv + offset)
        scene.add(SceneObject(f"leaf{k}", verts, lt, LEAF, leaf_id=k, is_plant=True))
    return scene


def hemisphere_scene(
    rig_origin_mm: tuple[float, float, float],
    count: int = 4,
    diameter_mm: float = 100.0,
    spacing_mm: float | None = None,
    with_board: bool = True,
) -> Scene:
    """Teflon hemisphere references (001_..., Experimental setup) on a black board, in a row of
    ``count`` (2 x 2 for four), their flat faces down on the board at ``rig_origin_mm``."""
    o = np.asarray(rig_origin_mm, float)
    scene = Scene()
    r = diameter_mm / 2
    spacing = spacing_mm or diameter_mm * 1.25
    cols = int(np.ceil(np.sqrt(count)))
    rows = int(np.ceil(count / cols))
    if with_board:
        w, h = cols * spacing, rows * spacing
        scene.add(
            SceneObject(
                "rig_board",
                *plane_mesh(o[0] - w / 2, o[1] - h / 2, o[0] + w / 2, o[1] + h / 2, o[2]),
                CLOTH,
            )
        )
    for k in range(count):
        i, j = divmod(k, cols)
        centre = o + [(j - (cols - 1) / 2) * spacing, (i - (rows - 1) / 2) * spacing, 0.0]
        v, t, n = hemisphere_mesh(centre, r)
        scene.add(SceneObject(f"hemisphere{k}", v, t, TEFLON, vertex_normals=n))
    return scene


def white_panel_scene(
    centre_mm: tuple[float, float, float], size_mm: float = 900.0, thickness_mm: float = 5.0
) -> Scene:
    """A flat sintered-PTFE white reference panel (the white reference of ``calibrate white``) lying
    on the platform, large enough to fill the line camera's view at every stage position."""
    c = np.asarray(centre_mm, float)
    h = size_mm / 2
    scene = Scene()
    scene.add(
        SceneObject(
            "white_panel",
            *plane_mesh(c[0] - h, c[1] - h, c[0] + h, c[1] + h, c[2] + thickness_mm),
            TEFLON,
        )
    )
    return scene


def merge(*scenes: Scene) -> Scene:
    out = Scene()
    for s in scenes:
        out.objects.extend(s.objects)
        out.gauge_corners.update(s.gauge_corners)
        out.gauge_corner_ids.update(s.gauge_corner_ids)
    return out


def spectrum(name: str, wl_nm: np.ndarray) -> np.ndarray:
    return SPECTRA[name](wl_nm)
