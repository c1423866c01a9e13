"""Automatic sub-pixel detection and identification of the gauge's chessboard corners.

000_... (section 2.3.1) located the corners semi-automatically (Matlab's
``detectCheckerboardPoints`` on manually given pattern locations) because the upper plane's
corners had to be separated from the lower plane's by hand. Here it is automatic, in the
pushbroom cube and in the ToF sensor's IR amplitude image alike:

1. **saddle candidates**: an X-junction of a chessboard is a saddle of the (lightly smoothed)
   image; candidates are local maxima of ``-det(Hessian)``. A first pass at native resolution
   gives the square size and the chessboard's region; the rest works on that region only;
2. **lattice**: the two dominant neighbour displacements give the lattice vectors; a candidate
   is kept if it is an X-junction (opposite quadrants agree, bright against dark, by 40 % of the
   corner's own range -- board-edge T-junctions and occlusion seams fail this), and candidates
   one lattice step apart with opposite polarity (and, in the IR image, the same depth within
   15 mm, so the two planes stay apart) are linked and indexed by breadth-first search;
3. **sub-pixel**: OpenCV ``cornerSubPix`` in two passes -- a window of a third of a square on
   a lightly smoothed image, then a wider, smoother one kept only where it agrees with the first
   within 0.1 px (near an occluding edge the wide window is pulled away, so the small one
   stands). Images with squares under 16 px (the ToF IR image: ~5.5 px) are upsampled
   (bicubic) first, so the windows hold enough samples;
4. **identification**: each connected lattice component is placed in the gauge lattice (the
   orientation, common to all components and judged by how well all of them fit, and an offset
   per component) so that the most corners land on gauge corners with the right polarity
   (white square parity). The upper board's 9 x 9 block only fits inside the cuboid, the lower
   ring only around it, so the planes separate themselves; a component spanning both (linked
   across the cuboid's edge) is split and each part placed on its own; corners on the cuboid's
   edge (seams) are dropped.

The gauge is symmetric under a half turn about its centre, and a pinhole camera cannot tell the
two apart from the gauge alone; in the pushbroom cube the scan direction breaks the symmetry
(gauge +y is imaged at growing stage positions). Where a symmetry remains,
:func:`identify` returns every equally good hypothesis and the fit decides
(:mod:`calibration.fit`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .gauge import Gauge
from .model import CalibrationError

# the 8 orientations of the square lattice: (i, j) = T @ (a, b)
D4 = [
    np.array(m, int)
    for m in (
        [[1, 0], [0, 1]],
        [[0, -1], [1, 0]],
        [[-1, 0], [0, -1]],
        [[0, 1], [-1, 0]],
        [[1, 0], [0, -1]],
        [[-1, 0], [0, 1]],
        [[0, 1], [1, 0]],
        [[0, -1], [-1, 0]],
    )
]


@dataclass
class Lattice:
    """Saddle corners of one image linked into lattice components."""

    rc: np.ndarray  # (n, 2) sub-pixel (row, col)
    ab: np.ndarray  # (n, 2) local lattice index within its component
    component: np.ndarray  # (n,) component label
    polarity: np.ndarray  # (n,) +1 where the quadrants along g1 + g2 are bright
    g1: np.ndarray  # lattice vectors (row, col), pixels
    g2: np.ndarray
    spacing_px: float


@dataclass
class GaugeCorners:
    """Identified corners: image position, gauge lattice index, plane (0 lower, 1 upper)."""

    rc: np.ndarray  # (n, 2) (row, col) sub-pixel
    ij: np.ndarray  # (n, 2) gauge lattice indices
    plane: np.ndarray  # (n,) 0 lower, 1 upper
    orientation: np.ndarray  # 2x2 T: (i, j) = T @ (a, b) + offset
    score: float
    spacing_px: float
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.plane)


# ------------------------------------------------------------------------------ image prep
def normalise(image: np.ndarray) -> np.ndarray:
    """float32 image scaled so the 1st..99th percentile of its finite values spans 0..1."""
    img = np.asarray(image, np.float32)
    finite = np.isfinite(img)
    if finite.sum() < 16:
        raise CalibrationError("image has fewer than 16 finite pixels")
    lo, hi = np.percentile(img[finite], [1.0, 99.0])
    if hi <= lo:
        raise CalibrationError("image has no contrast (1st and 99th percentiles are equal)")
    out = (np.where(finite, img, lo) - lo) / (hi - lo)
    return np.clip(out, -0.5, 1.5).astype(np.float32)


def contrast_image(
    cube: np.ndarray, bands: int = 12, chunk_lines: int = 128
) -> tuple[np.ndarray, np.ndarray]:
    """A high-contrast 2-D image (lines, pixels) of a cube ``(lines, pixels, bands)``: the mean
    of the ``bands`` bands with the largest spatial standard deviation (chessboard contrast),
    estimated on every 8th line. Streams the cube in chunks of lines, so a memmap is never read
    whole into memory. Returns ``(image, band_indices)``."""
    if cube.ndim != 3:
        raise CalibrationError(f"cube must be (lines, pixels, bands); got shape {cube.shape}")
    n_lines = cube.shape[0]
    step = max(1, n_lines // 64)
    sample = np.asarray(cube[::step, ::4], np.float32)  # ~64 lines, every 4th pixel
    sd = sample.reshape(-1, sample.shape[-1]).std(0)
    order = np.argsort(sd)[::-1]
    idx = np.sort(order[: min(bands, cube.shape[2])])
    out = np.empty(cube.shape[:2], np.float32)
    for s in range(0, n_lines, chunk_lines):
        out[s : s + chunk_lines] = np.asarray(
            cube[s : s + chunk_lines][:, :, idx], np.float32
        ).mean(-1)
    return out, idx


# ------------------------------------------------------------------------------ candidates
def saddle_candidates(
    img: np.ndarray, sigma: float = 1.2, rel_threshold: float = 0.08, min_distance: float = 0.0
) -> np.ndarray:
    """(n, 2) integer (row, col) of saddle maxima of ``-det(H)`` of the smoothed image."""
    s = ndimage.gaussian_filter(img.astype(np.float64), sigma)
    iyy = ndimage.gaussian_filter1d(ndimage.gaussian_filter1d(s, 1.0, axis=0, order=2), 1.0, axis=1)
    ixx = ndimage.gaussian_filter1d(ndimage.gaussian_filter1d(s, 1.0, axis=1, order=2), 1.0, axis=0)
    ixy = ndimage.gaussian_filter1d(
        ndimage.gaussian_filter1d(s, 1.0, axis=0, order=1), 1.0, axis=1, order=1
    )
    resp = ixy * ixy - ixx * iyy
    size = max(3, int(round(max(3 * sigma, min_distance))) | 1)
    peak = (resp == ndimage.maximum_filter(resp, size=size)) & (resp > 0)
    vals = resp[peak]
    if vals.size == 0:
        return np.zeros((0, 2), int)
    thr = rel_threshold * np.percentile(vals, 99.5)
    rc = np.argwhere(peak & (resp > thr))
    border = 3
    keep = (
        (rc[:, 0] >= border)
        & (rc[:, 0] < img.shape[0] - border)
        & (rc[:, 1] >= border)
        & (rc[:, 1] < img.shape[1] - border)
    )
    return rc[keep]


def lattice_vectors(rc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two lattice vectors (row, col) from the dominant nearest-neighbour displacements."""
    if len(rc) < 9:
        raise CalibrationError(
            f"only {len(rc)} chessboard corner candidates found; need at least 9"
        )
    tree = cKDTree(rc)
    _, nn = tree.query(rc, k=5)
    d = (rc[nn[:, 1:]] - rc[:, None, :]).reshape(-1, 2).astype(float)
    length = np.linalg.norm(d, axis=1)
    # the typical spacing: the most common nearest-neighbour distance
    near = np.sort(length.reshape(-1, 4), axis=1)[:, 0]
    spacing = np.median(near)
    ok = (length > 0.6 * spacing) & (length < 1.5 * spacing)
    d, length = d[ok], length[ok]
    ang = np.mod(np.degrees(np.arctan2(d[:, 0], d[:, 1])), 180.0)
    hist, edges = np.histogram(ang, bins=180, range=(0, 180))
    hist = ndimage.uniform_filter1d(hist.astype(float), 5, mode="wrap")
    a1 = edges[np.argmax(hist)] + 0.5
    dist1 = np.abs((ang - a1 + 90) % 180 - 90)
    far = dist1 > 30
    if not far.any():
        raise CalibrationError("corner candidates do not form a 2-D lattice")
    h2, _ = np.histogram(ang[far], bins=180, range=(0, 180))
    h2 = ndimage.uniform_filter1d(h2.astype(float), 5, mode="wrap")
    a2 = edges[np.argmax(h2)] + 0.5

    def vec(a: float) -> np.ndarray:
        sel = np.abs((ang - a + 90) % 180 - 90) < 10
        dd = d[sel]
        u = np.array([np.sin(np.radians(a)), np.cos(np.radians(a))])
        dd = dd * np.sign(dd @ u)[:, None]  # fold to one direction
        return np.median(dd, axis=0)

    g1, g2 = vec(a1), vec(a2)
    # a fixed order: g1 the more "row" one, both pointing to growing row/col
    if abs(g1[0]) < abs(g2[0]):
        g1, g2 = g2, g1
    if g1[0] < 0:
        g1 = -g1
    if g2[1] < 0:
        g2 = -g2
    return g1, g2


