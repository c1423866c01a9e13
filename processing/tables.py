"""``traits.csv``: one row per leaf, self-describing (see docs/data_dictionary.md).

Every row names its capture, plant and UTC time; every column name carries its unit (``_cm2``,
``_deg``, ``_mm``, ``_nm``; ``1`` = dimensionless needs none); numbers are rounded to the
digits the measurement supports (areas to 0.01 cm², angles to 0.1 deg, positions to 0.1 mm,
indices and normal components to 3 decimals, spectra to 4 significant digits), not Python's 17.
"""

from __future__ import annotations

import csv
import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .indices import spectral_indices

ID_COLUMNS = ["capture_id", "plant_id", "time_utc", "view", "spectra_quantity", "leaf_id", "points"]
TRAIT_COLUMNS = [  # column, decimals
    ("leaf_area_cm2", 2), ("leaf_mesh_area_cm2", 2), ("inclination_deg", 1), ("ndvi_points_mean", 3),
    ("ndvi", 3), ("pri", 3), ("ci_red_edge", 3), ("red_edge_position_nm", 1),
    ("centroid_x_mm", 1), ("centroid_y_mm", 1), ("centroid_z_mm", 1),
    ("normal_x", 3), ("normal_y", 3), ("normal_z", 3)]


def utc_iso(ns: int) -> str:
    if not ns:
        return ""
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _r(v: Any, decimals: int) -> Any:
    if v is None:
        return ""
    v = float(v)
    return "" if not math.isfinite(v) else round(v, decimals)


def _sig(v: float, digits: int = 4) -> Any:
    v = float(v)
    if not math.isfinite(v):
        return ""
    return float(f"{v:.{digits}g}")


def traits_table(traits: list, wavelengths_nm: np.ndarray, *, capture_id: str, plant_id: str, started_ns: int,
                 view: int = 0, quantity: str = "dn") -> list[dict[str, Any]]:
    """Rows of ``traits.csv`` from :class:`processing.traits.LeafTraits` (or their dicts)."""
    wl = np.asarray(wavelengths_nm, float)
    prefix = "reflectance" if quantity == "reflectance" else "dn"
    rows = []
    for t in traits:
        d = t.to_dict() if hasattr(t, "to_dict") else dict(t)
        idx = spectral_indices(wl, np.asarray(d["mean_spectrum"], float))
        vals = {"leaf_area_cm2": d["area_cm2"], "leaf_mesh_area_cm2": d["area_mesh_cm2"],
                "inclination_deg": d["inclination_deg"], "ndvi_points_mean": d["ndvi_mean"], "ndvi": idx["ndvi"],
                "pri": idx["pri"], "ci_red_edge": idx["ci_red_edge"], "red_edge_position_nm": idx["rep_nm"]}
        for axis, v in zip("xyz", d["centroid_mm"]):
            vals[f"centroid_{axis}_mm"] = v
        for axis, v in zip("xyz", d["normal"]):
            vals[f"normal_{axis}"] = v
        row: dict[str, Any] = {"capture_id": capture_id, "plant_id": plant_id, "time_utc": utc_iso(started_ns),
                               "view": view, "spectra_quantity": quantity, "leaf_id": d["leaf_id"],
                               "points": d["points"]}
        for col, dec in TRAIT_COLUMNS:
            row[col] = _r(vals.get(col), dec)
        for w, v in zip(wl, d["mean_spectrum"]):
            row[f"mean_{prefix}_{w:.1f}nm"] = _sig(v)
        rows.append(row)
    return rows


def write_traits_csv(path: str | Path, rows: list[dict[str, Any]], wavelengths_nm: np.ndarray,
                     quantity: str = "dn") -> Path:
    path = Path(path)
    prefix = "reflectance" if quantity == "reflectance" else "dn"
    fields = list(rows[0]) if rows else (ID_COLUMNS + [c for c, _ in TRAIT_COLUMNS]
                                         + [f"mean_{prefix}_{w:.1f}nm" for w in np.asarray(wavelengths_nm, float)])
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
    return path
