"""Light-field correction end to end on a small simulated snapshot station (virtual time):
``calibrate-reference`` captures the hemispheres and trains the model, then the ``correction`` and
``multiview`` stages run on plant views through the pipeline."""

import asyncio
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.reference_data import snapshot_cloud
from drivers.sim.render import Hits
from drivers.sim.timeloop import run
from plantfuse_station.config import load_station
from plantfuse_station.geometry import (
    geometry_from_config,
    geometry_path,
    load_geometry,
    reference_model_path,
    write_geometry,
)
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    SnapshotView,
    StageOptions,
    run_pipeline,
)
from plantfuse_station.acquisition.reference_capture import depth_average
from plantfuse_station.acquisition.station import build_station
from processing.correction import FLAG_NAMES

CONFIG = Path(__file__).parent / "configs" / "correction_snapshot.yaml"


@pytest.fixture(scope="module")
def station_file(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("corr")
    data = yaml.safe_load(CONFIG.read_text())
    data["processing"]["calibration"] = str(tmp / "cal" / "correction-test-snap.json")
    path = tmp / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_station(path)
    write_geometry(geometry_from_config(cfg), geometry_path(cfg))
    return path


@pytest.fixture(scope="module")
def trained(station_file):
    from plantfuse_station.cli import build_parser

    args = build_parser().parse_args(
        ["calibrate", "reference", "--config", str(station_file), "--epochs", "120"]
    )
    assert args.func(args) == 0
    cfg = load_station(station_file)
    return cfg, reference_model_path(cfg)


def test_reference_model_saved_beside_calibration(trained):
    cfg, path = trained
    assert path.exists() and path.with_suffix(".pt").exists() and path.with_suffix(".npz").exists()
    import json

    meta = json.loads(path.read_text())
    assert meta["station_id"] == cfg.station_id
    assert meta["metrics"]["split"] == "rig position"
    assert len(meta["metrics"]["test"]["r2_per_band"]) == 5
    assert (
        meta["metrics"]["test"]["r2_mean"] > 0.85
    )  # small, fast test set; the benchmark runs full size
    assert len(meta["dark_dn"]) == 5 and 10 < meta["dark_dn"][0] < 25  # measured with the lamps off


def test_missing_geometry_file_is_a_clear_error(station_file, tmp_path, capsys):
    from plantfuse_station.cli import build_parser

    args = build_parser().parse_args(
        [
            "calibrate",
            "reference",
            "--config",
            str(station_file),
            "--geometry",
            str(tmp_path / "no.yaml"),
        ]
    )
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "no such geometry file" in err and "no.yaml" in err
    assert "python -m plantfuse_station.geometry" in err  # the command that makes it


def capture_views(cfg, angles):
    station = build_station(cfg)
    world = station.world
    geo = load_geometry(geometry_path(cfg), cfg.station_id)

    async def go():
        await station.connect()
        out = []
        try:
            for light in station.lights:
                await light.set_on(True)
            for k, a in enumerate(angles):
                await station.rotation.rotate_to(a)
                depth, dintr = await depth_average(station, 1)
                frame = await station.snapshot_camera.capture(
                    cfg.devices.snapshot_camera.integration_ms
                )
                t = asyncio.get_running_loop().time()
                truth = world.depth_render(station.depth.pose, dintr, t)
                c = snapshot_cloud(
                    depth,
                    dintr,
                    geo.depth_pose(),
                    frame.cube,
                    frame.intrinsics,
                    geo.spectral_pose(),
                    view_id=k,
                    wavelengths_nm=frame.wavelengths_nm,
                )
                r, cc = c.grid_index.T
                obj = truth["object"][r, cc]
                hits = Hits(
                    obj >= 0,
                    np.zeros(len(obj)),
                    truth["point_platform"][r, cc],
                    np.zeros((len(obj), 3)),
                    obj,
                )
                c.plant_mask = truth["plant_mask"][r, cc]
                c.attributes["truth"] = world.raycaster.albedo_at(hits, frame.wavelengths_nm)
                c.integration_ms = frame.exposure_ms
                from drivers.base import DepthFrame

                out.append((SnapshotView(a, DepthFrame(depth, dintr, 0), frame), c))
        finally:
            await station.close()
        return out

    return run(go())


def test_correction_and_multiview_stages(trained, tmp_path):
    cfg, model_path = trained
    views = capture_views(cfg, [0.0, 30.0])
    # this small test station's depth lattice is coarse (4 mm pixels): one pixel of edge margin, not two, 5 x 5
    # normal windows, and no normal-fit flag (a window on its curved leaves deviates from a plane by more than
    # the flag's floor; the flag is tested in test_correction_normals)
    inputs = CaptureInputs(
        "c1",
        cfg,
        None,
        "snapshot",
        views=[v for v, _ in views],
        options=StageOptions(edge_radius_px=1, normal_window=5, normal_residual_factor=None),
    )
    from plantfuse_station.stages.pipeline import Products, available_stages

    assert {"correction", "multiview"} <= set(available_stages())
    clouds = [c for _, c in views]
    products = Products(tmp_path / "out")
    products.data.clouds = clouds
    registry = available_stages()
    registry["correction"](inputs, products)
    registry["multiview"](inputs, products)
    out = products.data.clouds
    assert all(c.quantity == "reflectance" for c in out)
    assert products.data.clouds_dn is clouds
    errs = []
    for c in out:
        flags = c.reflectance_flags
        assert flags.shape == c.spectra.shape
        leaf = c.plant_mask & ~np.any(flags != 0, 1)
        plant = c.plant_mask
        assert leaf.sum() > 30, (
            str({n: int(np.any(flags[plant] & b, 1).sum()) for b, n in FLAG_NAMES.items()})
            + f" of {plant.sum()}"
        )
        errs.append(np.abs(c.spectra[leaf] - c.attributes["truth"][leaf]))
    assert np.median(np.concatenate(errs)) < 0.08
    m = products.metrics["correction"]
    assert set(FLAG_NAMES.values()) <= set(m["flags"]) and m["views"] == 2
    assert products.metrics["multiview"]["voxels_multi_view"] > 0, str(m["flags"])
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(products.files["reflectance_ply_view0"]))
    assert len(pc.points) == len(out[0])
    assert products.files["correction_quicklook"].stat().st_size > 1000
    assert products.files["multiview_ply"].exists()


def test_pipeline_reports_missing_clouds(trained, tmp_path):
    cfg, _ = trained
    inputs = CaptureInputs("c2", cfg, None, "snapshot")
    products = run_pipeline(inputs, tmp_path / "o", ["correction"])
    assert products.errors["correction"] == (
        "stage 'correction' needs 'clouds' (point clouds; given by fusion or "
        "registration, which must run before it)"
    )
