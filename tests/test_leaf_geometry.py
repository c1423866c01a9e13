"""Leaf surface, one-sided area and the hidden part of a leaf, on surfaces of known area.

The blades are the generator's own (drivers/sim/plants.py ``blade_mesh``: elliptic outline,
margins sagging by the cupping, the tip drooping by the arch), ray-cast exactly by a pinhole
depth camera (tests/leaf_render.py); their true area is the mesh's. Only the tests read it.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.geometry import Pose
from leaf_render import blade, mesh_area, render
from processing.cloud import SpectralCloud
from processing.leaf_surface import LeafSurfaceError, leaf_surface
from processing.occlusion import classify_boundary
from processing.segmentation import label_leaves
from processing.traits import fitted_pixel_areas, leaf_traits
from processing.undistort import PinholeIntrinsics

FX = 274.0  # the small test station's ToF: 2.6 mm pixels at 700 mm
CUP_MAX = 8.0  # the generator's strongest cupping (drivers/sim/plants.py draw_plant)
GROUND = (
    np.array([[-400.0, -400, 760], [400, -400, 760], [400, 400, 760], [-400, 400, 760]]),
    np.array([[0, 1, 2], [0, 2, 3]]),
)  # the soil, 60 mm under the blades


def pixel_area(pts: np.ndarray, mask: np.ndarray) -> float:
    p = pts[mask]
    surface = leaf_surface(p)
    normals = np.zeros(pts.shape)
    normals[mask] = surface.normals_at(p)
    return float(
        fitted_pixel_areas(np.where(mask[..., None], pts, np.nan), mask, normals, FX, FX).sum()
    )


@pytest.mark.parametrize("cupping", [0.0, CUP_MAX])
def test_area_of_tilted_and_cupped_blades_has_no_bias(cupping) -> None:
    """Inclinations 0-70 deg, five azimuths each: the per-pixel footprint on the fitted surface
    (processing.traits.fitted_pixel_areas). The old lattice rule read 5-15 % low on steep and
    cupped leaves."""
    errs = []
    for incl in (0.0, 20.0, 40.0, 55.0, 70.0 if cupping == 0 else 62.0):
        for az in (0.0, 25.0, 50.0, 80.0, 115.0):
            v, t = blade(80.0, 40.0, cupping, 0.0, incl, az)
            pts, ids = render([(v, t)], fx=FX)
            errs.append(pixel_area(pts, ids == 0) / mesh_area(v, t) - 1.0)
    errs = 100 * np.abs(errs)
    assert errs.mean() <= 2.0 and errs.max() <= 6.5, (errs.mean(), errs.max())


def test_area_of_a_noisy_blade_is_not_inflated_by_the_noise() -> None:
    v, t = blade(80.0, 45.0, 4.0, 6.0, 35.0, 30.0)
    pts, ids = render([(v, t)], fx=FX, noise_mm=1.0, seed=3)
    err = pixel_area(pts, ids == 0) / mesh_area(v, t) - 1.0
    assert abs(err) < 0.03, err


def test_surface_of_an_unorganised_union_of_two_views() -> None:
    """Two views of one blade (the second camera 25 deg off), merged in the blade's frame into
    one unorganised set: the fitted surface's mesh area with its rim band (what a multiview merge
    measures) is within 4 % of the truth, the mesh alone is short by the rim, normals are the
    blade's."""
    v, t = blade(80.0, 45.0, 5.0, 0.0, 30.0, 10.0)
    pts1, ids1 = render([(v, t)], fx=FX)
    off = Pose.from_euler_deg((0.0, 0.0, 0.0), (0.0, 25.0, 0.0))
    pts2, ids2 = render([(off.inverse().apply(v), t)], fx=FX)
    union = np.concatenate([pts1[ids1 == 0], off.apply(pts2[ids2 == 0])])
    s = leaf_surface(union)
    area = mesh_area(v, t)
    assert abs(s.area_mm2 / area - 1.0) < 0.04, s.area_mm2 / area
    assert s.mesh_area_mm2 < s.area_mm2
    assert len(s.vertices_mm) == len(union) and s.triangles.max() < len(union)
    assert s.residual_mm < 0.3
    # the normals of a flat plate are its plane's
    plate = np.concatenate([pts1[ids1 == 0][:, :2], np.zeros((int((ids1 == 0).sum()), 1))], 1)
    assert np.allclose(np.abs(leaf_surface(plate).normals_at(plate)[:, 2]), 1.0, atol=1e-6)


def test_leaf_surface_bad_input_names_the_problem() -> None:
    with pytest.raises(LeafSurfaceError, match="at least 6"):
        leaf_surface(np.zeros((3, 3)))
    with pytest.raises(LeafSurfaceError, match=r"\(N, 3\)"):
        leaf_surface(np.zeros((10, 2)))
    with pytest.raises(LeafSurfaceError, match="non-finite"):
        leaf_surface(np.full((10, 3), np.nan))


def station_cloud(pts: np.ndarray, ids: np.ndarray, leaf_ids: set[int]) -> SpectralCloud:
    """A station-frame cloud (camera looking straight down from 700 mm... the render's frame
    turned so that +Z is up) of every hit pixel; leaf objects get a leafy spectrum."""
    n = pts.shape[0]
    intr = PinholeIntrinsics(n, n, FX, FX, (n - 1) / 2, (n - 1) / 2)
    rows, cols = np.nonzero(ids >= 0)
    pose = Pose.from_euler_deg((0.0, 0.0, 800.0), (180.0, 0.0, 0.0))
    leafy = np.isin(ids[rows, cols], list(leaf_ids))
    spectra = np.where(leafy[:, None], [0.05, 0.5], [0.3, 0.33]).astype(np.float32)
    return SpectralCloud(
        pose.apply(pts[rows, cols]),
        spectra,
        np.array([670.0, 800.0]),
        np.stack([rows, cols], 1),
        (n, n),
        frame="station",
        depth_pose_station=pose,
        depth_intrinsics=intr,
    )


