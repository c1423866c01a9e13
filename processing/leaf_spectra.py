"""One definition of a leaf's spectrum, for every table and picture that shows it.

The correction stage flags the points whose reflectance it could not trust (negative, near zero,
above a bound, saturated, leaf edges, cast shadows: ``SpectralCloud.reflectance_flags``, per
point or per point and band). Those points are kept in the cloud (never hidden), but a leaf's
spectrum is the **mean over its points without any flag in any band**: the flagged ones are the
outliers of the correction, and a mean over them reads the NIR plateau high (edge and grazing
points pick up the specular part of the lamps). ``traits.csv``/``traits.json``, the leaf-spectra
figure and the web page's chart all read the spectrum through :func:`leaf_spectrum`, so they show
the same numbers. A leaf whose every point is flagged falls back to the mean over all its points,
and says so (``clean_points == 0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cloud import SpectralCloud


def clean_points(cloud: SpectralCloud) -> np.ndarray:
    """Boolean per point: no correction flag in any band (all True when the cloud has no flags,
    e.g. a DN cloud that no correction ran on)."""
    flags = cloud.reflectance_flags
    if flags is None:
        return np.ones(len(cloud), bool)
    f = np.asarray(flags)
    if len(f) != len(cloud):
        raise ValueError(f"reflectance_flags has {len(f)} rows for a cloud of {len(cloud)} points")
    return ~np.any(f.reshape(len(f), -1) != 0, axis=1)


@dataclass(frozen=True)
class LeafSpectrum:
    mean: np.ndarray  # (bands,) mean spectrum
    points: np.ndarray  # indices into the cloud of the points it is the mean of
    clean_points: (
        int  # how many of the leaf's points carry no correction flag (0: fell back to all)
    )


def leaf_spectrum(
    cloud: SpectralCloud, leaf: np.ndarray, clean: np.ndarray | None = None
) -> LeafSpectrum:
    """The spectrum of the leaf whose points are ``leaf`` (boolean mask over the cloud): the mean
    over its unflagged points (see the module docstring); ``clean`` is :func:`clean_points`,
    computed once per cloud by the caller when it has many leaves."""
    leaf = np.asarray(leaf, bool)
    ok = clean_points(cloud) if clean is None else np.asarray(clean, bool)
    use = leaf & ok
    n_clean = int(use.sum())
    if n_clean == 0:
        use = leaf
    idx = np.flatnonzero(use)
    spectra = np.asarray(cloud.spectra)
    mean = spectra[idx].mean(0).astype(float) if len(idx) else np.full(spectra.shape[1], np.nan)
    return LeafSpectrum(mean, idx, n_clean)
