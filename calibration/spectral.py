"""Spectrograph calibration of a pushbroom camera: smile, keystone and the bad-pixel map, measured
from calibration frames.

Smile (the band centre moving along the slit) and keystone (the across-track position moving
with the band) are what OpenHSI's and the Specim/Resonon acquisition software calibrate from a
spectral-line lamp (Hg/Ar) and a spatial target; here:

* **smile** from frames of a diffuser lit by a line lamp whose emission wavelengths are known:
  at every across-track pixel, the sub-pixel band position of each line (iterated centroid
  over +-3 bands above the local background) minus the line's position in the nominal band
  wavelengths; a polynomial in the across-track coordinate (degree 2) whose coefficients are
  linear in the band is fitted to all of them;
* **keystone** from frames of a broadband lamp behind a comb of narrow slots across the line:
  for every slot and group of bands, the sub-pixel across-track centroid minus the slot's
  position in the centre band; a polynomial zero at the centre band is fitted;
* **bad pixels** from dark frames (hot: dark level more than ``hot_sigma`` robust sigmas above
  the frame's) and lit frames (dead: less than ``dead_fraction`` of the median response of its
  band).

Displacements are stored the way the correction uses them (:mod:`processing.spectral`): the
recorded (pixel, band) that holds the ideal (pixel, band) ``(v, b)`` is
``(v + keystone(v, b), b + smile(v, b))``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from drivers.reference_materials import HG_AR_LINES_NM

from .model import CalibrationError

FORMAT = "plantfuse-spectral-calibration/1"


def _norm(x: np.ndarray, n: int) -> np.ndarray:
    return (np.asarray(x, float) - (n - 1) / 2) / max((n - 1) / 2, 1)


def _smile_terms(v: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones_like(v), v, v**2, b, b * v, b * v**2])


def _keystone_terms(v: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.column_stack([b, b * v, b * v**2, b**2, b**2 * v])


@dataclass
class SpectralCalibration:
    """Smile and keystone polynomials and the bad-pixel map of one line camera."""

    station_id: str
    pixels: int
    bands: int
    smile_coef: np.ndarray  # (6,) see _smile_terms (normalised pixel v, band b in -1..1)
    keystone_coef: np.ndarray  # (5,) see _keystone_terms
    bad_pixels: np.ndarray  # (k, 2) (pixel, band)
    created_utc: str = field(
        default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds")
    )
    source: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(
        default_factory=dict
    )  # calibration.provenance.make_provenance

    def smile(self, v: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Band displacement at pixel ``v``, band ``b`` (broadcast arrays, in pixels / bands)."""
        v, b = np.broadcast_arrays(np.asarray(v, float), np.asarray(b, float))
        t = _smile_terms(_norm(v.ravel(), self.pixels), _norm(b.ravel(), self.bands))
        return (t @ self.smile_coef).reshape(v.shape)

    def keystone(self, v: np.ndarray, b: np.ndarray) -> np.ndarray:
        v, b = np.broadcast_arrays(np.asarray(v, float), np.asarray(b, float))
        t = _keystone_terms(_norm(v.ravel(), self.pixels), _norm(b.ravel(), self.bands))
        return (t @ self.keystone_coef).reshape(v.shape)

    def bad_mask(self) -> np.ndarray:
        m = np.zeros((self.pixels, self.bands), bool)
        if len(self.bad_pixels):
            m[self.bad_pixels[:, 0], self.bad_pixels[:, 1]] = True
        return m

    # ---------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "kind": "spectral",
            "station_id": self.station_id,
            "pixels": self.pixels,
            "bands": self.bands,
            "smile_coef": self.smile_coef.tolist(),
            "keystone_coef": self.keystone_coef.tolist(),
            "bad_pixels": self.bad_pixels.tolist(),
            "created_utc": self.created_utc,
            "source": self.source,
            "metrics": self.metrics,
            "provenance": self.provenance,
        }

    @classmethod
    def from_dict(cls, d: Any, source: str = "<spectral calibration>") -> SpectralCalibration:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise CalibrationError(
                f"{source}: not a spectral calibration (format {FORMAT!r} expected)"
            )
        try:
            smile = np.asarray(d["smile_coef"], float)
            key = np.asarray(d["keystone_coef"], float)
            bad = np.asarray(d["bad_pixels"], int).reshape(-1, 2)
            pixels, bands = int(d["pixels"]), int(d["bands"])
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{source}: bad or missing field: {e}") from None
        if smile.shape != (6,) or key.shape != (5,):
            raise CalibrationError(f"{source}: smile_coef needs 6 and keystone_coef 5 numbers")
        if len(bad) and (
            (bad < 0).any() or (bad[:, 0] >= pixels).any() or (bad[:, 1] >= bands).any()
        ):
            raise CalibrationError(f"{source}: bad_pixels outside the {pixels} x {bands} frame")
        return cls(
            str(d.get("station_id", "")),
            pixels,
            bands,
            smile,
            key,
            bad,
            str(d.get("created_utc", "")),
            str(d.get("source", "")),
            dict(d.get("metrics", {})),
            dict(d.get("provenance", {})),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    def age_days(self, now: datetime | None = None) -> float:
        from .provenance import age_days

        return age_days(self.created_utc, now)


def load_spectral_calibration(
    path: str | Path,
    station_id: str | None = None,
    pixels: int | None = None,
    bands: int | None = None,
) -> SpectralCalibration:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read spectral calibration: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: not valid JSON: {e}") from None
    cal = SpectralCalibration.from_dict(data, str(path))
    if station_id is not None and cal.station_id != station_id:
        raise CalibrationError(
            f"{path}: spectral calibration is for station {cal.station_id!r}, not {station_id!r}"
        )
    if (pixels is not None and cal.pixels != pixels) or (bands is not None and cal.bands != bands):
        raise CalibrationError(
            f"{path}: made for a {cal.pixels} x {cal.bands} frame, the camera gives "
            f"{pixels} x {bands}"
        )
    return cal


# ------------------------------------------------------------------------------ measurement
def _centroids(
    profile: np.ndarray, start: np.ndarray, half: int = 3, iterations: int = 5
) -> np.ndarray:
    """Iterated centroids along the last axis of ``profile`` (..., n) above the window's
    baseline, starting at ``start`` (...,); the window of ``2 half + 1`` samples is centred on
    the current estimate with fractional end weights (no bias toward the sample grid). NaN where
    the window leaves the array or holds no signal."""
    n = profile.shape[-1]
    flat = profile.reshape(-1, n)
    c = np.asarray(start, float).reshape(-1).copy()
    valid = np.isfinite(c)
    c[~valid] = 0.0
    offs = np.arange(-half - 1, half + 2)
    rows = np.arange(len(flat))[:, None]
    for _ in range(iterations):
        idx = np.rint(c).astype(int)[:, None] + offs[None, :]
        valid &= (idx[:, 0] >= 0) & (idx[:, -1] < n)
        idx = np.clip(idx, 0, n - 1)
        win = flat[rows, idx]
        base = np.minimum(win[:, 0], win[:, -1])
        x = idx - c[:, None]
        wt = np.clip(half + 0.5 - np.abs(x), 0, 1)
        sig = np.clip(win - base[:, None], 0, None) * wt
        tot = sig.sum(1)
        valid &= tot > 0
        c = np.where(valid, c + (sig * x).sum(1) / np.maximum(tot, 1e-12), c)
    return np.where(valid, c, np.nan).reshape(np.shape(start))


def measure_smile(
    line_frame: np.ndarray,
    dark: np.ndarray,
    wavelengths_nm: np.ndarray,
    lines_nm=HG_AR_LINES_NM,
    min_snr: float = 20.0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Smile coefficients from an averaged line-lamp frame (pixels, bands) and its dark frame."""
    img = np.asarray(line_frame, float) - np.asarray(dark, float)
    pixels, bands = img.shape
    wl = np.asarray(wavelengths_nm, float)
    band_of = np.interp(lines_nm, wl, np.arange(bands), left=np.nan, right=np.nan)
    vs, bs, ds, groups = [], [], [], []
    noise = np.median(np.abs(np.diff(img, axis=1))) * 1.4826 + 1e-9
    used: list[float] = []
    for line_nm, b_nom in zip(lines_nm, band_of):
        if not np.isfinite(b_nom) or b_nom < 5 or b_nom > bands - 6:
            continue
        pos = _centroids(img, np.full(pixels, b_nom))
        peak = img[
            np.arange(pixels),
            np.clip(np.rint(np.nan_to_num(pos, nan=b_nom)).astype(int), 0, bands - 1),
        ]
        ok = np.isfinite(pos) & (peak > min_snr * noise) & (np.abs(pos - b_nom) < 4)
        if ok.sum() < pixels // 4:
            continue
        used.append(float(line_nm))
        v = np.arange(pixels)[ok]
        groups.append(np.full(ok.sum(), len(used) - 1))
        vs.append(v)
        bs.append(np.full(ok.sum(), b_nom))
        ds.append(pos[ok] - b_nom)
    if len(used) < 2:
        raise CalibrationError(
            f"found {len(used)} of the line lamp's emission lines in the frame; need at least 2 "
            "(is the lamp on and in view?)"
        )
    v, b, d = np.concatenate(vs), np.concatenate(bs), np.concatenate(ds)
    t = _smile_terms(_norm(v, pixels), _norm(b, bands))
    coef, keep = _robust_lstsq(t, d)
    res = d - t @ coef
    cov = coefficient_covariance(t, d, coef, keep, np.concatenate(groups))
    return coef, {
        "lines_nm": used,
        "samples": int(keep.sum()),
        "rms_bands": float(np.sqrt(np.mean(res[keep] ** 2))),
        **effect(coef, cov, _smile_terms, pixels, bands, "bands"),
    }


def measure_keystone(
    comb_frame: np.ndarray, dark: np.ndarray, group_bands: int = 8, min_snr: float = 20.0
) -> tuple[np.ndarray, dict[str, Any]]:
    """Keystone coefficients from an averaged frame of a broadband lamp behind a comb of narrow
    slots (pixels, bands) and its dark frame."""
    img = np.asarray(comb_frame, float) - np.asarray(dark, float)
    pixels, bands = img.shape
    groups = max(3, bands // group_bands)
    edges = np.linspace(0, bands, groups + 1).astype(int)
    centre = bands // 2
    prof_c = img[:, max(0, centre - group_bands // 2) : centre + group_bands // 2 + 1].mean(1)
    noise = np.median(np.abs(np.diff(prof_c))) * 1.4826 + 1e-9
    # slot peaks in the centre band group
    from scipy.signal import find_peaks

    # a slot is bright against the comb's dark bars: at least a quarter of the way up (pixel gain
    # non-uniformity makes ripples on the bars that a noise-based threshold alone lets through)
    floor = prof_c.min()
    peaks, _ = find_peaks(
        prof_c,
        height=max(floor + min_snr * noise, floor + 0.25 * (prof_c.max() - floor)),
        distance=8,
    )
    peaks = peaks[(peaks > 5) & (peaks < pixels - 6)]
    if len(peaks) < 3:
        raise CalibrationError(
            f"found {len(peaks)} comb slots across the line; need at least 3 (is the comb target "
            "lit and in view?)"
        )
    ref = _centroids(prof_c[None, :].repeat(len(peaks), 0), peaks.astype(float))
    vs, bs, ds, slot = [], [], [], []
    for g in range(groups):
        lo, hi = edges[g], edges[g + 1]
        prof = img[:, lo:hi].mean(1)
        pos = _centroids(prof[None, :].repeat(len(peaks), 0), ref)
        ok = np.isfinite(pos) & np.isfinite(ref) & (np.abs(pos - ref) < 3)
        vs.append(ref[ok])
        slot.append(np.flatnonzero(ok))
        bs.append(np.full(ok.sum(), (lo + hi - 1) / 2))
        ds.append(pos[ok] - ref[ok])
    v, b, d = np.concatenate(vs), np.concatenate(bs), np.concatenate(ds)
    t = _keystone_terms(_norm(v, pixels), _norm(b, bands))
    coef, keep = _robust_lstsq(t, d)
    res = d - t @ coef
    cov = coefficient_covariance(t, d, coef, keep, np.concatenate(slot))
    return coef, {
        "slots": int(len(peaks)),
        "samples": int(keep.sum()),
        "rms_px": float(np.sqrt(np.mean(res[keep] ** 2))),
        **effect(coef, cov, _keystone_terms, pixels, bands, "px"),
    }


def fill_bad_pixels(frame: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """``frame`` (pixels, bands) with each bad pixel (``bad``: (k, 2) (pixel, band) or a boolean
    mask) replaced by the mean of its good neighbours across the line in the same band, so a dead
    or hot pixel does not pull a line's or a slot's centroid."""
    out = np.array(frame, float)
    mask = np.zeros(out.shape, bool)
    if isinstance(bad, np.ndarray) and bad.dtype == bool:
        mask = bad.copy()
    elif len(bad):
        b = np.asarray(bad, int).reshape(-1, 2)
        mask[b[:, 0], b[:, 1]] = True
    if not mask.any():
        return out
    pixels = out.shape[0]
    vals = np.where(mask, np.nan, out)
    left = np.vstack([vals[:1], vals[:-1]])
    right = np.vstack([vals[1:], vals[-1:]])
    with np.errstate(invalid="ignore"):
        fill = np.nanmean(np.stack([left, right]), 0) if pixels > 1 else vals
    out[mask] = np.nan_to_num(
        fill[mask], nan=float(np.nanmedian(vals)) if np.isfinite(vals).any() else 0.0
    )
    return out


def bad_pixel_map(
    dark: np.ndarray, lit: np.ndarray, hot_sigma: float = 8.0, dead_fraction: float = 0.3
) -> np.ndarray:
    """(k, 2) (pixel, band) of hot pixels (dark frame far above its band's dark level) and dead
    ones (a lit, flat frame's response far below its band's median)."""
    dark = np.asarray(dark, float)
    med = np.median(dark, axis=0)
    mad = np.median(np.abs(dark - med), axis=0) * 1.4826 + 0.5
    hot = dark - med > hot_sigma * mad
    signal = np.asarray(lit, float) - dark
    dead = signal < dead_fraction * np.median(signal, axis=0)
    return np.argwhere(hot | dead)


def coefficient_covariance(
    a: np.ndarray, y: np.ndarray, coef: np.ndarray, keep: np.ndarray, groups: np.ndarray
) -> np.ndarray:
    """Covariance of least-squares coefficients ``coef`` of ``y ~ a coef`` (samples ``keep``).

    The samples of one emission line (or one comb slot) share its centroid's bias -- a line
    narrower than a band is centred on the band grid, a blended neighbour pulls it -- so they are
    not independent, and the textbook ``inv(A^T A) s^2`` would shrink with the pixel count while
    the error does not. The covariance is the larger (in trace) of that and the delete-one-group
    jackknife over the lines (slots): ``(G - 1) / G sum (c_g - c_mean)(c_g - c_mean)^T``. Infinite
    where fewer than 3 groups are left or a group's removal leaves the fit undetermined."""
    k = a.shape[1]
    inf = np.full((k, k), np.inf)
    sel = keep & np.isfinite(y)
    if sel.sum() <= k:
        return inf
    r = y[sel] - a[sel] @ coef
    ata = a[sel].T @ a[sel]
    if np.linalg.matrix_rank(ata) < k:
        return inf
    cov = np.linalg.inv(ata) * float(r @ r) / (sel.sum() - k)
    ids = np.unique(groups[sel])
    if len(ids) < 3:
        return inf
    jack = []
    for g in ids:
        part = sel & (groups != g)
        if part.sum() <= k or np.linalg.matrix_rank(a[part]) < k:
            return inf
        jack.append(np.linalg.lstsq(a[part], y[part], rcond=None)[0])
    jk = np.array(jack)
    dev = jk - jk.mean(0)
    cov_j = (len(ids) - 1) / len(ids) * dev.T @ dev
    return cov_j if np.trace(cov_j) > np.trace(cov) else cov


def effect(
    coef: np.ndarray,
    cov: np.ndarray,
    terms,
    pixels: int,
    bands: int,
    unit: str,
    n_sigma: float = 2.0,
) -> dict[str, Any]:
    """The displacement's largest size over the frame (pixel ends and centre, first, middle and
    last band) with its standard uncertainty there, and whether it is significant: larger than
    ``n_sigma`` uncertainties (~95 %). The coefficients' standard deviations come along; an
    uncertainty that cannot be estimated is ``None`` (and the displacement not significant)."""
    v = np.array([0.0, (pixels - 1) / 2, pixels - 1.0])
    b = np.array([0.0, (bands - 1) / 2, bands - 1.0])
    vv, bb = (g.ravel() for g in np.meshgrid(v, b, indexing="ij"))
    t = terms(_norm(vv, pixels), _norm(bb, bands))
    d = t @ coef
    with np.errstate(invalid="ignore"):
        sd = (
            np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", t, cov, t), 0.0))
            if np.isfinite(cov).all()
            else np.full(len(d), np.inf)
        )
    k = int(np.argmax(np.abs(d)))
    coef_sd = (
        np.sqrt(np.maximum(np.diag(cov), 0.0))
        if np.isfinite(cov).all()
        else np.full(len(coef), np.inf)
    )
    sig = bool(np.isfinite(sd[k]) and abs(d[k]) > n_sigma * sd[k])

    def finite(x: float) -> float | None:  # JSON has no infinity: an unknown uncertainty is null
        return float(x) if np.isfinite(x) else None

    return {
        f"effect_{unit}": float(d[k]),
        f"effect_sigma_{unit}": finite(sd[k]),
        "effect_at": {"pixel": float(vv[k]), "band": float(bb[k])},
        "coef_sigma": [finite(x) for x in coef_sd],
        "significant": sig,
    }


def _robust_lstsq(
    a: np.ndarray, y: np.ndarray, iterations: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    keep = np.isfinite(y)
    coef = np.zeros(a.shape[1])
    for _ in range(iterations):
        coef = np.linalg.lstsq(a[keep], y[keep], rcond=None)[0]
        r = y - a @ coef
        mad = np.median(np.abs(r[keep])) * 1.4826 + 1e-6
        new = np.isfinite(y) & (np.abs(r) < 4 * mad)
        if (new == keep).all():
            break
        keep = new
    return coef, keep
