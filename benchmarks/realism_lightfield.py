"""The realism ablation's light-field reflectance rows (issue 15): the snapshot station's plant
reflectance after the light-field correction (001_..., Fig. 3B) and by a flat white, per
imperfection group, uncorrected and corrected (:mod:`benchmarks.realism_snapshot`'s groups and
captures).

Per row and mode, a reference model is trained as ``plantfuse calibrate reference`` does
(:func:`~plantfuse_station.acquisition.reference_capture.capture_snapshot_references` on the
simulated rig, :func:`calibration.reference_model.train_reference_model`) but **small**:
:data:`REF_POSITIONS` (5 of the rig's 70 positions) and at most :data:`REF_EPOCHS` epochs, so its
figures are worse than the full model's (``python -m benchmarks endtoend``); compare rows, not
the number itself. The two modes differ in the snapshot camera the reference capture and the
plant clouds use:

* ``uncorrected``: the surveyed mounting (the geometry from the station file's nominal poses)
  and the nominal pinhole of the snapshot camera; the plant's RGB-D pixels through the nominal
  pinhole too (the reference capture takes the RGB-D sensor's reported intrinsics, as the
  product does, so its lens is undistorted there in both modes);
* ``corrected``: the calibrated snapshot intrinsics and the registration camera model
  (:func:`benchmarks.realism_snapshot.corrected_model`), the RGB-D pixels through the sensor's
  reported intrinsics.

Both use the surveyed lamp positions (the lamp calibration is not applied) and the same plant
capture. Each view's cloud is built by :func:`calibration.reference_data.snapshot_cloud` (the
geometric mapping, z-buffered) over the RGB-D plant mask the registration uses
(:func:`~processing.registration.preprocessing.rgbd_plant_mask`), corrected by
:func:`processing.correction.correct_cloud` (ANN reference, cast shadows from the depth image).

Scores (``truth_``): per scored point, the RMSE over bands of its reflectance against the true
PROSPECT-D reflectance of the leaf its RGB-D pixel's true ray hits (points whose measured depth
is within 3 mm of that hit's, unflagged by the correction: the end-to-end scorer's choice,
:func:`benchmarks.endtoend_score._pixel_truth`), averaged over points, in reflectance percentage
points; ``flat_white``: (DN - dark) over a white PTFE board's (DN - dark) at the same snapshot
pixel, times the board's reflectance, for the same points (those where the board neither
saturated nor stayed near dark: :func:`flat_white`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

REF_POSITIONS = list(
    range(0, 70, 14)
)  # 5 rig positions: the 70/15/15 split by position needs a few
REF_EPOCHS = 40
LIGHTFIELD_ROWS = ("ideal", "lens_snapshot_rgbd", "lamps", "all")


def reference_model(cfg, spectral_in_depth=None, spectral_intrinsics=None):
    """A small reference model of ``cfg``'s station (see module docstring)."""
    from calibration.reference_model import train_reference_model
    from plantfuse_station.acquisition.reference_capture import capture_snapshot_references
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_reference_rig,
    )
    from plantfuse_station.geometry import geometry_from_config

    geo = geometry_from_config(cfg)
    station = build_station(cfg)
    rig = simulated_reference_rig(station)

    async def go():
        async with station.connected():
            return await capture_snapshot_references(
                station,
                geo,
                rig,
                REF_POSITIONS,
                spectral_in_depth=spectral_in_depth,
                spectral_intrinsics=spectral_intrinsics,
            )

    ds, _ = run_on_station_clock(cfg, go())
    return train_reference_model(
        ds, station_id=cfg.station_id, max_epochs=REF_EPOCHS, lr=1e-2, database_samples=20_000
    )


def white_board_dn(cfg) -> np.ndarray:
    """(H, W, bands) mean DN of a flat white PTFE board on the platform at the plants' mid height,
    lamps on (the end-to-end benchmark's board, ``bench_endtoend._white_board``)."""
    from drivers.sim.devices import SimSnapshotCamera
    from drivers.sim.scene import TEFLON, Scene, SceneObject, plane_mesh
    from drivers.sim.world import SimWorld

    world = SimWorld.from_config(cfg)
    world.set_scene(
        Scene([SceneObject("white_board", *plane_mesh(-400, -400, 700, 700, 100.0), TEFLON)])
    )
    cam = SimSnapshotCamera("snapshot_camera", cfg.devices.snapshot_camera, world)
    for lamp in world.lamps.values():
        lamp.switch(True, 0.0)
    t = float(cfg.devices.snapshot_camera.integration_ms)
    return np.mean([cam._shoot(5.0 + 0.1 * k, t) for k in range(4)], 0)


def flat_white(
    dn: np.ndarray, white: np.ndarray, dark: np.ndarray, reflectance: np.ndarray, max_dn: int
) -> np.ndarray:
    """(N, bands) flat-white reflectance: (DN - dark) / (white - dark) x the board's reflectance;
    NaN where the board saturated or gave less than 5 % of the camera's range above dark."""
    signal = np.asarray(white, float) - dark
    ok = (np.asarray(white) < max_dn) & (signal > 0.05 * max_dn)
    return np.where(
        ok, (np.asarray(dn, float) - dark) / np.where(ok, signal, 1.0) * reflectance, np.nan
    )


