"""Fusion on the depth image's window around the scan (processing.fusion.scan_footprint) gives
the cloud the whole image gives: same pixels, points, spectra and visibility decisions."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_sim import cached_capture
from processing.fusion import FusionOptions, fuse_pushbroom, scan_footprint


def _fuse(cap, lines: slice, **opts):
    i = cap.inputs
    cal = i.calibration.pushbroom("test")
    return fuse_pushbroom(
        i.depth.depth_mm,
        i.depth.intrinsics,
        cal,
        i.depth_stage_position_mm,
        i.cube[lines],
        i.line_positions_mm[lines],
        i.wavelengths_nm,
        FusionOptions(**opts),
    )


@pytest.mark.parametrize("positions", ["recorded", "constant_speed"])
def test_window_gives_the_whole_image_cloud(positions):
    cap = cached_capture("fusion_small.yaml")
    n = cap.inputs.cube.shape[0]
    part = slice(n // 3, n // 3 + max(8, n // 4))  # a short scan: the depth image sees far more
    cut = _fuse(cap, part, positions=positions)
    whole = _fuse(cap, part, positions=positions, footprint_crop=False)
    assert "footprint" in cut.meta and "footprint" not in whole.meta
    r0, r1, c0, c1 = cut.meta["footprint"]
    h, w = cap.inputs.depth.depth_mm.shape
    assert (r1 - r0) * (c1 - c0) < 0.8 * h * w
    assert len(whole) > 50
    np.testing.assert_array_equal(cut.grid_index, whole.grid_index)
    np.testing.assert_allclose(cut.points_mm, whole.points_mm, atol=1e-9)
    np.testing.assert_allclose(cut.spectra, whole.spectra, rtol=1e-6)
    np.testing.assert_allclose(cut.view_origin_mm, whole.view_origin_mm, atol=1e-9)
    assert cut.grid_shape == whole.grid_shape and cut.depth_intrinsics == whole.depth_intrinsics
    a, b = cut.meta["counts"], whole.meta["counts"]
    assert sum(a.values()) == sum(b.values())
    for k in (
        "fused",
        "invalid_depth",
        "behind_camera",
        "occluded_zbuffer",
        "occluded_raycast",
        "flying_pixels",
    ):
        assert a.get(k, 0) == b.get(k, 0), k
    # outside the window the classification comes from the interpolated rays
    assert abs(a["outside_scan"] - b["outside_scan"]) <= 0.002 * h * w


def test_no_window_when_nothing_is_valid_or_the_rays_are_too_coarse(monkeypatch):
    cap = cached_capture("fusion_small.yaml")
    i = cap.inputs
    cal = i.calibration.pushbroom("test")
    depth = i.depth.depth_mm
    pos = i.line_positions_mm

    def u_of(p):
        return cal.u_from_positions(p, pos)

    lines, pixels = i.cube.shape[:2]
    nothing = np.zeros(depth.shape, bool)
    assert (
        scan_footprint(
            depth, nothing, i.depth.intrinsics, cal, i.depth_stage_position_mm, u_of, lines, pixels
        )
        is None
    )
    valid = np.isfinite(depth) & (depth > 0)
    short = slice(lines // 3, lines // 3 + 20)
    lens = i.depth.intrinsics.with_distortion((-0.2, 0.05, 0.001, 0.0, 0.0))
    args = (
        depth,
        valid,
        lens,
        cal,
        i.depth_stage_position_mm,
        lambda p: cal.u_from_positions(p, pos[short]),
        20,
        pixels,
    )
    assert scan_footprint(*args) is not None
    # rays interpolated over 150 px miss the lens's undistortion by more than the slack: no window
    import processing.fusion as fusion

    monkeypatch.setattr(fusion, "FOOTPRINT_STEP", 150)
    assert scan_footprint(*args) is None
