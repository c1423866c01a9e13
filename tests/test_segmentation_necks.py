"""The local noise floor of the step rule and the neck split, on synthetic depth grids.

processing.depthgrid.smooth_continuation ``local_window``: a surface twice as noisy as the rest
(a steep blade's amplitude-limited ToF noise) keeps its edges, a step between two leaves is still
cut, and a surface noisier than ``local_max_gain`` stays shattered. processing.segmentation
._split_necks: two blades joined by a bridge a few pixels wide are split at the bridge, one blade
is left whole.
"""

from __future__ import annotations

import numpy as np
import pytest

from processing.depthgrid import _local_sigma, edge_ok, smooth_continuation
from processing.seg_join import join_smooth_parts
from processing.segmentation import _split_necks

FX = 400.0  # pixel footprint 1.5 mm at 600 mm


def _plane(h: int, w: int, z0: float = 600.0) -> np.ndarray:
    fp = z0 / FX
    r, c = np.mgrid[0:h, 0:w].astype(float)
    return np.stack([c * fp, r * fp, np.full((h, w), z0)], -1)


def _cut_share(grid: np.ndarray, sel: np.ndarray, **kw) -> float:
    mask = np.isfinite(grid[..., 2])
    h0, v0, _ = edge_ok(grid, mask, FX)
    h1, v1 = smooth_continuation(grid, h0, v0, FX, **kw)
    inside_h = sel[:, :-1] & sel[:, 1:] & h0
    inside_v = sel[:-1, :] & sel[1:, :] & v0
    cut = (inside_h & ~h1).sum() + (inside_v & ~v1).sum()
    return float(cut / (inside_h.sum() + inside_v.sum()))


def test_local_sigma_reads_each_region_noise() -> None:
    rng = np.random.default_rng(0)
    vals = np.abs(rng.normal(0.0, 1.0, (40, 60)))
    vals[:, 30:] *= 3.0
    sig = _local_sigma(vals, 9)
    assert np.nanmedian(sig[:, 5:25]) == pytest.approx(1.0, rel=0.15)
    assert np.nanmedian(sig[:, 35:55]) == pytest.approx(3.0, rel=0.15)
    with pytest.raises(ValueError, match="local_window"):
        _local_sigma(vals, 4)


def test_local_floor_keeps_a_noisy_blade_and_still_cuts_a_step() -> None:
    rng = np.random.default_rng(1)
    h, w = 60, 90
    grid = _plane(h, w)
    noise = rng.normal(0.0, 0.35, (h, w))
    noisy = np.zeros((h, w), bool)
    noisy[:, 20:45] = True  # a band twice as noisy (a steep blade)
    noise[noisy] *= 2.0
    grid[..., 2] += noise
    grid[:, 66:, 2] -= 3.0  # a leaf lying 3 mm above a quiet one: a step, not a jump
    quiet = np.zeros((h, w), bool)
    quiet[:, :18] = True
    glob = _cut_share(grid, noisy)
    local = _cut_share(grid, noisy, local_window=9)
    assert local < 0.5 * glob, (glob, local)
    assert _cut_share(grid, quiet, local_window=9) == pytest.approx(
        _cut_share(grid, quiet), abs=0.02
    )
    mask = np.isfinite(grid[..., 2])
    h0, v0, _ = edge_ok(grid, mask, FX)
    h1, _ = smooth_continuation(grid, h0, v0, FX, local_window=9)
    assert h0[:, 65].all() and not h1[:, 65].any()  # jump-free, and every crossing cut


def test_surface_noisier_than_the_gain_stays_cut() -> None:
    """Black cloth (5x the plant's noise) is not let through by the local floor: its cut share
    stays near the whole-surface floor's, not the local one's."""
    rng = np.random.default_rng(2)
    h, w = 60, 90
    grid = _plane(h, w)
    noise = rng.normal(0.0, 0.35, (h, w))
    cloth = np.zeros((h, w), bool)
    cloth[:, 60:] = True
    noise[cloth] *= 5.0
    grid[..., 2] += noise
    capped = _cut_share(grid, cloth, local_window=9)
    free = _cut_share(grid, cloth, local_window=9, local_max_gain=100.0)
    assert capped > 2.0 * free and capped > 0.3, (capped, free)


def _blob(h: int, w: int, centres: list[tuple[float, float]], radius: float) -> np.ndarray:
    r, c = np.mgrid[0:h, 0:w]
    out = np.zeros((h, w), bool)
    for cr, cc in centres:
        out |= (r - cr) ** 2 + (c - cc) ** 2 <= radius**2
    return out