def _squareness(rc: np.ndarray) -> tuple[float, float, float]:
    """(badness, col/row length ratio, support) of the lattice of points ``rc``: badness 0 for
    a square lattice; support, the fraction of points with at least 3 of their 4 lattice
    neighbours (a lattice of a few spurious saddles explains few points)."""
    try:
        g1, g2 = lattice_vectors(rc)
    except CalibrationError:
        return np.inf, 1.0, 0.0
    n1, n2 = np.linalg.norm(g1), np.linalg.norm(g2)
    cos = abs(g1 @ g2) / max(n1 * n2, 1e-9)
    tree = cKDTree(rc)
    count = np.zeros(len(rc))
    for g in (g1, -g1, g2, -g2):
        dist, _ = tree.query(rc + g)
        count += dist < 0.2 * np.linalg.norm(g)
    return float(abs(np.log(n2 / n1)) + cos), float(n2 / n1), float((count >= 3).mean())


def row_aspect(image: np.ndarray, lo: float = 0.3, hi: float = 3.0) -> float:
    """How much longer a chessboard square is across the columns than along the rows of
    ``image``: the factor by which rows must be stretched for square squares.

    A pushbroom cube's rows are scan lines: one row is the scan step along the travel, one column
    the across-line pixel footprint, and the two differ by the frame rate, the scan speed and the
    camera height (000_... scans at 0.234 mm per line with a ~0.28 mm footprint; a 24 Hz scan makes
    lines 2.1x the footprint). The saddle candidates of the native image are stretched along the
    rows by trial factors on a geometric grid over [``lo``, ``hi``]; of the factors whose
    nearest-neighbour lattice is nearly square (equal lattice vector lengths, at right angles),
    the one whose lattice explains the most candidates wins (a stretch can also square a lattice
    of spurious saddles between the planes), refined by the remaining length ratio."""
    img = normalise(image)
    rc0 = saddle_candidates(img, sigma=1.0, min_distance=3).astype(float)
    if len(rc0) < 9:
        raise CalibrationError(
            f"only {len(rc0)} chessboard corner candidates found; need at least 9"
        )
    trials = [(s, *_squareness(rc0 * [s, 1.0])) for s in np.geomspace(lo, hi, 29)]
    finite = [t for t in trials if np.isfinite(t[1])]
    if not finite:
        raise CalibrationError(
            "corner candidates do not form a 2-D lattice at any line spacing between "
            f"{lo} and {hi} times the pixel footprint"
        )
    square = [t for t in finite if t[1] < 0.15] or [min(finite, key=lambda t: t[1])]
    s = max(square, key=lambda t: (t[3], -t[1]))[0]
    # g1 is the more row-like vector: stretching rows by s * (|g2| / |g1|) squares it
    for _ in range(2):
        bad, ratio, _ = _squareness(rc0 * [s, 1.0])
        if not np.isfinite(bad):
            break
        s *= ratio
    return float(s)


