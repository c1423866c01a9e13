"""Least-squares fit of the pushbroom model and the depth-sensor-to-camera transform.

Model: :mod:`calibration.model` (000_..., section 2.3, generalised). What is fitted, and how:

(a) **depth sensor pose** in the station frame from the depth-image corners' 3-D points and the
    gauge points at the depth frame's stage position: Kabsch (SVD) for the closed form, then
    iteratively re-weighted (Huber) Kabsch so a corner spoilt by an occlusion edge does not pull;
(b) **line camera** (f, c_v, camera pose: 8 parameters) from the cube corners ``(u, v)`` against
    the gauge points. ``u`` is turned into the stage position at which the corner was imaged
    through the *recorded* per-line positions, so uneven motion costs nothing. The
    initialisation uses nothing from the paper or the config: the view plane's normal and
    offset come from a linear fit of the imaging positions (a point is imaged when it crosses
    the view plane, so ``p* = g_y + a_x g_x + a_z g_z + b``), and the camera inside that plane
    from a 1-D direct linear transform (``v ~ H [s, t, 1]``, H 2 x 3) decomposed into centre,
    in-plane rotation, f and c_v; a Levenberg-Marquardt refinement with a soft-L1 loss and a
    final 4-sigma outlier cut follows;
(c) the two compose into ``depth_to_camera = camera^-1 o depth`` and the platform motion in
    the camera frame, ``m = R_c^T (0, -1, 0)`` (objects move to -Y as the stage advances).

000_... assumed aligned axes (its Eq. 5, ``R = diag(1, 1, -1)``, is a reflection, not a
rotation; Eq. 9-10 then patch the signs with "rectification coefficients"). Here the rotation
is estimated; ``model="axis_aligned"`` snaps both rotations to the nearest axis-aligned proper
rotation and fits only positions, f and c_v -- the paper's model done consistently.

:func:`fit_from_points` fits hand-measured correspondences (u, v against depth-frame x, y, z), as
000_...'s users did, with the constant-speed model ``u = y / s`` (Eq. 2): the 11 parameters
of the general pushbroom model (rotation, translation, motion direction, f, c_v, s), linear
initialisation and least squares.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from drivers.geometry import PinholeIntrinsics, Pose

from .model import CalibrationError, PushbroomCalibration

EY = np.array([0.0, 1.0, 0.0])
PLANE_NAMES = {0: "lower", 1: "upper", -1: "points"}


# ------------------------------------------------------------------------------ input checks
def check_points(name: str, points: np.ndarray, minimum: int, need_3d: bool = True) -> np.ndarray:
    """Refuse too few, non-finite or (with ``need_3d``) coplanar points, naming the reason."""
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"{name}: expected an (n, 3) array of points, got shape {p.shape}")
    bad = ~np.isfinite(p).all(1)
    if bad.any():
        raise CalibrationError(
            f"{name}: point {int(np.flatnonzero(bad)[0])} is not finite ({p[bad][0].tolist()})"
        )
    if len(p) < minimum:
        raise CalibrationError(f"{name}: {len(p)} points; at least {minimum} are needed")
    c = p - p.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        raise CalibrationError(f"{name}: the points are collinear; they must span 3-D space")
    if need_3d:
        thickness = sv[2] / np.sqrt(len(p))
        if thickness < 1e-3 * sv[0] / np.sqrt(len(p)) or thickness < 0.5:
            raise CalibrationError(
                f"{name}: the points are coplanar (out-of-plane spread {thickness:.3g} mm); "
                "at least 3 non-planar points are needed (use both gauge planes)"
            )
    return p


def _finite_pairs(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    if not np.isfinite(a).all():
        raise CalibrationError(
            f"{name}: entry {int(np.flatnonzero(~np.isfinite(a))[0])} is not finite"
        )
    return a


def _image_correspondences(
    u: np.ndarray, v: np.ndarray, points: np.ndarray, points_name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked (u, v, points): finite image coordinates, >= 6 usable 3-D points, equal counts."""
    pts = check_points(points_name, points, 6)
    u = _finite_pairs("u", u)
    v = _finite_pairs("v", v)
    if not (len(u) == len(v) == len(pts)):
        raise CalibrationError(
            f"{len(u)} u, {len(v)} v and {len(pts)} {points_name}: the counts differ"
        )
    return u, v, pts


