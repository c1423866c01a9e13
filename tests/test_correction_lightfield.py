"""Light-field features and normals (processing.lightfield)."""

import time

import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics
from processing.lightfield import (
    feature_names,
    feature_subset,
    light_field_features,
    neighbour_spread,
    normals_cross,
    normals_svd,
    normals_svd_reference,
    orient_normals,
)


def sphere_cloud(h=60, w=80, radius=80.0, dist=400.0, noise=0.0, seed=0):
    """Organised cloud of a sphere seen by a pinhole camera at the origin looking along +z."""
    intr = PinholeIntrinsics(w, h, 120.0, 120.0, (w - 1) / 2, (h - 1) / 2)
    rays = intr.pixel_rays()
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, dist])
    b = d @ c
    disc = b**2 - (c @ c - radius**2)
    t = np.where(disc >= 0, b - np.sqrt(np.clip(disc, 0, None)), np.nan)
    if noise:
        t = t + np.random.default_rng(seed).normal(0, noise, t.shape)
    pts = d * t[..., None]
    true_n = (pts - c) / radius
    return pts, true_n


def angle_err_deg(a, b):
    ok = np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
    cos = np.abs(np.einsum("...i,...i->...", a[ok], b[ok]))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_svd_normals_equal_literal_svd_and_truth():
    pts, true_n = sphere_cloud()
    fast = normals_svd(pts)
    ref = normals_svd_reference(pts)
    both = np.isfinite(fast).all(-1) & np.isfinite(ref).all(-1)
    assert both.sum() > 1000
    assert np.allclose(np.isfinite(fast).all(-1), np.isfinite(ref).all(-1))
    assert angle_err_deg(fast, ref).max() < 1e-4
    # interior points (full windows) follow the sphere within a fraction of a degree
    err = angle_err_deg(fast, true_n)
    assert np.median(err) < 0.3


def test_cross_normals_close_to_svd_on_noisy_sphere():
    pts, true_n = sphere_cloud(noise=0.2)
    e_svd = angle_err_deg(normals_svd(pts), true_n)
    e_cross = angle_err_deg(normals_cross(pts), true_n)
    assert np.median(e_svd) < 8 and np.median(e_cross) < 12
    # the 3x3 plane fit averages more points: less noise than the 4-neighbour cross product
    assert np.median(e_svd) < np.median(e_cross)


def test_quality_flags_depth_discontinuity():
    pts, _ = sphere_cloud()
    pts[:, 40:] += [0, 0, 300.0]  # a step in depth down the middle
    spread = neighbour_spread(pts)
    assert np.nanmin(spread[20:40, 39:41]) > 250
    assert np.nanmax(spread[20:40, 25:35]) < 10
    pts2, _ = sphere_cloud(noise=0.5)
    _, q_noisy = normals_svd(pts2, return_quality=True)
    _, q_clean = normals_svd(sphere_cloud()[0], return_quality=True)
    assert np.nanmedian(q_noisy) > 5 * np.nanmedian(q_clean)


def test_invalid_input_named():
    with pytest.raises(ValueError, match="H, W, 3"):
        normals_svd(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="window"):
        normals_svd(np.zeros((5, 5, 3)), window=4)


def test_features_geometry_by_hand():
    p = np.array([[0.0, 0.0, 0.0]])
    n = np.array([[0.0, 0.0, -1.0]])  # points away from the viewer: must be flipped
    lamp = np.array([[100.0, 0.0, 100.0]])
    view = np.array([0.0, 100.0, 100.0])
    lf = light_field_features(p, n, view, lamp)
    assert lf.names == ["d_p", "d_v", "theta_p", "theta_v", "theta", "x", "y", "z"]
    f = dict(zip(lf.names, lf.features[0]))
    assert f["d_p"] == pytest.approx(np.sqrt(2) * 100)
    assert f["d_v"] == pytest.approx(np.sqrt(2) * 100)
    assert f["theta_p"] == pytest.approx(45.0)
    assert f["theta_v"] == pytest.approx(45.0)
    assert f["theta"] == pytest.approx(90.0)  # light along +x, view along +y
    # a lamp below the surface: incidence beyond 90 degrees
    lf2 = light_field_features(p, n, view, np.array([[0.0, 0.0, -50.0]]))
    assert lf2.features[0, 2] == pytest.approx(180.0)


def test_features_several_lamps_and_per_point_view():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 3)) * 10
    n = rng.normal(size=(50, 3))
    lamps = np.array([[-60.0, 0, 500], [360.0, 0, 500]])
    views = p + rng.normal(size=(50, 3)) * 5 + [0, 0, 700]
    lf = light_field_features(p, n, views, lamps)
    assert lf.names == feature_names(2)
    assert lf.features.shape == (50, 11)
    one = light_field_features(p, n, views, lamps[1:])
    # lamp 1's columns equal the single-lamp features
    idx = {
        k: lf.names.index(k) for k in ("d_p[1]", "theta_p[1]", "theta[1]", "d_v", "theta_v", "x")
    }
    assert np.allclose(lf.features[:, idx["d_p[1]"]], one.features[:, 0])
    assert np.allclose(lf.features[:, idx["theta_p[1]"]], one.features[:, 2])
    assert np.allclose(lf.features[:, idx["theta[1]"]], one.features[:, 4])
    assert np.allclose(lf.features[:, idx["theta_v"]], one.features[:, 3])
    assert np.all(lf.features[:, idx["theta_v"]] <= 90.0 + 1e-9)
    assert feature_subset(lf.names, "3") == [8, 9, 10]
    assert len(feature_subset(lf.names, "5")) == 8


def test_nan_normals_give_nan_rows():
    p = np.zeros((3, 3))
    n = np.array([[0, 0, 1.0], [np.nan] * 3, [0, 0, 1.0]])
    lf = light_field_features(
        p + [[0, 0, 0], [1, 0, 0], [2, 0, 0]], n, np.array([0, 0, 100.0]), np.array([10.0, 0, 100])
    )
    assert lf.valid.tolist() == [True, False, True]


def test_orient_normals():
    n = orient_normals(
        np.array([[0, 0, 1.0], [0, 0, -1.0]]), np.zeros((2, 3)), np.array([0, 0, -5.0])
    )
    assert n[:, 2].tolist() == [-1.0, -1.0]


def test_fast_normals_faster_than_literal_svd():
    pts, _ = sphere_cloud(120, 160)

    def seconds(fn) -> float:
        t0 = time.perf_counter()
        fn(pts)
        return time.perf_counter() - t0

    t_fast, t_ref, t_cross = (
        seconds(normals_svd),
        seconds(normals_svd_reference),
        seconds(normals_cross),
    )
    assert t_fast < t_ref and t_cross < t_ref
