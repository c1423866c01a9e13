"""The end-to-end benchmark's scorer pieces (benchmarks/endtoend_score.py) on known inputs."""

from __future__ import annotations

import numpy as np

from benchmarks.endtoend_score import (
    match_leaves,
    pushbroom_figures,
    PlantScore,
    r2_line,
    red_edge_ci,
)
from drivers.sim.leaf_optics import LeafBiochemistry, reflectance


def test_red_edge_index_follows_chlorophyll_in_prospect_spectra() -> None:
    wl = np.arange(650.0, 951.0, 10.0)
    cab = np.array([10.0, 20.0, 35.0, 50.0, 70.0])
    ci = red_edge_ci(np.stack([reflectance(LeafBiochemistry(cab=c), wl) for c in cab]), wl)
    assert np.all(np.diff(ci) > 0)
    assert r2_line(ci, cab) > 0.9
    # a band ratio: a leaf seen half as bright has the same index
    one = reflectance(LeafBiochemistry(cab=40.0), wl)
    assert abs(red_edge_ci(0.5 * one, wl) - red_edge_ci(one, wl)) < 1e-9


def test_r2_needs_three_points_and_is_one_on_a_line() -> None:
    assert np.isnan(r2_line(np.array([1.0, 2.0]), np.array([1.0, 3.0])))
    assert abs(r2_line(np.arange(5.0), 3 * np.arange(5.0) + 1) - 1) < 1e-12


def test_leaves_match_one_to_one_nearest_first() -> None:
    truth = [
        {"leaf_id": 0, "centroid_mm": np.array([0.0, 0, 0])},
        {"leaf_id": 1, "centroid_mm": np.array([30.0, 0, 0])},
        {"leaf_id": 2, "centroid_mm": np.array([200.0, 0, 0])},
    ]
    found = [{"centroid_mm": [28.0, 0, 0]}, {"centroid_mm": [5.0, 0, 0]}]
    pairs = {t["leaf_id"]: f for t, f in match_leaves(truth, found)}
    assert pairs[0] is found[1] and pairs[1] is found[0] and pairs[2] is None


def test_a_missed_leaf_counts_as_its_whole_area() -> None:
    leaf = {
        "area_true_cm2": 10.0,
        "inclination_true_deg": 20.0,
        "visible_fraction": 1.0,
        "chlorophyll": 30.0,
        "ci_corrected": 0.3,
        "ci_flat_white": 0.3,
        "ci_true": 0.3,
        "rmse_corrected": 0.01,
        "rmse_flat_white": 0.02,
    }
    found = dict(leaf, area_cm2=11.0, inclination_deg=21.0)
    missed = dict(leaf, area_cm2=None, inclination_deg=None, visible_fraction=0.5)
    figs = pushbroom_figures(
        [PlantScore("p", np.array([0.5, 1.5]), [found, missed], np.array([0.1]))]
    )
    assert figs["leaf_area_error_pct"] == 55.0  # (10 % + 100 %) / 2
    assert figs["leaf_area_error_pct_occluded"] == 100.0
    assert figs["leaf_inclination_error_deg"] == 1.0
    assert figs["point_error_mean_mm"] == 1.0 and figs["reflectance_rmse_reduction_pct"] == 50.0