# ------------------------------------------------------------------------------ (a) rigid
def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> Pose:
    """Rigid transform ``dst ~ R src + t`` (weighted least squares, proper rotation)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    ws = w / w.sum()
    cs, cd = ws @ src, ws @ dst
    h = ((src - cs) * ws[:, None]).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return Pose(r, cd - r @ cs)


@dataclass
class RigidFit:
    pose: Pose  # source -> destination frame
    residuals_mm: np.ndarray  # (n, 3) dst - pose(src)
    inlier: np.ndarray
    rms_mm: float


def fit_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    name: str = "depth corners",
    huber_mm: float = 1.0,
    rotation: np.ndarray | None = None,
) -> RigidFit:
    """Kabsch + iteratively re-weighted refinement; with ``rotation`` given, only the
    translation is fitted (the axis-aligned model)."""
    src = check_points(f"{name} (sensor frame)", src, 3, need_3d=False)
    dst = check_points(f"{name} (gauge)", dst, 3, need_3d=False)
    if len(src) != len(dst):
        raise CalibrationError(f"{name}: {len(src)} sensor points but {len(dst)} gauge points")
    w = np.ones(len(src))
    pose = Pose()
    for _ in range(10):
        if rotation is None:
            pose = kabsch(src, dst, w)
        else:
            t = (w / w.sum()) @ (dst - src @ rotation.T)
            pose = Pose(rotation, t)
        r = np.linalg.norm(dst - pose.apply(src), axis=1)
        w = np.where(r < huber_mm, 1.0, huber_mm / np.maximum(r, 1e-12))
    res = dst - pose.apply(src)
    rn = np.linalg.norm(res, axis=1)
    sigma = 1.4826 * np.median(rn) + 1e-9
    inlier = rn < max(4.0 * sigma, 3 * huber_mm)
    if inlier.sum() >= 3 and not inlier.all():
        pose = (
            kabsch(src[inlier], dst[inlier])
            if rotation is None
            else Pose(rotation, (dst[inlier] - src[inlier] @ rotation.T).mean(0))
        )
        res = dst - pose.apply(src)
    return RigidFit(pose, res, inlier, float(np.sqrt((res[inlier] ** 2).sum(1).mean())))


# ------------------------------------------------------------------------------ (b) line camera
@dataclass
class LineCameraFit:
    pose: Pose  # camera -> station
    focal_length_px: float
    principal_point_px: float
    residual_u: np.ndarray  # lines, observed - predicted
    residual_v: np.ndarray  # pixels
    inlier: np.ndarray
    model: str = "full"
    k1: float = 0.0  # across-track radial distortion: v = f x (1 + k1 x^2) + c_v
    params: np.ndarray | None = None  # the fitted parameter vector (see _project)
    covariance: np.ndarray | None = None  # its covariance, inv(J^T J) s^2 at the solution


def stage_position_of_u(u: np.ndarray, line_positions_mm: np.ndarray) -> np.ndarray:
    """Stage position (mm) at fractional line ``u``, interpolated in the recorded positions."""
    pos = np.asarray(line_positions_mm, float)
    if pos.ndim != 1 or len(pos) < 2:
        raise CalibrationError("line_positions_mm: need the recorded position of at least 2 lines")
    if not np.isfinite(pos).all():
        raise CalibrationError(
            f"line_positions_mm: entry {int(np.flatnonzero(~np.isfinite(pos))[0])} is not finite"
        )
    d = np.diff(pos)
    if (d > 0).any() and (d < 0).any():
        first = np.sign(d[np.flatnonzero(d)[0]])
        raise CalibrationError(
            "line_positions_mm: the recorded positions are not monotonic: the stage "
            f"reverses at line {int(np.flatnonzero(np.sign(d) == -first)[0]) + 1}"
        )
    if not (d != 0).any():
        raise CalibrationError("line_positions_mm: the stage did not move during the scan")
    return np.interp(u, np.arange(len(pos)), pos)


def u_of_stage_position(p: np.ndarray, line_positions_mm: np.ndarray) -> np.ndarray:
    """Fractional line at stage position ``p``: the inverse of :func:`stage_position_of_u`
    (lines recorded while the stage stood still share a position; the first of them is used)."""
    pos = np.asarray(line_positions_mm, float)
    idx = np.arange(len(pos), dtype=float)
    if pos[-1] < pos[0]:
        pos, idx = pos[::-1], idx[::-1]
    keep = np.concatenate([[True], np.diff(pos) > 0])
    return np.interp(p, pos[keep], idx[keep], left=np.nan, right=np.nan)


def _project(
    params: np.ndarray, g: np.ndarray, rot_fixed: np.ndarray | None, k1: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Stage position at imaging and v of platform points g for camera params (with ``k1``:
    the last parameter is the across-track radial distortion)."""
    if rot_fixed is None:
        r = Rotation.from_rotvec(params[:3]).as_matrix()
        c, f, cv = params[3:6], params[6], params[7]
    else:
        r = rot_fixed
        c, f, cv = params[:3], params[3], params[4]
    r2 = r[:, 1]
    p = (g - c) @ r2 / r2[1]
    x = (g - p[:, None] * EY - c) @ r
    xn = x[:, 0] / x[:, 2]
    if k1:
        xn = xn * (1.0 + params[-1] * xn * xn)
    return p, f * xn + cv


