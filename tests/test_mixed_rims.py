"""The ToF's mixed returns at a leaf's outline: claimed by their leaf only when that is sure.

Blades of known area (tests/leaf_render.py) ray-cast exactly; a leaf pixel over the soil reads a
depth between the two, nearer the leaf, and its fused spectrum is the soil's (so the plant mask
and the grid's parts leave it out), as on the realistic sim. Only the tests know which pixel's
centre ray is on which object.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from leaf_render import blade, mesh_area, render
from processing.segmentation import claim_mixed_rims, label_leaves
from processing.traits import leaf_traits
from test_leaf_geometry import CUP_MAX, FX, GROUND, station_cloud

ROOT = Path(__file__).resolve().parents[1]


def _neighbours(sel: np.ndarray) -> np.ndarray:
    out = np.zeros_like(sel)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        out |= np.roll(sel, (dr, dc), (0, 1))
    return out


def mix(
    pts: np.ndarray, ids: np.ndarray, front: int, back: int, share=(0.1, 0.45), seed: int = 5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every ``front`` pixel with a ``back`` 4-neighbour reads a depth a share (uniform in
    ``share``) of the way to that neighbour's depth, along its own ray, and the ``back``'s
    spectrum. Returns (points, the ids the spectra follow, the mixed pixels)."""
    rng = np.random.default_rng(seed)
    out = pts.copy()
    spectral = ids.copy()
    rim = (ids == front) & _neighbours(ids == back)
    z_back = np.full(ids.shape, np.nan)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = np.roll(np.where(ids == back, pts[..., 2], np.nan), (dr, dc), (0, 1))
        z_back = np.where(np.isfinite(nb) & ~np.isfinite(z_back), nb, z_back)
    w = rng.uniform(*share, rim.sum())
    z = pts[rim][:, 2]
    out[rim] *= (1.0 + w * (z_back[rim] - z) / z)[:, None]
    spectral[rim] = back
    return out, spectral, rim


def _cloud_of(pts, ids, spectral, leaves):
    cloud = station_cloud(pts, spectral, set(leaves))
    r, c = cloud.grid_index.T
    return cloud, ids[r, c], np.isin(spectral[r, c], list(leaves))


@pytest.mark.parametrize("cupping, incl", [(0.0, 20.0), (CUP_MAX, 45.0)])
def test_a_rim_point_on_its_leaf_is_claimed_and_measured_at_its_surface(cupping, incl) -> None:
    """The blade's outline over the soil mixed all round (its background spectrum off the plant
    mask, its depth 10-45 % of the way to the soil): the grid's parts and the jump-free rim pass
    leave those pixels out (measured 18 % and 17 % of the blade), the claim gives them back
    (measured 100 % and 99.3 % of the blade labelled) and takes no soil pixel; the area, with
    the claimed pixels read at the fitted surface and counted at their neighbours' footprint
    (at most the leaf's median), is the flat blade's within 1 % (measured +0.06 %); the
    strongest-cupped one at 45 deg reads 5.1 % low (a known limit: its sagging margin's pixels
    have footprints above the median; the blade without mixed pixels reads -0.9 %), while the
    same labels measured at their own depths read +92 % and +55 %."""
    v, t = blade(80.0, 40.0, cupping, 0.0, incl, 30.0)
    pts, ids = render([(v, t), GROUND], fx=FX)
    mixed_pts, spectral, _ = mix(pts, ids, 0, 1)
    cloud, true_id, plant = _cloud_of(mixed_pts, ids, spectral, {0})
    before = label_leaves(cloud, plant)
    after, claimed = claim_mixed_rims(cloud, before)
    leaf = true_id == 0
    assert (before[leaf] == 0).mean() < 0.9
    assert (after[leaf] == 0).mean() > 0.98, (after[leaf] == 0).mean()
    assert not (after[~leaf] >= 0).any(), int((after[~leaf] >= 0).sum())
    assert claimed.sum() == (after >= 0).sum() - (before >= 0).sum() and np.all(before[claimed] < 0)
    truth = mesh_area(v, t) / 100.0
    (read,) = leaf_traits(cloud, after, plant=plant, mixed=claimed)
    (raw,) = leaf_traits(cloud, after, plant=plant)
    err = read.area_measured_cm2 / truth - 1.0
    assert abs(err) < (0.01 if cupping == 0 else 0.06), err
    assert raw.area_measured_cm2 / truth - 1.0 > 0.3


