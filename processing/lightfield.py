"""3-D light-field features of surface points (001_..., section "3D light field feature extraction",
Fig. 1C and Fig. 2).

Normals come from the organised depth point cloud (H, W, 3): the paper fits a plane by local SVD to
the points of each 3 x 3 sliding window. The plane normal is the right singular vector of the
smallest singular value of the centred window points, i.e. the eigenvector of the smallest
eigenvalue of their 3 x 3 scatter matrix, so :func:`normals_svd` builds the per-pixel scatter from
box-filtered sums (an integral image: O(1) per pixel for any window) and eigen-decomposes all of
them in one batched :func:`numpy.linalg.eigh`. :func:`normals_svd_reference` is the literal
per-window SVD (for tests), :func:`normals_cross` the fast equivalent (cross product of central
differences, no eigen-decomposition); ``benchmarks/bench_correction.py`` compares their accuracy
against the sim's true normals and their speed.

The plane fit of the SVD is a *total* least-squares fit: it assumes isotropic noise. A depth
camera's noise is along its pixel rays (the pixel direction is exact, the range is not), and a
total least-squares plane through points scattered along oblique rays tilts away from the rays:
measured in the sim on flat leaves seen at 30-60 degrees, the 7 x 7 SVD normals overstate the
view and incidence angles by about 1 degree, which biases the reference prediction by 1.5-2 %.
:func:`normals_ray` fits the same plane as an ordinary least-squares regression along the rays
instead (a plane ``n . P = d`` through points ``P = z (a, b, 1)`` of a camera at the origin is
``1/z = (n . (a, b, 1)) / d``: linear in the exact ray coordinates ``(a, b)``, with the noise
only in ``1/z``), which is unbiased for ray noise and needs only 2 x 2 solves, no
eigen-decomposition. It needs the depth camera's centre in the points' frame.

The paper's 8 features per point (Fig. 1C), for a lamp at ``L``, a viewer at ``V``, a point ``P`` with
unit normal ``n``:

* ``d_p = |L - P|`` distance to the lamp, ``d_v = |V - P|`` distance to the (spectral) camera;
* ``theta_p`` incidence angle between ``n`` and ``L - P``; ``theta_v`` view angle between ``n``
  and ``V - P``;
* ``theta`` the angle between the projections of ``L - P`` and ``V - P`` on the surface plane
  (the relative azimuth of an isotropic BRDF, ``f(theta_i, theta_o, phi)``);
* ``x, y, z`` the point in the station frame.

Several lamps: the reference DN is the *sum* of every lamp's contribution, each a function of
that lamp's ``(d_p, theta_p, theta)`` and the shared ``(d_v, theta_v)``. The features are therefore
one lamp-dependent set per lamp concatenated with the lamp-independent ones, in the paper's order
``d_p[0..L-1], d_v, theta_p[0..L-1], theta_v, theta[0..L-1], x, y, z`` (for one lamp exactly the
paper's 8). One model on the concatenated vector can represent the sum (an MLP approximates any
continuous function of its inputs), where one model per lamp could not be trained: the camera
sees only the sum, never one lamp's share. Lamps are ordered as configured.

Angles are in degrees, distances and coordinates in mm. Points without a valid normal get NaN
features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from drivers.geometry import distort_normalized

__all__ = [
    "normals_svd",
    "normals_ray",
    "normals_svd_reference",
    "normals_cross",
    "neighbour_spread",
    "orient_normals",
    "feature_names",
    "shadowed",
    "surface_edges",
    "light_field_features",
    "LightField",
    "feature_subset",
]


# ------------------------------------------------------------------------------ normals
def check_grid(points: np.ndarray) -> np.ndarray:
    """``points`` as a float organised cloud (H, W, 3) of at least 3 x 3; ValueError naming the
    shape otherwise."""
    p = np.asarray(points, float)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"organised point cloud must have shape (H, W, 3), got {p.shape}")
    if p.shape[0] < 3 or p.shape[1] < 3:
        raise ValueError(f"organised point cloud is too small for a 3 x 3 window: {p.shape}")
    return p


def box_sum(a: np.ndarray, k: int) -> np.ndarray:
    """Sum of ``a`` (H, W, ...) over the k x k window centred on each pixel (zero padding), by
    an integral image."""
    r = k // 2
    pad = [(r + 1, r), (r + 1, r)] + [(0, 0)] * (a.ndim - 2)
    s = np.pad(a, pad).cumsum(0).cumsum(1)
    return s[k:, k:] - s[:-k, k:] - s[k:, :-k] + s[:-k, :-k]


def normals_svd(
    points: np.ndarray,
    window: int = 3,
    min_points: int = 5,
    return_quality: bool = False,
    mask: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Unit normals (H, W, 3) of an organised cloud (H, W, 3; NaN invalid) by a least-squares
    plane over each ``window`` x ``window`` neighbourhood (001_..., Fig. 2B), vectorised.

    A pixel gets a normal when it is valid and at least ``min_points`` of its window are. The
    sign is arbitrary (see :func:`orient_normals`). ``mask`` (H, W) limits the eigen-decomposition
    to the pixels that need a normal (the window sums still see every valid point). With ``return_quality`` also returns the
    surface variation ``lambda_min / (lambda_0 + lambda_1 + lambda_2)`` (0 on a plane, 1/3 for
    isotropic scatter), high on noisy or crumpled windows. A window across a depth step fits a
    plane along the view ray instead (the paper's Discussion, "Normal vector estimation"):
    :func:`neighbour_spread` finds those.
    """
    p = check_grid(points)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd size >= 3, got {window}")
    valid = np.all(np.isfinite(p), axis=2)
    # centre on the cloud mean: the scatter is a difference of large sums otherwise
    centre = p[valid].mean(0) if valid.any() else np.zeros(3)
    q = np.where(valid[..., None], p - centre, 0.0)
    n = box_sum(valid.astype(float), window)
    s1 = box_sum(q, window)
    iu = np.array([0, 0, 0, 1, 1, 2]), np.array([0, 1, 2, 1, 2, 2])
    s2 = box_sum(q[..., iu[0]] * q[..., iu[1]], window)
    ok = valid & (n >= min_points)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    sel = np.flatnonzero(ok)
    cnt = n.reshape(-1)[sel][:, None]
    mean = s1.reshape(-1, 3)[sel] / cnt
    cov6 = s2.reshape(-1, 6)[sel] / cnt - mean[:, iu[0]] * mean[:, iu[1]]
    cov = np.empty((len(sel), 3, 3))
    for k, (i, j) in enumerate(zip(*iu)):
        cov[:, i, j] = cov6[:, k]
        cov[:, j, i] = cov6[:, k]
    w, v = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = np.full(p.shape, np.nan)
    normals.reshape(-1, 3)[sel] = v[:, :, 0]
    if not return_quality:
        return normals
    quality = np.full(p.shape[:2], np.nan)
    quality.reshape(-1)[sel] = np.clip(w[:, 0], 0, None) / np.clip(w.sum(-1), 1e-12, None)
    return normals, quality


