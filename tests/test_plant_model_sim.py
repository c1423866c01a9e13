"""The plant model's faithfulness on simulated captures, scored against the simulator's truth
(a scorer: product code never reads it): each true leaf's mesh area against its known area, and
no face joining two true leaves. Pushbroom: the small fusion station's capture through the
fusion, traits and model stages. Snapshot: three leaves seen from three holder angles, merged
and meshed by ball pivoting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusion_sim import cached_capture
from plantfuse_station.stages.pipeline import run_pipeline


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    u, count = np.unique(e, axis=0, return_counts=True)
    return u[count == 1]


def test_pushbroom_model_leaf_areas_match_the_true_leaves_and_no_face_bridges_two(
    tmp_path,
) -> None:
    cap = cached_capture("fusion_small.yaml")
    products = run_pipeline(cap.inputs, tmp_path, ["fusion", "traits", "model"])
    assert products.errors == {}, products.errors
    for key in ("plant_model_ply", "plant_model_ply_bands", "plant_model_glb"):
        assert products.files[key].exists(), key
    model = products.data.model
    (cloud,) = products.data.clouds
    m = products.metrics["plant_model"]
    assert m["vertices"] == len(model) and m["faces"] == len(model.faces) > 1000
    assert m["heads"] == [0] and m["method"] == "depth lattice"
    # the truth behind each vertex: the noise-free depth render's leaf at its pixel
    gi = cloud.grid_index[model.source_index]
    true_leaf = cap.clean_depth["leaf_id"][gi[:, 0], gi[:, 1]]
    t = true_leaf[model.faces]
    on_leaves = (t >= 0).all(1)
    assert int(((t[:, 0] != t[:, 1]) | (t[:, 1] != t[:, 2]))[on_leaves].sum()) == 0
    area = model.face_areas_mm2()
    edges = _boundary_edges(model.faces)
    length = np.linalg.norm(model.vertices_mm[edges[:, 0]] - model.vertices_mm[edges[:, 1]], axis=1)
    centre = cloud.depth_pose_station.translation
    footprint = (
        np.linalg.norm(model.vertices_mm[edges].mean(1) - centre, axis=1)
        / cloud.depth_intrinsics.fx
    )
    for leaf in cap.leaf_truth:
        k = leaf["leaf_id"]
        truth = leaf["area_cm2"] * 100.0
        mesh = float(area[(t == k).all(1)].sum())
        # a mesh through the pixel centres leaves out half a pixel around the rim
        rim = float((length * footprint / 2)[(true_leaf[edges] == k).all(1)].sum())
        print(k, truth, mesh, mesh + rim)
        assert 0.85 * truth < mesh < truth, (k, mesh, truth)
        assert mesh + rim == pytest.approx(truth, rel=0.04), (k, mesh, rim, truth)
    # the model's leaves are the traits stage's: the same leaf ids
    traits = json.loads(products.files["traits_json"].read_text())
    assert set(m["leaf_area_cm2"]) == {str(lf["leaf_id"]) for lf in traits["leaves"]}


@pytest.mark.timeout(900)
def test_snapshot_model_of_the_merged_views_keeps_the_leaves_apart(tmp_path) -> None:
    from scipy.spatial import cKDTree

    from drivers.sim.pairs import simulate_pair
    from drivers.sim.truth import station_truth
    from drivers.sim.world import SimWorld
    from plantfuse_station.config import load_station
    from plantfuse_station.stages.pipeline import CaptureInputs, SnapshotView, StationCalibration
    from test_plant_views_sim import ANGLES, CONFIG, three_leaves

    cfg = load_station(CONFIG)
    world = SimWorld.from_config(cfg)
    scene = three_leaves()
    world.set_scene(scene)
    truth = world.scene.leaf_truth()
    pairs = [simulate_pair(world, a, seed=i) for i, a in enumerate(ANGLES)]
    pose = station_truth(cfg).depth_pose  # test-only: stands in for a calibrated RGB-D pose
    inputs = CaptureInputs(
        "cap-model",
        cfg,
        StationCalibration({"rgbd_to_station": pose.to_dict()}),
        "snapshot",
        views=[SnapshotView(p.angle_deg, p.rgbd, p.spectral) for p in pairs],
        plant_id="p",
    )
    products = run_pipeline(inputs, tmp_path, ["registration", "multiview", "traits", "model"])
    assert products.errors == {}, products.errors
    model = products.data.model
    m = products.metrics["plant_model"]
    assert m["method"] == "ball pivoting" and model.frame == "holder"
    assert set(np.unique(model.view)) <= {0, 1, 2} and len(np.unique(model.view)) == 3
    assert "views" in model.extra  # how many views merged into each vertex
    # truth per vertex: the nearest true leaf surface (holder frame = platform frame at 0 deg)
    leaves = scene.leaves()
    pts = np.concatenate([o.vertices for o in leaves])
    ids = np.concatenate([np.full(len(o.vertices), o.leaf_id) for o in leaves])
    d, i = cKDTree(pts).query(model.vertices_mm)
    true_leaf = np.where(d < 6.0, ids[i], -1)
    t = true_leaf[model.faces]
    on = (t >= 0).all(1)
    assert int(((t[:, 0] != t[:, 1]) | (t[:, 1] != t[:, 2]))[on].sum()) == 0
    area = model.face_areas_mm2()
    ratio = {
        leaf["leaf_id"]: float(area[(t == leaf["leaf_id"]).all(1)].sum()) / (leaf["area_cm2"] * 100)
        for leaf in truth
    }
    print("mesh area / true area per leaf", ratio)
    # ball pivoting leaves holes where the merged points are sparse: the mesh reads low, never high
    assert all(0.80 < r < 1.02 for r in ratio.values()), ratio
