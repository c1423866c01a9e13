"""The white reference of a pushbroom camera: a flat PTFE panel seen by every pixel of the line,
its dark frame, and what follows from them.

OpenHSI, Specim and Resonon record a white (and a dark) reference per session and compute
reflectance as ``(DN - dark) / (white - dark) x rho_panel``. Here the station's light field is
modelled by the reference model (001_..., the light-field correction), which already holds the
smooth variation across the line (lamp geometry, vignetting); what the white reference adds is
what no smooth model can: the pixels' relative response (PRNU, ~1 %) and the dead pixels. So:

* ``rate(v, b) = (white - dark) / t_ms``: the panel's signal per ms (kept: with the panel's
  reflectance it gives the classic flat-field reflectance of a surface at the panel's height);
* ``gain(v, b) = rate(v, b) / smooth_v(rate)(v, b)``: the relative response, where ``smooth_v`` is
  a robust polynomial along the line (:func:`smooth_along_line`: the lamps' and the lens's profile,
  and the smile's slow drift of the panel spectrum, are smooth; a pixel's response is not);
* dead pixels: ``gain < dead_fraction``; their gain is set to 1 and they are listed, so fusion
  replaces them by their neighbours (:mod:`processing.spectral`).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .model import CalibrationError
from .provenance import age_days

FORMAT = "plantfuse-white-reference/1"


@dataclass
class WhiteReference:
    station_id: str
    rate: np.ndarray  # (pixels, bands) DN per ms above dark, the panel
    gain: np.ndarray  # (pixels, bands) relative response, 1 on average; dead pixels 1
    dead: np.ndarray  # (k, 2) (pixel, band)
    integration_ms: float
    panel_reflectance: float
    provenance: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    head: str | None = None  # the head of a several-head station whose line camera this is

    @property
    def pixels(self) -> int:
        return int(self.gain.shape[0])

    @property
    def bands(self) -> int:
        return int(self.gain.shape[1])

    @property
    def created_utc(self) -> str:
        return str(self.provenance.get("created_utc", ""))

    def age_days(self) -> float:
        return age_days(self.created_utc)

    def dead_mask(self) -> np.ndarray:
        m = np.zeros(self.gain.shape, bool)
        if len(self.dead):
            m[self.dead[:, 0], self.dead[:, 1]] = True
        return m

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": FORMAT,
            "kind": "white",
            "station_id": self.station_id,
            "integration_ms": self.integration_ms,
            "panel_reflectance": self.panel_reflectance,
            "provenance": self.provenance,
            "metrics": self.metrics,
            "created_utc": self.created_utc,
            "head": self.head,
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            rate=self.rate.astype(np.float32),
            gain=self.gain.astype(np.float32),
            dead=self.dead.astype(np.int32).reshape(-1, 2),
            meta=np.array(json.dumps(meta)),
        )
        path.write_bytes(buf.getvalue())
        return path


def load_white_reference(
    path: str | Path,
    station_id: str | None = None,
    pixels: int | None = None,
    bands: int | None = None,
    head: str | None = None,
) -> WhiteReference:
    """The white reference saved at ``path``; with ``station_id``, ``pixels``, ``bands`` or
    ``head`` given, one made for another station, frame or head is an error."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            rate, gain, dead = (
                z["rate"].astype(float),
                z["gain"].astype(float),
                z["dead"].astype(int),
            )
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read white reference: {e}") from None
    except (KeyError, ValueError, json.JSONDecodeError) as e:
        raise CalibrationError(
            f"{path}: not a white reference (rate, gain, dead, meta expected): {e}"
        ) from None
    if meta.get("format") != FORMAT:
        raise CalibrationError(f"{path}: not a white reference (format {FORMAT!r} expected)")
    if rate.shape != gain.shape or rate.ndim != 2:
        raise CalibrationError(
            f"{path}: rate {rate.shape} and gain {gain.shape} must be one (pixels, bands) shape"
        )
    if not np.all(np.isfinite(gain) & (gain > 0)):
        raise CalibrationError(f"{path}: gain must be finite and positive")
    ref = WhiteReference(
        str(meta.get("station_id", "")),
        rate,
        gain,
        dead.reshape(-1, 2),
        float(meta.get("integration_ms", 0.0)),
        float(meta.get("panel_reflectance", 0.0)),
        dict(meta.get("provenance", {})),
        dict(meta.get("metrics", {})),
        meta.get("head"),
    )
    if head is not None and ref.head is not None and ref.head != head:
        raise CalibrationError(f"{path}: white reference is for head {ref.head!r}, not {head!r}")
    if station_id is not None and ref.station_id != station_id:
        raise CalibrationError(
            f"{path}: white reference is for station {ref.station_id!r}, not {station_id!r}"
        )
    if (pixels is not None and ref.pixels != pixels) or (bands is not None and ref.bands != bands):
        raise CalibrationError(
            f"{path}: made for a {ref.pixels} x {ref.bands} frame, the camera gives "
            f"{pixels} x {bands}"
        )
    return ref