def normals_ray(
    points: np.ndarray,
    origin: np.ndarray,
    window: int = 7,
    min_points: int = 5,
    mask: np.ndarray | None = None,
    return_residual: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Unit normals (H, W, 3; facing ``origin``) of an organised cloud (H, W, 3; NaN invalid)
    seen by a depth camera centred at ``origin`` (3,), by a least-squares plane along the rays
    over each ``window`` x ``window`` neighbourhood (see the module doc: unbiased for range
    noise, where :func:`normals_svd` is not).

    The rays are expressed in a frame centred on ``origin`` with its axis toward the cloud's
    centroid (any such frame works: ``(a, b) = (x/z, y/z)`` does not change along a ray), and
    ``1/z`` is regressed on ``(a, b)`` in each window from box-filtered sums. ``mask`` (H, W)
    limits the solve to the pixels that need a normal. With ``return_residual`` also returns the
    RMS range residual (mm, (H, W)) of each window's fit: about the depth noise on a smooth
    surface, large where the window straddles a fold, a leaf margin or another surface, i.e.
    where the normal is not the surface's (:func:`processing.correction.correct_cloud` flags them).
    """
    p = check_grid(points)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd size >= 3, got {window}")
    o = np.asarray(origin, float).reshape(3)
    valid = np.all(np.isfinite(p), axis=2)
    out = np.full(p.shape, np.nan)
    resid = np.full(p.shape[:2], np.nan)
    if not valid.any():
        return (out, resid) if return_residual else out
    axis = p[valid].mean(0) - o
    axis /= np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    ex = np.cross(helper, axis)
    ex /= np.linalg.norm(ex)
    rot = np.stack([ex, np.cross(axis, ex), axis])  # rows: the local frame's axes
    q = (np.where(valid[..., None], p, 0.0) - o) @ rot.T
    z = q[..., 2]
    valid &= z > 0
    zs = np.where(valid, z, 1.0)
    scale = float(np.median(z[valid]))
    a, b, w = q[..., 0] / zs, q[..., 1] / zs, scale / zs
    # centre on global means: the box sums are differences of large cumulative sums otherwise
    a0, b0, w0 = a[valid].mean(), b[valid].mean(), w[valid].mean()
    a, b, w = (np.where(valid, v - m, 0.0) for v, m in ((a, a0), (b, b0), (w, w0)))
    stack = np.stack([valid.astype(float), a, b, w, a * a, a * b, b * b, a * w, b * w, w * w], -1)
    s = box_sum(stack, window)
    ok = valid & (s[..., 0] >= min_points)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    sel = np.flatnonzero(ok)
    t = s.reshape(-1, 10)[sel]
    n = t[:, 0]
    ma, mb, mw = t[:, 1] / n, t[:, 2] / n, t[:, 3] / n
    saa = t[:, 4] / n - ma * ma
    sab = t[:, 5] / n - ma * mb
    sbb = t[:, 6] / n - mb * mb
    saw = t[:, 7] / n - ma * mw
    sbw = t[:, 8] / n - mb * mw
    det = saa * sbb - sab * sab
    with np.errstate(divide="ignore", invalid="ignore"):
        ca = (sbb * saw - sab * sbw) / det
        cb = (saa * sbw - sab * saw) / det
    c1 = (mw + w0) - ca * (ma + a0) - cb * (mb + b0)  # intercept in the uncentred coordinates
    # 1/z = ca a + cb b + c1 (scaled) is the plane with normal (ca, cb, c1) in the local frame
    nl = np.column_stack([ca, cb, c1])
    nl /= np.linalg.norm(nl, axis=1, keepdims=True)
    nl[~(np.isfinite(nl).all(1) & (det > 0))] = np.nan
    nl[nl[:, 2] > 0] *= -1.0  # face the camera (the local z axis points away from it)
    out.reshape(-1, 3)[sel] = nl @ rot
    if not return_residual:
        return out
    sww = t[:, 9] / n - mw * mw
    var = np.clip(sww - ca * saw - cb * sbw, 0.0, None)  # residual variance of the regression
    zc = scale / (mw + w0)  # range at the window, from its mean 1/z
    resid.reshape(-1)[sel] = np.sqrt(var) * zc * zc / scale  # d(1/z) -> dz
    return out, resid


def neighbour_spread(points: np.ndarray, window: int = 3) -> np.ndarray:
    """Largest distance (mm, (H, W)) from each point to a valid point of its window: a few
    times the pixel footprint on a smooth surface, large where the window straddles a depth
    step, so its normal is not the surface's. NaN for invalid points."""
    p = check_grid(points)
    r = window // 2
    pad = np.pad(p, [(r, r), (r, r), (0, 0)], constant_values=np.nan)
    h, w = p.shape[:2]
    out = np.zeros((h, w))
    for dy in range(window):
        for dx in range(window):
            d = np.linalg.norm(pad[dy : dy + h, dx : dx + w] - p, axis=-1)
            out = np.fmax(out, d)
    out[~np.isfinite(p).all(-1)] = np.nan
    return out


def normals_svd_reference(points: np.ndarray, window: int = 3, min_points: int = 5) -> np.ndarray:
    """The literal method of 001_... (Fig. 2B): SVD of the centred points of every window.
    Slow (one SVD per pixel, batched); for tests and the benchmark."""
    p = check_grid(points)
    r = window // 2
    pad = np.pad(p, [(r, r), (r, r), (0, 0)], constant_values=np.nan)
    win = sliding_window_view(pad, (window, window), axis=(0, 1))  # (H, W, 3, k, k)
    win = win.reshape(p.shape[0], p.shape[1], 3, -1).transpose(0, 1, 3, 2)  # (H, W, k*k, 3)
    good = np.all(np.isfinite(win), axis=-1)
    cnt = good.sum(-1)
    ok = np.all(np.isfinite(p), axis=2) & (cnt >= min_points)
    w0 = np.where(good[..., None], win, 0.0)
    mean = w0.sum(-2) / np.maximum(cnt, 1)[..., None]
    centred = np.where(good[..., None], win - mean[..., None, :], 0.0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    normals = vt[..., -1, :]
    normals[~ok] = np.nan
    return normals


def normals_cross(points: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) as the cross product of the central differences along rows and
    columns: the plane through the 4-neighbours, no eigen-decomposition. Falls back to one-sided
    differences where a neighbour is invalid; NaN where neither side is."""
    p = check_grid(points)
    pad = np.pad(p, [(1, 1), (1, 1), (0, 0)], constant_values=np.nan)
    c = pad[1:-1, 1:-1]

    def diff(fwd: np.ndarray, bwd: np.ndarray) -> np.ndarray:
        central = fwd - bwd
        one_f = fwd - c
        one_b = c - bwd
        out = np.where(np.isfinite(central), central, np.where(np.isfinite(one_f), one_f, one_b))
        return out

    du = diff(pad[1:-1, 2:], pad[1:-1, :-2])
    dv = diff(pad[2:, 1:-1], pad[:-2, 1:-1])
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    bad = ~np.isfinite(n).all(-1) | (norm[..., 0] <= 0) | ~np.isfinite(c).all(-1)
    n[bad] = np.nan
    return n


def orient_normals(normals: np.ndarray, points: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Flip normals (..., 3) to face ``toward`` (a point (3,) or per-point (..., 3)), e.g. the
    camera that saw them: a visible surface faces its camera."""
    n = np.array(normals, float, copy=True)
    to = np.asarray(toward, float) - np.asarray(points, float)
    flip = np.einsum("...i,...i->...", n, to) < 0
    n[flip] *= -1.0
    return n


# ------------------------------------------------------------------------------ features
def feature_names(n_lamps: int = 1) -> list[str]:
    """Column names of :func:`light_field_features` for ``n_lamps`` lamps (paper order)."""
    if n_lamps < 1:
        raise ValueError(f"need at least one lamp, got {n_lamps}")
    sfx = (lambda k: "") if n_lamps == 1 else (lambda k: f"[{k}]")
    return (
        [f"d_p{sfx(k)}" for k in range(n_lamps)]
        + ["d_v"]
        + [f"theta_p{sfx(k)}" for k in range(n_lamps)]
        + ["theta_v"]
        + [f"theta{sfx(k)}" for k in range(n_lamps)]
        + ["x", "y", "z"]
    )


def feature_subset(names: list[str], kind: str) -> list[int]:
    """Column indices of the paper's input sets: ``"8"`` (all), ``"5"`` (distances and angles),
    ``"3"`` (x, y, z)."""
    if kind == "8":
        return list(range(len(names)))
    if kind == "5":
        return [i for i, n in enumerate(names) if n not in ("x", "y", "z")]
    if kind == "3":
        return [names.index(c) for c in ("x", "y", "z")]
    raise ValueError(f"feature set must be '3', '5' or '8', got {kind!r}")


@dataclass
class LightField:
    """Features (N, F) with their column ``names``; NaN rows where the normal was missing."""

    features: np.ndarray
    names: list[str]

    @property
    def valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.features), axis=1)


