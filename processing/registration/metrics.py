"""Registration quality: SSIM inside the plant mask (001_..., stopping rules of steps 2 and 3,
and the results of Fig. 4) and end-point error against a known mapping."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from skimage.metrics import structural_similarity


def masked_ssim(
    a: NDArray, b: NDArray, mask: NDArray[np.bool_] | None = None, data_range: float = 1.0
) -> float:
    """Mean of the SSIM map (``structural_similarity(..., full=True)``, Gaussian-weighted
    window, sigma 1.5, as Wang et al.) over ``mask``; the whole image when ``mask`` is None.
    Computed on the mask's bounding box (plus the window margin) to save time."""
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    if a.shape != b.shape:
        raise ValueError(f"SSIM needs equal shapes, got {a.shape} and {b.shape}")
    if mask is None:
        mask = np.ones(a.shape, bool)
    if not mask.any():
        return float("nan")
    rows, cols = np.nonzero(mask)
    pad = 6
    r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, a.shape[0])
    c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, a.shape[1])
    if min(r1 - r0, c1 - c0) < 7:
        return float("nan")
    _, smap = structural_similarity(
        a[r0:r1, c0:c1],
        b[r0:r1, c0:c1],
        data_range=data_range,
        full=True,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
    )
    return float(smap[mask[r0:r1, c0:c1]].mean())


def ssim_map_fast(
    a: NDArray, b: NDArray, data_range: float = 1.0, sigma: float = 1.5
) -> NDArray[np.float32]:
    """The SSIM map of :func:`masked_ssim` (Gaussian window, population covariance, the
    constants of Wang et al.) with OpenCV filters: the same numbers, several times faster, for
    the inner loops of the searches (the reported figures use scikit-image)."""
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    r = int(3.5 * sigma + 0.5)  # scikit-image's truncate=3.5
    k = (2 * r + 1, 2 * r + 1)

    def blur(x: NDArray) -> NDArray:
        return cv2.GaussianBlur(x, k, sigma, borderType=cv2.BORDER_REFLECT)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    ma, mb = blur(a), blur(b)
    va = blur(a * a) - ma * ma
    vb = blur(b * b) - mb * mb
    cov = blur(a * b) - ma * mb
    return ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))


class SsimReference:
    """:func:`masked_ssim_fast` against one fixed image ``a`` scored against many candidates
    (the coarse search, step 2): the blurred mean and second moment of ``a`` are computed once,
    the same numbers as :func:`ssim_map_fast` (same filters, same operation order)."""

    def __init__(self, a: NDArray, data_range: float = 1.0, sigma: float = 1.5) -> None:
        self.a = np.asarray(a, np.float32)
        r = int(3.5 * sigma + 0.5)
        self.k, self.sigma = (2 * r + 1, 2 * r + 1), sigma
        self.c1, self.c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
        self.ma = self._blur(self.a)
        self.va = self._blur(self.a * self.a) - self.ma * self.ma

    def _blur(self, x: NDArray) -> NDArray:
        return cv2.GaussianBlur(x, self.k, self.sigma, borderType=cv2.BORDER_REFLECT)

    def score(self, b: NDArray, mask: NDArray[np.bool_]) -> float:
        """``masked_ssim_fast(a, b, mask)``."""
        b = np.asarray(b, np.float32)
        if b.shape != self.a.shape:
            raise ValueError(f"SSIM needs equal shapes, got {self.a.shape} and {b.shape}")
        if not mask.any():
            return float("nan")
        ma, c1, c2 = self.ma, self.c1, self.c2
        mb = self._blur(b)
        vb = self._blur(b * b) - mb * mb
        cov = self._blur(self.a * b) - ma * mb
        s = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (self.va + vb + c2))
        return float(s[mask].mean())


def masked_ssim_fast(
    a: NDArray, b: NDArray, mask: NDArray[np.bool_], data_range: float = 1.0
) -> float:
    """:func:`masked_ssim` with :func:`ssim_map_fast` (whole image; callers crop)."""
    if not mask.any():
        return float("nan")
    return float(ssim_map_fast(a, b, data_range)[mask].mean())


def end_point_error(
    mapping: NDArray, truth: NDArray, mask: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """Per-pixel Euclidean distance (pixels of the moving image) between an estimated and the
    true fixed -> moving mapping (H, W, 2) over ``mask``; pixels where either is NaN (outside
    the moving frame, occluded) count only if the estimate is NaN and the truth is not, as
    infinite error, so an estimate cannot score by leaving pixels unmapped."""
    if mapping.shape != truth.shape or mapping.shape[-1] != 2:
        raise ValueError(f"mapping {mapping.shape} and truth {truth.shape} must both be (H, W, 2)")
    sel = mask & np.isfinite(truth).all(-1)
    err = np.linalg.norm(mapping[sel].astype(np.float64) - truth[sel], axis=-1)
    return np.where(np.isfinite(err), err, np.inf)
