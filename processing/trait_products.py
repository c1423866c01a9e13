"""The trait products of one measured cloud: ``traits.json``, ``traits.csv``, ``traits_plant.csv``
and ``traits.schema.json``, all from the models of :mod:`processing.trait_schema`.

JSON and CSV hold the same fields under the same names, rounded the same way (the field's
``decimals``; spectra to 4 significant digits): a leaf of ``traits.json`` ``leaves`` is a row of
``traits.csv``, whose ``mean_spectrum`` list is spread over one ``mean_spectrum_<λ>nm`` column per
band; ``traits.json`` ``plant`` is the one row of ``traits_plant.csv``. Not a number is ``null``
in JSON and an empty cell in CSV. :func:`read_traits_csv` reads a CSV back into the models.

The plant row sums the leaves' areas only when the scan is whole: from a partial scan (lines or
views missing, :class:`processing.trait_schema.Completeness`) its totals are empty and
``totals_note`` says why; the leaves seen are still measured and flagged ``partial``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from pydantic import ValidationError

from .indices import INDICES, index_gaps, spectral_indices
from .trait_schema import (
    Completeness,
    LeafRow,
    PlantRow,
    TraitsDocument,
    TraitsMeta,
    field_decimals,
    json_schema,
)

SPECTRUM_PREFIX = "mean_spectrum_"
_INDEX_FIELDS = {
    "ndvi": "ndvi",
    "pri": "pri",
    "ci_red_edge": "ci_red_edge",
    "rep_nm": "red_edge_position_nm",
    "water_index": "water_index",
}


def utc_iso(ns: int) -> str:
    if not ns:
        return ""
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _num(v: Any, decimals: int | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    if not math.isfinite(v):
        return None
    return round(v, decimals) if decimals is not None else v


def _sig(v: Any, digits: int = 4) -> float | None:
    v = float(v)
    return float(f"{v:.{digits}g}") if math.isfinite(v) else None


def _rounded(model: type[LeafRow] | type[PlantRow], values: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for name, value in values.items():
        ann = model.model_fields[name].annotation
        if ann in (float, float | None):
            out[name] = _num(value, field_decimals(model, name))
        else:
            out[name] = value
    return out


def spectrum_columns(wavelengths_nm: Iterable[float]) -> list[str]:
    return [f"{SPECTRUM_PREFIX}{float(w):.1f}nm" for w in wavelengths_nm]


def leaf_rows(
    traits: list,
    wavelengths_nm: np.ndarray,
    *,
    capture_id: str,
    plant_id: str,
    started_ns: int,
    view: int = 0,
    quantity: str = "dn",
    completeness: Completeness | None = None,
) -> list[LeafRow]:
    """One :class:`LeafRow` per :class:`processing.traits.LeafTraits` (or its dict); the indices
    from the leaf's mean spectrum (:mod:`processing.indices`)."""
    wl = np.asarray(wavelengths_nm, float)
    partial = bool(completeness and completeness.partial)
    gaps = index_gaps(wl)
    rows = []
    for t in traits:
        d = t.to_dict() if hasattr(t, "to_dict") else dict(t)
        spectrum = np.asarray(d["mean_spectrum"], float)
        idx = spectral_indices(wl, spectrum)
        notes = [f"{k}: {why}" for k, why in gaps.items()]
        if quantity != "reflectance":
            notes.append(
                "all: computed on DN (no reflectance correction ran); compare only between captures of the "
                "same station and settings"
            )
        quality = str(d.get("quality", "ok") or "ok")
        if partial and "partial_scan" not in quality:
            quality = "partial_scan" if quality == "ok" else f"{quality}+partial_scan"
        values: dict[str, Any] = {
            "capture_id": capture_id,
            "plant_id": plant_id,
            "time_utc": utc_iso(started_ns),
            "spectra_quantity": quantity,
            "partial": partial,
            "view": int(view),
            "leaf_id": int(d["leaf_id"]),
            "points": int(d["points"]),
            "area_measured_cm2": d.get("area_measured_cm2", d["area_cm2"]),
            "area_cm2": d["area_cm2"],
            "area_cm2_low": d.get("area_cm2_low"),
            "area_cm2_high": d.get("area_cm2_high"),
            "area_mesh_cm2": d.get("area_mesh_cm2"),
            "visible_fraction": d.get("visible_fraction"),
            "inclination_deg": d.get("inclination_deg"),
            "azimuth_deg": d.get("azimuth_deg"),
            "length_mm": d.get("length_mm"),
            "width_mm": d.get("width_mm"),
            "clean_points": int(d.get("clean_points", -1)),
            "ndvi_points_mean": d.get("ndvi_mean"),
            "index_notes": "; ".join(notes),
            "quality": quality,
            "mean_spectrum": [_sig(v) for v in spectrum],
        }
        for axis, v in zip("xyz", d["centroid_mm"]):
            values[f"centroid_{axis}_mm"] = v
        for axis, v in zip("xyz", d["normal"]):
            values[f"normal_{axis}"] = v
        for key, name in _INDEX_FIELDS.items():
            values[name] = idx[key]
        rows.append(LeafRow(**_rounded(LeafRow, values)))
    return rows


