"""Smile, keystone and bad-pixel correction of pushbroom samples.

A spectrograph with smile and keystone records the ideal (pixel ``v``, band ``b``) at
``(v + keystone(v, b), b + smile(v, b))`` (the displacements measured by
:mod:`calibration.spectral`). Rather than resampling the whole cube (0.4 G samples per scan),
fusion samples the recorded cube where each fused point's ideal spectrum was recorded: per point
and band, linear interpolation across the four columns around ``v + keystone`` (each column
sampled bilinearly in the line coordinate ``u``), then along the bands at ``b + smile``. Bad
pixels are replaced by the mean of their neighbours across the line in the same band.
"""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np


def sample_corrected(
    sample: Callable[[np.ndarray, np.ndarray], np.ndarray],
    u: np.ndarray,
    v: np.ndarray,
    pixels: int,
    bands: int,
    smile: Callable,
    keystone: Callable,
    bad_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Corrected spectra (N, bands) of points at fractional line ``u`` and pixel ``v``.

    ``sample(u, v)`` returns the recorded spectra (N, bands) at integer-valued ``v`` (e.g.
    :func:`processing.fusion.sample_cube` bound to the cube); ``smile(v, b)`` and
    ``keystone(v, b)`` are the displacements (broadcasting), ``bad_mask`` (pixels, bands)."""
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    n = len(u)
    if n == 0:
        return np.zeros((0, bands), np.float32)
    b = np.arange(bands, dtype=float)[None, :]
    v_rec = v[:, None] + keystone(v[:, None], b)  # (N, B) recorded pixel of band b
    base = np.floor(v).astype(int) - 1
    cols = []
    for j in range(4):
        c = np.clip(base + j, 0, pixels - 1)
        col = sample(u, c.astype(float))
        if bad_mask is not None:
            col = np.where(bad_mask[c], np.nan, col)
        cols.append(col)
    stack = np.stack(cols, 1)  # (N, 4, B)
    if bad_mask is not None:
        # a bad pixel: the mean of its neighbours across the line (same band)
        left = np.concatenate([stack[:, :1], stack[:, :-1]], 1)
        right = np.concatenate([stack[:, 1:], stack[:, -1:]], 1)
        with warnings.catch_warnings():  # both neighbours bad: the other good columns stand in
            warnings.simplefilter("ignore", RuntimeWarning)
            fill = np.nanmean(np.stack([left, right]), 0)
            fill = np.where(np.isnan(fill), np.nanmean(stack, 1, keepdims=True), fill)
        stack = np.where(np.isnan(stack), fill, stack)
    pos = np.clip(v_rec - base[:, None], 0, 3)
    i = np.minimum(np.floor(pos).astype(int), 2)
    f = (pos - i).astype(np.float32)
    a = np.take_along_axis(stack, i[:, None, :], 1)[:, 0]
    c = np.take_along_axis(stack, (i + 1)[:, None, :], 1)[:, 0]
    spatial = a * (1 - f) + c * f  # (N, B): recorded band b at the keystone-shifted pixel
    b_rec = np.clip(b + smile(v[:, None], b), 0, bands - 1)
    k = (
        np.minimum(np.floor(b_rec).astype(int), bands - 2)
        if bands > 1
        else np.zeros_like(b_rec, int)
    )
    g = (b_rec - k).astype(np.float32)
    lo = np.take_along_axis(spatial, k, 1)
    hi = np.take_along_axis(spatial, np.minimum(k + 1, bands - 1), 1)
    return (lo * (1 - g) + hi * g).astype(np.float32)
