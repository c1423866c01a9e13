"""The correction stage's lattice tests in their fast forms (issue 27) give the answers of their
definitions: processing.lightfield.shadowed (the cast-shadow test, FLAG_SHADOW) those of every
sample moved into the depth camera's frame and projected through the lens, and the shadow a plate
casts on the floor under a lamp; processing.lightfield.surface_edges (FLAG_EDGE) those of the
(q - p) . n tangent-plane offset of every neighbour."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics, Pose
from processing.lightfield import shadowed, surface_edges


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


def _edges_by_definition(p, n, r=2, max_offset_mm=3.0):
    pad = np.pad(p, [(r, r), (r, r), (0, 0)], constant_values=np.nan)
    h, w = p.shape[:2]
    edge = np.zeros((h, w), bool)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            q = pad[dy : dy + h, dx : dx + w]
            off = np.abs(np.einsum("ijk,ijk->ij", q - p, n))
            with np.errstate(invalid="ignore"):
                edge |= ~np.isfinite(q).all(-1) | (off > max_offset_mm)
    return edge & np.isfinite(p).all(-1) & np.isfinite(n).all(-1)


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_surface_edges_equal_the_definition(radius):
    from benchmarks.bench_correction_speed import lattice_image
    from processing.correction import cloud_normals

    cloud, _ = lattice_image((90, 160), n_points=90 * 160 - 500, seed=6)
    h, w = cloud.grid_shape
    r, c = np.asarray(cloud.grid_index).T
    gp = np.full((h, w, 3), np.nan)
    gn = np.full((h, w, 3), np.nan)
    gp[r, c] = cloud.points_mm
    gn[r, c] = cloud_normals(cloud)
    gn[5, 5] = np.nan  # a point without a normal is no edge
    want = _edges_by_definition(gp, gn, radius)
    got = surface_edges(gp, gn, radius)
    assert 0 < want.sum() < want.size and not got[5, 5]
    np.testing.assert_array_equal(got, want)
