"""Registration on a real photograph (scikit-image's sample images) warped by a known affine
transform plus a smooth deformation and an intensity remapping: the known warp is recovered."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data

from processing.registration import RegistrationParams, baselines, register_pair
from processing.registration.metrics import end_point_error


def _known_warp(
    fixed: np.ndarray, shape: tuple[int, int], affine: np.ndarray, bump_px: float, seed: int = 0
):
    """Moving image (``shape``) with ``moving(y) = g(fixed(psi(y)))``, psi = affine + smooth bump
    (moving px -> fixed px), and the true fixed -> moving mapping phi = psi^-1 on the fixed grid."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 4)

    def bump(x, y):  # smooth, a few pixels, wavelength ~ image size
        return (
            bump_px
            * np.sin(2 * np.pi * x / (0.9 * w) + ph[0])
            * np.cos(2 * np.pi * y / (1.1 * h) + ph[1]),
            bump_px
            * np.cos(2 * np.pi * x / (1.0 * w) + ph[2])
            * np.sin(2 * np.pi * y / (0.8 * h) + ph[3]),
        )

    def psi(x, y):
        bx, by = bump(x, y)
        return (
            affine[0, 0] * x + affine[0, 1] * y + affine[0, 2] + bx,
            affine[1, 0] * x + affine[1, 1] * y + affine[1, 2] + by,
        )

    px, py = psi(xs, ys)
    warped = cv2.remap(
        fixed,
        px.astype(np.float32),
        py.astype(np.float32),
        cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REFLECT,
    )
    moving = np.clip(0.08 + 0.85 * np.clip(warped, 0, 1) ** 1.7, 0, 1).astype(
        np.float32
    )  # intensity remapping
    # invert psi on the fixed grid by fixed-point iteration (the bump is a contraction)
    fy, fx = np.mgrid[0 : fixed.shape[0], 0 : fixed.shape[1]].astype(np.float64)
    a_inv = np.linalg.inv(affine[:, :2])
    qx = a_inv[0, 0] * (fx - affine[0, 2]) + a_inv[0, 1] * (fy - affine[1, 2])
    qy = a_inv[1, 0] * (fx - affine[0, 2]) + a_inv[1, 1] * (fy - affine[1, 2])
    for _ in range(30):
        bx, by = bump(qx, qy)
        rx, ry = fx - affine[0, 2] - bx, fy - affine[1, 2] - by
        qx, qy = a_inv[0, 0] * rx + a_inv[0, 1] * ry, a_inv[1, 0] * rx + a_inv[1, 1] * ry
    truth = np.stack([qx, qy], -1).astype(np.float32)
    inside = (qx >= 8) & (qx <= w - 9) & (qy >= 8) & (qy <= h - 9)
    truth[~inside] = np.nan
    return moving, truth


@pytest.fixture(scope="module")
def photo():
    img = data.camera().astype(np.float32) / 255.0  # 512 x 512, resized to keep the tests fast
    return cv2.resize(img, (320, 320), interpolation=cv2.INTER_AREA)


def _affine(angle_deg: float, scale: float, shear: float, tx: float, ty: float) -> np.ndarray:
    a = np.radians(angle_deg)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * scale
    return np.hstack([r @ np.array([[1, shear], [0, 1]]), [[tx], [ty]]])


def test_known_affine_plus_deformation_is_recovered(photo):
    affine = _affine(4.0, 1.08, 0.03, 45.0, 55.0)  # moving px -> fixed px
    moving, truth = _known_warp(photo, (190, 200), affine, bump_px=1.5)
    reg = register_pair(photo, moving)
    err = end_point_error(reg.mapping(), truth, np.ones(photo.shape, bool))
    coarse_only = register_pair(photo, moving, params=RegistrationParams(demons=False))
    err_coarse = end_point_error(coarse_only.mapping(), truth, np.ones(photo.shape, bool))
    assert len(err) > 20_000
    assert np.median(err) < 0.25, f"median end-point error {np.median(err):.3f} px"
    assert np.mean(err) < 0.4, f"mean end-point error {np.mean(err):.3f} px"
    # the deformation is beyond any 2-D model: Demons must improve on the coarse transform
    assert np.mean(err) < 0.5 * np.mean(err_coarse), (np.mean(err), np.mean(err_coarse))
    assert reg.ssim > reg.ssim_coarse
    assert reg.info["coarse_rounds"] >= 1 and reg.info["inliers"] >= 10


@pytest.mark.parametrize("method", [baselines.feature_only, baselines.intensity])
def test_baselines_recover_a_pure_affine(photo, method):
    affine = _affine(-3.0, 0.95, 0.0, 70.0, 40.0)
    moving, truth = _known_warp(photo, (190, 200), affine, bump_px=0.0)
    if method is baselines.intensity:
        # an intensity method needs a start near the answer: 2 deg and ~6 px off
        start = np.linalg.inv(np.vstack([_affine(-1.0, 1.0, 0.0, 75.0, 37.0), [0, 0, 1]]))
        reg = method(photo, moving, initial=start)
    else:
        reg = method(photo, moving)
    err = end_point_error(reg.mapping(), truth, np.ones(photo.shape, bool))
    assert reg.displacement is None
    assert np.mean(err) < 0.5, f"{reg.method}: mean end-point error {np.mean(err):.3f} px"
    assert reg.seconds > 0


def test_intensity_baseline_is_reproducible(photo):
    """Its metric samples pixels at random: a fixed seed gives the same transform every run
    (SimpleITK reads seed 0 as the wall clock, which made the comparison table vary run to run)."""
    affine = _affine(-3.0, 0.95, 0.0, 70.0, 40.0)
    moving, _ = _known_warp(photo, (190, 200), affine, bump_px=0.0)
    start = np.linalg.inv(np.vstack([_affine(-1.0, 1.0, 0.0, 75.0, 37.0), [0, 0, 1]]))
    a, b = (baselines.intensity(photo, moving, initial=start, iterations=40) for _ in range(2))
    # threads sum in any order: ~1e-4 px apart under load (the wall-clock seed moved it by whole px)
    np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-3)
    with pytest.raises(ValueError, match="sitkWallClock"):
        baselines.intensity(photo, moving, seed=0)


def test_unrelated_images_fail_loudly(photo):
    noise = np.random.default_rng(1).random((200, 200)).astype(np.float32)
    from processing.registration.register import RegistrationError

    with pytest.raises((RegistrationError, ValueError)):
        reg = register_pair(photo, np.zeros((200, 200), np.float32))
        raise AssertionError(f"registered a blank image: {reg}")  # pragma: no cover
    reg = None
    try:
        reg = register_pair(photo, noise)
    except RegistrationError:
        return
    # if noise does register, its quality must say so
    assert reg.ssim < 0.3