def _weighted(rows: list[LeafRow], name: str) -> float | None:
    pairs = [
        (getattr(r, name), r.area_cm2)
        for r in rows
        if getattr(r, name) is not None and r.area_cm2 is not None and r.area_cm2 > 0
    ]
    w = sum(a for _, a in pairs)
    return sum(v * a for v, a in pairs) / w if pairs and w > 0 else None


def _sum(values: list[float | None]) -> float | None:
    return (
        None
        if not values or any(v is None for v in values)
        else float(sum(v for v in values if v is not None))
    )


def plant_row(
    leaves: list[LeafRow],
    *,
    capture_id: str,
    plant_id: str,
    started_ns: int,
    quantity: str = "dn",
    completeness: Completeness | None = None,
) -> PlantRow:
    """The plant's row from its leaf rows: totals only from a whole scan (see the module docstring)."""
    partial = bool(completeness and completeness.partial)
    values: dict[str, Any] = {
        "capture_id": capture_id,
        "plant_id": plant_id,
        "time_utc": utc_iso(started_ns),
        "spectra_quantity": quantity,
        "partial": partial,
        "leaves_found": len(leaves),
        "leaves_ok": sum(1 for r in leaves if r.quality == "ok"),
    }
    for name in (
        "visible_fraction",
        "inclination_deg",
        "ndvi",
        "pri",
        "ci_red_edge",
        "red_edge_position_nm",
        "water_index",
    ):
        values[name] = _weighted(leaves, name)
    if partial:
        assert completeness is not None
        values.update(
            leaf_count=None,
            area_measured_cm2=None,
            area_cm2=None,
            area_cm2_low=None,
            area_cm2_high=None,
            area_estimated_cm2=None,
            estimated_fraction=None,
            totals_note=f"no plant totals from a partial scan: {completeness.reason}",
        )
    else:
        measured, area = (
            _sum([r.area_measured_cm2 for r in leaves]),
            _sum([r.area_cm2 for r in leaves]),
        )
        estimated = area - measured if area is not None and measured is not None else None
        values.update(
            leaf_count=len(leaves),
            area_measured_cm2=measured,
            area_cm2=area,
            area_cm2_low=_sum([r.area_cm2_low for r in leaves]),
            area_cm2_high=_sum([r.area_cm2_high for r in leaves]),
            area_estimated_cm2=estimated,
            estimated_fraction=estimated / area if estimated is not None and area else None,
            totals_note=""
            if all(r.visible_fraction is not None for r in leaves)
            else "visible fractions not estimated: the areas are of what was measured",
        )
    return PlantRow(**_rounded(PlantRow, values))


def traits_document(
    leaves: list[LeafRow], plant: PlantRow, wavelengths_nm: np.ndarray, meta: dict[str, Any]
) -> TraitsDocument:
    return TraitsDocument.model_validate(
        {
            "schema": "plantfuse.traits",
            "meta": TraitsMeta(**meta).model_dump(),
            "wavelengths_nm": [float(w) for w in np.asarray(wavelengths_nm, float)],
            "plant": plant.model_dump(),
            "leaves": [r.model_dump() for r in leaves],
        }
    )


# ------------------------------------------------------------------------------ files
def _atomic_write(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, newline="")
    os.replace(tmp, path)
    return path


