"""Depth-aware mapping between the colour image and the snapshot image (an addition to 001_...).

The paper fits 2-D models (similarity, affine, projective; Eq. 2) to the feature matches. Two
cameras 55 mm apart see a plant 0.8-1.2 m away with a parallax that changes by several snapshot
pixels across its depth: no 2-D model fits it (on the simulated station the best least-squares
homography to the *true* mapping leaves 0.5-0.6 px mean error), and Demons then has to absorb the
parallax from intensities that differ between modalities. The RGB-D frame gives every colour
pixel its 3-D point ``X = z K_f^-1 (x, y, 1)`` (the paper: "we registered the RGB image and the
depth image to make them equivalent in registration with the multispectral image"), so the exact
mapping is a camera projection ``q = K_m (R X + t)``: with the snapshot camera's intrinsics
``K_m`` (from its frame, not a pose), the 6-DoF relative pose is estimated from the feature
matches by PnP with RANSAC: as a fourth model of the adaptive search ("camera", optional), and
after Demons from thousands of Demons correspondences (:func:`fit_camera_dense`, the default
consolidation), optionally refined by ECC (:func:`refine_camera_ecc_views`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.geometry import PinholeIntrinsics


@dataclass
class DepthGeometry:
    """Depth registered to the fixed (colour) image, with both cameras' intrinsics."""

    depth_mm: NDArray[np.float32]  # (H_f, W_f), NaN invalid
    fixed: PinholeIntrinsics
    moving: PinholeIntrinsics

    def __post_init__(self) -> None:
        d = np.asarray(self.depth_mm, np.float32)
        if d.shape != (self.fixed.height, self.fixed.width):
            raise ValueError(
                f"depth_mm is {d.shape}, fixed intrinsics say {(self.fixed.height, self.fixed.width)}"
            )
        valid = np.isfinite(d) & (d > 0)
        if not valid.any():
            raise ValueError("depth_mm has no valid pixel")
        self.valid = valid
        # nearest valid depth everywhere (background/holes): keeps the mapping defined off the plant
        self.filled = nearest_valid_fill(d, valid)

    def points(self, x: NDArray, filled: bool = False) -> NDArray[np.float64]:
        """3-D points (N, 3), fixed camera frame, of fixed pixels ``x`` (N, 2) (col, row):
        the exact ray through ``x`` times the depth of the nearest pixel (no mixing across
        depth edges). NaN where depth is invalid (unless ``filled``)."""
        x = np.asarray(x, float).reshape(-1, 2)
        c = np.clip(np.rint(x[:, 0]).astype(int), 0, self.fixed.width - 1)
        r = np.clip(np.rint(x[:, 1]).astype(int), 0, self.fixed.height - 1)
        z = (self.filled if filled else np.where(self.valid, self.depth_mm, np.nan))[r, c].astype(
            float
        )
        f = self.fixed
        return np.stack([(x[:, 0] - f.cx) / f.fx * z, (x[:, 1] - f.cy) / f.fy * z, z], -1)

    def project(self, rvec: NDArray, tvec: NDArray, pts: NDArray) -> NDArray[np.float64]:
        """Moving pixels (N, 2) of fixed-camera points through the pose (rvec, tvec)."""
        r, _ = cv2.Rodrigues(np.asarray(rvec, float))
        p = pts @ r.T + np.asarray(tvec, float).reshape(3)
        m = self.moving
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.stack([m.fx * p[:, 0] / p[:, 2] + m.cx, m.fy * p[:, 1] / p[:, 2] + m.cy], -1)

    def map_fixed(self, rvec: NDArray, tvec: NDArray, x: NDArray) -> NDArray[np.float64]:
        """The camera-model mapping of fixed pixels ``x`` (..., 2) to moving pixels."""
        shape = np.shape(x)
        return self.project(rvec, tvec, self.points(np.reshape(x, (-1, 2)), filled=True)).reshape(
            shape
        )

    def full_map(self, rvec: NDArray, tvec: NDArray) -> NDArray[np.float32]:
        """The mapping (H_f, W_f, 2) on the whole fixed grid, in closed form:
        ``q ~ z (K_m R K_f^-1) (x, y, 1) + K_m t`` (float32, vectorised over the image)."""
        r, _ = cv2.Rodrigues(np.asarray(rvec, float))
        km = self.moving.matrix()
        a = (km @ r @ np.linalg.inv(self.fixed.matrix())).astype(np.float32)
        b = (km @ np.asarray(tvec, float).reshape(3)).astype(np.float32)
        f = self.fixed
        x = np.arange(f.width, dtype=np.float32)[None, :]
        y = np.arange(f.height, dtype=np.float32)[:, None]
        z = self.filled
        h = [z * (a[i, 0] * x + a[i, 1] * y + a[i, 2]) + b[i] for i in range(3)]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.stack([h[0] / h[2], h[1] / h[2]], -1)


