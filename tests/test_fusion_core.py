"""Unit tests of the pure fusion, depth-grid and trait code on synthetic arrays (no sim)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calibration.model import PushbroomCalibration
from drivers.geometry import PinholeIntrinsics, Pose
from processing.cloud import SpectralCloud
from processing.depthgrid import grid_triangles
from processing.fusion import (
    FusionError,
    FusionOptions,
    fuse_pushbroom,
    monotonic_positions,
    sample_cube,
    zbuffer_occluded,
)
from processing.segmentation import label_leaves, ndvi, SegmentationError, band_index
from processing.traits import leaf_traits


def ramp_cube(lines=40, pixels=30, bands=5, dtype=np.float32):
    u, v, b = np.meshgrid(np.arange(lines), np.arange(pixels), np.arange(bands), indexing="ij")
    return (3.0 * u + 7.0 * v + 100.0 * b + 10).astype(dtype)


def test_bilinear_sampling_is_exact_on_a_ramp_and_streaming_changes_nothing() -> None:
    cube = ramp_cube()
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 39, 500)
    v = rng.uniform(0, 29, 500)
    got = sample_cube(cube, u, v)
    want = 3.0 * u[:, None] + 7.0 * v[:, None] + 100.0 * np.arange(5)[None] + 10
    np.testing.assert_allclose(got, want, rtol=1e-5)
    line_bytes = 30 * 5 * 4
    np.testing.assert_allclose(sample_cube(cube, u, v, block_bytes=3 * line_bytes), got, rtol=1e-6)
    # the edges: u = last line, v = last pixel
    np.testing.assert_allclose(
        sample_cube(cube, np.array([39.0]), np.array([29.0]))[0],
        3 * 39 + 7 * 29 + 100 * np.arange(5) + 10,
    )


def test_sampling_streams_a_memmap_and_releases_its_pages(tmp_path) -> None:
    cube = ramp_cube(200, 64, 16, np.uint16)
    path = tmp_path / "cube.u16"
    cube.tofile(path)
    mm = np.memmap(path, np.uint16, "r", shape=cube.shape)
    u = np.linspace(0, 199, 300)
    v = np.linspace(0, 63, 300)
    got = sample_cube(mm, u, v, block_bytes=20 * 64 * 16 * 2)
    np.testing.assert_allclose(got, sample_cube(cube, u, v), rtol=1e-6)
    assert np.array_equal(np.asarray(mm), cube)  # the file is untouched by madvise


def test_sampling_reads_only_the_lines_it_needs() -> None:
    class Spy(np.ndarray):
        reads: list = []

        def __getitem__(self, item):
            if isinstance(item, slice):
                Spy.reads.append((item.start, item.stop))
            return super().__getitem__(item)

    cube = ramp_cube(400, 8, 2).view(Spy)
    sample_cube(
        cube, np.array([10.2, 11.0, 390.5]), np.array([1.0, 2.0, 3.0]), block_bytes=20 * 8 * 2 * 4
    )
    lines_read = sum(b - a for a, b in Spy.reads)
    assert lines_read <= 2 * 20 + 2, Spy.reads


def test_zbuffer_keeps_the_nearer_of_two_points_on_one_cube_pixel() -> None:
    u = np.array([5.1, 4.9, 5.0, 9.0])
    v = np.array([3.0, 3.2, 2.9, 3.0])
    dist = np.array([700.0, 650.0, 651.0, 500.0])
    occ = zbuffer_occluded(u, v, dist, np.ones(4, bool), pixels=10, tolerance_mm=3.0)
    assert occ.tolist() == [
        True,
        False,
        False,
        False,
    ]  # 651 is within tolerance of 650: same surface


def test_positions_with_small_noise_are_smoothed_and_a_reversal_is_an_error() -> None:
    pos = np.arange(100) * 1.0
    assert monotonic_positions(pos)[1] is False
    noisy = pos + np.random.default_rng(1).normal(0, 0.4, 100)
    smooth, smoothed = monotonic_positions(noisy)
    assert smoothed and np.all(np.diff(smooth) > 0)
    back = np.r_[pos[:50], pos[49::-1]]
    with pytest.raises(FusionError, match="not monotonic: line"):
        monotonic_positions(back)


def _flat_setup(lines=50, pixels=40):
    """A camera looking straight down at a plane, the depth sensor beside it; platform moves -Y."""
    cam = Pose.from_euler_deg((0.0, 0.0, 500.0), (180.0, 0.0, 0.0))
    dep = Pose.from_euler_deg((20.0, 0.0, 500.0), (180.0, 0.0, 0.0))
    cal = PushbroomCalibration(
        "s",
        100.0,
        (pixels - 1) / 2,
        1.0,
        cam.inverse().compose(dep),
        cam.rotation.T @ np.array([0.0, -1.0, 0.0]),
        pixels,
        depth_pose_station=dep,
    )
    intr = PinholeIntrinsics(32, 24, 40.0, 40.0, 15.5, 11.5)
    return cal, intr


def test_bad_inputs_name_the_field() -> None:
    cal, intr = _flat_setup()
    depth = np.full((24, 32), 500.0, np.float32)
    cube = np.zeros((50, 41, 3), np.uint16)
    with pytest.raises(FusionError, match="41 pixels per line"):
        fuse_pushbroom(depth, intr, cal, 0.0, cube, np.arange(50.0))
    cube = np.zeros((50, 40, 3), np.uint16)
    with pytest.raises(FusionError, match="line_positions_mm has shape"):
        fuse_pushbroom(depth, intr, cal, 0.0, cube, np.arange(49.0))
    with pytest.raises(FusionError, match="wavelengths_nm has 2"):
        fuse_pushbroom(depth, intr, cal, 0.0, cube, np.arange(50.0), np.array([1.0, 2.0]))
    with pytest.raises(FusionError, match="depth_mm has shape"):
        fuse_pushbroom(depth[:10], intr, cal, 0.0, cube, np.arange(50.0))
    with pytest.raises(FusionError, match="occlusion"):
        fuse_pushbroom(
            depth, intr, cal, 0.0, cube, np.arange(50.0) - 25, options=FusionOptions(occlusion="x")
        )


def test_fusion_of_a_flat_scene_samples_the_line_the_point_crossed() -> None:
    """Analytic check: a plane 500 mm below both sensors; the cube's value is the line's
    stage position, so every fused point's spectrum must equal its own p*, and the
    counts must add up (invalid, outside the scan and fused)."""
    cal, intr = _flat_setup()
    depth = np.full((24, 32), 500.0, np.float32)
    depth[0, :5] = np.nan
    positions = -25.0 + np.cumsum(np.r_[0, np.linspace(0.5, 1.5, 49)])  # accelerating stage
    cube = np.repeat(np.repeat(positions[:, None, None], 40, 1), 2, 2).astype(np.float32) + 1000
    cloud = fuse_pushbroom(depth, intr, cal, 0.0, cube, positions, np.array([670.0, 800.0]))
    np.testing.assert_allclose(
        cloud.spectra[:, 0] - 1000, cloud.attributes["stage_position_mm"], atol=1e-3
    )
    c = cloud.meta["counts"]
    assert c["invalid_depth"] == 5
    assert (
        c["invalid_depth"]
        + c["outside_scan"]
        + c["outside_line"]
        + c["behind_camera"]
        + c["fused"]
        + c.get("occluded_zbuffer", 0)
        + c.get("flying_pixels", 0)
        + c.get("occluded_raycast", 0)
        == 24 * 32
    )
    # station-frame points lie on the plane z = 0; the view vector reaches the camera height
    np.testing.assert_allclose(cloud.points_mm[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(cloud.view_origin_mm[:, 2], 500.0, atol=1e-6)


def tilted_disc_cloud(incl_deg=40.0, radius=40.0, z0=600.0, n=240):
    """A flat disc tilted by ``incl_deg`` about X, seen from straight above by a pinhole depth
    camera: analytic area pi r^2, inclination incl_deg."""
    intr = PinholeIntrinsics(n, n, 300.0, 300.0, (n - 1) / 2, (n - 1) / 2)
    rays = intr.pixel_rays()
    t = np.radians(incl_deg)
    # plane through (0, 0, z0) in the camera frame (z down the view): normal (0, sin t, cos t)
    nrm = np.array([0.0, np.sin(t), np.cos(t)])
    s = (z0 * nrm[2]) / (rays @ nrm)
    pts = rays * s[..., None]
    local = pts - np.array([0, 0, z0])
    e1 = np.array([1.0, 0, 0])
    e2 = np.cross(nrm, e1)
    inside = (local @ e1) ** 2 + (local @ e2) ** 2 <= radius**2
    rows, cols = np.nonzero(inside)
    p = pts[rows, cols]
    # station frame: camera looking down (camera z = -Z), 700 mm up
    pose = Pose.from_euler_deg((0.0, 0.0, 700.0), (180.0, 0.0, 0.0))
    spectra = np.tile([0.05, 0.5], (len(p), 1)).astype(np.float32)
    cloud = SpectralCloud(
        pose.apply(p),
        spectra,
        np.array([670.0, 800.0]),
        np.stack([rows, cols], 1),
        (n, n),
        frame="station",
        depth_pose_station=pose,
        depth_intrinsics=intr,
    )
    return cloud


@pytest.mark.parametrize("incl", [0.0, 35.0, 63.1])
def test_traits_of_a_tilted_disc(incl) -> None:
    cloud = tilted_disc_cloud(incl)
    labels = label_leaves(cloud, np.ones(len(cloud), bool))
    assert set(np.unique(labels)) == {0}
    (t,) = leaf_traits(cloud, labels)
    area = np.pi * 40.0**2 / 100.0
    assert abs(t.area_cm2 - area) / area < 0.01, (t.area_cm2, area)
    assert t.area_mesh_cm2 < t.area_cm2
    assert abs(t.inclination_deg - incl) < 0.1
    assert abs(t.ndvi_mean - (0.45 / 0.55)) < 1e-6


def test_depth_jumps_split_leaves_and_cut_triangles() -> None:
    a = tilted_disc_cloud(20.0, radius=20.0, z0=600.0)
    # a second disc 30 mm nearer the camera, overlapping the first in the image
    b = tilted_disc_cloud(20.0, radius=15.0, z0=570.0)
    in_b = {tuple(x) for x in b.grid_index}
    keep_a = np.array([tuple(g) not in in_b for g in a.grid_index])
    pts = np.vstack([a.points_mm[keep_a], b.points_mm])
    gi = np.vstack([a.grid_index[keep_a], b.grid_index])
    both = SpectralCloud(
        pts,
        np.vstack([a.spectra[keep_a], b.spectra]),
        a.wavelengths_nm,
        gi,
        a.grid_shape,
        frame=a.frame,
        depth_pose_station=a.depth_pose_station,
        depth_intrinsics=a.depth_intrinsics,
    )
    labels = label_leaves(both, np.ones(len(both), bool))
    assert len(set(labels[labels >= 0])) == 2
    assert len(set(labels[len(pts) - len(b.points_mm) :])) == 1
    # without the jump cut (and the smaller-step cut) they would be one part
    assert (
        len(
            set(
                label_leaves(
                    both, np.ones(len(both), bool), max_stretch=1e6, max_kink=None
                ).tolist()
            )
            - {-1}
        )
        == 1
    )


def _two_discs(gap_mm: float, noise_mm: float = 0.0) -> SpectralCloud:
    """A flat disc with a smaller one ``gap_mm`` above it, overlapping it in the image."""
    a = tilted_disc_cloud(0.0, radius=20.0, z0=600.0)
    b = tilted_disc_cloud(0.0, radius=12.0, z0=600.0 - gap_mm)
    shift = np.array([5, 5])  # b off the centre of a (10 px radius), over its rim
    b_gi = b.grid_index + shift
    in_b = {tuple(x) for x in b_gi}
    keep_a = np.array([tuple(g) not in in_b for g in a.grid_index])
    pose, intr = a.depth_pose_station, a.depth_intrinsics
    assert pose is not None and intr is not None
    depth = np.full(a.grid_shape, np.nan)
    depth[a.grid_index[keep_a, 0], a.grid_index[keep_a, 1]] = pose.inverse().apply(
        a.points_mm[keep_a]
    )[:, 2]
    ok = (b_gi[:, 0] < a.grid_shape[0]) & (b_gi[:, 1] < a.grid_shape[1])
    depth[b_gi[ok, 0], b_gi[ok, 1]] = pose.inverse().apply(b.points_mm[ok])[:, 2]
    depth += np.random.default_rng(3).normal(0.0, noise_mm, depth.shape)
    rows, cols = np.nonzero(np.isfinite(depth))
    pts = intr.unproject(depth)[rows, cols]
    spectra = np.tile([0.05, 0.5], (len(pts), 1)).astype(np.float32)
    return SpectralCloud(
        pose.apply(pts),
        spectra,
        a.wavelengths_nm,
        np.stack([rows, cols], 1),
        a.grid_shape,
        meta=a.meta,
        frame=a.frame,
        depth_pose_station=pose,
        depth_intrinsics=intr,
    )


@pytest.mark.parametrize("gap_mm", [3.0, 6.0])
def test_a_leaf_lying_a_few_mm_over_another_is_its_own_leaf(gap_mm) -> None:
    """Issue 16: steps smaller than the jump rule's (10 mm at these 2.5 mm pixels) joined leaves
    lying on one another; the smooth-continuation cut splits them, and only them."""
    both = _two_discs(gap_mm)
    plant = np.ones(len(both), bool)
    assert len(set(label_leaves(both, plant, max_kink=None).tolist()) - {-1}) == 1
    labels = label_leaves(both, plant)
    assert len(set(labels.tolist()) - {-1}) == 2
    (big, small) = leaf_traits(both, labels)
    assert abs(small.area_cm2 - np.pi * 12.0**2 / 100) / (np.pi * 12.0**2 / 100) < 0.1


@pytest.mark.parametrize("incl", [0.0, 35.0, 63.1])
def test_a_noisy_tilted_leaf_stays_one_leaf(incl) -> None:
    cloud = tilted_disc_cloud(incl)
    pose = cloud.depth_pose_station
    assert pose is not None
    local = pose.inverse().apply(cloud.points_mm)
    rng = np.random.default_rng(1)
    local *= (1.0 + rng.normal(0.0, 0.3, len(local)) / local[:, 2])[
        :, None
    ]  # 0.3 mm along the rays
    noisy = dataclasses.replace(cloud, points_mm=pose.apply(local))
    labels = label_leaves(noisy, np.ones(len(noisy), bool))
    assert (labels == 0).mean() > 0.98, np.unique(labels, return_counts=True)


def test_grid_triangles_of_a_plane_and_a_step() -> None:
    intr = PinholeIntrinsics(10, 8, 50.0, 50.0, 4.5, 3.5)
    depth = np.full((8, 10), 500.0)
    pts = intr.unproject(depth)
    assert len(grid_triangles(pts, np.ones((8, 10), bool), 50.0)) == 2 * 7 * 9
    depth[:, 5:] = 560.0  # a 60 mm step across 10 mm pixels: a jump
    pts = intr.unproject(depth)
    assert len(grid_triangles(pts, np.ones((8, 10), bool), 50.0)) == 2 * 7 * 8


def test_ndvi_needs_its_bands() -> None:
    assert band_index(np.array([400.0, 672.0, 801.0]), 670.0) == 1
    with pytest.raises(SegmentationError, match="670"):
        ndvi(np.ones((3, 2)), np.array([400.0, 800.0]))


def _rss_file_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssFile:"):
            return int(line.split()[1])
    pytest.skip("no RssFile in /proc/self/status")


@pytest.mark.parametrize("release", [True, False])
def test_streaming_a_memmap_keeps_its_pages_out_of_memory(tmp_path, release) -> None:
    """64 MB cube, 4 MB blocks: with the pages of each block released, the mapped file never
    holds more than a couple of blocks in this process; without, all of it stays resident."""
    shape = (1024, 128, 256)  # 64 MiB of uint16
    path = tmp_path / "big.u16"
    mm = np.memmap(path, np.uint16, "w+", shape=shape)
    mm[:] = 3
    mm.flush()
    del mm
    cube = np.memmap(path, np.uint16, "r", shape=shape)
    before = _rss_file_kb()
    u = np.linspace(0, shape[0] - 1, 20000)
    v = np.full(20000, 10.5)
    got = sample_cube(cube, u, v, block_bytes=4 << 20, release_pages=release)
    grown_mb = (_rss_file_kb() - before) / 1024
    np.testing.assert_allclose(got, 3.0, rtol=1e-6)
    if release:
        assert grown_mb < 12, grown_mb
    else:
        assert grown_mb > 48, grown_mb  # the control: the measurement does see resident pages


def test_box_threshold_of_the_paper_is_an_option() -> None:
    from processing.segmentation import plant_mask

    cloud = tilted_disc_cloud(10.0)
    z = cloud.points_mm[:, 2]
    box = [[-1000, 1000], [-1000, 1000], [float(np.median(z)), 1000]]
    inside = plant_mask(cloud, box_mm=box, use_ndvi=False)
    assert 0.3 < inside.mean() < 0.7
    both = plant_mask(cloud, 0.5, box_mm=box)
    assert np.array_equal(both, inside)  # every point has leaf-like NDVI (0.82)
    assert not plant_mask(cloud, 0.9).any()
    with pytest.raises(SegmentationError, match="box_mm"):
        plant_mask(cloud, box_mm=[[1, 0], [0, 1], [0, 1]])


def test_a_scan_in_the_other_direction_and_determinism() -> None:
    """Lines recorded while the stage runs backwards (positions decreasing) fuse to the same
    spectra as the forward scan; and fusing twice gives identical products (replay)."""
    cal, intr = _flat_setup()
    depth = np.full((24, 32), 500.0, np.float32)
    positions = -25.0 + np.cumsum(np.r_[0, np.linspace(0.5, 1.5, 49)])
    cube = (np.repeat(np.repeat(positions[:, None, None], 40, 1), 2, 2) + 1000).astype(np.float32)
    fwd = fuse_pushbroom(depth, intr, cal, 0.0, cube, positions)
    back = fuse_pushbroom(depth, intr, cal, 0.0, cube[::-1].copy(), positions[::-1].copy())
    np.testing.assert_array_equal(fwd.grid_index, back.grid_index)
    np.testing.assert_allclose(fwd.spectra, back.spectra, atol=1e-3)
    again = fuse_pushbroom(depth, intr, cal, 0.0, cube, positions)
    np.testing.assert_array_equal(again.spectra, fwd.spectra)
    np.testing.assert_array_equal(again.points_mm, fwd.points_mm)


def test_without_station_pose_the_cloud_stays_in_the_depth_frame() -> None:
    cal, intr = _flat_setup()
    cal.depth_pose_station = None
    depth = np.full((24, 32), 500.0, np.float32)
    positions = np.linspace(-25.0, 25.0, 50)
    cube = np.ones((50, 40, 2), np.float32)
    cloud = fuse_pushbroom(depth, intr, cal, 0.0, cube, positions, np.array([670.0, 800.0]))
    assert cloud.frame == "depth" and cloud.depth_pose_station is None
    np.testing.assert_allclose(cloud.points_mm[:, 2], 500.0)
    labels = label_leaves(cloud, np.ones(len(cloud), bool), min_leaf_area_mm2=1.0)
    (t,) = leaf_traits(cloud, labels)
    assert np.isnan(t.inclination_deg)  # no vertical in the depth sensor's frame
    assert t.area_cm2 > 0


def test_flying_pixels_between_two_surfaces_are_found_and_rims_kept() -> None:
    from processing.depthgrid import flying_pixels

    depth = np.full((20, 20), 700.0)
    depth[5:15, 5:15] = 560.0  # a leaf 140 mm over the floor, 2.3 mm pixels at fx 300
    depth[5:15, 15] = 630.0  # a run of mixed returns down its right edge
    depth[4, 4] = 640.0  # and one alone off its corner
    fly = flying_pixels(depth, 300.0)
    assert fly[5:15, 15].all() and fly[4, 4]
    assert fly.sum() == 11  # the leaf (its rim too) and the floor stay
    # where three surfaces meet, the middle one keeps its pixels but for its one corner pixel
    three = np.full((20, 20), 700.0)
    three[:, :10] = 560.0
    three[10:, 10:] = 630.0
    assert flying_pixels(three, 300.0).sum() <= 1


def _disc_over_floor(
    incl_deg: float = 35.0,
    radius: float = 40.0,
    z0: float = 600.0,
    floor: float = 700.0,
    n: int = 120,
) -> tuple[np.ndarray, np.ndarray, PinholeIntrinsics]:
    """Depth image of a tilted disc over a floor, as a ToF that mixes the returns across the
    disc's outline gives it: each pixel whose 3 x 3 neighbourhood holds both surfaces reads
    15-40 % of the way toward the other one (its footprint is mostly on its own surface; how
    much, pixel by pixel, as an average of frames each mixed or not). Returns (mixed depth,
    clean depth, intrinsics)."""
    intr = PinholeIntrinsics(n, n, 300.0, 300.0, (n - 1) / 2, (n - 1) / 2)  # 2 mm pixels at 600 mm
    rays = intr.pixel_rays()
    t = np.radians(incl_deg)
    nrm = np.array([0.0, np.sin(t), np.cos(t)])
    s = (z0 * nrm[2]) / (rays @ nrm)
    pts = rays * s[..., None]
    local = pts - np.array([0, 0, z0])
    e2 = np.cross(nrm, [1.0, 0, 0])
    inside = (local[..., 0] ** 2 + (local @ e2) ** 2) <= radius**2
    clean = np.where(inside, pts[..., 2], floor)
    from scipy import ndimage

    near_floor = ndimage.binary_dilation(~inside, np.ones((3, 3), bool))
    near_disc = ndimage.binary_dilation(inside, np.ones((3, 3), bool))
    mixed = clean.copy()
    rim = inside & near_floor
    ring = ~inside & near_disc
    w = np.random.default_rng(5).uniform(0.15, 0.4, clean.shape)
    mixed[rim] = clean[rim] + w[rim] * (floor - clean[rim])
    mixed[ring] = floor - w[ring] * (floor - ndimage.grey_erosion(clean, size=3)[ring])
    return mixed, clean, intr


def _disc_area_cm2(depth: np.ndarray, intr: PinholeIntrinsics) -> float:
    rows, cols = np.nonzero(np.isfinite(depth) & (depth < 660.0))  # the disc, not the floor
    pts = intr.unproject(depth)[rows, cols]
    cloud = SpectralCloud(
        pts,
        np.tile([0.05, 0.5], (len(pts), 1)).astype(np.float32),
        np.array([670.0, 800.0]),
        np.stack([rows, cols], 1),
        depth.shape,
        frame="depth",
        depth_intrinsics=intr,
    )
    labels = label_leaves(cloud, np.ones(len(cloud), bool))
    return max(t.area_cm2 for t in leaf_traits(cloud, labels))


def test_flying_pixels_on_a_leaf_rim_are_given_back_to_the_leaf() -> None:
    """Issue 16: dropping the mixed ToF pixels along a leaf's outline took the leaf's outermost
    pixel row with it (a realistic-sim leaf seen whole came out 9-17 % small); each goes back
    to the surface its depth is nearer, at that surface's depth."""
    from processing.depthgrid import flying_pixels, repair_flying_pixels

    mixed, clean, intr = _disc_over_floor()
    fly = flying_pixels(mixed, intr.fx)
    changed = mixed != clean
    assert fly.sum() > 0.5 * changed.sum() and not (fly & ~changed).any()
    fixed = repair_flying_pixels(mixed, fly, intr.fx)
    rim = fly & (clean < 660.0)
    np.testing.assert_allclose(fixed[rim], clean[rim], atol=0.05)  # the disc's own, on the disc
    assert (
        np.abs(fixed[fly] - clean[fly]) < 0.05
    ).mean() > 0.9  # the floor's nearly all on the floor
    np.testing.assert_array_equal(fixed[~fly], mixed[~fly])
    true_cm2 = np.pi * 40.0**2 / 100.0
    dropped = np.where(fly, np.nan, mixed)
    assert _disc_area_cm2(dropped, intr) < 0.93 * true_cm2  # the rim row lost: the old rule
    assert abs(_disc_area_cm2(fixed, intr) - true_cm2) / true_cm2 < 0.03
    # a pixel midway between its two surfaces cannot be told: dropped
    mid = np.full((9, 9), 700.0)
    mid[:, :4] = 560.0
    mid[:, 4] = 630.0
    f = flying_pixels(mid, 300.0)
    assert f[:, 4].all() and np.isnan(repair_flying_pixels(mid, f, 300.0)[f]).all()


