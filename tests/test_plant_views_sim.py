"""One plant per snapshot capture, on the simulator: three leaves seen from three holder angles,
registered, merged and measured by the stages, come out as three leaves with the plant's area,
not three views' worth of leaves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

CONFIG = Path(__file__).parent / "configs" / "plant_views_snapshot.yaml"
ANGLES = (0.0, 120.0, 240.0)


def three_leaves():
    """Three blades apart from one another (no stem: per-view segmentation is not under test
    here), around the holder axis at three heights."""
    from drivers.geometry import Pose
    from drivers.sim.scene import CLOTH, LEAF, Scene, SceneObject, leaf_mesh, plane_mesh

    scene = Scene()
    scene.add(SceneObject("platform", *plane_mesh(-700, -700, 700, 700, 0.0), CLOTH))
    for k, (az, z, incl, length, width) in enumerate(
        [
            (10.0, 95.0, 15.0, 110.0, 55.0),
            (130.0, 75.0, 25.0, 100.0, 50.0),
            (250.0, 110.0, 20.0, 95.0, 48.0),
        ]
    ):
        lv, lt = leaf_mesh(length, width, 3.0)
        pose = Pose.from_euler_deg((0.0, 0.0, z), (0.0, -incl, az), order="xyz")
        scene.add(
            SceneObject(
                f"leaf{k}",
                pose.apply(lv + np.array([25.0, 0.0, 0.0])),
                lt,
                LEAF,
                leaf_id=k,
                is_plant=True,
            )
        )
    return scene


@pytest.mark.slow
@pytest.mark.timeout(900)  # ~1 min on a quiet machine; 3 views rendered and registered
def test_snapshot_capture_gives_one_plant(tmp_path):
    from drivers.sim.pairs import simulate_pair
    from drivers.sim.truth import station_truth
    from drivers.sim.world import SimWorld
    from plantfuse_station.config import load_station
    from plantfuse_station.stages.pipeline import (
        CaptureInputs,
        SnapshotView,
        StationCalibration,
        run_pipeline,
    )

    cfg = load_station(CONFIG)
    world = SimWorld.from_config(cfg)
    world.set_scene(three_leaves())
    truth = world.scene.leaf_truth()
    pairs = [simulate_pair(world, a, seed=i) for i, a in enumerate(ANGLES)]
    pose = station_truth(cfg).depth_pose  # test-only: stands in for a calibrated RGB-D pose
    inputs = CaptureInputs(
        "cap-plant",
        cfg,
        StationCalibration({"rgbd_to_station": pose.to_dict()}),
        "snapshot",
        views=[SnapshotView(p.angle_deg, p.rgbd, p.spectral) for p in pairs],
        plant_id="p",
    )
    products = run_pipeline(inputs, tmp_path, ["registration", "multiview", "traits"])
    assert products.errors == {}, products.errors
    plant = products.metrics["plant"]
    true_area = sum(t["area_cm2"] for t in truth)
    doc = json.loads((tmp_path / "traits.json").read_text())
    views = [
        json.loads((tmp_path / "diagnostics" / f"traits_view{k}.json").read_text())
        for k in range(3)
    ]
    per_view_sum = sum(leaf["area_cm2"] for v in views for leaf in v["leaves"])
    print(
        plant,
        [round(t["area_cm2"], 1) for t in truth],
        [round(f["area_cm2"], 1) for f in doc["leaves"]],
        per_view_sum,
    )
    assert products.metrics["leaf_count"] == plant["leaf_count"] == len(doc["leaves"]) == 3
    assert sum(len(v["leaves"]) for v in views) > 3  # the views' tables count leaves several times
    assert per_view_sum > 1.8 * true_area  # ... and their sum is no plant's area
    assert plant["plant_area_cm2"] == pytest.approx(true_area, rel=0.15)
    assert products.metrics["plant_area_cm2"] == pytest.approx(plant["plant_area_cm2"])
    assert doc["meta"]["frame"] == "holder" and doc["meta"]["views"] == 3
    # every true leaf is one physical leaf: its centroid (holder frame = the platform at angle 0)
    for t in truth:
        d = [
            np.linalg.norm(
                np.asarray([f["centroid_x_mm"], f["centroid_y_mm"], f["centroid_z_mm"]])
                - t["centroid_mm"]
            )
            for f in doc["leaves"]
        ]
        assert min(d) < 15.0, (t, d)
        f = doc["leaves"][int(np.argmin(d))]
        assert f["area_cm2"] == pytest.approx(t["area_cm2"], rel=0.2)
        assert abs(f["inclination_deg"] - t["inclination_deg"]) < 5.0
    assert all(len(lv["views"]) >= 2 for lv in doc["meta"]["leaf_views"])
    # each view's points carry the physical id; the view's own labels are kept beside it
    for c in products.data.clouds:
        assert set(np.unique(c.attributes["leaf_id"])) <= {-1, 0, 1, 2}
        assert "view_leaf_id" in c.attributes
