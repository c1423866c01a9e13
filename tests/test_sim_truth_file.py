"""``plantfuse sim truth CAPTURE.mcap --out DIR`` on a small simulated capture: the documented
format (docs/simulation.md), read back by ``drivers.sim.truth_file.read_truth``; the meshes are
checked with Open3D (a ruler we did not make) against the areas, normals and centroids the file
states, and the station geometry against the simulator's own truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.configure import with_simulation
from drivers.sim.leaf_optics import parse_name
from drivers.sim.plants import draw_plant, plant_seed
from drivers.sim.truth import station_truth
from drivers.sim.truth_file import FORMAT, VERSION, read_truth
from plantfuse_station.cli import main as cli_main
from plantfuse_station.config import load_station
from plantfuse_station.exit_codes import Exit

CONFIGS = Path(__file__).parent / "configs"
PLANT = "truth-plant-3"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from plantfuse_station.acquisition.capture import capture_once

    cfg = with_simulation(load_station(CONFIGS / "faults_pushbroom.yaml"), plants="per_id")
    root = tmp_path_factory.mktemp("truth")
    res = capture_once(cfg, PLANT, root, process=False, virtual=True)
    assert res.outcome.outcome == "completed"
    return cfg, Path(res.mcap_path)


def test_the_truth_file_of_a_generated_plant(capture, tmp_path, capsys) -> None:
    import open3d as o3d

    cfg, mcap = capture
    out = tmp_path / "truth"
    assert cli_main(["sim", "truth", str(mcap), "--out", str(out)]) == Exit.OK
    assert "leaves" in capsys.readouterr().out
    raw = json.loads((out / "truth.json").read_text())
    assert raw["format"] == FORMAT and raw["version"] == VERSION and raw["plant_id"] == PLANT
    assert raw["units"] == {"length": "mm", "area": "cm2", "angle": "deg"}
    truth = read_truth(out)
    drawn = draw_plant(plant_seed(cfg.simulation.seed, PLANT))
    assert len(truth.leaves) == len(drawn.leaves) == raw["plant"]["leaf_count"] > 0
    depth_events = [json.loads(m.data) for t, m in _events(mcap)]
    p = [e["stage_position_mm"] for e in depth_events if e.get("event") == "depth_done"][-1]
    assert truth.carrier[0]["stage_position_mm"] == p
    total = 0.0
    for leaf, d in zip(truth.leaves, drawn.leaves):
        v, t = leaf.mesh()
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t.astype(np.int32))
        )
        area = mesh.get_surface_area() / 100.0
        assert abs(area - leaf.area_cm2) < 1e-4 * leaf.area_cm2  # float32 vertices
        total += leaf.area_cm2
        # the plane and inclination recomputed from the mesh's own triangles
        tri = v[t]
        a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        c = tri.mean(1)
        centroid = (c * a[:, None]).sum(0) / a.sum()
        np.testing.assert_allclose(centroid, leaf.centroid_platform_mm, atol=1e-3)
        np.testing.assert_allclose(leaf.centroid_station_mm, centroid - [0.0, p, 0.0], atol=1e-3)
        n = np.linalg.svd((c - centroid) * np.sqrt(a)[:, None], full_matrices=False)[2][-1]
        incl = np.degrees(np.arccos(abs(n[2])))
        assert abs(incl - leaf.inclination_deg) < 0.05
        assert 0 <= leaf.inclination_deg < 90 and abs(np.linalg.norm(leaf.normal) - 1) < 1e-9
        # optics: the drawn PROSPECT-D leaf, its reflectance at the camera's bands
        bio = d.biochemistry
        assert leaf.biochemistry == {
            "n": bio.n,
            "cab_ug_cm2": bio.cab,
            "car_ug_cm2": bio.car,
            "ant_ug_cm2": bio.ant,
            "cw_cm": bio.cw,
            "cm_g_cm2": bio.cm,
        }
        assert parse_name(raw["leaves"][leaf.leaf_id]["spectrum"]) == bio
        assert (
            leaf.reflectance is not None
            and len(leaf.reflectance) == cfg.devices.line_camera.bands.count
        )
        assert np.all((leaf.reflectance > 0) & (leaf.reflectance < 1))
        assert leaf.drawn["length_mm"] == d.length_mm and leaf.drawn["cupping_mm"] == d.cupping_mm
    assert abs(truth.plant_area_cm2 - total) < 1e-9
    # the true station geometry is the simulator's
    st = station_truth(load_station(CONFIGS / "faults_pushbroom.yaml"))
    np.testing.assert_allclose(
        truth.station["depth"]["pose_station"]["matrix"], st.depth_pose.matrix()
    )
    np.testing.assert_allclose(
        truth.station["line_camera"]["pose_station"]["matrix"], st.line_camera_pose.matrix()
    )
    assert truth.station["line_camera"]["focal_length_px"] == st.line_camera_optics.focal_length_px
    assert set(truth.station["lamps_mm"]) == {lc.name for lc in cfg.devices.lights}


def test_a_file_of_another_format_is_refused(tmp_path) -> None:
    (tmp_path / "truth.json").write_text(
        json.dumps({"format": "something.else", "version": "1.0.0"})
    )
    with pytest.raises(ValueError, match="format 'something.else' is not 'plantfuse.sim_truth'"):
        read_truth(tmp_path)
    (tmp_path / "truth.json").write_text(json.dumps({"format": FORMAT, "version": "2.0.0"}))
    with pytest.raises(ValueError, match="version '2.0.0'"):
        read_truth(tmp_path)


def test_bad_paths_are_usage_mistakes(tmp_path, capsys) -> None:
    assert (
        cli_main(["sim", "truth", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")])
        == Exit.USAGE
    )
    assert "no such file" in capsys.readouterr().err


def _events(mcap: Path):
    from plantfuse_station.recordings import schemas
    from plantfuse_station.recordings.replay import iter_messages

    return list(iter_messages(mcap, {schemas.TOPIC_EVENTS}))


def test_the_truth_file_of_a_snapshot_capture(tmp_path, capsys) -> None:
    """A snapshot capture (fixed default plant): one carrier pose per view from the recorded holder
    angles, the snapshot camera's true pose, and the leaves at view 0."""
    from plantfuse_station.acquisition.capture import capture_once

    cfg = load_station(CONFIGS / "faults_snapshot.yaml")
    res = capture_once(cfg, "snap-truth", tmp_path / "cap", process=False, virtual=True)
    assert res.outcome.outcome == "completed"
    out = tmp_path / "truth"
    assert cli_main(["sim", "truth", str(res.mcap_path), "--out", str(out), "--json"]) == Exit.OK
    summary = json.loads(capsys.readouterr().out)
    truth = read_truth(out)
    assert summary["leaf_count"] == len(truth.leaves) == cfg.simulation.plant.leaves
    assert [v["view"] for v in truth.carrier] == list(range(cfg.capture.views))
    angles = [v["holder_angle_deg"] for v in truth.carrier]
    assert angles == sorted(angles) and len(set(angles)) == cfg.capture.views
    st = station_truth(cfg)
    np.testing.assert_allclose(
        truth.station["snapshot_camera"]["pose_station"]["matrix"], st.snapshot_pose.matrix()
    )
    assert truth.station["line_camera"] is None and truth.station["holder_axis_mm"] == [
        0.0,
        0.0,
        0.0,
    ]
    view0 = np.asarray(truth.carrier[0]["platform_to_station"])
    for leaf in truth.leaves:
        expect = view0[:3, :3] @ leaf.centroid_platform_mm + view0[:3, 3]
        np.testing.assert_allclose(leaf.centroid_station_mm, expect, atol=1e-9)
        assert (
            leaf.biochemistry is None and leaf.reflectance is None
        )  # the default plant's fixed material
        assert leaf.drawn is None
    assert len(truth.wavelengths_nm) == cfg.devices.snapshot_camera.bands.count
