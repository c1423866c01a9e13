"""Merged fusion of several heads: the better view's spectrum where heads see the same surface,
per-point provenance (``head``, ``shared``), the head-to-head disagreement on shared surface; and
the fusion stage on a two-head capture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from processing.cloud import SpectralCloud
from processing.heads_merge import merge_heads, view_quality

TINY = Path(__file__).resolve().parent / "configs" / "heads_tiny.yaml"


def plane_cloud(normal, camera, value: float, offset_mm: float = 0.0, step: float = 2.0):
    """A 60 x 60 mm patch through the origin with unit ``normal`` (points shifted by ``offset_mm``
    along it), seen by a spectral camera at ``camera``; every spectrum ``value``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    g = np.arange(-30, 30.01, step)
    a, b = np.meshgrid(g, g)
    pts = a.reshape(-1, 1) * u + b.reshape(-1, 1) * w + offset_mm * n
    spectra = np.full((len(pts), 4), value, np.float32)
    cloud = SpectralCloud(
        pts,
        spectra,
        np.array([500.0, 600.0, 700.0, 800.0]),
        view_origin_mm=np.asarray(camera) - pts,
    )
    return cloud, np.broadcast_to(n, pts.shape).copy()


TOP_CAM = np.array([0.0, 0.0, 700.0])
SIDE_CAM = np.array([500.0, 0.0, 500.0])


def test_a_level_surface_keeps_the_top_heads_spectrum() -> None:
    top, nt = plane_cloud([0, 0, 1], TOP_CAM, 1.0)
    side, ns = plane_cloud([0, 0, 1], SIDE_CAM, 2.0, offset_mm=0.3, step=2.1)
    m = merge_heads([top, side], ["top", "side"], [nt, ns], [10.0, 10.0])
    assert m.spectrum_from["top"] == len(top)  # every top point kept
    assert m.spectrum_from["side"] < 0.2 * len(side)  # the side's view of it replaced
    assert m.dropped_points > 0.8 * len(side)
    head = m.cloud.attributes["head"]
    assert set(np.unique(head)) <= {0, 1}
    assert np.all(m.cloud.spectra[head == 0] == 1.0)
    assert m.cloud.attributes["shared"][head == 0].mean() > 0.8
    d = m.disagreement_mm["top/side"]
    assert d["median_mm"] == pytest.approx(0.3, abs=0.02) and d["n"] > 500


def test_a_surface_facing_the_side_keeps_the_side_heads_spectrum() -> None:
    facing = SIDE_CAM / np.linalg.norm(SIDE_CAM)  # the patch faces the side camera
    top, nt = plane_cloud(facing, TOP_CAM, 1.0)
    side, ns = plane_cloud(facing, SIDE_CAM, 2.0)
    m = merge_heads([top, side], ["top", "side"], [nt, ns], [10.0, 10.0])
    assert m.spectrum_from["side"] == len(side)
    assert m.spectrum_from["top"] == 0
    assert np.all(m.cloud.spectra == 2.0)


def test_the_two_faces_of_a_leaf_are_not_one_surface() -> None:
    top, nt = plane_cloud([0, 0, 1], TOP_CAM, 1.0)
    under, nu = plane_cloud([0, 0, -1], np.array([0.0, 0.0, -700.0]), 2.0, offset_mm=0.5)
    m = merge_heads([top, under], ["top", "under"], [nt, nu], [10.0, 10.0])
    assert m.dropped_points == 0 and m.shared_points == 0
    assert len(m.cloud) == len(top) + len(under)


def test_a_flagged_spectrum_loses_and_stage_positions_are_aligned() -> None:
    top, nt = plane_cloud([0, 0, 1], TOP_CAM, 1.0)
    top.spectra[:, 2] = np.nan  # every top spectrum flagged
    side, ns = plane_cloud([0, 0, 1], SIDE_CAM, 2.0)
    # the side head's depth frame was taken 5 mm further along: its points sit 5 mm back in Y
    side.points_mm = side.points_mm - [0.0, 5.0, 0.0]
    m = merge_heads([top, side], ["top", "side"], [nt, ns], [10.0, 15.0])
    assert m.spectrum_from["side"] == len(side)
    q = view_quality(nt, top.view_origin_mm, top.spectra, 700.0)
    assert np.all(q == -1.0)


def test_merge_refuses_mismatched_inputs() -> None:
    top, nt = plane_cloud([0, 0, 1], TOP_CAM, 1.0)
    with pytest.raises(ValueError, match="one cloud, name, normals"):
        merge_heads([top], ["top", "side"], [nt], [0.0])


@pytest.fixture(scope="module")
def fused_two_heads(tmp_path_factory):
    """The fusion stage on a tiny two-head capture, calibrated with each head's truth (a
    ceiling: the calibration is exact)."""
    from calibration.gauge_heads import HeadsCalibration
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.config import load_station
    from plantfuse_station.recordings.replay import load_capture
    from plantfuse_station.stages.contracts import Products, StationCalibration
    from plantfuse_station.stages.fusion import fusion_stage
    from sim_truth import truth_calibration

    cfg = load_station(TINY)
    d = cfg.model_dump()
    d["capture"].update(scan_start_mm=60.0, scan_end_mm=180.0, scan_speed_mm_s=42.0)
    from plantfuse_station.config import parse_station

    cfg = parse_station(d, str(TINY))
    tmp = tmp_path_factory.mktemp("fuse")
    r = capture_once(cfg, "p1", tmp, process=False)
    assert r.outcome.outcome == "completed", r.outcome.reason
    inputs = load_capture(r.mcap_path)
    cals = {n: truth_calibration(cfg.for_head(n)) for n in cfg.head_names()}
    inputs.calibration = StationCalibration(HeadsCalibration(cals).to_dict(), "test")
    inputs.options.export_cube = False
    products = Products(tmp / "products")
    products.out_dir.mkdir()
    fusion_stage(inputs, products)
    return cfg, inputs, products


def test_fusion_stage_merges_both_heads_with_provenance(fused_two_heads) -> None:
    cfg, inputs, products = fused_two_heads
    assert list(inputs.heads) == ["side"]
    data = products.data
    assert data.clouds is not None and len(data.clouds) == 1  # the primary head's, as today
    assert set(data.head_clouds) == {"top", "side"}
    m = data.merged_cloud
    assert m is not None and m.frame == "station"
    head = m.attributes["head"]
    met = products.metrics
    assert met["fusion_heads"] == ["top", "side"]
    assert met["fusion_merged_points"] == len(m)
    # both heads contribute; some surface is seen by both
    assert met["fusion_merged_spectrum_from"]["top"] > 0
    assert met["fusion_merged_spectrum_from"]["side"] > 0
    assert (head == 1).sum() == met["fusion_merged_spectrum_from"]["side"]
    assert met["fusion_merged_shared_points"] > 0
    dis = met["fusion_head_disagreement_mm"]["top/side"]
    assert dis["n"] > 0 and dis["median_mm"] < 3.0
    for f in ("merged_cloud_ply", "cloud_side_ply"):
        assert products.files[f].exists()
    from plyfile import PlyData

    ply = PlyData.read(str(products.files["merged_cloud_ply"]))
    names = ply["vertex"].data.dtype.names
    assert any("head" in n for n in names) and any("shared" in n for n in names)
    assert len(ply["vertex"].data) == len(m)
