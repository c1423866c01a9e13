"""A leaf's outline against its surroundings on one depth view: the ToF's dropout gaps looked
through, the depth image read where no point was fused, the hidden part completed only behind
occluded stretches, and the leaf pixels the spectral camera missed measured from the depth.

Blades are the generator's own, ray-cast exactly (tests/leaf_render.py); their true area is the
mesh's. Only the tests read it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from leaf_render import blade, mesh_area, render
from processing.cloud import SpectralCloud
from processing.occlusion import classify_boundary
from processing.segmentation import SegmentationError, label_leaves, unfused_leaf_pixels
from processing.traits import leaf_traits
from test_leaf_geometry import FX, GROUND, station_cloud


def _ring(leaf: np.ndarray, width: int) -> np.ndarray:
    """The pixels within ``width`` of the leaf outside it: the ToF's mixed returns there."""
    return ndimage.binary_dilation(leaf, iterations=width) & ~leaf


def _without(cloud: SpectralCloud, drop: np.ndarray) -> SpectralCloud:
    """The cloud without the points on the ``drop`` pixels (H, W bool)."""
    keep = ~drop[cloud.grid_index[:, 0], cloud.grid_index[:, 1]]
    return SpectralCloud(
        cloud.points_mm[keep],
        cloud.spectra[keep],
        cloud.wavelengths_nm,
        cloud.grid_index[keep],
        cloud.grid_shape,
        frame=cloud.frame,
        depth_pose_station=cloud.depth_pose_station,
        depth_intrinsics=cloud.depth_intrinsics,
    )


def _grid(pts: np.ndarray, drop: np.ndarray) -> np.ndarray:
    return np.where(drop[..., None], np.nan, pts)


@pytest.mark.parametrize("width", [1, 2, 3])
def test_a_dropout_gap_around_a_whole_leaf_is_looked_through(width) -> None:
    """A leaf over the soil ringed by removed mixed returns (1-3 px, as the fusion leaves them on
    the realistic ToF): its outline is free margin, not occluded; counting every dropout as an
    occluder (gap_px 0, the earlier rule) makes all of it occluded."""
    v, t = blade(80.0, 40.0, 3.0, 0.0, 25.0, 30.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    leaf = ids == 0
    grid = _grid(pts, _ring(leaf, width))
    assert classify_boundary(grid, leaf, FX).occluded_share == 0.0
    assert classify_boundary(grid, leaf, FX, gap_px=0).occluded_share > 0.95
    with pytest.raises(ValueError, match="gap_px"):
        classify_boundary(grid, leaf, FX, gap_px=-1)


def test_a_nearer_leaf_beyond_a_gap_still_hides() -> None:
    """The lower of two overlapping blades, a 2-px gap of removed mixed returns between it and
    the upper one: the stretch of its outline under the upper blade stays occluded, the rest
    (over the soil, through its own gap) is free; a gap wider than gap_px counts as occluded."""
    lower = blade(90.0, 50.0, 0.0, 0.0, 10.0, 0.0, centre=(0.0, 0.0, 720.0))
    upper = blade(70.0, 40.0, 0.0, 0.0, 5.0, 90.0, centre=(35.0, 0.0, 680.0))
    pts, ids = render([lower, upper, GROUND], fx=FX, size=200)
    gap = _ring(ids == 1, 2) | _ring(ids == 0, 2)
    grid = _grid(pts, gap & (ids != 0) & (ids != 1))
    low = ids == 0
    classes = classify_boundary(grid, low, FX)
    assert 0.1 < classes.occluded_share < 0.6, classes.occluded_share
    under = ndimage.binary_dilation(ids == 1, iterations=3)
    assert classes.occluded[~under].sum() == 0  # nothing occluded away from the upper blade
    wide = _grid(pts, _ring(low, 8) & (ids == 2))  # 8 px of nothing over the soil
    assert classify_boundary(wide, low, FX, gap_px=4).occluded_share > 0.95


def test_a_whole_leaf_in_its_gap_is_not_completed() -> None:
    """The traits of a whole cupped blade whose 2-px ring of mixed returns was removed: visible
    fraction 1, nothing completed, the area within 3 % of the mesh's (the earlier rule called
    such leaves 40-60 % occluded and completed them by up to +137 %)."""
    v, t = blade(85.0, 45.0, 6.0, 4.0, 35.0, 20.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    cloud = _without(station_cloud(pts, ids, {0}), _ring(ids == 0, 2))
    on_leaf = ids[cloud.grid_index[:, 0], cloud.grid_index[:, 1]] == 0
    labels = label_leaves(cloud, on_leaf)
    (leaf,) = leaf_traits(cloud, labels, plant=on_leaf)
    assert leaf.visible_fraction == pytest.approx(1.0) and leaf.quality == "ok"
    assert leaf.area_cm2 == leaf.area_measured_cm2
    assert abs(leaf.area_cm2 / (mesh_area(v, t) / 100.0) - 1.0) < 0.03


def test_leaf_pixels_the_spectral_camera_missed_are_measured_from_the_depth() -> None:
    """A tilted blade whose far third has no fused point (the spectral camera did not see it):
    from the cloud alone its area reads a third low; with the depth image
    (leaf_traits depth_mm) the unfused pixels that continue its surface are measured with it
    (within 3 % of the mesh's), the soil's are not taken, and the outline there is free."""
    v, t = blade(80.0, 45.0, 4.0, 0.0, 30.0, 0.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    cols = np.nonzero(ids == 0)[1]
    cut = np.percentile(cols, 66)
    missed = (np.arange(ids.shape[1])[None, :] > cut) & np.isfinite(pts[..., 2])
    missed &= np.abs(np.arange(ids.shape[0]) - ids.shape[0] / 2)[:, None] < 60  # soil too
    cloud = _without(station_cloud(pts, ids, {0}), missed)
    on_leaf = ids[cloud.grid_index[:, 0], cloud.grid_index[:, 1]] == 0
    labels = label_leaves(cloud, on_leaf)
    depth = pts[..., 2]
    grown = unfused_leaf_pixels(cloud, labels, depth)
    assert grown[missed & (ids == 0)].min() == 0 and (grown[missed & (ids == 0)] == 0).mean() > 0.97
    assert (grown[ids == 2] < 0).all()  # the soil stays the soil
    truth = mesh_area(v, t) / 100.0
    (alone,) = leaf_traits(cloud, labels, plant=on_leaf)
    (whole,) = leaf_traits(cloud, labels, plant=on_leaf, depth_mm=depth)
    assert alone.area_measured_cm2 < 0.8 * truth
    assert abs(whole.area_measured_cm2 / truth - 1.0) < 0.03, (whole.area_measured_cm2, truth)
    assert whole.visible_fraction > 0.97 and whole.points == alone.points
    with pytest.raises(SegmentationError, match="depth_mm must be the cloud's depth grid"):
        unfused_leaf_pixels(cloud, labels, depth[:-1])
