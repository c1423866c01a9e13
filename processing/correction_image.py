"""The whole correction of one image in one pass (001_..., "ANN modeling", Fig. 3B; issue 27
item 4: a 911,120-point image, the paper's data set size, in <= 0.3 s).

:func:`processing.correction.correct_cloud` makes the three steps one after the other over the
whole image: light-field features (:func:`processing.lightfield.light_field_features`, Fig. 1C),
the reference rate (``predictor.predict``, the ANN of "ANN modeling") and the reflectance with its
flags (:func:`processing.correction.reflectance_from_rates`, "reflectance = (DN - dark) / t /
reference x rho"). Each step reads and writes arrays of 10^6 x 25 values, so the image passes
through memory a dozen times. :func:`correct_image` does the same arithmetic block by block
(``chunk`` points: features, rates and flags of a block stay in the CPU cache) on ``workers``
threads (numpy's loops and torch's ``addmm`` release the GIL), writing only the two outputs.

The numbers are the three steps' own: the same float64 feature code
(:func:`processing.lightfield._features_block`), the predictor's block form (``predict_into``
where it has one, else ``predict`` on the block) and the same reflectance and flag code
(:func:`processing.correction.reflectance_block`); tests/test_correction_image.py holds them
equal to the three-step path to float32 rounding.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .correction_core import (
    FLAG_SATURATED,
    CorrectionBounds,
    ReferencePredictor,
    reference_floor,
    reflectance_block,
)
from .lightfield import feature_names

__all__ = ["ImageCorrection", "correct_image", "default_workers", "features_block"]


def _angle_deg(cos: np.ndarray) -> np.ndarray:
    """Degrees from cosines, clipped to [-1, 1] (rounding), in place."""
    np.clip(cos, -1.0, 1.0, out=cos)
    np.arccos(cos, out=cos)
    return np.degrees(cos, out=cos)


def features_block(
    p: np.ndarray, n: np.ndarray, vo: np.ndarray, lamps: np.ndarray, out: np.ndarray
) -> None:
    """:func:`processing.lightfield.light_field_features` of one block (Fig. 1C; the same
    definitions, orientation toward the viewer and degenerate azimuth rule as
    :func:`processing.lightfield._features_block`) into ``out`` (n, 3L + 5), on the vectors'
    components as contiguous rows (no (n, 3) einsums, no per-lamp unit tangent arrays):
    the same float64 values to a few ulps."""
    n_l = len(lamps)
    pt = np.ascontiguousarray(p.T)  # (3, n)
    nt = np.array(n.T, float)  # normalised in place below
    v = (vo[:, None] if vo.ndim == 1 else vo.T) - pt
    d_v = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    with np.errstate(invalid="ignore", divide="ignore"):
        v /= d_v
        nt /= np.sqrt(nt[0] * nt[0] + nt[1] * nt[1] + nt[2] * nt[2])
        c_v = nt[0] * v[0] + nt[1] * v[1] + nt[2] * v[2]
        has_n = np.isfinite(c_v)  # False for a zero, NaN or infinite normal
        flip = c_v < 0  # orient toward the viewer
        nt[:, flip] *= -1.0
        np.abs(c_v, out=c_v)
        vt = v - c_v * nt  # the view direction's tangential part
        vt_norm = np.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + vt[2] * vt[2])
        out[:, n_l] = d_v
        out[:, 2 * n_l + 1] = _angle_deg(c_v.copy())
        for k, lamp in enumerate(lamps):
            lu = lamp[:, None] - pt
            d = np.sqrt(lu[0] * lu[0] + lu[1] * lu[1] + lu[2] * lu[2])
            lu /= d
            out[:, k] = d
            c_l = nt[0] * lu[0] + nt[1] * lu[1] + nt[2] * lu[2]
            lu -= c_l * nt  # the lamp direction's tangential part
            out[:, n_l + 1 + k] = _angle_deg(c_l)
            lt_norm = np.sqrt(lu[0] * lu[0] + lu[1] * lu[1] + lu[2] * lu[2])
            cos_az = lu[0] * vt[0] + lu[1] * vt[1] + lu[2] * vt[2]
            cos_az /= lt_norm * vt_norm
            az = _angle_deg(cos_az)
            # undefined when either direction is along the normal: no azimuth, take 0
            az[(lt_norm < 1e-9) | (vt_norm < 1e-9)] = 0.0
            out[:, 2 * n_l + 2 + k] = az
    out[:, 3 * n_l + 2 :] = p
    if not has_n.all():
        out[~has_n] = np.nan


@dataclass(frozen=True)
class ImageCorrection:
    """Reflectance (N, B) float32 (NaN without a usable reference) and flags (N, B) uint8
    (``processing.correction.FLAG_*`` bits: negative, near zero, above bound, no reference,
    saturated)."""

    reflectance: np.ndarray
    flags: np.ndarray


def _check_out(
    name: str, out: np.ndarray | None, shape: tuple[int, int], dtypes: tuple[type, ...]
) -> None:
    """An output array given to :func:`correct_image`: its shape, dtype and C order."""
    if out is None:
        return
    if out.shape != shape or out.dtype not in dtypes or not out.flags.c_contiguous:
        want = " or ".join(np.dtype(t).name for t in dtypes)
        raise ValueError(
            f"{name} must be a C-contiguous {want} array of shape {shape}, "
            f"got {out.dtype} {out.shape}"
        )


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def correct_image(
    points_mm: np.ndarray,
    normals: np.ndarray,
    view_origin_mm: np.ndarray,
    lamps_mm: np.ndarray,
    predictor: ReferencePredictor,
    dn: np.ndarray,
    dark_dn: np.ndarray,
    integration_ms: float,
    reference_reflectance: np.ndarray,
    bounds: CorrectionBounds | None = None,
    reference_max: np.ndarray | None = None,
    max_dn: int | None = None,
    chunk: int = 1 << 14,
    workers: int | None = None,
    features_out: np.ndarray | None = None,
    plant_rate_out: np.ndarray | None = None,
    reference_rate_out: np.ndarray | None = None,
) -> ImageCorrection:
    """Reflectance and flags of ``N`` points (``points_mm`` (N, 3) station frame, unit
    ``normals`` (N, 3), seen from ``view_origin_mm`` (3,) or (N, 3), lit by ``lamps_mm`` (L, 3))
    with plant DN ``dn`` (N, B) at ``integration_ms``: the features -> reference rate ->
    reflectance path of :func:`processing.correction.correct_cloud` (without its edge, shadow
    and normal-fit flags, which need the organised lattice), in blocks of ``chunk`` points on
    ``workers`` threads (default: every core).

    The intermediate arrays of the three-step path, for a caller that keeps them (the station's
    correction stage via :func:`processing.correction.correct_cloud`), are written block by block
    into the arrays given: ``features_out`` (N, 3L + 5), every feature in
    :func:`processing.lightfield.feature_names` order, float64 or float32 (cast per block);
    ``plant_rate_out`` (N, B) float32, ``(DN - dark) / t``; ``reference_rate_out`` (N, B)
    float32, the predictor's rate. Each costs one extra write of its array, not a pass."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    n = np.asarray(normals, float).reshape(-1, 3)
    if n.shape != p.shape:
        raise ValueError(f"normals shape {n.shape} does not match points {p.shape}")
    lamps = np.atleast_2d(np.asarray(lamps_mm, float))
    if lamps.ndim != 2 or lamps.shape[1] != 3 or len(lamps) == 0:
        raise ValueError(f"lamps_mm must be (L, 3) with L >= 1, got {np.shape(lamps_mm)}")
    vo = np.asarray(view_origin_mm, float)
    if vo.shape not in ((3,), p.shape):
        raise ValueError(f"view_origin_mm must be (3,) or {p.shape}, got {vo.shape}")
    d = np.asarray(dn)
    if d.ndim != 2 or len(d) != len(p):
        raise ValueError(f"dn must be (N={len(p)}, B), got {d.shape}")
    n_b = d.shape[1]
    rho = np.asarray(reference_reflectance, np.float32)
    if rho.shape != (n_b,):
        raise ValueError(f"reference reflectance must have {n_b} bands, got {rho.shape}")
    dark = np.asarray(dark_dn, np.float32)
    if dark.shape not in ((), (n_b,)):
        raise ValueError(f"dark_dn must be a number or {n_b} values, got {dark.shape}")
    if not integration_ms > 0:
        raise ValueError(f"integration_ms must be positive, got {integration_ms}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    names = feature_names(len(lamps))
    missing = [c for c in predictor.names if c not in names]
    if missing:
        raise ValueError(
            f"the reference model was trained on features {predictor.names}, "
            f"this station gives {names} (lamp count differs; missing {missing})"
        )
    cols = [names.index(c) for c in predictor.names]
    identity = cols == list(range(len(names)))
    bounds = CorrectionBounds() if bounds is None else bounds
    # per-band rows tiled to a block: same-shape loops are ~4x faster than (B,)-row broadcasts
    rows = min(chunk, len(p))
    floor = np.ascontiguousarray(
        np.broadcast_to(reference_floor(bounds, reference_max, n_b), (rows, n_b))
    )
    rho_t = np.ascontiguousarray(np.broadcast_to(rho, (rows, n_b)))
    dark_t = np.ascontiguousarray(np.broadcast_to(dark, (rows, n_b)))
    t = np.float32(integration_ms)
    _check_out("features_out", features_out, (len(p), len(names)), (np.float64, np.float32))
    _check_out("plant_rate_out", plant_rate_out, (len(p), n_b), (np.float32,))
    _check_out("reference_rate_out", reference_rate_out, (len(p), n_b), (np.float32,))
    refl = np.empty((len(p), n_b), np.float32)
    flags = np.empty((len(p), n_b), np.uint8)
    into = getattr(predictor, "predict_into", None)

    def block(s: int) -> None:
        e = min(s + chunk, len(p))
        k = e - s
        direct = features_out is not None and features_out.dtype == np.float64
        f = features_out[s:e] if direct and features_out is not None else np.empty((k, len(names)))
        features_block(p[s:e], n[s:e], vo if vo.ndim == 1 else vo[s:e], lamps, f)
        if features_out is not None and not direct:
            features_out[s:e] = f  # float32: cast per block
        f_in = f if identity else f[:, cols]
        if into is not None:
            rr = reference_rate_out[s:e] if reference_rate_out is not None else None
            if rr is None:
                rr = np.empty((k, n_b), np.float32)
            into(f_in, rr)
        else:
            rr = np.asarray(predictor.predict(f_in), np.float32)
            if reference_rate_out is not None:
                reference_rate_out[s:e] = rr
        pr = plant_rate_out[s:e] if plant_rate_out is not None else np.empty((k, n_b), np.float32)
        np.subtract(d[s:e], dark_t[:k], out=pr, dtype=np.float32)
        pr /= t
        reflectance_block(pr, rr, rho_t[:k], floor[:k], bounds, refl[s:e], flags[s:e])
        if max_dn is not None:
            flags[s:e][d[s:e] >= max_dn] |= FLAG_SATURATED

    starts = range(0, len(p), chunk)
    w = default_workers() if workers is None else workers
    if w < 1:
        raise ValueError(f"workers must be >= 1, got {w}")
    threads = getattr(predictor, "block_threads", None)
    with threads() if threads is not None else nullcontext():
        if w == 1 or len(starts) == 1:
            for s in starts:
                block(s)
        else:
            with ThreadPoolExecutor(w) as pool:
                for _ in pool.map(block, starts):
                    pass
    return ImageCorrection(refl, flags)
