"""The stage registry and run_pipeline's handling of unknown and failing stages."""

from __future__ import annotations

from pathlib import Path

from plantfuse_station.stages.pipeline import (CaptureInputs, Products, available_stages, register_stage, run_pipeline,
                                        stages_needing_calibration)


def test_product_stages_are_registered_and_fusion_needs_a_calibration() -> None:
    assert {"preview", "fusion", "registration", "correction", "multiview", "traits"} <= set(available_stages())
    assert stages_needing_calibration(["preview", "fusion", "correction", "traits"]) == ["fusion"]
    assert stages_needing_calibration(["preview", "registration", "correction", "multiview"]) == []


def test_unknown_and_failing_stages_are_recorded_and_the_rest_run(tmp_path: Path) -> None:
    @register_stage("test_ok")
    def ok(inputs: CaptureInputs, products: Products) -> None:
        products.metrics["ok"] = True

    @register_stage("test_boom")
    def boom(inputs: CaptureInputs, products: Products) -> None:
        raise RuntimeError("lamp spectrum missing")

    inputs = CaptureInputs("cap-1", station=None, calibration=None, family="pushbroom")
    products = run_pipeline(inputs, tmp_path, ["test_boom", "no_such_stage", "test_ok"])
    assert products.stages_run == ["test_ok"] and products.metrics["ok"] is True
    assert products.errors["test_boom"] == "RuntimeError: lamp spectrum missing"
    assert "unknown stage 'no_such_stage'" in products.errors["no_such_stage"]
