"""Lamp positions from the reference hemispheres' shading (001_...'s
"Experimental setup": PTFE hemispheres of known diameter on the reference rig).

A station that knows its hemispheres' geometry can measure where its lamps are instead of taping
them. Each hemisphere is found in the depth image (the points standing off the rig's board,
grouped, and a sphere of the known radius fitted to them: centre ``c``), so every pixel of the
spectral image that sees it has a known surface point ``P`` and normal ``N = (P - c) / r``. PTFE
is close to Lambertian (the simulator's PTFE has a 3 % specular lobe of roughness 0.6, real
sintered PTFE little more), so under a point lamp at ``L`` the image is

    I(P) = a * max(0, N . (L - P)) / |L - P|^3          (irradiance cos_i / d^2, 001_... Eq. 1)

with one scale ``a`` per rig position (lamp power, albedo, exposure). The brightest point's
normal points at the lamp, the terminator bounds its direction, and the inverse-square fall-off
across the hemispheres and rig positions gives its distance; ``L`` and the scales are fitted by
least squares (soft-L1 loss: a shadow cast by a neighbouring hemisphere does not pull). The
specular highlight the issue names is too weak on PTFE to locate (a broad lobe of a few per
cent); the diffuse shading is the stronger signal of the same geometry.

Frames: everything is in the depth sensor's frame; the spectral camera's pose in it is given
(:func:`fit_lamp` holds it). The lamp is very sensitive to it (a camera 0.1 mm off moves the lamp
~2 mm), so ``calibrate lamps`` fits the pose with the lamp (:mod:`calibration.lamp_pose`), starting
from the registration camera model; :func:`fit_lamp` stays for a known pose (the ceiling of the
benchmark) and for the synthetic checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from drivers.geometry import PinholeIntrinsics, Pose

from .model import CalibrationError


@dataclass
class Sphere:
    centre: np.ndarray  # depth frame, mm
    radius: float
    rms_mm: float
    pixels: int
    board_normal: np.ndarray | None = (
        None  # unit normal of the board it stands on, toward the camera
    )


def find_spheres(
    depth_mm: np.ndarray, intr: PinholeIntrinsics, radius_mm: float, min_pixels: int = 150
) -> list[Sphere]:
    """Hemispheres of ``radius_mm`` on a flat board, in a depth image: the board plane is the
    robust plane fit of all points, the hemispheres the connected groups more than a third of a
    radius off it, each fitted with a sphere of the known radius."""
    pts = intr.unproject(depth_mm)
    ok = np.isfinite(depth_mm) & (depth_mm > 0)
    p = pts[ok]
    if len(p) < 100:
        raise CalibrationError("the depth image has fewer than 100 valid pixels")
    # the board: iteratively re-weighted plane fit (the hemispheres are a minority of the points)
    w = np.ones(len(p))
    n, d0 = np.array([0.0, 0.0, 1.0]), 0.0
    for _ in range(8):
        c = (w[:, None] * p).sum(0) / w.sum()
        n = np.linalg.svd((p - c) * np.sqrt(w)[:, None], full_matrices=False)[2][-1]
        d0 = float(n @ c)
        r = np.abs(p @ n - d0)
        s = 1.4826 * np.median(r) + 0.5
        w = (r < 3 * s).astype(float)
    if n[2] > 0:  # normal toward the camera (camera at the origin, looking along +z)
        n, d0 = -n, -d0
    height = np.full(depth_mm.shape, np.nan)
    height[ok] = p @ n - d0
    blobs, count = ndimage.label(np.nan_to_num(height, nan=0.0) > radius_mm / 3)
    out = []
    for k in range(1, count + 1):
        m = blobs == k
        if m.sum() < min_pixels:
            continue
        q = pts[m]
        start = q.mean(0) - n * (radius_mm * 0.5)  # the centre lies below the visible cap

        def resid(x: np.ndarray, q: np.ndarray = q) -> np.ndarray:
            return np.linalg.norm(q - x, axis=1) - radius_mm

        sol = least_squares(resid, start, loss="soft_l1", f_scale=1.0)
        # refit on every valid point of this hemisphere down to a tenth of a radius off the board
        # (the blob's third-of-a-radius cut keeps only the cap: lateral centre scatter 0.059 ->
        # 0.032 mm on the realistic sim, 20 frames; the concave foot, where flying pixels and
        # multipath sit, stays out)
        near = (np.linalg.norm(p - sol.x, axis=1) < radius_mm + 10.0) & (
            (p - sol.x) @ n > 0.1 * radius_mm
        )
        if near.sum() >= min_pixels:
            q = p[near]
            sol = least_squares(resid, sol.x, args=(q,), loss="soft_l1", f_scale=1.0)
        res = resid(sol.x, q)
        out.append(Sphere(sol.x, radius_mm, float(np.sqrt(np.mean(res**2))), int(len(q)), n.copy()))
    if len(out) >= 3:
        # the hemispheres stand on the board, so their centres lie in its plane: the plane through
        # them is the better board normal (the depth's plane fit of the black board came out 1-1.4 deg
        # off on the realistic sim; through the centres ~0.1 deg), which the joint fit's equator
        # outline needs (calibration.lamp_pose)
        cen = np.stack([s.centre for s in out])
        nc = np.linalg.svd(cen - cen.mean(0), full_matrices=False)[2][-1]
        nc = nc if nc @ n > 0 else -nc
        if nc @ n > np.cos(np.radians(10.0)):  # not a row of spheres (a degenerate plane)
            for sph in out:
                sph.board_normal = nc.copy()
    return out


@dataclass
class ShadingSamples:
    points: np.ndarray  # (n, 3) depth frame
    normals: np.ndarray  # (n, 3)
    intensity: np.ndarray  # (n,) linear signal (DN above dark per ms)
    group: np.ndarray  # (n,) rig position index


def sphere_samples(
    image: np.ndarray,
    cam_intr: PinholeIntrinsics,
    cam_pose: Pose,
    spheres: list[Sphere],
    group: int,
    max_signal: float | None = None,
    min_cos_view: float = 0.35,
) -> ShadingSamples:
    """Pixels of the linear ``image`` (camera ``cam_intr``, pose ``cam_pose``: camera -> depth
    frame) that see a sphere: ray-sphere intersection gives ``P`` and ``N``; pixels near a
    silhouette (``N . view < min_cos_view``), behind another sphere or at ``max_signal`` and
    above (saturated) are left out."""
    h, w = image.shape[:2]
    cols, rows = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = cam_intr.rays_at(cols, rows).reshape(-1, 3)
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    d = d @ cam_pose.rotation.T
    o = cam_pose.translation
    best_t = np.full(len(d), np.inf)
    best_k = np.full(len(d), -1)
    for k, s in enumerate(spheres):
        oc = o - s.centre
        b = d @ oc
        disc = b * b - (oc @ oc - s.radius**2)
        t = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        closer = np.isfinite(t) & (t > 0) & (t < best_t)
        best_t[closer], best_k[closer] = t[closer], k
    sel = best_k >= 0
    idx = np.flatnonzero(sel)
    p = o + d[idx] * best_t[idx, None]
    cen = np.stack([spheres[k].centre for k in best_k[idx]])
    nrm = (p - cen) / np.array([spheres[k].radius for k in best_k[idx]])[:, None]
    cos_view = -np.einsum("ij,ij->i", nrm, d[idx])
    val = np.asarray(image, float).reshape(-1)[idx]
    keep = (cos_view > min_cos_view) & np.isfinite(val)
    if max_signal is not None:
        keep &= val < max_signal
    return ShadingSamples(p[keep], nrm[keep], val[keep], np.full(int(keep.sum()), group))


def _model(lamp: np.ndarray, s: ShadingSamples) -> np.ndarray:
    v = lamp - s.points
    dist = np.linalg.norm(v, axis=1)
    return np.clip(np.einsum("ij,ij->i", s.normals, v), 0, None) / dist**3


@dataclass
class LampFit:
    position: np.ndarray  # depth frame, mm
    scales: np.ndarray  # per group
    rms_relative: float  # residual RMS / mean signal
    samples: int
    # standard uncertainty (mm, per axis) from the fit's covariance, clustered by hemisphere (one
    # hemisphere's pixels share its errors: its centre and radius from the depth, its shading)
    position_sigma_mm: np.ndarray | None = None


HEMISPHERE_CELL_MM = 100.0  # samples of one rig position within one such cell: one cluster


def hemisphere_clusters(s: ShadingSamples) -> np.ndarray:
    """A label per sample: its rig position and the ``HEMISPHERE_CELL_MM`` cell its point lies in
    (a cell the size of a reference hemisphere, so about one hemisphere per label)."""
    cell = np.floor(np.asarray(s.points, float) / HEMISPHERE_CELL_MM).astype(np.int64)
    keys = np.column_stack([np.asarray(s.group, np.int64), cell])
    return np.unique(keys, axis=0, return_inverse=True)[1].ravel()


def fit_lamp(samples: list[ShadingSamples], start: np.ndarray) -> LampFit:
    """Least-squares lamp position (depth frame) from shading samples of one lamp (see the module
    docstring); ``start`` is the nominal position in the same frame."""
    s = ShadingSamples(
        np.concatenate([x.points for x in samples]),
        np.concatenate([x.normals for x in samples]),
        np.concatenate([x.intensity for x in samples]),
        np.concatenate([x.group for x in samples]),
    )
    if len(s.intensity) < 50:
        raise CalibrationError(f"{len(s.intensity)} hemisphere pixels; at least 50 are needed")
    groups, gi = np.unique(s.group, return_inverse=True)
    norm = float(np.median(s.intensity[s.intensity > 0])) if (s.intensity > 0).any() else 1.0
    y = s.intensity / norm
    keep = np.ones(len(y), bool)

    def scales_for(lamp: np.ndarray, k: np.ndarray) -> np.ndarray:
        m = _model(lamp, s) * k
        num = np.bincount(gi, m * y, len(groups))
        den = np.bincount(gi, m * m, len(groups)) + 1e-30
        return num / den

    def resid(
        lamp: np.ndarray, k: np.ndarray
    ) -> np.ndarray:  # scales in closed form (variable projection)
        return (scales_for(lamp, k)[gi] * _model(lamp, s) - y)[k]

    x = np.asarray(start, float)
    for _ in range(4):
        # pixels that see the board past a silhouette, or a shadow cast by a neighbouring
        # hemisphere, read near zero where the model says lit: cut at 4 robust sigmas and refit
        x = least_squares(resid, x, args=(keep,), loss="soft_l1", f_scale=0.05, x_scale=100.0).x
        full = scales_for(x, keep)[gi] * _model(x, s) - y
        sigma = 1.4826 * np.median(np.abs(full[keep])) + 1e-9
        new = np.abs(full) < 4 * sigma
        if (new == keep).all():
            break
        keep = new
    r = resid(x, keep)
    from .fit import covariance_at

    cov = covariance_at(
        lambda z: resid(z, keep), x, clusters=hemisphere_clusters(s)[keep], x_scale=100.0
    )
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) if np.isfinite(cov).all() else None
    return LampFit(
        x,
        scales_for(x, keep) * norm,
        float(np.sqrt(np.mean(r**2)) / max(np.mean(y[keep]), 1e-12)),
        int(keep.sum()),
        sd,
    )
