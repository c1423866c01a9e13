"""One-sided normals at a leaf's margin and the edge test that keeps the margin (issue 23 item 9):
processing.normals_onesided on a synthetic tilted leaf seen by a depth camera, with and without
a background behind it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from processing.lightfield import normals_ray, surface_edges
from processing.normals_onesided import margin_edges, normals_ray_one_sided


def leaf_scene(background: bool, tilt_deg: float = 40.0, radius_mm: float = 25.0, seed: int = 0):
    """A flat round leaf (``radius_mm``) at 750 mm tilted ``tilt_deg``, seen by a 640 px focal
    length camera at the origin with 0.3 mm range noise along the rays; behind it (``background``)
    a plane 120 mm further, else nothing (a cloud of the plant mask only, as the snapshot
    station's). Returns points (H, W, 3), the leaf's pixels, its true normal (facing the camera)."""
    h, w, f, dist = 120, 160, 640.0, 750.0
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.dstack([(cols - w / 2) / f, (rows - h / 2) / f, np.ones((h, w))])
    t = np.radians(tilt_deg)
    n = np.array([0.0, np.sin(t), -np.cos(t)])  # faces the camera (negative z)
    centre = np.array([0.0, 0.0, dist])
    on_plane = rays * ((n @ centre) / (rays @ n))[..., None]
    leaf = np.linalg.norm(on_plane - centre, axis=-1) < radius_mm
    behind = rays * ((dist + 120.0) / rays[..., 2])[..., None]
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    noise = np.random.default_rng(seed).normal(0, 0.3, (h, w, 1))
    pts = np.where(leaf[..., None], on_plane, behind) + unit * noise
    if not background:
        pts[~leaf] = np.nan
    return pts, leaf, n


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.abs(a @ b), 0.0, 1.0)))


def rings(leaf: np.ndarray) -> np.ndarray:
    """Chessboard distance (px) of each leaf pixel to the nearest pixel off the leaf."""
    return ndimage.distance_transform_cdt(leaf, metric="chessboard")


def test_margin_normals_over_a_background_are_the_leafs_own():
    pts, leaf, n_true = leaf_scene(background=True)
    margin = leaf & (rings(leaf) <= 3)
    centred = angle_deg(normals_ray(pts, np.zeros(3), 7, mask=leaf), n_true)
    fit = normals_ray_one_sided(pts, np.zeros(3), 7, mask=leaf)
    one_sided = angle_deg(fit.normals, n_true)
    # the centred window reaches onto the background 120 mm behind: the plane tilts toward the ray
    assert np.median(centred[margin]) > 30.0
    assert np.median(one_sided[margin]) < 1.5
    assert np.percentile(one_sided[margin], 95) < 3.0
    interior = leaf & (rings(leaf) > 4)
    assert np.median(one_sided[interior]) < 1.5
    assert (fit.choice[interior] == 0).mean() > 0.9  # the centred fit stands inside the leaf


def test_margin_of_a_masked_leaf_is_corrected_not_flagged():
    """The snapshot station's cloud holds the plant mask only: every margin neighbour is missing.
    The old test flagged the 2-px ring; the margin test flags only the 1-px ring the spectral
    sample's interpolation reaches over, and the margin normals are within a few degrees."""
    pts, leaf, n_true = leaf_scene(background=False)
    ring = rings(leaf)
    fit = normals_ray_one_sided(pts, np.zeros(3), 7, mask=leaf)
    err = angle_deg(fit.normals, n_true)
    edge_ring = leaf & (ring >= 2) & (ring <= 3)
    assert np.percentile(err[edge_ring], 95) < 3.0
    new = margin_edges(pts, fit.normals, fit.offset, radius=2, missing_radius=1)
    old = surface_edges(pts, fit.normals, radius=2)
    assert not new[edge_ring].any()  # ring 2 and 3 corrected, not flagged
    assert new[leaf & (ring == 1)].all()
    # the flag rate on this small leaf (~1100 depth pixels): the 2-px ring was ~26 %
    assert old[leaf].mean() > 0.2
    assert new[leaf].mean() < 0.15
    without_ring = margin_edges(pts, fit.normals, fit.offset, radius=2, missing_radius=0)
    assert without_ring[leaf].mean() < 0.01


def test_a_depth_step_and_a_mixed_pixel_stay_flagged():
    pts, leaf, _ = leaf_scene(background=True)
    ring = rings(leaf)
    fit = normals_ray_one_sided(pts, np.zeros(3), 7, mask=leaf)
    edges = margin_edges(pts, fit.normals, fit.offset, radius=2, missing_radius=0)
    # the background 120 mm behind is another surface within 2 px of the two outer rings
    assert edges[leaf & (ring <= 2)].all()
    assert not edges[leaf & (ring >= 4)].any()
    # a flying pixel halfway to the background, inside the leaf: off its own fitted plane
    inner = np.argwhere(leaf & (ring == 6))[0]
    mixed = pts.copy()
    mixed[tuple(inner)] *= 1.08
    fit2 = normals_ray_one_sided(mixed, np.zeros(3), 7, mask=leaf)
    assert fit2.offset[tuple(inner)] > 10.0
    assert margin_edges(mixed, fit2.normals, fit2.offset, missing_radius=0)[tuple(inner)]


def test_one_sided_normals_reject_bad_arguments():
    pts, leaf, _ = leaf_scene(background=False)
    with pytest.raises(ValueError, match="window"):
        normals_ray_one_sided(pts, np.zeros(3), 6)
    with pytest.raises(ValueError, match="prefer"):
        normals_ray_one_sided(pts, np.zeros(3), 7, prefer=0.5)
    with pytest.raises(ValueError, match="normals shape"):
        margin_edges(pts, np.zeros((3, 3, 3)))


def test_a_mixed_margin_pixel_is_flagged_and_the_leafs_own_is_not():
    """The outer ring of a masked leaf: a ring pixel that reads 30 % darker than the leaf next to
    it (its spectral sample reaches over the margin) is flagged, one within 3 % is not."""
    from processing.normals_onesided import margin_ring, mixed_margin

    _, leaf, _ = leaf_scene(background=False)
    ring = margin_ring(leaf, 1)
    assert ring.sum() == (leaf & (rings(leaf) == 1)).sum()
    rng = np.random.default_rng(4)
    value = np.where(leaf, 0.5 * (1 + rng.normal(0, 0.01, leaf.shape)), np.nan)
    ring_px = np.argwhere(ring)
    dark, fine = tuple(ring_px[0]), tuple(ring_px[len(ring_px) // 2])
    value[dark] *= 0.7
    value[fine] *= 1.03
    mixed = mixed_margin(value, ring, leaf & ~ring, radius=2, tolerance=0.05)
    assert mixed[dark] and not mixed[fine]
    assert mixed.sum() <= 3  # the noise (1 %) alone flags no other ring pixel
    with pytest.raises(ValueError, match="tolerance"):
        mixed_margin(value, ring, leaf, tolerance=0.0)
