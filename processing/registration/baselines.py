"""The classic methods 001_... compares against (Fig. 4, Table 1), behind the same interface as
:func:`processing.registration.register.register_pair`:

* ``feature_only``: SIFT, Lowe's ratio test, one RANSAC affine fit; no adaptive search, no Demons
  (the paper's SURF/Harris/MinEigen/MSER + transformation rows);
* ``intensity``: affine registration maximising Mattes mutual information (SimpleITK; MATLAB's
  multimodal ``imregister`` that the paper's "Intensity" row used is the same metric), started
  from the plant masks' centroids, two-level pyramid.

Both work on the same working grid (fixed image resampled to the moving pixel pitch) and return a
:class:`Registration` with no displacement field.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import SimpleITK as sitk
from numpy.typing import NDArray

from .coarse import CoarseParams, fit_model, sift_features
from .metrics import masked_ssim
from .register import RegistrationError, scaled_fixed
from .result import Registration, WorkGrid, warp_to_grid


def _finish(
    method: str,
    h: NDArray,
    fw: NDArray,
    fwm: NDArray,
    moving: NDArray,
    fixed_shape,
    scale,
    t0: float,
    info: dict,
) -> Registration:
    warped = warp_to_grid(moving, h, fw.shape)
    ssim = masked_ssim(fw, warped, fwm)
    grid = WorkGrid(scale, (0, 0), fw.shape)
    return Registration(
        method,
        h,
        grid,
        tuple(fixed_shape),
        moving.shape,
        None,
        ssim,
        ssim,
        time.perf_counter() - t0,
        info,
    )


def feature_only(
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_] | None = None,
    moving_mask: NDArray[np.bool_] | None = None,
    scale: tuple[float, float] = (1.0, 1.0),
    ratio: float = 0.8,
    ransac_px: float = 3.0,
) -> Registration:
    t0 = time.perf_counter()
    fmask = np.ones(fixed.shape, bool) if fixed_mask is None else fixed_mask
    mmask = np.ones(moving.shape, bool) if moving_mask is None else moving_mask
    fw, fwm, scale = scaled_fixed(np.asarray(fixed, np.float32), fmask, scale)
    p = CoarseParams(
        contrast_threshold=0.04 / 3
    )  # OpenCV's default SIFT threshold is 0.04 / nOctaveLayers... per layer
    ff, fm = sift_features(fw, fwm, p), sift_features(moving, mmask, p)
    if len(ff.points) < 3 or len(fm.points) < 3:
        raise RegistrationError("feature-only baseline: fewer than 3 SIFT keypoints")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(ff.descriptors, fm.descriptors, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 3:
        raise RegistrationError(f"feature-only baseline: {len(good)} matches pass the ratio test")
    src = ff.points[[g.queryIdx for g in good]]
    dst = fm.points[[g.trainIdx for g in good]]
    h, inl = fit_model("affine", src, dst, ransac_px)
    if h is None:
        raise RegistrationError("feature-only baseline: RANSAC found no affine transform")
    return _finish(
        "feature-only",
        h,
        fw,
        fwm,
        moving,
        fixed.shape,
        scale,
        t0,
        {"matches": len(good), "inliers": inl},
    )


def intensity(
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_] | None = None,
    moving_mask: NDArray[np.bool_] | None = None,
    scale: tuple[float, float] = (1.0, 1.0),
    iterations: int = 200,
    bins: int = 32,
    seed: int = 1,
    initial: NDArray | None = None,
) -> Registration:
    """Mattes-MI affine registration; starts from ``initial`` (3x3, working px -> moving px) or,
    by default, from the plant masks' centroids (a translation). ``seed`` of the metric's random
    sampling: any value but 0, which SimpleITK reads as ``sitkWallClock`` (a new sample set, and
    a different result, on every run)."""
    if seed == sitk.sitkWallClock:
        raise ValueError(
            "seed 0 is sitkWallClock in SimpleITK: the baseline would not be reproducible"
        )
    t0 = time.perf_counter()
    fmask = np.ones(fixed.shape, bool) if fixed_mask is None else fixed_mask
    mmask = np.ones(moving.shape, bool) if moving_mask is None else moving_mask
    fw, fwm, scale = scaled_fixed(np.asarray(fixed, np.float32), fmask, scale)
    fi = sitk.GetImageFromArray(fw.astype(np.float32))
    mi = sitk.GetImageFromArray(np.asarray(moving, np.float32))
    # start: the moving plant's centroid over the fixed plant's centroid (a translation)
    fc = np.array(np.nonzero(fwm))[::-1].mean(1)
    mc = np.array(np.nonzero(mmask))[::-1].mean(1)
    tx = sitk.AffineTransform(2)
    tx.SetCenter(fc.tolist())
    if initial is None:
        tx.SetTranslation((mc - fc).tolist())
    else:  # x -> A x + b  ==  A (x - c) + c + t  with  t = A c + b - c
        a0, b0 = np.asarray(initial, float)[:2, :2], np.asarray(initial, float)[:2, 2]
        tx.SetMatrix(a0.ravel().tolist())
        tx.SetTranslation((a0 @ fc + b0 - fc).tolist())
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMattesMutualInformation(bins)
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(0.5, seed)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (17, 17))
    reg.SetMetricFixedMask(sitk.GetImageFromArray(cv2.dilate(fwm.astype(np.uint8), k)))
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(
        learningRate=1.0,
        minStep=1e-4,
        numberOfIterations=iterations,
        relaxationFactor=0.6,
        gradientMagnitudeTolerance=1e-8,
    )
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([2, 1])
    reg.SetSmoothingSigmasPerLevel([1.0, 0.0])
    reg.SetInitialTransform(tx, inPlace=True)
    reg.Execute(fi, mi)
    a = np.asarray(tx.GetMatrix()).reshape(2, 2)
    c = np.asarray(tx.GetCenter())
    t = np.asarray(tx.GetTranslation())
    h = np.eye(3)
    h[:2, :2] = a
    h[:2, 2] = t + c - a @ c  # SimpleITK: x -> A (x - c) + c + t, physical = pixel (spacing 1)
    return _finish(
        "intensity",
        h,
        fw,
        fwm,
        moving,
        fixed.shape,
        scale,
        t0,
        {"iterations": reg.GetOptimizerIteration(), "metric": reg.GetMetricValue()},
    )
