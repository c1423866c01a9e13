"""Shading samples of the reference hemispheres in a pushbroom scan, for the lamp fit of
:func:`calibration.lamps.fit_lamp`.

The hemispheres are found in the scan's depth frame (:func:`calibration.lamps.find_spheres`:
centre ``c`` and the board normal in the depth sensor's frame). Points ``P = c + r N`` on each
hemisphere's surface (a grid over the cap above ``min_elevation_deg``, so it needs no depth pixel
of its own) are projected into the scan by the gauge calibration's pushbroom model (000_...,
Eqs. 4-8: :meth:`calibration.model.PushbroomCalibration.project` gives the stage position ``p*``
at which the point crosses the line plane and its across-track pixel ``v``; the recorded line
positions give its line ``u``), and the scan is sampled bilinearly there. The lamps are fixed in
the station while the platform moves along Y, so each sample's point is placed where it was when
imaged: the depth-time station point moved by ``-(p* - p_d)`` along Y. Samples the line camera
sees obliquely (``N . view < min_cos_view``) or through another hemisphere are left out.
"""

from __future__ import annotations

import numpy as np

from .lamps import ShadingSamples, Sphere
from .model import CalibrationError, PushbroomCalibration

_Y = np.array([0.0, 1.0, 0.0])


def cap_points(
    sphere: Sphere, step_mm: float = 1.5, min_elevation_deg: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and unit normals (depth frame) on a square grid of ``step_mm`` over the
    hemisphere's cap, seen along its board normal, above ``min_elevation_deg`` from the board."""
    n = sphere.board_normal if sphere.board_normal is not None else np.array([0.0, 0.0, -1.0])
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    r = sphere.radius
    a = np.arange(-r, r + step_mm / 2, step_mm)
    aa, bb = np.meshgrid(a, a)
    rho2 = (aa**2 + bb**2).ravel() / r**2
    keep = rho2 < np.cos(np.radians(min_elevation_deg)) ** 2
    x, y = aa.ravel()[keep] / r, bb.ravel()[keep] / r
    z = np.sqrt(1.0 - rho2[keep])
    normals = x[:, None] * e1 + y[:, None] * e2 + z[:, None] * n
    return sphere.centre + r * normals, normals


def _sample_bilinear(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear sample of a 2-D ``image`` (NaN where a neighbour is NaN or outside)."""
    h, w = image.shape
    out = np.full(len(rows), np.nan)
    ok = (
        np.isfinite(rows)
        & np.isfinite(cols)
        & (rows >= 0)
        & (rows <= h - 1)
        & (cols >= 0)
        & (cols <= w - 1)
    )
    r, c = rows[ok], cols[ok]
    r0 = np.minimum(np.floor(r).astype(int), h - 2) if h > 1 else np.zeros(len(r), int)
    c0 = np.minimum(np.floor(c).astype(int), w - 2) if w > 1 else np.zeros(len(c), int)
    fr, fc = r - r0, c - c0
    r1, c1 = np.minimum(r0 + 1, h - 1), np.minimum(c0 + 1, w - 1)
    out[ok] = (
        (1 - fr) * (1 - fc) * image[r0, c0]
        + (1 - fr) * fc * image[r0, c1]
        + fr * (1 - fc) * image[r1, c0]
        + fr * fc * image[r1, c1]
    )
    return out


def pushbroom_sphere_samples(
    image: np.ndarray,
    line_positions_mm: np.ndarray,
    cal: PushbroomCalibration,
    depth_stage_position_mm: float,
    spheres: list[Sphere],
    group: int,
    step_mm: float = 1.5,
    min_elevation_deg: float = 10.0,
    min_cos_view: float = 0.35,
) -> ShadingSamples:
    """Shading samples (station frame, at imaging time) of ``spheres`` (depth frame) in one
    scan: ``image`` (lines, pixels) is the linear signal (DN above dark per ms, NaN where
    saturated), ``line_positions_mm`` the recorded stage position of each line."""
    if cal.depth_pose_station is None or cal.camera_pose_station is None:
        raise CalibrationError(
            "the pushbroom calibration lacks depth_pose_station or camera_pose_station "
            "(plantfuse calibrate gauge writes both)"
        )
    if not spheres:
        return ShadingSamples(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))
    dps = cal.depth_pose_station
    cam = np.asarray(cal.camera_pose_station.translation, float)
    caps = [cap_points(s, step_mm, min_elevation_deg) for s in spheres]
    owner = np.concatenate([np.full(len(p), k) for k, (p, _) in enumerate(caps)])
    p_depth = cal.depth_points(np.concatenate([p for p, _ in caps]))
    n_depth = np.concatenate([n for _, n in caps])
    p_star, v, _ = cal.project(p_depth, depth_stage_position_mm)
    u = cal.u_from_positions(p_star, line_positions_mm)
    shift = (p_star - depth_stage_position_mm)[:, None] * _Y
    p_img = dps.apply(p_depth) - shift
    n_st = n_depth @ dps.rotation.T
    view = cam - p_img
    dist = np.linalg.norm(view, axis=1)
    view /= dist[:, None]
    keep = np.einsum("ij,ij->i", n_st, view) > min_cos_view
    for k, s in enumerate(
        spheres
    ):  # the line of sight through another hemisphere (at imaging time)
        oc = p_img - (dps.apply(s.centre[None])[0] - shift)
        b = np.einsum("ij,ij->i", view, oc)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - s.radius**2)
        t = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        keep &= ~((owner != k) & np.isfinite(t) & (t > 0) & (t < dist))
    val = _sample_bilinear(np.asarray(image, float), u, v)
    keep &= np.isfinite(val)
    return ShadingSamples(p_img[keep], n_st[keep], val[keep], np.full(int(keep.sum()), group))
