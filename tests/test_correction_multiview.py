"""Multiview merge (processing.multiview): holder pose, ICP refinement, spread between views."""

import numpy as np
import pytest

from processing.cloud import SpectralCloud
from processing.multiview import holder_pose, merge_views, view_spread


def surface(n=40):
    u, v = np.meshgrid(np.linspace(-60, 60, n), np.linspace(-60, 60, n))
    z = 100 + 15 * np.sin(u / 25) * np.cos(v / 30)
    return np.column_stack([u.ravel() + 30, v.ravel(), z.ravel()])


def views(angles, spectra_fn, shift=None):
    pts_h = surface()
    out = []
    for k, a in enumerate(angles):
        p = holder_pose(a, np.zeros(3)).apply(pts_h)
        if shift is not None and k == 1:
            p = p + shift
        out.append(
            SpectralCloud(
                p,
                spectra_fn(k, pts_h).astype(np.float32),
                np.arange(4.0),
                view_id=k,
                quantity="reflectance",
            )
        )
    return out


def test_holder_pose_rotates_about_axis():
    pose = holder_pose(90.0, np.array([10.0, 0, 0]))
    assert np.allclose(pose.apply(np.array([20.0, 0, 5])), [10.0, 10.0, 5.0])
    assert np.allclose(pose.apply(np.array([10.0, 0, 0])), [10.0, 0, 0])


def test_identical_spectra_have_no_spread_and_merge_one_model():
    angles = [0.0, 20.0, 40.0]
    cl = views(angles, lambda k, p: np.tile([0.1, 0.2, 0.5, 0.6], (len(p), 1)))
    res = merge_views(cl, angles, np.zeros(3), icp=False)
    assert res.spread["voxels_multi_view"] > 100
    assert res.spread["mean_distance"] == pytest.approx(0.0, abs=1e-6)
    assert res.cloud.frame == "holder"
    # every merged point lies on the holder-frame surface
    assert np.abs(res.cloud.points_mm[:, 2] - 100).max() < 20
    assert np.allclose(res.cloud.spectra, [0.1, 0.2, 0.5, 0.6], atol=1e-6)


def test_view_dependent_spectra_spread_measured():
    angles = [0.0, 30.0]
    cl = views(angles, lambda k, p: np.full((len(p), 4), 0.3 + 0.1 * k))
    res = merge_views(cl, angles, np.zeros(3), icp=False)
    assert res.spread["mean_distance"] == pytest.approx(0.1, abs=1e-4)
    both = res.voxel_views == 2
    assert both.sum() > 100 and np.allclose(res.cloud.spectra[both], 0.35, atol=1e-5)


def test_icp_refines_a_misplaced_view():
    angles = [0.0, 25.0]
    cl = views(
        angles,
        lambda k, p: np.tile([0.1, 0.2, 0.3, 0.4], (len(p), 1)),
        shift=np.array([2.0, -1.5, 1.0]),
    )
    res = merge_views(cl, angles, np.zeros(3), icp=True)
    # view 1's correction removes the shift (station -> holder)
    residual = (
        res.view_poses[1].apply(holder_pose(25.0, np.zeros(3)).apply(surface()) + [2.0, -1.5, 1.0])
        - surface()
    )
    assert np.abs(residual).mean() < 0.5
    assert res.icp_rmse_mm[1] < 0.5


def test_bad_input_named():
    with pytest.raises(ValueError, match="holder angles"):
        merge_views(views([0.0], lambda k, p: np.zeros((len(p), 4))), [0.0, 1.0], np.zeros(3))
    with pytest.raises(ValueError, match="no views"):
        merge_views([], [], np.zeros(3))


def test_view_spread_ignores_single_view_voxels():
    keys = [np.array([1, 2, 3]), np.array([3, 4])]
    spec = [np.zeros((3, 2)), np.ones((2, 2))]
    s = view_spread(keys, spec)
    assert s["voxels_multi_view"] == 1 and s["mean_distance"] == pytest.approx(1.0)
