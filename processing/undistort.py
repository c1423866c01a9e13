"""Undistorted images of area cameras: the image a pinhole camera with the same K would take
(OpenCV's ``initUndistortRectifyMap`` + ``remap``; Brown-Conrady model of
:class:`drivers.geometry.PinholeIntrinsics`). Pure functions on numpy arrays.

Pixel ``p`` of the undistorted image shows the ray ``K^-1 p``; it is sampled in the distorted
image at the distorted projection of that ray. Depth is z-depth along the optical axis, which
undistortion does not change, so depth images are resampled with their nearest pixel (no
mixing across depth edges); colour and spectral images bilinearly.
"""

from __future__ import annotations

import cv2
import numpy as np

from drivers.geometry import PinholeIntrinsics


def _maps(intr: PinholeIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    k = intr.matrix()
    return cv2.initUndistortRectifyMap(
        k, intr.dist_coeffs(), None, k, (intr.width, intr.height), cv2.CV_32FC1
    )


def undistort_image(
    image: np.ndarray, intr: PinholeIntrinsics, nearest: bool = False
) -> np.ndarray:
    """``image`` (H, W) or (H, W, C), taken through ``intr``'s lens, as the pinhole camera
    ``intr.undistorted()`` sees it; outside the distorted image: 0 (NaN for float images)."""
    img = np.asarray(image)
    if img.shape[:2] != (intr.height, intr.width):
        raise ValueError(f"image is {img.shape[:2]}, intrinsics say {(intr.height, intr.width)}")
    if not intr.has_distortion:
        return img
    mx, my = _maps(intr)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    border = np.nan if np.issubdtype(img.dtype, np.floating) else 0
    work = img if img.dtype != np.uint16 or nearest else img.astype(np.float32)
    if work.ndim == 2 or work.shape[2] <= 4:
        out = cv2.remap(work, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
        if out.ndim == 2 and work.ndim == 3:
            out = out[..., None]
    else:  # a spectral cube: remap takes at most 4 channels at a time
        out = np.empty_like(work)
        for b in range(0, work.shape[2], 4):
            part = cv2.remap(
                np.ascontiguousarray(work[..., b : b + 4]),
                mx,
                my,
                interp,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=border,
            )
            out[..., b : b + 4] = part.reshape(out.shape[:2] + (-1,))
    if out.dtype != img.dtype:
        out = np.clip(np.rint(out), 0, np.iinfo(img.dtype).max).astype(img.dtype)
    return out
