"""Reference sphere-fit normals, ray-regression plant normals and the normal-fit flag (issue 7)."""

import numpy as np
import pytest

from calibration.reference_data import fit_sphere, reference_normals
from processing.cloud import SpectralCloud
from processing.correction import FLAG_EDGE, FLAG_NORMAL, cloud_normals, correct_cloud, depth_origin
from processing.lightfield import light_field_features, normals_ray, normals_svd

from test_correction_lightfield import angle_err_deg, sphere_cloud


def tilted_plane(h=60, w=80, tilt_deg=55.0, dist=800.0, noise=1.5, seed=0):
    """Organised cloud of a plane tilted ``tilt_deg`` from the view axis, seen by a pinhole at
    the origin, with range noise along the pixel rays (as a depth camera has)."""
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.dstack([(cols - w / 2) / 300.0, (rows - h / 2) / 300.0, np.ones((h, w))])
    n = np.array([0.0, np.sin(np.radians(tilt_deg)), -np.cos(np.radians(tilt_deg))])
    pts = rays * (-dist / (rays @ n))[..., None]
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    pts = pts + unit * np.random.default_rng(seed).normal(0, noise, (h, w, 1))
    return pts, n


def mean_normal(normals):
    m = normals[5:-5, 5:-5].reshape(-1, 3).mean(0)
    return m / np.linalg.norm(m)


def test_fit_sphere_recovers_centre_and_radius():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d[:, 2] = np.abs(d[:, 2])  # a hemisphere's cap only
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.array([10.0, -20.0, 300.0]) + 50.0 * d + rng.normal(0, 0.2, (500, 3))
    c, r, resid = fit_sphere(pts)
    assert np.allclose(c, [10, -20, 300], atol=0.1) and abs(r - 50.0) < 0.1
    assert np.sqrt(np.mean(resid**2)) < 0.3
    with pytest.raises(ValueError, match="4 points"):
        fit_sphere(pts[:3])


def test_reference_normals_on_a_sphere_beat_the_window_fit_at_the_rim():
    pts, true_n = sphere_cloud(noise=0.3)
    mask = np.isfinite(pts).all(-1)
    n, keep = reference_normals(pts, mask, window=7)
    assert keep.sum() > 0.95 * mask.sum()
    e_fit = angle_err_deg(n[keep], true_n[keep])
    e_svd = angle_err_deg(normals_svd(pts, 7)[keep], true_n[keep])
    assert np.median(e_fit) < 0.5 and np.median(e_fit) < 0.5 * np.median(e_svd)


def test_reference_normals_keep_the_window_fit_for_a_non_sphere():
    pts, _ = tilted_plane(noise=0.0)
    mask = np.ones(pts.shape[:2], bool)
    n, keep = reference_normals(pts, mask, window=7)
    assert (
        keep.all()
    )  # no sphere fits a plane (radius out of range): nothing dropped, SVD normals kept
    assert np.allclose(
        np.abs(n[10:-10, 10:-10]), np.abs(normals_svd(pts, 7)[10:-10, 10:-10]), atol=1e-9
    )


def test_ray_normals_unbiased_for_range_noise_where_svd_is_not():
    pts, n_true = tilted_plane()
    ray = mean_normal(normals_ray(pts, np.zeros(3), 7))  # faces the camera, like n_true
    svd = normals_svd(pts, 7)
    svd = mean_normal(svd * np.sign(svd @ n_true)[..., None])
    bias_ray = np.degrees(np.arccos(min(1.0, ray @ n_true)))
    bias_svd = np.degrees(np.arccos(min(1.0, svd @ n_true)))
    assert bias_ray < 0.05 and bias_svd > 4 * bias_ray, (bias_ray, bias_svd)


def test_ray_normals_face_the_camera_and_flag_a_step_by_residual():
    pts, _ = tilted_plane(noise=0.3)
    pts[:, 40:] *= 1.2  # a depth step down the middle
    n, res = normals_ray(pts, np.zeros(3), 7, return_residual=True)
    assert np.all(np.einsum("ijk,ijk->ij", n[5:-5, 5:-5], -pts[5:-5, 5:-5]) > 0)
    assert np.nanmedian(res[:, 10:30]) < 0.6 and np.nanmin(res[10:-10, 38:42]) > 10


