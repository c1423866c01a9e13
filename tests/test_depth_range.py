"""The depth sensor's range offset fitted with the depth pose (calibration/depth_range.py): synthetic
gauge corners, so the truth is exact and the test takes well under a second."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.depth_range import bootstrap_range, correct_range, fit_range_offset
from calibration.fit import fit_rigid
from calibration.model import CalibrationError, PushbroomCalibration
from drivers.geometry import Pose

TRUE_POSE = Pose.from_euler_deg([43.0, -41.0, 673.0], [181.2, -0.8, 0.6])  # depth sensor -> station


def gauge_corners() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 000_ gauge's corners (station frame): a 20 x 20 cm board at z = 0 with 1 cm squares, a
    10 x 10 cm cuboid top at z = 50 mm; with (i, j) ids and the plane."""
    i, j = np.meshgrid(np.arange(1, 20), np.arange(1, 20), indexing="ij")
    lower = np.column_stack([i.ravel() * 10.0, j.ravel() * 10.0, np.zeros(i.size)])
    outside = ~((lower[:, 0] > 45) & (lower[:, 0] < 155) & (lower[:, 1] > 45) & (lower[:, 1] < 155))
    lower, lij = lower[outside], np.column_stack([i.ravel(), j.ravel()])[outside]
    i2, j2 = np.meshgrid(np.arange(6, 15), np.arange(6, 15), indexing="ij")
    upper = np.column_stack([i2.ravel() * 10.0, j2.ravel() * 10.0, np.full(i2.size, 50.0)])
    ij = np.concatenate([lij, np.column_stack([i2.ravel(), j2.ravel()])])
    plane = np.r_[np.zeros(len(lower), int), np.ones(len(upper), int)]
    return np.concatenate([lower, upper]), ij, plane


