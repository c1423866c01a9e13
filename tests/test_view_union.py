"""A leaf's area over the snapshot station's views is the union of what the views saw of it
(processing/plant_traits.py with processing/leaf_union.py): a leaf each of two views sees a
different part of (an upper leaf hides a different part from each), the parts overlapping, reads
its whole area, where the best view alone reads low; a leaf both views see whole is counted once.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.geometry import Pose
from processing.leaf_identity import identify_leaves
from processing.multiview import holder_pose
from processing.plant_traits import (
    ViewSurfaces,
    merge_view_leaves,
    plant_summary,
    union_leaf_area,
)
from processing.traits import leaf_traits_and_areas
from test_heads_traits import Ellipse, look_at, render, seen_from

AXIS = np.zeros(3)  # the holder's axis: vertical through the station's origin
# the RGB-D sensor 45 deg above the horizontal, looking at the plant from +X
CAMERA = look_at([480.0, 0.0, 100.0 + 480.0], [0.0, 0.0, 100.0])
ANGLES = (0.0, 180.0)
# a leaf at 100 mm; a smaller one 30 mm above its centre hides its far side from each view (the
# west part from the view at 0 deg, the east part from the view at 180), the two parts apart
LOWER = Ellipse([0.0, 0.0, 100.0], 50.0, 36.0)
UPPER = Ellipse([0.0, 0.0, 130.0], 20.0, 20.0)


def view(angle_deg: float, leaves: list[Ellipse]):
    """View ``angle_deg``'s cloud in the station frame (the holder turned by the angle), its
    pose into the holder frame, each point's true leaf (-1 soil), and where the camera is in the
    holder frame."""
    to_station = holder_pose(angle_deg, AXIS)  # holder -> station at this view
    cam_in_holder = to_station.inverse().compose(CAMERA)
    cloud, obj = render(cam_in_holder, leaves)  # holder-frame points
    cloud = dataclasses.replace(
        cloud, points_mm=to_station.apply(cloud.points_mm), depth_pose_station=CAMERA
    )
    return cloud, to_station.inverse(), obj, cam_in_holder


@pytest.fixture(scope="module")
def views():
    leaves = [LOWER, UPPER]
    out = [view(a, leaves) for a in ANGLES]
    ident = identify_leaves([p.apply(c.points_mm) for c, p, _, _ in out], [o for _, _, o, _ in out])
    measured = [leaf_traits_and_areas(c, lab) for (c, *_), lab in zip(out, ident.labels)]
    per_view = [m[0] for m in measured]
    poses = [p for _, p, _, _ in out]
    surfaces = ViewSurfaces([c for c, *_ in out], poses, [m[1] for m in measured])
    rotations = [p.rotation for p in poses]
    union = merge_view_leaves(per_view, rotations, ident, surfaces)
    best = merge_view_leaves(per_view, rotations, ident)
    return leaves, out, union, best


def _at(merged, centre) -> object:
    return min(
        merged, key=lambda m: np.linalg.norm(np.asarray(m.traits.centroid_mm) - np.asarray(centre))
    )


def test_union_of_views_reads_the_whole_leaf_where_the_best_view_reads_low(views) -> None:
    leaves, out, union, best = views
    pts = LOWER.samples(0.5)
    seen = [seen_from(cam, leaves, 0, pts) for *_, cam in out]
    true = LOWER.area_mm2() / 100.0
    # the scene does its job: each view misses a fifth of the leaf, a different fifth, the
    # parts they see overlap by most of the leaf, and together they see all of it
    assert all(s.mean() < 0.85 for s in seen)
    assert (seen[0] & seen[1]).mean() > 0.5 and (seen[0] | seen[1]).mean() > 0.995
    lower = _at(union, LOWER.c)
    assert lower.union and lower.views == [0, 1]
    assert lower.traits.area_measured_cm2 == pytest.approx(true, rel=0.03)
    assert lower.traits.area_cm2 == pytest.approx(true, rel=0.05)
    assert lower.traits.visible_fraction > 0.95
    # the best view alone is the lower figure: what one view saw
    low = _at(best, LOWER.c)
    assert not low.union
    assert low.traits.area_measured_cm2 == pytest.approx(max(s.mean() for s in seen) * true, 0.04)
    assert low.traits.area_measured_cm2 < 0.9 * lower.traits.area_measured_cm2
    assert low.traits.area_measured_cm2 == union_leaf_area(lower.area_by_view_cm2, [0, 0])[0]
    # the overlap once: the second view adds about what the first did not see
    added = lower.added_by_view_cm2[lower.views.index(1 - lower.area_view)]
    first = seen[lower.area_view]
    assert added == pytest.approx((~first).mean() * true, rel=0.2)
    assert lower.shared_cm2 == pytest.approx(
        lower.area_by_view_cm2[lower.views.index(1 - lower.area_view)] - added, rel=0.01
    )


def test_a_leaf_every_view_saw_whole_is_counted_once(views) -> None:
    _, _, union, _ = views
    upper = _at(union, UPPER.c)
    true = UPPER.area_mm2() / 100.0
    assert all(a == pytest.approx(true, rel=0.05) for a in upper.area_by_view_cm2)
    assert upper.traits.area_measured_cm2 == pytest.approx(true, rel=0.04)  # not 2x
    assert sum(upper.added_by_view_cm2) == pytest.approx(upper.traits.area_measured_cm2)
    assert upper.shared_cm2 > 0.9 * true
    plant = plant_summary([m.traits for m in union], np.array([670.0, 800.0]))
    assert plant["leaf_count"] == 2
    assert plant["plant_area_cm2"] == pytest.approx(
        (LOWER.area_mm2() + UPPER.area_mm2()) / 100.0, rel=0.05
    )


def test_view_surfaces_refuse_mismatched_inputs(views) -> None:
    _, out, _, _ = views
    cloud = out[0][0]
    with pytest.raises(ValueError, match="one of each per view"):
        ViewSurfaces([cloud], [Pose(np.eye(3), np.zeros(3))] * 2, [np.zeros(len(cloud))])
    with pytest.raises(ValueError, match="view 0's point areas"):
        ViewSurfaces([cloud], [Pose(np.eye(3), np.zeros(3))], [np.zeros(3)])