def nearest_valid_fill(depth: NDArray, valid: NDArray[np.bool_]) -> NDArray[np.float32]:
    """``depth`` with every invalid pixel given the depth of its nearest valid pixel.

    OpenCV's labelled distance transform (5x5 chamfer mask, ``DIST_LABEL_PIXEL``: each valid
    pixel its own label, numbered in raster order): about 3x faster than SciPy's exact Euclidean
    transform on a 1280 x 720 frame (0.07 s against 0.21 s on the simulated station, half its
    pixels background beyond the ToF range). The chamfer metric picks another "nearest" pixel
    only far from the valid region (on the simulated station 182 of 455,000 filled pixels within
    3 px of a valid one, none on the plant, whose depth is valid), where the fill only keeps the
    mapping defined; valid pixels keep their depth exactly."""
    d = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool)
    if valid.shape != d.shape:
        raise ValueError(f"valid is {valid.shape}, depth is {d.shape}")
    if valid.all():
        return d.copy()
    _, labels = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # label k (1-based) is the k-th valid pixel in raster order, which is np.nonzero's order
    lut = np.empty(int(valid.sum()) + 1, np.float32)
    lut[0] = np.nan
    lut[1:] = d[valid]
    return lut[np.asarray(labels, np.int32)]


def fit_camera(
    geom: DepthGeometry, fixed_px: NDArray, moving_px: NDArray, ransac_px: float, seed: int = 0
) -> tuple[tuple[NDArray, NDArray] | None, int]:
    """Relative pose (rvec, tvec: fixed camera -> moving camera) from matches, PnP + RANSAC,
    then Levenberg-Marquardt on the inliers."""
    pts = geom.points(fixed_px)
    ok = np.isfinite(pts).all(1)
    return _fit_pnp(
        pts[ok], np.asarray(moving_px, float)[ok], geom.moving.matrix(), ransac_px, seed
    )


def _fit_pnp(
    obj: NDArray, img: NDArray, k: NDArray, ransac_px: float, seed: int
) -> tuple[tuple[NDArray, NDArray] | None, int]:
    if len(obj) < 6:
        return None, 0
    obj = np.ascontiguousarray(obj, np.float64)
    img = np.ascontiguousarray(img, np.float64)
    cv2.setRNGSeed(seed)
    good, rvec, tvec, inl = False, None, None, None
    # SQPnP asserts on degenerate minimal samples (near-collinear points): fall back to EPnP
    for flags in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP):
        try:
            good, rvec, tvec, inl = cv2.solvePnPRansac(
                obj,
                img,
                k,
                None,
                iterationsCount=500,
                reprojectionError=ransac_px,
                confidence=0.995,
                flags=flags,
            )
            break
        except cv2.error:
            continue
    if not good or inl is None or len(inl) < 6 or rvec is None or tvec is None:
        return None, 0
    inl = np.asarray(inl).ravel().astype(np.intp)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], k, None, rvec, tvec)
    # the plant must be in front of the moving camera
    r, _ = cv2.Rodrigues(rvec)
    if np.median((obj[inl] @ r.T + tvec.reshape(3))[:, 2]) <= 0:
        return None, 0
    return (rvec.ravel(), tvec.ravel()), int(len(inl))


