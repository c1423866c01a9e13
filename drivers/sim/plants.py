"""Procedurally generated plants: every plant id gets its own plant and its own sensor noise.

A plant id and the simulation seed give one 32-bit plant seed (:func:`plant_seed`); from it
:func:`draw_plant` draws the plant's shape (leaf count, blade length and width, inclination,
cupping across the blade and arching along the midrib, how tightly the leaves crowd one side so
that they overlap, pot height, stem length) and each leaf's biochemistry (PROSPECT-D,
:mod:`.leaf_optics`), and :func:`plant_scene` builds its meshes. The ranges are wider than the
single default plant (drivers/sim/scene.py ``plant_scene``) that the calibration and most tests
use, so a benchmark over generated plants scores the station on plants it was not tuned on.

Leaves do not pass through each other: a drawn leaf whose blade crosses, or comes within
:data:`LEAF_CLEARANCE_MM` of, a leaf drawn before it is drawn again (its inclination, azimuth
jitter, base height and arch; up to :data:`REDRAWS` times, then it is left out). Without this,
about one leaf pair in three interpenetrated on the crowded plants, and the visible surface ran
on without a step from one leaf into the other, which no real plant shows and no depth-based
segmentation can split (the leaf-area figure measured that, not the station).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.geometry import Pose

from .leaf_optics import LeafBiochemistry, draw_plant as draw_biochemistry, spectrum_name
from .scene import CLOTH, Material, Scene, SceneObject, cylinder_mesh, grid_mesh, plane_mesh


def plant_seed(seed: int, plant_id: str) -> int:
    """A stable 32-bit seed for ``plant_id`` under the simulation seed (CRC-32, not Python's
    per-process string hash)."""
    return zlib.crc32(f"{int(seed)}:{plant_id}".encode())


@dataclass(frozen=True)
class LeafDraw:
    length_mm: float
    width_mm: float
    inclination_deg: float
    azimuth_deg: float
    cupping_mm: float  # sag of the margins across the blade
    arch_mm: float  # droop of the tip below the straight midrib
    base_height_mm: float  # above the platform
    biochemistry: LeafBiochemistry


@dataclass(frozen=True)
class PlantDraw:
    seed: int
    pot_height_mm: float
    pot_diameter_mm: float
    stem_top_mm: float
    leaves: tuple[LeafDraw, ...] = field(default_factory=tuple)


LEAF_CLEARANCE_MM = 1.0  # closest two blades may come: a few leaf thicknesses (0.2-0.3 mm each)
REDRAWS = 12


def draw_plant(seed: int, leaves: tuple[int, int] = (3, 6)) -> PlantDraw:
    """One plant's shape and biochemistry from ``seed``; no two leaves intersect (see the
    module's docstring)."""
    rng = np.random.default_rng([seed, 1])
    n = int(rng.integers(leaves[0], leaves[1] + 1))
    pot_h = float(rng.uniform(35.0, 80.0))
    pot_d = float(rng.uniform(75.0, 100.0))
    stem_top = pot_h + float(rng.uniform(30.0, 75.0))
    # crowding: the leaves spread over this sector; the narrower, the more neighbours overlap
    sector = float(rng.uniform(220.0, 360.0))
    az0 = float(rng.uniform(0.0, 360.0))
    bio = draw_biochemistry(np.random.default_rng([seed, 2]), n)
    out: list[LeafDraw] = []
    placed: list[tuple[np.ndarray, np.ndarray]] = []
    for k in range(n):
        length = float(rng.uniform(45.0, 100.0))
        width = float(length * rng.uniform(0.40, 0.70))
        pose_draws = [
            rng.uniform(5.0, 65.0),
            rng.uniform(-15.0, 15.0),
            rng.uniform(0.0, 8.0),
            rng.uniform(0.0, 0.15 * length),
            rng.uniform(0.0, 30.0),
        ]
        again = np.random.default_rng([seed, 3, k])
        for attempt in range(REDRAWS + 1):
            if (
                attempt
            ):  # a collision: draw where and how the blade sits again (same size, same leaf)
                pose_draws = [
                    again.uniform(5.0, 65.0),
                    again.uniform(-15.0, 15.0),
                    pose_draws[2],
                    again.uniform(0.0, 0.15 * length),
                    again.uniform(0.0, 30.0),
                ]
            incl, jitter, cup, arch, drop = (float(x) for x in pose_draws)
            leaf = LeafDraw(
                length_mm=length,
                width_mm=width,
                inclination_deg=incl,
                azimuth_deg=az0 + sector * k / n + jitter,
                cupping_mm=cup,
                arch_mm=arch,
                base_height_mm=stem_top - 4.0 - drop,
                biochemistry=bio[k],
            )
            mesh = leaf_mesh((0.0, 0.0, 0.0), leaf)
            if not any(blades_collide(mesh, other, LEAF_CLEARANCE_MM) for other in placed):
                out.append(leaf)
                placed.append(mesh)
                break
    return PlantDraw(seed, pot_h, pot_d, stem_top, tuple(out))


