"""Flat-white reflectance of a fused pushbroom cloud: each point's signal over the white panel's,
sampled where the point's spectrum was.

The conventional reflectance the snapshot paper sets out from (001_..., Introduction: "the
percentage of digital number (DN) values acquired from raw images of the plant and the reference
with the baseline correction", the reference flat), as OpenHSI, Specim and Resonon compute it:

    R(v, b) = (DN(v, b) - dark(v, b)) / ((white(v, b) - dark_w(v, b)) / t_w * t) * rho_panel

per recorded pixel ``v`` and band ``b``, with ``t`` and ``t_w`` the integration times of the scan
and of the white reference. Fusion gives each point ``(DN - dark) / gain`` sampled at its
``(u, v)`` through the spectrograph's smile and keystone correction (:mod:`processing.spectral`);
so the panel's flat-fielded signal per ms, ``rate / gain``
(:func:`calibration.white.panel_signal_per_ms`), is sampled at the same ``v`` through the same
correction, and the ratio is the reflectance at the point's ideal band centres.

What it does not correct: the light field. The panel lies flat on the platform; a leaf higher,
tilted or nearer a lamp is lit differently, so ``R`` is off by the ratio of the leaf's irradiance to
the panel's (tens of % on a plant; 001_... measured RMSE 0.17 before its correction: that is what the
light-field correction models, with a reference model of its own camera). Points that have it only carry ``flat_white`` = 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .cloud import SpectralCloud

__all__ = ["FlatWhiteError", "flat_white_reflectance", "panel_spectra"]

MIN_PANEL_DN_PER_MS = 0.05  # below this panel signal a band's ratio is noise (the silicon's ends)


class FlatWhiteError(ValueError):
    """The cloud and the white reference do not fit together; the message names what."""


def panel_spectra(
    panel_per_ms: np.ndarray,
    v: np.ndarray,
    spectral=None,
    bad_mask: np.ndarray | None = None,
) -> np.ndarray:
    """The panel's flat-fielded signal per ms (N, bands) at fractional pixels ``v``, through the
    same smile / keystone / bad-pixel correction as fusion (``spectral``: a
    :class:`calibration.spectral.SpectralCalibration` or None), linear in ``v`` without one."""
    panel = np.asarray(panel_per_ms, np.float32)
    pixels, bands = panel.shape
    v = np.asarray(v, float)
    u = np.zeros(len(v))

    def sample(_u: np.ndarray, vv: np.ndarray) -> np.ndarray:
        vv = np.clip(np.asarray(vv, float), 0, pixels - 1)
        v0 = np.minimum(np.floor(vv).astype(np.int64), max(pixels - 2, 0))
        v1 = np.minimum(v0 + 1, pixels - 1)
        f = (vv - v0).astype(np.float32)[:, None]
        return panel[v0] * (1 - f) + panel[v1] * f

    if spectral is None and (bad_mask is None or not np.any(bad_mask)):
        return sample(u, v)
    from .spectral import sample_corrected

    def zero(vv: np.ndarray, bb: np.ndarray) -> np.ndarray:
        return np.zeros(np.broadcast(vv, bb).shape)

    bad = None if bad_mask is None else np.asarray(bad_mask, bool)
    if spectral is None:
        return sample_corrected(sample, u, v, pixels, bands, zero, zero, bad)
    sbad = spectral.bad_mask() if bad is None else spectral.bad_mask() | bad
    return sample_corrected(sample, u, v, pixels, bands, spectral.smile, spectral.keystone, sbad)


def flat_white_reflectance(
    cloud: SpectralCloud,
    panel_per_ms: np.ndarray,
    integration_ms: float,
    panel_reflectance: float,
    spectral=None,
    bad_mask: np.ndarray | None = None,
    min_panel_dn_per_ms: float = MIN_PANEL_DN_PER_MS,
) -> SpectralCloud:
    """The cloud in flat-white reflectance (``quantity == "reflectance"``, attribute
    ``flat_white`` = 1 on every point); bands whose panel signal is below
    ``min_panel_dn_per_ms`` are NaN. The cloud must be dark-frame subtracted (fusion with the
    capture's dark lines) and carry its points' across-track pixel (``attributes["v"]``)."""
    if cloud.quantity != "dn":
        raise FlatWhiteError(f"cloud quantity is {cloud.quantity!r}; flat-white needs fused DN")
    if not cloud.dark_frame_subtracted:
        raise FlatWhiteError(
            "the cloud's spectra keep the sensor's dark level (a capture without dark lines): "
            "the flat-white reflectance needs the capture's own dark frame subtracted"
        )
    if "v" not in cloud.attributes:
        raise FlatWhiteError("the cloud has no per-point pixel attribute 'v' (a fused cloud has)")
    if not integration_ms > 0:
        raise FlatWhiteError(f"integration_ms must be > 0, got {integration_ms}")
    if not 0 < panel_reflectance <= 1:
        raise FlatWhiteError(f"panel_reflectance must be in (0, 1], got {panel_reflectance}")
    panel = np.asarray(panel_per_ms, float)
    bands = cloud.spectra.shape[1]
    if panel.ndim != 2 or panel.shape[1] != bands:
        raise FlatWhiteError(f"the white reference is {panel.shape}, the cloud has {bands} bands")
    ref = panel_spectra(panel, cloud.attributes["v"], spectral, bad_mask) * float(integration_ms)
    weak = ref < min_panel_dn_per_ms * float(integration_ms)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.asarray(cloud.spectra, float) / np.where(weak, 1.0, ref) * float(panel_reflectance)
    r = np.where(weak, np.nan, r).astype(np.float32)
    return dataclasses.replace(
        cloud,
        spectra=r,
        quantity="reflectance",
        attributes={**cloud.attributes, "flat_white": np.ones(len(cloud), np.uint8)},
        meta={
            **cloud.meta,
            "reflectance": "flat-white (no light-field correction)",
            "flat_white_weak_bands": int(np.all(weak, axis=0).sum()) if len(weak) else 0,
        },
    )
