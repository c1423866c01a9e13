"""Simulated snapshot/RGB-D pairs with the true registration, for tests and benchmarks only.

The simulation knows both cameras' poses and intrinsics (:mod:`.truth`), so
for every colour pixel with depth it knows where the 3-D point lands in the snapshot image: the
true fixed -> moving mapping. A point hidden from the snapshot camera (parallax occlusion) has no
true correspondence and is marked NaN. Product code never uses this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.base import DepthFrame, SnapshotFrame

from .devices import NoiseBank, sensor_dn
from .world import SimWorld


@dataclass
class SimPair:
    angle_deg: float
    rgbd: DepthFrame
    spectral: SnapshotFrame
    true_mapping: (
        np.ndarray
    )  # (H, W, 2) snapshot (col, row) per colour pixel; NaN: no correspondence
    plant_mask: np.ndarray  # (H, W) truth plant pixels of the colour image
    visible: np.ndarray  # (H, W) the point is seen by the snapshot camera (in frame, not occluded)
    projected_mapping: np.ndarray | None = (
        None  # like true_mapping but occluded points too (where they project)
    )


def true_mapping(
    world: SimWorld, t: float, tol_mm: float = 1.5
) -> tuple[np.ndarray, dict, np.ndarray, np.ndarray]:
    """(mapping, colour depth render, visible, projected) at time ``t`` from the config's camera
    truth; ``projected`` maps occluded points too (to where they project)."""
    truth = world.truth
    pd, ps = truth.depth_pose, truth.snapshot_pose
    intr_d, intr_s = truth.depth_intrinsics, truth.snapshot_intrinsics
    if ps is None or intr_s is None:
        raise ValueError(
            "true_mapping: the station has no snapshot camera (devices.snapshot_camera is not set)"
        )
    ren = world.depth_render(pd, intr_d, t)
    pts_cam = intr_d.unproject(ren["depth_mm"])  # NaN where no hit
    pts_s = ps.inverse().apply(pd.apply(pts_cam.reshape(-1, 3))).reshape(pts_cam.shape)
    uv = intr_s.project(pts_s)
    z = pts_s[..., 2]
    inside = (
        np.isfinite(uv).all(-1)
        & (z > 0)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= intr_s.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= intr_s.height - 0.5)
    )
    # occlusion: the snapshot camera's own depth at that pixel must be the point's depth
    zs = world.depth_render(ps, intr_s, t)["depth_mm"]
    c = np.clip(np.rint(np.nan_to_num(uv[..., 0])), 0, intr_s.width - 1).astype(int)
    r = np.clip(np.rint(np.nan_to_num(uv[..., 1])), 0, intr_s.height - 1).astype(int)
    # the nearest of the 3x3 neighbours: at an edge the point may sit between two pixels
    best = np.full(z.shape, np.inf)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            zz = zs[np.clip(r + dr, 0, intr_s.height - 1), np.clip(c + dc, 0, intr_s.width - 1)]
            best = np.minimum(best, np.abs(np.nan_to_num(zz, nan=np.inf) - z))
    visible = inside & (best <= tol_mm)
    mapping = np.where(visible[..., None], uv, np.nan).astype(np.float32)
    projected = np.where(inside[..., None], uv, np.nan).astype(np.float32)
    return mapping, ren, visible, projected


def simulate_pair(
    world: SimWorld, angle_deg: float = 0.0, noise: bool = True, seed: int = 0
) -> SimPair:
    """Render one view with the holder at ``angle_deg``: colour + registered depth (with the
    RGB-D sensor's noise model), snapshot cube (shot/read noise, dark offset) and the truth."""
    from drivers.sim.devices import SimSnapshotCamera

    cfg = world.config
    for lamp in world.lamps.values():
        lamp.on = True
    if world.rotation is not None:
        # the holder rests since its last segment began; move from there and image on arrival
        t = world.rotation.move_abs(world.rotation.segments[-1].t0, angle_deg)
    else:
        t = 0.0
    d, s = cfg.devices.depth, cfg.devices.snapshot_camera
    if getattr(s, "kind", None) != "sim":
        raise ValueError(
            f"simulate_pair: devices.snapshot_camera must be a simulated camera (kind: sim), "
            f"not {getattr(s, 'kind', type(s).__name__)!r}"
        )
    intr_d = (
        world.truth.depth_intrinsics
    )  # the RGB-D's lens: renders the colour, reported with the frame
    mapping, ren, visible, projected = true_mapping(world, t)
    color = world.rgb_render(world.truth.depth_pose, intr_d, t, exposure_ms=10.0)
    rng = np.random.default_rng(seed)
    z = ren["depth_mm"]
    if noise:
        if getattr(d, "kind", None) not in ("sim_tof", "sim_rgbd"):
            raise ValueError(
                f"simulate_pair: devices.depth has no noise model (a simulated sensor's "
                f"noise_mm_at_700), it is {getattr(d, 'kind', type(d).__name__)!r}"
            )
        sigma = d.noise_mm_at_700 * (np.nan_to_num(z, nan=700.0) / 700.0) ** 2
        z = z + sigma * rng.standard_normal(z.shape)
    z = np.where((z >= d.min_range_mm) & (z <= d.max_range_mm), z, np.nan).astype(np.float32)
    cam = SimSnapshotCamera("snapshot_camera", s, world)
    expected = cam.expected(t, s.integration_ms)
    if noise:
        cube, _ = sensor_dn(
            expected, NoiseBank(rng, 1 << 20), s.dark_dn, s.read_noise_dn, cam.max_dn
        )
    else:
        cube = np.clip(np.rint(expected + s.dark_dn), 0, cam.max_dn).astype(np.uint16)
    rgbd = DepthFrame(z, intr_d, 0, color=color)
    spectral = SnapshotFrame(cube, cam.wavelengths_nm, cam.intrinsics, 0, s.integration_ms)
    return SimPair(float(angle_deg), rgbd, spectral, mapping, ren["plant_mask"], visible, projected)
