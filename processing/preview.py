"""Quick-look images of a capture: a three-band composite of a hyperspectral cube and colourised
depth (the arrays; :mod:`processing.figures` titles and labels them).

Pure functions on arrays. :func:`pseudo_rgb` streams over the cube in blocks of lines, so a
memory-mapped 830 MB cube is never read whole; only the three chosen bands are touched.
"""

from __future__ import annotations

import numpy as np

RGB_NM = (640.0, 550.0, 460.0)


def nearest_bands(wavelengths_nm: np.ndarray, targets_nm: tuple[float, ...] = RGB_NM) -> list[int]:
    """Index of the band nearest to each target wavelength."""
    wl = np.asarray(wavelengths_nm, float)
    if wl.ndim != 1 or wl.size == 0:
        raise ValueError(f"wavelengths_nm must be a non-empty 1-D array, got shape {wl.shape}")
    return [int(np.argmin(np.abs(wl - t))) for t in targets_nm]


def pseudo_rgb(
    cube: np.ndarray,
    wavelengths_nm: np.ndarray,
    *,
    chunk_lines: int = 128,
    percentiles: tuple[float, float] = (1.0, 99.0),
    bands: list[int] | None = None,
) -> np.ndarray:
    """uint8 (lines, pixels, 3) image from three bands of ``cube`` (lines, pixels, bands): ``bands``
    (red, green, blue indices, e.g. :func:`processing.figures.composite_bands`), by default those
    nearest 640/550/460 nm. Each channel is stretched linearly between its own low and high
    percentile (robust to a few saturated or dead pixels); a flat channel maps to 0."""
    if cube.ndim != 3:
        raise ValueError(f"cube must be (lines, pixels, bands), got shape {cube.shape}")
    if len(wavelengths_nm) != cube.shape[2]:
        raise ValueError(f"{len(wavelengths_nm)} wavelengths for a cube of {cube.shape[2]} bands")
    idx = list(bands) if bands is not None else nearest_bands(wavelengths_nm)
    if len(idx) != 3 or not all(0 <= i < cube.shape[2] for i in idx):
        raise ValueError(f"bands must be three band indices below {cube.shape[2]}, got {idx}")
    lines, pixels, _ = cube.shape
    rgb = np.empty((lines, pixels, 3), np.float32)
    for a in range(0, lines, chunk_lines):
        rgb[a : a + chunk_lines] = cube[a : a + chunk_lines][:, :, idx]
    out = np.zeros((lines, pixels, 3), np.uint8)
    if lines == 0:
        return out
    for c in range(3):
        ch = rgb[:, :, c]
        lo, hi = np.percentile(ch, percentiles)
        if hi > lo:
            out[:, :, c] = np.clip(np.rint((ch - lo) * (255.0 / (hi - lo))), 0, 255).astype(
                np.uint8
            )
    return out


def colorize_depth(
    depth_mm: np.ndarray, *, range_mm: tuple[float, float] | None = None
) -> np.ndarray:
    """uint8 (H, W, 3) false-colour image of a depth map (near = warm, far = cool; invalid
    (NaN) pixels black). The range defaults to the 1st-99th percentile of the valid depths."""
    import matplotlib

    z = np.asarray(depth_mm, np.float64)
    if z.ndim != 2:
        raise ValueError(f"depth_mm must be 2-D (H, W), got shape {z.shape}")
    valid = np.isfinite(z)
    out = np.zeros(z.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = range_mm if range_mm is not None else tuple(np.percentile(z[valid], (1.0, 99.0)))
    span = max(hi - lo, 1e-9)
    t = np.clip((z - lo) / span, 0.0, 1.0)
    cmap = matplotlib.colormaps["turbo_r"]
    colours = (cmap(t[valid])[:, :3] * 255.0 + 0.5).astype(np.uint8)
    out[valid] = colours
    return out
