"""Fusion of the pushbroom cube and the depth image into a hyperspectral point cloud.

000_..., section 2.3 (Eq. 1-8) and 3.4 ("the observed 3D points were transformed into the
image coordinate and the corresponding pixel value was assigned to each point"), generalised:

1. every valid depth pixel is unprojected with the depth intrinsics (a point ``P`` in the depth
   sensor's frame, the stage at ``p_d``);
2. :meth:`calibration.model.PushbroomCalibration.project` gives the stage position ``p*`` at
   which the point crosses the camera's view plane, ``v`` across the line (Eq. 1 with the
   principal point) and the point in the camera frame at that moment;
3. ``u`` is found in the **recorded** per-line stage positions (the constant-speed Eq. 2,
   ``u = y / s``, is kept as ``positions="constant_speed"`` for comparison only: with a stage
   whose speed varies it puts spectra on the wrong points);
4. visibility: points outside the scan or the line, or behind the camera, are dropped; of two
   points on one cube pixel only the nearer is kept (a z-buffer in (u, v) at cube resolution,
   with a tolerance so that two samples of the same surface both stay); and because the depth
   image is usually much sparser than the cube (2 mm against 0.25 mm here), so that an occluder
   rarely shares a cube pixel with what it hides, each point is also tested by a ray toward the
   camera's centre *at its own imaging time* against the triangulated depth surface
   (``occlusion="raycast"``, Open3D);
   before all this, depth pixels that lie between two surfaces (ToF flying pixels,
   :func:`processing.depthgrid.flying_pixels`) are given the depth of the surface they mostly
   see (:func:`processing.depthgrid.repair_flying_pixels`; ``flying_pixels="drop"`` drops
   them, which loses the rim of every leaf);
5. the cube is sampled bilinearly in (u, v), streamed in blocks of lines (points sorted by
   ``u``; only the lines some point needs are read), so a cube that is a ``numpy.memmap``
   larger than memory is never loaded whole; the pages of each block are released after use.

The depth image is first cut to the window around the scan's footprint
(:func:`scan_footprint`, from rays interpolated on a coarse grid), where every step above then
runs: the depth sensor sees far more than the scan (on the paper's station some 9 % of the ToF
image can reach the cube), and the cloud is the one the whole image gives.

The points are returned in the station frame when the calibration knows the depth sensor's
pose in it (``depth_pose_station``), else in the depth sensor's frame (``cloud.frame``). They
are the rigid cloud as it stood when the depth was taken; a point was *imaged* displaced by
``imaging_shift_mm`` (the platform's travel between the two moments), and
``view_origin_mm`` is the camera centre relative to the point at that moment.
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from scipy import ndimage

from .pushbroom_model import PushbroomModel
from drivers.geometry import PinholeIntrinsics

from .cloud import SpectralCloud
from .depthgrid import DEFAULT_MAX_STRETCH, flying_pixels, grid_triangles, repair_flying_pixels


class FusionError(ValueError):
    """Fusion inputs are inconsistent; the message names the field and value."""


@dataclass(frozen=True)
class FusionOptions:
    positions: Literal["recorded", "constant_speed"] = "recorded"
    occlusion: Literal["raycast", "zbuffer", "none"] = "raycast"
    zbuffer_tolerance_mm: float = 3.0  # farther than the nearest on a cube pixel by more: occluded
    ray_clearance_mm: float = 3.0  # hits closer than this to the point itself are its own surface
    max_stretch: float = DEFAULT_MAX_STRETCH  # depth-jump rule of the surface used for ray tests
    block_bytes: int = 32 << 20  # cube bytes per block of lines
    release_pages: bool = True  # madvise(DONTNEED) each block of a memmap after use
    # depth pixels between two surfaces (processing.depthgrid.flying_pixels): given back to the surface
    # they mostly see (repair_flying_pixels), dropped, or kept as measured
    flying_pixels: Literal["repair", "drop", "keep"] = "repair"
    # work only on the depth image's window around the scan's footprint (scan_footprint); the
    # cloud is the same as from the whole image
    footprint_crop: bool = True


FOOTPRINT_STEP = 4  # px between the exact rays of the coarse grid scan_footprint interpolates
# px around the footprint: more than every neighbourhood a footprint pixel's result depends on
# (flying-pixel repair: 3, the ray test's swath: 2 + its flying pixels' 1)
FOOTPRINT_MARGIN = 8


@dataclass(frozen=True)
class Footprint:
    """The depth image's window (``rows``, ``cols``) holding every pixel whose point can land in
    the scan and on the line, and what the pixels outside it are (``counts``)."""

    rows: slice
    cols: slice
    counts: dict[str, int]


def scan_footprint(
    depth_mm: np.ndarray,
    valid: np.ndarray,
    intrinsics: PinholeIntrinsics,
    calibration: PushbroomModel,
    depth_stage_position_mm: float,
    u_of,
    lines: int,
    pixels: int,
) -> Footprint | None:
    """Where in the depth image the scan is, found cheaply: the undistorted pixel rays are
    computed exactly on a grid every ``FOOTPRINT_STEP`` pixels and interpolated bilinearly in
    between (the lens's undistortion is smooth), the points projected (``u_of``: stage position
    -> line) and the pixels within one line / one pixel of the scan and the line boxed, with
    ``FOOTPRINT_MARGIN`` around. The interpolation's largest error, measured at the cells'
    centres, must move no point by more than half a line's step or half a line pixel's
    footprint at the nearest depth (so a pixel whose point is in the scan is always within
    the one-line / one-pixel slack), else None; None too when the box is most of the image."""
    h, w = depth_mm.shape
    step = FOOTPRINT_STEP
    rk = np.unique(np.r_[np.arange(0, h, step), h - 1]).astype(float)
    ck = np.unique(np.r_[np.arange(0, w, step), w - 1]).astype(float)
    if len(rk) < 2 or len(ck) < 2:
        return None

    def interp(knots: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        x = np.arange(n, dtype=float)
        i = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)
        return i, (x - knots[i]) / (knots[i + 1] - knots[i])

    cg, rg = np.meshgrid(ck, rk)
    coarse = intrinsics.rays_at(cg, rg)[..., :2]  # (len(rk), len(ck), 2)
    ri, rt = interp(rk, h)
    ci, ct = interp(ck, w)
    top = coarse[ri][:, ci] * (1 - ct)[None, :, None] + coarse[ri][:, ci + 1] * ct[None, :, None]
    bottom = (
        coarse[ri + 1][:, ci] * (1 - ct)[None, :, None]
        + coarse[ri + 1][:, ci + 1] * ct[None, :, None]
    )
    rays = top * (1 - rt)[:, None, None] + bottom * rt[:, None, None]
    # the interpolation's error where it is largest, the cells' centres
    mr = np.minimum(rk[:-1] + step / 2, h - 1).astype(int)
    mc = np.minimum(ck[:-1] + step / 2, w - 1).astype(int)
    mcg, mrg = np.meshgrid(mc.astype(float), mr.astype(float))
    err = np.abs(intrinsics.rays_at(mcg, mrg)[..., :2] - rays[mr][:, mc]).max()
    if not valid.any():
        return None
    z = np.where(valid, depth_mm, np.nan)
    z_min, z_max = float(np.nanmin(z)), float(np.nanmax(z))
    tolerance_mm = 0.5 * min(
        abs(calibration.scan_step_mm), z_min / abs(calibration.focal_length_px)
    )
    if not err * z_max <= tolerance_mm:
        return None
    flat = np.flatnonzero(valid)
    pts = np.empty((len(flat), 3))
    pts[:, 0] = rays[..., 0].reshape(-1)[flat]
    pts[:, 1] = rays[..., 1].reshape(-1)[flat]
    pts[:, 2] = 1.0
    pts *= z.reshape(-1)[flat][:, None]
    pts = calibration.depth_points(pts)  # the calibrated range offset removed
    p_star, v, x_cam = calibration.project(pts, depth_stage_position_mm)
    u = u_of(p_star)
    with np.errstate(invalid="ignore"):
        behind = ~(x_cam[:, 2] > 0)
        in_scan = np.isfinite(u) & (u >= -1) & (u <= lines)
        in_line = np.isfinite(v) & (v >= -1) & (v <= pixels)
    with np.errstate(invalid="ignore"):  # what a pixel outside the box is, for the counts
        out_scan = ~(np.isfinite(u) & (u >= 0) & (u <= lines - 1))
        out_line = ~(np.isfinite(v) & (v >= 0) & (v <= pixels - 1))
    near = np.zeros(h * w, bool)
    near[flat[in_scan & in_line]] = (
        True  # behind-camera points too: the box decides nothing about them
    )
    near = near.reshape(h, w)
    rows, cols = np.flatnonzero(near.any(1)), np.flatnonzero(near.any(0))
    if len(rows) == 0:
        r0 = r1 = c0 = c1 = 0
    else:
        r0, r1 = max(0, rows[0] - FOOTPRINT_MARGIN), min(h, rows[-1] + 1 + FOOTPRINT_MARGIN)
        c0, c1 = max(0, cols[0] - FOOTPRINT_MARGIN), min(w, cols[-1] + 1 + FOOTPRINT_MARGIN)
    if (r1 - r0) * (c1 - c0) > 0.8 * h * w or (r1 - r0) < 2 or (c1 - c0) < 2:
        return None
    inside = np.zeros((h, w), bool)
    inside[r0:r1, c0:c1] = True
    out = ~inside.reshape(-1)[flat]  # valid pixels outside the box: none is near the scan or line
    counts = {
        "invalid_depth": int((~valid & ~inside).sum()),
        "behind_camera": int((out & behind).sum()),
        "outside_scan": int((out & ~behind & out_scan).sum()),
        "outside_line": int((out & ~behind & ~out_scan & out_line).sum()),
    }
    return Footprint(slice(int(r0), int(r1)), slice(int(c0), int(c1)), counts)


def _fuse_footprint(
    fp: Footprint, depth_mm: np.ndarray, intrinsics: PinholeIntrinsics, args: tuple, kwargs: dict
) -> SpectralCloud:
    """Fuse the footprint's window and give the cloud the whole image's pixel indices and counts."""
    r0, c0 = fp.rows.start, fp.cols.start
    window = PinholeIntrinsics(
        fp.cols.stop - c0,
        fp.rows.stop - r0,
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx - c0,
        intrinsics.cy - r0,
        intrinsics.distortion,
    )
    cloud = fuse_pushbroom(depth_mm[fp.rows, fp.cols], window, *args, **kwargs)
    counts = cloud.meta["counts"]
    for k, n in fp.counts.items():
        counts[k] = counts.get(k, 0) + n
    counts["depth_pixels"] = int(depth_mm.size)
    assert cloud.grid_index is not None
    cloud.grid_index = cloud.grid_index + np.array([r0, c0])
    cloud.grid_shape = tuple(depth_mm.shape)
    cloud.depth_intrinsics = intrinsics
    cloud.meta["footprint"] = [int(r0), int(fp.rows.stop), int(c0), int(fp.cols.stop)]
    return cloud


def validate_inputs(
    depth_mm: np.ndarray,
    intrinsics: PinholeIntrinsics,
    cube: np.ndarray,
    line_positions_mm: np.ndarray | None,
    wavelengths_nm: np.ndarray | None,
    calibration: PushbroomModel,
) -> None:
    if depth_mm.ndim != 2 or depth_mm.shape != (intrinsics.height, intrinsics.width):
        raise FusionError(
            f"depth_mm has shape {depth_mm.shape}, intrinsics say "
            f"({intrinsics.height}, {intrinsics.width})"
        )
    if cube.ndim != 3:
        raise FusionError(f"cube must be (lines, pixels, bands); got shape {cube.shape}")
    lines, pixels, bands = cube.shape
    if lines < 2:
        raise FusionError(f"cube has {lines} line(s); fusion needs at least 2")
    if pixels != calibration.line_pixels:
        raise FusionError(
            f"cube has {pixels} pixels per line, the calibration is for {calibration.line_pixels}"
        )
    if wavelengths_nm is not None and len(wavelengths_nm) != bands:
        raise FusionError(
            f"wavelengths_nm has {len(wavelengths_nm)} entries, the cube {bands} bands"
        )
    if line_positions_mm is not None:
        pos = np.asarray(line_positions_mm, float)
        if pos.shape != (lines,):
            raise FusionError(
                f"line_positions_mm has shape {pos.shape}, expected ({lines},) (one per line)"
            )
        bad = np.flatnonzero(~np.isfinite(pos))
        if len(bad):
            raise FusionError(f"line_positions_mm[{bad[0]}] is {pos[bad[0]]}")


def monotonic_positions(positions_mm: np.ndarray) -> tuple[np.ndarray, bool]:
    """The recorded line positions, strictly monotonic. Small measurement noise that makes
    neighbouring lines swap order is removed by a 9-line local linear fit (the stage's speed
    changes on a scale of seconds, lines come at tens of Hz); positions that are still not
    monotonic (the stage stood or reversed during the scan) are an error naming the line."""
    pos = np.asarray(positions_mm, float)
    d = np.diff(pos)
    if np.all(d > 0) or np.all(d < 0):
        return pos, False
    from scipy.signal import savgol_filter

    smooth = (
        savgol_filter(pos, min(9, len(pos) - (1 - len(pos) % 2)), 1, mode="interp")
        if len(pos) >= 3
        else pos
    )
    d = np.diff(smooth)
    if np.all(d > 0) or np.all(d < 0):
        return smooth, True
    sign = np.sign(np.median(d)) or 1.0
    k = int(np.flatnonzero(d * sign <= 0)[0])
    raise FusionError(
        f"line_positions_mm is not monotonic: line {k + 1} at {pos[k + 1]:.4f} mm after line {k} "
        f"at {pos[k]:.4f} mm (did the stage stop or reverse during the scan?)"
    )


class _Scan(NamedTuple):
    """The scan half of a fusion's inputs (the positional arguments after the depth image's)."""

    calibration: PushbroomModel
    depth_stage_position_mm: float
    cube: np.ndarray
    line_positions_mm: np.ndarray | None
    wavelengths_nm: np.ndarray | None


@dataclass
class _Projected:
    """The valid depth points of one fusion (``flat``: their indices in the depth image), in the
    depth frame (``pts``; ``grid`` the whole organised grid), with their imaging stage position
    ``p_star``, cube coordinates (``u``, ``v``) and position in the camera frame ``x_cam``."""

    grid: np.ndarray
    flat: np.ndarray
    pts: np.ndarray
    p_star: np.ndarray
    u: np.ndarray
    v: np.ndarray
    x_cam: np.ndarray
    smoothed: bool  # the recorded line positions were smoothed to make them monotonic


def fuse_pushbroom(
    depth_mm: np.ndarray,
    intrinsics: PinholeIntrinsics,
    calibration: PushbroomModel,
    depth_stage_position_mm: float,
    cube: np.ndarray,
    line_positions_mm: np.ndarray | None,
    wavelengths_nm: np.ndarray | None = None,
    options: FusionOptions = FusionOptions(),
    spectral=None,
    radiometry=None,
    bad_mask: np.ndarray | None = None,
) -> SpectralCloud:
    """Hyperspectral point cloud: one cube spectrum per visible depth point (see module doc).
    ``radiometry`` (a :class:`processing.radiometry.Radiometry`: the capture's dark frame and the
    white reference's flat field) turns the recorded DN into dark-subtracted, flat-fielded signal
    at the recorded pixels; ``spectral`` (a :class:`calibration.spectral.SpectralCalibration`)
    then corrects the samples for the spectrograph's smile, keystone and bad pixels (its own and
    ``bad_mask``'s, e.g. the white reference's dead pixels) (:mod:`processing.spectral`)."""
    depth_mm = np.asarray(depth_mm)
    validate_inputs(depth_mm, intrinsics, cube, line_positions_mm, wavelengths_nm, calibration)
    counts: dict[str, int] = {"depth_pixels": int(depth_mm.size)}
    valid = np.isfinite(depth_mm) & (depth_mm > 0)
    scan = _Scan(calibration, depth_stage_position_mm, cube, line_positions_mm, wavelengths_nm)
    fp = _footprint_of(depth_mm, valid, intrinsics, scan, options)
    if fp is not None:
        from dataclasses import replace

        rest = {
            "options": replace(options, footprint_crop=False),
            "spectral": spectral,
            "radiometry": radiometry,
            "bad_mask": bad_mask,
        }
        return _fuse_footprint(fp, depth_mm, intrinsics, scan, rest)
    counts["invalid_depth"] = int((~valid).sum())
    depth_mm, valid = _without_flying_pixels(depth_mm, valid, intrinsics, options, counts)
    prj = _project(depth_mm, valid, intrinsics, scan, options)
    keep = _in_view(prj, cube.shape, counts)
    keep = _unoccluded(keep, prj, valid, intrinsics, calibration, options, counts)
    sel = np.flatnonzero(keep)
    spectra = _sample_spectra(cube, prj.u[sel], prj.v[sel], options, spectral, radiometry, bad_mask)
    counts["fused"] = int(len(sel))
    cloud = _spectral_cloud(prj, sel, spectra, scan, depth_mm.shape, intrinsics, options, counts)
    cloud.dark_frame_subtracted = bool(radiometry is not None and radiometry.dark is not None)
    cloud.flat_fielded = bool(radiometry is not None and radiometry.gain is not None)
    return cloud


def _footprint_of(
    depth_mm: np.ndarray,
    valid: np.ndarray,
    intrinsics: PinholeIntrinsics,
    scan: _Scan,
    options: FusionOptions,
) -> Footprint | None:
    """The window of the depth image around the scan's footprint, when ``options`` crop to it
    (None: fuse the whole image)."""
    calibration, positions = scan.calibration, scan.line_positions_mm
    if (
        not options.footprint_crop
        or positions is None
        or options.positions not in ("recorded", "constant_speed")
    ):
        return None
    first = float(positions[0])
    if options.positions == "recorded":
        pos_fp = monotonic_positions(positions)[0]

        def u_of(p):
            return calibration.u_from_positions(p, pos_fp)
    else:

        def u_of(p):
            return calibration.u_from_positions(p, None, first_line_position_mm=first)

    lines, pixels = scan.cube.shape[:2]
    return scan_footprint(
        depth_mm, valid, intrinsics, calibration, scan.depth_stage_position_mm, u_of, lines, pixels
    )


def _without_flying_pixels(
    depth_mm: np.ndarray,
    valid: np.ndarray,
    intrinsics: PinholeIntrinsics,
    options: FusionOptions,
    counts: dict[str, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The depth image with its flying pixels repaired (or dropped from ``valid``, or kept), as
    ``options.flying_pixels`` says; their numbers go into ``counts``."""
    if options.flying_pixels == "keep":
        return depth_mm, valid
    if options.flying_pixels not in ("repair", "drop"):
        raise FusionError(
            f"options.flying_pixels is {options.flying_pixels!r}; expected 'repair', 'drop' or 'keep'"
        )
    fly = flying_pixels(
        depth_mm, intrinsics.fx, options.max_stretch
    )  # a mixed ToF return is no surface point
    if (
        options.flying_pixels == "repair"
    ):  # ... but its pixel is: back to the surface it mostly sees
        depth_mm = repair_flying_pixels(depth_mm, fly, intrinsics.fx, options.max_stretch)
        lost = fly & ~np.isfinite(depth_mm)
        counts["flying_pixels_repaired"] = int((fly & ~lost).sum())
        fly = lost
    counts["flying_pixels"] = int(fly.sum())
    return depth_mm, valid & ~fly