def smooth_along_line(
    signal: np.ndarray, degree: int = 8, clip_sigma: float = 4.0, rounds: int = 3
) -> np.ndarray:
    """Per band, a polynomial of ``degree`` (at most ``pixels // 24``) in the across-track coordinate fitted to ``signal``
    (pixels, bands), refitted ``rounds`` times without the pixels farther than ``clip_sigma`` robust
    sigmas from it (dead and hot pixels do not pull it; a running median would return one
    pixel's own value and bend at the line's ends)."""
    pixels, bands = signal.shape
    x = np.linspace(-1.0, 1.0, pixels)
    # at most one term per 24 pixels: each term absorbs 1/pixels of the pixels' own variance
    basis = np.polynomial.chebyshev.chebvander(x, max(1, min(degree, pixels // 24, pixels - 1)))
    out = np.empty_like(signal, dtype=float)
    for b in range(bands):
        y = signal[:, b]
        use = np.isfinite(y)
        fit = np.zeros(pixels)
        for _ in range(rounds):
            coef, *_ = np.linalg.lstsq(basis[use], y[use], rcond=None)
            fit = basis @ coef
            r = y - fit
            sigma = 1.4826 * np.median(np.abs(r[use])) + 1e-9
            use = np.isfinite(y) & (np.abs(r) < clip_sigma * sigma)
        out[:, b] = fit
    return out


def measure_white(
    white: np.ndarray,
    dark: np.ndarray,
    integration_ms: float,
    degree: int = 8,
    dead_fraction: float = 0.3,
    min_signal_dn: float = 20.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(rate, gain, dead (k, 2), metrics) from averaged white and dark frames (pixels, bands).

    Bands whose panel signal is below ``min_signal_dn`` (the silicon's blue and NIR ends under a
    halogen) are too noisy for a per-pixel gain: they keep gain 1 and are counted."""
    white = np.asarray(white, float)
    dark = np.asarray(dark, float)
    if white.shape != dark.shape or white.ndim != 2:
        raise CalibrationError(
            f"white {white.shape} and dark {dark.shape} frames must be one (pixels, bands) shape"
        )
    if integration_ms <= 0:
        raise CalibrationError(f"integration_ms must be > 0, got {integration_ms}")
    signal = white - dark
    rate = signal / integration_ms
    smooth = smooth_along_line(signal, degree)
    weak = np.median(smooth, axis=0) < min_signal_dn  # (bands,)
    with np.errstate(invalid="ignore", divide="ignore"):
        gain = np.where(smooth > 0, signal / np.where(smooth > 0, smooth, 1.0), 1.0)
    dead = (gain < dead_fraction) & ~weak[None, :]
    gain = np.where(dead | weak[None, :] | ~np.isfinite(gain) | (gain <= 0), 1.0, gain)
    live = ~dead & ~weak[None, :]
    metrics = {
        "prnu_rms": float(np.std(gain[live])) if live.any() else 0.0,
        "dead_pixels": int(dead.sum()),
        "weak_bands": int(weak.sum()),
        "panel_peak_dn": float(white.max()),
        "smooth_degree": int(degree),
    }
    return rate, gain, np.argwhere(dead), metrics


def panel_signal_per_ms(ref: WhiteReference) -> np.ndarray:
    """The panel's flat-fielded signal per ms (pixels, bands): ``rate / gain``, what a fused
    sample of the panel (dark-subtracted, divided by ``gain``: :mod:`processing.radiometry`)
    reads per ms of integration. Dead pixels (gain 1) keep their rate; fusion replaces them."""
    return np.asarray(ref.rate, float) / np.asarray(ref.gain, float)