@pytest.mark.parametrize("upper_x", [28.0, 35.0, 45.0])
def test_a_leaf_partly_hidden_by_a_nearer_leaf_is_completed(upper_x) -> None:
    """A flat blade with 13-36 % of it under a nearer blade: the hidden part is found from the
    outline against the occluder, the ellipse fitted to the free margin completes it (within
    10 %; measured 9.7 %, 2.5 %, 1.7 % low at 36, 26, 13 % hidden), the visible fraction is the
    true one within 0.06; the occluding leaf, seen whole, is "ok" and not completed."""
    lower_v, lower_t = blade(90.0, 50.0, 0.0, 0.0, 10.0, 0.0, centre=(0.0, 0.0, 720.0))
    upper_v, upper_t = blade(70.0, 40.0, 0.0, 0.0, 5.0, 90.0, centre=(upper_x, 0.0, 680.0))
    pts, ids = render([(lower_v, lower_t), (upper_v, upper_t), GROUND], fx=FX, size=200)
    alone_pts, alone_ids = render([(lower_v, lower_t)], fx=FX, size=200)
    true_visible = (ids == 0).sum() / (alone_ids == 0).sum()
    assert 0.6 < true_visible < 0.9
    cloud = station_cloud(pts, ids, {0, 1})
    plant = np.isin(ids[cloud.grid_index[:, 0], cloud.grid_index[:, 1]], [0, 1])
    labels = label_leaves(cloud, plant)
    traits = leaf_traits(cloud, labels, plant=plant)
    true_id = ids[cloud.grid_index[:, 0], cloud.grid_index[:, 1]]
    by_truth = {}
    for t in traits:
        got = np.bincount(true_id[labels == t.leaf_id] + 1).argmax() - 1
        by_truth[int(got)] = t
    lower, upper = by_truth[0], by_truth[1]
    truth_lower = mesh_area(lower_v, lower_t) / 100.0
    assert lower.area_measured_cm2 < 0.9 * truth_lower  # the measurement alone reads low
    assert abs(lower.area_cm2 / truth_lower - 1.0) < 0.10, (lower.area_cm2, truth_lower)
    assert lower.area_cm2_low < lower.area_cm2 < lower.area_cm2_high
    assert abs(lower.visible_fraction - true_visible) < 0.06, (lower.visible_fraction, true_visible)
    assert lower.quality == "partly_hidden"
    truth_upper = mesh_area(upper_v, upper_t) / 100.0
    assert upper.quality == "ok" and upper.visible_fraction > 0.97
    assert abs(upper.area_cm2 / truth_upper - 1.0) < 0.03
    # the occluder's boundary classes: the lower leaf's outline is partly against a nearer surface
    grid = np.full(pts.shape, np.nan)
    grid[cloud.grid_index[:, 0], cloud.grid_index[:, 1]] = pts[
        cloud.grid_index[:, 0], cloud.grid_index[:, 1]
    ]
    classes = classify_boundary(grid, ids == 0, FX)
    assert 0.1 < classes.occluded_share < 0.6
    assert classify_boundary(grid, ids == 1, FX).occluded_share == 0.0


def test_geometry_fields_of_a_tilted_leaf() -> None:
    """Azimuth of the normal's horizontal part, length and width along the surface; a leaf
    seen whole over the soil is "ok" and not completed."""
    v, t = blade(80.0, 40.0, 0.0, 0.0, 30.0, 0.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    cloud = station_cloud(pts, ids, {0})
    labels = label_leaves(cloud, ids[cloud.grid_index[:, 0], cloud.grid_index[:, 1]] == 0)
    (leaf,) = leaf_traits(cloud, labels)
    assert abs(leaf.inclination_deg - 30.0) < 0.5
    n = np.asarray(leaf.normal)
    assert abs(leaf.azimuth_deg - np.degrees(np.arctan2(n[1], n[0])) % 360) < 1e-6
    assert abs(leaf.length_mm - 80.0) < 4.0 and abs(leaf.width_mm - 40.0) < 4.0
    assert leaf.quality == "ok" and leaf.visible_fraction == pytest.approx(1.0)
    assert leaf.area_cm2_low <= leaf.area_cm2 <= leaf.area_cm2_high


def test_leaf_normals_at_the_margin_are_the_blades() -> None:
    """Per-leaf fitted normals (for the light-field correction's geometry): a tilted flat blade's
    margin points get the blade's normal, facing the camera; unlabelled points get NaN."""
    from processing.leaf_surface import leaf_normals

    v, t = blade(80.0, 40.0, 0.0, 0.0, 40.0, 0.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    ok = ids >= 0
    p, lab = pts[ok], np.where(ids[ok] == 0, 0, -1)
    n = leaf_normals(p, lab, toward_mm=np.zeros(3))
    true_n = np.cross(v[t[0, 1]] - v[t[0, 0]], v[t[0, 2]] - v[t[0, 0]])
    true_n /= np.linalg.norm(true_n)
    leaf = lab == 0
    assert np.all(np.isnan(n[~leaf]))
    cos = np.abs(n[leaf] @ true_n)
    assert cos.min() > np.cos(np.radians(0.5))
    assert np.all((n[leaf] * -p[leaf]).sum(1) > 0)  # facing the camera at the origin