def _project(
    depth_mm: np.ndarray,
    valid: np.ndarray,
    intrinsics: PinholeIntrinsics,
    scan: _Scan,
    options: FusionOptions,
) -> _Projected:
    """The valid depth pixels unprojected (range offset removed) and projected into the cube
    (Eq. 1-8)."""
    calibration = scan.calibration
    grid = calibration.depth_points(intrinsics.unproject(depth_mm))  # (H, W, 3) depth frame
    flat = np.flatnonzero(valid)
    pts = grid.reshape(-1, 3)[flat]
    p_star, v, x_cam = calibration.project(pts, scan.depth_stage_position_mm)
    u, smoothed = _line_coordinate(p_star, scan.line_positions_mm, calibration, options)
    return _Projected(grid, flat, pts, p_star, u, v, x_cam, smoothed)


def _line_coordinate(
    p_star: np.ndarray,
    line_positions_mm: np.ndarray | None,
    calibration: PushbroomModel,
    options: FusionOptions,
) -> tuple[np.ndarray, bool]:
    """The cube line coordinate ``u`` of each point's imaging stage position, from the recorded line
    positions or the constant-speed model; and whether the recorded positions were smoothed."""
    if options.positions == "recorded":
        if line_positions_mm is None:
            raise FusionError(
                "line_positions_mm is missing; fusion with options.positions='recorded' needs "
                "the recorded stage position of every line"
            )
        pos, smoothed = monotonic_positions(line_positions_mm)
        return calibration.u_from_positions(p_star, pos), smoothed
    if options.positions == "constant_speed":
        if line_positions_mm is None:
            raise FusionError(
                "line_positions_mm is missing: the constant-speed model needs the first line's position"
            )
        return calibration.u_from_positions(
            p_star, None, first_line_position_mm=float(line_positions_mm[0])
        ), False
    raise FusionError(
        f"options.positions is {options.positions!r}; expected 'recorded' or 'constant_speed'"
    )


