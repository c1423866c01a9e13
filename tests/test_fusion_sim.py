"""Fusion and traits against the simulation's truth (issue 5, "Done means").

The capture is rendered by the simulated world (ToF-like noise on the depth, averaged over the
configured 20 frames as the station does; shot and read noise on the cube), with the exact
calibration composed from the sim truth (tests/sim_truth.py), so every error measured here is
the fusion's own.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion_sim import (
    cached_capture,
    expected_spectra,
    leaf_visible_fraction,
    true_station_points,
    true_uv,
    truly_visible,
)
from processing.fusion import FusionOptions, fuse_pushbroom
from processing.segmentation import label_leaves, plant_mask
from processing.traits import leaf_traits


def fuse(cap, **opts):
    i = cap.inputs
    cal = i.calibration.pushbroom("test")
    return fuse_pushbroom(
        i.depth.depth_mm,
        i.depth.intrinsics,
        cal,
        i.depth_stage_position_mm,
        i.cube,
        i.line_positions_mm,
        i.wavelengths_nm,
        FusionOptions(**opts),
    )


def spectral_error(cap, cloud, leaf_only: bool = True) -> np.ndarray:
    """Relative RMS error (over bands) of each fused spectrum against the noise-free truth,
    on points the camera really saw (and on leaves, where the signal is plant)."""
    truth, ok = expected_spectra(cap, cloud.grid_index)
    ok &= truly_visible(cap, cloud.grid_index)
    if leaf_only:
        r, c = cloud.grid_index.T
        ok &= cap.clean_depth["leaf_id"][r, c] >= 0
    rel = np.sqrt(
        np.mean(((cloud.spectra[ok] - truth[ok]) / np.maximum(truth[ok], 1.0)) ** 2, axis=1)
    )
    return rel


def u_error(cap, cloud) -> np.ndarray:
    u_true, _, _ = true_uv(cap, cloud.grid_index)
    err = np.abs(cloud.attributes["u"] - u_true)
    return err[np.isfinite(err)]  # a few true points fall just outside the scan


def match_traits(cap, traits, visible_only: bool = True):
    """Each true leaf with the measured leaf nearest its centroid (station frame); by default
    only leaves the depth sensor sees whole (a hidden part has no depth to measure)."""
    shift = np.array([0.0, cap.inputs.depth_stage_position_mm, 0.0])
    visible = leaf_visible_fraction(cap)
    pairs = []
    for truth in cap.leaf_truth:
        if visible_only and visible[truth["leaf_id"]] < 0.995:
            continue
        c = np.asarray(truth["centroid_mm"]) - shift
        best = min(traits, key=lambda t: np.linalg.norm(np.asarray(t.centroid_mm) - c))
        pairs.append((truth, best))
    return pairs


def measure(cap, cloud):
    plant = plant_mask(cloud, 0.5)
    labels = label_leaves(cloud, plant)
    return labels, leaf_traits(cloud, labels)


@pytest.fixture(scope="module")
def small():
    return cached_capture("fusion_small.yaml")


@pytest.fixture(scope="module")
def ripple():
    return cached_capture("fusion_ripple.yaml")


def test_points_are_on_the_true_surface(small) -> None:
    cloud = fuse(small)
    assert cloud.frame == "station"
    assert len(cloud) > 3000
    err = np.linalg.norm(cloud.points_mm - true_station_points(small, cloud.grid_index), axis=1)
    assert err.mean() <= 1.0, f"mean point error {err.mean():.3f} mm"
    assert np.percentile(err, 99) < 3.0


def test_spectra_match_the_true_signal(small) -> None:
    cloud = fuse(small)
    assert np.median(u_error(small, cloud)) < 0.3
    rel = spectral_error(small, cloud)
    assert len(rel) > 1000
    # shot + read noise of the sim camera is ~1-3 % on leaves; mixing at edges is the rest
    assert np.median(rel) < 0.03, f"median relative spectral error {np.median(rel):.4f}"
    assert np.percentile(rel, 90) < 0.08


def test_occluded_points_are_dropped(small) -> None:
    """Points the camera could not see (hidden by a leaf or the pot) take the occluder's
    spectrum unless visibility is tested; the ray test removes nearly all of them."""
    none = fuse(small, occlusion="none")
    ray = fuse(small, occlusion="raycast")
    hidden_none = (~truly_visible(small, none.grid_index)).sum()
    hidden_ray = (~truly_visible(small, ray.grid_index)).sum()
    assert hidden_none > 200
    assert hidden_ray < 0.15 * hidden_none, (hidden_none, hidden_ray)
    # and it does not throw away what the camera did see
    assert len(ray) > 0.97 * (len(none) - hidden_none)
    assert ray.meta["counts"]["occluded_zbuffer"] + ray.meta["counts"]["occluded_raycast"] > 200


def test_leaf_traits_match_truth(small) -> None:
    cloud = fuse(small)
    labels, traits = measure(small, cloud)
    assert len(traits) == len(small.leaf_truth)
    r, c = cloud.grid_index.T
    true_leaf = small.clean_depth["leaf_id"][r, c]
    pairs = match_traits(small, traits)
    assert len(pairs) >= 2  # this plant has two leaves the depth sensor sees whole
    for truth, got in pairs:
        # each measured leaf is (almost) exactly one true leaf
        ids, counts = np.unique(true_leaf[labels == got.leaf_id], return_counts=True)
        assert ids[np.argmax(counts)] == truth["leaf_id"] and counts.max() > 0.97 * counts.sum()
        area_err = abs(got.area_cm2 - truth["area_cm2"]) / truth["area_cm2"]
        assert area_err < 0.03, (
            f"leaf {truth['leaf_id']}: {got.area_cm2:.2f} vs {truth['area_cm2']:.2f} cm2"
        )
        assert abs(got.inclination_deg - truth["inclination_deg"]) < 1.5
        # the raw mesh through pixel centres is short by the half-pixel rim (see processing.traits)
        assert got.area_mesh_cm2 < got.area_cm2


def test_accelerating_stage_recorded_positions_stay_within_bounds(ripple) -> None:
    pos = ripple.inputs.line_positions_mm
    nominal = pos[0] + np.arange(len(pos)) * ripple.inputs.station.capture.scan_speed_mm_s / 40.0
    assert np.abs(pos - nominal).max() > 5.0  # the stage really does not move at constant speed
    cloud = fuse(ripple)
    assert np.median(u_error(ripple, cloud)) < 0.3
    err = np.linalg.norm(cloud.points_mm - true_station_points(ripple, cloud.grid_index), axis=1)
    assert err.mean() <= 1.0
    rel = spectral_error(ripple, cloud)
    assert np.median(rel) < 0.03 and np.percentile(rel, 90) < 0.08
    _, traits = measure(ripple, cloud)
    assert len(traits) == len(ripple.leaf_truth)
    for truth, got in match_traits(ripple, traits):
        assert abs(got.area_cm2 - truth["area_cm2"]) / truth["area_cm2"] < 0.03
        assert abs(got.inclination_deg - truth["inclination_deg"]) < 1.5


def test_accelerating_stage_constant_speed_assumption_fails(ripple) -> None:
    recorded = fuse(ripple)
    constant = fuse(ripple, positions="constant_speed")
    assert np.median(u_error(ripple, constant)) > 3.0  # lines off
    rel_c, rel_r = spectral_error(ripple, constant), spectral_error(ripple, recorded)
    assert np.percentile(rel_c, 90) > 3 * np.percentile(rel_r, 90)
    # leaf edges take the background's spectra and vice versa: the plant mask and the leaves are wrong
    r, c = constant.grid_index.T
    wrong_c = (plant_mask(constant, 0.5) != ripple.clean_depth["plant_mask"][r, c]).sum()
    r, c = recorded.grid_index.T
    wrong_r = (plant_mask(recorded, 0.5) != ripple.clean_depth["plant_mask"][r, c]).sum()
    assert wrong_c > 2 * wrong_r, (wrong_c, wrong_r)
    # the leaves themselves are decided by the depth (their rims off the NDVI mask rejoin them,
    # processing.segmentation.label_leaves ``rim_px``), so the leaf areas survive the
    # misregistered spectra that the plant mask does not
    _, traits = measure(ripple, constant)
    assert len(traits) == len(ripple.leaf_truth)
    for t, got in match_traits(ripple, traits):
        assert abs(got.area_cm2 - t["area_cm2"]) / t["area_cm2"] < 0.03


def test_noisy_position_readings_are_tolerated() -> None:
    cap = cached_capture("fusion_ripple.yaml", 0.05)  # 0.05 mm noise on 1 mm steps: some lines swap
    cloud = fuse(cap)
    assert np.median(u_error(cap, cloud)) < 0.3


def test_leaf_area_from_a_single_noisy_depth_frame() -> None:
    """One ToF frame (1.4 mm noise on 2 mm pixels) instead of the station's 20-frame average:
    the raw triangulated lattice is wrinkled by the noise (tens of % too much area); the area
    from the fitted leaf surface's normals (processing.traits.fitted_pixel_areas) is not, with
    or without the in-leaf denoising of the depth (processing.traits.smooth_leaf_depth)."""
    from fusion_sim import build_capture
    from processing.depthgrid import organise
    from processing.segmentation import depth_frame_points
    from processing.traits import pixel_surface_areas

    cap = build_capture("fusion_small.yaml", depth_frames=1)
    cloud = fuse(cap)
    labels, traits = measure(cap, cloud)
    raw = leaf_traits(cloud, labels, smooth_sigma_px=0.0)
    for truth, got in match_traits(cap, traits):
        assert abs(got.area_cm2 - truth["area_cm2"]) / truth["area_cm2"] < 0.03
        assert abs(got.inclination_deg - truth["inclination_deg"]) < 1.5
    grid = organise(depth_frame_points(cloud), cloud.grid_index, cloud.grid_shape)
    for truth, got in match_traits(cap, raw):
        assert abs(got.area_measured_cm2 - truth["area_cm2"]) / truth["area_cm2"] < 0.03
        sel = labels == got.leaf_id
        mask = np.zeros(cloud.grid_shape, bool)
        mask[cloud.grid_index[sel, 0], cloud.grid_index[sel, 1]] = True
        per, _, _ = pixel_surface_areas(
            np.where(mask[..., None], grid, np.nan), mask, cloud.depth_intrinsics.fx
        )
        assert per.sum() / 100.0 > 1.1 * truth["area_cm2"]  # the lattice's own triangles: wrinkled