def test_fusion_repairs_flying_pixels_by_default() -> None:
    cal, intr = _flat_setup()
    depth = np.full((24, 32), 500.0, np.float32)
    depth[8:16, 10:20] = 200.0  # a block 300 mm over the plane (pixels of 5-12 mm)
    depth[8:16, 19] = 275.0  # its right rim read a quarter of the way down
    positions = -25.0 + np.cumsum(np.r_[0, np.linspace(0.5, 1.5, 49)])
    cube = np.ones((50, 40, 2), np.float32)
    cloud = fuse_pushbroom(depth, intr, cal, 0.0, cube, positions)
    dropped = fuse_pushbroom(
        depth, intr, cal, 0.0, cube, positions, options=FusionOptions(flying_pixels="drop")
    )
    c, d = cloud.meta["counts"], dropped.meta["counts"]
    assert d["flying_pixels"] > 0 and c["flying_pixels"] == 0
    assert c["flying_pixels_repaired"] == d["flying_pixels"]
    rim = (
        (cloud.grid_index[:, 1] == 19)
        & (cloud.grid_index[:, 0] >= 8)
        & (cloud.grid_index[:, 0] < 16)
    )
    assert rim.sum() >= 4  # fused, on the block's top (the plane is z = 0)
    np.testing.assert_allclose(cloud.points_mm[rim, 2], 300.0, atol=0.5)
    with pytest.raises(FusionError, match="flying_pixels"):
        fuse_pushbroom(
            depth, intr, cal, 0.0, cube, positions, options=FusionOptions(flying_pixels="x")
        )  # type: ignore[arg-type]


