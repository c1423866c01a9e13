"""Step 2 of 001_...: coarse registration by features with adaptive threshold selection.

The paper used SURF; SURF is patented and absent from OpenCV's wheels, so SIFT (in cv2 since
OpenCV 4.4; AKAZE and BRISK moved to contrib in OpenCV 5) plays its part: the detector's
response (DoG contrast) stands for the Hessian determinant ``c(x, y, sigma)`` of Eq. 1 and the
descriptor distance for the matching degree ``d``.

Adaptive search (the paper's updating and stopping rules):

1. detect once with a permissive threshold (the "database" ``{p0}``), compute all descriptor
   distances once;
2. divide ``[c_min, c_max]`` into ``i + 1`` and ``[d_min, d_max]`` into ``j + 1`` equal parts;
   for every node pair ``(c, d)`` keep keypoints with response >= c, match them (mutual nearest
   neighbours) and keep matches with distance <= d (``{p1}``), fit every transformation model
   (similarity: ``estimateAffinePartial2D``, affine: ``estimateAffine2D`` with USAC/MAGSAC,
   projective: ``findHomography`` with USAC/MAGSAC; Eq. 2), warp the moving image (bicubic) and
   score it by SSIM inside the plant masks;
3. the nodes of the 4 best SSIMs span the new intervals ``[c_m, c_n]``, ``[d_p, d_q]``;
4. stop when the relative gain of the best SSIM is <= e1; keep the best transform.

Deviation, on purpose: the paper takes the ``i`` interior nodes of the division. The end of
the interval that keeps no point (``c_max``, ``d_min``) can never give a transform, while the
other end (keep all points, accept all matches) is a legitimate candidate; so the nodes used are
the ``i + 1`` (resp. ``j + 1``) division points on that side. Identical match sets are fitted
once (cached), so the grid costs little more than its distinct subsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from .metrics import SsimReference
from .result import apply_h, warp_to_grid

MODELS = ("similarity", "affine", "projective")  # the paper's Eq. 2 models
DEPTH_MODELS = ("camera",)  # needs depth: see processing.registration.geometry
MIN_MATCHES = {"similarity": 2, "affine": 3, "projective": 4, "camera": 6}


@dataclass(frozen=True)
class CoarseParams:
    # the paper's three; add "camera" (DEPTH_MODELS) to let the depth-aware model compete here
    # too (skipped without depth). Off by default: with the depth consolidation after Demons it
    # changed no result on the simulated station and cost ~15 % of the time.
    models: tuple[str, ...] = MODELS
    n_c: int = 3  # i: parts of the detector-threshold interval (i + 1)
    n_d: int = 3  # j
    e1: float = 1e-3
    max_rounds: int = 6
    top_k: int = 4
    ransac_px: float = 2.5
    contrast_threshold: float = 0.004  # permissive SIFT threshold for the database {p0}
    max_features: int = 1500
    mask_dilate_px: int = 4  # features on the silhouette need a little background around it
    seed: int = 0


@dataclass
class Features:
    points: NDArray[np.float32]  # (N, 2) col, row
    response: NDArray[np.float32]
    descriptors: NDArray[np.float32]


@dataclass
class CoarseResult:
    transform: (
        NDArray[np.float64] | None
    )  # 3x3: fixed (working) px -> moving px (camera: best-fit homography)
    ssim: float
    model: str = ""
    c: float = float("nan")
    d: float = float("nan")
    matches: int = 0
    inliers: int = 0
    rounds: int = 0
    evaluations: int = 0
    history: list[float] = field(default_factory=list)
    pose: tuple[NDArray, NDArray] | None = (
        None  # camera model: (rvec, tvec) fixed camera -> moving camera
    )


def to_u8(image: NDArray) -> NDArray[np.uint8]:
    return np.clip(np.asarray(image, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def sift_features(
    image: NDArray, mask: NDArray[np.bool_] | None, p: CoarseParams = CoarseParams()
) -> Features:
    """SIFT keypoints and descriptors of a [0, 1] image inside a (dilated) mask."""
    sift = cv2.SIFT.create(nfeatures=p.max_features, contrastThreshold=p.contrast_threshold)
    img = to_u8(image)
    m = None
    r0 = c0 = 0
    if mask is not None and mask.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * p.mask_dilate_px + 1,) * 2)
        m = cv2.dilate(mask.astype(np.uint8) * 255, k)
        # SIFT builds its pyramid over the whole image whatever the mask: give it the plant's
        # bounding box only (plus room for the descriptor windows)
        rows, cols = np.nonzero(m)
        pad = 24
        r0, c0 = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
        r1, c1 = min(rows.max() + pad + 1, img.shape[0]), min(cols.max() + pad + 1, img.shape[1])
        img, m = img[r0:r1, c0:c1], m[r0:r1, c0:c1]
    kps, desc = sift.detectAndCompute(img, m)
    if desc is None or len(kps) == 0:
        return Features(
            np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32)
        )
    pts = np.array([k.pt for k in kps], np.float32) + np.array([c0, r0], np.float32)
    return Features(pts, np.array([k.response for k in kps], np.float32), desc.astype(np.float32))


def descriptor_distances(a: Features, b: Features) -> NDArray[np.float32]:
    """Euclidean distances between all descriptor pairs (Na, Nb)."""
    aa = (a.descriptors**2).sum(1)[:, None]
    bb = (b.descriptors**2).sum(1)[None, :]
    d2 = aa + bb - 2.0 * a.descriptors @ b.descriptors.T
    return np.sqrt(np.clip(d2, 0, None)).astype(np.float32)


def mutual_matches(
    dist: NDArray[np.float32], keep_a: NDArray[np.bool_], keep_b: NDArray[np.bool_]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float32]]:
    """Mutual nearest neighbours among the kept keypoints: (index in a, index in b, distance)."""
    ia, ib = np.flatnonzero(keep_a), np.flatnonzero(keep_b)
    if len(ia) == 0 or len(ib) == 0:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0, np.float32)
    sub = dist[np.ix_(ia, ib)]
    best_b = sub.argmin(1)
    best_a = sub.argmin(0)
    mutual = best_a[best_b] == np.arange(len(ia))
    ra = np.flatnonzero(mutual)
    return ia[ra], ib[best_b[ra]], sub[ra, best_b[ra]]


def fit_model(
    model: str, src: NDArray, dst: NDArray, ransac_px: float, seed: int = 0
) -> tuple[NDArray[np.float64] | None, int]:
    """Robust fit of ``model`` (src -> dst); returns (3x3 or None, inlier count)."""
    if model not in MODELS:
        raise ValueError(f"unknown transformation model {model!r}; choose from {MODELS}")
    if len(src) < MIN_MATCHES[model]:
        return None, 0
    src = np.ascontiguousarray(src, np.float32)
    dst = np.ascontiguousarray(dst, np.float32)
    cv2.setRNGSeed(seed)
    if model == "similarity":
        m, inl = cv2.estimateAffinePartial2D(
            src,
            dst,
            method=cv2.RANSAC,
            ransacReprojThreshold=ransac_px,
            maxIters=2000,
            confidence=0.995,
        )
    elif model == "affine":
        if len(src) < 4:
            m, inl = cv2.estimateAffine2D(
                src, dst, method=cv2.RANSAC, ransacReprojThreshold=ransac_px
            )
        else:
            u = cv2.UsacParams()
            u.sampler, u.score = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_MAGSAC
            u.threshold, u.confidence, u.maxIterations = ransac_px, 0.995, 2000
            u.loMethod, u.loIterations, u.loSampleSize = cv2.LOCAL_OPTIM_SIGMA, 10, 14
            m, inl = cv2.estimateAffine2D(src, dst, params=u)
    elif model == "projective":
        m, inl = cv2.findHomography(
            src, dst, cv2.USAC_MAGSAC, ransac_px, maxIters=2000, confidence=0.995
        )
    else:
        raise ValueError(f"unknown transformation model {model!r}; choose from {MODELS}")
    if m is None or not np.all(np.isfinite(m)):
        return None, 0
    h = np.eye(3)
    h[: m.shape[0], :] = m
    if abs(h[2, 2]) < 1e-12:
        return None, 0
    return h / h[2, 2], int(inl.sum()) if inl is not None else 0


def plausible(h: NDArray, max_scale_ratio: float = 4.0) -> bool:
    """Reject degenerate fits: folded, collapsed or wildly anisotropic linear parts."""
    a = h[:2, :2]
    det = np.linalg.det(a)
    if not np.isfinite(det) or det <= 0:
        return False
    sv = np.linalg.svd(a, compute_uv=False)
    return sv[1] > 1e-3 and sv[0] / sv[1] < max_scale_ratio


class _Scorer:
    """SSIM of the moving image warped onto the fixed image, on the fixed plant mask's bounding
    box (plus a margin), inside the union of both plant masks."""

    def __init__(
        self, fixed, moving, fixed_mask, moving_mask, margin: int = 16, geometry=None, grid=None
    ) -> None:
        self.geometry, self.grid = geometry, grid
        rows, cols = np.nonzero(fixed_mask)
        self.r0, self.c0 = max(rows.min() - margin, 0), max(cols.min() - margin, 0)
        r1, c1 = (
            min(rows.max() + margin + 1, fixed.shape[0]),
            min(cols.max() + margin + 1, fixed.shape[1]),
        )
        self.shape = (r1 - self.r0, c1 - self.c0)
        self.fixed = fixed[self.r0 : r1, self.c0 : c1]
        self.fmask = fixed_mask[self.r0 : r1, self.c0 : c1]
        self.ref = SsimReference(self.fixed)
        self.moving = moving
        self.mmask = moving_mask.astype(np.float32)
        self.shift = np.array([[1, 0, self.c0], [0, 1, self.r0], [0, 0, 1.0]])

    def __call__(self, h: NDArray) -> float:
        hc = h @ self.shift
        warped = warp_to_grid(self.moving, hc, self.shape)
        wmask = warp_to_grid(self.mmask, hc, self.shape, cv2.INTER_NEAREST) > 0.5
        return self.ref.score(warped, self.fmask | wmask)

    def crop_pixels(self) -> NDArray:
        cols, rows = np.meshgrid(
            np.arange(self.shape[1], dtype=float) + self.c0,
            np.arange(self.shape[0], dtype=float) + self.r0,
        )
        return np.stack([cols, rows], -1)

    def camera(self, pose: tuple[NDArray, NDArray]) -> float:
        q = self.geometry.map_fixed(
            pose[0], pose[1], self.grid.to_fixed(self.crop_pixels())
        ).astype(np.float32)
        q = np.nan_to_num(q, nan=-10.0)
        warped = cv2.remap(self.moving, q[..., 0], q[..., 1], cv2.INTER_CUBIC, borderValue=0)
        wmask = cv2.remap(self.mmask, q[..., 0], q[..., 1], cv2.INTER_NEAREST, borderValue=0) > 0.5
        return self.ref.score(warped, self.fmask | wmask)


def _nodes(lo: float, hi: float, parts: int, keep_low: bool) -> NDArray[np.float64]:
    x = np.linspace(lo, hi, parts + 2)
    return x[:-1] if keep_low else x[1:]


def _span(values: list[float], nodes: NDArray, lo: float, hi: float) -> tuple[float, float]:
    a, b = min(values), max(values)
    step = float(np.median(np.diff(nodes))) if len(nodes) > 1 else 0.0
    if b - a < 1e-12:  # all best at one node: search the neighbourhood of it
        a, b = a - step, b + step
    return max(a, lo), min(b, hi)


def coarse_register(
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_],
    moving_mask: NDArray[np.bool_],
    p: CoarseParams = CoarseParams(),
    geometry=None,
    grid=None,
) -> CoarseResult:
    """Adaptive-threshold feature registration (module docstring). The transform maps fixed
    pixels to moving pixels (sample the moving image at ``T @ x``). With ``geometry`` (a
    :class:`~processing.registration.geometry.DepthGeometry`) and ``grid`` (the
    :class:`~processing.registration.result.WorkGrid` of ``fixed``), the "camera" model joins the
    search."""
    ff = sift_features(fixed, fixed_mask, p)
    fm = sift_features(moving, moving_mask, p)
    if len(ff.points) < 2 or len(fm.points) < 2:
        return CoarseResult(None, float("nan"))
    dist = descriptor_distances(ff, fm)
    score = _Scorer(fixed, moving, fixed_mask, moving_mask, geometry=geometry, grid=grid)
    unknown = [m for m in p.models if m not in MODELS + DEPTH_MODELS]
    if unknown:
        raise ValueError(
            f"CoarseParams.models: unknown {unknown}; choose from {MODELS + DEPTH_MODELS}"
        )
    models = [m for m in p.models if m != "camera" or geometry is not None]
    resp = np.concatenate([ff.response, fm.response])
    c_lo, c_hi = float(resp.min()), float(resp.max())
    ia, ib, dd = mutual_matches(dist, np.ones(len(ff.points), bool), np.ones(len(fm.points), bool))
    if len(dd) < 2:
        return CoarseResult(None, float("nan"))
    d_lo, d_hi = float(dd.min()), float(dd.max())
    search = _GridSearch(ff, fm, dist, score, models, p, geometry, grid)
    prev = None
    for rnd in range(1, p.max_rounds + 1):
        cs = _nodes(c_lo, c_hi, p.n_c, keep_low=True)
        ds = _nodes(d_lo, d_hi, p.n_d, keep_low=False)
        results = search.round(cs, ds)
        best = search.best
        if not results:
            break
        round_best = max(r[0] for r in results)
        best.history.append(float(max(round_best, best.ssim)))
        best.rounds = rnd
        if prev is not None and (best.ssim - prev) / max(abs(prev), 1e-9) <= p.e1:
            break
        prev = best.ssim
        top = sorted(results, key=lambda r: -r[0])[: p.top_k]
        c_lo, c_hi = _span([r[1] for r in top], cs, c_lo, c_hi)
        d_lo, d_hi = _span([r[2] for r in top], ds, d_lo, d_hi)
    best = search.best
    if best.pose is not None:  # a homography stand-in for the camera model, fitted over the plant
        best.transform = _camera_homography(best.pose, score, geometry, grid)
    if best.transform is None:
        best.ssim = float("nan")
    return best


class _GridSearch:
    """One coarse search's state: every (model, match set) fitted and scored once (``cache``),
    and the best result so far (``best``)."""

    def __init__(
        self, ff, fm, dist, score, models: list[str], p: CoarseParams, geometry, grid
    ) -> None:
        self.ff, self.fm, self.dist, self.score = ff, fm, dist, score
        self.models, self.p, self.geometry, self.grid = models, p, geometry, grid
        self.cache: dict[tuple[str, bytes], tuple[float, object, int]] = {}
        self.best = CoarseResult(None, -np.inf)

    def round(self, cs, ds) -> list[tuple[float, float, float]]:
        """Every (response threshold c, distance threshold d, model) of one round of the grid:
        the finite scores as (ssim, c, d)."""
        results: list[tuple[float, float, float]] = []
        for c in cs:
            a, b, dist_ab = mutual_matches(self.dist, self.ff.response >= c, self.fm.response >= c)
            for d in ds:
                sel = dist_ab <= d + 1e-6
                key_idx = np.stack([a[sel], b[sel]]).astype(np.int32).tobytes()
                for model in self.models:
                    s, h, inl = self._scored(model, key_idx, a[sel], b[sel])
                    if np.isfinite(s):
                        results.append((s, c, d))
                        if s > self.best.ssim:
                            self._keep(s, model, h, c, d, int(sel.sum()), inl)
        return results

    def _scored(self, model: str, key_idx: bytes, ia, ib) -> tuple[float, object, int]:
        key = (model, key_idx)
        if key not in self.cache:
            self.cache[key] = self._fit(model, self.ff.points[ia], self.fm.points[ib])
            self.best.evaluations += 1
        return self.cache[key]

    def _fit(self, model: str, src, dst) -> tuple[float, object, int]:
        p = self.p
        if model == "camera":
            from .geometry import fit_camera

            pose, inl = (
                fit_camera(self.geometry, self.grid.to_fixed(src), dst, p.ransac_px, p.seed)
                if len(src) >= MIN_MATCHES["camera"]
                else (None, 0)
            )
            return (self.score.camera(pose) if pose is not None else -np.inf), pose, inl
        h, inl = fit_model(model, src, dst, p.ransac_px, p.seed)
        return (self.score(h) if h is not None and plausible(h) else -np.inf), h, inl

    def _keep(
        self, s: float, model: str, h, c: float, d: float, matches: int, inliers: int
    ) -> None:
        best = self.best
        best.ssim, best.model = s, model
        if model == "camera":
            best.pose, best.transform = h, None
        else:
            best.pose, best.transform = None, h
        best.c, best.d, best.matches, best.inliers = float(c), float(d), matches, inliers


def _camera_homography(pose, score, geometry, grid):
    """The homography that best stands in for the camera model's mapping over the plant."""
    x = score.crop_pixels()[score.fmask]
    q = geometry.map_fixed(pose[0], pose[1], grid.to_fixed(x))
    ok = np.isfinite(q).all(1)
    hh, _ = cv2.findHomography(x[ok].astype(np.float32), q[ok].astype(np.float32), 0)
    return hh


def transform_points(h: NDArray, pts: NDArray) -> NDArray:
    return apply_h(h, pts)
