"""The stage registry, the stages' declarations (needs, uses, gives, families) and run_pipeline's
handling of unknown, failing and unready stages."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    Products,
    StageContractError,
    StageData,
    available_stages,
    missing_needs,
    plan_problems,
    register_stage,
    run_pipeline,
    stage_specs,
    stages_needing_calibration,
)
from processing.cloud import SpectralCloud

CFG = load_station(Path(__file__).parent / "configs" / "daemon_pushbroom.yaml")


@pytest.fixture(autouse=True)
def _own_stage_registry(monkeypatch):
    """The stages these tests register stay in these tests (other files list the registry's
    stages in their messages, e.g. which stage gives clouds)."""
    import plantfuse_station.stages.pipeline as pipeline

    monkeypatch.setattr(pipeline, "_STAGES", dict(pipeline._STAGES))


def _inputs(**kw: object) -> CaptureInputs:
    return CaptureInputs("cap-1", station=CFG, calibration=None, family="pushbroom", **kw)  # type: ignore[arg-type]


def test_product_stages_are_registered_and_fusion_needs_a_calibration() -> None:
    assert {"preview", "fusion", "registration", "correction", "multiview", "traits"} <= set(
        available_stages()
    )
    assert stages_needing_calibration(["preview", "fusion", "correction", "traits"]) == ["fusion"]
    assert stages_needing_calibration(["preview", "registration", "correction", "multiview"]) == []


def test_every_declaration_names_real_fields() -> None:
    inputs = {f.name for f in dataclasses.fields(CaptureInputs)}
    data = {f.name for f in dataclasses.fields(StageData)}
    for spec in stage_specs().values():
        assert set(spec.needs) | set(spec.uses) <= inputs | data, spec
        assert set(spec.gives) <= data, spec
    specs = stage_specs()
    assert specs["fusion"].gives == ("clouds",) and specs["fusion"].families == ("pushbroom",)
    assert "clouds" in specs["traits"].needs and "clouds" in specs["correction"].needs
    assert set(specs["registration"].gives) == {"clouds", "registrations", "pinhole_views"}


def test_a_declaration_with_an_unknown_field_fails_at_registration() -> None:
    with pytest.raises(
        StageContractError, match=r"stage 'test_typo' needs \['cloudz'\]: not a field"
    ):
        register_stage("test_typo", needs=("cloudz",))
    with pytest.raises(
        StageContractError, match=r"stage 'test_gives' gives \['cube'\]: not a field of StageData"
    ):
        register_stage("test_gives", gives=("cube",))  # an input is not something a stage gives
    assert "test_typo" not in stage_specs()


def test_unknown_and_failing_stages_are_recorded_and_the_rest_run(tmp_path: Path) -> None:
    @register_stage("test_ok")
    def ok(inputs: CaptureInputs, products: Products) -> None:
        products.metrics["ok"] = True

    @register_stage("test_boom")
    def boom(inputs: CaptureInputs, products: Products) -> None:
        raise RuntimeError("lamp spectrum missing")

    products = run_pipeline(_inputs(), tmp_path, ["test_boom", "no_such_stage", "test_ok"])
    assert products.stages_run == ["test_ok"] and products.metrics["ok"] is True
    assert products.errors["test_boom"] == "RuntimeError: lamp spectrum missing"
    assert "unknown stage 'no_such_stage'" in products.errors["no_such_stage"]


def test_missing_needs_are_named_before_the_stage_runs(tmp_path: Path) -> None:
    calls: list[str] = []

    @register_stage("test_needs_cube", needs=("depth", "cube"))
    def needs_cube(inputs: CaptureInputs, products: Products) -> None:
        calls.append("needs_cube")

    @register_stage("test_needs_clouds", needs=("clouds",), gives=("traits",))
    def needs_clouds(inputs: CaptureInputs, products: Products) -> None:
        calls.append("needs_clouds")
        products.data.traits = [[]]

    products = run_pipeline(
        _inputs(cube=np.zeros((0, 4, 3))), tmp_path, ["test_needs_cube", "test_needs_clouds"]
    )
    assert calls == []  # neither ran
    assert products.errors["test_needs_cube"] == (
        "stage 'test_needs_cube' needs 'depth' (a depth frame; not in this "
        "capture); 'cube' (hyperspectral lines; not in this capture)"
    )
    err = products.errors["test_needs_clouds"]
    assert err.startswith("stage 'test_needs_clouds' needs 'clouds' (point clouds; given by ")
    assert "fusion" in err and "registration" in err and "which must run before it" in err
    # a giver that ran and failed is named as the reason
    products = run_pipeline(_inputs(), tmp_path, ["fusion", "test_needs_clouds"])
    assert "fusion failed" in products.errors["test_needs_clouds"] and calls == []
    # the check lets the stage run once an earlier stage gave its need
    products = Products(tmp_path)
    products.data.clouds = [
        SpectralCloud(np.zeros((1, 3)), np.zeros((1, 2), np.float32), np.array([1.0, 2.0]))
    ]
    assert missing_needs(stage_specs()["test_needs_clouds"], _inputs(), products) is None


def test_a_stage_of_the_other_family_is_refused(tmp_path: Path) -> None:
    products = run_pipeline(_inputs(), tmp_path, ["multiview"])
    assert products.errors["multiview"] == (
        "stage 'multiview' is for the snapshot station; capture cap-1 is from a pushbroom station"
    )


def test_a_stage_that_does_not_give_what_it_declares_fails(tmp_path: Path) -> None:
    @register_stage("test_lazy", gives=("clouds",))
    def lazy(inputs: CaptureInputs, products: Products) -> None:
        pass

    products = run_pipeline(_inputs(), tmp_path, ["test_lazy"])
    assert (
        products.errors["test_lazy"]
        == "stage 'test_lazy' declares it gives ['clouds'] but left none"
    )
    assert products.stages_run == []


def test_plan_problems_check_the_order_before_any_capture() -> None:
    assert plan_problems(["preview", "fusion", "correction", "traits"], "pushbroom") == []
    assert (
        plan_problems(["preview", "registration", "correction", "multiview", "traits"], "snapshot")
        == []
    )
    (p,) = plan_problems(["traits", "fusion"], "pushbroom")
    assert p.startswith(
        "stage 'traits' needs 'clouds' (point clouds), which no stage before it gives (given by: "
    )
    assert plan_problems(["registration"], "pushbroom") == [
        "stage 'registration' is for the snapshot station, not 'pushbroom'"
    ]
    assert plan_problems(["fusoin"])[0].startswith("unknown stage 'fusoin'")
