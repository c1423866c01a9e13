"""Training samples for the hemisphere reference model from one rig position (001_..., Fig. 1A and
Fig. 3B): the depth image gives the reference surface (points, normals, light-field features),
the spectral image its signal.

Snapshot station: depth pixels are unprojected with the depth intrinsics, placed in the station
frame with the depth sensor's mounting pose, projected into the snapshot camera with its mounting
pose and intrinsics (the station geometry file, :mod:`plantfuse_station.geometry`), and the
snapshot frame is sampled there (bilinear), with a z-buffer so a point the snapshot camera cannot
see does not take another surface's signal. Pushbroom station: the calibration model
(:class:`calibration.model.PushbroomCalibration`) gives each depth point's line ``u`` and pixel ``v``.

The hemispheres are separated from their board by height above the board plane (RANSAC), the
mask is eroded so mixed edge pixels and edge normals (the paper's Discussion: "Points contained
within a sliding window are adjacent in the image, but not necessarily in space") are dropped,
and pixels at saturation are refused, not fitted.

Normals of the references (:func:`reference_normals`): each connected reference blob is fitted
with a sphere (the references *are* hemispheres) and a point's normal is its direction from the
fitted centre; a blob the sphere does not fit (not a hemisphere, two touching blobs) keeps the
windowed plane fit of :func:`processing.lightfield.normals_svd`. The paper fitted a plane to
each 3 x 3 window, which is what the plant needs (leaves are nearly flat); on a 50 mm sphere a
window is *not* flat, and toward the silhouette its pixels span ever more arc on the rim side,
so the plane tilts outward: measured in the sim, the 7 x 7 fit overstates the view and
incidence angles by 2 degrees at 40 degrees and 3.5 degrees at 60 degrees, which makes the
hemisphere's signal look 5-15 % brighter than Lambert's law at those (wrong) angles, and the
model then over-predicts the reference of flat leaves seen at grazing angles (their normals
have no such bias) by the same amount. The sphere fit uses thousands of points, so its
normals carry neither the bias nor the depth noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drivers.geometry import PinholeIntrinsics, Pose
from processing.lightfield import (
    LightField,
    light_field_features,
    neighbour_spread,
    normals_svd,
    shadowed,
    surface_edges,
)

from .model import PushbroomCalibration

__all__ = [
    "sample_bilinear",
    "board_plane_mask",
    "fit_sphere",
    "reference_normals",
    "reference_box",
    "snapshot_reference_samples",
    "pushbroom_reference_samples",
    "ReferenceSamples",
]


@dataclass
class ReferenceSamples:
    """One rig position: features and signal rate (DN/ms above dark) of the reference points."""

    light_field: LightField
    rate: np.ndarray  # (M, B)
    counts: dict[str, int]


def sample_bilinear(
    image: np.ndarray, cols: np.ndarray, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (N, B) of ``image`` (H, W, B) at float (col, row); also the maximum of
    the four source pixels (N, B), to detect saturation. Points must be inside
    ``[0, W-1] x [0, H-1]``."""
    h, w = image.shape[:2]
    c0 = np.clip(np.floor(cols).astype(np.int64), 0, w - 2)
    r0 = np.clip(np.floor(rows).astype(np.int64), 0, h - 2)
    fc = (cols - c0)[:, None]
    fr = (rows - r0)[:, None]
    a, b = image[r0, c0].astype(np.float32), image[r0, c0 + 1].astype(np.float32)
    c, d = image[r0 + 1, c0].astype(np.float32), image[r0 + 1, c0 + 1].astype(np.float32)
    val = (a * (1 - fc) + b * fc) * (1 - fr) + (c * (1 - fc) + d * fc) * fr
    peak = np.maximum(np.maximum(a, b), np.maximum(c, d))
    return val, peak


