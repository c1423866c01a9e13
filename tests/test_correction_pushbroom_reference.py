"""Pushbroom reference capture: every rig position is a recorded scan, replayed and fused with
the calibration into training samples; the model trained on them predicts held-out positions."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.reference_model import train_reference_model
from conftest import TEST_CONFIGS
from drivers.sim.timeloop import run
from plantfuse_station.config import load_station
from processing.lightfield import feature_names
from plantfuse_station.geometry import geometry_from_config
from drivers.sim.reference_rig import SimReferenceRig
from plantfuse_station.acquisition.reference_capture import capture_pushbroom_references
from plantfuse_station.acquisition.station import build_station
from sim_truth import truth_calibration


@pytest.fixture(scope="module")
def reference_set(tmp_path_factory):
    cfg = load_station(TEST_CONFIGS / "fusion_small.yaml")
    cfg = cfg.model_copy(update={"capture": cfg.capture.model_copy(update={"depth_frames": 3})})
    station = build_station(cfg)
    world = station.world
    work = tmp_path_factory.mktemp("refs")

    async def go():
        await station.connect()
        try:
            return await capture_pushbroom_references(
                station,
                geometry_from_config(cfg),
                SimReferenceRig(world),
                truth_calibration(cfg),
                positions=[0, 9, 17, 26, 34, 43, 51, 60],
                work_dir=work,
                keep_captures=True,
            )
        finally:
            await station.make_safe()
            await station.close()

    ds, report = run(go())
    return cfg, world, work, ds, report


def test_every_rig_position_is_a_recorded_scan_turned_into_samples(reference_set) -> None:
    cfg, world, work, ds, report = reference_set
    assert sorted(p.name.split("_")[1] for p in work.glob("*.mcap")) == [
        f"reference-{k:02d}" for k in (0, 9, 17, 26, 34, 43, 51, 60)
    ]
    assert len(report.positions) == 8
    assert all(p["samples"] > 200 for p in report.positions), report.positions
    assert ds.rate.shape == (len(ds), cfg.devices.line_camera.bands.count)
    assert ds.names == feature_names(
        n_lamps=2
    )  # d_p, theta_p, theta per lamp with d_v, theta_v, x, y, z
    assert np.isfinite(ds.features).all() and (ds.rate > 0).mean() > 0.99
    # the dark level is measured with the lamps off: the sim's dark offset
    assert np.allclose(ds.dark_dn, cfg.devices.line_camera.dark_dn, atol=2.0)
    # the station is left safe
    assert not any(lamp.on for lamp in world.lamps.values())


def test_reference_model_predicts_held_out_positions(reference_set) -> None:
    cfg, _, _, ds, _ = reference_set
    model = train_reference_model(ds, station_id=cfg.station_id, max_epochs=120, lr=1e-2, seed=0)
    assert model.metrics["split"] == "rig position"
    assert model.r2 > 0.95, model.metrics["test"]