def leaf_mesh(
    centre_mm: tuple[float, float, float] | np.ndarray, leaf: LeafDraw
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of one drawn leaf on a plant centred at ``centre_mm``."""
    c = np.asarray(centre_mm, float)
    lv, lt = blade_mesh(leaf.length_mm, leaf.width_mm, leaf.cupping_mm, leaf.arch_mm)
    pose = Pose.from_euler_deg(
        (c[0], c[1], c[2] + leaf.base_height_mm),
        (0.0, -leaf.inclination_deg, leaf.azimuth_deg),
        order="xyz",
    )
    return pose.apply(lv + np.array([4.0, 0.0, 0.0])), lt


def blades_collide(
    a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], clearance_mm: float
) -> bool:
    """Whether two leaf meshes intersect (an edge of one crosses the other's triangles) or
    come closer than ``clearance_mm`` (vertex to surface, both ways)."""
    import open3d as o3d

    tensor: Any = o3d.core.Tensor  # its stubs do not take numpy arrays

    def scene(m: tuple[np.ndarray, np.ndarray]) -> Any:
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(tensor(m[0].astype(np.float32)), tensor(m[1].astype(np.uint32)))
        return rc

    for (va, ta), (vb, tb) in ((a, b), (b, a)):
        # quick reject: bounding boxes apart by more than the clearance
        if np.any(va.min(0) - clearance_mm > vb.max(0)) or np.any(
            vb.min(0) - clearance_mm > va.max(0)
        ):
            return False
        rc = scene((vb, tb))
        if float(rc.compute_distance(tensor(va.astype(np.float32))).numpy().min()) < clearance_mm:
            return True
        e = np.concatenate([ta[:, [0, 1]], ta[:, [1, 2]], ta[:, [2, 0]]])
        rays = np.hstack([va[e[:, 0]], va[e[:, 1]] - va[e[:, 0]]]).astype(np.float32)
        t = rc.cast_rays(tensor(rays))["t_hit"].numpy()
        if np.any((t >= 0) & (t <= 1)):
            return True
    return False


def blade_mesh(
    length: float, width: float, cupping: float, arch: float, n_s: int = 40, n_w: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    """An elliptic blade in its local frame, midrib along +x from the base: margins sag by
    ``cupping`` (z down, quadratic across), the tip droops by ``arch`` (quadratic along)."""

    def f(s: np.ndarray, w: np.ndarray) -> np.ndarray:
        half = 0.5 * width * np.sqrt(np.clip(1.0 - (2.0 * s - 1.0) ** 2, 0.0, 1.0))
        z = -cupping * w**2 * np.sin(np.pi * s) ** 0.5 - arch * s**2
        return np.stack([s * length, w * half, z], -1)

    return grid_mesh(f, n_s, n_w, (0.0, 1.0), (-1.0, 1.0))


def plant_scene(
    centre_mm: tuple[float, float, float], draw: PlantDraw, with_platform: bool = True
) -> Scene:
    """The meshes of a drawn plant centred at ``centre_mm``: pot, soil, stem and leaves, each leaf
    with its own PROSPECT-D spectrum (``leaf_optics.parse_name(leaf.material.spectrum)`` gives its
    biochemistry back to a scorer)."""
    c = np.asarray(centre_mm, float)
    scene = Scene()
    if with_platform:
        scene.add(
            SceneObject(
                "platform", *plane_mesh(c[0] - 700, c[1] - 700, c[0] + 700, c[1] + 700, c[2]), CLOTH
            )
        )
    r = draw.pot_diameter_mm / 2
    scene.add(
        SceneObject(
            "pot",
            *cylinder_mesh(c, r, c[2], c[2] + draw.pot_height_mm, cap=False),
            Material("pot", ks=0.03, roughness=0.5),
        )
    )
    scene.add(
        SceneObject(
            "soil",
            *cylinder_mesh(c, r * 0.97, c[2], c[2] + draw.pot_height_mm - 8.0, cap=True),
            Material("soil", roughness=0.9),
        )
    )
    stem_bio = draw.leaves[0].biochemistry
    scene.add(
        SceneObject(
            "stem",
            *cylinder_mesh(c, 2.5, c[2] + draw.pot_height_mm - 8.0, c[2] + draw.stem_top_mm, n=12),
            Material(spectrum_name(stem_bio), ks=0.02, roughness=0.5),
            is_plant=True,
        )
    )
    for k, leaf in enumerate(draw.leaves):
        verts, lt = leaf_mesh(c, leaf)
        material = Material(spectrum_name(leaf.biochemistry), kd=1.0, ks=0.06, roughness=0.35)
        scene.add(SceneObject(f"leaf{k}", verts, lt, material, leaf_id=k, is_plant=True))
    return scene
