"""Spectral vegetation indices of one reflectance spectrum (pure functions on arrays).

Each index reads the reflectance at its wavelengths by linear interpolation between the
spectrum's bands; an index whose wavelengths fall outside the sampled range (or farther than
``max_gap_nm`` from the nearest band) is NaN rather than an extrapolated number. The indices are
only meaningful on reflectance (the output of the correction stage): on raw DN they are computed
but the caller must say so (``quantity``).

References
----------
NDVI
    Rouse, J. W., Haas, R. H., Schell, J. A., Deering, D. W. (1974). Monitoring vegetation systems
    in the Great Plains with ERTS. NASA SP-351, 309-317. ``(R800 - R670) / (R800 + R670)``.
PRI
    Gamon, J. A., Penuelas, J., Field, C. B. (1992). A narrow-waveband spectral index that tracks
    diurnal changes in photosynthetic efficiency. Remote Sens. Environ. 41, 35-44.
    ``(R531 - R570) / (R531 + R570)``.
CI red-edge
    Gitelson, A. A., Gritz, Y., Merzlyak, M. N. (2003). Relationships between leaf chlorophyll
    content and spectral reflectance ... J. Plant Physiol. 160, 271-282. ``R800 / R710 - 1``
    (their NIR band 760-800 nm, red-edge band 700-730 nm).
REP
    Guyot, G., Baret, F. (1988). Utilisation de la haute resolution spectrale pour suivre l'etat
    des couverts vegetaux. Proc. 4th Int. Coll. Spectral Signatures, ESA SP-287, 279-286 (linear
    four-point interpolation): ``Rre = (R670 + R780) / 2``, ``REP = 700 + 40 (Rre - R700) / (R740 - R700)`` nm.
WI
    Penuelas, J., Filella, I., Biel, C., Serrano, L., Save, R. (1993). The reflectance at the 950-970 nm
    region as an indicator of plant water status. Int. J. Remote Sens. 14, 1887-1905. ``R900 / R970``
    (the 970 nm water absorption band; needs a camera that reaches it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IndexInfo:
    key: str
    name: str
    unit: str
    formula: str
    reference: str


INDICES: dict[str, IndexInfo] = {
    "ndvi": IndexInfo(
        "ndvi", "NDVI", "1", "(R800 - R670) / (R800 + R670)", "Rouse et al. 1974, NASA SP-351"
    ),
    "pri": IndexInfo(
        "pri",
        "PRI",
        "1",
        "(R531 - R570) / (R531 + R570)",
        "Gamon et al. 1992, Remote Sens. Environ. 41",
    ),
    "ci_red_edge": IndexInfo(
        "ci_red_edge",
        "CI red-edge",
        "1",
        "R800 / R710 - 1",
        "Gitelson et al. 2003, J. Plant Physiol. 160",
    ),
    "rep_nm": IndexInfo(
        "rep_nm",
        "Red-edge position",
        "nm",
        "700 + 40 ((R670 + R780)/2 - R700) / (R740 - R700)",
        "Guyot & Baret 1988, ESA SP-287",
    ),
    "water_index": IndexInfo(
        "water_index",
        "Water index",
        "1",
        "R900 / R970",
        "Penuelas et al. 1993, Int. J. Remote Sens. 14",
    ),
}
# the wavelengths (nm) each index reads
INDEX_WAVELENGTHS_NM: dict[str, tuple[float, ...]] = {
    "ndvi": (670.0, 800.0),
    "pri": (531.0, 570.0),
    "ci_red_edge": (710.0, 800.0),
    "rep_nm": (670.0, 700.0, 740.0, 780.0),
    "water_index": (900.0, 970.0),
}


def reflectance_at(
    wavelengths_nm: np.ndarray, spectrum: np.ndarray, nm: float, max_gap_nm: float = 30.0
) -> float:
    """The spectrum at ``nm`` (linear interpolation); NaN outside the bands or in a gap wider than
    ``max_gap_nm`` from the nearest band."""
    w = np.asarray(wavelengths_nm, float)
    r = np.asarray(spectrum, float)
    if w.size == 0 or nm < w.min() or nm > w.max() or np.min(np.abs(w - nm)) > max_gap_nm:
        return float("nan")
    order = np.argsort(w)
    return float(np.interp(nm, w[order], r[order]))


def _ratio(a: float, b: float) -> float:
    return (a - b) / (a + b) if np.isfinite(a) and np.isfinite(b) and (a + b) != 0 else float("nan")


def spectral_indices(
    wavelengths_nm: np.ndarray, spectrum: np.ndarray, max_gap_nm: float = 30.0
) -> dict[str, float]:
    """NDVI, PRI, CI red-edge, red-edge position (nm) and the water index of one spectrum (see the
    module references); NaN where the bands do not reach an index (:func:`index_gaps` says why)."""

    def R(nm: float) -> float:
        return reflectance_at(wavelengths_nm, spectrum, nm, max_gap_nm)

    r531, r570, r670, r700, r710, r740, r780, r800 = (
        R(x) for x in (531, 570, 670, 700, 710, 740, 780, 800)
    )
    r900, r970 = R(900), R(970)
    wi = r900 / r970 if np.isfinite(r900) and np.isfinite(r970) and r970 != 0 else float("nan")
    ci = (
        r800 / r710 - 1.0 if np.isfinite(r800) and np.isfinite(r710) and r710 != 0 else float("nan")
    )
    denom = r740 - r700
    rep = (
        700.0 + 40.0 * ((r670 + r780) / 2.0 - r700) / denom
        if np.isfinite(denom) and denom != 0
        else float("nan")
    )
    if (
        np.isfinite(rep) and not 680.0 <= rep <= 780.0
    ):  # outside the red edge: not a red-edge spectrum
        rep = float("nan")
    return {
        "ndvi": _ratio(r800, r670),
        "pri": _ratio(r531, r570),
        "ci_red_edge": float(ci),
        "rep_nm": float(rep),
        "water_index": float(wi),
    }


def index_gaps(wavelengths_nm: np.ndarray, max_gap_nm: float = 30.0) -> dict[str, str]:
    """For every index that the bands ``wavelengths_nm`` cannot give, why (the wavelength it needs
    and the range the bands span); an index not named here is computable."""
    w = np.asarray(wavelengths_nm, float)
    span = f"{w.min():.0f}-{w.max():.0f} nm" if w.size else "no bands"
    out: dict[str, str] = {}
    for key, needs in INDEX_WAVELENGTHS_NM.items():
        for nm in needs:
            if w.size == 0 or nm < w.min() or nm > w.max():
                out[key] = f"needs {nm:.0f} nm; the bands span {span}"
                break
            if np.min(np.abs(w - nm)) > max_gap_nm:
                out[key] = (
                    f"needs {nm:.0f} nm; the nearest band is {np.min(np.abs(w - nm)):.0f} nm away"
                )
                break
    return out