def test_a_rim_point_between_two_leaves_is_not_claimed() -> None:
    """A blade 40 mm over another: its outline over the lower blade reads between the two
    (a mix of two leaves whose shares its depth cannot tell), its outline over the soil between
    it and the soil. The claim gives the upper blade its pixels over the soil and none of those
    between the two leaves, nor any pixel of the lower blade."""
    lower_v, lower_t = blade(90.0, 50.0, 0.0, 0.0, 10.0, 0.0, centre=(0.0, 0.0, 720.0))
    upper_v, upper_t = blade(70.0, 40.0, 0.0, 0.0, 5.0, 90.0, centre=(35.0, 0.0, 680.0))
    pts, ids = render([(lower_v, lower_t), (upper_v, upper_t), GROUND], fx=FX, size=200)
    pts, spectral, over_leaf = mix(pts, ids, 1, 0, share=(0.3, 0.45))
    pts, _, over_soil = mix(pts, np.where(over_leaf, -2, ids), 1, 2)
    spectral = np.where(over_soil, 2, spectral)
    cloud, true_id, plant = _cloud_of(pts, ids, spectral, {0, 1})
    r, c = cloud.grid_index.T
    between, soil_rim = over_leaf[r, c] & ~over_soil[r, c], over_soil[r, c]
    assert between.sum() > 10 and soil_rim.sum() > 20
    before = label_leaves(cloud, plant)
    assert not (before[between] >= 0).any()
    after, claimed = claim_mixed_rims(cloud, before)
    upper = np.bincount(before[true_id == 1][before[true_id == 1] >= 0]).argmax()
    assert not claimed[between].any(), int(claimed[between].sum())
    assert (after[soil_rim] == upper).mean() > 0.9, (after[soil_rim] == upper).mean()
    assert not (claimed & (true_id != 1)).any()


def _tiny_leaf_traits() -> list[dict]:
    """The traits of a blade of a few pixels (and of a bigger one beside it), noisy depth."""
    small_v, small_t = blade(9.0, 5.0, 2.0, 0.0, 35.0, 20.0, centre=(-20.0, 0.0, 700.0))
    big_v, big_t = blade(50.0, 25.0, 4.0, 0.0, 30.0, 60.0, centre=(25.0, 0.0, 700.0))
    pts, ids = render([(small_v, small_t), (big_v, big_t), GROUND], fx=FX, noise_mm=1.0, seed=2)
    cloud, true_id, plant = _cloud_of(pts, ids, ids, {0, 1})
    labels = np.where(true_id <= 1, true_id, -1)
    out = []
    for t in leaf_traits(cloud, labels, plant=plant):
        d = t.to_dict()
        out.append({k: v for k, v in d.items() if k != "mean_spectrum"})
    return out


def test_leaf_traits_of_a_tiny_leaf_are_deterministic() -> None:
    """The same tiny leaf (6-10 points: a fit of the lowest degree, a handful of Delaunay
    triangles) measured three times here and once in a fresh interpreter: the same figures,
    to the last bit (JSON text, NaN included)."""
    runs = [json.dumps(_tiny_leaf_traits(), sort_keys=True) for _ in range(3)]
    assert runs[0] == runs[1] == runs[2]
    tiny = json.loads(runs[0])[0]
    assert 3 <= tiny["points"] <= 20, tiny["points"]
    code = (
        "import json, sys; sys.path[:0] = ['tests']; from test_mixed_rims import _tiny_leaf_traits; "
        "print(json.dumps(_tiny_leaf_traits(), sort_keys=True))"
    )
    other = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert other.returncode == 0, other.stderr[-2000:]
    assert other.stdout.strip().splitlines()[-1] == runs[0]
