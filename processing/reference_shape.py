"""A reference rate whose spectral shape does not depend on the geometry (issue 23 item 9; 001_...,
"ANN modeling").

The reference model predicts, per point, what the reference panel (PTFE) would give in every band
with the point's light-field features. Physically that is ``E(band) rho_ref(band) S(band) G(x)``:
the lamps' spectrum, the panel's reflectance and the camera's response times one geometric factor
(distances, incidence, view) when the lamps share one spectrum and the panel scatters alike in
every band. The ANN fits each band with its own small errors, so the ratio of two predicted bands
varies from point to point where the true ratio does not, and a band-ratio index of the corrected
reflectance (the red-edge chlorophyll index R(750-800) / R(695-740) - 1) inherits that scatter,
where the flat-white reference (one panel image) has none.

:class:`SeparableReference` keeps the model's geometry and takes the spectral shape from the
measured reference samples: each point's predicted rates are replaced by their least-squares
projection on the samples' median spectral shape ``s`` (``g = (r . s) / (s . s)``, rate ``g s``).
It is only right where the reference *is* separable: :func:`separability` gives the samples'
median relative residual after that projection (about their noise when it is; a snapshot camera
whose mosaic bands respond differently across the image is not).
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import numpy as np

from .correction_core import ReferencePredictor

__all__ = ["reference_shape", "separability", "SeparableReference"]


def _usable(db: np.ndarray) -> np.ndarray:
    m = db.mean(1)
    return np.isfinite(m) & (m > 0) & np.isfinite(db).all(1)


def reference_shape(database_rate: np.ndarray) -> np.ndarray:
    """The median spectral shape (B,) of reference samples (M, B; rates per band), each sample
    scaled to mean 1 first; samples with a non-positive or non-finite mean are left out."""
    db = np.asarray(database_rate, float)
    if db.ndim != 2 or db.shape[0] < 1 or db.shape[1] < 1:
        raise ValueError(f"database_rate must be (samples, bands), got {db.shape}")
    ok = _usable(db)
    if ok.sum() < 10:
        raise ValueError(
            f"database_rate has {int(ok.sum())} usable samples (positive, finite); need >= 10"
        )
    s = np.median(db[ok] / db[ok].mean(1, keepdims=True), axis=0)
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(
            "the reference samples' median spectral shape is not positive in every band"
        )
    return s


def separability(database_rate: np.ndarray) -> float:
    """Median relative residual of the reference samples after their projection on one spectral
    shape (:func:`reference_shape`)."""
    db = np.asarray(database_rate, float)
    s = reference_shape(db)
    ok = _usable(db)
    g = db[ok] @ s / (s @ s)
    return float(np.median(np.abs(db[ok] - g[:, None] * s) / (g[:, None] * s)))


class SeparableReference:
    """A predictor (``names``, ``method``, ``predict``, and ``predict_into`` / ``block_threads``
    for :func:`processing.correction_image.correct_image`) whose rates are ``g(x) shape``: the
    ``inner`` predictor's rates projected on ``shape`` (B,)."""

    def __init__(self, inner: ReferencePredictor, shape: np.ndarray) -> None:
        s = np.asarray(shape, np.float64).reshape(-1)
        if not (np.isfinite(s).all() and (s > 0).all()):
            raise ValueError("shape must be finite and positive in every band")
        self.inner = inner
        self.names = list(inner.names)
        self.method = inner.method
        self.shape = s.astype(np.float32)
        self._unit = (s / (s @ s)).astype(np.float32)

    def _project(self, r: np.ndarray) -> None:
        if r.ndim != 2 or r.shape[1] != len(self.shape):
            raise ValueError(
                f"the model predicts {r.shape} rates, the spectral shape has {len(self.shape)} bands"
            )
        g = r @ self._unit
        np.multiply(g[:, None], self.shape[None, :], out=r)

    def predict(self, features: np.ndarray) -> np.ndarray:
        r = np.array(self.inner.predict(features), np.float32)
        self._project(r)
        return r

    def predict_into(self, features: np.ndarray, out: np.ndarray) -> None:
        into = getattr(self.inner, "predict_into", None)
        if into is not None:
            into(features, out)
        else:
            out[...] = self.inner.predict(features)
        self._project(out)

    def block_threads(self) -> AbstractContextManager[None]:
        threads = getattr(self.inner, "block_threads", None)
        return threads() if threads is not None else nullcontext()