def stretch(
    image: np.ndarray, row_factor: float, keep: tuple[float, float] = (0.7, 1.4)
) -> tuple[np.ndarray, tuple[float, float]]:
    """``image`` resampled (bicubic, never shrunk) so that rows are ``row_factor`` times as far
    apart as columns; returns the image and the (row, col) scale from input to output pixels.
    Within ``keep`` the image is returned as it is: the lattice search and the sub-pixel windows
    handle that much anisotropy on the native pixels, which interpolation would only blur."""
    h, w = image.shape
    sr, sc = (row_factor, 1.0) if row_factor >= 1 else (1.0, 1.0 / row_factor)
    if keep[0] <= row_factor <= keep[1]:
        return image, (1.0, 1.0)
    out_h, out_w = int(round(h * sr)), int(round(w * sc))
    img = np.where(np.isfinite(image), image, np.nanmedian(image)).astype(np.float32)
    return cv2.resize(img, (out_w, out_h), interpolation=cv2.INTER_CUBIC), (out_h / h, out_w / w)


def _bilinear(img: np.ndarray, rc: np.ndarray) -> np.ndarray:
    return ndimage.map_coordinates(
        img, [rc[..., 0].ravel(), rc[..., 1].ravel()], order=1, mode="nearest"
    ).reshape(rc.shape[:-1])


def x_junction(
    img_s: np.ndarray, rc: np.ndarray, g1: np.ndarray, g2: np.ndarray, contrast: float
) -> tuple[np.ndarray, np.ndarray]:
    """(is_x, polarity): opposite quadrants (sampled 0.3 of a step along the diagonals) must
    agree, bright against dark, by at least 40 % of the corner's own range (a board-edge
    T-junction has one bright and one dark quadrant against two of a third shade: rejected);
    polarity +1 where the pair along ``g1 + g2`` is bright."""
    dA, dB = 0.3 * (g1 + g2), 0.3 * (g1 - g2)
    q = _bilinear(img_s, np.stack([rc + dA, rc - dA, rc + dB, rc - dB], axis=1))
    a, b = q[:, :2], q[:, 2:]
    pol = np.where(a.mean(1) > b.mean(1), 1, -1)
    bright = np.where(pol[:, None] > 0, a, b)
    dark = np.where(pol[:, None] > 0, b, a)
    margin = bright.min(1) - dark.max(1)
    span = bright.max(1) - dark.min(1)
    return (margin > 0.4 * span) & (span > 0.2 * contrast), pol


