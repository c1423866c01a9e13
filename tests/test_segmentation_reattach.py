"""segmentation._reattach: the pixel-pair distances computed once give the labels of the
per-round computation exactly (a reference copy of that loop here)."""

from __future__ import annotations

import numpy as np

from processing.segmentation import _reattach


def _reattach_reference(labels, plant, grid, gi, edges, rounds=3):
    h, w = grid.shape[:2]
    lab = np.full((h, w), -1, np.int64)
    lab[gi[:, 0], gi[:, 1]] = labels
    want = np.zeros((h, w), bool)
    want[gi[plant, 0], gi[plant, 1]] = True
    horiz, vert = edges
    for _ in range(rounds):
        free = want & (lab < 0)
        if not free.any():
            break
        best = np.full((h, w), np.inf)
        new = lab.copy()
        s, e, a = slice(None), slice(None, -1), slice(1, None)
        for ok, me, nb in (
            (horiz, (s, e), (s, a)),
            (horiz, (s, a), (s, e)),
            (vert, (e, s), (a, s)),
            (vert, (a, s), (e, s)),
        ):
            d = np.linalg.norm(grid[me] - grid[nb], axis=-1)
            take = ok & free[me] & (lab[nb] >= 0) & (d < best[me])
            best[me] = np.where(take, d, best[me])
            new[me] = np.where(take, lab[nb], new[me])
        if (new == lab).all():
            break
        lab = new
    return lab[gi[:, 0], gi[:, 1]]


def test_reattach_matches_the_per_round_distances():
    rng = np.random.default_rng(3)
    h, w = 40, 50
    grid = rng.normal(0.0, 5.0, (h, w, 3)) + np.array([0.0, 0.0, 700.0])
    grid[rng.random((h, w)) < 0.1] = np.nan  # pixels without depth
    rows, cols = np.nonzero(np.isfinite(grid[..., 0]))
    gi = np.stack([rows, cols], 1)
    labels = np.where(rng.random(len(gi)) < 0.5, rng.integers(0, 4, len(gi)), -1)
    plant = rng.random(len(gi)) < 0.8
    edges = (rng.random((h, w - 1)) < 0.7, rng.random((h - 1, w)) < 0.7)
    for rounds in (1, 3, 6):
        got = _reattach(labels, plant, grid, gi, edges, rounds=rounds)
        want = _reattach_reference(labels, plant, grid, gi, edges, rounds=rounds)
        assert np.array_equal(got, want), rounds
    assert (got >= 0).sum() > (labels >= 0).sum()  # the case reattaches something
