"""Calibration: gauge model and the fits on synthetic correspondences (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.fit import (
    axis_aligned,
    check_points,
    fit_from_points,
    fit_line_camera,
    fit_rigid,
    platform_motion_camera,
    scan_step,
)
from calibration.gauge import Gauge
from calibration.model import CalibrationError, PushbroomCalibration
from drivers.geometry import Pose
from drivers.sim.scene import gauge_scene


def test_gauge_agrees_with_sim_scene():
    g = Gauge((61.0, 14.0, 2.0), board_mm=4.0)
    scene = gauge_scene((61.0, 14.0, 2.0), board_mm=4.0)
    for plane in ("lower", "upper"):
        np.testing.assert_allclose(g.corners(plane), scene.gauge_corners[plane])
        np.testing.assert_array_equal(g.plane_ids(plane), scene.gauge_corner_ids[plane])
    assert len(g.corners("lower")) == 240 and len(g.corners("upper")) == 81
    # square colours agree with the sim's printed chessboards
    low = next(o for o in scene.objects if o.name == "gauge_lower").material.checker
    assert low.frame.translation[0] == g.origin_mm[0] and g.square_is_white([[0, 0]])[0]
    assert list(
        g.plane_of([[0, 3], [4, 4], [5, 7], [6, 6], [14, 14], [15, 10], [19, 19], [20, 1]])
    ) == [-1, 0, -1, 1, 1, -1, 0, -1]


def _camera(height: float = 755.0, f: float = 2710.0, cv: float = 388.4):
    pose = Pose.from_euler_deg((153.0, -6.06, height), (179.6, 0.35, -0.5))
    return pose, f, cv


def _observe(pose: Pose, f: float, cv: float, g: np.ndarray, positions: np.ndarray) -> np.ndarray:
    r = pose.rotation
    p = (g - pose.translation) @ r[:, 1] / r[1, 1]
    x = (g - p[:, None] * np.array([0.0, 1.0, 0.0]) - pose.translation) @ r
    return np.column_stack(
        [np.interp(p, positions, np.arange(len(positions))), f * x[:, 0] / x[:, 2] + cv]
    )


def _positions(n: int = 900, ripple: float = 0.05) -> np.ndarray:
    # uneven motion: a speed ripple the recorded positions capture
    k = np.arange(n)
    return 20.0 + 0.234 * k + 0.234 * ripple * 40 * np.sin(k / 40)


@pytest.mark.parametrize("height,f", [(755.0, 2710.0), (640.0, 2300.0)])
def test_line_camera_fit_recovers_synthetic_camera(height, f):
    g = Gauge()
    pts = np.vstack([g.corners("lower"), g.corners("upper")])
    pos = _positions()
    pose, f_true, cv = _camera(height, f)
    uv = _observe(pose, f_true, cv, pts, pos)
    fit = fit_line_camera(uv[:, 0], uv[:, 1], pts, pos)
    assert abs(fit.focal_length_px / f_true - 1) < 1e-6
    assert abs(fit.principal_point_px - cv) < 1e-4
    np.testing.assert_allclose(fit.pose.translation, pose.translation, atol=1e-4)
    assert np.degrees(Rotation.from_matrix(pose.rotation.T @ fit.pose.rotation).magnitude()) < 1e-5
    assert np.abs(fit.residual_v).max() < 1e-5 and np.abs(fit.residual_u).max() < 1e-5


def test_line_camera_fit_with_noise_and_outliers():
    rng = np.random.default_rng(1)
    g = Gauge()
    pts = np.vstack([g.corners("lower"), g.corners("upper")])
    pos = _positions()
    pose, f, cv = _camera()
    uv = _observe(pose, f, cv, pts, pos) + rng.normal(0, 0.03, (len(pts), 2))
    uv[:5] += 6.0  # five corners gone wrong
    fit = fit_line_camera(uv[:, 0], uv[:, 1], pts, pos)
    assert not fit.inlier[:5].any() and fit.inlier[5:].mean() > 0.97
    assert abs(fit.focal_length_px / f - 1) < 5e-4
    assert np.linalg.norm(fit.pose.translation - pose.translation) < 0.5


def test_degenerate_input_is_refused():
    g = Gauge()
    low = g.corners("lower")
    pos = _positions()
    pose, f, cv = _camera()
    uv = _observe(pose, f, cv, low, pos)
    with pytest.raises(CalibrationError, match="coplanar"):
        fit_line_camera(uv[:, 0], uv[:, 1], low, pos)
    pts = np.vstack([low[:3], g.corners("upper")[:2]])
    with pytest.raises(CalibrationError, match="at least 6"):
        fit_line_camera(uv[:5, 0], uv[:5, 1], pts, pos)
    bad = np.vstack([low, g.corners("upper")])
    bad[7, 2] = np.nan
    with pytest.raises(CalibrationError, match="point 7 is not finite"):
        check_points("gauge points", bad, 6)
    all_pts = np.vstack([low, g.corners("upper")])
    uv2 = _observe(pose, f, cv, all_pts, pos)
    with pytest.raises(CalibrationError, match="reverses at line 100"):
        p2 = pos.copy()
        p2[100] = p2[99] - 0.1
        fit_line_camera(uv2[:, 0], uv2[:, 1], all_pts, p2)
    # lines recorded while the stage stood still (before it starts) are accepted
    p3 = np.concatenate([np.full(5, pos[0]), pos])
    fit = fit_line_camera(uv2[:, 0] + 5, uv2[:, 1], all_pts, p3)
    assert abs(fit.focal_length_px / f - 1) < 1e-6


def test_rigid_fit_and_axis_snap():
    rng = np.random.default_rng(2)
    src = rng.uniform(-100, 100, (50, 3))
    true = Pose.from_euler_deg((43.0, -41.0, 673.0), (181.2, -0.8, 0.6))
    dst = true.apply(src)
    dst[3] += 30.0  # an outlier
    fit = fit_rigid(src, dst)
    assert not fit.inlier[3] and fit.inlier.sum() == 49
    np.testing.assert_allclose(fit.pose.translation, true.translation, atol=1e-6)
    np.testing.assert_allclose(axis_aligned(true.rotation), np.diag([1.0, -1.0, -1.0]))


def test_fit_from_points_recovers_the_model():
    cam, f, cv = _camera()
    depth = Pose.from_euler_deg((43.0, -41.0, 673.0), (181.2, -0.8, 0.6))
    d2c = cam.inverse().compose(depth)
    true = PushbroomCalibration("t", f, cv, 0.234, d2c, platform_motion_camera(cam), 782)
    g = Gauge()
    rng = np.random.default_rng(3)
    pts_st = np.vstack(
        [
            g.corners("lower")[rng.choice(240, 12, replace=False)],
            g.corners("upper")[rng.choice(81, 8, replace=False)],
        ]
    )
    xyz = depth.inverse().apply(pts_st)
    p_star, v, _ = true.project(xyz, 0.0)
    u = p_star / true.scan_step_mm
    cal = fit_from_points(u, v, xyz, station_id="s1")
    assert abs(cal.focal_length_px / f - 1) < 1e-6 and abs(cal.scan_step_mm / 0.234 - 1) < 1e-6
    p2, v2, _ = cal.project(xyz, 0.0)
    np.testing.assert_allclose(p2 / cal.scan_step_mm, u, atol=1e-5)
    np.testing.assert_allclose(v2, v, atol=1e-5)
    np.testing.assert_allclose(cal.depth_to_camera.translation, d2c.translation, atol=1e-3)
    assert cal.rms_u_px < 1e-5 and cal.station_id == "s1" and len(cal.residuals) == 20
    with pytest.raises(CalibrationError, match="coplanar"):
        low = depth.inverse().apply(g.corners("lower")[::23][:10])
        fit_from_points(u[:10], v[:10], low)


def test_scan_step_is_the_median_line_step():
    assert scan_step(_positions(ripple=0.0)) == pytest.approx(0.234)
    with pytest.raises(CalibrationError, match="did not move"):
        scan_step(np.full(10, 5.0))


def test_fit_from_points_orthogonal_motion():
    cam = Pose.from_euler_deg((150.0, 0.0, 750.0), (180.0, 0.7, 0.0))  # square to the travel
    depth = Pose.from_euler_deg((40.0, -40.0, 670.0), (181.0, -0.5, 0.5))
    m = platform_motion_camera(cam)
    assert abs(abs(m[1]) - 1) < 1e-12
    true = PushbroomCalibration("t", 2700.0, 390.0, 0.234, cam.inverse().compose(depth), m, 782)
    g = Gauge()
    pts = np.vstack([g.corners("lower")[::30], g.corners("upper")[::20]])
    xyz = depth.inverse().apply(pts)
    p_star, v, _ = true.project(xyz, 0.0)
    cal = fit_from_points(p_star / 0.234, v, xyz, motion="orthogonal")
    assert abs(cal.focal_length_px / 2700.0 - 1) < 1e-6 and cal.rms_v_px < 1e-5
    with pytest.raises(CalibrationError, match="motion must be"):
        fit_from_points(p_star / 0.234, v, xyz, motion="sideways")


def test_depth_points_at_corners_on_noisy_planes_with_a_step():
    from calibration.corners import depth_points_at
    from drivers.geometry import PinholeIntrinsics

    intr = PinholeIntrinsics(120, 100, 365.0, 365.0, 59.5, 49.5)
    rays = intr.pixel_rays()
    n, d = np.array([0.05, -0.03, 1.0]), 680.0  # a tilted plane n.X = d
    z = d / (rays @ n)
    z[:, 70:] = 630.0  # a second surface (the cuboid top) beside it
    rng = np.random.default_rng(4)
    noisy = (z + rng.normal(0, 2.0, z.shape)).astype(np.float32)
    noisy[rng.random(z.shape) < 0.05] = np.nan  # dropouts
    rc = np.array([[40.3, 30.7], [60.2, 66.6], [20.9, 50.1]])  # the second is 3.4 px from the step
    pts, ok = depth_points_at(noisy, intr, rc, radius_px=3.0)
    assert ok.all()
    ray = np.column_stack(
        [(rc[:, 1] - intr.cx) / intr.fx, (rc[:, 0] - intr.cy) / intr.fy, np.ones(3)]
    )
    true = ray * (d / (ray @ n))[:, None]
    assert np.abs(pts - true).max() < 1.5  # 2 mm per-pixel noise, ~25 pixels
    _, ok2 = depth_points_at(np.full_like(noisy, np.nan), intr, rc, radius_px=3.0)
    assert not ok2.any()


def _z_over_seeds(seeds: range, pattern_px: float = 0.05) -> np.ndarray:
    """Per seed, the focal length's and principal point's errors over their reported standard
    uncertainties, for corners with a fixed pattern per pixel (every corner a pixel images shares
    its error, as the pixel's gain and dark pattern make it) and a little independent noise."""
    g = Gauge()
    pts = np.vstack([g.corners("lower"), g.corners("upper")])
    pos = _positions()
    pose, f, cv = _camera()
    z = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        uv = _observe(pose, f, cv, pts, pos)
        pixel_error = rng.normal(0.0, pattern_px, 1000)
        uv[:, 1] += pixel_error[np.clip(np.round(uv[:, 1]).astype(int), 0, 999)]
        uv += rng.normal(0.0, 0.005, uv.shape)
        fit = fit_line_camera(uv[:, 0], uv[:, 1], pts, pos, distortion=False)
        sd = np.sqrt(np.diag(fit.covariance))
        z.append([(fit.focal_length_px - f) / sd[6], (fit.principal_point_px - cv) / sd[7]])
    return np.array(z)


def test_the_line_camera_uncertainty_counts_errors_shared_along_pixel_columns(monkeypatch):
    """A pixel's fixed pattern is shared by every gauge corner it images, along the whole scan:
    the covariance clustered by pixel column (and line) brings the focal length's and principal
    point's errors near their reported uncertainties (measured over 20 seeds: RMS error/sigma
    1.86 and 1.23, 0.72 of them inside the 95 % interval: the sandwich over ~100 column clusters
    still runs a little small); clustered by 2 x 2 gauge squares alone they were 5.8 and 3.6
    sigmas off (0.45 inside)."""
    import calibration.fit as fit_module

    with_columns = _z_over_seeds(range(20))
    monkeypatch.setattr(fit_module, "larger_covariance", lambda a, b: a)
    blocks_only = _z_over_seeds(range(20))
    rms = lambda z: np.sqrt((z**2).mean(0))  # noqa: E731
    cover = lambda z: float((np.abs(z) <= 1.96).mean())  # noqa: E731
    assert np.all(rms(with_columns) < 2.0) and cover(with_columns) >= 0.7, with_columns
    assert np.all(rms(blocks_only) > 2 * rms(with_columns)), (rms(blocks_only), rms(with_columns))
    assert cover(blocks_only) < cover(with_columns) - 0.2