def fit_camera_dense(
    geom: DepthGeometry,
    mapping,
    mask: NDArray[np.bool_],
    ransac_px: float = 1.0,
    max_points: int = 4000,
    seed: int = 0,
) -> tuple[tuple[NDArray, NDArray] | None, int]:
    """The camera model closest to a dense fixed -> moving mapping over ``mask`` (e.g. the Demons
    result): PnP + RANSAC on a subsample, LM on the inliers. ``mapping`` is an (H_f, W_f, 2)
    array or a function of fixed pixels (N, 2) -> moving pixels (N, 2)."""
    sel = np.asarray(mask, bool) & geom.valid
    rows, cols = np.nonzero(sel)
    rng = np.random.default_rng(seed)
    if len(rows) > max_points:
        i = rng.choice(len(rows), max_points, replace=False)
        rows, cols = rows[i], cols[i]
    x = np.stack([cols, rows], 1).astype(float)
    q = mapping(x) if callable(mapping) else np.asarray(mapping)[rows, cols].astype(float)
    ok = np.isfinite(q).all(1)
    if ok.sum() < 6:
        return None, 0
    return fit_camera(geom, x[ok], q[ok], ransac_px, seed)


def fit_camera_joint(
    geoms: list[DepthGeometry],
    mappings: list,
    masks: list[NDArray[np.bool_]],
    ransac_px: float = 1.0,
    points_per_view: int = 3000,
    seed: int = 0,
) -> tuple[tuple[NDArray, NDArray] | None, int]:
    """One camera model for several views: the RGB-D and snapshot cameras are rigidly mounted
    together, so their relative pose is the same in every view of a capture. Fitting it to the
    correspondences of all views at once (each view's own depth gives its 3-D points) averages
    out the view-dependent errors of the per-view fields (highlights and occlusions move with
    the plant's orientation). ``mappings`` are (H, W, 2) arrays or functions as in
    :func:`fit_camera_dense`."""
    if not geoms or not (len(geoms) == len(mappings) == len(masks)):
        raise ValueError("fit_camera_joint needs one geometry, mapping and mask per view")
    k = geoms[0].moving
    if any(g.moving != k for g in geoms):
        raise ValueError("views disagree on the moving camera's intrinsics: not one camera pair")
    rng = np.random.default_rng(seed)
    objs, imgs = [], []
    for g, mp, m in zip(geoms, mappings, masks):
        rows, cols = np.nonzero(np.asarray(m, bool) & g.valid)
        if len(rows) > points_per_view:
            i = rng.choice(len(rows), points_per_view, replace=False)
            rows, cols = rows[i], cols[i]
        x = np.stack([cols, rows], 1).astype(float)
        q = mp(x) if callable(mp) else np.asarray(mp)[rows, cols].astype(float)
        obj = g.points(x)
        ok = np.isfinite(q).all(1) & np.isfinite(obj).all(1)
        objs.append(obj[ok])
        imgs.append(q[ok])
    return _fit_pnp(np.concatenate(objs), np.concatenate(imgs), k.matrix(), ransac_px, seed)