def _csv_text(header: list[str], rows: list[dict[str, Any]]) -> str:
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(
            {
                k: ("" if v is None else ("true" if v is True else "false" if v is False else v))
                for k, v in r.items()
            }
        )
    return buf.getvalue()


def leaf_csv_header(wavelengths_nm: Iterable[float]) -> list[str]:
    return [n for n in LeafRow.model_fields if n != "mean_spectrum"] + spectrum_columns(
        wavelengths_nm
    )


def write_trait_products(folder: Path, stem: str, doc: TraitsDocument) -> dict[str, Path]:
    """``<stem>.json``, ``<stem>.csv`` (leaves), ``<stem>_plant.csv`` and ``traits.schema.json`` in
    ``folder``; returns them by kind."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cols = spectrum_columns(doc.wavelengths_nm)
    leaf_dicts = []
    for r in doc.leaves:
        d = r.model_dump()
        spectrum = d.pop("mean_spectrum")
        d.update(zip(cols, spectrum))
        leaf_dicts.append(d)
    out = {
        "json": _atomic_write(
            folder / f"{stem}.json",
            json.dumps(doc.model_dump(by_alias=True), indent=1, allow_nan=False) + "\n",
        ),
        "csv": _atomic_write(
            folder / f"{stem}.csv", _csv_text(leaf_csv_header(doc.wavelengths_nm), leaf_dicts)
        ),
        "plant_csv": _atomic_write(
            folder / f"{stem}_plant.csv",
            _csv_text(list(PlantRow.model_fields), [doc.plant.model_dump()]),
        ),
        "schema": _atomic_write(
            folder / "traits.schema.json", json.dumps(json_schema(), indent=1) + "\n"
        ),
    }
    return out


def write_leaf_traits(
    folder: Path,
    stem: str,
    traits: list,
    wavelengths_nm: np.ndarray,
    *,
    capture_id: str,
    plant_id: str,
    started_ns: int = 0,
    view: int = 0,
    quantity: str = "dn",
    completeness: Completeness | None = None,
    **meta: Any,
) -> tuple[TraitsDocument, dict[str, Path]]:
    """Rows, plant row, document and files of one cloud's leaves (``meta``: the document's other
    ``meta`` entries, e.g. ``frame``, ``plant_points``, ``points``)."""
    done = completeness or Completeness(partial=False)
    ids: dict[str, Any] = {
        "capture_id": capture_id,
        "plant_id": plant_id,
        "started_ns": started_ns,
        "quantity": quantity,
        "completeness": done,
    }
    rows = leaf_rows(traits, wavelengths_nm, view=view, **ids)
    doc = traits_document(
        rows,
        plant_row(rows, **ids),
        wavelengths_nm,
        {
            "capture_id": capture_id,
            "plant_id": plant_id,
            "view": view,
            "quantity": quantity,
            "completeness": done.model_dump(),
            **meta,
        },
    )
    return doc, write_trait_products(folder, stem, doc)


def _cells(row: dict[str, str], model: type[LeafRow] | type[PlantRow]) -> dict[str, Any]:
    """A CSV row's cells for ``model``: an empty cell is null, except in a text field (empty text)."""
    fields = model.model_fields
    return {
        k: (v if k in fields and fields[k].annotation is str else None if v == "" else v)
        for k, v in row.items()
    }