def _init_line_camera(p_obs: np.ndarray, v: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Closed-form start: view plane from the imaging positions, camera in it by 1-D DLT."""
    a_mat = np.column_stack([g[:, 0], g[:, 2], np.ones(len(g))])
    (ax, az, b), *_ = np.linalg.lstsq(a_mat, p_obs - g[:, 1], rcond=None)
    n = np.array([ax, 1.0, az])
    r2 = n / np.linalg.norm(n)
    offset = -b * r2[1]  # r2 . C
    xs = g - p_obs[:, None] * EY  # station points at imaging time (in the view plane)
    e1 = np.array([1.0, 0.0, 0.0]) - r2[0] * r2
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(r2, e1)
    s, t = xs @ e1, xs @ e2
    # Hartley normalisation for the DLT
    ms, mt = s.mean(), t.mean()
    sc = np.sqrt(2) / np.sqrt(((s - ms) ** 2 + (t - mt) ** 2).mean())
    mv, sv = v.mean(), 1.0 / (np.abs(v - v.mean()).mean() + 1e-9)
    sn, tn, vn = (s - ms) * sc, (t - mt) * sc, (v - mv) * sv
    one = np.ones_like(sn)
    a = np.column_stack([sn, tn, one, -vn * sn, -vn * tn, -vn])
    h = np.linalg.svd(a)[2][-1].reshape(2, 3)
    # undo normalisation: v_n = (v - mv) sv; [s_n, t_n, 1] = N [s, t, 1]
    nmat = np.array([[sc, 0, -sc * ms], [0, sc, -sc * mt], [0, 0, 1.0]])
    dv = np.array([[1.0 / sv, mv], [0, 1.0]])
    h = dv @ h @ nmat
    centre = np.linalg.svd(h)[2][-1]
    if abs(centre[2]) < 1e-12:
        raise CalibrationError(
            "the line camera's centre is at infinity in the initial fit (degenerate points)"
        )
    cs, ct = centre[:2] / centre[2]
    m = h[:, :2]
    lam = np.linalg.norm(m[1])
    rz = m[1] / lam
    if np.mean((s - cs) * rz[0] + (t - ct) * rz[1]) < 0:  # points in front of the camera
        lam, rz = -lam, -rz
    row0 = m[0] / lam
    cv = row0 @ rz
    fx = row0 - cv * rz
    f = np.linalg.norm(fx)
    rx = fx / f
    x_c = rx[0] * e1 + rx[1] * e2
    z_c = rz[0] * e1 + rz[1] * e2
    y_c = np.cross(z_c, x_c)
    rot = np.column_stack([x_c, y_c, z_c])
    c = cs * e1 + ct * e2 + offset * r2
    return np.concatenate([Rotation.from_matrix(rot).as_rotvec(), c, [f, cv]])


def robust_inliers(
    du: np.ndarray, dv: np.ndarray, n_sigma: float = 4.0, floor_px: float = 0.05
) -> np.ndarray:
    """Inliers in u and in v separately: within ``n_sigma`` robust sigmas (1.4826 MAD) of the
    median. The two directions have different noise (lines are sampled coarser than pixels),
    so one joint bound would let v outliers hide under the u noise."""
    ok = np.ones(len(du), bool)
    for r in (np.asarray(du, float), np.asarray(dv, float)):
        med = np.median(r)
        sigma = 1.4826 * np.median(np.abs(r - med))
        ok &= np.abs(r - med) < max(n_sigma * sigma, floor_px)
    return ok


def axis_aligned(r: np.ndarray) -> np.ndarray:
    """The axis-aligned proper rotation (signed permutation, det +1) nearest ``r``."""
    out = np.zeros((3, 3))
    a = np.abs(r).copy()
    for _ in range(3):
        i, j = np.unravel_index(np.argmax(a), a.shape)
        out[i, j] = np.sign(r[i, j])
        a[i, :] = -1
        a[:, j] = -1
    if np.linalg.det(out) < 0:
        raise CalibrationError("no axis-aligned proper rotation is near the fitted one")
    return out


def fit_line_camera(
    u: np.ndarray,
    v: np.ndarray,
    gauge_points: np.ndarray,
    line_positions_mm: np.ndarray,
    model: str = "full",
    outlier_sigma: float = 4.0,
    distortion: bool = True,
) -> LineCameraFit:
    """Fit f, c_v and the camera pose (station frame) to corners ``(u, v)`` of platform-frame
    gauge points ``gauge_points`` (n, 3), using the recorded per-line stage positions.

    With ``distortion`` the lens's across-track radial distortion k1 (``v = f x (1 + k1 x^2) +
    c_v``, Brown-Conrady on the slit's line) is fitted too, from the pinhole solution with
    k1 = 0: the gauge's corners span most of the line, where a ~1 px distortion at the ends is
    otherwise absorbed into f and c_v (a focal-length error of ~0.1-0.3 %). k1 is fitted only
    when the corners reach |x| >= 0.02 off the axis (the pushbroom line's ends are at ~0.14),
    below which it cannot be told from f."""
    if model not in ("full", "axis_aligned"):
        raise CalibrationError(f"model must be 'full' or 'axis_aligned', not {model!r}")
    u, v, g = _image_correspondences(u, v, gauge_points, "gauge points")
    pos = np.asarray(line_positions_mm, float)
    p_obs = stage_position_of_u(u, pos)
    step = np.abs(np.gradient(pos))
    step = np.maximum(step, 0.1 * np.median(step[step > 0]))  # lines taken while the stage stood
    step_at = np.interp(u, np.arange(len(pos)), step)
    x0 = _init_line_camera(p_obs, v, g)
    rot_fixed = None
    if model == "axis_aligned":
        rot_fixed = axis_aligned(Rotation.from_rotvec(x0[:3]).as_matrix())
        x0 = x0[3:]

    def resid(x: np.ndarray, sel: np.ndarray) -> np.ndarray:
        p, vp = _project(x, g[sel], rot_fixed)
        return np.concatenate([(p_obs[sel] - p) / step_at[sel], v[sel] - vp])

    sel = np.ones(len(g), bool)
    sol = least_squares(
        resid, x0, args=(sel,), method="trf", loss="soft_l1", f_scale=0.5, x_scale="jac"
    )
    for _ in range(3):
        r = resid(sol.x, np.ones(len(g), bool)).reshape(2, -1)
        new = robust_inliers(r[0], r[1], outlier_sigma)
        if new.sum() < 6:
            raise CalibrationError(
                f"only {new.sum()} of {len(g)} corners agree with the fitted camera"
            )
        if (new == sel).all() and _ > 0:
            break
        sel = new
        sol = least_squares(resid, sol.x, args=(sel,), method="lm", x_scale="jac")
    x_fit, with_k1 = sol.x, False
    if distortion:
        x_fit, sel, with_k1 = _refine_k1(sol.x, g, p_obs, v, step_at, sel, rot_fixed, outlier_sigma)

    def resid_final(x: np.ndarray) -> np.ndarray:
        p, vp = _project(x, g[sel], rot_fixed, with_k1)
        return np.concatenate([(p_obs[sel] - p) / step_at[sel], v[sel] - vp])

    # neighbouring corners share errors (the cube's smile and keystone, a band's blur): blocks of
    # 2 x 2 gauge squares per plane are the clusters of the covariance
    block = np.column_stack([np.floor(g[sel, :2] / 20.0), g[sel, 2] > 0.5 * g[:, 2].max()]).astype(
        np.int64
    )
    block_id = np.unique(block, axis=0, return_inverse=True)[1].ravel()
    cov = covariance_at(resid_final, x_fit, clusters=np.concatenate([block_id, block_id]))
    # ... and so do the corners one pixel column images (across-track residuals: the column's
    # gain and dark pattern, the lens's misfit at that field angle) and those one line images
    # (along-track residuals: the stage position and timing of the line), wherever on the gauge:
    # the larger of the two covariances per parameter
    lines = np.floor(u[sel] / PIXEL_CLUSTER).astype(np.int64)
    columns = np.floor(v[sel] / PIXEL_CLUSTER).astype(np.int64)
    cov = larger_covariance(
        cov,
        covariance_at(resid_final, x_fit, clusters=np.concatenate([lines, columns + (1 << 32)])),
    )
    p, vp = _project(x_fit, g, rot_fixed, with_k1)
    u_pred = u_of_stage_position(p, pos)
    if rot_fixed is None:
        rot, c, f, cv = Rotation.from_rotvec(x_fit[:3]).as_matrix(), x_fit[3:6], x_fit[6], x_fit[7]
    else:
        rot, c, f, cv = rot_fixed, x_fit[:3], x_fit[3], x_fit[4]
    if f <= 0:
        raise CalibrationError(f"the fit gives a non-positive focal length ({f:.3g} px)")
    k1 = float(x_fit[-1]) if with_k1 else 0.0
    return LineCameraFit(
        Pose(rot, c), float(f), float(cv), u - u_pred, v - vp, sel, model, k1, x_fit, cov
    )


def covariance_at(
    resid, x: np.ndarray, clusters: np.ndarray | None = None, **least_squares_options: Any
) -> np.ndarray:
    """Covariance of least-squares parameters ``x`` of the residual function ``resid``:
    ``inv(J^T J) s^2`` with the Jacobian at ``x`` (one Levenberg-Marquardt evaluation from
    ``x``) and ``s^2`` the residual variance per degree of freedom. That assumes independent
    residuals; with ``clusters`` (a label per residual: residuals that share a label may share
    errors, as neighbouring corners do) each parameter's variance is raised to the cluster-robust
    (sandwich) one, ``A^-1 (sum_c J_c^T r_c r_c^T J_c) A^-1`` with ``A = J^T J``, where that is
    larger, the correlations kept. An error common to every residual (a lens term not in the
    model) is in neither."""
    opts = {"x_scale": "jac"} | least_squares_options
    sol = least_squares(resid, x, method="trf", max_nfev=1, **opts)
    jac, r = sol.jac, resid(x)
    dof = max(len(r) - len(x), 1)
    try:
        a_inv = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full((len(x), len(x)), np.inf)
    cov = a_inv * float(r @ r) / dof
    if clusters is None:
        return cov
    labels, inverse = np.unique(np.asarray(clusters), return_inverse=True)
    score = np.zeros((len(labels), len(x)))
    np.add.at(score, inverse, jac * r[:, None])  # J_c^T r_c per cluster
    g = len(labels)
    sandwich = a_inv @ (score.T @ score) @ a_inv * (g / max(g - 1, 1)) * (len(r) - 1) / dof
    d = np.diag(cov)
    scale = np.sqrt(np.maximum(np.diag(sandwich) / np.where(d > 0, d, np.inf), 1.0))
    return cov * np.outer(scale, scale)


PIXEL_CLUSTER = 4.0  # lines or pixel columns whose corners share one cluster (a corner window)


def larger_covariance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Of two covariances of the same parameters, the one with each parameter's larger variance:
    ``a``'s correlations, its standard deviations raised to ``b``'s where those are larger."""
    da, db = np.diag(a), np.diag(b)
    scale = np.sqrt(np.maximum(db / np.where(da > 0, da, np.inf), 1.0))
    return a * np.outer(scale, scale)


def _refine_k1(
    x0: np.ndarray,
    g: np.ndarray,
    p_obs: np.ndarray,
    v: np.ndarray,
    step_at: np.ndarray,
    sel: np.ndarray,
    rot_fixed: np.ndarray | None,
    outlier_sigma: float,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """The pinhole solution ``x0`` refined with the across-track distortion k1 (appended, from 0),
    with the same outlier cut; returns (params, inliers, whether k1 is in the params)."""
    f = x0[3] if rot_fixed is not None else x0[6]
    cv = x0[4] if rot_fixed is not None else x0[7]
    half_field = max(abs(v.min() - cv), abs(v.max() - cv)) / f
    if half_field < 0.02:  # the corners sit near the centre: k1 cannot be told from f
        return x0, sel, False

    def resid(x: np.ndarray, s: np.ndarray) -> np.ndarray:
        p, vp = _project(x, g[s], rot_fixed, True)
        return np.concatenate([(p_obs[s] - p) / step_at[s], v[s] - vp])

    x = np.concatenate([x0, [0.0]])
    sol = least_squares(resid, x, args=(sel,), method="lm", x_scale="jac")
    for _ in range(3):
        r = resid(sol.x, np.ones(len(g), bool)).reshape(2, -1)
        new = robust_inliers(r[0], r[1], outlier_sigma)
        if new.sum() < 7 or (new == sel).all():
            break
        sel = new
        sol = least_squares(resid, sol.x, args=(sel,), method="lm", x_scale="jac")
    return sol.x, sel, True


# ------------------------------------------------------------------------------ (c) compose
@dataclass
class GaugeFit:
    calibration: PushbroomCalibration
    camera: LineCameraFit
    depth: RigidFit
    fusion_residual_u: np.ndarray
    fusion_residual_v: np.ndarray
    notes: list[str] = field(default_factory=list)


def platform_motion_camera(camera_pose: Pose) -> np.ndarray:
    """Direction (camera frame) in which platform points move per mm of stage travel."""
    return camera_pose.rotation.T @ np.array([0.0, -1.0, 0.0])


def _rms(values: ArrayLike) -> float:
    a = np.asarray(values, float)
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def compose(
    camera: LineCameraFit,
    depth: RigidFit,
    line_pixels: int,
    scan_step_mm: float,
    station_id: str,
    depth_intrinsics: PinholeIntrinsics | None = None,
) -> PushbroomCalibration:
    d2c = camera.pose.inverse().compose(depth.pose)
    return PushbroomCalibration(
        station_id=station_id,
        focal_length_px=camera.focal_length_px,
        principal_point_px=camera.principal_point_px,
        scan_step_mm=float(scan_step_mm),
        depth_to_camera=d2c,
        platform_motion_camera=platform_motion_camera(camera.pose),
        line_pixels=int(line_pixels),
        camera_pose_station=camera.pose,
        depth_pose_station=depth.pose,
        depth_intrinsics=depth_intrinsics,
        model=camera.model,
        across_track_distortion=(camera.k1, 0.0),
    )


def scan_step(line_positions_mm: np.ndarray) -> float:
    """Median line step (mm per line) of the recorded positions."""
    d = np.abs(np.diff(np.asarray(line_positions_mm, float)))
    d = d[d > 0]
    if not d.size:
        raise CalibrationError("line_positions_mm: the stage did not move during the scan")
    return float(np.median(d))


def summarise(cal: PushbroomCalibration, rows: list[dict[str, Any]]) -> None:
    """Fill ``residuals``, ``per_plane`` and the headline RMS from per-point rows.

    Row keys: ``plane``; ``camera_du``/``camera_dv``/``camera_inlier``: the fitted model's
    reprojection of the known gauge point (the headline ``rms_u_px``/``rms_v_px``, over
    inliers); ``du``/``dv``/``inlier``: the depth-measured point carried through the whole
    calibration into the cube (000_...'s Table 3 kind, ``fusion_rms_*``); ``ddepth_mm``: the
    depth pose fit's residual."""
    cal.residuals = rows

    def cam_rows(rs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [r for r in rs if r.get("camera_du") is not None and r.get("camera_inlier", True)]

    def fus_rows(rs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [r for r in rs if r.get("du") is not None and r.get("inlier", True)]

    per: dict[str, dict[str, float]] = {}
    for name in sorted({r["plane"] for r in rows}):
        rs = [r for r in rows if r["plane"] == name]
        cam, fus = cam_rows(rs), fus_rows(rs)
        per[name] = {
            "n": float(len(cam)),
            "n_rejected": float(sum(1 for r in rs if not r.get("camera_inlier", True))),
            "rms_u_px": _rms([r["camera_du"] for r in cam]),
            "rms_v_px": _rms([r["camera_dv"] for r in cam]),
            "mean_abs_u_px": float(np.mean([abs(r["camera_du"]) for r in cam]))
            if cam
            else float("nan"),
            "mean_abs_v_px": float(np.mean([abs(r["camera_dv"]) for r in cam]))
            if cam
            else float("nan"),
            "fusion_n": float(len(fus)),
            "fusion_rms_u_px": _rms([r["du"] for r in fus]),
            "fusion_rms_v_px": _rms([r["dv"] for r in fus]),
        }
        dd = [r["ddepth_mm"] for r in fus if r.get("ddepth_mm") is not None]
        if dd:
            per[name]["depth_rms_mm"] = _rms(dd)
    cal.per_plane = per
    cam = cam_rows(rows)
    cal.rms_u_px = _rms([r["camera_du"] for r in cam])
    cal.rms_v_px = _rms([r["camera_dv"] for r in cam])


# ------------------------------------------------------------------------------ hand points
def _pb_params_unpack(
    x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float, float, float, np.ndarray]:
    r = Rotation.from_rotvec(x[:3]).as_matrix()
    t = x[3:6]
    f, cv, s = x[6], x[7], x[8]
    m = np.array([x[9], 1.0, x[10]])
    return r, t, f, cv, s, m


def _pb_project(x: np.ndarray, pts: np.ndarray, sign_my: float) -> tuple[np.ndarray, np.ndarray]:
    r, t, f, cv, s, k = _pb_params_unpack(x)
    q = pts @ r.T + t
    m = sign_my * k / np.linalg.norm(k)
    dp = -q[:, 1] / m[1]
    xx = q + dp[:, None] * m
    return dp / s, f * xx[:, 0] / xx[:, 2] + cv


def fit_from_points(
    u: np.ndarray,
    v: np.ndarray,
    xyz_depth: np.ndarray,
    station_id: str = "unknown",
    line_pixels: int | None = None,
    motion: str = "free",
) -> PushbroomCalibration:
    """Calibration from hand-measured correspondences: image ``(u, v)`` and the depth-sensor
    3-D coordinates (mm) of the same points, with the constant-speed model ``u = y / s``
    (000_..., Eq. 2): u counts lines from the line imaged at the depth frame's stage position
    (fuse with ``first_line_position_mm`` = that position). Fits the depth-to-camera transform,
    the motion direction, f, c_v and the scan step s (11 parameters; >= 6 non-planar points).

    ``motion="orthogonal"`` takes the travel to be along the camera's y axis (the camera
    mounted square to the stage, 000_...'s premise): 9 parameters, better conditioned for the
    8 points the paper measured."""
    if motion not in ("free", "orthogonal"):
        raise CalibrationError(f"motion must be 'free' or 'orthogonal', not {motion!r}")
    u, v, pts = _image_correspondences(u, v, xyz_depth, "xyz_depth")
    # linear start. u = a.P + b (exact for the constant-speed model)
    a_mat = np.column_stack([pts, np.ones(len(pts))])
    ab, *_ = np.linalg.lstsq(a_mat, u, rcond=None)
    a, b = ab[:3], ab[3]
    if np.linalg.norm(a) < 1e-12:
        raise CalibrationError(
            "u does not vary with the points: cannot estimate the scan direction"
        )
    # v: 1-D DLT on 3-D points, v ~ P (2 x 4)
    sc = np.sqrt(3) / np.sqrt(((pts - pts.mean(0)) ** 2).sum(1).mean())
    nmat = np.eye(4)
    nmat[:3, :3] *= sc
    nmat[:3, 3] = -sc * pts.mean(0)
    ph = np.column_stack([pts, np.ones(len(pts))]) @ nmat.T
    mv, sv = v.mean(), 1.0 / (np.abs(v - v.mean()).mean() + 1e-9)
    vn = (v - mv) * sv
    dlt = np.column_stack([ph, -vn[:, None] * ph])
    pm = np.linalg.svd(dlt)[2][-1].reshape(2, 4)
    pm = np.array([[1.0 / sv, mv], [0, 1.0]]) @ pm @ nmat
    r2 = a / np.linalg.norm(a)
    best = None
    for sgn in (1.0, -1.0):
        rr2 = sgn * r2
        p2 = pm[1]
        r3 = p2[:3] - (p2[:3] @ rr2) * rr2
        lam = np.linalg.norm(r3)
        if lam < 1e-12:
            continue
        if np.mean(ph @ np.linalg.inv(nmat).T @ p2) / lam < 0:
            lam = -lam
        r3 = (p2[:3] - (p2[:3] @ rr2) * rr2) / lam
        kz = -(p2[:3] / lam) @ rr2
        row0 = pm[0] / lam
        cv = row0[:3] @ r3
        w = row0 - cv * p2 / lam
        w3 = w[:3] - (w[:3] @ rr2) * rr2
        f = float(np.linalg.norm(w3))
        r1 = w3 / f
        kx = -(w[:3] @ rr2) / f
        rot = np.vstack([r1, rr2, r3])  # rows: camera axes in the depth frame
        if np.linalg.det(rot) < 0:
            continue
        u_r, _, vt_r = np.linalg.svd(rot)
        rot = u_r @ vt_r
        k = np.array([kx, 1.0, kz])
        m_y_abs = 1.0 / np.linalg.norm(k)
        # a = -r2 / (m_y s)  ->  m_y s = -(r2 . a) / |a|^2
        mys = -(rr2 @ a) / (a @ a)
        sign_my = np.sign(mys)
        s = abs(mys) / m_y_abs
        m_y = sign_my * m_y_abs
        t_y = -b * m_y * s
        t_z = p2[3] / lam + kz * t_y
        t_x = w[3] / f + kx * t_y
        x0 = np.concatenate(
            [Rotation.from_matrix(rot).as_rotvec(), [t_x, t_y, t_z], [f, cv, s, kx, kz]]
        )
        uu, vv = _pb_project(x0, pts, sign_my)
        err = np.sum((uu - u) ** 2 + (vv - v) ** 2)
        if best is None or err < best[0]:
            best = (err, x0, sign_my)
    if best is None:
        raise CalibrationError(
            "the linear start failed: the points do not determine a pushbroom camera"
        )
    _, x0, sign_my = best

    free = np.ones(len(x0), bool)
    if motion == "orthogonal":
        free[9:] = False
        x0[9:] = 0.0

    def full(xf: np.ndarray) -> np.ndarray:
        x = x0.copy()
        x[free] = xf
        return x

    def resid(xf: np.ndarray) -> np.ndarray:
        uu, vv = _pb_project(full(xf), pts, sign_my)
        return np.concatenate([u - uu, v - vv])

    sol = least_squares(
        resid, x0[free], method="lm" if len(pts) * 2 > free.sum() else "trf", x_scale="jac"
    )
    sol.x = full(sol.x)
    r, t, f, cv, s, k = _pb_params_unpack(sol.x)
    if f <= 0 or s <= 0:
        raise CalibrationError(f"the fit is not physical (f = {f:.3g} px, s = {s:.3g} mm per line)")
    m = sign_my * k / np.linalg.norm(k)
    uu, vv = _pb_project(sol.x, pts, sign_my)
    cal = PushbroomCalibration(
        station_id=station_id,
        focal_length_px=float(f),
        principal_point_px=float(cv),
        scan_step_mm=float(s),
        depth_to_camera=Pose(r, t),
        platform_motion_camera=m,
        line_pixels=int(
            line_pixels if line_pixels is not None else max(1, int(np.ceil(v.max() + 1)))
        ),
        model="full",
        source="hand-measured points",
    )
    rows = [
        {
            "plane": "points",
            "index": k_,
            "u": float(u[k_]),
            "v": float(v[k_]),
            "x_mm": float(pts[k_, 0]),
            "y_mm": float(pts[k_, 1]),
            "z_mm": float(pts[k_, 2]),
            "du": float(u[k_] - uu[k_]),
            "dv": float(v[k_] - vv[k_]),
            "inlier": True,
            "camera_du": float(u[k_] - uu[k_]),
            "camera_dv": float(v[k_] - vv[k_]),
            "camera_inlier": True,
        }
        for k_ in range(len(pts))
    ]
    summarise(cal, rows)
    return cal