def covisible_region(
    geom: DepthGeometry,
    pose: tuple[NDArray, NDArray],
    mask: NDArray[np.bool_],
    erode_px: int = 1,
    jump_mm: float = 15.0,
    jump_margin_px: int = 2,
    occlusion_tol_mm: float = 10.0,
) -> NDArray[np.bool_]:
    """Fixed pixels of ``mask`` whose intensity the moving camera really sees at the camera
    model's mapping: valid depth, ``erode_px`` inside the mask's edge, not within
    ``jump_margin_px`` of a depth discontinuity (a jump of more than ``jump_mm`` inside a 3 x 3
    neighbourhood: mixed pixels and silhouettes, where the two viewpoints see different
    surfaces), and not hidden from the moving camera by a nearer surface (a z-buffer of every
    valid fixed pixel projected through ``pose``, min-filtered over 3 x 3 moving pixels so
    gaps between projected samples cannot let a hidden surface through).

    Why: at occlusion edges the G and 740 nm images show different surfaces (parallax), and
    an intensity objective evaluated there is biased along the camera baseline; inside the
    co-visible region the intensity correlation peaks at the true mapping (measured on the
    simulated station: within 0.1 px)."""
    m = np.asarray(mask, bool) & geom.valid
    if erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1,) * 2)
        m &= cv2.erode(m.astype(np.uint8), k).astype(bool)
    # invalid depth as 0 (max filter) and 1e9 (min filter); valid depth is finite
    d = np.asarray(geom.depth_mm, np.float32)
    zmax = cv2.dilate(np.where(geom.valid, d, np.float32(0.0)), np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(geom.valid, d, np.float32(1e9)), np.ones((3, 3), np.uint8))
    jump = (zmax - zmin) > jump_mm  # also true next to invalid depth
    if jump_margin_px > 0:
        jump = cv2.dilate(
            jump.astype(np.uint8), np.ones((2 * jump_margin_px + 1,) * 2, np.uint8)
        ).astype(bool)
    m &= ~jump
    if not m.any():
        return m
    # z-buffer of the moving camera, from the valid pixels around the region: an occluder of a
    # region pixel in the moving view lies within the largest parallax of it (nearest depth
    # against infinity, through the baseline |t|)
    rr, cc = np.nonzero(m)
    z_near = float(np.min(geom.depth_mm[geom.valid]))
    parallax = geom.fixed.fx * float(np.linalg.norm(pose[1])) / max(z_near, 1e-6)
    pad = int(min(np.ceil(parallax) + 4, max(m.shape)))
    r0, r1 = max(rr.min() - pad, 0), min(rr.max() + pad + 1, m.shape[0])
    c0, c1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, m.shape[1])
    rows, cols = np.nonzero(geom.valid[r0:r1, c0:c1])
    rows, cols = rows + r0, cols + c0
    pts = geom.points(np.stack([cols, rows], 1).astype(float))
    r, _ = cv2.Rodrigues(np.asarray(pose[0], float))
    pm = pts @ r.T + np.asarray(pose[1], float).reshape(3)
    mv = geom.moving
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.rint(mv.fx * pm[:, 0] / pm[:, 2] + mv.cx)
        v = np.rint(mv.fy * pm[:, 1] / pm[:, 2] + mv.cy)
    inside = (
        np.isfinite(u)
        & np.isfinite(v)
        & (pm[:, 2] > 0)
        & (u >= 0)
        & (u < mv.width)
        & (v >= 0)
        & (v < mv.height)
    )
    flat = np.full(len(rows), -1, np.int64)
    flat[inside] = v[inside].astype(np.int64) * mv.width + u[inside].astype(np.int64)
    zbuf: NDArray = np.full(mv.height * mv.width, np.float32(1e9), np.float32)
    sel = np.nonzero(inside)[0]
    order = sel[np.lexsort((pm[sel, 2], flat[sel]))]  # by moving pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = flat[order[1:]] != flat[order[:-1]]
    zbuf[flat[order[first]]] = pm[order[first], 2]
    zbuf = cv2.erode(zbuf.reshape(mv.height, mv.width), np.ones((3, 3), np.uint8))
    seen = np.zeros(geom.valid.shape, bool)
    ok = np.zeros(len(rows), bool)
    ok[sel] = pm[sel, 2] <= zbuf.ravel()[flat[sel]] + occlusion_tol_mm
    seen[rows, cols] = ok
    return m & seen


