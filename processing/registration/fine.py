"""Step 3 of 001_...: fine registration by Thirion's Demons, iterated in blocks until the SSIM
gain is <= e2.

The paper's Eq. 3, ``u = (s - m∘t) ∇m / (|∇m|^2 + α^2 (s - m∘t))``, lacks the square on the
intensity difference in the denominator; Thirion's rule (and SimpleITK's implementation) is
``u = (s - m∘t) ∇ / (|∇|^2 + (s - m∘t)^2 / K)``, which is what runs here. ``variant="thirion"``
uses ``DemonsRegistrationFilter`` with the moving-image gradient (the paper's ``∇m``);
``"symmetric"`` (default) uses ``FastSymmetricForcesDemonsRegistrationFilter`` (the mean of both
gradients), which converges in fewer iterations for the same result. The field is smoothed by a
Gaussian (``sigma_px``) after every iteration (the regularisation of Thirion's demons).

A coarse-to-fine pyramid (``levels``) takes the larger parallax displacements first at half
resolution; each level runs blocks of ``iterations`` and stops on the paper's rule
``(SSIM_step - SSIM_step-1) / SSIM_step-1 <= e2``; the field with the best SSIM is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import SimpleITK as sitk
from numpy.typing import NDArray

from .metrics import masked_ssim, masked_ssim_fast


@dataclass(frozen=True)
class FineParams:
    variant: str = "symmetric"  # or "thirion"
    iterations: int = 10  # per block
    max_blocks: int = 12  # per pyramid level
    e2: float = 1e-3
    sigma_px: float = (
        4.0  # displacement-field smoothing (px); 2 fits intensity noise, 4-6 follow geometry
    )
    max_step_px: float = 0.5
    levels: int = 2
    # the finest pyramid level Demons runs at (0: full resolution); coarser levels' fields are
    # upsampled to the full grid
    finest_level: int = 0
    threads: int = 2


@dataclass
class FineResult:
    displacement: NDArray[np.float32]  # (rows, cols, 2): sample moving at x + d(x)
    ssim: float
    ssim_start: float
    blocks: int = 0
    history: list[float] = field(default_factory=list)


def warp_by_field(
    moving: NDArray, disp: NDArray, interpolation: int = cv2.INTER_LINEAR
) -> NDArray[np.float32]:
    """``moving(x + d(x))`` on the field's grid."""
    h, w = disp.shape[:2]
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return np.asarray(
        cv2.remap(
            np.asarray(moving, np.float32),
            cols + disp[..., 0],
            rows + disp[..., 1],
            interpolation,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        ),
        np.float32,
    )


def _filter(
    p: FineParams,
) -> sitk.FastSymmetricForcesDemonsRegistrationFilter | sitk.DemonsRegistrationFilter:
    f: sitk.FastSymmetricForcesDemonsRegistrationFilter | sitk.DemonsRegistrationFilter
    if p.variant == "symmetric":
        sym = sitk.FastSymmetricForcesDemonsRegistrationFilter()
        sym.SetMaximumUpdateStepLength(p.max_step_px)
        f = sym
    elif p.variant == "thirion":
        thirion = sitk.DemonsRegistrationFilter()
        thirion.SetUseMovingImageGradient(True)
        f = thirion
    else:
        raise ValueError(f"unknown Demons variant {p.variant!r}; choose 'symmetric' or 'thirion'")
    f.SetNumberOfIterations(p.iterations)
    f.SetSmoothDisplacementField(True)
    f.SetStandardDeviations(p.sigma_px)
    f.SetNumberOfWorkUnits(p.threads)
    return f


def _to_sitk_field(d: NDArray) -> sitk.Image:
    return sitk.GetImageFromArray(d.astype(np.float64), isVector=True)


def _level(
    fixed: NDArray,
    moving: NDArray,
    mask: NDArray[np.bool_],
    disp: NDArray,
    p: FineParams,
    sigma: float,
) -> tuple[NDArray, float, float, int, list[float]]:
    f = _filter(FineParams(**{**p.__dict__, "sigma_px": sigma}))
    fi = sitk.GetImageFromArray(fixed.astype(np.float32))
    mi = sitk.GetImageFromArray(moving.astype(np.float32))
    start = masked_ssim_fast(fixed, warp_by_field(moving, disp), mask)
    best_d, best_s, prev = disp, start, start
    history = [start]
    field_img = _to_sitk_field(disp)
    blocks = 0
    for blocks in range(1, p.max_blocks + 1):
        field_img = f.Execute(fi, mi, field_img)
        d = sitk.GetArrayFromImage(field_img).astype(np.float32)
        s = masked_ssim_fast(fixed, warp_by_field(moving, d), mask)
        history.append(s)
        if s > best_s:
            best_d, best_s = d, s
        if (s - prev) / max(abs(prev), 1e-9) <= p.e2:
            break
        prev = s
    return best_d, best_s, start, blocks, history


def demons_refine(
    fixed: NDArray, moving: NDArray, mask: NDArray[np.bool_], p: FineParams = FineParams()
) -> FineResult:
    """Non-rigid refinement of a coarse-aligned pair on the same grid; SSIM inside ``mask``."""
    fixed = np.asarray(fixed, np.float32)
    moving = np.asarray(moving, np.float32)
    if fixed.shape != moving.shape or mask.shape != fixed.shape:
        raise ValueError(
            f"fixed {fixed.shape}, moving {moving.shape} and mask {mask.shape} must share one grid"
        )
    h, w = fixed.shape
    disp = np.zeros((h, w, 2), np.float32)
    history: list[float] = []
    blocks = 0
    start = None
    if not 0 <= p.finest_level < max(p.levels, 1):
        raise ValueError(
            f"FineParams.finest_level is {p.finest_level}; expected 0 <= it < levels ({p.levels})"
        )
    for lev in range(p.levels - 1, p.finest_level - 1, -1):
        k = 2**lev
        if min(h, w) // k < 16:
            continue
        if k > 1:
            size = (w // k, h // k)
            fl = cv2.resize(fixed, size, interpolation=cv2.INTER_AREA)
            ml = cv2.resize(moving, size, interpolation=cv2.INTER_AREA)
            mk = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
            dl = cv2.resize(disp, size, interpolation=cv2.INTER_LINEAR) / k
        else:
            fl, ml, mk, dl = fixed, moving, mask, disp
        dl, s, s0, b, hist = _level(
            fl, ml, mk, dl, p, p.sigma_px if k == 1 else max(p.sigma_px / k, 1.0)
        )
        start = s0 if start is None else start
        blocks += b
        history += hist
        disp = dl if k == 1 else cv2.resize(dl, (w, h), interpolation=cv2.INTER_LINEAR) * k
    final = masked_ssim(fixed, warp_by_field(moving, disp), mask)
    return FineResult(
        disp.astype(np.float32),
        final,
        float(start if start is not None else final),
        blocks,
        history,
    )
