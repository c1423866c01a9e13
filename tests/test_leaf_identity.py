"""Multiview leaf identity (processing.leaf_identity) and the merged plant (processing.plant_traits):
one leaf id per physical leaf, however each view segmented it."""

from __future__ import annotations

import numpy as np
import pytest

from processing.leaf_identity import identify_leaves
from processing.multiview import holder_pose
from processing.plant_traits import merge_view_leaves, plant_summary, union_leaf_area
from processing.traits import LeafTraits

# three flat leaves of a synthetic plant (holder frame): centre, half-length, half-width, height, tilt
LEAVES = [
    ((40.0, 0.0), 35.0, 15.0, 100.0, 0.0),
    ((-20.0, 35.0), 30.0, 14.0, 90.0, 20.0),
    ((-20.0, -35.0), 28.0, 12.0, 80.0, 35.0),
]


def leaf_points(k: int, spacing: float = 1.5) -> np.ndarray:
    (cx, cy), hl, hw, z, tilt = LEAVES[k]
    u, v = np.meshgrid(np.arange(-hl, hl, spacing), np.arange(-hw, hw, spacing))
    keep = (u / hl) ** 2 + (v / hw) ** 2 <= 1.0
    u, v = u[keep], v[keep]
    t = np.radians(tilt)
    return np.column_stack([cx + u * np.cos(t), cy + v, z + u * np.sin(t)])


def scenario(rng: np.random.Generator):
    """Four views: seen whole, seen with one leaf in two pieces past an occluder, two leaves
    merged into one segment, and a view where a leaf is half hidden."""
    full = [leaf_points(k) for k in range(3)]
    a0 = full[0]
    piece1, piece2 = (
        a0[a0[:, 0] < 25],
        a0[a0[:, 0] > 50],
    )  # leaf 0 seen on both sides of an occluder
    views = [
        (0.0, [(0, full[0]), (1, full[1]), (2, full[2])]),
        (90.0, [(0, piece1), (1, full[1]), (0, piece2), (2, full[2])]),
        (
            180.0,
            [(0, full[0]), (1, np.vstack([full[1], full[2]]))],
        ),  # leaves 1 and 2 as one segment
        (270.0, [(0, full[0]), (1, full[1][full[1][:, 1] > 35]), (2, full[2])]),
    ]
    out = []
    for angle, vis in views:
        # own labels: the order listed, the merged segment one label
        pts, lab, true = [], [], []
        for own, (k, p) in enumerate(vis):
            pts.append(p)
            lab.append(np.full(len(p), own))
            if len(p) == len(full[1]) + len(full[2]) and k == 1:
                true.append(np.r_[np.full(len(full[1]), 1), np.full(len(full[2]), 2)])
            else:
                true.append(np.full(len(p), k))
        p = holder_pose(angle, np.zeros(3)).apply(np.concatenate(pts)) + rng.normal(
            0, 0.5, (sum(map(len, pts)), 3)
        )
        out.append((angle, p, np.concatenate(lab), np.concatenate(true)))
    return out


def test_one_id_per_physical_leaf_across_views():
    rng = np.random.default_rng(4)
    views = scenario(rng)
    holder = [holder_pose(a, np.zeros(3)).inverse().apply(p) for a, p, _, _ in views]
    ident = identify_leaves(holder, [lab for _, _, lab, _ in views])
    assert ident.count == 3, ident.count
    # every true leaf maps to one physical id, the same in every view, and ids are not shared
    got = np.concatenate(ident.labels)
    true = np.concatenate([t for *_, t in views])
    for k in range(3):
        ids, n = np.unique(got[true == k], return_counts=True)
        assert n.max() / n.sum() > 0.97, (k, dict(zip(ids.tolist(), n.tolist())))
    majority = {k: int(np.bincount(np.maximum(got[true == k], 0)).argmax()) for k in range(3)}
    assert len(set(majority.values())) == 3
    # the two pieces of leaf 0 in view 1 carry one id; view 2's merged segment is split by the vote
    v1 = ident.labels[1]
    assert len(np.unique(v1[views[1][3] == 0])) == 1
    v2, t2 = ident.labels[2], views[2][3]
    assert np.mean(v2[t2 == 1] == majority[1]) > 0.97 and np.mean(v2[t2 == 2] == majority[2]) > 0.97
    assert list(ident.views_per_leaf) == [4, 4, 4]