def _pose_vec(pose: tuple[NDArray, NDArray]) -> NDArray:
    return np.concatenate([np.ravel(pose[0]), np.ravel(pose[1])]).astype(float)


@dataclass
class EccView:
    """One view's share of the ECC objective (see :func:`refine_camera_ecc_views`)."""

    geometry: DepthGeometry
    fixed: NDArray  # full fixed grid
    moving: NDArray
    region: NDArray[np.bool_]  # fixed pixels that take part


def _sample(img: NDArray, q: NDArray) -> NDArray[np.float64]:
    """Bilinear samples of ``img`` (H, W) or (H, W, C) at the points ``q`` (N, 2), flattened."""
    qq = q.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(img, qq, None, cv2.INTER_LINEAR, borderValue=0).ravel().astype(np.float64)


class _EccTerm:
    """Template, points and moving-image gradients of one view at one smoothing scale."""

    STEPS = np.array([1e-4] * 3 + [1e-2] * 3)  # convergence scale: rad, mm

    def __init__(self, v: EccView, smooth_px: float) -> None:
        f = cv2.GaussianBlur(np.asarray(v.fixed, np.float32), (0, 0), smooth_px)
        self.m = cv2.GaussianBlur(np.asarray(v.moving, np.float32), (0, 0), smooth_px)
        gx = np.asarray(cv2.Sobel(self.m, cv2.CV_32F, 1, 0, ksize=3) / 8.0, np.float32)
        gy = np.asarray(cv2.Sobel(self.m, cv2.CV_32F, 0, 1, ksize=3) / 8.0, np.float32)
        # intensity and both gradients in one 3-channel image: one bilinear lookup per iterate
        self.mgg = np.ascontiguousarray(np.stack([self.m, gx, gy], -1))
        rows, cols = np.nonzero(v.region)
        self.geom = v.geometry
        self.pts = v.geometry.points(np.stack([cols, rows], 1).astype(float), filled=True)
        t = f[rows, cols].astype(np.float64)
        t -= t.mean()
        self.tmpl = t / max(
            float(np.linalg.norm(t)), 1e-12
        )  # unit norm: every view weighs the same

    def evaluate(self, p: NDArray, with_jacobian: bool):
        """ECC of the pose ``p`` = (rvec, t) and, if asked, the Jacobian of the normalised warped
        intensities with respect to a left perturbation (omega, dt): R <- exp(omega) R, t <- t + dt."""
        r, _ = cv2.Rodrigues(p[:3])
        rx = self.pts @ r.T
        y = rx + p[3:]
        m = self.geom.moving
        with np.errstate(invalid="ignore", divide="ignore"):
            iz = 1.0 / y[:, 2]
        q = np.stack([m.fx * y[:, 0] * iz + m.cx, m.fy * y[:, 1] * iz + m.cy], -1)
        if not np.isfinite(q).all():
            return -np.inf, None, None
        if with_jacobian:
            wgg = _sample(self.mgg, q).reshape(-1, 3)
            w, gx, gy = wgg[:, 0].copy(), wgg[:, 1], wgg[:, 2]
        else:
            w = _sample(self.m, q)
        w -= w.mean()
        wn = max(float(np.linalg.norm(w)), 1e-12)
        rho = float(self.tmpl @ w / wn)
        if not with_jacobian:
            return rho, None, None
        # d(intensity)/dY = grad . dq/dY, with dq/dY of the pinhole projection
        jac = np.empty((len(w), 6))
        a = gx * m.fx * iz
        b = gy * m.fy * iz
        c = -(a * y[:, 0] + b * y[:, 1]) * iz
        jac[:, 3], jac[:, 4], jac[:, 5] = a, b, c  # dI/dY (N, 3)
        # dY/domega = -[R X]x  ->  dI/domega = (R X) x dI/dY
        jac[:, 0] = rx[:, 1] * c - rx[:, 2] * b
        jac[:, 1] = rx[:, 2] * a - rx[:, 0] * c
        jac[:, 2] = rx[:, 0] * b - rx[:, 1] * a
        jac -= jac.mean(0)
        return rho, w / wn, jac / wn


