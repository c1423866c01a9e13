"""processing.lightfield.shadowed (the cast-shadow test, FLAG_SHADOW): the same answers as the
sample-by-sample definition (every sample moved into the depth camera's frame and projected
through the lens), and the shadow a plate casts on the floor under a lamp."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics, Pose
from processing.lightfield import shadowed


def _by_definition(p, lamp, z, intr, pose, start=6.0, step=5.0, max_mm=300.0, tol=3.0, thick=25.0):
    """Each point's samples toward the lamp, moved and projected one by one (as at 85c790a)."""
    inv = pose.inverse()
    steps = np.arange(start, max_mm, step)
    to_l = lamp - p
    dist = np.linalg.norm(to_l, axis=1, keepdims=True)
    d = to_l / np.maximum(dist, 1e-9)
    t = np.minimum(steps[None, :], dist - 1.0)
    cam = inv.apply(p[:, None, :] + d[:, None, :] * t[..., None])
    with np.errstate(divide="ignore", invalid="ignore"):
        px = intr.project(cam)
        col, row = np.rint(px[..., 0]), np.rint(px[..., 1])
    inside = (cam[..., 2] > 0) & (col >= 0) & (col < z.shape[1]) & (row >= 0) & (row < z.shape[0])
    zi = np.full(cam.shape[:2], np.nan)
    zi[inside] = z[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    with np.errstate(invalid="ignore"):
        behind = cam[..., 2] - zi
        return ((behind > tol) & (behind < thick)).any(axis=1)


@pytest.mark.parametrize("distortion", [None, (0.05, -0.01, 0.001, 0.0005, 0.002)])
def test_shadowed_equals_the_definition(distortion):
    from benchmarks.bench_correction_speed import lattice_image

    cloud, kw = lattice_image((90, 160), seed=5)
    z, intr, pose = kw["shadow_depth"]
    if distortion is not None:
        intr = intr.with_distortion(distortion)
    lamp = np.atleast_2d(kw["lamps_mm"])[0]
    pts = np.asarray(cloud.points_mm)
    want = _by_definition(pts, lamp, np.asarray(z, float), intr, pose)
    got = shadowed(pts, lamp, z, intr, pose, chunk=1000)
    assert 0 < want.sum() < len(pts)  # the discs shade part of the surface
    np.testing.assert_array_equal(got, want)


def test_a_plate_shades_the_floor_under_it():
    """A camera 1 m above a floor (z = 0) with a 100 mm plate 300 mm above its centre; the lamp
    straight above: floor points under the plate are shadowed, the others and the plate not."""
    intr = PinholeIntrinsics.from_fov(200, 200, 60.0, 60.0)
    pose = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0]))  # looking down
    rays = intr.pixel_rays()
    z = np.full((200, 200), 1000.0)
    x, y = rays[..., 0] * 700.0, rays[..., 1] * 700.0  # where the plate would be, in the camera
    z[(np.abs(x) < 50) & (np.abs(y) < 50)] = 700.0
    floor = np.array([[0.0, 0.0, 0.0], [20.0, -30.0, 0.0], [200.0, 0.0, 0.0], [0.0, 250.0, 0.0]])
    plate = np.array([[0.0, 0.0, 300.0]])
    lamp = np.array([0.0, 0.0, 900.0])
    got = shadowed(np.vstack([floor, plate]), lamp, z, intr, pose, max_mm=1000.0)
    np.testing.assert_array_equal(got, [True, True, False, False, False])