def subpixel(img: np.ndarray, rc: np.ndarray, half_window: int) -> np.ndarray:
    """OpenCV ``cornerSubPix`` refinement of (row, col) corners."""
    pts = np.ascontiguousarray(rc[:, ::-1], np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    out = cv2.cornerSubPix(
        np.ascontiguousarray(img, np.float32), pts, (half_window, half_window), (-1, -1), crit
    )
    return out.reshape(-1, 2)[:, ::-1].astype(float)


def link(
    rc: np.ndarray,
    polarity: np.ndarray,
    g1: np.ndarray,
    g2: np.ndarray,
    tol: float = 0.3,
    heights: np.ndarray | None = None,
    max_step_mm: float = 15.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Index corners by breadth-first search over lattice steps (mutual nearest within ``tol``
    of a step, opposite polarity; with ``heights`` (e.g. depth at each corner, mm) no step
    between corners more than ``max_step_mm`` apart, so the planes stay apart). Returns local
    indices (a, b) and component labels (-1: isolated or inconsistent)."""
    n = len(rc)
    tree = cKDTree(rc)
    steps = [(g1, (1, 0)), (-g1, (-1, 0)), (g2, (0, 1)), (-g2, (0, -1))]
    nbr = -np.ones((n, 4), int)
    for k, (g, _) in enumerate(steps):
        dist, idx = tree.query(rc + g, k=1)
        ok = (dist < tol * np.linalg.norm(g)) & (polarity[idx] != polarity)
        if heights is not None:
            with np.errstate(invalid="ignore"):
                ok &= np.abs(heights[idx] - heights) <= max_step_mm
        nbr[ok, k] = idx[ok]
    # mutual: the reverse step from the neighbour comes back
    rev = [1, 0, 3, 2]
    for k in range(4):
        has = nbr[:, k] >= 0
        back = np.full(n, -1)
        back[has] = nbr[nbr[has, k], rev[k]]
        nbr[has & (back != np.arange(n)), k] = -1
    ab = np.zeros((n, 2), int)
    comp = -np.ones(n, int)
    label = 0
    for seed in range(n):
        if comp[seed] >= 0 or (nbr[seed] < 0).all():
            continue
        comp[seed] = label
        ab[seed] = 0
        queue = deque([seed])
        members = [seed]
        bad = False
        while queue:
            p = queue.popleft()
            for k, (_, (da, db)) in enumerate(steps):
                q = nbr[p, k]
                if q < 0:
                    continue
                want = ab[p] + (da, db)
                if comp[q] < 0:
                    comp[q] = label
                    ab[q] = want
                    queue.append(q)
                    members.append(q)
                elif comp[q] == label and (ab[q] != want).any():
                    bad = True
        if bad:
            # an inconsistent component (two corners claim one index): drop the duplicates
            idx = np.array(members)
            keys = ab[idx, 0] * 100003 + ab[idx, 1]
            uniq, counts = np.unique(keys, return_counts=True)
            dup = np.isin(keys, uniq[counts > 1])
            comp[idx[dup]] = -1
        label += 1
    return ab, comp


def find_lattice(
    image: np.ndarray,
    min_spacing_px: float = 16.0,
    depth_mm: np.ndarray | None = None,
    two_pass: bool = True,
    agree_px: float = 0.1,
) -> Lattice:
    """Saddle corners of a chessboard image (any band combination; NaN allowed), linked into
    lattice components, refined to sub-pixel accuracy (coordinates in the input image). With
    ``depth_mm`` (registered to the image) corners at different depths are not linked."""
    img = normalise(image)
    rc0 = saddle_candidates(img, sigma=1.0, min_distance=5)
    g1, g2 = lattice_vectors(rc0)
    spacing = float(min(np.linalg.norm(g1), np.linalg.norm(g2)))
    # work on the chessboard's region only: candidates with lattice neighbours, plus a margin
    dist, _ = cKDTree(rc0).query(rc0, k=min(5, len(rc0)))
    latticed = ((dist[:, 1:] > 0.7 * spacing) & (dist[:, 1:] < 1.4 * spacing)).sum(1) >= 2
    origin = np.zeros(2)
    if latticed.sum() >= 9:
        margin = 2.0 * max(np.linalg.norm(g1), np.linalg.norm(g2))
        lo_rc = np.maximum(np.floor(rc0[latticed].min(0) - margin), 0).astype(int)
        hi_rc = np.minimum(np.ceil(rc0[latticed].max(0) + margin) + 1, img.shape).astype(int)
        img = img[lo_rc[0] : hi_rc[0], lo_rc[1] : hi_rc[1]]
        origin = lo_rc.astype(float)
        if depth_mm is not None:
            depth_mm = depth_mm[lo_rc[0] : hi_rc[0], lo_rc[1] : hi_rc[1]]
    scale = 1
    if spacing < min_spacing_px:
        scale = int(np.ceil(min_spacing_px / spacing))
        h, w = img.shape
        img = cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
    sigma = max(1.0, 0.08 * spacing * scale)
    rc = saddle_candidates(img, sigma=sigma, min_distance=0.5 * spacing * scale)
    g1, g2 = lattice_vectors(rc)
    img_s = ndimage.gaussian_filter(img, 0.06 * spacing * scale)
    lo, hi = np.percentile(img_s, [5, 95])
    is_x, pol = x_junction(img_s, rc.astype(float), g1, g2, hi - lo)
    rc, pol = rc[is_x].astype(float), pol[is_x]
    if len(rc) < 9:
        raise CalibrationError(f"only {len(rc)} chessboard X-junctions found; need at least 9")
    # light smoothing steadies cornerSubPix on aliased, noisy edges. Two passes: a small
    # window (a third of a square), then a larger, smoother one that is kept only where it
    # agrees with the first (an occluding edge inside the large window pulls it away)
    s_px = spacing * scale
    refined = subpixel(
        ndimage.gaussian_filter(img, max(0.5, 0.08 * s_px)), rc, max(2, int(round(s_px / 3)))
    )
    stay = np.linalg.norm(refined - rc, axis=1) < 0.25 * s_px
    rc, pol = refined[stay], pol[stay]
    if two_pass:
        wide = subpixel(
            ndimage.gaussian_filter(img, 0.12 * s_px), rc, max(2, int(round(0.42 * s_px)))
        )
        agree = np.linalg.norm(wide - rc, axis=1) < agree_px * scale
        rc = np.where(agree[:, None], wide, rc)
    if scale > 1:
        rc = (rc + 0.5) / scale - 0.5
        g1, g2 = g1 / scale, g2 / scale
    heights = None if depth_mm is None else _median_depth(depth_mm, rc)
    ab, comp = link(rc, pol, g1, g2, heights=heights)
    return Lattice(rc + origin, ab, comp, pol, g1, g2, spacing)


def _median_depth(depth_mm: np.ndarray, rc: np.ndarray, r: int = 1) -> np.ndarray:
    h, w = depth_mm.shape
    out = np.full(len(rc), np.nan)
    for k, (row, col) in enumerate(np.round(rc).astype(int)):
        patch = depth_mm[
            max(0, row - r) : min(h, row + r + 1), max(0, col - r) : min(w, col + r + 1)
        ]
        if np.isfinite(patch).any():
            out[k] = np.nanmedian(patch)
    return out


# ------------------------------------------------------------------------------ identification
def _expected_polarity(T: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """Polarity (+1: the g1 + g2 diagonal bright) of gauge corners ``ij`` seen through ``T``.
    At corner (i, j) the bright diagonal is gauge (+1, +1) when i + j is even (square (i, j)
    white)."""
    d = np.linalg.inv(T) @ np.array([1, 1])  # gauge (1, 1) in (a, b)
    along_ab = 1 if d[0] * d[1] > 0 else -1
    even = (ij[:, 0] + ij[:, 1]) % 2 == 0
    return np.where(even, along_ab, -along_ab)


def _place(
    gauge: Gauge, T: np.ndarray, ab: np.ndarray, pol: np.ndarray, only_plane: int | None = None
) -> tuple[int, np.ndarray, int]:
    """Best offset of one component under orientation ``T``: (score, offset, runner-up).

    Every candidate offset is scored at once: a corner scores +1 where it lands on a gauge
    corner (of ``only_plane``, if given) with the polarity it shows, -2 otherwise. Ties go to the
    first offset in (i0, j0) row order."""
    m = np.rint(ab @ T.T).astype(int)
    n = gauge.lower_squares
    lo_i, hi_i = 1 - m[:, 0].max(), n - 1 - m[:, 0].min()
    lo_j, hi_j = 1 - m[:, 1].max(), n - 1 - m[:, 1].min()
    i0, j0 = np.meshgrid(
        np.arange(lo_i - 1, hi_i + 2), np.arange(lo_j - 1, hi_j + 2), indexing="ij"
    )
    offsets = np.column_stack([i0.ravel(), j0.ravel()])
    ij = m[None, :, :] + offsets[:, None, :]  # (offsets, corners, 2)
    plane = gauge.plane_of(ij.reshape(-1, 2)).reshape(ij.shape[:2])
    on_gauge = (plane >= 0) if only_plane is None else (plane == only_plane)
    good = on_gauge & (_expected_polarity(T, ij.reshape(-1, 2)).reshape(ij.shape[:2]) == pol)
    n_good = good.sum(axis=1)
    scores = n_good - 2 * (good.shape[1] - n_good)
    k = int(np.argmax(scores))
    runner = int(np.sort(scores)[-2]) if len(scores) > 1 else -(10**9)
    return int(scores[k]), offsets[k].copy(), runner


SYMMETRY_NAMES: dict[tuple[tuple[int, ...], ...], str] = {
    ((-1, 0), (0, -1)): "a half turn about the gauge's centre",
    ((0, 1), (1, 0)): "a mirror about the gauge's x = y diagonal",
    ((0, -1), (-1, 0)): "a mirror about the gauge's x = -y diagonal",
    ((-1, 0), (0, 1)): "a mirror across the gauge's x axis",
    ((1, 0), (0, -1)): "a mirror across the gauge's y axis",
    ((0, -1), (1, 0)): "a quarter turn",
    ((0, 1), (-1, 0)): "a quarter turn",
}

# what tells each symmetry's two identifications apart, for the error message
SEPARATED_BY = {
    "a half turn about the gauge's centre": "the stage direction (gauge +y is imaged at growing stage positions)",
    "a mirror about the gauge's x = y diagonal": "the stage travel per gauge square (one square along gauge y)",
    "a mirror about the gauge's x = -y diagonal": "the stage travel per gauge square (one square along gauge y)",
    "a mirror across the gauge's x axis": "the chessboard's colour phase against the cuboid (the upper board's edge rows)",
    "a mirror across the gauge's y axis": "the chessboard's colour phase against the cuboid (the upper board's edge rows)",
    "a quarter turn": "the square colours at the corners (a quarter turn swaps black and white)",
}


def symmetry_between(t1: np.ndarray, t2: np.ndarray) -> str:
    """Name of the gauge symmetry that maps identification ``t1`` onto ``t2`` (both (i, j) = T (a, b))."""
    s = np.rint(t2 @ np.linalg.inv(t1)).astype(int)
    return SYMMETRY_NAMES.get(tuple(map(tuple, s.tolist())), "the identity")


def lattice_travel(lat: Lattice, positions_mm: np.ndarray) -> np.ndarray:
    """Stage travel (mm) per unit step of the lattice indices ``a`` and ``b``: the stage
    positions at which the corners were imaged (``positions_mm``, one per corner of ``lat``),
    fitted by ``p = alpha a + beta b + c_k`` with one offset per component. For any camera pose,
    a point at platform ``(x, y, z)`` is imaged when it crosses the fixed view plane, at
    ``p = y + (n_x x + n_z z - d) / n_y``: one gauge square along gauge y is exactly one square of
    travel, one along gauge x only ``n_x / n_y`` of one (``tan`` of the camera's yaw)."""
    p = np.asarray(positions_mm, float)
    comps = [c for c in np.unique(lat.component) if c >= 0 and (lat.component == c).sum() >= 3]
    sel = np.isin(lat.component, comps) & np.isfinite(p)
    if sel.sum() < 3 + len(comps):
        raise CalibrationError(
            f"only {int(sel.sum())} linked corners: too few to measure the stage travel "
            "per gauge square"
        )
    onehot = (lat.component[sel][:, None] == np.array(comps)[None, :]).astype(float)
    a = np.column_stack([lat.ab[sel].astype(float), onehot])
    coef, *_ = np.linalg.lstsq(a, p[sel], rcond=None)
    return coef[:2]


def identify(
    lat: Lattice,
    gauge: Gauge,
    travel_per_step: np.ndarray | None = None,
    proper: bool | None = None,
    min_component: int = 6,
    travel_tolerance: float = 0.15,
) -> list[GaugeCorners]:
    """Place the lattice components in the gauge.

    ``travel_per_step``: the stage travel (mm) per unit lattice step a and b
    (:func:`lattice_travel`; pushbroom cubes). An orientation is kept only if one gauge square
    along gauge +y is one square of travel, forward, within ``travel_tolerance``: this removes
    the half turn (the travel would be backwards) and the diagonal mirrors (the travel along
    gauge x is ``tan(yaw)`` of a square) at any camera yaw under ~40 deg, whatever the line rate,
    scan direction or camera height. The mirrors across an axis are told apart by the colour
    phase of the chessboard against the cuboid (a mirrored chessboard fits only one square off,
    where the upper board no longer fits the cuboid's top), scored below.

    ``proper``: True if the image is a proper (non-mirrored) view of the gauge's top (a pinhole
    camera looking down; its (col, row) frame is left-handed against the gauge's (x, y)).
    Returns the hypotheses that explain the corners best (one, or several related by a gauge
    symmetry), best first."""
    comps = [c for c in np.unique(lat.component) if c >= 0]
    comps = [c for c in comps if (lat.component == c).sum() >= min_component]
    if not comps:
        raise CalibrationError(
            f"no chessboard lattice component of at least {min_component} corners was found"
        )
    results = []
    G = np.column_stack([lat.g1, lat.g2])  # (row, col) of a unit step in a and b
    for T in D4:
        if not _orientation_allowed(T, G, gauge, travel_per_step, travel_tolerance, proper):
            continue
        rcs: list[np.ndarray] = []
        ijs: list[np.ndarray] = []
        planes: list[np.ndarray] = []
        notes: list[str] = []
        total = 0.0
        for c in comps:
            score, placed = _place_component(
                lat, gauge, T, lat.component == c, min_component, notes
            )
            # the orientation is judged by how well every component fits, placed or not
            total += max(score, 0)
            if placed is not None:
                rcs.append(placed[0])
                ijs.append(placed[1])
                planes.append(placed[2])
        if not rcs:
            continue
        results.append(
            GaugeCorners(
                np.concatenate(rcs),
                np.concatenate(ijs),
                np.concatenate(planes),
                T,
                float(total),
                lat.spacing_px,
                notes,
            )
        )
    if not results:
        raise _no_orientation(gauge, travel_per_step)
    results.sort(key=lambda r: -r.score)
    top = results[0].score
    best = [r for r in results if r.score >= top - 1e-9]
    for r in best:
        _dedupe(r)
    return best


def _orientation_allowed(
    T: np.ndarray,
    G: np.ndarray,
    gauge: Gauge,
    travel_per_step: np.ndarray | None,
    travel_tolerance: float,
    proper: bool | None,
) -> bool:
    """Whether gauge orientation ``T`` agrees with the stage travel (one gauge square along +y is
    one square of travel, forward) and with the view's handedness, where those are known."""
    # image direction of gauge +x and +y: (a, b) = T^-1 (i, j)
    Ti = np.linalg.inv(T)
    ex, ey = G @ Ti[:, 0], G @ Ti[:, 1]
    if travel_per_step is not None:
        along_y = float(np.asarray(travel_per_step, float) @ Ti[:, 1])
        if abs(along_y / gauge.square_mm - 1.0) > travel_tolerance:
            return False
    if proper is not None:
        det = ex[1] * ey[0] - ex[0] * ey[1]  # (col, row) determinant
        if (det < 0) != proper:
            return False
    return True


def _place_component(
    lat: Lattice, gauge: Gauge, T: np.ndarray, sel: np.ndarray, min_component: int, notes: list[str]
) -> tuple[float, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """One lattice component (``sel``) placed in the gauge in orientation ``T``: (its placement
    score, and the image (row, col), gauge (i, j) and plane of its corners that fit, or None when
    it cannot be placed unambiguously). What was trimmed or re-placed is added to ``notes``."""
    ab, pol = lat.ab[sel], lat.polarity[sel]
    score, off, runner = _place(gauge, T, ab, pol)
    first_score = score
    if score <= 0 or runner >= score:
        trimmed = _trim_and_place(gauge, T, ab, pol)
        if trimmed is None:
            notes.append(f"component of {sel.sum()} corners could not be placed unambiguously")
            return first_score, None
        keep, score, off = trimmed
        notes.append(
            f"component of {sel.sum()} corners placed without its {int((~keep).sum())} outermost "
            "corners (linked across the cuboid's edge)"
        )
        sel = sel.copy()
        sel[np.flatnonzero(sel)[~keep]] = False
        ab, pol = lat.ab[sel], lat.polarity[sel]
    ij = ab @ T.T + off
    plane = gauge.plane_of(ij)
    # a component that spans both planes was linked across the cuboid's edge, where
    # parallax may shift one plane by a square: place each plane's part on its own
    for p in (0, 1):
        part = plane == p
        if part.sum() >= min_component:
            s_p, off_p, run_p = _place(gauge, T, ab[part], pol[part], only_plane=p)
            if s_p > run_p and (off_p != off).any():
                ij[part] = ab[part] @ T.T + off_p
                notes.append(
                    f"{part.sum()} corners of plane {p} re-placed by {(off_p - off).tolist()}"
                )
    plane = gauge.plane_of(ij)
    good = (plane >= 0) & (_expected_polarity(T, ij) == pol)
    return first_score, (lat.rc[sel][good], ij[good], plane[good])


def _no_orientation(gauge: Gauge, travel_per_step: np.ndarray | None) -> CalibrationError:
    """The error when no orientation explains the corners (with the travel it was held to)."""
    if travel_per_step is not None:
        a, b = (float(t) for t in travel_per_step)
        return CalibrationError(
            "the chessboard corners could not be matched to the gauge in any orientation whose gauge y "
            f"is the stage travel: one lattice step is {a:.2f} mm and {b:.2f} mm of travel along the two "
            f"lattice directions, and neither is one {gauge.square_mm:g} mm square (is the gauge's square "
            "size right, and the camera turned less than ~40 deg about the vertical?)"
        )
    return CalibrationError(
        "the chessboard corners could not be matched to the gauge in any orientation"
    )


def _trim_and_place(
    gauge: Gauge, T: np.ndarray, ab: np.ndarray, pol: np.ndarray, min_left: int = 6
) -> tuple[np.ndarray, int, np.ndarray] | None:
    """A component that fits no offset unambiguously, because it was linked across the cuboid's
    edge into a row or column of the other plane (parallax puts one plane's corners a lattice step
    from the other's), placed without its outermost rows or columns: each side, and each pair of
    sides, trimmed by one; the trim that places the rest with the widest margin over the
    runner-up wins. Returns (kept mask, score, offset) or None."""
    lo, hi = ab.min(0), ab.max(0)
    sides = [ab[:, 0] == lo[0], ab[:, 0] == hi[0], ab[:, 1] == lo[1], ab[:, 1] == hi[1]]
    trims = [s for s in sides] + [sides[i] | sides[j] for i in range(4) for j in range(i + 1, 4)]
    best: tuple[int, int, np.ndarray, int, np.ndarray] | None = None
    for t in trims:
        keep = ~t
        if keep.sum() < min_left:
            continue
        score, off, runner = _place(gauge, T, ab[keep], pol[keep])
        if score <= 0 or runner >= score:
            continue
        key = (score - runner, int(keep.sum()))
        if best is None or key > best[:2]:
            best = (key[0], key[1], keep, score, off)
    return None if best is None else (best[2], best[3], best[4])


def _dedupe(gc: GaugeCorners) -> None:
    """Two image corners identified as one gauge corner (overlapping components): drop both."""
    keys = gc.ij[:, 0] * 1000 + gc.ij[:, 1] + 10**6 * gc.plane
    uniq, counts = np.unique(keys, return_counts=True)
    keep = ~np.isin(keys, uniq[counts > 1])
    if not keep.all():
        gc.notes.append(f"{(~keep).sum()} corners claimed twice were dropped")
        gc.rc, gc.ij, gc.plane = gc.rc[keep], gc.ij[keep], gc.plane[keep]


# ------------------------------------------------------------------------------ depth
def depth_points_at(
    depth_mm: np.ndarray, intrinsics, rc: np.ndarray, radius_px: float, min_pixels: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (n, 3) in the depth sensor frame at sub-pixel image corners ``rc`` (row, col).

    Around each corner the surface is a plane, and for a plane the inverse z-depth is linear in
    the pixel coordinates (``1/z = (n . ray) / d``); so ``1/z = a + b dc + c dr`` is fitted to the
    valid pixels within ``radius_px`` -- robustly, iterated with a 3-MAD cut, so a neighbouring
    surface in the window (the cuboid's side, the other plane) does not pull it -- and evaluated
    at the corner. Unlike fitting a plane to the 3-D points, this stays well conditioned when the
    depth noise exceeds the window's width. Returns ``(points, ok)``; ``ok`` is False where too
    few valid pixels remain."""
    h, w = depth_mm.shape
    r = int(np.ceil(radius_px))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    disk = (dy**2 + dx**2) <= radius_px**2
    dy, dx = dy[disk], dx[disk]
    out = np.full((len(rc), 3), np.nan)
    ok = np.zeros(len(rc), bool)
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    for k, (row, col) in enumerate(rc):
        r0, c0 = int(np.round(row)), int(np.round(col))
        rr, cc = r0 + dy, c0 + dx
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        rr, cc = rr[inside], cc[inside]
        z = depth_mm[rr, cc].astype(float)
        v = np.isfinite(z) & (z > 0)
        if v.sum() < min_pixels:
            continue
        inv = 1.0 / z[v]
        a = np.column_stack([np.ones(v.sum()), cc[v] - col, rr[v] - row])
        keep = np.ones(len(inv), bool)
        coef = None
        for _ in range(5):
            if keep.sum() < min_pixels:
                coef = None
                break
            coef = np.linalg.lstsq(a[keep], inv[keep], rcond=None)[0]
            dz = 1.0 / np.maximum(a @ coef, 1e-12) - z[v]  # residual in mm
            mad = np.median(np.abs(dz[keep] - np.median(dz[keep])))
            new = np.abs(dz) < max(3.0 * 1.4826 * mad, 0.05)
            if (new == keep).all():
                break
            keep = new
        if coef is None or coef[0] <= 0:
            continue
        zc = 1.0 / coef[0]
        if getattr(intrinsics, "has_distortion", False):  # the ray through the corner, undistorted
            out[k] = intrinsics.rays_at(np.array(col), np.array(row)) * zc
        else:
            out[k] = [(col - cx) / fx * zc, (row - cy) / fy * zc, zc]
        ok[k] = True
    return out, ok
