"""Step 1 of 001_... "Multimodal image registration": segmentation and brightness balancing.

* RGB-D plant mask: HSV thresholds on the colour image and a depth window on the registered
  depth, less the silhouette pixels whose depth lies on the background behind the plant (see
  :func:`behind_neighbours`); spectral plant mask: NDVI threshold from the bands nearest red and NIR; both cleaned
  with morphological opening/closing and removal of small components.
* Fixed image: the G channel of the colour image; moving image: the band nearest a chosen
  wavelength (the paper used band 7, 740.7 nm; chosen here by wavelength, not index, since the
  index depends on the camera), histogram-matched to the fixed image inside the plant masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from skimage.exposure import match_histograms

PAPER_MOVING_NM = 740.7  # 001_..., step 1: band 7 of the 25-band snapshot camera


@dataclass(frozen=True)
class MaskParams:
    """Segmentation thresholds. Hue in degrees (0..360), saturation and value in 0..1."""

    hue_deg: tuple[float, float] = (45.0, 170.0)
    min_saturation: float = 0.15
    min_value: float = 0.04
    depth_range_mm: tuple[float, float] = (250.0, 2000.0)
    # a mask pixel this far behind the nearest masked depth within edge_behind_px pixels is a
    # mixed edge pixel whose depth ray hit the background (None: keep them); 1 px suits a depth
    # image registered to colour with one-pixel mixed edges, a sensor with wider flying-pixel
    # bands needs more (it also trims that much of a leaf's rim behind another leaf's edge)
    edge_behind_mm: float | None = 30.0
    edge_behind_px: int = 1
    red_nm: float = 670.0
    nir_nm: float = 800.0
    ndvi_threshold: float = 0.4
    dark_dn: float = 16.0  # sensor offset removed before NDVI
    min_nir_fraction: float = (
        0.03  # NIR signal below this fraction of the 99th percentile is background
    )
    open_px: int = 1
    close_px: int = 2
    min_area_px: int = 30


def band_nearest(wavelengths_nm: NDArray, target_nm: float) -> int:
    """Index of the band whose centre is nearest ``target_nm``; raises if it is more than one
    band spacing away (the camera does not cover the wavelength)."""
    wl = np.asarray(wavelengths_nm, float)
    if wl.ndim != 1 or len(wl) == 0:
        raise ValueError(f"wavelengths_nm must be a non-empty 1-D array, got shape {wl.shape}")
    i = int(np.argmin(np.abs(wl - target_nm)))
    spacing = float(np.median(np.abs(np.diff(wl)))) if len(wl) > 1 else np.inf
    if abs(wl[i] - target_nm) > max(spacing, 1.0):
        raise ValueError(
            f"no band near {target_nm} nm: bands span {wl.min():.1f}-{wl.max():.1f} nm"
        )
    return i


def clean_mask(
    mask: NDArray[np.bool_], open_px: int = 1, close_px: int = 2, min_area_px: int = 30
) -> NDArray[np.bool_]:
    """Morphological clean-up: opening (specks), closing (holes, gaps), small components removed."""
    m = np.asarray(mask, bool).astype(np.uint8)
    if open_px > 0:
        m = np.asarray(
            cv2.morphologyEx(
                m,
                cv2.MORPH_OPEN,
                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1,) * 2),
            ),
            np.uint8,
        )
    if close_px > 0:
        m = np.asarray(
            cv2.morphologyEx(
                m,
                cv2.MORPH_CLOSE,
                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1,) * 2),
            ),
            np.uint8,
        )
    if min_area_px > 1:
        return remove_small_components(m.astype(bool), min_area_px)
    return m.astype(bool)


def remove_small_components(mask: NDArray[np.bool_], min_area_px: int) -> NDArray[np.bool_]:
    """``mask`` less its 4-connected components of fewer than ``min_area_px`` pixels (what
    scikit-image's ``remove_small_objects(mask, max_size=min_area_px - 1)`` keeps, with its
    default connectivity 1), by OpenCV's labelling: ~3x faster on a 1280 x 720 mask."""
    m = np.asarray(mask, bool)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=4)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area_px
    keep[0] = False  # label 0 is the background
    return keep[np.asarray(labels, np.int32)] & m


def rgbd_plant_mask(
    color: NDArray[np.uint8], depth_mm: NDArray | None, p: MaskParams = MaskParams()
) -> NDArray[np.bool_]:
    """Plant pixels of an RGB-D frame: HSV thresholds (vegetation hue, saturated, lit) and, when
    depth is given, a depth window (invalid depth counts as background)."""
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"color must be (H, W, 3) uint8 RGB, got {color.shape} {color.dtype}")
    hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    hue = hsv[..., 0] * (360.0 / 256.0)
    sat, val = hsv[..., 1] / 255.0, hsv[..., 2] / 255.0
    m = (
        (hue >= p.hue_deg[0])
        & (hue <= p.hue_deg[1])
        & (sat >= p.min_saturation)
        & (val >= p.min_value)
    )
    if depth_mm is not None:
        d = np.asarray(depth_mm)
        if d.shape != color.shape[:2]:
            raise ValueError(f"depth_mm shape {d.shape} does not match color {color.shape[:2]}")
        with np.errstate(invalid="ignore"):
            m &= np.isfinite(d) & (d >= p.depth_range_mm[0]) & (d <= p.depth_range_mm[1])
    m = clean_mask(m, p.open_px, p.close_px, p.min_area_px)
    if depth_mm is not None and p.edge_behind_mm is not None:
        m &= ~behind_neighbours(
            np.asarray(depth_mm, np.float32), m, p.edge_behind_mm, p.edge_behind_px
        )
    return m