def board_plane_mask(
    points: np.ndarray, toward: np.ndarray, min_height_mm: float = 3.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points (H, W, 3) standing more than ``min_height_mm`` off the dominant plane (the board
    the references sit on), on the side of ``toward`` (the camera). Returns (mask, plane abcd)."""
    import open3d as o3d

    valid = np.isfinite(points).all(-1)
    pts = points[valid]
    if len(pts) < 50:
        raise ValueError(f"only {len(pts)} valid depth points; cannot find the reference board")
    rng = np.random.default_rng(seed)
    sub = pts if len(pts) <= 40000 else pts[rng.choice(len(pts), 40000, replace=False)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub))
    o3d.utility.random.seed(seed)
    plane, _ = pc.segment_plane(distance_threshold=2.0, ransac_n=3, num_iterations=500)
    abcd = np.asarray(plane, float)
    abcd /= np.linalg.norm(abcd[:3])
    if abcd[:3] @ np.asarray(toward, float) + abcd[3] < 0:
        abcd = -abcd
    height = points @ abcd[:3] + abcd[3]
    return valid & (height > min_height_mm), abcd


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares sphere through points (N, 3): (centre (3,), radius, signed radial residual
    (N,) in mm). The algebraic fit ``|p|^2 = 2 c.p + k`` (linear in ``c`` and ``k``) on centred
    points, then Gauss-Newton steps on the geometric distance ``|p - c| - r``."""
    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) < 4:
        raise ValueError(f"a sphere needs at least 4 points, got {len(p)}")
    m = p.mean(0)
    q = p - m
    a = np.column_stack([2 * q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(a, (q * q).sum(1), rcond=None)
    c, r = sol[:3], float(np.sqrt(max(sol[3] + sol[:3] @ sol[:3], 1e-12)))
    for _ in range(3):
        d = q - c
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist, 1e-12)[:, None]
        jac = np.column_stack([-u, -np.ones(len(q))])  # d(|q - c| - r)/d(c, r)
        step, *_ = np.linalg.lstsq(jac, -(dist - r), rcond=None)
        c, r = c + step[:3], r + float(step[3])
    resid = np.linalg.norm(q - c, axis=1) - r
    return c + m, r, resid


def reference_normals(
    points: np.ndarray,
    mask: np.ndarray,
    window: int = 7,
    min_blob: int = 200,
    max_rms_mm: float = 1.5,
    outlier_mm: float = 3.0,
    radius_mm: tuple[float, float] = (10.0, 200.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Normals (H, W, 3) of the reference points ``mask`` of an organised cloud, and the mask
    without sphere-fit outliers: per 8-connected blob of at least ``min_blob`` points, a sphere
    (:func:`fit_sphere`) with an RMS residual under ``max_rms_mm`` and a radius in ``radius_mm``
    gives the normals of its points (outward); points farther than ``outlier_mm`` from it
    (flying pixels, the board's edge) are dropped. Other blobs keep :func:`normals_svd`."""
    normals = normals_svd(points, window, mask=mask)
    assert isinstance(normals, np.ndarray)  # return_quality=False: the normals alone
    keep = mask.copy()
    n_lab, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    for lab in range(1, n_lab):
        blob = labels == lab
        if blob.sum() < min_blob:
            continue
        p = points[blob]
        c, r, resid = fit_sphere(p)
        inl = np.abs(resid) <= outlier_mm
        if inl.sum() < min_blob:
            continue
        c, r, _ = fit_sphere(p[inl])  # refit without the outliers
        resid = np.linalg.norm(p - c, axis=1) - r
        inl = np.abs(resid) <= outlier_mm
        if (
            not (radius_mm[0] <= r <= radius_mm[1])
            or np.sqrt(np.mean(resid[inl] ** 2)) > max_rms_mm
        ):
            continue
        d = p - c
        normals[blob] = d / np.linalg.norm(d, axis=1, keepdims=True)
        out = np.zeros(blob.shape, bool)
        out[blob] = ~inl
        keep &= ~out
    return normals, keep


def reference_box(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """The (rows, cols) box of the True pixels of ``mask`` (H, W) grown by ``margin`` pixels on
    each side (clipped to the image); the whole image when none is True.

    Every per-pixel step of the sample extraction looks at most ``erode_px`` (erosion), one
    (:func:`processing.lightfield.neighbour_spread`), ``normal_window // 2`` (the plane fit)
    or two (:func:`processing.lightfield.surface_edges`) pixels away from a reference pixel, and
    pixels outside the mask are not references, so with ``margin`` above all of those the steps
    on the box give the same samples as on the whole image (the plane fit's centring point
    differs: float rounding only)."""
    if margin < 0:
        raise ValueError(f"margin must be >= 0 pixels, got {margin}")
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return slice(None), slice(None)
    h, w = mask.shape
    return (
        slice(max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + margin + 1)),
        slice(max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + margin + 1)),
    )


def _clean_mask(
    mask: np.ndarray, points: np.ndarray, erode_px: int, spread_factor: float = 3.0
) -> np.ndarray:
    if erode_px > 0:
        k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        mask = cv2.erode(mask.astype(np.uint8), k).astype(bool)
    spread = neighbour_spread(points)
    typical = np.nanmedian(spread[mask]) if mask.any() else np.nan
    if np.isfinite(typical):
        mask &= spread <= spread_factor * typical
    return mask


def visible_in_camera(
    points: np.ndarray,
    occluders: np.ndarray,
    intr: PinholeIntrinsics,
    pose: Pose,
    zbuffer_tol_mm: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Which station-frame ``points`` (N, 3) a pinhole camera (``pose``: camera -> station) sees:
    inside the image, in front of the camera and within ``zbuffer_tol_mm`` of the nearest of
    ``occluders`` (every valid depth point, not only the selected ones: a hemisphere or leaf may
    hide part of another) on the same pixel. Returns (visible mask, sub-pixel (col, row) of each
    point)."""
    inv = pose.inverse()
    xc = inv.apply(points)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = intr.project(xc)
    inside = (
        (xc[:, 2] > 0)
        & (uv[:, 0] >= 0)
        & (uv[:, 0] <= intr.width - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= intr.height - 1)
    )
    xa = inv.apply(occluders)
    with np.errstate(divide="ignore", invalid="ignore"):
        uva = (
            np.rint(np.nan_to_num(intr.project(xa), nan=-1)).astype(np.int64)
            if len(xa)
            else np.zeros((0, 2), np.int64)
        )
    ok = (
        (xa[:, 2] > 0)
        & (uva[:, 0] >= 0)
        & (uva[:, 0] < intr.width)
        & (uva[:, 1] >= 0)
        & (uva[:, 1] < intr.height)
    )
    zbuf = np.full(intr.width * intr.height, np.inf)
    np.minimum.at(zbuf, uva[ok, 1] * intr.width + uva[ok, 0], xa[ok, 2])
    pix = np.rint(np.nan_to_num(uv)).astype(np.int64)
    pix[:, 0] = np.clip(pix[:, 0], 0, intr.width - 1)
    pix[:, 1] = np.clip(pix[:, 1], 0, intr.height - 1)
    visible = inside & (xc[:, 2] <= zbuf[pix[:, 1] * intr.width + pix[:, 0]] + zbuffer_tol_mm)
    return visible, uv


def snapshot_reference_samples(
    depth_mm: np.ndarray,
    depth_intr: PinholeIntrinsics,
    depth_pose: Pose,
    frame: np.ndarray,
    spec_intr: PinholeIntrinsics,
    spec_pose: Pose,
    lamps_mm: np.ndarray,
    integration_ms: float,
    dark_dn: np.ndarray,
    max_dn: int,
    min_height_mm: float = 3.0,
    erode_px: int = 2,
    zbuffer_tol_mm: float = 4.0,
    normal_window: int = 7,
) -> ReferenceSamples:
    """Reference samples of one snapshot-station rig position (see module doc). ``depth_pose``
    and ``spec_pose`` map sensor -> station frame."""
    if frame.ndim != 3:
        raise ValueError(f"snapshot frame must be (rows, cols, bands), got {frame.shape}")
    if depth_mm.shape != (depth_intr.height, depth_intr.width):
        raise ValueError(
            f"depth image {depth_mm.shape} does not match its intrinsics "
            f"({depth_intr.height}, {depth_intr.width})"
        )
    full = depth_pose.apply(depth_intr.unproject(depth_mm))
    cam_centre = spec_pose.translation
    mask, _ = board_plane_mask(full, cam_centre, min_height_mm)
    counts = {"reference_pixels": int(mask.sum())}
    # the references fill a small part of the depth image: the per-pixel steps below run on the
    # box around them (:func:`reference_box`; the same answers as on the whole image)
    box = reference_box(mask, erode_px + normal_window + 2)
    pts, mask = full[box], mask[box]
    mask = _clean_mask(mask, pts, erode_px)
    normals, mask = reference_normals(pts, mask, normal_window)
    mask &= np.isfinite(normals).all(-1)
    mask &= ~surface_edges(pts, normals)
    counts["after_erosion"] = int(mask.sum())
    sh = np.zeros(int(mask.sum()), bool)
    for lamp in np.atleast_2d(lamps_mm):
        sh |= shadowed(pts[mask], lamp, depth_mm, depth_intr, depth_pose)
    counts["shadowed"] = int(sh.sum())
    mask[mask] = ~sh
    p = pts[mask]
    n = normals[mask]
    visible, uv = visible_in_camera(
        p, full[np.isfinite(full).all(-1)], spec_intr, spec_pose, zbuffer_tol_mm
    )
    counts["visible_to_spectral"] = int(visible.sum())
    val, peak = sample_bilinear(frame, uv[visible, 0], uv[visible, 1])
    unsat = np.all(peak < max_dn, axis=1)
    counts["saturated"] = int((~unsat).sum())
    p, n = p[visible][unsat], n[visible][unsat]
    rate = (val[unsat] - np.asarray(dark_dn, np.float32)) / float(integration_ms)
    lf = light_field_features(p, n, cam_centre, lamps_mm)
    ok = lf.valid
    counts["samples"] = int(ok.sum())
    return ReferenceSamples(LightField(lf.features[ok], lf.names), rate[ok].astype(float), counts)


def pushbroom_points(
    depth_mm: np.ndarray,
    cal: PushbroomCalibration,
    depth_stage_position_mm: float,
    line_positions_mm: np.ndarray,
) -> dict[str, np.ndarray]:
    """Organised (H, W) geometry of a pushbroom capture from its depth frame and calibration:
    station-frame points when the depth was taken, their (u, v) in the cube and their
    station-frame position at imaging time (the platform moved by ``p* - p_d`` along -Y)."""
    if (
        cal.depth_intrinsics is None
        or cal.depth_pose_station is None
        or cal.camera_pose_station is None
    ):
        raise ValueError(
            "the pushbroom calibration lacks depth_intrinsics, depth_pose_station or "
            "camera_pose_station, which light-field features need"
        )
    intr = cal.depth_intrinsics
    local = intr.unproject(depth_mm)
    flat = cal.depth_points(local.reshape(-1, 3))
    p_star, v, _ = cal.project(flat, depth_stage_position_mm)
    u = cal.u_from_positions(p_star, line_positions_mm)
    at_depth = cal.depth_pose_station.apply(flat)
    at_image = at_depth - (p_star - depth_stage_position_mm)[:, None] * np.array([0.0, 1.0, 0.0])
    shape = depth_mm.shape
    return {
        "points_at_depth": at_depth.reshape(shape + (3,)),
        "points_at_imaging": at_image.reshape(shape + (3,)),
        "u": u.reshape(shape),
        "v": v.reshape(shape),
    }


def pushbroom_reference_samples(
    depth_mm: np.ndarray,
    cal: PushbroomCalibration,
    depth_stage_position_mm: float,
    cube: np.ndarray,
    line_positions_mm: np.ndarray,
    lamps_mm: np.ndarray,
    integration_ms: float,
    dark_dn: np.ndarray,
    max_dn: int,
    min_height_mm: float = 3.0,
    erode_px: int = 2,
    normal_window: int = 7,
) -> ReferenceSamples:
    """Reference samples of one pushbroom rig position: depth (ToF) points fused with the scan
    by the calibration model, sampled bilinearly in (u, v). Normals come from the depth-time
    cloud (the platform translates rigidly, so they are the same at imaging time)."""
    g = pushbroom_points(depth_mm, cal, depth_stage_position_mm, line_positions_mm)
    pts = g["points_at_depth"]
    cam = cal.camera_pose_station.translation  # type: ignore[union-attr]
    # the board plane is found in the depth-time frame; the camera there is offset by -p_d along Y
    mask, _ = board_plane_mask(pts, cam - [0.0, depth_stage_position_mm, 0.0], min_height_mm)
    counts = {"reference_pixels": int(mask.sum())}
    mask = _clean_mask(mask, pts, erode_px)
    normals, mask = reference_normals(pts, mask, normal_window)
    mask &= np.isfinite(normals).all(-1)
    u, v = g["u"], g["v"]
    mask &= (
        np.isfinite(u)
        & np.isfinite(v)
        & (v >= 0)
        & (v <= cube.shape[1] - 1)
        & (u >= 0)
        & (u <= cube.shape[0] - 1)
    )
    counts["in_scan"] = int(mask.sum())
    val, peak = sample_bilinear(cube, v[mask], u[mask])  # image axes: rows = u (lines), cols = v
    unsat = np.all(peak < max_dn, axis=1)
    counts["saturated"] = int((~unsat).sum())
    p = g["points_at_imaging"][mask][unsat]
    n = normals[mask][unsat]
    rate = (val[unsat] - np.asarray(dark_dn, np.float32)) / float(integration_ms)
    lf = light_field_features(p, n, cam, lamps_mm)
    ok = lf.valid
    counts["samples"] = int(ok.sum())
    return ReferenceSamples(LightField(lf.features[ok], lf.names), rate[ok].astype(float), counts)


def snapshot_cloud(
    depth_mm: np.ndarray,
    depth_intr: PinholeIntrinsics,
    depth_pose: Pose,
    frame: np.ndarray,
    spec_intr: PinholeIntrinsics,
    spec_pose: Pose,
    select: np.ndarray | None = None,
    view_id: int = 0,
    zbuffer_tol_mm: float = 4.0,
    wavelengths_nm: np.ndarray | None = None,
):
    """A DN :class:`processing.cloud.SpectralCloud` (station frame) of one snapshot view by the
    surveyed geometry alone: each selected depth pixel projected into the snapshot camera and
    sampled bilinearly, z-buffered. ``attributes["max_source_dn"]`` holds the brightest source
    pixel per band (saturation test). The registration stage's SURF/Demons mapping replaces
    the geometric projection where the mounting is not known well enough."""
    from processing.cloud import SpectralCloud

    pts = depth_pose.apply(depth_intr.unproject(depth_mm))
    valid = np.isfinite(pts).all(-1)
    sel = valid if select is None else valid & np.asarray(select, bool)
    rows, cols = np.nonzero(sel)
    p = pts[rows, cols]
    vis, uv = visible_in_camera(p, pts[valid], spec_intr, spec_pose, zbuffer_tol_mm)
    val, peak = sample_bilinear(frame, uv[vis, 0], uv[vis, 1])
    wl = (
        np.arange(frame.shape[2], dtype=float)
        if wavelengths_nm is None
        else np.asarray(wavelengths_nm, float)
    )
    return SpectralCloud(
        p[vis],
        val,
        wl,
        grid_index=np.column_stack([rows[vis], cols[vis]]),
        grid_shape=depth_mm.shape,
        view_origin_mm=spec_pose.translation.copy(),
        view_id=view_id,
        attributes={"max_source_dn": peak, "spectral_uv": uv[vis].astype(np.float32)},
        depth_origin_mm=np.asarray(depth_pose.translation, float).copy(),
        meta={"mapping": "surveyed geometry"},
    )