def _split(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    grid = _plane(h, w)
    rows, cols = np.nonzero(mask)
    gi = np.stack([rows, cols], 1)
    labels = np.zeros(len(gi), np.int64)
    edges = (mask[:, :-1] & mask[:, 1:], mask[:-1, :] & mask[1:, :])
    footprint = np.full(len(gi), (600.0 / FX) ** 2)
    got = _split_necks(labels, gi, (h, w), grid, edges, footprint, 2, 300.0)
    out = np.full((h, w), -1)
    out[rows, cols] = got
    return out


def test_two_blades_joined_by_a_bridge_split_at_the_bridge() -> None:
    h, w = 50, 80
    mask = _blob(h, w, [(25, 20), (25, 58)], 13)
    mask[24:27, 20:60] = True  # a 3-pixel bridge
    out = _split(mask)
    assert set(np.unique(out[mask])) == {0, 1}
    assert out[25, 20] != out[25, 58]
    # each blade's own pixels keep one label; the bridge splits near its middle
    left = _blob(h, w, [(25, 20)], 13)
    right = _blob(h, w, [(25, 58)], 13)
    assert (out[left] == out[25, 20]).mean() > 0.97
    assert (out[right] == out[25, 58]).mean() > 0.97


def test_part_joined_across_a_gap_is_not_split_at_the_gap() -> None:
    """A part made of two pieces apart in the image (a blade the step rule cut in two, joined
    again by processing.seg_join, the fragments between not yet reattached) has a core in each
    piece; the gap between them is not a neck."""
    h, w = 50, 80
    mask = np.zeros((h, w), bool)
    mask[10:40, 8:38] = True
    mask[10:40, 41:72] = True  # three columns of fragments between
    assert set(np.unique(_split(mask)[mask])) == {0}


def test_one_blade_is_not_split() -> None:
    h, w = 50, 80
    ellipse = np.zeros((h, w), bool)
    r, c = np.mgrid[0:h, 0:w]
    ellipse[((r - 25) / 12.0) ** 2 + ((c - 40) / 30.0) ** 2 <= 1.0] = True
    ellipse[20:24, 30:34] = False  # a dropout hole inside the blade
    assert set(np.unique(_split(ellipse)[ellipse])) == {0}


# processing.seg_join: parts of one blade cut apart by the step rule are joined across a smooth
# boundary; a leaf lying over another and two blades meeting at a crease are not.


def _two_parts(z: np.ndarray, gap_cols: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Points of depth image ``z`` on the lattice, and parts 0 (left of ``gap_cols``) and 1
    (right), the columns between them fragments of their own (-1 after the join's size
    filter: ids 2..)."""
    h, w = z.shape
    fp = z / FX
    r, c = np.mgrid[0:h, 0:w].astype(float)
    grid = np.stack([c * fp, r * fp, z], -1)
    comp = np.where(c < gap_cols[0], 0, 1)
    between = (c >= gap_cols[0]) & (c < gap_cols[1])
    comp[between] = 2 + np.arange(int(between.sum()))  # one-pixel fragments
    return grid, comp.ravel()


def _join(grid: np.ndarray, comp: np.ndarray) -> np.ndarray:
    h, w = grid.shape[:2]
    gi = np.stack(np.nonzero(np.ones((h, w), bool)), 1)
    jf_h, jf_v, _ = edge_ok(grid, np.ones((h, w), bool), FX)
    return join_smooth_parts(comp, gi, grid, (jf_h, jf_v), FX)


def test_steep_noisy_blade_cut_in_two_is_joined() -> None:
    rng = np.random.default_rng(3)
    h, w = 30, 40
    c = np.mgrid[0:h, 0:w][1].astype(float)
    z = 600.0 + np.tan(np.radians(60.0)) * 1.5 * c + rng.normal(0.0, 0.5, (h, w))
    grid, comp = _two_parts(z, (19, 21))
    out = _join(grid, comp)
    assert out[0] == out[-1] == 0


def test_leaf_over_leaf_and_crease_stay_apart() -> None:
    rng = np.random.default_rng(4)
    h, w = 30, 40
    c = np.mgrid[0:h, 0:w][1].astype(float)
    noise = rng.normal(0.0, 0.3, (h, w))
    step = 600.0 + noise - np.where(c >= 20, 2.0, 0.0)  # a leaf 2 mm over another
    grid, comp = _two_parts(step, (19, 21))
    assert _join(grid, comp)[-1] == 1
    # two blades meeting at the same height, 0 and 40 deg
    crease = 600.0 + noise + np.where(c >= 20, np.tan(np.radians(40.0)) * 1.5 * (c - 20), 0.0)
    grid, comp = _two_parts(crease, (19, 21))
    assert _join(grid, comp)[-1] == 1
    with pytest.raises(ValueError, match="max_gap"):
        join_smooth_parts(comp, np.zeros((len(comp), 2), np.int64), grid, (None, None), FX, -1.0)  # type: ignore[arg-type]