def measured(
    offset_mm: float, noise_mm: float, seed: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    g, ij, plane = gauge_corners()
    p = TRUE_POSE.inverse().apply(g)  # sensor frame
    p = p * ((p[:, 2] + offset_mm) / p[:, 2])[:, None]  # read along each ray, z off by the offset
    p = p + np.random.default_rng(seed).normal(0.0, noise_mm, p.shape)
    return p, g, ij, plane


def test_correct_range_moves_points_along_their_rays():
    p = np.array([[10.0, -20.0, 600.0], [0.0, 0.0, 700.0], [np.nan, 0.0, np.nan]])
    q = correct_range(p, -1.5)
    assert np.allclose(q[:2, 2], [601.5, 701.5])
    assert np.allclose(q[0] / np.linalg.norm(q[0]), p[0] / np.linalg.norm(p[0]))
    assert np.isnan(q[2]).all() == np.isnan(p[2]).all()
    assert correct_range(p, 0.0) is not None and np.array_equal(correct_range(p[:2], 0.0), p[:2])
    assert correct_range(p.reshape(1, 3, 3), 1.0).shape == (1, 3, 3)


def test_a_range_offset_is_measured_from_the_gauge_size_and_no_longer_moves_the_pose():
    """A rigid fit puts a 1 mm range offset into the pose (about 1 mm along the sensor's axis); the
    joint fit recovers the offset within its uncertainty and the pose within 0.1 mm."""
    src, dst, ij, plane = measured(-1.0, 0.1)
    rigid = fit_rigid(src, dst)
    assert np.linalg.norm(rigid.pose.translation - TRUE_POSE.translation) > 0.8
    fit = fit_range_offset(src, dst, rigid.pose)
    assert abs(fit.offset_mm + 1.0) < 3 * fit.offset_sd_mm and fit.offset_sd_mm < 0.1
    assert fit.significant
    assert np.linalg.norm(fit.pose.translation - TRUE_POSE.translation) < 0.1
    clusters = plane * 1_000_000 + (ij[:, 0] // 2) * 1000 + ij[:, 1] // 2
    poses, offsets = bootstrap_range(src, dst, fit, clusters, n=100)
    assert len(poses) == 100 and 0.2 * fit.offset_sd_mm < offsets.std() < 5 * fit.offset_sd_mm
    assert abs(offsets.mean() - fit.offset_mm) < 3 * offsets.std()


def test_no_offset_is_not_significant_and_a_held_rotation_fits_too():
    src, dst, *_ = measured(0.0, 0.1, seed=3)
    rigid = fit_rigid(src, dst)
    fit = fit_range_offset(src, dst, rigid.pose)
    assert abs(fit.offset_mm) < 3 * fit.offset_sd_mm
    src, dst, *_ = measured(-1.0, 0.1, seed=4)
    held = fit_range_offset(src, dst, TRUE_POSE, hold_rotation=True)
    assert (
        np.array_equal(held.pose.rotation, TRUE_POSE.rotation) and abs(held.offset_mm + 1.0) < 0.1
    )


def test_the_offset_is_kept_in_the_calibration_file_and_a_bad_one_is_named():
    cal = PushbroomCalibration(
        station_id="s",
        focal_length_px=1000.0,
        principal_point_px=150.0,
        scan_step_mm=0.6,
        depth_to_camera=Pose(),
        platform_motion_camera=np.array([0.0, 1.0, 0.0]),
        line_pixels=300,
        depth_range_offset_mm=-0.84,
    )
    d = cal.to_dict()
    back = PushbroomCalibration.from_dict(d)
    assert back.depth_range_offset_mm == -0.84
    assert np.allclose(back.depth_points(np.array([[0.0, 0.0, 650.0]])), [[0.0, 0.0, 650.84]])
    d.pop("depth_range_offset_mm")
    assert PushbroomCalibration.from_dict(d).depth_range_offset_mm == 0.0  # older files: no offset
    with pytest.raises(CalibrationError, match="depth_range_offset_mm"):
        PushbroomCalibration.from_dict({**d, "depth_range_offset_mm": "one"})


def wiggled(phase: float, noise_mm: float = 0.05, seed: int = 5):
    """The gauge read by a ToF whose range error wiggles (1 mm, 900 mm period) with ``phase``
    (radians at the board's distance): over the gauge's 50 mm an offset plus a slope."""
    g, ij, plane = gauge_corners()
    p = TRUE_POSE.inverse().apply(g)
    z = p[:, 2]
    err = 1.0 * np.sin(2 * np.pi * (z - 673.0) / 900.0 + phase)
    p = p * ((z + err) / z)[:, None]
    return p + np.random.default_rng(seed).normal(0.0, noise_mm, p.shape), g


def test_the_range_slope_over_the_gauge_is_measured_and_is_what_moves_the_offset_only_pose():
    """At the wiggle's steepest (slope 2 pi / 900 = 0.007 mm/mm; measured 0.0068 +- 0.0001) the
    offset-only fit's pose is off by ~0.07 mm (0.03 mm along y, 0.06 along z); the fit with the
    slope finds the slope and puts the pose within 0.035 mm, and the shift between the two poses
    is about as large as the offset-only pose's error, against it along z (what the uncertainty adds as a measured systematic)."""
    from calibration.depth_range import fit_range_slope

    src, dst = wiggled(0.0)
    fit = fit_range_offset(src, dst, fit_rigid(src, dst).pose)
    off = fit.pose.translation - TRUE_POSE.translation
    assert np.linalg.norm(off) > 0.05
    sl = fit_range_slope(src, dst, fit)
    assert sl.significant and abs(sl.slope - 2 * np.pi / 900.0) < 3 * sl.slope_sd + 5e-4
    assert np.linalg.norm(sl.pose.translation - TRUE_POSE.translation) < 0.035
    shift = sl.pose.translation - fit.pose.translation
    assert np.linalg.norm(shift) > 0.7 * np.linalg.norm(off) and shift[2] * off[2] < 0
    # where the wiggle turns (no slope) the slope is not significant and the poses agree
    src, dst = wiggled(np.pi / 2)
    fit = fit_range_offset(src, dst, fit_rigid(src, dst).pose)
    sl = fit_range_slope(src, dst, fit)
    assert abs(sl.slope) < 0.0015  # a seventh of the steepest
    assert np.linalg.norm(sl.pose.translation - fit.pose.translation) < 0.02
