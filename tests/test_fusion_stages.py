"""The fusion and traits stages through run_pipeline, on a simulated capture."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fusion_sim import cached_capture
from plantfuse_station.stages.pipeline import (
    StageOptions,
    StationCalibration,
    available_stages,
    run_pipeline,
)
from processing.fusion import FusionOptions


def test_stages_are_registered() -> None:
    assert {"fusion", "traits"} <= set(available_stages())


def test_fusion_and_traits_write_their_products(tmp_path) -> None:
    cap = cached_capture("fusion_small.yaml")
    src = tmp_path / "cube.u16"
    cap.inputs.cube.tofile(src)
    mm = np.memmap(src, np.uint16, "r", shape=cap.inputs.cube.shape)  # as the daemon hands it over
    inputs = dataclasses.replace(cap.inputs, cube=mm)
    products = run_pipeline(inputs, tmp_path / "out", ["fusion", "traits"])
    assert products.errors == {}
    assert products.stages_run == ["fusion", "traits"]
    for key in ("cloud_ply", "cube_hdr", "cube_raw", "quicklook_png", "traits_csv", "traits_json"):
        assert products.files[key].exists(), key
    (cloud,) = products.data.clouds
    assert products.metrics["fusion_points"] == len(cloud) > 3000
    assert products.metrics["leaf_count"] == len(cap.leaf_truth)
    doc = json.loads(products.files["traits_json"].read_text())
    truth = sorted(t["area_cm2"] for t in cap.leaf_truth)
    got = sorted(leaf["area_cm2"] for leaf in doc["leaves"])
    np.testing.assert_allclose(got, truth, rtol=0.03)
    assert "leaf_id" in cloud.attributes
    # the plant total is of the estimates, and says how much of it the outline model added
    m = products.metrics
    assert m["plant_area_cm2"] == pytest.approx(
        m["plant_area_measured_cm2"] + m["plant_area_estimated_cm2"]
    )
    assert m["plant_area_estimated_cm2"] >= 0.0 and len(m["leaf_quality"]) == m["leaf_count"]
    assert all(0.0 < f <= 1.0 for f in m["leaf_visible_fraction"])


def test_fusion_refuses_a_missing_or_foreign_calibration(tmp_path) -> None:
    cap = cached_capture("fusion_small.yaml")
    products = run_pipeline(
        dataclasses.replace(cap.inputs, calibration=None), tmp_path, ["fusion", "traits"]
    )
    # checked before the stage runs: the stage and the missing input named
    assert products.errors["fusion"].startswith("stage 'fusion' needs 'calibration'")
    assert "no calibration" in products.errors["fusion"]
    assert (
        products.errors["traits"].startswith("stage 'traits' needs 'clouds'")
        and "fusion failed" in products.errors["traits"]
    )
    doc = cap.inputs.calibration.document
    foreign = StationCalibration({**doc, "station_id": "another-station"})
    products = run_pipeline(
        dataclasses.replace(cap.inputs, calibration=foreign), tmp_path, ["fusion"]
    )
    assert (
        "'another-station'" in products.errors["fusion"] and "refusing" in products.errors["fusion"]
    )
    broken = StationCalibration({k: v for k, v in doc.items() if k != "focal_length_px"})
    products = run_pipeline(
        dataclasses.replace(cap.inputs, calibration=broken), tmp_path, ["fusion"]
    )
    assert "focal_length_px" in products.errors["fusion"]


def test_fusion_refuses_a_capture_without_positions(tmp_path) -> None:
    cap = cached_capture("fusion_small.yaml")
    products = run_pipeline(
        dataclasses.replace(cap.inputs, line_positions_mm=None), tmp_path, ["fusion"]
    )
    assert products.errors["fusion"] == (
        "stage 'fusion' needs 'line_positions_mm' (per-line stage positions; not in this capture)"
    )


def test_fusion_options_and_cube_export_switch(tmp_path) -> None:
    cap = cached_capture("fusion_small.yaml")
    options = StageOptions(export_cube=False, fusion=FusionOptions(occlusion="zbuffer"))
    products = run_pipeline(dataclasses.replace(cap.inputs, options=options), tmp_path, ["fusion"])
    assert products.errors == {}
    assert "cube_hdr" not in products.files and not (tmp_path / "cube.raw").exists()
    assert products.data.clouds[0].meta["occlusion"] == "zbuffer"
    bad = dataclasses.replace(
        cap.inputs, options=StageOptions(fusion=FusionOptions(occlusion="magic"))
    )  # type: ignore[arg-type]
    products = run_pipeline(bad, tmp_path, ["fusion"])
    assert "occlusion" in products.errors["fusion"] and "'magic'" in products.errors["fusion"]