def test_cloud_normals_use_the_ray_fit_when_the_depth_camera_is_known():
    pts, n_true = tilted_plane()
    h, w = pts.shape[:2]
    r, c = np.nonzero(np.ones((h, w), bool))
    cloud = SpectralCloud(
        pts[r, c],
        np.ones((h * w, 2), np.float32),
        np.array([700.0, 800.0]),
        grid_index=np.column_stack([r, c]),
        grid_shape=(h, w),
        view_origin_mm=np.zeros(3),
    )
    assert depth_origin(cloud) is None
    n_svd = cloud_normals(cloud)
    cloud.depth_origin_mm = np.zeros(3)
    assert np.allclose(depth_origin(cloud), 0)
    n_ray, resid = cloud_normals(cloud, return_residual=True)
    assert resid is not None and resid.shape == (h * w,)
    assert np.allclose(n_ray.reshape(h, w, 3), normals_ray(pts, np.zeros(3), 7), equal_nan=True)
    assert not np.allclose(n_ray, n_svd, equal_nan=True)
    cloud.depth_origin_mm = np.array([0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="depth_origin_mm"):
        cloud_normals(cloud)


class _Flat:
    """A reference predictor giving a constant rate (the geometry of the flags is under test)."""

    names = light_field_features(
        np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.ones(3), np.ones(3)
    ).names
    method = "test"

    def predict(self, features):
        return np.where(np.isfinite(features).all(1, keepdims=True), 5.0, np.nan) * np.ones(
            (len(features), 2)
        )


def test_correct_cloud_flags_unreliable_normals_at_a_fold():
    pts, _ = tilted_plane(noise=0.3)
    pts[:, 40:] *= 1.2
    h, w = pts.shape[:2]
    r, c = np.nonzero(np.ones((h, w), bool))
    cloud = SpectralCloud(
        pts[r, c],
        np.full((h * w, 2), 20.0, np.float32),
        np.array([700.0, 800.0]),
        grid_index=np.column_stack([r, c]),
        grid_shape=(h, w),
        view_origin_mm=np.zeros(3),
        depth_origin_mm=np.zeros(3),
    )
    lamp = np.array([0.0, 0.0, -100.0])
    # the centred windows (one_sided=False) straddle the step: their fits are flagged
    _, info = correct_cloud(
        cloud, _Flat(), lamp, 1.0, np.zeros(2), np.ones(2), edge_radius_px=0, one_sided=False
    )
    bad = np.any(info["flags"] & FLAG_NORMAL, 1).reshape(h, w)
    assert bad[10:-10, 38:42].all() and not bad[10:-10, 10:30].any()
    # one-sided windows (the default) fit each side of the step alone: good normals, no normal
    # flag; the step itself stays an edge (another surface within two pixels)
    _, info = correct_cloud(cloud, _Flat(), lamp, 1.0, np.zeros(2), np.ones(2), edge_radius_px=2)
    flags = info["flags"].reshape(h, w, -1)
    assert not np.any(flags[10:-10, 10:-10] & FLAG_NORMAL)
    edge = np.any(flags & FLAG_EDGE, -1)
    assert edge[10:-10, 38:42].all() and not edge[10:-10, 10:30].any()
    _, info = correct_cloud(
        cloud,
        _Flat(),
        lamp,
        1.0,
        np.zeros(2),
        np.ones(2),
        edge_radius_px=0,
        normal_residual_factor=None,
    )
    assert not np.any(info["flags"] & FLAG_NORMAL)


def test_features_and_prediction_in_blocks_equal_one_block():
    rng = np.random.default_rng(3)
    p = rng.normal(0, 50, (1000, 3))
    n = rng.normal(0, 1, (1000, 3))
    n[::97] = np.nan
    lamps = np.array([[300.0, 0, 500], [-300.0, 0, 500]])
    a = light_field_features(p, n, np.array([0, -500.0, 600]), lamps, chunk=1 << 16).features
    b = light_field_features(p, n, np.array([0, -500.0, 600]), lamps, chunk=37).features
    assert np.array_equal(a, b, equal_nan=True) and np.isnan(a[::97]).all()
