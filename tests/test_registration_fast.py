"""The registration's fast path (issue 27 item 3) gives the alignment of the slower path it
replaced: Demons stopping at half resolution when its field only feeds the camera-model fit
(``RegistrationParams.depth_demons_finest_level``), the chamfer nearest-valid depth fill, and
the exact rewrites (OpenCV component filter, SSIM with a cached reference, broadcast homography
grid)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from skimage.morphology import remove_small_objects

from drivers.sim.pairs import simulate_pair
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from processing.registration import RegistrationParams, register_view
from processing.registration.geometry import nearest_valid_fill
from processing.registration.metrics import SsimReference, end_point_error, masked_ssim_fast
from processing.registration.preprocessing import remove_small_components
from processing.registration.register import consolidate_views
from processing.registration.result import apply_h, grid_h

CONFIG = Path(__file__).parent / "configs" / "registration_snapshot.yaml"
ANGLES = (0.0, 120.0, 240.0)


@pytest.fixture(scope="module")
def pairs():
    world = SimWorld.from_config(load_station(CONFIG))
    return [simulate_pair(world, a, seed=i) for i, a in enumerate(ANGLES)]


def _register(pair, params):
    r, s = pair.rgbd, pair.spectral
    return register_view(
        r.color, r.depth_mm, s.cube, s.wavelengths_nm, r.intrinsics, s.intrinsics, params
    )


def test_fast_path_gives_the_full_resolution_alignment(pairs):
    """Joint camera model over 3 simulated views: the mapping of the fast default and of full-
    resolution Demons (the path before) agree within 0.05 px mean over the plant, and the
    fast path's end-point error is no more than 0.02 px worse."""
    maps, epe = {}, {}
    for name, params in {
        "full": RegistrationParams(depth_demons_finest_level=None),
        "fast": RegistrationParams(),
    }.items():
        views = [_register(p, params) for p in pairs]
        if name == "fast":
            assert all(v.registration.info["demons_blocks"] >= 1 for v in views)
        regs, summary = consolidate_views(views, params)
        assert summary["joint"]
        maps[name] = [r.mapping() for r in regs]
        epe[name] = np.mean(
            [
                end_point_error(m, p.true_mapping, p.plant_mask).mean()
                for m, p in zip(maps[name], pairs)
            ]
        )
    for a, b, p in zip(maps["full"], maps["fast"], pairs):
        sel = p.plant_mask & np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
        assert sel.sum() > 100
        assert np.linalg.norm(a[sel] - b[sel], axis=-1).mean() < 0.05
    assert epe["fast"] <= epe["full"] + 0.02, epe


def test_half_resolution_demons_only_where_the_field_is_consolidated(pairs):
    """Without the depth consolidation (the paper's 2-D pipeline) Demons' field is the result,
    and runs to full resolution as before."""
    paper = RegistrationParams(depth_model=False, depth_refine=False)
    a = _register(pairs[0], paper).registration
    b = _register(
        pairs[0],
        RegistrationParams(depth_model=False, depth_refine=False, depth_demons_finest_level=None),
    ).registration
    assert a.displacement is not None and b.displacement is not None
    np.testing.assert_array_equal(a.displacement, b.displacement)


def test_nearest_valid_fill_keeps_valid_depth_and_takes_a_near_valid_pixel():
    rng = np.random.default_rng(3)
    h, w = 90, 130
    valid = rng.random((h, w)) < 0.15
    valid[30:60, 40:90] = True
    valid[70:, :50] = False
    # each valid pixel's "depth" encodes where it is, so the fill says which pixel it took
    code = (np.arange(h * w, dtype=np.float32).reshape(h, w) + 1.0).astype(np.float32)
    depth = np.where(valid, code, np.nan).astype(np.float32)
    out = nearest_valid_fill(depth, valid)
    np.testing.assert_array_equal(out[valid], depth[valid])
    assert np.isfinite(out).all()
    taken = out.astype(np.int64) - 1
    tr, tc = np.divmod(taken, w)
    assert valid[tr, tc].all()
    rr, cc = np.mgrid[:h, :w]
    got = np.hypot(tr - rr, tc - cc)
    exact = ndimage.distance_transform_edt(~valid)
    # the 5x5 chamfer labels: a valid pixel at most ~1 px farther than the nearest (measured
    # here: 0.71 px), and the nearest itself next to the valid region
    assert (got <= exact * 1.03 + 1.0).all(), float(np.max(got - exact))
    assert (got[exact <= 1.0] == exact[exact <= 1.0]).all()
    with pytest.raises(ValueError, match="valid is"):
        nearest_valid_fill(depth, valid[:-1])


def test_exact_rewrites_match_what_they_replace():
    rng = np.random.default_rng(0)
    for _ in range(3):
        m = rng.random((120, 160)) > 0.55
        np.testing.assert_array_equal(
            remove_small_components(m, 30), remove_small_objects(m, max_size=29)
        )
    a = rng.random((60, 70)).astype(np.float32)
    b = rng.random((60, 70)).astype(np.float32)
    mask = rng.random((60, 70)) > 0.3
    assert SsimReference(a).score(b, mask) == masked_ssim_fast(a, b, mask)
    with pytest.raises(ValueError, match="equal shapes"):
        SsimReference(a).score(b[:-1], mask[:-1])
    hm = np.array([[0.9, 0.01, -40.0], [0.02, 0.91, -20.0], [1e-5, 2e-5, 1.0]])
    cols, rows = np.meshgrid(np.arange(150.0), np.arange(80.0))
    ref = apply_h(hm, np.stack([cols, rows], -1)).astype(np.float32)
    np.testing.assert_allclose(grid_h(hm, (80, 150)), ref, rtol=0, atol=1e-4)