def _in_view(prj: _Projected, cube_shape: tuple[int, ...], counts: dict[str, int]) -> np.ndarray:
    """Points in front of the camera, inside the scan and inside the line; the others counted."""
    lines, pixels = cube_shape[:2]
    u, v = prj.u, prj.v
    with np.errstate(invalid="ignore"):
        behind = ~(prj.x_cam[:, 2] > 0)
        in_scan = np.isfinite(u) & (u >= 0) & (u <= lines - 1)
        in_line = np.isfinite(v) & (v >= 0) & (v <= pixels - 1)
    counts["behind_camera"] = int(behind.sum())
    counts["outside_scan"] = int((~behind & ~in_scan).sum())
    counts["outside_line"] = int((~behind & in_scan & ~in_line).sum())
    return ~behind & in_scan & in_line


def _unoccluded(
    keep: np.ndarray,
    prj: _Projected,
    valid: np.ndarray,
    intrinsics: PinholeIntrinsics,
    calibration: PushbroomModel,
    options: FusionOptions,
    counts: dict[str, int],
) -> np.ndarray:
    """``keep`` without the points ``options.occlusion`` finds hidden (z-buffer, then ray cast)."""
    if options.occlusion in ("zbuffer", "raycast"):
        dist = np.linalg.norm(prj.x_cam, axis=1)
        occ = zbuffer_occluded(
            prj.u, prj.v, dist, keep, calibration.line_pixels, options.zbuffer_tolerance_mm
        )
        counts["occluded_zbuffer"] = int(occ.sum())
        keep = keep & ~occ
    if options.occlusion == "raycast":
        # an occluder lies on the ray to the camera at the point's imaging time, so it is itself in
        # the view plane then, at the same (u, v): only the surface inside the scan can occlude
        swath = np.zeros(valid.size, bool)
        swath[prj.flat[keep]] = True
        swath = ndimage.binary_dilation(swath.reshape(valid.shape), iterations=2) & valid
        occ = ray_occluded(
            prj.grid, swath, intrinsics.fx, prj.pts, prj.x_cam, calibration, keep, options
        )
        counts["occluded_raycast"] = int(occ.sum())
        keep = keep & ~occ
    elif options.occlusion not in ("zbuffer", "none"):
        raise FusionError(
            f"options.occlusion is {options.occlusion!r}; expected 'raycast', 'zbuffer' or 'none'"
        )
    return keep


