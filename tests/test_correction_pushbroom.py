"""Pushbroom geometry for light-field features (calibration.reference_data.pushbroom_points): each
depth point is placed where the platform had carried it when the line camera imaged it."""

import numpy as np
import pytest

from calibration.model import PushbroomCalibration
from calibration.reference_data import pushbroom_points
from drivers.geometry import PinholeIntrinsics, Pose
from processing.cloud import SpectralCloud
from processing.correction import cloud_features


def calibration():
    down = Pose(
        np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 700.0])
    )  # looking down, station frame
    return PushbroomCalibration(
        "pb",
        2000.0,
        100.0,
        0.25,
        Pose(),
        np.array([0.0, 1.0, 0.0]),
        200,
        camera_pose_station=down,
        depth_pose_station=down,
        depth_intrinsics=PinholeIntrinsics(40, 30, 50.0, 50.0, 19.5, 14.5),
    )


def test_points_at_imaging_lie_in_the_view_plane():
    cal = calibration()
    depth = np.full((30, 40), 600.0)
    lines = np.linspace(-200.0, 200.0, 1601)
    g = pushbroom_points(depth, cal, 10.0, lines)
    # the view plane of this camera is station y = 0: every point is imaged there
    assert np.allclose(g["points_at_imaging"][..., 1], 0.0, atol=1e-9)
    assert np.allclose(g["points_at_imaging"][..., [0, 2]], g["points_at_depth"][..., [0, 2]])
    # and u follows the recorded positions: p* = p_d + station y at depth time
    p_star = 10.0 + g["points_at_depth"][..., 1]
    assert np.allclose(g["u"], np.interp(p_star, lines, np.arange(len(lines))))


def test_features_with_per_point_view_origins():
    cal = calibration()
    g = pushbroom_points(np.full((30, 40), 600.0), cal, 0.0, np.linspace(-200.0, 200.0, 801))
    pts = g["points_at_imaging"].reshape(-1, 3)
    at_depth = g["points_at_depth"].reshape(-1, 3)
    cam = cal.camera_pose_station.translation
    rows, cols = np.mgrid[0:30, 0:40]
    # processing.fusion's convention: rigid depth-time points, the imaging shift, and the camera
    # centre relative to the point at imaging time
    cloud = SpectralCloud(
        at_depth,
        np.zeros((len(pts), 2), np.float32),
        np.array([500.0, 600.0]),
        grid_index=np.column_stack([rows.ravel(), cols.ravel()]),
        grid_shape=(30, 40),
        view_origin_mm=cam - pts,
        imaging_shift_mm=pts - at_depth,
    )
    lf = cloud_features(cloud, np.array([[-60.0, -6.0, 520.0], [366.0, -6.0, 520.0]]), window=3)
    f = dict(zip(lf.names, lf.features[lf.valid].T))
    assert lf.names[:2] == ["d_p[0]", "d_p[1]"] and len(lf.names) == 11
    # a flat floor at z = 100 seen from straight above in the view plane: theta_v = angle to the camera
    expect = np.degrees(np.arctan2(np.abs(pts[lf.valid, 0]), 600.0))
    assert np.allclose(f["theta_v"], expect, atol=1e-3)


def test_depth_frame_cloud_refused():
    cloud = SpectralCloud(
        np.zeros((3, 3)),
        np.zeros((3, 1), np.float32),
        np.array([500.0]),
        view_origin_mm=np.zeros(3),
        frame="depth",
    )
    with pytest.raises(ValueError, match="station-frame"):
        cloud_features(cloud, np.array([[0.0, 0, 500]]))


def test_missing_calibration_parts_named():
    cal = calibration()
    cal.depth_intrinsics = None
    with pytest.raises(ValueError, match="depth_intrinsics"):
        pushbroom_points(np.full((30, 40), 600.0), cal, 0.0, np.linspace(-200.0, 200.0, 801))