def view_geometry(cfg, corrected: bool, view, snapshot_intrinsics=None, model=None):
    """(depth intrinsics, depth pose, snapshot intrinsics, snapshot pose) a mode maps a view with."""
    from drivers.geometry import Pose
    from plantfuse_station.geometry import geometry_from_config

    geo = geometry_from_config(cfg)
    depth_pose = geo.depth_pose()
    if not corrected:
        return (
            cfg.devices.depth.intrinsics.to_intrinsics().undistorted(),
            depth_pose,
            cfg.devices.snapshot_camera.intrinsics.to_intrinsics().undistorted(),
            geo.spectral_pose(),
        )
    spec_in_depth = Pose.from_rotvec(model.rvec, model.tvec_mm).inverse()
    return view.rgbd.intrinsics, depth_pose, snapshot_intrinsics, depth_pose.compose(spec_in_depth)


def score_mode(
    cfg, cap, corrected: bool, white: np.ndarray, snapshot_intrinsics=None, model=None
) -> dict[str, float]:
    """``reflectance_rmse_lightfield_pct`` and ``reflectance_rmse_flat_white_pct`` of one mode."""
    from benchmarks.endtoend_score import _holder, _pixel_truth
    from calibration.reference_data import snapshot_cloud
    from drivers.geometry import Pose
    from drivers.sim.spectra import SPECTRA
    from drivers.sim.spectra import ptfe
    from plantfuse_station.geometry import geometry_from_config
    from processing.correction import AnnReference, CorrectionBounds, correct_cloud
    from processing.registration.preprocessing import MaskParams, rgbd_plant_mask

    spec_in_depth = None if not corrected else Pose.from_rotvec(model.rvec, model.tvec_mm).inverse()
    ref = reference_model(cfg, spec_in_depth, snapshot_intrinsics if corrected else None)
    _, lamps = geometry_from_config(cfg).lamp_positions(cfg)
    scfg = cfg.devices.snapshot_camera
    max_dn = (1 << scfg.bit_depth) - 1
    wl = cap.views[0].spectral.wavelengths_nm
    # the leaves' diffuse albedo as the renderer takes it (the fixed plant's generic leaf, or PROSPECT-D)
    true_spec = {o.leaf_id: SPECTRA[o.material.spectrum](wl) for o in cap.world.scene.leaves()}
    dark = np.asarray(ref.dark_dn, float)
    errs: dict[str, list[np.ndarray]] = {"lightfield": [], "flat_white": []}
    for k, view in enumerate(cap.views):
        d_intr, d_pose, s_intr, s_pose = view_geometry(
            cfg, corrected, view, snapshot_intrinsics, model
        )
        z = view.rgbd.depth_mm
        mask = rgbd_plant_mask(view.rgbd.color, z, MaskParams())
        cloud = snapshot_cloud(
            z,
            d_intr,
            d_pose,
            view.spectral.cube.astype(np.float32),
            s_intr,
            s_pose,
            mask,
            view_id=k,
            wavelengths_nm=wl,
        )
        rc, info = correct_cloud(
            cloud,
            AnnReference(ref),
            lamps,
            float(view.spectral.exposure_ms),
            dark,
            ref.reference_reflectance,
            max_dn,
            CorrectionBounds(),
            ref.y_max,
            shadow_depth=(z, d_intr, d_pose),
        )
        rows, cols = cloud.grid_index.T
        rot, off = _holder(cap.world, view.angle_deg)
        leaf, z_true = _pixel_truth(cap.world, rot, off, rows, cols)
        refl = np.asarray(rc.spectra, float)
        uv = cloud.attributes["spectral_uv"]
        px = np.clip(np.rint(uv[:, 0]).astype(int), 0, white.shape[1] - 1)
        py = np.clip(np.rint(uv[:, 1]).astype(int), 0, white.shape[0] - 1)
        flat = flat_white(cloud.spectra, white[py, px], dark, ptfe(wl), max_dn)
        good = (
            (leaf >= 0)
            & (np.abs(z[rows, cols] - z_true) < 3.0)
            & ~np.any(info["flags"] != 0, 1)
            & np.all(np.isfinite(refl), 1)
            & np.all(np.isfinite(flat), 1)
        )
        truth = np.stack([true_spec.get(int(i), np.full(len(wl), np.nan)) for i in leaf[good]])
        errs["lightfield"].append(point_rmse(refl[good], truth))
        errs["flat_white"].append(point_rmse(flat[good], truth))
    return {f"reflectance_rmse_{name}_pct": 100 * mean_or_nan(e) for name, e in errs.items()}


def point_rmse(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per point, the RMSE over bands of ``estimate`` against ``truth`` (both (N, bands))."""
    return np.sqrt(np.mean((np.asarray(estimate, float) - np.asarray(truth, float)) ** 2, axis=1))


def mean_or_nan(parts: list[np.ndarray]) -> float:
    v = np.concatenate(parts) if parts else np.zeros(0)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def score_row(cfg, cap, snapshot_intrinsics, model) -> dict[str, dict[str, Any]]:
    """Both modes' reflectance scores (see module docstring)."""
    white = white_board_dn(cfg)
    return {
        "uncorrected": score_mode(cfg, cap, False, white),
        "corrected": score_mode(cfg, cap, True, white, snapshot_intrinsics, model),
    }
