"""The trait products' schema: one pydantic model of a leaf row and one of a plant row.

``traits.json``, ``traits.csv`` (leaves), ``traits_plant.csv`` (the plant) and the versioned
``traits.schema.json`` beside them are all made from these models
(:mod:`processing.trait_products`), and ``docs/data_dictionary.md`` is generated from them
(``python scripts/data_dictionary.py``), so the names, units and meanings cannot drift apart.

Every field states its unit (``json_schema_extra["unit"]``, ``1`` for dimensionless, ``-`` for
identifiers and flags) and how it is rounded (``decimals``; the same in JSON and CSV, to what the
measurement supports). A number that is not defined for a leaf is ``null`` in JSON and an empty
cell in CSV, and the row says why (``index_notes`` for the spectral indices, ``totals_note`` for
the plant totals).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_ID = "plantfuse.traits"
SCHEMA_VERSION = "1.0.0"  # bump the major version when a field is renamed or removed

Quantity = Literal["reflectance", "dn"]


def _f(unit: str, description: str, decimals: int | None = None, sig: int | None = None) -> Any:
    extra: dict[str, Any] = {"unit": unit}
    if decimals is not None:
        extra["decimals"] = decimals
    if sig is not None:
        extra["significant_digits"] = sig
    return Field(description=description, json_schema_extra=extra)


class _Row(BaseModel):
    model_config = ConfigDict(extra="forbid")

    capture_id: str = _f(
        "-", "the capture (its MCAP is `<capture_id>.mcap`, products in `<capture_id>/`)"
    )
    plant_id: str = _f("-", "the plant, as given to `plantfuse capture --plant` or by the schedule")
    time_utc: str = _f("ISO 8601, UTC", "when the capture started (to the second)")
    spectra_quantity: Quantity = _f(
        "-",
        "`reflectance` (after the light-field correction) or `dn` (raw digital "
        "numbers: no correction ran)",
    )
    partial: bool = _f(
        "-",
        "true when lines or views the capture planned are missing from the recording "
        "(`products.json` `completeness` says how many): the leaves seen are measured, "
        "but no plant total is given",
    )


class LeafRow(_Row):
    """One leaf of one measured cloud."""

    view: int = _f("-", "index of the measured cloud (0 on a one-view station)")
    leaf_id: int = _f(
        "-", "leaf label within this capture (0, 1, ...; not the same leaf across captures)"
    )
    points: int = _f("count", "fused points of the leaf")
    area_measured_cm2: float | None = _f(
        "cm²",
        "one-sided surface area of the part of the leaf that was measured (processing/traits.py)",
        2,
    )
    area_cm2: float | None = _f(
        "cm²",
        "best estimate of the whole leaf's one-sided area: the measured part plus "
        "the hidden part completed from a leaf-shape model",
        2,
    )
    area_cm2_low: float | None = _f("cm²", "lower bound of `area_cm2`", 2)
    area_cm2_high: float | None = _f(
        "cm²", "upper bound of `area_cm2`; empty when the hidden part is not estimated", 2
    )
    area_mesh_cm2: float | None = _f(
        "cm²",
        "area of the raw triangle mesh through the pixel centres (stops half a "
        "pixel short of the outline); for comparison with mesh-based tools",
        2,
    )
    visible_fraction: float | None = _f(
        "1",
        "share of the leaf that was measured (the rest hidden by other "
        "leaves or outside the view); empty when not estimated",
        3,
    )
    inclination_deg: float | None = _f(
        "deg",
        "angle between the normal of the leaf's least-squares plane and the "
        "vertical (station +Z); 0 = horizontal; empty in the depth sensor's "
        "frame (no vertical)",
        1,
    )
    azimuth_deg: float | None = _f(
        "deg",
        "compass direction of the leaf from the stem in the station frame, "
        "counter-clockwise from +X; empty when not estimated",
        1,
    )
    length_mm: float | None = _f("mm", "leaf length along the blade; empty when not estimated", 1)
    width_mm: float | None = _f("mm", "leaf width across the blade; empty when not estimated", 1)
    centroid_x_mm: float | None = _f(
        "mm",
        "area-weighted centre of the leaf, x (station frame: across the scan "
        "line; docs/conventions.md)",
        1,
    )
    centroid_y_mm: float | None = _f(
        "mm", "centre, y (along the stage travel, at the depth frame's stage position)", 1
    )
    centroid_z_mm: float | None = _f("mm", "centre, z (up)", 1)
    normal_x: float | None = _f("1", "the leaf plane's unit normal, x (pointing up)", 3)
    normal_y: float | None = _f("1", "normal, y", 3)
    normal_z: float | None = _f("1", "normal, z", 3)
    clean_points: int = _f(
        "count",
        "leaf points without correction flags: `mean_spectrum` and the indices are "
        "their mean (0: every point was flagged and the mean is over all points; "
        "-1: not known)",
    )
    ndvi: float | None = _f(
        "1",
        "NDVI of the leaf's mean spectrum, `(R800 − R670)/(R800 + R670)`; "
        "Rouse et al. 1974, NASA SP-351",
        3,
    )
    pri: float | None = _f(
        "1",
        "photochemical reflectance index, `(R531 − R570)/(R531 + R570)`; Gamon et al. 1992, "
        "Remote Sens. Environ. 41:35-44",
        3,
    )
    ci_red_edge: float | None = _f(
        "1",
        "red-edge chlorophyll index, `R800/R710 − 1`; Gitelson et al. 2003, "
        "J. Plant Physiol. 160:271-282",
        3,
    )
    red_edge_position_nm: float | None = _f(
        "nm",
        "red-edge position by linear four-point interpolation, "
        "`700 + 40 ((R670 + R780)/2 − R700)/(R740 − R700)`; Guyot & Baret "
        "1988, ESA SP-287; empty outside 680-780 nm",
        1,
    )
    water_index: float | None = _f(
        "1",
        "water index `R900/R970`; Peñuelas et al. 1993, Int. J. Remote Sens. 14; "
        "empty when the bands do not reach 970 nm",
        3,
    )
    ndvi_points_mean: float | None = _f(
        "1", "mean over the leaf's clean points of each point's NDVI", 3
    )
    index_notes: str = _f(
        "-",
        "why an index is empty, or a caution on it (`key: reason; ...`); empty when all "
        "are computed from reflectance",
    )
    quality: str = _f(
        "-",
        "quality flag of the leaf: `ok`, or what limits it (`partly_hidden`, `at_image_edge`, "
        "`small`, `partial_scan`, ...; several joined by `+`)",
    )
    mean_spectrum: list[float | None] = _f(
        "1 (reflectance) or DN",
        "the leaf's mean spectrum over its clean points, "
        "one value per band of `wavelengths_nm` (CSV: one "
        "column `mean_spectrum_<λ>nm` per band)",
        sig=4,
    )


class PlantRow(_Row):
    """The plant of one capture: totals over its leaves (none from a partial scan)."""

    leaves_found: int = _f("count", "leaves measured (rows of `traits.csv`)")
    leaf_count: int | None = _f("count", "leaves of the plant; empty from a partial scan")
    area_measured_cm2: float | None = _f(
        "cm²", "sum of the leaves' measured areas; empty from a partial scan", 2
    )
    area_cm2: float | None = _f(
        "cm²",
        "plant leaf area: sum of the leaves' whole-leaf estimates; empty from a partial scan",
        2,
    )
    area_cm2_low: float | None = _f(
        "cm²", "sum of the leaves' lower bounds; empty from a partial scan", 2
    )
    area_cm2_high: float | None = _f(
        "cm²",
        "sum of the leaves' upper bounds; empty from a partial scan or when a leaf has none",
        2,
    )
    area_estimated_cm2: float | None = _f(
        "cm²",
        "how much of `area_cm2` was estimated rather than measured "
        "(`area_cm2 − area_measured_cm2`); empty from a partial scan",
        2,
    )
    estimated_fraction: float | None = _f(
        "1", "`area_estimated_cm2 / area_cm2`; empty from a partial scan", 3
    )
    visible_fraction: float | None = _f(
        "1", "area-weighted mean of the leaves' visible fractions", 3
    )
    inclination_deg: float | None = _f("deg", "area-weighted mean leaf inclination", 1)
    ndvi: float | None = _f("1", "area-weighted mean of the leaves' NDVI", 3)
    pri: float | None = _f("1", "area-weighted mean of the leaves' PRI", 3)
    ci_red_edge: float | None = _f("1", "area-weighted mean of the leaves' CI red-edge", 3)
    red_edge_position_nm: float | None = _f(
        "nm", "area-weighted mean of the leaves' red-edge positions", 1
    )
    water_index: float | None = _f("1", "area-weighted mean of the leaves' water index", 3)
    leaves_ok: int = _f("count", "leaves whose quality flag is `ok`")
    totals_note: str = _f(
        "-", "why the plant totals are empty (a partial scan), or what limits them"
    )


class Completeness(BaseModel):
    """What the capture planned against what its recording holds (``products.json``
    ``completeness``, and ``traits.json`` ``meta.completeness``)."""

    model_config = ConfigDict(extra="forbid")

    partial: bool
    unit: Literal["lines", "views", ""] = ""
    planned: int | None = None
    recorded: int | None = None
    reason: str = ""


class TraitsMeta(BaseModel):
    model_config = ConfigDict(extra="allow")

    capture_id: str
    plant_id: str
    view: int
    quantity: Quantity
    frame: str | None = None
    plant_points: int = 0
    points: int = 0
    completeness: Completeness


class TraitsDocument(BaseModel):
    """``traits.json``."""

    model_config = ConfigDict(extra="forbid")

    schema_id: Literal["plantfuse.traits"] = Field(SCHEMA_ID, alias="schema")
    schema_version: str = SCHEMA_VERSION
    meta: TraitsMeta
    units: dict[str, dict[str, str]] = Field(
        default_factory=lambda: field_units(),
        description="the unit of every field of `plant` and `leaves`",
    )
    wavelengths_nm: list[float]
    plant: PlantRow
    leaves: list[LeafRow]


def field_unit(model: type[BaseModel], name: str) -> str:
    extra = model.model_fields[name].json_schema_extra
    return str(extra.get("unit", "")) if isinstance(extra, dict) else ""


def field_units() -> dict[str, dict[str, str]]:
    """``{"leaf": {field: unit}, "plant": {field: unit}}`` (``traits.json`` ``units``)."""
    return {
        "leaf": {n: field_unit(LeafRow, n) for n in LeafRow.model_fields},
        "plant": {n: field_unit(PlantRow, n) for n in PlantRow.model_fields},
    }


def field_decimals(model: type[BaseModel], name: str) -> int | None:
    extra = model.model_fields[name].json_schema_extra
    value = extra.get("decimals") if isinstance(extra, dict) else None
    return int(value) if isinstance(value, int) else None


def json_schema() -> dict[str, Any]:
    """``traits.schema.json``: the JSON Schema (draft 2020-12) of ``traits.json``, versioned."""
    doc = TraitsDocument.model_json_schema(by_alias=True)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"https://plantfuse-station/schemas/{SCHEMA_ID}/{SCHEMA_VERSION}/traits.schema.json",
        "version": SCHEMA_VERSION,
        **doc,
    }