def _sample_spectra(
    cube: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    options: FusionOptions,
    spectral,
    radiometry,
    bad_mask: np.ndarray | None,
) -> np.ndarray:
    """The cube's spectra at (u, v): dark-subtracted and flat-fielded with ``radiometry``, corrected
    for smile, keystone and bad pixels with ``spectral`` and ``bad_mask``."""
    _, pixels, bands = cube.shape

    def recorded(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
        return sample_cube(cube, uu, vv, options.block_bytes, options.release_pages)

    if radiometry is not None:
        if radiometry.shape not in (None, (pixels, bands)):
            raise FusionError(
                f"the dark / flat-field frames are {radiometry.shape[0]} x {radiometry.shape[1]}, "
                f"the cube's lines are {pixels} x {bands}"
            )
        recorded = radiometry.wrap(recorded)
    if spectral is None and (bad_mask is None or not np.any(bad_mask)):
        return recorded(u, v)
    from .spectral import sample_corrected

    if (
        spectral is None
    ):  # bad pixels (the white reference's dead ones) only: their neighbours stand in

        def none(vv: np.ndarray, bb: np.ndarray) -> np.ndarray:
            return np.zeros(np.broadcast(vv, bb).shape)

        return sample_corrected(
            recorded, u, v, pixels, bands, none, none, np.asarray(bad_mask, bool)
        )
    if (spectral.pixels, spectral.bands) != (pixels, bands):
        raise FusionError(
            f"the spectral calibration is for a {spectral.pixels} x {spectral.bands} frame, "
            f"the cube's lines are {pixels} x {bands}"
        )
    bad = (
        spectral.bad_mask()
        if bad_mask is None
        else spectral.bad_mask() | np.asarray(bad_mask, bool)
    )
    return sample_corrected(recorded, u, v, pixels, bands, spectral.smile, spectral.keystone, bad)


def _spectral_cloud(
    prj: _Projected,
    sel: np.ndarray,
    spectra: np.ndarray,
    scan: _Scan,
    shape: tuple[int, ...],
    intrinsics: PinholeIntrinsics,
    options: FusionOptions,
    counts: dict[str, int],
) -> SpectralCloud:
    """The points ``sel`` as a cloud in its frame (station when the calibration knows the depth
    pose, else the depth sensor's): rigid as at depth time, with their view vectors (camera centre
    minus point, at imaging time) and imaging displacements."""
    calibration, dsp = scan.calibration, scan.depth_stage_position_mm
    lines, pixels, bands = scan.cube.shape
    d2c = calibration.depth_to_camera
    pose = calibration.depth_pose_station
    r_cam = (
        d2c.rotation.T if pose is None else pose.rotation @ d2c.rotation.T
    )  # camera -> cloud frame
    points = prj.pts[sel] if pose is None else pose.apply(prj.pts[sel])
    motion = r_cam @ np.asarray(calibration.platform_motion_camera, float)
    rows, cols = np.divmod(prj.flat[sel], shape[1])
    wl = scan.wavelengths_nm if scan.wavelengths_nm is not None else np.arange(bands)
    return SpectralCloud(
        points_mm=points,
        spectra=spectra,
        wavelengths_nm=np.asarray(wl, float),
        grid_index=np.stack([rows, cols], 1),
        grid_shape=(shape[0], shape[1]),
        view_origin_mm=-(prj.x_cam[sel] @ r_cam.T),
        quantity="dn",
        attributes={
            "u": prj.u[sel].astype(np.float32),
            "v": prj.v[sel].astype(np.float32),
            "stage_position_mm": prj.p_star[sel],
        },
        imaging_shift_mm=(prj.p_star[sel] - dsp)[:, None] * motion[None, :],
        frame="depth" if pose is None else "station",
        depth_pose_station=pose,
        depth_intrinsics=intrinsics,
        meta={
            "depth_stage_position_mm": float(dsp),
            "platform_motion": motion.tolist(),
            "positions": options.positions,
            "positions_smoothed": prj.smoothed,
            "occlusion": options.occlusion,
            "counts": counts,
            "cube_shape": [lines, pixels, bands],
            "calibration_station": calibration.station_id,
            "calibration_model": calibration.model,
        },
    )


# ------------------------------------------------------------------------------ visibility
def zbuffer_occluded(
    u: np.ndarray,
    v: np.ndarray,
    dist: np.ndarray,
    keep: np.ndarray,
    pixels: int,
    tolerance_mm: float,
) -> np.ndarray:
    """Points farther than the nearest point on the same cube pixel by more than ``tolerance_mm``."""
    idx = np.flatnonzero(keep)
    out = np.zeros(len(u), bool)
    if len(idx) == 0:
        return out
    key = np.rint(u[idx]).astype(np.int64) * pixels + np.rint(v[idx]).astype(np.int64)
    order = np.lexsort((dist[idx], key))
    k_sorted = key[order]
    first = np.r_[True, k_sorted[1:] != k_sorted[:-1]]
    nearest = np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
    d_sorted = dist[idx][order]
    occluded = d_sorted > d_sorted[nearest] + tolerance_mm
    out[idx[order[occluded]]] = True
    return out


def ray_occluded(
    grid: np.ndarray,
    surface_mask: np.ndarray,
    fx: float,
    pts: np.ndarray,
    x_cam: np.ndarray,
    calibration: PushbroomModel,
    keep: np.ndarray,
    options: FusionOptions,
) -> np.ndarray:
    """Points whose ray to the camera centre at their imaging time meets the depth surface.

    In the camera frame at depth time the point is ``Q`` and, at its imaging time, the camera
    centre is at ``Q - x_cam`` (the platform has carried the point to ``x_cam``); mapped back to
    the depth frame that is the ray's target. The surface is the organised depth grid
    triangulated without jump triangles (:func:`processing.depthgrid.grid_triangles`), over
    ``surface_mask`` (the pixels that can occlude)."""
    import open3d as o3d

    out = np.zeros(len(pts), bool)
    idx = np.flatnonzero(keep)
    tris = grid_triangles(grid, surface_mask, fx, options.max_stretch)
    if len(idx) == 0 or len(tris) == 0:
        return out
    d2c = calibration.depth_to_camera
    # direction point -> camera, rotated into the depth frame (a pure rotation of -x_cam)
    to_cam = -(x_cam[idx] @ d2c.rotation)
    length = np.linalg.norm(to_cam, axis=1)
    direction = to_cam / length[:, None]
    origin = pts[idx] + direction * options.ray_clearance_mm
    scene = o3d.t.geometry.RaycastingScene()
    verts = np.nan_to_num(grid.reshape(-1, 3)).astype(np.float32)
    mesh = o3d.t.geometry.TriangleMesh()
    # open3d's stubs give Tensor(np_array) no default dtype/device (the library has them)
    mesh.vertex.positions = o3d.core.Tensor(verts)  # type: ignore[call-overload]
    mesh.triangle.indices = o3d.core.Tensor(tris.astype(np.int32))  # type: ignore[call-overload]
    scene.add_triangles(mesh)
    rays = np.concatenate([origin, direction], 1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # type: ignore[call-overload]
    out[idx] = t_hit < (length - options.ray_clearance_mm)
    return out


# ------------------------------------------------------------------------------ sampling
def sample_cube(
    cube: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    block_bytes: int = 32 << 20,
    release_pages: bool = True,
) -> np.ndarray:
    """Bilinear samples (N, bands) float32 of ``cube[u, v, :]`` at fractional (u, v), streamed.

    Points are visited in order of their line; each block of lines is gathered from directly
    (no copy of the block) and a memmap's pages are released right after, so the resident cube
    data never exceed one block; blocks no point needs are never read.
    """
    lines, pixels, bands = cube.shape
    n = len(u)
    out = np.empty((n, bands), np.float32)
    if n == 0:
        return out
    # a plain array over the same buffer: the gathers skip numpy.memmap's per-index bookkeeping
    samples = np.asarray(cube).reshape(lines * pixels, bands)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, lines - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, pixels - 2)
    fu = (u - u0).astype(np.float32)
    fv = (v - v0).astype(np.float32)
    order = np.argsort(u0, kind="stable")
    line_bytes = pixels * bands * cube.dtype.itemsize
    per_block = max(1, int(block_bytes // line_bytes) - 1)
    su = u0[order]
    start = 0
    while start < n:
        a = int(su[start])
        b = a + per_block  # point lines a .. b-1, reading a .. b
        stop = int(np.searchsorted(su, b, side="left"))
        sel = order[start:stop]
        at = (
            u0[sel] * pixels + v0[sel]
        )  # the (u0, v0) sample; the others are +1, +pixels, +pixels+1
        wu, wv = fu[sel, None], fv[sel, None]
        acc = samples[at].astype(np.float32)
        acc *= (1 - wu) * (1 - wv)
        for step, weight in ((1, (1 - wu) * wv), (pixels, wu * (1 - wv)), (pixels + 1, wu * wv)):
            corner = samples[at + step].astype(np.float32)
            corner *= weight
            acc += corner
        out[sel] = acc
        del acc, corner
        if release_pages:
            release_memmap_pages(cube, a, min(b + 1, lines))
        start = stop
    return out


def release_memmap_pages(cube: np.ndarray, line_a: int, line_b: int) -> None:
    """Drop the process's mapping of lines ``[line_a, line_b)`` of a memmap cube (MADV_DONTNEED):
    the data stay in the file and the page cache, but no longer count against this process.
    A no-op for in-memory arrays and where the platform lacks madvise."""
    mm = getattr(cube, "base", None)
    # only the memmap that owns its mapping: a slice's page ranges are not its line ranges
    if (
        not isinstance(mm, mmap.mmap)
        or not hasattr(mmap, "MADV_DONTNEED")
        or not cube.flags.c_contiguous
    ):
        return
    line_bytes = int(np.prod(cube.shape[1:])) * cube.dtype.itemsize
    start = int(getattr(cube, "offset", 0)) + line_a * line_bytes
    stop = int(getattr(cube, "offset", 0)) + line_b * line_bytes
    # memmap maps from an allocation-granularity-aligned offset; the buffer starts there
    map_start = int(getattr(cube, "offset", 0)) - (
        int(getattr(cube, "offset", 0)) % mmap.ALLOCATIONGRANULARITY
    )
    page = mmap.PAGESIZE
    lo = ((start - map_start) // page) * page
    hi = ((stop - map_start) // page) * page  # whole pages only; partial ones stay mapped
    if hi > lo:
        try:
            mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
        except (OSError, ValueError):
            pass
