"""``plantfuse calibrate lamps`` on a pushbroom station (issue 15, part 4): each lamp alone, a
recorded scan of the hemisphere rig per rig position, the hemispheres from the ToF depth, read
through a gauge calibration fitted from data (never the sim's poses), the lamps within the
issue's 10 mm of the sim's truth with its realistic mounting errors on; no hemisphere is a clear
error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.lamps import Sphere
from calibration.pushbroom_lamps import cap_points, pushbroom_sphere_samples
from conftest import TEST_CONFIGS
from drivers.sim.configure import with_simulation
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture
from drivers.sim.scene import white_panel_scene
from drivers.sim.truth import station_truth
from plantfuse_station.cli import main
from plantfuse_station.commands.calibrate import calibrate_inputs
from plantfuse_station.config import load_station, load_yaml
from plantfuse_station.geometry import geometry_from_config, load_geometry, write_geometry
from sim_truth import truth_calibration

CONFIG = TEST_CONFIGS / "lamps_pushbroom.yaml"


@pytest.fixture(scope="module")
def station_dir(tmp_path_factory) -> Path:
    """The test station with a gauge calibration fitted from a simulated gauge scan and the tape
    geometry file, in a folder of its own."""
    import yaml

    d = tmp_path_factory.mktemp("lamps-pushbroom")
    cfg = load_station(CONFIG)
    gcfg = with_simulation(cfg, scene="gauge")
    gauge_fit = calibrate_inputs(simulate_gauge_capture(gcfg), gcfg)
    gauge_fit.calibration.save(d / "calibration.json")
    data = load_yaml(CONFIG)
    data["processing"]["calibration"] = str(d / "calibration.json")
    data["storage"]["output_dir"] = str(d / "captures")
    (d / "station.yaml").write_text(yaml.safe_dump(data))
    write_geometry(geometry_from_config(cfg), d / f"{cfg.station_id}.geometry.yaml")
    return d


def test_pushbroom_lamps_from_hemisphere_scans_within_10_mm(station_dir, capsys) -> None:
    """Measured (4 rig positions, 3 depth frames, 4 bands): west 5.0 mm, east 1.8 mm off the
    truth; the tape is 8.9 and 7.3 mm off."""
    rc = main(
        ["calibrate", "lamps", "--config", str(station_dir / "station.yaml"), "--depth-frames", "3"]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    cfg = load_station(station_dir / "station.yaml")
    geo = load_geometry(station_dir / f"{cfg.station_id}.geometry.yaml", cfg.station_id)
    truth = station_truth(cfg)  # the scorer's truth
    assert [lamp.name for lamp in geo.lamps] == [lc.name for lc in cfg.devices.lights]
    for lamp, lc in zip(geo.lamps, cfg.devices.lights):
        err = float(np.linalg.norm(np.asarray(lamp.position_mm) - truth.lamps[lamp.name]))
        tape = float(np.linalg.norm(np.asarray(lc.position_mm) - truth.lamps[lamp.name]))
        assert err < 10.0, (lamp.name, err, tape)
        assert err < tape, (lamp.name, err, tape)  # better than the tape
        assert lamp.provenance is not None and "pushbroom" in lamp.provenance["method"]
        assert lamp.provenance["fit"]["rms_relative"] < 0.05


def test_no_hemisphere_is_a_clear_error(station_dir, capsys, monkeypatch) -> None:
    """A rig with no references on it (a flat panel): no hemisphere in the depth, the command says
    so and leaves the geometry file alone."""
    import plantfuse_station.acquisition.station as station_module

    class EmptyRig:
        positions = 1

        def __init__(self, station) -> None:
            self.world = station.world

        async def move_to(self, index: int) -> dict:
            self.world.set_scene(white_panel_scene((150.0, 120.0, 0.0), size_mm=400.0))
            return {"index": index}

    monkeypatch.setattr(station_module, "simulated_reference_rig", EmptyRig)
    gpath = station_dir / "lamps-pushbroom.geometry.yaml"
    before = gpath.read_text()
    rc = main(
        [
            "calibrate",
            "lamps",
            "--config",
            str(station_dir / "station.yaml"),
            "--positions",
            "0",
            "--depth-frames",
            "1",
            "--bands",
            "1",
        ]
    )
    assert rc == 1
    assert (
        "no hemisphere of 100 mm found in the depth image at any rig position"
        in capsys.readouterr().err
    )
    assert gpath.read_text() == before


def test_samples_on_synthetic_scan_recover_the_lamp() -> None:
    """Noise-free check of the projection and frames: a synthetic scan rendered through the
    truth calibration by the same Lambertian model; the samples' shading fits back the lamp."""
    from calibration.lamps import fit_lamp

    cfg = with_simulation(load_station(CONFIG), ideal=True)
    cal = truth_calibration(cfg)
    dps = cal.depth_pose_station
    lamp = np.array([-40.0, 10.0, 500.0])
    centres_platform = [
        np.array([95.0, 60.0, 0.0]),
        np.array([210.0, 60.0, 0.0]),
        np.array([150.0, 160.0, 20.0]),
    ]
    pd = 126.0
    spheres = [
        Sphere(
            dps.inverse().apply((c - [0.0, pd, 0.0])[None])[0],
            50.0,
            0.0,
            0,
            dps.rotation.T @ np.array([0.0, 0.0, 1.0]),
        )
        for c in centres_platform
    ]
    lines = np.arange(20.0, 234.0, 1.0)
    # render: dense cap points (those facing the line camera) averaged in their nearest line and pixel
    acc = np.zeros((len(lines), cfg.devices.line_camera.pixels))
    cnt = np.zeros(acc.shape)
    for s in spheres:
        p, n = cap_points(s, 0.25, 5.0)
        p_star, v, _ = cal.project(p, pd)
        u = cal.u_from_positions(p_star, lines)
        p_img = dps.apply(p) - (p_star - pd)[:, None] * [0.0, 1.0, 0.0]
        ns = n @ dps.rotation.T
        vec = lamp - p_img
        shade = np.clip(np.einsum("ij,ij->i", ns, vec), 0, None) / np.linalg.norm(vec, axis=1) ** 3
        facing = (
            np.einsum("ij,ij->i", ns, cal.camera_pose_station.translation - p_img) > 0
        )  # the far side is hidden
        ok = facing & np.isfinite(u) & np.isfinite(v) & (v >= 0) & (v < acc.shape[1] - 0.5)
        idx = (np.rint(u[ok]).astype(int), np.rint(v[ok]).astype(int))
        np.add.at(acc, idx, 1e6 * shade[ok])
        np.add.at(cnt, idx, 1.0)
    img = np.where(
        cnt > 0, acc / np.maximum(cnt, 1.0), np.nan
    )  # each pixel: the mean of the points in it
    samples = [
        pushbroom_sphere_samples(
            img, lines, cal, pd, spheres, 0, step_mm=2.0, min_elevation_deg=15.0
        )
    ]
    assert len(samples[0].intensity) > 1000
    fit = fit_lamp(samples, lamp + [15.0, -10.0, 20.0])
    assert float(np.linalg.norm(fit.position - lamp)) < 1.0, fit.position  # measured 0.28 mm
