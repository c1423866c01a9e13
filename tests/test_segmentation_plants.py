"""Segmentation and leaf areas on generated plants: a crowded one and a strongly cupped one.

Each is a ``simulation.plants: per_id`` plant (drivers/sim/plants.py) captured on the small
pushbroom test station with the realistic sim and the shipped 512 x 424 ToF (the ``ship``
variant of benchmarks/bench_leaf_geometry.py), fused with the sim's exact calibration, and
segmented and measured as the traits stage does (mixed rims claimed, the depth image given for
the outline classes and the unfused leaf pixels). Scored against the sim's per-pixel truth by
benchmarks/bench_plant_area.py's decomposition (tests read truth; processing never does).

``seg-plant-15``: six leaves over a 232 deg sector (the most crowded of seg-plant-01..40), three
of them 37-77 % visible. ``seg-plant-40``: three leaves cupped 7.2 mm on average (the generator
goes to 8).
"""

from __future__ import annotations

import pytest

from benchmarks.bench_leaf_geometry import station
from benchmarks.bench_plant_area import decompose, measure


@pytest.fixture(scope="module")
def ship():
    return station("ship")


def _plant(cfg, plant_id: str) -> dict:
    return decompose(*measure(cfg, plant_id))


def test_crowded_plant_every_visible_leaf_found_and_none_completed_when_whole(ship) -> None:
    """Every leaf >= 80 % visible is found with >= 98 % of its points; no leaf seen whole is
    completed (its visible fraction stays >= 0.99: counting the ToF's dropout ring as occluders
    completed such leaves by up to +137 %); every partly hidden leaf's estimate is nearer its
    true area than its measurement (measured -26 %, -38 %, -62 %; estimated -2 %, -16 %, -36 %),
    and none is over-estimated by more than 5 %."""
    p = _plant(ship, "seg-plant-15")
    leaves = p["leaves"]
    seen = [r for r in leaves if r["visible"] >= 0.8]
    assert len(seen) >= 3
    assert all(r["cause"] == "found" and r["labelled"] >= 0.98 for r in seen), seen
    for r in leaves:
        assert r["cause"] == "found", r
        if r["visible"] >= 0.995:
            assert r["visible_est"] >= 0.99, r
        if r["visible"] < 0.9:
            meas = abs(r["measured_cm2"] / r["true_cm2"] - 1.0)
            est = abs(r["estimate_cm2"] / r["true_cm2"] - 1.0)
            assert est < meas, r
        assert r["estimate_cm2"] <= 1.05 * r["true_cm2"], r
    assert p["causes"]["merged"] == 0.0 and p["causes"]["split"] == 0.0


def test_cupped_plant_leaves_found_whole_and_measured(ship) -> None:
    """The strongly cupped plant: every leaf found with >= 98 % of its points, none merged or
    split, nothing completed on the leaf seen whole. Its area reads low, within 8 % (measured
    -7.1 %, -5.1 %, -7.0 %): the area rule on the realistic ToF's cupped blades is the limit
    here (an exactly ray-cast cupped blade reads within 2 %, tests/test_leaf_geometry.py)."""
    p = _plant(ship, "seg-plant-40")
    for r in p["leaves"]:
        assert r["cause"] == "found" and r["labelled"] >= 0.98, r
        assert abs(r["measured_cm2"] / r["true_cm2"] - 1.0) < 0.08, r
        if r["visible"] >= 0.995:
            assert r["visible_est"] >= 0.99, r
    assert abs(p["area_cm2"] / p["true_cm2"] - 1.0) < 0.08
