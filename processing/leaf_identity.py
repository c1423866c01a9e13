"""One leaf id per physical leaf across the views of a multiview capture.

Each view's cloud is segmented on its own organised depth grid (:func:`processing.segmentation.label_leaves`),
so a view's labels are that view's: the same leaf has other numbers in other views, a leaf seen in
two pieces past an occluding leaf is two labels, and two leaves that touch in one view's image can
be one. 001_..., Fig. 3A fuses the views into one model before measuring the plant; this module
gives the leaves of that model.

Method (pure geometry, no spectra): the views' leaf points, brought into the common holder frame
(the poses of :func:`processing.multiview.merge_views`), are binned in a voxel grid; each view gives
each voxel it has leaf points in its majority label there.

1. *Segments matched across views.* Two segments (a view's label) of different views overlap by
   the voxels both occupy, over the smaller one's voxels (the overlap coefficient; a voxel IoU would
   call a leaf half hidden in one view a poor match for the same leaf seen whole); pairs overlapping
   by at least ``min_overlap`` are merged greedily, the most alike first (highest voxel IoU, so that
   the groups of whole leaves form before a segment that spans two leaves is considered), never into
   a group that already holds a segment of the same view: within one view, the segmentation's
   boundaries stand, and a segment spanning two leaves joins one of them only.
2. *Voxels voted.* Each voxel takes the group that most of the views seeing it put it in, a tie
   going to the smaller group of segments of two or more views (a group of one view's segment
   alone, the second piece of a leaf seen past an occluder, loses ties as before): as many
   views split that surface off as lumped it in with a
   neighbour, and a segment boundary is what a view saw (a depth step, a gap), a lumped segment
   only what it did not. (Ties went to the larger group before: of four views, two that
   segmented two touching leaves as one and two that split them tie on every voxel of the
   smaller leaf, and the larger group, the one the lumped segments joined, took it: on the
   generated development plants ``traits-plant-02`` and ``-04`` a leaf of 11 or 23 cm2 was lost
   into its neighbour, which read 25-58 % large.) So a view
   that merged two touching leaves into one segment is outvoted, voxel by voxel, by the views that
   split them (on the voxels of a segment that falls in several groups, its own view's vote is
   dropped: the other views decide, and the voxels only it saw take the group of its nearest voxel
   that others decided); and the second piece of a leaf one view saw on both sides of an occluder (a segment
   that could not join its leaf's group, step 1) loses its voxels to the views that saw the leaf
   whole.
3. Groups left with fewer than ``min_voxels`` voxels join the adjacent group they touch most
   (26-neighbours) or are dropped; the groups are the physical leaves, numbered by decreasing size.

Every view's point then carries the physical leaf of its voxel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LeafIdentity", "identify_leaves"]

# the 13 offsets that list every 26-neighbour pair once
_HALF_26 = np.array(
    [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx, dy, dz) > (0, 0, 0)
    ],
    np.int64,
)


@dataclass
class LeafIdentity:
    """The physical leaves of a multiview capture."""

    labels: list[np.ndarray]  # per view (N_v,): physical leaf id of each point, -1 not a leaf
    count: int  # physical leaves
    voxel_mm: float
    voxel_leaf: np.ndarray  # (M,) physical leaf of each occupied voxel (-1: dropped)
    voxel_centres_mm: np.ndarray  # (M, 3) holder frame
    views_per_leaf: np.ndarray  # (count,) how many views saw each leaf
    edges_cut: int  # adjacent voxel pairs in different leaves


def _pack(q: np.ndarray) -> np.ndarray:
    """One int64 per integer voxel coordinate (any plausible scene: |q| < 2**20)."""
    q = q + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def identify_leaves(
    points_mm: list[np.ndarray],
    labels: list[np.ndarray],
    voxel_mm: float = 3.0,
    min_overlap: float = 0.25,
    min_voxels: int = 8,
) -> LeafIdentity:
    """Physical leaf ids for every view's points (see the module docstring).

    ``points_mm[v]`` (N_v, 3): view ``v``'s points in the common (holder) frame; ``labels[v]`` (N_v,)
    its own leaf labels (-1: not a leaf). ``voxel_mm`` should exceed the residual misregistration
    between views (the multiview ICP's RMSE) and stay below the gap between leaves lying over one
    another.
    """
    _check_inputs(points_mm, labels, voxel_mm, min_overlap)
    leaf_sel = [
        (np.asarray(lab) >= 0) & np.all(np.isfinite(p), 1) for p, lab in zip(points_mm, labels)
    ]
    q_all = (
        np.concatenate(
            [
                np.floor(np.asarray(p)[s] / voxel_mm).astype(np.int64)
                for p, s in zip(points_mm, leaf_sel)
            ]
        )
        if len(points_mm)
        else np.zeros((0, 3), np.int64)
    )
    if not len(q_all):
        empty = [np.full(len(lab), -1, np.int64) for lab in labels]
        return LeafIdentity(
            empty, 0, voxel_mm, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, int), 0
        )
    vt = _voxel_table(q_all, labels, leaf_sel, voxel_mm)
    # 1. segments matched across views by voxel overlap, best first, one segment per view per group
    group = _union_groups(_candidate_pairs(vt, min_overlap), vt.seg_view)
    # 2. each voxel: the group most views seeing it put it in (ties: the larger group)
    gsize = np.bincount(group[vt.table[vt.table >= 0]], minlength=vt.n_seg)
    rank = _tie_rank(gsize, np.bincount(group, minlength=vt.n_seg))
    votes = np.where(vt.table >= 0, group[np.maximum(vt.table, 0)], -1)
    comp = _majority(votes, rank)
    comp = _split_spanning(comp, vt.table, votes, rank, vt.centres)
    # 3. small groups join their most-touching neighbour
    a, b = _adjacent_pairs(vt.uniq, q_all[vt.first])
    comp = _absorb_small(comp, a, b, min_voxels)
    ok = comp >= 0
    ids, sizes = np.unique(comp[ok], return_counts=True)
    rank = np.full(vt.n_seg, -1, np.int64)
    rank[ids[np.argsort(-sizes, kind="stable")]] = np.arange(len(ids))
    voxel_leaf = np.where(ok, rank[np.maximum(comp, 0)], -1)
    out = _point_labels(voxel_leaf, vt.vox, leaf_sel, labels)
    seen = vt.table >= 0
    views_per_leaf = np.array(
        [int(np.any(seen[voxel_leaf == k], 0).sum()) for k in range(len(ids))], int
    )
    cut = int(np.sum((voxel_leaf[a] != voxel_leaf[b])))
    return LeafIdentity(out, len(ids), voxel_mm, voxel_leaf, vt.centres, views_per_leaf, cut)


def _check_inputs(
    points_mm: list[np.ndarray], labels: list[np.ndarray], voxel_mm: float, min_overlap: float
) -> None:
    """Clear errors for views and labels that do not pair up and for bad settings."""
    if len(points_mm) != len(labels):
        raise ValueError(f"{len(points_mm)} views of points but {len(labels)} of labels")
    if voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be > 0, got {voxel_mm}")
    if not 0 < min_overlap <= 1:
        raise ValueError(f"min_overlap must be in (0, 1], got {min_overlap}")
    for v, (p, lab) in enumerate(zip(points_mm, labels)):
        if np.ndim(p) != 2 or np.shape(p)[1] != 3 or len(p) != len(lab):
            raise ValueError(
                f"view {v}: points {np.shape(p)} and labels {np.shape(lab)} do not match (N, 3) / (N,)"
            )


@dataclass
class _VoxelTable:
    """The occupied voxels and, per voxel and view, that view's majority segment there."""

    uniq: np.ndarray  # (M,) packed voxel keys
    first: np.ndarray  # (M,) a leaf point in each voxel
    vox: np.ndarray  # (N,) voxel of each leaf point, views concatenated
    centres: np.ndarray  # (M, 3) voxel centres, mm
    table: np.ndarray  # (M, n_views) segment index or -1
    seg_view: np.ndarray  # (n_seg,) the view of each segment
    seg_size: np.ndarray  # (n_seg,) voxels where the segment is its view's majority
    n_seg: int


def _voxel_table(
    q_all: np.ndarray, labels: list[np.ndarray], leaf_sel: list[np.ndarray], voxel_mm: float
) -> _VoxelTable:
    """Voxelise the leaf points ``q_all`` (integer voxel coordinates, views concatenated) and
    tabulate each view's segments: (view, label) -> index, each view's majority one per voxel."""
    n_views = len(labels)
    views = np.concatenate([np.full(int(s.sum()), v, np.int64) for v, s in enumerate(leaf_sel)])
    labs = np.concatenate([np.asarray(lab, np.int64)[s] for lab, s in zip(labels, leaf_sel)])
    uniq, first, vox = np.unique(_pack(q_all), return_index=True, return_inverse=True)
    centres = (q_all[first] + 0.5) * voxel_mm
    seg_keys, seg_of_point = np.unique(views * (int(labs.max()) + 1) + labs, return_inverse=True)
    seg_view = seg_keys // (int(labs.max()) + 1)
    n_seg = len(seg_keys)
    pair, cnt = np.unique(vox * n_seg + seg_of_point, return_counts=True)
    pv, ps = pair // n_seg, pair % n_seg
    order = np.lexsort((-cnt, seg_view[ps], pv))
    pv, ps = pv[order], ps[order]
    head = np.r_[True, (pv[1:] != pv[:-1]) | (seg_view[ps][1:] != seg_view[ps][:-1])]
    table = np.full((len(uniq), n_views), -1, np.int64)  # voxel x view -> segment
    table[pv[head], seg_view[ps[head]]] = ps[head]
    seg_size = np.bincount(table[table >= 0], minlength=n_seg)
    return _VoxelTable(uniq, first, vox, centres, table, seg_view, seg_size, n_seg)


def _candidate_pairs(vt: _VoxelTable, min_overlap: float) -> list[tuple[float, int, int]]:
    """(IoU, segment, segment) of every two segments of different views sharing at least
    ``min_overlap`` of the smaller one's voxels."""
    n_seg, table, seg_size = vt.n_seg, vt.table, vt.seg_size
    cand: list[tuple[float, int, int]] = []
    n_views = table.shape[1]
    for i in range(n_views):
        for j in range(i + 1, n_views):
            both = (table[:, i] >= 0) & (table[:, j] >= 0)
            if not both.any():
                continue
            sp, sc = np.unique(table[both, i] * n_seg + table[both, j], return_counts=True)
            s, t = sp // n_seg, sp % n_seg
            ov = sc / np.minimum(seg_size[s], seg_size[t])
            iou = sc / (seg_size[s] + seg_size[t] - sc)
            keep = ov >= min_overlap
            cand += list(zip(iou[keep].tolist(), s[keep].tolist(), t[keep].tolist()))
    return cand


def _union_groups(cand: list[tuple[float, int, int]], seg_view: np.ndarray) -> np.ndarray:
    """Group of each segment: candidate pairs joined best IoU first (union-find), never two
    segments of one view in a group."""
    n_seg = len(seg_view)
    parent = list(range(n_seg))
    members: list[set[int]] = [{int(seg_view[k])} for k in range(n_seg)]

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for _, s, t in sorted(cand, key=lambda c: -c[0]):
        rs, rt = root(s), root(t)
        if rs == rt or members[rs] & members[rt]:
            continue
        parent[rt] = rs
        members[rs] |= members[rt]
    return np.array([root(k) for k in range(n_seg)], np.int64)


def _point_labels(
    voxel_leaf: np.ndarray, vox: np.ndarray, leaf_sel: list[np.ndarray], labels: list[np.ndarray]
) -> list[np.ndarray]:
    """Each view's points' physical leaf ids (-1 off the leaves) from their voxels'."""
    out, start = [], 0
    for s, lab in zip(leaf_sel, labels):
        res = np.full(len(lab), -1, np.int64)
        res[s] = voxel_leaf[vox[start : start + int(s.sum())]]
        start += int(s.sum())
        out.append(res)
    return out


def _tie_rank(gsize: np.ndarray, gviews: np.ndarray) -> np.ndarray:
    """Per group, its rank in a tie of votes (lower wins; module docstring, step 2): a group of
    segments of two or more views before one of a single view's segment; among the former the
    smaller, among the latter the larger. ``gsize``: voxels, ``gviews``: views (segments)."""
    top = int(gsize.max(initial=0)) + 1
    return np.where(gviews >= 2, gsize, 2 * top - gsize)


def _majority(votes: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Per row of ``votes`` (voxel x view, group or -1) the most voted group (ties: the lower
    ``rank``, :func:`_tie_rank`; -1 where no view voted)."""
    m, n_groups = len(votes), len(rank)
    rows, cols = np.nonzero(votes >= 0)
    out = np.full(m, -1, np.int64)
    if not len(rows):
        return out
    vp, vc = np.unique(rows * n_groups + votes[rows, cols], return_counts=True)
    vvox, vgrp = vp // n_groups, vp % n_groups
    order = np.lexsort((rank[vgrp], -vc, vvox))
    best = order[np.r_[True, vvox[order][1:] != vvox[order][:-1]]]
    out[vvox[best]] = vgrp[best]
    return out


def _split_spanning(
    comp: np.ndarray,
    table: np.ndarray,
    votes: np.ndarray,
    rank: np.ndarray,
    centres: np.ndarray,
    min_share: float = 0.1,
) -> np.ndarray:
    """A segment whose voxels that other views saw too fall in several groups by the vote (at
    least ``min_share`` of them in each of two) spans several leaves (its view merged them): its view's vote is dropped on its voxels, which take the other views' majority,
    or, where no other view saw them, the group of the nearest of its voxels that others decided
    (``rank``: the groups' tie ranks, :func:`_tie_rank`)."""
    from scipy.spatial import cKDTree

    comp = comp.copy()
    for v in range(table.shape[1]):
        col = table[:, v]
        for s in np.unique(col[col >= 0]):
            mine = np.flatnonzero(col == s)
            shared = mine[(table[mine] >= 0).sum(1) > 1]  # its voxels other views saw too
            if not len(shared):
                continue
            share = np.unique(comp[shared], return_counts=True)[1] / len(shared)
            if np.sum(share >= min_share) < 2:
                continue
            others = votes[mine].copy()
            others[:, v] = -1
            decided = _majority(others, rank)
            ok = decided >= 0
            if not ok.any():
                continue
            if (~ok).any():
                _, nearest = cKDTree(centres[mine[ok]]).query(centres[mine[~ok]])
                decided[~ok] = decided[ok][nearest]
            comp[mine] = decided
    return comp


def _adjacent_pairs(uniq: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every 26-adjacent pair of occupied voxels once (indices into ``uniq``, sorted keys of ``q``)."""
    m = len(uniq)
    src, dst = [], []
    for off in _HALF_26:
        want = _pack(q + off)
        nb = np.minimum(np.searchsorted(uniq, want), m - 1)
        hit = uniq[nb] == want
        src.append(np.flatnonzero(hit))
        dst.append(nb[hit])
    return np.concatenate(src), np.concatenate(dst)


def _absorb_small(comp: np.ndarray, a: np.ndarray, b: np.ndarray, min_voxels: int) -> np.ndarray:
    """Components of fewer than ``min_voxels`` voxels join the adjacent large component they
    touch most (over all adjacent pairs, cut or not); those touching none become -1."""
    comp = comp.astype(np.int64).copy()
    sizes = np.bincount(comp)
    small = sizes < min_voxels
    if not small.any():
        return comp
    ca, cb = comp[a], comp[b]
    pairs = np.concatenate([np.column_stack([ca, cb]), np.column_stack([cb, ca])])
    pairs = pairs[small[pairs[:, 0]] & ~small[pairs[:, 1]]]
    target = np.full(len(sizes), -1, np.int64)
    if len(pairs):
        pu, pc = np.unique(pairs, axis=0, return_counts=True)
        order = np.lexsort((-pc, pu[:, 0]))
        best = order[np.r_[True, pu[order][1:, 0] != pu[order][:-1, 0]]]
        target[pu[best, 0]] = pu[best, 1]
    mapped = np.where(small, target, np.arange(len(sizes)))
    return mapped[comp]