def light_field_features(
    points_mm: np.ndarray,
    normals: np.ndarray,
    view_origin_mm: np.ndarray,
    lamp_positions_mm: np.ndarray,
    chunk: int = 1 << 16,
) -> LightField:
    """The light-field features of 001_... (Fig. 1C) for points (N, 3) with unit normals (N, 3),
    seen from ``view_origin_mm`` ((3,) or per point (N, 3): the pushbroom camera moves relative
    to the platform) and lit by lamps at ``lamp_positions_mm`` ((L, 3) or (3,)), all in one frame.

    Normals are oriented toward the viewer first (a surface the camera sees faces it), so
    ``theta_v <= 90`` and ``theta_p > 90`` means the lamp is behind the surface. Computed in
    blocks of ``chunk`` points, whose temporaries stay in the CPU cache (a 10^6-point image in
    about a third of the time of whole-array passes).
    """
    p = np.asarray(points_mm, float).reshape(-1, 3)
    n = np.asarray(normals, float).reshape(-1, 3)
    if n.shape != p.shape:
        raise ValueError(f"normals shape {n.shape} does not match points {p.shape}")
    lamps = np.atleast_2d(np.asarray(lamp_positions_mm, float))
    if lamps.ndim != 2 or lamps.shape[1] != 3 or len(lamps) == 0:
        raise ValueError(
            f"lamp_positions_mm must be (L, 3) with L >= 1, got {np.shape(lamp_positions_mm)}"
        )
    vo = np.asarray(view_origin_mm, float)
    if vo.shape not in ((3,), p.shape):
        raise ValueError(f"view_origin_mm must be (3,) or {p.shape}, got {vo.shape}")
    n_l = len(lamps)
    feats = np.empty((len(p), 3 * n_l + 5))
    for s in range(0, len(p), chunk):
        e = min(s + chunk, len(p))
        _features_block(p[s:e], n[s:e], vo if vo.ndim == 1 else vo[s:e], lamps, feats[s:e])
    return LightField(feats, feature_names(n_l))


