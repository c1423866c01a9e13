"""The trait products: traits.json and traits.csv say the same under the same names, the versioned
schema beside them validates both (JSON with the jsonschema package, CSV through the schema's
models), the data dictionary is what the schema gives, and every table and picture shows the
same spectrum for a leaf."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from processing.cloud import SpectralCloud
from processing.leaf_spectra import clean_points, leaf_spectrum
from processing.trait_products import (
    data_dictionary_markdown,
    read_plant_csv,
    read_traits_csv,
    read_traits_json,
    write_leaf_traits,
)
from processing.trait_schema import SCHEMA_VERSION, Completeness, LeafRow, PlantRow
from processing.traits import LeafTraits

ROOT = Path(__file__).resolve().parents[1]


def _spectrum(wl: np.ndarray, nir: float) -> np.ndarray:
    return (
        0.04
        + nir / (1 + np.exp(-(wl - 715) / 12))
        + 0.05 * np.exp(-(((wl - 550) / 30) ** 2))
        - 0.05 * np.exp(-(((wl - 970) / 25) ** 2))
    )


def _leaves(wl: np.ndarray) -> list[LeafTraits]:
    return [
        LeafTraits(
            0,
            1158,
            32.372577,
            30.091281,
            23.708209,
            [0.306308, 0.260466, 0.915605],
            [119.8178076, 72.8148721, 132.1754238],
            0.8875316,
            _spectrum(wl, 0.45).tolist(),
        ),
        LeafTraits(
            4,
            300,
            5.5,
            5.1,
            float("nan"),
            [0.0, 0.0, 1.0],
            [10.0, -2.0, 90.0],
            0.7,
            _spectrum(wl, 0.40).tolist(),
            area_measured_cm2=4.0,
            area_cm2_low=5.0,
            area_cm2_high=6.2,
            visible_fraction=0.73,
            quality="partly_hidden",
        ),
    ]


@pytest.mark.parametrize(
    "bands", [(400.0, 1000.0, 61), (650.0, 950.0, 25)], ids=["pushbroom", "snapshot"]
)
def test_json_and_csv_say_the_same_and_the_schema_validates_both(tmp_path, bands) -> None:
    wl = np.linspace(*bands)
    doc, files = write_leaf_traits(
        tmp_path,
        "traits",
        _leaves(wl),
        wl,
        capture_id="cap-1",
        plant_id="p7",
        started_ns=1_797_459_793_781_489_193,
        quantity="reflectance",
        frame="station",
    )
    assert set(files) == {"json", "csv", "plant_csv", "schema"}
    schema = json.loads(files["schema"].read_text())
    assert schema["version"] == SCHEMA_VERSION and SCHEMA_VERSION in schema["$id"]
    raw = json.loads(files["json"].read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(raw, schema)  # a ruler we did not make
    assert raw["schema"] == "plantfuse.traits" and raw["schema_version"] == SCHEMA_VERSION
    assert (
        raw["units"]["leaf"]["area_cm2"] == "cm²"
        and raw["units"]["plant"]["inclination_deg"] == "deg"
    )
    assert set(raw["units"]["leaf"]) == set(raw["leaves"][0]) and set(raw["units"]["plant"]) == set(
        raw["plant"]
    )

    # CSV: the leaf fields under the same names, the spectrum spread over one column per band
    with open(files["csv"], newline="") as f:
        header = next(csv.reader(f))
    leaf_keys = [k for k in raw["leaves"][0] if k != "mean_spectrum"]
    assert header[: len(leaf_keys)] == leaf_keys
    assert header[len(leaf_keys) :] == [f"mean_spectrum_{w:.1f}nm" for w in wl]
    csv_wl, csv_rows = read_traits_csv(files["csv"])
    np.testing.assert_allclose(csv_wl, np.round(wl, 1))
    json_rows = [LeafRow.model_validate(r) for r in raw["leaves"]]
    assert csv_rows == json_rows == doc.leaves  # same values, same rounding, same nulls
    for row in csv_rows:  # the CSV's rows validate against the JSON schema too
        jsonschema.validate(row.model_dump(), {"$defs": schema["$defs"], "$ref": "#/$defs/LeafRow"})
    assert read_plant_csv(files["plant_csv"]) == PlantRow.model_validate(raw["plant"]) == doc.plant
    assert read_traits_json(files["json"]) == doc

    a, b = csv_rows
    assert a.area_cm2 == 32.37 and a.area_mesh_cm2 == 30.09 and a.inclination_deg == 23.7
    assert a.centroid_x_mm == 119.8 and a.normal_z == 0.916 and a.time_utc == "2026-12-16T22:23:13Z"
    assert (
        a.area_measured_cm2 == a.area_cm2 and a.quality == "ok"
    )  # nothing hidden, nothing completed
    assert b.inclination_deg is None and b.visible_fraction == 0.73 and b.area_cm2_high == 6.2
    assert 0.7 < a.ndvi < 0.95 and 700 < a.red_edge_position_nm < 730
    if bands[1] >= 970:
        assert (
            a.pri is not None
            and a.water_index is not None
            and a.water_index > 1
            and "water_index" not in a.index_notes
        )
    else:  # the snapshot camera does not reach 970 nm, nor 531/570 nm: empty, with the reason
        assert (
            a.water_index is None
            and "water_index: needs 970 nm; the bands span 650-950 nm" in a.index_notes
        )
        assert a.pri is None and "pri: needs 531 nm" in a.index_notes
    p = doc.plant
    assert p.leaf_count == 2 and p.leaves_found == 2 and p.leaves_ok == 1 and not p.partial
    assert p.area_cm2 == round(32.37 + 5.5, 2) and p.area_measured_cm2 == round(32.37 + 4.0, 2)
    assert p.area_estimated_cm2 == round(p.area_cm2 - p.area_measured_cm2, 2)
    assert p.area_cm2_high is None  # leaf 0 has no upper bound: no plant upper bound either
    assert p.inclination_deg == 23.7  # the leaf without an inclination does not enter the mean


def test_every_field_has_a_unit_and_a_meaning() -> None:
    for model in (LeafRow, PlantRow):
        for name, f in model.model_fields.items():
            assert isinstance(f.json_schema_extra, dict) and f.json_schema_extra.get("unit"), (
                model,
                name,
            )
            assert f.description, (model, name)
            if f.annotation in (float, float | None):
                assert "decimals" in f.json_schema_extra, (model, name)


def test_a_bad_csv_cell_is_named(tmp_path) -> None:
    wl = np.linspace(400, 1000, 13)
    _, files = write_leaf_traits(tmp_path, "traits", _leaves(wl), wl, capture_id="c", plant_id="p")
    text = files["csv"].read_text().splitlines()
    cells = text[2].split(",")
    header = text[0].split(",")
    cells[header.index("area_cm2")] = "lots"
    text[2] = ",".join(cells)
    files["csv"].write_text("\n".join(text) + "\n")
    with pytest.raises(ValueError, match=r"traits.csv: line 3: .*area_cm2"):
        read_traits_csv(files["csv"])


def test_partial_rows_say_so_and_give_no_plant_total(tmp_path) -> None:
    wl = np.linspace(400, 1000, 13)
    done = Completeness(
        partial=True,
        unit="lines",
        planned=911,
        recorded=377,
        reason="377 of 911 planned lines in the scan span (534 missing)",
    )
    doc, files = write_leaf_traits(
        tmp_path, "traits", _leaves(wl), wl, capture_id="c", plant_id="p", completeness=done
    )
    assert all(r.partial for r in doc.leaves) and doc.plant.partial
    assert [r.quality for r in doc.leaves] == ["partial_scan", "partly_hidden+partial_scan"]
    p = doc.plant
    assert (
        p.area_cm2 is None
        and p.area_measured_cm2 is None
        and p.leaf_count is None
        and p.leaves_found == 2
    )
    assert "no plant totals from a partial scan: 377 of 911" in p.totals_note
    raw = json.loads(files["json"].read_text())
    assert raw["meta"]["completeness"]["recorded"] == 377 and raw["plant"]["area_cm2"] is None
    assert read_plant_csv(files["plant_csv"]).area_cm2 is None


def test_the_data_dictionary_is_what_the_schema_gives() -> None:
    committed = (ROOT / "docs" / "data_dictionary.md").read_text()
    assert committed == data_dictionary_markdown(), "run python scripts/data_dictionary.py"
    for name in LeafRow.model_fields:
        assert f"| `{name}` |" in committed
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "data_dictionary", ROOT / "scripts" / "data_dictionary.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--check"]) == 0


def _flagged_cloud() -> tuple[SpectralCloud, np.ndarray]:
    rng = np.random.default_rng(4)
    n, wl = 400, np.linspace(400, 1000, 7)
    spectra = np.tile(_spectrum(wl, 0.45), (n, 1)) * rng.uniform(0.97, 1.03, (n, 1))
    flags = np.zeros((n, len(wl)), np.int16)
    outliers = rng.random(n) < 0.3  # the correction's outliers: grazing and edge points read high
    spectra[outliers] *= rng.uniform(1.5, 6.0, (outliers.sum(), 1))
    flags[outliers, -2] = 32
    cloud = SpectralCloud(
        points_mm=rng.uniform(0, 50, (n, 3)),
        spectra=spectra.astype(np.float32),
        wavelengths_nm=wl,
        quantity="reflectance",
        reflectance_flags=flags,
    )
    return cloud, outliers


def test_a_leaf_spectrum_leaves_out_the_flagged_points() -> None:
    cloud, outliers = _flagged_cloud()
    leaf = np.ones(len(cloud), bool)
    spec = leaf_spectrum(cloud, leaf)
    assert spec.clean_points == int((~outliers).sum()) and set(spec.points) == set(
        np.flatnonzero(~outliers)
    )
    all_mean = np.asarray(cloud.spectra).mean(0)
    assert spec.mean[-1] < 0.55 < all_mean[-1]  # the old all-points mean read the NIR plateau high
    np.testing.assert_array_equal(clean_points(cloud), ~outliers)
    everything = SpectralCloud(
        points_mm=cloud.points_mm,
        spectra=cloud.spectra,
        wavelengths_nm=cloud.wavelengths_nm,
        reflectance_flags=np.ones_like(cloud.reflectance_flags),
    )
    fallback = leaf_spectrum(everything, leaf)
    assert fallback.clean_points == 0 and math.isclose(
        fallback.mean[-1], all_mean[-1], rel_tol=1e-6
    )


def test_the_leaf_spectra_figure_draws_the_traits_spectrum(tmp_path, monkeypatch) -> None:
    """The figure's line of a leaf is the spectrum traits.csv gives it, not a statistic of its own."""
    import processing.figures as figures

    cloud, _ = _flagged_cloud()
    labels = np.zeros(len(cloud), int)
    drawn: dict[str, np.ndarray] = {}
    real = figures.spectra_panel

    def spy(ax, wl, series, ylabel, mask, centres=None):
        drawn.update(centres or {})
        return real(ax, wl, series, ylabel, mask, centres)

    monkeypatch.setattr(figures, "spectra_panel", spy)
    figures.leaf_spectra_figure(tmp_path / "leaf_spectra.png", cloud, labels)
    _, files = write_leaf_traits(
        tmp_path,
        "traits",
        [
            LeafTraits(
                0,
                len(cloud),
                1.0,
                1.0,
                0.0,
                [0, 0, 1],
                [0, 0, 0],
                0.8,
                leaf_spectrum(cloud, labels == 0).mean.tolist(),
            )
        ],
        cloud.wavelengths_nm,
        capture_id="c",
        plant_id="p",
        quantity="reflectance",
    )
    _, (row,) = read_traits_csv(files["csv"])
    np.testing.assert_allclose(
        row.mean_spectrum, drawn["leaf 0"], rtol=5e-4
    )  # the CSV's 4 significant digits
