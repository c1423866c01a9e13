"""The registered spectral image on the RGB-D point cloud (001_..., Fig. 3A): every colour pixel
with valid depth inside the plant mask and inside the snapshot camera's footprint becomes a point
(back-projected with the depth intrinsics; depth is registered to colour) carrying the spectrum
sampled from the 25-band cube through the registration mapping. (Files: :mod:`processing.export`,
shared with the pushbroom fusion.)"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.geometry import PinholeIntrinsics, Pose
from processing.cloud import SpectralCloud

from .result import Registration


def spectral_cloud(
    reg: Registration,
    cube: NDArray,
    wavelengths_nm: NDArray,
    depth_mm: NDArray,
    intrinsics: PinholeIntrinsics,
    mask: NDArray[np.bool_],
    pose: Pose | None = None,
    view_id: int = 0,
    dark_dn: float | NDArray = 0.0,
    meta: dict[str, object] | None = None,
) -> SpectralCloud:
    """One view's cloud. ``pose`` (RGB-D camera -> station) puts the points in the station frame;
    without it they stay in the camera frame (``cloud.frame`` says which: "station" or
    "camera:rgbd"). ``view_origin_mm`` is the RGB-D camera's centre standing in for the snapshot
    camera's (``view_origin_stand_in``); ``dark_dn`` is subtracted from the spectra: a DN offset
    (recorded as ``dark_subtracted_dn``), or the capture's dark frame, (rows, cols, bands) on the
    cube's grid, sampled at each point's snapshot pixel as the cube is (``dark_frame_subtracted``)."""
    depth = np.asarray(depth_mm, np.float32)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth_mm is {depth.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}"
        )
    if depth.shape != tuple(reg.fixed_shape):
        raise ValueError(
            f"depth_mm is {depth.shape}, the registration's fixed image was {reg.fixed_shape}"
        )
    mapping = reg.mapping()
    sel = np.asarray(mask, bool) & np.isfinite(depth) & np.isfinite(mapping[..., 0])
    rows, cols = np.nonzero(sel)
    pts = intrinsics.unproject(depth.astype(np.float64))[rows, cols]
    # sample only the selected pixels: bilinear, per band, vectorised
    q = mapping[rows, cols].astype(np.float64)
    frame_dark = np.ndim(dark_dn) > 0
    if frame_dark and np.shape(dark_dn) != np.shape(cube):
        raise ValueError(f"dark frame is {np.shape(dark_dn)}, the cube {np.shape(cube)}")
    spectra = bilinear(np.asarray(cube, np.float32), q)
    spectra -= bilinear(np.asarray(dark_dn, np.float32), q) if frame_dark else np.float32(dark_dn)
    # view origin: the RGB-D camera's centre, known exactly; the snapshot camera sits a few cm
    # beside it. The registration's camera model does estimate the snapshot camera's pose, but
    # for a small plant its translation is poorly determined (traded against rotation along a
    # nearly flat direction; ~5 cm off on the simulated station), so it is recorded, not used.
    origin = np.zeros(3)
    m: dict[str, object] = {"method": reg.method, "ssim": reg.ssim}
    mp = reg.info.get("moving_pose")
    if mp is not None:
        r, _ = cv2.Rodrigues(np.asarray(mp["rvec"], float))
        m["snapshot_centre_estimate_rgbd_frame_mm"] = (
            -r.T @ np.asarray(mp["tvec_mm"], float)
        ).tolist()
    frame = "camera:rgbd"
    if pose is not None:
        pts = pose.apply(pts)
        origin = pose.apply(origin)
        frame = "station"
    m.update(meta or {})
    return SpectralCloud(
        pts.astype(np.float64),
        spectra.astype(np.float32),
        np.asarray(wavelengths_nm, float),
        np.stack([rows, cols], 1),
        (int(depth.shape[0]), int(depth.shape[1])),
        origin,
        None,
        "dn",
        view_id,
        {},
        m,
        frame=frame,
        depth_pose_station=pose,
        # the lattice's pixel footprint, for traits
        depth_intrinsics=intrinsics,
        view_origin_stand_in=True,
        dark_subtracted_dn=0.0 if frame_dark else float(dark_dn),
        dark_frame_subtracted=bool(frame_dark),
    )


def bilinear(cube: NDArray[np.float32], q: NDArray) -> NDArray[np.float32]:
    """Values of ``cube`` (H, W, B) at (col, row) points ``q`` (N, 2), bilinear, edge-clamped."""
    h, w = cube.shape[:2]
    x = np.clip(q[:, 0], 0, w - 1)
    y = np.clip(q[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx = (x - x0)[:, None].astype(np.float32)
    fy = (y - y0)[:, None].astype(np.float32)
    return (cube[y0, x0] * (1 - fx) + cube[y0, x0 + 1] * fx) * (1 - fy) + (
        cube[y0 + 1, x0] * (1 - fx) + cube[y0 + 1, x0 + 1] * fx
    ) * fy