def _unit(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.sqrt(np.einsum("ij,ij->i", a, a))
    with np.errstate(invalid="ignore", divide="ignore"):
        return a / norm[:, None], norm


def _angle_unit_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between unit vectors (N, 3)."""
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def _features_block(
    p: np.ndarray, n: np.ndarray, vo: np.ndarray, lamps: np.ndarray, out: np.ndarray
) -> None:
    n_l = len(lamps)
    v, d_v = _unit(vo - p)
    nn, _ = _unit(n)
    flip = np.einsum("ij,ij->i", nn, v) < 0  # orient toward the viewer
    nn[flip] *= -1.0
    has_n = np.isfinite(nn).all(1)
    out[:, n_l] = d_v
    out[:, 2 * n_l + 1] = _angle_unit_deg(nn, v)
    v_t, v_t_norm = _unit(v - np.einsum("ij,ij->i", v, nn)[:, None] * nn)
    for k, lamp in enumerate(lamps):
        lu, d = _unit(lamp - p)
        out[:, k] = d
        out[:, n_l + 1 + k] = _angle_unit_deg(nn, lu)
        l_t, l_t_norm = _unit(lu - np.einsum("ij,ij->i", lu, nn)[:, None] * nn)
        # undefined when either direction is along the normal: no azimuth, take 0
        degenerate = (l_t_norm < 1e-9) | (v_t_norm < 1e-9)
        az = _angle_unit_deg(l_t, v_t)
        out[:, 2 * n_l + 2 + k] = np.where(degenerate & has_n, 0.0, az)
    out[:, 3 * n_l + 2 :] = p
    out[~has_n] = np.nan


def shadowed(
    points_mm: np.ndarray,
    lamp_mm: np.ndarray,
    depth_mm: np.ndarray,
    intrinsics,
    depth_pose,
    start_mm: float = 6.0,
    step_mm: float = 5.0,
    max_mm: float = 300.0,
    tol_mm: float = 3.0,
    thickness_mm: float = 25.0,
    chunk: int = 8192,
) -> np.ndarray:
    """Cast-shadow test in the depth image ("screen-space" shadows): True where the segment from
    a point (N, 3) toward the lamp passes behind the surface the depth camera sees, within
    ``thickness_mm`` of it, i.e. through a leaf or object that blocks the lamp.

    The paper could not correct occlusion ("our correction method did not work well on the
    illumination effect caused by occlusion"): a reference model of light-field features cannot
    know another leaf is in the way, so shadowed points are flagged (and excluded from the
    reference training set) instead. ``depth_mm`` is the z-depth image of the depth camera with
    ``intrinsics`` and pose ``depth_pose`` (camera -> the points' frame). Samples outside the
    image or beyond the depth map are not evidence of a blocker.
    """
    p = np.asarray(points_mm, float).reshape(-1, 3)
    lamp = np.asarray(lamp_mm, float).reshape(3)
    z = np.asarray(depth_mm, float)
    h, w = z.shape
    z_at = np.append(z.ravel(), np.nan)  # the last entry stands for "outside the image"
    inv = depth_pose.inverse()
    rt = inv.rotation.T
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    lens = intrinsics.distortion if intrinsics.has_distortion else None
    steps = np.arange(start_mm, max_mm, step_mm)
    out = np.zeros(len(p), bool)
    # the segment is a line in the camera frame too: move each point and its direction once and
    # walk the samples' x, y, z as (n, steps) arrays (not every sample through the pose and
    # intrinsics as (n, steps, 3) arrays: ~3x faster, the same answers)
    for s in range(0, len(p), chunk):
        q = p[s : s + chunk]
        to_l = lamp - q
        dist = np.linalg.norm(to_l, axis=1, keepdims=True)
        d = to_l / np.maximum(dist, 1e-9)
        t = np.minimum(steps[None, :], dist - 1.0)  # never past the lamp
        qc = q @ rt + inv.translation
        dc = d @ rt
        zc = dc[:, 2:3] * t
        zc += qc[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = dc[:, 0:1] * t
            x += qc[:, 0:1]
            x /= zc
            y = dc[:, 1:2] * t
            y += qc[:, 1:2]
            y /= zc
            if lens is not None:  # through the lens distortion, as intrinsics.project does
                x, y = distort_normalized(x, y, lens)
            col = np.rint(fx * x + cx)
            row = np.rint(fy * y + cy)
            inside = (zc > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        pixel = np.where(inside, row * w + col, h * w).astype(np.intp)
        behind = zc - z_at[pixel]
        with np.errstate(invalid="ignore"):
            hit = (behind > tol_mm) & (behind < thickness_mm)
        out[s : s + chunk] = hit.any(axis=1)
    return out


def surface_edges(
    points: np.ndarray, normals: np.ndarray, radius: int = 2, max_offset_mm: float = 3.0
) -> np.ndarray:
    """True (H, W) for valid points of an organised cloud within ``radius`` pixels of another
    surface: a neighbour that is invalid or lies more than ``max_offset_mm`` off the point's
    tangent plane (a leaf margin over the background, a depth step). Their spectra mix two
    surfaces (the spectral pixel and its interpolation straddle the edge) and their normals are
    unreliable, so a light-field correction of them is not trustworthy. The tangent-plane
    distance, unlike a Euclidean one, does not flag foreshortened surfaces seen at grazing
    angles."""
    p = check_grid(points)
    n = np.asarray(normals, float)
    r = radius
    pad = np.pad(p, [(r, r), (r, r), (0, 0)], constant_values=np.nan)
    h, w = p.shape[:2]
    edge = np.zeros((h, w), bool)
    # per component planes (contiguous rows), the neighbours' validity once for the padded grid
    pc = [np.ascontiguousarray(pad[..., k]) for k in range(3)]
    c = [np.ascontiguousarray(p[..., k]) for k in range(3)]
    nc = [np.ascontiguousarray(n[..., k]) for k in range(3)]
    missing = ~np.isfinite(pad).all(-1)
    off = np.empty((h, w))
    tmp = np.empty((h, w))
    with np.errstate(invalid="ignore"):
        for dy in range(2 * r + 1):
            for dx in range(2 * r + 1):
                # the neighbour's distance off the point's tangent plane: |(q - p) . n|
                np.subtract(pc[0][dy : dy + h, dx : dx + w], c[0], out=off)
                off *= nc[0]
                for k in (1, 2):
                    np.subtract(pc[k][dy : dy + h, dx : dx + w], c[k], out=tmp)
                    tmp *= nc[k]
                    off += tmp
                np.abs(off, out=off)
                edge |= missing[dy : dy + h, dx : dx + w]
                edge |= off > max_offset_mm
    valid = np.isfinite(p).all(-1) & np.isfinite(n).all(-1)
    return edge & valid
