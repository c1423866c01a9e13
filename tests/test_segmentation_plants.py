"""Segmentation and leaf areas on generated plants: a crowded one and a strongly cupped one.

Each is a ``simulation.plants: per_id`` plant (drivers/sim/plants.py) captured on the small
pushbroom test station with the realistic sim and the shipped 512 x 424 ToF (the ``ship``
variant of benchmarks/bench_leaf_geometry.py), fused with the sim's exact calibration, and
segmented and measured as the traits stage does (mixed rims claimed, the depth image given for
the outline classes and the unfused leaf pixels). Scored against the sim's per-pixel truth by
benchmarks/bench_plant_area.py's decomposition (tests read truth; processing never does).

``traits-plant-03``, ``-06``, ``-15``, ``-16`` (development plants of benchmarks/bench_traits.py):
steep blades (56-62 deg to the vertical) and two leaves touching over a few pixels.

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


_SCORED: dict[tuple[str, int | None], dict] = {}


def _plant(cfg, plant_id: str, local_window: int | None = None) -> dict:
    """The plant's decomposition on ``cfg`` (the module's one station), scored once per
    ``local_window`` (None: label_leaves' default, the local noise floor off)."""
    key = (plant_id, local_window)
    if key not in _SCORED:
        opts = {} if local_window is None else {"local_window": local_window}
        _SCORED[key] = decompose(*measure(cfg, plant_id, **opts))
    return _SCORED[key]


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


def _seen(p: dict) -> list[dict]:
    return [r for r in p["leaves"] if r["visible"] >= 0.8]


STEEP = (("traits-plant-03", 4), ("traits-plant-06", 2))


def test_steep_leaves_found(ship) -> None:
    """A blade steep to the ToF's rays is noisier (less light returns): ``traits-plant-03`` leaf 4
    (56 deg, 95 % visible) was cut by the whole-plant step floor into parts each under the
    footprint-sized filter (missed). With the surface-sized filter (the default) it and
    ``traits-plant-06`` leaf 2 (62 deg, seen whole) are found, every leaf seen >= 80 % is, and
    no part is off the leaves (``non_leaf``); whether they are whole is the next test's."""
    for plant_id, leaf in STEEP:
        p = _plant(ship, plant_id)
        row = next(r for r in p["leaves"] if r["leaf"] == leaf)
        assert row["cause"] == "found", (plant_id, row)
        assert all(r["cause"] == "found" for r in _seen(p)), (plant_id, _seen(p))
        assert p["causes"]["non_leaf"] == 0.0, p["causes"]


@pytest.mark.parametrize(
    "local_window",
    [
        pytest.param(
            None,
            marks=pytest.mark.xfail(
                strict=True,
                reason="known gap: without the local noise floor (the default, it merges "
                "leaves elsewhere) the steep blades keep 0.925 (traits-plant-03 leaf 4) and "
                "0.964 (traits-plant-06 leaf 2, joined again across its smooth cut) of their "
                "points under one label",
            ),
        ),
        9,
    ],
)
def test_steep_leaves_found_whole(ship, local_window: int | None) -> None:
    """With the step rule's local noise floor (``local_window=9``) the steep blades are one part
    each, with >= 97 % of their points (measured 0.98-0.99 and 0.978; ``traits-plant-06`` leaf 2
    kept 68 % with neither the floor nor the surface-sized filter), nothing split off them."""
    for plant_id, leaf in STEEP:
        p = _plant(ship, plant_id, local_window)
        row = next(r for r in p["leaves"] if r["leaf"] == leaf)
        assert row["cause"] == "found" and row["labelled"] >= 0.97, (plant_id, row)
        assert all(r["cause"] == "found" for r in _seen(p)), (plant_id, _seen(p))
        assert p["causes"]["non_leaf"] == 0.0 and p["causes"]["split"] == 0.0, p["causes"]


def test_steep_blade_cut_in_two_is_joined_again(ship) -> None:
    """``traits-plant-06`` leaf 2 (62 deg, seen whole): the step rule's whole-plant floor cut it
    into two parts facing each other across a line of fragments (0.54 of its points under its
    label, 22 cm2 under another's). The smooth-boundary join (label_leaves ``join_max_gap``, the
    default) makes it one leaf again: >= 95 % of its points (0.964 measured), nothing split off
    and no leaf of the plant merged."""
    p = _plant(ship, "traits-plant-06")
    row = next(r for r in p["leaves"] if r["leaf"] == 2)
    assert row["cause"] == "found" and row["labelled"] >= 0.95, row
    assert p["causes"]["split"] == 0.0 and p["causes"]["merged"] == 0.0, p["causes"]
    # without the join it is split again
    off = decompose(*measure(ship, "traits-plant-06", join_max_gap=None))
    assert off["causes"]["split"] > 10.0, off["causes"]


def test_touching_leaves_split_at_their_boundary(ship) -> None:
    """``traits-plant-16`` leaves 0 (4 deg) and 1 (33 deg) touch over four pixel edges and one
    of them passes the step rule: they were one part (leaf 0 merged, its host +15.7 % of the
    plant). The neck split separates them: both found, each label pure (impure under 1 % of the
    plant), none merged or split."""
    p = _plant(ship, "traits-plant-16")
    for r in _seen(p):
        assert r["cause"] == "found", r
    assert p["causes"]["merged"] == 0.0 and p["causes"]["split"] == 0.0, p["causes"]
    assert p["causes"]["impure"] < 0.01 * p["true_cm2"], p["causes"]


@pytest.mark.parametrize(
    "local_window",
    [
        pytest.param(
            None,
            marks=pytest.mark.xfail(
                strict=True,
                reason="known gap: without the local noise floor (the default, it merges "
                "leaves) traits-plant-03 leaf 4 (56 deg) keeps 0.925 of its points",
            ),
        ),
        9,
    ],
)
def test_rim_points_carry_their_leaf_label(ship, local_window: int | None) -> None:
    """The share of a visible leaf's fused points that carry its label, over the leaves >= 80 %
    visible of three development plants: >= 0.98 on average, >= 0.95 for each (the rims of
    steep leaves were the ones left out). Reached with the step rule's local noise floor
    (``local_window=9``: ``traits-plant-06`` leaf 2 0.978, ``traits-plant-03`` leaf 4 0.98-0.99),
    not with the default (0.54 and 0.93), which is off because it merges leaves elsewhere."""
    shares = []
    for plant_id in ("traits-plant-03", "traits-plant-06", "traits-plant-15"):
        for r in _seen(_plant(ship, plant_id, local_window)):
            assert r["cause"] == "found", (plant_id, r)
            shares.append(r["labelled"])
    assert min(shares) >= 0.95 and sum(shares) / len(shares) >= 0.98, shares
