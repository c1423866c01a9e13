"""The realism ablation's snapshot rows (benchmarks/realism_snapshot.py, realism_lightfield.py):
the groups' station files, the two modes' pixel mappings and the row assembly, without rendering."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from benchmarks.realism_lightfield import flat_white, mean_or_nan, point_rmse
from benchmarks.realism_snapshot import (
    SNAP_ROWS,
    epe_summary,
    map_corrected,
    map_uncorrected,
    row_figures,
    snapshot_station,
)
from drivers.sim.truth import station_truth
from processing.registration.camera_model import CameraModel


def _row(name: str):
    return next(r for r in SNAP_ROWS if r.name == name)


def _pixels(cfg):
    intr = cfg.devices.depth.intrinsics.to_intrinsics()
    rng = np.random.default_rng(1)
    rows = rng.integers(200, intr.height - 200, 50)
    cols = rng.integers(300, intr.width - 300, 50)
    return rows, cols, rng.uniform(600.0, 900.0, 50)


def _true_uv(cfg, rows, cols, z):
    t = station_truth(cfg)
    x = t.depth_intrinsics.rays_at(cols.astype(float), rows.astype(float)) * z[:, None]
    return t.snapshot_intrinsics.project(t.snapshot_pose.inverse().apply(t.depth_pose.apply(x)))


def test_groups_switch_only_their_imperfections():
    lens = snapshot_station(_row("lens_snapshot_rgbd")).simulation
    assert lens.imperfections.lens.snapshot and lens.imperfections.lens.depth
    assert (
        lens.mounting_error.position_mm == 0 and lens.imperfections.depth.edge_hole_probability == 0
    )
    assert lens.imperfections.lamps.flicker_depth == 0
    mount = snapshot_station(_row("mounting_errors")).simulation
    assert mount.mounting_error.position_mm > 0 and not mount.imperfections.lens.snapshot
    everything = snapshot_station(_row("all")).simulation
    assert (
        everything.imperfections.lamps.flicker_depth > 0
        and everything.imperfections.depth.edge_hole_probability > 0
    )
    assert snapshot_station(_row("ideal")).simulation.ideal


def test_uncorrected_mapping_is_exact_on_the_ideal_station_and_off_with_lens_distortion():
    ideal = snapshot_station(_row("ideal"))
    rows, cols, z = _pixels(ideal)
    assert (
        np.abs(map_uncorrected(ideal, rows, cols, z) - _true_uv(ideal, rows, cols, z)).max() < 1e-6
    )
    lens = snapshot_station(_row("lens_snapshot_rgbd"))
    err = np.linalg.norm(
        map_uncorrected(lens, rows, cols, z) - _true_uv(lens, rows, cols, z), axis=1
    )
    assert err.mean() > 0.5  # the lenses are ignored: pixels land elsewhere


def test_corrected_mapping_with_true_camera_model_and_lens_is_exact():
    cfg = snapshot_station(_row("lens_snapshot_rgbd"))
    t = station_truth(cfg)
    rel = t.snapshot_pose.inverse().compose(t.depth_pose)  # RGB-D -> snapshot
    model = CameraModel(
        rel.as_rotvec(),
        rel.translation,
        t.depth_intrinsics.undistorted(),
        t.snapshot_intrinsics.undistorted(),
    )
    rows, cols, z = _pixels(cfg)
    uv = map_corrected(t.depth_intrinsics, t.snapshot_intrinsics, model, rows, cols, z)
    assert np.abs(uv - _true_uv(cfg, rows, cols, z)).max() < 1e-6
    # a wrong snapshot lens (none) moves the mapping
    bad = map_corrected(
        t.depth_intrinsics, t.snapshot_intrinsics.undistorted(), model, rows, cols, z
    )
    assert np.abs(bad - uv).max() > 0.1


def test_row_figures_and_summaries():
    entry = {
        "correction": "x",
        "uncorrected": {"registration_epe_px": 6.5, "reflectance_rmse_lightfield_pct": 3.0},
        "corrected": {"registration_epe_px": 0.4},
    }
    figs = {f.name: f for f in row_figures("all", entry)}
    assert set(figs) == {
        "truth_realism_snapshot_all_registration_epe_px_uncorrected",
        "truth_realism_snapshot_all_reflectance_rmse_lightfield_pct_uncorrected",
        "truth_realism_snapshot_all_registration_epe_px_corrected",
    }
    assert figs["truth_realism_snapshot_all_registration_epe_px_corrected"].value == 0.4
    assert figs["truth_realism_snapshot_all_registration_epe_px_corrected"].unit == "px"
    assert (
        figs["truth_realism_snapshot_all_reflectance_rmse_lightfield_pct_uncorrected"].unit == "%"
    )
    assert epe_summary([1.0, 3.0, float("nan")]) == 2.0
    assert np.isnan(epe_summary([]))
    np.testing.assert_allclose(
        point_rmse(np.array([[0.1, 0.3]]), np.array([[0.1, 0.2]])), [np.sqrt(0.005)]
    )
    assert mean_or_nan([np.array([1.0, np.nan]), np.array([3.0])]) == 2.0
    assert np.isnan(mean_or_nan([]))


@pytest.mark.parametrize("name", [r.name for r in SNAP_ROWS])
def test_every_row_builds_a_station(name):
    cfg = snapshot_station(_row(name))
    assert cfg.family == "snapshot" and dataclasses.is_dataclass(_row(name))


def test_flat_white_refuses_saturated_and_dark_board_pixels():
    dn = np.array([[516.0, 266.0, 100.0]])
    white = np.array([[1016.0, 1023.0, 30.0]])  # fine, saturated, near dark
    out = flat_white(dn, white, np.full(3, 16.0), np.full(3, 0.99), 1023)
    np.testing.assert_allclose(out[0, 0], 0.5 * 0.99)
    assert np.isnan(out[0, 1]) and np.isnan(out[0, 2])