def behind_neighbours(
    depth_mm: NDArray[np.float32], mask: NDArray[np.bool_], jump_mm: float, radius_px: int = 1
) -> NDArray[np.bool_]:
    """Pixels of ``mask`` more than ``jump_mm`` behind the nearest depth of ``mask`` within
    ``radius_px`` (a (2r + 1)-square neighbourhood).

    Why: a colour pixel on the plant's silhouette is partly leaf, partly background, and green
    enough for the HSV test, but its depth (one ray, or the sensor's mixed return) is often the
    background's: on the simulated station 3-4 % of the mask, ~0.4 m behind the leaves. Kept,
    they become points floating behind the plant with leaf spectra, and the camera model maps
    them with the background's parallax. The rim of a leaf seen behind another leaf's edge goes
    too; those pixels mix the two leaves."""
    z = np.where(mask & np.isfinite(depth_mm), depth_mm, np.float32(1e9)).astype(np.float32)
    nearest = cv2.erode(z, np.ones((2 * radius_px + 1,) * 2, np.uint8))
    with np.errstate(invalid="ignore"):
        return mask & (depth_mm - nearest > jump_mm)


def ndvi(
    cube: NDArray,
    wavelengths_nm: NDArray,
    red_nm: float = 670.0,
    nir_nm: float = 800.0,
    dark_dn: float = 0.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """NDVI = (NIR - red) / (NIR + red) from the bands nearest ``red_nm`` and ``nir_nm``
    (dark offset removed); returns (ndvi, nir)."""
    r = np.clip(
        cube[..., band_nearest(wavelengths_nm, red_nm)].astype(np.float32) - dark_dn, 0, None
    )
    n = np.clip(
        cube[..., band_nearest(wavelengths_nm, nir_nm)].astype(np.float32) - dark_dn, 0, None
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(n + r > 0, (n - r) / (n + r), 0.0).astype(np.float32)
    return v, n


def spectral_plant_mask(
    cube: NDArray, wavelengths_nm: NDArray, p: MaskParams = MaskParams()
) -> NDArray[np.bool_]:
    """Plant pixels of a snapshot cube: NDVI above threshold where the NIR signal is above noise."""
    cube = np.asarray(cube)
    if cube.ndim != 3 or cube.shape[2] != len(wavelengths_nm):
        raise ValueError(
            f"cube must be (rows, cols, {len(wavelengths_nm)}) to match wavelengths_nm, got {cube.shape}"
        )
    v, nir = ndvi(cube, wavelengths_nm, p.red_nm, p.nir_nm, p.dark_dn)
    floor = p.min_nir_fraction * max(float(np.percentile(nir, 99)), 1e-6)
    return clean_mask((v >= p.ndvi_threshold) & (nir > floor), p.open_px, p.close_px, p.min_area_px)


def to_unit(image: NDArray, mask: NDArray[np.bool_] | None = None) -> NDArray[np.float32]:
    """Scale to [0, 1] by the 99.5th percentile inside ``mask`` (whole image if None)."""
    a = np.asarray(image, np.float32)
    ref = a[mask] if mask is not None and mask.any() else a
    hi = float(np.percentile(ref, 99.5)) if ref.size else 1.0
    lo = float(min(ref.min(), 0.0)) if ref.size else 0.0
    return np.clip((a - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def match_to(
    moving: NDArray,
    fixed: NDArray,
    moving_mask: NDArray[np.bool_],
    fixed_mask: NDArray[np.bool_],
    background: float = 0.0,
) -> NDArray[np.float32]:
    """Histogram-match the plant pixels of ``moving`` to those of ``fixed`` (001_..., step 1);
    background pixels are set to ``background`` (the images are segmented)."""
    out = np.full(moving.shape, background, np.float32)
    if moving_mask.sum() < 2 or fixed_mask.sum() < 2:
        return out
    out[moving_mask] = match_histograms(
        np.asarray(moving, np.float32)[moving_mask], np.asarray(fixed, np.float32)[fixed_mask]
    )
    return out


@dataclass
class Prepared:
    """The preprocessed pair: segmented fixed (G channel) and moving (chosen band, histogram
    matched) images in [0, 1], their plant masks and the moving band index."""

    fixed: NDArray[np.float32]
    moving: NDArray[np.float32]
    fixed_mask: NDArray[np.bool_]
    moving_mask: NDArray[np.bool_]
    moving_band: int
    fixed_full: NDArray[np.float32] | None = None  # the same images before segmentation
    moving_full: NDArray[np.float32] | None = None


def prepare_pair(
    color: NDArray[np.uint8],
    depth_mm: NDArray | None,
    cube: NDArray,
    wavelengths_nm: NDArray,
    moving_nm: float = PAPER_MOVING_NM,
    p: MaskParams = MaskParams(),
) -> Prepared:
    """Step 1 for one view (see module docstring)."""
    fmask = rgbd_plant_mask(color, depth_mm, p)
    mmask = spectral_plant_mask(cube, wavelengths_nm, p)
    if not fmask.any():
        raise ValueError(
            "no plant pixels in the RGB-D frame (HSV/depth thresholds left an empty mask)"
        )
    if not mmask.any():
        raise ValueError(
            "no plant pixels in the snapshot frame (NDVI threshold left an empty mask)"
        )
    band = band_nearest(wavelengths_nm, moving_nm)
    fixed_full = to_unit(color[..., 1], fmask)
    fixed = np.where(fmask, fixed_full, 0.0).astype(np.float32)
    moving_full = to_unit(np.clip(cube[..., band].astype(np.float32) - p.dark_dn, 0, None), mmask)
    moving = match_to(moving_full, fixed, mmask, fmask)
    return Prepared(fixed, moving, fmask, mmask, band, fixed_full, moving_full)
