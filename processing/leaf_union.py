"""One leaf's area over several depth images of it: the union of what each saw, shared surface
counted once.

Two stations look at a leaf from several places: the heads of a several-head pushbroom station
(000_..., section 3.4: a top and a side camera "help to overcome overlapping";
:mod:`processing.heads_traits`) and the views of the snapshot station's turning holder (001_...,
Fig. 3A: traits of the multiview model, not of one view; :mod:`processing.plant_traits`). Both
measure a leaf the same way, here:

1. **Per source** (a head or a view), the leaf's points and each point's footprint (mm2) on
   the leaf's fitted surface, from that source's own depth lattice
   (:func:`processing.traits.leaf_traits_and_areas`).
2. **Coverage** (:func:`coverage_matrix` for clouds; the heads run the same loop over their
   measured pixels, unfused depth pixels included, :func:`processing.heads_traits.heads_plant`):
   ``cov[j][i]`` says which of source ``j``'s leaf points source ``i`` saw as leaf surface; the
   rule is the caller's (a point projected into
   ``i``'s depth image through its calibrated pose and lens, the pixel a leaf pixel at the same
   depth: :func:`processing.heads_traits.coverage`), the frames too (the stage positions of the
   heads, the holder poses of the views). Uncovered seams one pixel wide (two lattices' outline
   rules and half a pixel of misregistration) count as covered (:func:`thin_gaps_covered`).
3. **Union** (:func:`union_leaf_areas`): the sources in an order, the base first; the base's
   measured area plus each later source's footprints of the points no earlier source covers.
4. **Completion** (:func:`union_estimate`): the part no source saw is what is estimated. The
   base's own completion (:mod:`processing.occlusion`, from its outline against occluders) is
   an estimate of the whole leaf whose hidden part the other sources measured some of, so the
   estimate is ``max(union, base estimate)`` and ``visible_fraction = union / estimate`` counts
   every source.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy import ndimage

from .cloud import SpectralCloud
from .traits import LeafTraits

__all__ = [
    "coverage_matrix",
    "thin_gaps_covered",
    "union_estimate",
    "union_leaf_areas",
    "union_quality",
]

# covers(j, i, points of source j in its own frame) -> which of them source i covers
Covers = Callable[[int, int, np.ndarray], np.ndarray]


def coverage_matrix(
    clouds: Sequence[SpectralCloud],
    labels: Sequence[np.ndarray],
    covers: Covers,
    opening_px: int = 2,
) -> list[list[np.ndarray | None]]:
    """``cov[j][i]`` (N_j,) bool: which of source ``j``'s leaf points (``labels[j] >= 0``)
    source ``i`` covers (step 2 of the module docstring; ``covers(j, i, points)`` is the rule,
    given source ``j``'s leaf points in ``clouds[j]``'s frame), thin seams counted covered
    (:func:`thin_gaps_covered`); None on the diagonal."""
    n = len(clouds)
    if len(labels) != n:
        raise ValueError(f"coverage_matrix: {n} clouds but {len(labels)} label arrays")
    cov: list[list[np.ndarray | None]] = [[None] * n for _ in range(n)]
    for j, cj in enumerate(clouds):
        on = np.asarray(labels[j]) >= 0
        if len(on) != len(cj):
            raise ValueError(f"source {j}: {len(on)} labels for a cloud of {len(cj)} points")
        for i in range(n):
            if i == j:
                continue
            c = np.zeros(len(cj), bool)
            if on.any():
                c[on] = covers(j, i, cj.points_mm[on])
            shape = cj.grid_shape
            cov[j][i] = (
                c
                if shape is None or cj.grid_index is None
                else thin_gaps_covered(
                    cj.grid_index, (int(shape[0]), int(shape[1])), on, c, opening_px
                )
            )
    return cov


def thin_gaps_covered(
    rc: np.ndarray,
    grid_shape: tuple[int, int],
    on: np.ndarray,
    covered: np.ndarray,
    opening_px: int,
) -> np.ndarray:
    """``covered`` with the uncovered leaf pixels (``rc``: their lattice indices on the
    source's own lattice ``grid_shape``) in bands narrower than ``opening_px`` pixels (a
    morphological opening of the uncovered leaf pixels, a square of ``opening_px`` pixels)
    counted as covered: a one-pixel seam along another source's outline is the two sources'
    outline rules and calibration disagreeing (mixed returns, half a pixel of misregistration),
    not surface that source missed; a hidden part another source measured is an area, and
    survives. 2 (the default): on the two-head station's development plants (not the
    benchmark's), 1 (no opening) added 0.5-2.7 cm2 to leaves the top saw whole, 3 dropped a
    fifth of the hidden part the side measured."""
    if opening_px <= 1:
        return covered
    gap = np.zeros(grid_shape, bool)
    unc = on & ~covered
    gap[rc[unc, 0], rc[unc, 1]] = True
    kept = ndimage.binary_opening(gap, np.ones((opening_px, opening_px), bool))
    return on & ~kept[rc[:, 0], rc[:, 1]] | (covered & ~on)


def union_leaf_areas(
    leaf_areas_mm2: list[np.ndarray], covered: list[list[np.ndarray | None]], order: list[int]
) -> tuple[float, list[float], float, list[np.ndarray]]:
    """One leaf over its sources (step 3): ``leaf_areas_mm2[k]`` source ``k``'s footprints of the
    leaf's points, ``covered[k][i]`` which of them source ``i`` covers (None for ``i == k``),
    ``order`` the sources, base first. Returns (union mm2, each source's added mm2, the shared
    mm2 not counted again, per source the points counted)."""
    added = [0.0] * len(leaf_areas_mm2)
    counted = [np.zeros(len(a), bool) for a in leaf_areas_mm2]
    shared = 0.0
    for pos, k in enumerate(order):
        a = np.asarray(leaf_areas_mm2[k], float)
        seen_before = np.zeros(len(a), bool)
        for i in order[:pos]:
            cov = covered[k][i]
            if cov is not None:
                seen_before |= cov
        counted[k] = ~seen_before
        added[k] = float(a[~seen_before].sum())
        shared += float(a[seen_before].sum())
    return float(sum(added)), added, shared, counted


def union_estimate(base: LeafTraits, added_mm2: float) -> tuple[float, float, float, float]:
    """(union, estimate, high bound, visible fraction) of a leaf, mm2 but the fraction (step 4):
    the base source's measured area (with its filled dropouts) plus ``added_mm2`` the later
    sources added; the estimate ``max(union, base's whole-leaf estimate)``; the high bound the
    base's, raised to the estimate (NaN when the base has none)."""
    union = base.area_measured_cm2 * 100.0 + float(added_mm2)
    estimate = max(union, base.area_cm2 * 100.0)
    high = base.area_cm2_high * 100.0
    high = max(high, estimate) if np.isfinite(high) else float("nan")
    visible = union / estimate if estimate > 0 else float("nan")
    return union, estimate, high, float(visible)


def union_quality(traits: list[LeafTraits], visible: float) -> str:
    """ "small" when every source's view of the leaf was small, "at_image_edge" when every one's
    was at its image edge, "partly_hidden" when all sources together saw < 95 % of the
    estimate, else "ok"."""
    if all(t.quality == "small" for t in traits):
        return "small"
    if all(t.quality == "at_image_edge" for t in traits):
        return "at_image_edge"
    if not visible >= 0.95:
        return "partly_hidden"
    return "ok"