def read_traits_csv(path: str | Path) -> tuple[list[float], list[LeafRow]]:
    """The band wavelengths and the leaf rows of a ``traits.csv``, validated by the schema; a bad
    cell raises ``ValueError`` naming the file, line and column."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        spec = [c for c in header if c.startswith(SPECTRUM_PREFIX)]
        try:
            wl = [float(c[len(SPECTRUM_PREFIX) : -2]) for c in spec]
        except ValueError:
            raise ValueError(
                f"{path}: spectrum column names must be {SPECTRUM_PREFIX}<nm>nm: {spec[:3]}"
            ) from None
        rows = []
        for line, raw in enumerate(reader, start=2):
            cells = _cells(raw, LeafRow)
            cells["mean_spectrum"] = [
                cells.pop(c, None) for c in spec
            ]  # the schema parses the numbers
            try:
                rows.append(LeafRow.model_validate(cells))
            except ValidationError as e:
                raise ValueError(f"{path}: line {line}: {_one_line(e)}") from None
    return wl, rows


def read_plant_csv(path: str | Path) -> PlantRow:
    path = Path(path)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if len(rows) != 1:
        raise ValueError(f"{path}: a plant table has one row, not {len(rows)}")
    try:
        return PlantRow.model_validate(_cells(rows[0], PlantRow))
    except ValidationError as e:
        raise ValueError(f"{path}: line 2: {_one_line(e)}") from None


def read_traits_json(path: str | Path) -> TraitsDocument:
    path = Path(path)
    try:
        return TraitsDocument.model_validate_json(path.read_text())
    except ValidationError as e:
        raise ValueError(f"{path}: not a traits document of this schema: {_one_line(e)}") from None


def _one_line(e: ValidationError) -> str:
    """Each error as ``field: message (got value)``, joined on one line."""
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']} (got {err.get('input')!r})"
        for err in e.errors()
    )


# ------------------------------------------------------------------------------ data dictionary
def _table(model: type[LeafRow] | type[PlantRow]) -> list[str]:
    lines = ["| field | unit | rounding | meaning |", "|---|---|---|---|"]
    for name, f in model.model_fields.items():
        extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
        dec = extra.get("decimals")
        sig = extra.get("significant_digits")
        rounding = (
            f"{10.0 ** -int(dec):g}"
            if isinstance(dec, int) and dec > 0
            else "1"
            if dec == 0
            else f"{sig} significant digits"
            if sig
            else "–"
        )
        lines.append(f"| `{name}` | {extra.get('unit', '')} | {rounding} | {f.description or ''} |")
    return lines


def data_dictionary_markdown() -> str:
    """``docs/data_dictionary.md``, generated from the schema (``python scripts/data_dictionary.py``)."""
    from .trait_schema import SCHEMA_ID, SCHEMA_VERSION

    refs = "\n".join(
        f"- **{i.name}** (`{i.key}`): `{i.formula}`; {i.reference}" for i in INDICES.values()
    )
    return "\n".join(
        [
            "# Data dictionary: trait products",
            "",
            "<!-- generated by scripts/data_dictionary.py from processing/trait_schema.py; do not edit by hand -->",
            "",
            f"Schema `{SCHEMA_ID}` version {SCHEMA_VERSION}. The `traits` stage writes, per measured cloud "
            "(`traits_view<k>.*` when a station gives several):",
            "",
            "- `traits.json`: `schema`, `schema_version`, `meta` (capture, plant, view, spectra quantity, frame, "
            "`completeness`), `units` (the unit of every field below), `wavelengths_nm`, `plant` (one plant row) "
            "and `leaves` (one leaf row each);",
            "- `traits.csv`: the leaf rows, the same fields under the same names and rounded the same way, "
            "`mean_spectrum` spread over one `mean_spectrum_<λ>nm` column per band;",
            "- `traits_plant.csv`: the plant row;",
            "- `traits.schema.json`: the JSON Schema of `traits.json` (draft 2020-12), with this version.",
            "",
            "Not defined = `null` in JSON, an empty cell in CSV; `index_notes` and `totals_note` say why. A capture "
            "whose recording lacks lines or views it planned is `partial`: every row says so, leaves are flagged "
            "`partial_scan`, and the plant totals are empty (`products.json` `completeness` gives planned and "
            "recorded counts).",
            "",
            "## Leaf row (`traits.csv`, `traits.json` `leaves`)",
            "",
            *_table(LeafRow),
            "",
            "## Plant row (`traits_plant.csv`, `traits.json` `plant`)",
            "",
            *_table(PlantRow),
            "",
            "## Spectral indices",
            "",
            "Computed from the leaf's mean spectrum over its points without correction flags "
            "(`processing/leaf_spectra.py`; the leaf-spectra figure and the web page's chart show the same "
            "spectrum), interpolated linearly between bands; an index needing a wavelength outside the bands, or "
            "more than 30 nm from the nearest band, is empty with the reason in `index_notes` "
            "(`processing/indices.py`). On `dn` spectra the indices mix the lamp spectrum and the camera's response "
            "with the leaf's: compare them only between captures of the same station and settings.",
            "",
            refs,
            "",
        ]
    )
