"""Test helper: a leaf mesh (the generator's blade, or any mesh) seen by a pinhole depth camera,
ray-cast exactly (Open3D), with optional depth noise; the true one-sided area is the mesh's."""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.geometry import Pose
from drivers.sim.plants import blade_mesh


def blade(
    length: float = 80.0,
    width: float = 45.0,
    cupping: float = 0.0,
    arch: float = 0.0,
    inclination_deg: float = 0.0,
    azimuth_deg: float = 0.0,
    centre=(0.0, 0.0, 700.0),
) -> tuple[np.ndarray, np.ndarray]:
    """A blade in the depth camera's frame (camera at the origin looking along +Z, so the
    blade's face turns to -Z): midrib centred on ``centre``, tilted by ``inclination_deg``."""
    v, t = blade_mesh(length, width, cupping, arch, n_s=120, n_w=72)
    v = v - np.array([0.5 * length, 0.0, 0.0])
    pose = Pose.from_euler_deg(tuple(centre), (180.0, -inclination_deg, azimuth_deg), order="xyz")
    return pose.apply(v), t


def mesh_area(v: np.ndarray, t: np.ndarray) -> float:
    return float(
        0.5
        * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum()
    )


def render(
    meshes: list[tuple[np.ndarray, np.ndarray]],
    fx: float = 274.0,
    size: int = 160,
    noise_mm: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(points (H, W, 3) NaN where no hit, object id per pixel (-1: none)) for ``meshes`` seen by
    a ``size`` x ``size`` camera of focal length ``fx`` px; noise along the rays."""
    import open3d as o3d

    tensor: Any = o3d.core.Tensor
    scene = o3d.t.geometry.RaycastingScene()
    for v, t in meshes:
        scene.add_triangles(tensor(v.astype(np.float32)), tensor(t.astype(np.uint32)))
    c = (size - 1) / 2.0
    rr, cc = np.mgrid[0:size, 0:size].astype(float)
    dirs = np.stack([(cc - c) / fx, (rr - c) / fx, np.ones_like(rr)], -1)
    rays = np.concatenate([np.zeros_like(dirs), dirs], -1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(tensor(rays))
    tt = hit["t_hit"].numpy().reshape(size, size).astype(float)
    ids = hit["geometry_ids"].numpy().reshape(size, size).astype(np.int64)
    ok = np.isfinite(tt)
    if noise_mm:
        tt = tt + np.random.default_rng(seed).normal(0.0, noise_mm, tt.shape)
    pts = np.where(ok[..., None], dirs * tt[..., None], np.nan)
    return pts, np.where(ok, ids, -1)