def test_leaves_seen_by_one_view_only_and_nothing_seen():
    rng = np.random.default_rng(1)
    p0, p1 = leaf_points(0), leaf_points(1)
    ident = identify_leaves(
        [p0 + rng.normal(0, 0.3, p0.shape), p1], [np.zeros(len(p0), int), np.zeros(len(p1), int)]
    )
    assert ident.count == 2 and ident.views_per_leaf.tolist() == [1, 1]
    empty = identify_leaves([p0], [np.full(len(p0), -1)])
    assert empty.count == 0 and (empty.labels[0] == -1).all()
    with pytest.raises(ValueError, match="labels"):
        identify_leaves([p0], [])
    with pytest.raises(ValueError, match="view 0"):
        identify_leaves([p0], [np.zeros(3, int)])
    with pytest.raises(ValueError, match="voxel_mm"):
        identify_leaves([p0], [np.zeros(len(p0), int)], voxel_mm=0)


def _traits(leaf_id: int, area: float, normal: np.ndarray) -> LeafTraits:
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    return LeafTraits(
        leaf_id=leaf_id,
        points=100,
        area_cm2=area,
        area_mesh_cm2=area * 0.95,
        inclination_deg=float(np.degrees(np.arccos(abs(n[2])))),
        normal=n.tolist(),
        centroid_mm=[0.0, 0.0, 0.0],
        ndvi_mean=0.8,
        mean_spectrum=[0.1, 0.5],
    )


def test_merged_leaf_is_not_the_sum_over_views():
    rng = np.random.default_rng(2)
    views = scenario(rng)
    holder = [holder_pose(a, np.zeros(3)).inverse().apply(p) for a, p, _, _ in views]
    ident = identify_leaves(holder, [lab for _, _, lab, _ in views])
    tilt = np.radians(30.0)
    n_holder = np.array([np.sin(tilt), 0.0, np.cos(tilt)])  # every leaf tilted 30 deg, here
    per_view, rotations = [], []
    for a, *_ in views:
        r_sh = holder_pose(a, np.zeros(3)).rotation  # holder -> station
        rotations.append(r_sh.T)
        per_view.append(
            [_traits(k, 10.0 + k + 0.5 * (a == 0.0), r_sh @ n_holder) for k in range(ident.count)]
        )
    merged = merge_view_leaves(per_view, rotations, ident)
    assert [m.traits.leaf_id for m in merged] == list(range(ident.count))
    for m in merged:
        assert m.views == [0, 1, 2, 3] and m.area_view == 0
        assert m.traits.area_cm2 == pytest.approx(10.5 + m.traits.leaf_id)  # the best view, not 4x
        assert m.traits.inclination_deg == pytest.approx(30.0, abs=1e-6)
    plant = plant_summary([m.traits for m in merged], np.array([670.0, 800.0]))
    assert plant["leaf_count"] == 3 and plant["plant_area_cm2"] == pytest.approx(10.5 + 11.5 + 12.5)
    assert plant["inclination_deg_mean"] == pytest.approx(30.0, abs=1e-6)
    assert plant["ndvi"] == pytest.approx((0.5 - 0.1) / 0.6)
    assert union_leaf_area([3.0, 5.0, 4.0], [2.9, 4.8, 3.9]) == (5.0, 4.8, 1)
    with pytest.raises(ValueError, match="view rotations"):
        merge_view_leaves(per_view, rotations[:2], ident)


def test_a_split_seen_by_half_the_views_stands():
    """Two touching leaves, four views: two segment them apart, two as one segment. Every voxel
    of either leaf is a tie between the views that split and those that lumped; the split (what
    a view saw) wins, and each lumped segment is divided by the other views' vote."""
    rng = np.random.default_rng(7)
    p1, p2 = leaf_points(1), leaf_points(2)
    pts, labels, true = [], [], []
    for v, angle in enumerate((0.0, 90.0, 180.0, 270.0)):
        p = np.vstack([p1, p2]) + rng.normal(0, 0.5, (len(p1) + len(p2), 3))
        t = np.r_[np.zeros(len(p1), int), np.ones(len(p2), int)]
        own = t.copy() if v in (0, 2) else np.zeros(len(t), int)  # views 1 and 3 lump them
        pts.append(p)
        labels.append(own)
        true.append(t)
    ident = identify_leaves(pts, labels)
    assert ident.count == 2
    for lab, t in zip(ident.labels, true):
        a, b = np.bincount(lab[t == 0]).argmax(), np.bincount(lab[t == 1]).argmax()
        assert a != b
        assert np.mean(lab[t == 0] == a) > 0.97 and np.mean(lab[t == 1] == b) > 0.97