def test_one_edge_across_a_step_line_does_not_join_two_leaves() -> None:
    """Issue 16: two leaves 2 mm apart in depth, their boundary cut by the step rule but for one
    edge (here a one-pixel ramp; on the realistic sim, noise), were one part; an edge whose
    parallel neighbours are both step-cut is cut too."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from processing.depthgrid import drop_lone_crossings, edge_ok, smooth_continuation

    n = 40
    intr = PinholeIntrinsics(n, n, 300.0, 300.0, (n - 1) / 2, (n - 1) / 2)  # 2 mm pixels at 600 mm
    depth = np.full((n, n), 600.0)
    depth[:, 20:] = 602.0
    depth[20, 19:21] = [600.67, 601.33]  # the bridge
    grid = intr.unproject(depth)
    mask = np.ones((n, n), bool)
    h, v, _ = edge_ok(grid, mask, intr.fx)
    sh, sv = smooth_continuation(grid, h, v, intr.fx)
    kh, kv = drop_lone_crossings((h, v), (sh, sv))

    def parts(eh: np.ndarray, ev: np.ndarray) -> int:
        idx = np.arange(n * n).reshape(n, n)
        src = np.r_[idx[:, :-1][eh], idx[:-1, :][ev]]
        dst = np.r_[idx[:, 1:][eh], idx[1:, :][ev]]
        comp = connected_components(
            coo_matrix((np.ones(len(src)), (src, dst)), shape=(n * n, n * n)), directed=False
        )[1]
        return int((np.bincount(comp) > 50).sum())

    assert parts(sh, sv) == 1  # the step rule alone: the bridge joins them
    assert parts(kh, kv) == 2
    assert kh.sum() > 0.95 * sh.sum() - 2 * n  # only edges along the step line go
    rows, cols = np.nonzero(mask)
    cloud = SpectralCloud(
        grid[rows, cols],
        np.tile([0.05, 0.5], (n * n, 1)).astype(np.float32),
        np.array([670.0, 800.0]),
        np.stack([rows, cols], 1),
        (n, n),
        frame="depth",
        depth_intrinsics=intr,
    )
    labels = label_leaves(cloud, np.ones(n * n, bool))
    assert len(set(labels.tolist()) - {-1}) == 2
    assert len(set(labels[cols < 19].tolist())) == 1 and len(set(labels[cols > 20].tolist())) == 1
