"""Unit tests of the registration building blocks: preprocessing, metrics, coarse search,
result mapping, point cloud and PLY encoding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from drivers.geometry import PinholeIntrinsics, Pose
from processing.registration.coarse import CoarseParams, coarse_register, fit_model, mutual_matches
from processing.registration.geometry import DepthGeometry, fit_camera
from processing.registration.metrics import end_point_error, masked_ssim, masked_ssim_fast
from processing.registration.pointcloud import bilinear, spectral_cloud
from processing.registration.preprocessing import (
    MaskParams,
    band_nearest,
    clean_mask,
    match_to,
    ndvi,
    rgbd_plant_mask,
    spectral_plant_mask,
)
from processing.registration.result import Registration, WorkGrid

WL = np.linspace(650.0, 950.0, 25)


def test_band_nearest_chooses_by_wavelength():
    assert band_nearest(WL, 740.7) == 7  # the paper's band 7 on this camera's 12.5 nm grid
    assert band_nearest(WL[::-1], 740.7) == 17
    with pytest.raises(ValueError, match="no band near 500"):
        band_nearest(WL, 500.0)
    with pytest.raises(ValueError, match="wavelengths_nm"):
        band_nearest(np.zeros((0,)), 700.0)


def _leaf_cube(shape=(60, 80)):
    cube = np.full(shape + (25,), 18, np.uint16)  # dark offset ~16
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    leaf = (xx - 40) ** 2 / 20**2 + (yy - 30) ** 2 / 12**2 < 1
    red, nir = band_nearest(WL, 670), band_nearest(WL, 800)
    cube[leaf] = 100
    cube[leaf, red] = 60
    cube[leaf, nir:] = 500
    cube[5:10, 5:10] = 300  # bright grey (NDVI ~ 0): not plant
    cube[50, 70, nir] = 900  # a single hot pixel with high NDVI: removed by the clean-up
    return cube, leaf


def test_spectral_mask_is_ndvi_and_cleaned():
    cube, leaf = _leaf_cube()
    v, _ = ndvi(cube, WL, dark_dn=16)
    assert v[30, 40] > 0.7 and abs(v[7, 7]) < 0.05
    m = spectral_plant_mask(cube, WL, MaskParams())
    assert (m & leaf).sum() / leaf.sum() > 0.95
    assert not m[5:10, 5:10].any() and not m[50, 70]
    with pytest.raises(ValueError, match="cube must be"):
        spectral_plant_mask(cube[..., :10], WL)


def test_rgbd_mask_uses_hue_and_depth():
    color = np.zeros((40, 50, 3), np.uint8)
    color[10:30, 5:20] = (90, 110, 40)  # leaf green
    color[10:30, 30:45] = (110, 80, 50)  # brown pot/platform
    depth = np.full((40, 50), 900.0, np.float32)
    depth[10:30, 12:20] = 2500.0  # beyond the depth window
    m = rgbd_plant_mask(color, depth, MaskParams(depth_range_mm=(250, 2000)))
    assert (
        m[11:29, 6:11].all() and not m[:, 30:].any() and not m[10:30, 13:20].any()
    )  # opening rounds corners
    with pytest.raises(ValueError, match="does not match"):
        rgbd_plant_mask(color, depth[:10])
    with pytest.raises(ValueError, match="uint8"):
        rgbd_plant_mask(color.astype(float), depth)


def test_rgbd_mask_drops_silhouette_pixels_whose_depth_is_the_background():
    color = np.zeros((40, 60, 3), np.uint8)
    color[9:31, 9:51] = (90, 110, 40)  # leaf green, two leaves side by side
    depth = np.full((40, 60), 1400.0, np.float32)  # the floor behind
    depth[10:30, 10:30] = 1000.0  # front leaf; its one-pixel green rim has floor depth
    depth[10:30, 30:50] = 1020.0  # a leaf 20 mm behind it: a real step, not a mixed pixel
    m = rgbd_plant_mask(color, depth)
    assert m[12:28, 12:48].all()  # both leaves, across their 20 mm step
    assert (
        not m[9, 10:50].any() and not m[10:30, 9].any() and not m[10:30, 50].any()
    )  # the rim at 1400 mm
    kept = rgbd_plant_mask(color, depth, MaskParams(edge_behind_mm=None))
    assert kept[9, 12:48].all() and kept.sum() > m.sum()
    # a two-pixel band of flying pixels needs a two-pixel neighbourhood
    color[8:32, 8:52] = (90, 110, 40)
    assert rgbd_plant_mask(color, depth)[8, 12:48].all()
    wide = rgbd_plant_mask(color, depth, MaskParams(edge_behind_px=2))
    assert not wide[8:10, 10:50].any() and wide[12:28, 12:48].all()


def test_clean_mask_and_histogram_matching():
    m = np.zeros((30, 30), bool)
    m[5:20, 5:20] = True
    m[10, 10] = False  # a hole
    m[25, 25] = True  # a speck
    c = clean_mask(m, 1, 2, 10)
    assert c[10, 10] and not c[25, 25]
    rng = np.random.default_rng(0)
    fixed = rng.random((30, 30)).astype(np.float32)
    moving = fixed**3 * 0.5
    out = match_to(moving, fixed, m, m)
    assert np.allclose(np.sort(out[m]), np.sort(fixed[m]), atol=0.02)
    assert (out[~m] == 0).all()


def test_fast_ssim_equals_scikit_image():
    rng = np.random.default_rng(2)
    a = cv2.GaussianBlur(rng.random((64, 72)).astype(np.float32), (0, 0), 1.0)
    b = np.clip(a * 0.9 + 0.05 * rng.random((64, 72)), 0, 1).astype(np.float32)
    mask = np.zeros(a.shape, bool)
    mask[8:50, 10:60] = True
    _, full = structural_similarity(
        a,
        b,
        data_range=1.0,
        full=True,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
    )
    assert masked_ssim(a, b, mask) == pytest.approx(float(full[mask].mean()), abs=1e-6)
    assert masked_ssim_fast(a, b, mask) == pytest.approx(float(full[mask].mean()), abs=1e-5)
    assert masked_ssim(a, a, mask) == pytest.approx(1.0)


def test_end_point_error_counts_unmapped_pixels_as_failures():
    truth = np.zeros((4, 5, 2), np.float32)
    est = truth + np.float32([3.0, 4.0])
    est[0, 0] = np.nan
    truth[1, 1] = np.nan  # no correspondence: not scored
    e = end_point_error(est, truth, np.ones((4, 5), bool))
    assert len(e) == 19 and np.isinf(e).sum() == 1 and np.allclose(e[np.isfinite(e)], 5.0)


def test_mutual_matches_and_model_fit():
    d = np.array([[0.1, 0.9, 0.8], [0.7, 0.2, 0.9], [0.6, 0.3, 0.95]], np.float32)
    a, b, dist = mutual_matches(d, np.ones(3, bool), np.ones(3, bool))
    assert list(zip(a, b)) == [(0, 0), (1, 1)]
    src = np.random.default_rng(0).random((30, 2)) * 100
    h_true = np.array([[0.9, 0.1, 5.0], [-0.05, 1.1, -3.0], [1e-4, -2e-4, 1.0]])
    dst = cv2.perspectiveTransform(src[None].astype(np.float64), h_true)[0]
    for model, tol in [("projective", 1e-3), ("affine", 0.5)]:
        h, inl = fit_model(model, src, dst, 1.0)
        assert h is not None
        err = np.abs(cv2.perspectiveTransform(src[None], h)[0] - dst).max()
        assert err < tol or model == "affine"
    with pytest.raises(ValueError, match="unknown transformation model"):
        fit_model("elastic", src, dst, 1.0)


def test_adaptive_search_recovers_a_shift_and_reports_its_rounds():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.random((160, 200)).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / np.ptp(img)
    m = np.float64([[1, 0, -6.5], [0, 1, 4.25]])
    moving = cv2.warpAffine(
        img, m, (200, 160), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    )  # moving(y) = img(y + t)
    full = np.ones(img.shape, bool)
    res = coarse_register(img[10:150, 10:190], moving, full[10:150, 10:190], full, CoarseParams())
    assert res.transform is not None and res.ssim > 0.9
    # fixed crop pixel x is image point x + (10, 10), seen in the moving image at that minus t
    q = res.transform @ np.array([50.0, 60.0, 1.0])
    assert np.allclose(q[:2] / q[2], [50 + 10 + 6.5, 60 + 10 - 4.25], atol=0.25)
    assert res.rounds >= 2 and len(res.history) == res.rounds and res.evaluations > 0


def test_registration_mapping_composes_scale_roi_displacement():
    grid = WorkGrid((0.5, 0.5), (10, 4), (20, 30))
    h = np.array([[1.0, 0, 2.0], [0, 1.0, 3.0], [0, 0, 1.0]])
    disp = np.zeros((20, 30, 2), np.float32)
    disp[..., 0] = 1.5
    reg = Registration("t", h, grid, (100, 120), (60, 80), disp)
    m = reg.mapping()
    x = np.array([[50.0, 30.0]])
    p = grid.from_fixed(x)[0]
    assert np.allclose(m[30, 50], [p[0] + 1.5 + 2.0, p[1] + 3.0], atol=1e-4)
    assert np.allclose(reg.map_points(x)[0], m[30, 50], atol=1e-4)
    assert np.allclose(grid.to_fixed(grid.from_fixed(x)), x)
    assert np.isnan(m[0, 0]).all()  # maps outside the moving frame
    cube = np.random.default_rng(0).random((60, 80, 6)).astype(np.float32)
    warped = reg.warp(cube, m)
    assert warped.shape == (100, 120, 6)
    assert np.allclose(warped[30, 50], bilinear(cube, m[30, 50][None].astype(float))[0], atol=1e-4)
    with pytest.raises(ValueError, match="moving frame was"):
        reg.warp(cube[:10])


def _two_cameras():
    fixed = PinholeIntrinsics(160, 120, 100.0, 100.0, 79.5, 59.5)
    moving = PinholeIntrinsics(100, 70, 90.0, 90.0, 49.5, 34.5)
    yy, xx = np.mgrid[0:120, 0:160]
    depth = (
        900.0 + 2.0 * (xx - 80) + 150.0 * np.exp(-((xx - 80) ** 2 + (yy - 60) ** 2) / 400)
    ).astype(np.float32)
    return fixed, moving, depth


def test_camera_model_recovers_a_relative_pose_from_matches():
    fixed, moving, depth = _two_cameras()
    geom = DepthGeometry(depth, fixed, moving)
    rvec, tvec = np.array([0.002, -0.014, 0.01]), np.array([-55.0, 1.0, 2.0])
    rng = np.random.default_rng(1)
    x = np.stack([rng.uniform(40, 120, 40), rng.uniform(30, 90, 40)], 1)
    q = geom.project(rvec, tvec, geom.points(x))
    (r2, t2), inl = fit_camera(geom, x, q, 1.0)
    assert inl == 40
    full = geom.full_map(r2, t2)
    truth = geom.full_map(rvec, tvec)
    assert np.nanmax(np.abs(full - truth)[30:90, 40:120]) < 0.02
    # parallax: the mapping is not one homography (depth varies), the camera model follows it
    h, _ = cv2.findHomography(x.astype(np.float32), q.astype(np.float32), 0)
    assert np.abs(cv2.perspectiveTransform(x[None], h)[0] - q).max() > 0.3
    with pytest.raises(ValueError, match="no valid pixel"):
        DepthGeometry(np.full_like(depth, np.nan), fixed, moving)


def test_spectral_cloud():
    fixed, moving, depth = _two_cameras()
    depth[:5] = np.nan
    h = np.array([[0.5, 0, 5.0], [0, 0.5, 3.0], [0, 0, 1.0]])
    reg = Registration("t", h, WorkGrid((1.0, 1.0), (0, 0), (120, 160)), (120, 160), (70, 100))
    cube = np.random.default_rng(0).integers(0, 1000, (70, 100, 25)).astype(np.uint16)
    mask = np.zeros((120, 160), bool)
    mask[:60, 20:100] = True
    pose = Pose.from_euler_deg((0, -750, 780), (-130, 0, 0))
    cloud = spectral_cloud(
        reg, cube, WL, depth, fixed, mask, pose, view_id=3, meta={"angle_deg": 24.0}
    )
    assert len(cloud) == (mask & np.isfinite(depth)).sum()
    assert cloud.frame == "station" and cloud.view_id == 3 and cloud.meta["angle_deg"] == 24.0
    r, c = cloud.grid_index[0]
    q = h @ [c, r, 1.0]
    assert np.allclose(cloud.spectra[0], bilinear(cube.astype(np.float32), q[None, :2])[0])
    cam = pose.inverse().apply(cloud.points_mm[0])
    assert cam[2] == pytest.approx(depth[r, c], rel=1e-5)
    cam_cloud = spectral_cloud(reg, cube, WL, depth, fixed, mask, None)
    assert cam_cloud.frame == "camera:rgbd"
    with pytest.raises(ValueError, match="depth_mm is"):
        spectral_cloud(reg, cube, WL, depth[:50], fixed, mask[:50])


def test_joint_camera_fit_uses_every_views_depth():
    from processing.registration.geometry import fit_camera_joint

    fixed, moving, depth = _two_cameras()
    rvec, tvec = np.array([0.002, -0.014, 0.01]), np.array([-55.0, 1.0, 2.0])
    geoms = [
        DepthGeometry(depth, fixed, moving),
        DepthGeometry(depth[:, ::-1].copy() + 80.0, fixed, moving),
    ]
    maps = [g.full_map(rvec, tvec) for g in geoms]
    masks = [np.ones(depth.shape, bool)] * 2
    (r2, t2), inl = fit_camera_joint(geoms, maps, masks)
    assert inl > 1000
    for g, m in zip(geoms, maps):
        assert np.nanmax(np.abs(g.full_map(r2, t2) - m)[30:90, 40:120]) < 0.02
    other = PinholeIntrinsics(100, 70, 91.0, 90.0, 49.5, 34.5)
    with pytest.raises(ValueError, match="intrinsics"):
        fit_camera_joint([geoms[0], DepthGeometry(depth, fixed, other)], maps, masks)
    with pytest.raises(ValueError, match="one geometry, mapping and mask per view"):
        fit_camera_joint(geoms, maps[:1], masks)


def test_covisible_region_drops_occluded_and_depth_edge_pixels():
    """A near square (600 mm) in front of a wall (1000 mm); the moving camera 55 mm to the side
    sees part of the wall next to the square hidden behind it (10 px of parallax)."""
    from processing.registration.geometry import covisible_region

    fixed = PinholeIntrinsics(200, 100, 100.0, 100.0, 99.5, 49.5)
    moving = PinholeIntrinsics(200, 100, 100.0, 100.0, 99.5, 49.5)
    depth = np.full((100, 200), 1000.0, np.float32)
    depth[30:70, 80:120] = 600.0
    geom = DepthGeometry(depth, fixed, moving)
    pose = (np.zeros(3), np.array([-150.0, 0.0, 0.0]))  # moving camera centre at x = +150 mm
    region = covisible_region(geom, pose, np.ones(depth.shape, bool), erode_px=0, jump_margin_px=2)

    def u_moving(col: np.ndarray, z: float) -> np.ndarray:  # pure x translation keeps rows
        x = (col - fixed.cx) / fixed.fx * z
        return moving.fx * (x - 150.0) / z + moving.cx

    cols = np.arange(200)
    lo, hi = u_moving(np.array([79.5, 119.5]), 600.0)
    hidden = (u_moving(cols, 1000.0) > lo) & (u_moving(cols, 1000.0) < hi)
    hidden_px = np.zeros(depth.shape, bool)
    hidden_px[30:70] = hidden & ((cols < 80) | (cols >= 120))
    assert (
        hidden_px.sum() > 300
    )  # the test has an occlusion to find, most of it beyond the edge margin
    assert hidden_px[:, :77].sum() + hidden_px[:, 123:].sum() > 200
    assert not (region & hidden_px).any()
    # the square itself and the wall far from it are seen; the depth edge is not
    assert region[35:65, 85:115].all()
    assert region[:20, 20:].all() and region[80:, 20:].all()
    assert not region[:, :14].any()  # outside the moving frame (15 px of wall parallax)
    assert not region[30:70, 79].any() and not region[30:70, 120].any()
    # a mask restricts, an erosion shrinks it
    mask = np.zeros(depth.shape, bool)
    mask[30:70, 80:120] = True
    inner = covisible_region(geom, pose, mask, erode_px=3)
    assert inner.sum() > 0 and not inner[30:33].any() and (inner <= mask).all()