def _compose(p: NDArray, dp: NDArray) -> NDArray:
    r, _ = cv2.Rodrigues(p[:3])
    w, _ = cv2.Rodrigues(dp[:3])
    rv, _ = cv2.Rodrigues(w @ r)
    return np.concatenate([rv.ravel(), p[3:] + dp[3:]])


def refine_camera_ecc_views(
    views: list[EccView],
    pose: tuple[NDArray, NDArray],
    iterations: int = 20,
    smooth_px: float = 1.0,
    tol: float = 1e-3,
) -> tuple[tuple[NDArray, NDArray], float, int]:
    """Refine one camera-model pose by maximising the mean enhanced correlation coefficient of
    ``fixed`` and ``moving`` sampled through the model, over each view's ``region``
    (Evangelidis & Psarakis 2008, the forward-additive update of ``cv2.findTransformECC``, with
    the 6-DoF depth-aware warp in place of a 2-D one; views stacked with unit-norm templates).
    Several views share the pose when the two cameras are rigidly mounted together.
    Only steps that raise the correlation are taken (halved otherwise): the Gauss-Newton step
    overshoots along the nearly flat direction that trades rotation against translation for a
    small, distant object. Returns (pose, mean ECC, iterations)."""
    terms = [_EccTerm(v, smooth_px) for v in views if v.region.sum() >= 50]
    if not terms:
        return pose, float("nan"), 0
    p = _pose_vec(pose)

    def total(pv: NDArray, jac: bool):
        parts = [t.evaluate(pv, jac) for t in terms]
        rho = float(np.mean([r for r, _, _ in parts]))
        if not jac or any(j is None for _, _, j in parts):
            return rho, None, None
        return (
            rho,
            np.concatenate([w for _, w, _ in parts]),
            np.concatenate([j for _, _, j in parts]),
        )

    tmpl = np.concatenate([t.tmpl for t in terms])
    tn2 = float(tmpl @ tmpl)
    rho, iw, jac = total(p, True)
    it = 0
    for it in range(1, iterations + 1):
        if jac is None:
            break
        h = jac.T @ jac
        try:
            hinv = np.linalg.inv(h + 1e-9 * np.eye(6) * np.trace(h))
        except np.linalg.LinAlgError:
            break
        ip, wp = jac.T @ tmpl, jac.T @ iw
        den = tmpl @ iw - ip @ hinv @ wp
        num = iw @ iw - wp @ hinv @ wp
        lam = num / den if den > 0 else np.sqrt(max(num, 0) / max(tn2 - ip @ hinv @ ip, 1e-12))
        dp = hinv @ (lam * ip - wp)
        for _ in range(5):
            r_new, _, _ = total(_compose(p, dp), False)
            if r_new > rho:
                break
            dp = dp / 2
        else:
            break
        p = _compose(p, dp)
        gain = r_new - rho
        rho, iw, jac = total(p, True)
        if np.abs(dp / _EccTerm.STEPS).max() < tol * 100 or gain < 1e-7:
            break
    return (p[:3], p[3:]), rho, it


def refine_camera_ecc(
    geom: DepthGeometry,
    fixed: NDArray,
    moving: NDArray,
    region: NDArray[np.bool_],
    pose: tuple[NDArray, NDArray],
    iterations: int = 20,
    smooth_px: float = 1.0,
) -> tuple[tuple[NDArray, NDArray], float, int]:
    """:func:`refine_camera_ecc_views` for one view."""
    return refine_camera_ecc_views(
        [EccView(geom, fixed, moving, region)], pose, iterations, smooth_px
    )
