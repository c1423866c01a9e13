"""Light-field reflectance correction on the simulated snapshot station (001_..., issue 7).

The reflectance and multiview figures are a **ceiling** (README's table says so): the flat white
is placed at the plant's true mean height and the points are scored on the true leaf masks. The
clouds are mapped into the snapshot image by the station's stored camera model and calibrated
lens where its calibration has them (``run(stored_camera=True)``), else by the geometry file's
surveyed poses and nominal pinhole (README: on the realistic sim the latter is ~11 px off, the
reflectance RMSE reduction 40 % against 88.6 %, ``benchmarks/correction_inputs.py``).
``python -m benchmarks endtoend`` measures the same through the station's own calibration and registration (issue 16).

1. Reference model: the Teflon hemispheres captured at every rig position (the station's own
   capture code, :mod:`plantfuse_station.acquisition.reference_capture`), the MLP trained with a 70/15/15 split
   by rig position -> ``reference_r2`` on held-out positions (paper: 0.962).
2. The plant from ``views`` holder angles; the DN mapped onto the depth points by the surveyed
   geometry; reflectance three ways against the sim's true reflectance (``Raycaster.albedo_at``):
   conventional flat white (DN / DN of a flat Teflon plate at the mean canopy height, pixel by
   pixel, x its reflectance), ANN-corrected, search-corrected -> ``reflectance_rmse_*`` and
   ``reflectance_rmse_reduction_pct`` (paper: 78 %). Evaluated on leaf points the correction did
   not flag (the same points for every method); the all-leaf-point figures are reported too.
   Diagnostic: ``reflectance_rmse_ideal_reference`` divides by the *ideal* reference (the sim
   renders Teflon on the plant's own surface), the floor that the leaf's specular lobe, noise and
   mixed pixels leave; ``reference_prediction_error_on_leaves_median_pct`` compares the ANN's
   reference with that ideal one on the evaluated leaf points.
3. Multiview: per-view clouds merged (holder rotation + ICP), voxels seen by several views, mean
   pairwise spectral distance between views, conventional versus corrected ->
   ``multiview_distance_reduction_pct`` (paper: 60.7 %).
   ``leaf_normal_error_median_deg_{ray,svd}``: the evaluated leaf points' normals against the
   sim's true ones, by the ray fit the correction uses and by the SVD plane fit.
4. Speed for a 911,120-point image (the paper's data set size): ANN and KD-tree search, features
   included (``ann_seconds_per_image``: :func:`processing.correction_image.correct_image`, one
   blockwise pass, since issue 27; ``search_seconds_per_image``: the three whole-image steps;
   paper 2.4 and 12.4 min in MATLAB) and the normal estimators on a 720 x 1280 depth image.

Support: ``reflectance_rmse_supported_*`` repeat the comparison on the evaluated points whose
features lie within the reference samples' reach (nearest training sample, in the model's
min-max normalised feature space, no farther than the 99th percentile of the held-out test
samples' nearest-sample distance); ``leaf_points_outside_support_pct`` says how many are not.

The reference data set is cached in ``benchmarks/results/correction_reference_<key>.npz``
(keyed by the station and geometry files and the sample-extraction code); delete it to recapture.

``smoke``: 8 rig positions (not cached), 5 epochs, 2 views, 20,000-point image, 180 x 320 depth
image for the normal estimators: the code path, in seconds, not the figures.
"""

from __future__ import annotations

import asyncio
import hashlib
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.common import Figure, best_of, best_of_cpu, cpu_seconds
from calibration.reference_data import snapshot_cloud
from calibration.reference_model import ReferenceDataset, train_reference_model
from drivers.sim.render import Hits
from drivers.sim.scene import TEFLON, Scene, SceneObject, plane_mesh
from drivers.sim.timeloop import run as run_virtual
from plantfuse_station.config import load_station
from plantfuse_station.geometry import geometry_path, load_geometry
from drivers.sim.reference_rig import SimReferenceRig
from plantfuse_station.acquisition.reference_capture import (
    depth_average,
    capture_snapshot_references,
)
from plantfuse_station.acquisition.station import build_station
from processing.correction import (
    AnnReference,
    CorrectionBounds,
    SearchReference,
    correct_cloud,
    reflectance_from_rates,
)
from processing.correction_image import correct_image
from processing.lightfield import (
    light_field_features,
    normals_cross,
    normals_ray,
    normals_svd,
    normals_svd_reference,
)
from processing.multiview import merge_views

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "snapshot.sim.yaml"
PAPER_IMAGE_POINTS = 911_120


def reference_cache(cfg, positions: list[int]) -> Path:
    """Keyed by the station, geometry, camera model and lens files, the positions and the sample-extraction code
    (:mod:`calibration.reference_data`: its masks and normals decide the samples)."""
    import calibration.reference_data as extraction

    from plantfuse_station.geometry import intrinsics_path

    # the camera model and lens map the samples too (run(stored_camera=True))
    mapping = [cfg.resolve(cfg.processing.calibration), intrinsics_path(cfg)]
    key = hashlib.sha256(
        CONFIG.read_bytes()
        + repr(positions).encode()
        + geometry_path(cfg).read_bytes()
        + b"".join(p.read_bytes() for p in mapping if p is not None and p.exists())
        + Path(extraction.__file__).read_bytes()
    ).hexdigest()[:16]
    return ROOT / "benchmarks" / "results" / f"correction_reference_{key}.npz"


def _reference_dataset(cfg, geo, positions: list[int], cache_it: bool = True) -> ReferenceDataset:
    cache = reference_cache(cfg, positions)
    if cache_it and cache.exists():
        return ReferenceDataset.load_npz(cache)
    station = build_station(cfg)

    async def go():
        await station.connect()
        try:
            return await capture_snapshot_references(
                station, geo, SimReferenceRig(station.world), positions
            )
        finally:
            await station.close()

    ds, _ = run_virtual(go())
    if cache_it:
        ds.save_npz(cache)
    return ds


def _plant_views(cfg, geo, angles: list[float]):
    """Per view: DN cloud, truth albedo and leaf mask per point, flat-white rate per point."""
    station = build_station(cfg)
    world = station.world
    scfg = cfg.devices.snapshot_camera
    spec_intr = geo.spectral_camera.intrinsics.to_intrinsics()
    spose, dpose = geo.spectral_pose(), geo.depth_pose()
    plant_scene = world.scene
    canopy_z = float(np.mean([leaf["centroid_mm"][2] for leaf in plant_scene.leaf_truth()]))
    ptfe_plant = Scene(
        [
            SceneObject(
                o.name,
                o.vertices,
                o.triangles,
                TEFLON if o.is_plant else o.material,
                o.leaf_id,
                o.is_plant,
                o.vertex_normals,
            )
            for o in plant_scene.objects
        ]
    )
    white = Scene()
    white.add(SceneObject("white", *plane_mesh(-400, -400, 400, 400, canopy_z), TEFLON))

    async def go():
        await station.connect()
        out = []
        try:
            cam = station.snapshot_camera
            for light in station.lights:
                await light.set_on(False)
            dark_frame = await cam.capture(scfg.integration_ms)
            dark = np.median(dark_frame.cube.reshape(-1, dark_frame.cube.shape[2]), 0).astype(float)
            for light in station.lights:
                await light.set_on(True)
            await asyncio.sleep(5.0)
            # the conventional flat white, once, at the mean canopy height (shorter integration:
            # the plate would saturate at the plant's)
            world.set_scene(white)
            wf = await cam.capture(scfg.integration_ms * 0.4)
            white_rate = (wf.cube.astype(float) - dark) / wf.exposure_ms
            world.set_scene(plant_scene)
            for k, a in enumerate(angles):
                await station.rotation.rotate_to(a)
                depth, dintr = await depth_average(station, cfg.capture.depth_frames)
                frame = await cam.capture(scfg.integration_ms)
                t = asyncio.get_running_loop().time()
                truth = world.depth_render(station.depth.pose, dintr, t)
                cloud = snapshot_cloud(
                    depth,
                    dintr,
                    dpose,
                    frame.cube,
                    spec_intr,
                    spose,
                    view_id=k,
                    wavelengths_nm=frame.wavelengths_nm,
                )
                cloud.integration_ms = frame.exposure_ms
                r, c = cloud.grid_index.T
                obj = truth["object"][r, c]
                hits = Hits(
                    obj >= 0,
                    np.zeros(len(obj)),
                    truth["point_platform"][r, c],
                    np.zeros((len(obj), 3)),
                    obj,
                )
                albedo = world.raycaster.albedo_at(hits, frame.wavelengths_nm)
                leaf = truth["leaf_id"][r, c] >= 0
                th, carrier = world.pinhole_trace(station.depth.pose, dintr, t)
                n_true = (
                    (th.normal.reshape(dintr.height, dintr.width, 3)[r, c]) @ carrier.rotation.T
                )
                uv = cloud.attributes["spectral_uv"]
                from calibration.reference_data import sample_bilinear

                wr, _ = sample_bilinear(white_rate, uv[:, 0], uv[:, 1])
                # diagnostic only: the *ideal* reference, Teflon on the plant's own surface (noise-free)
                world.set_scene(ptfe_plant)
                ideal = cam.expected(t, frame.exposure_ms) / frame.exposure_ms
                world.set_scene(plant_scene)
                ideal_rate, _ = sample_bilinear(ideal, uv[:, 0], uv[:, 1])
                out.append(
                    {
                        "cloud": cloud,
                        "albedo": albedo,
                        "leaf": leaf,
                        "white_rate": wr,
                        "ideal_rate": ideal_rate,
                        "angle": a,
                        "shadow_depth": (depth, dintr, dpose),
                        "normal_true": n_true,
                    }
                )
        finally:
            await station.close()
        return out, dark

    return run_virtual(go())


def _rmse_per_point(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=1))  # Eq. 4 inner term


def run(
    quick: bool = False, smoke: bool = False, speed: bool = True, stored_camera: bool = True
) -> list[Figure]:
    """The figures of the module doc; ``speed=False`` leaves out the timings of step 4.

    ``stored_camera``: each depth point's snapshot pixel from the station's stored camera model
    and calibrated lens (as ``plantfuse calibrate reference`` and the pipeline do) where the
    calibration has them; False: the geometry file's surveyed poses and nominal pinhole."""
    cfg = load_station(CONFIG)
    geo = load_geometry(geometry_path(cfg), cfg.station_id)
    if stored_camera:
        geo = _with_stored_camera(cfg, geo)
    n_pos = cfg.simulation.reference_rig_positions
    if smoke:
        positions = [int(p) for p in np.linspace(0, n_pos - 1, 8)]
    else:
        positions = list(range(0, n_pos, 5)) if quick else list(range(n_pos))
    t0, c0 = time.perf_counter(), cpu_seconds()
    ds = _reference_dataset(cfg, geo, positions, cache_it=not smoke)
    t_capture, cpu_capture = time.perf_counter() - t0, cpu_seconds() - c0
    t0, c0 = time.perf_counter(), cpu_seconds()
    model = train_reference_model(
        ds,
        station_id=cfg.station_id,
        max_epochs=5 if smoke else 60 if quick else 150,
        lr=1e-2,
        batch_size=2048,
        patience=20,
        max_train_samples=120_000,
        threads=2,
    )
    t_train, cpu_train = time.perf_counter() - t0, cpu_seconds() - c0
    figs = [
        Figure("reference_r2", model.r2),
        Figure("reference_rmse_norm", float(model.metrics["test"]["rmse_norm_mean"])),
        Figure("reference_samples", float(len(ds))),
        Figure("reference_positions", float(len(positions))),
        Figure("reference_train_epochs", float(model.metrics["epochs"])),
        Figure("reference_train_seconds", t_train, "s"),
        Figure("reference_train_cpu_seconds", cpu_train, "s"),
        Figure("reference_capture_seconds", t_capture, "s"),
        # a cached data set (module doc) makes both near 0: no capture ran
        Figure("reference_capture_cpu_seconds", cpu_capture, "s"),
    ]

    n_views = 2 if smoke else 5 if quick else 15
    angles = [360.0 * k / n_views for k in range(n_views)]
    views, dark = _plant_views(cfg, geo, angles)
    _, lamps = geo.lamp_positions(cfg)
    rho = ds.reference_reflectance
    max_dn = (1 << cfg.devices.snapshot_camera.bit_depth) - 1
    ref_max = model.y_max
    bounds = CorrectionBounds()
    ann = AnnReference(model)
    search = SearchReference(model)
    rows = {
        "conv": [],
        "ann": [],
        "search": [],
        "ideal": [],
        "truth": [],
        "ok": [],
        "leaf": [],
        "features": [],
    }
    corrected, conventional, use = [], [], []
    for v in views:
        c = v["cloud"]
        rc, info = correct_cloud(
            c,
            ann,
            lamps,
            c.integration_ms,
            dark,
            rho,
            max_dn,
            bounds,
            ref_max,
            shadow_depth=v["shadow_depth"],
        )
        rs, info_s = correct_cloud(
            c,
            search,
            lamps,
            c.integration_ms,
            dark,
            rho,
            max_dn,
            bounds,
            ref_max,
            shadow_depth=v["shadow_depth"],
        )
        conv, _ = reflectance_from_rates(info["plant_rate"], v["white_rate"], rho)
        ok = v["leaf"] & ~np.any(info["flags"] != 0, 1) & np.all(np.isfinite(conv), 1)
        ideal, _ = reflectance_from_rates(info["plant_rate"], v["ideal_rate"], rho)
        rows["ideal"].append(ideal)
        rows["conv"].append(conv)
        rows["ann"].append(rc.spectra)
        rows["search"].append(rs.spectra)
        rows["truth"].append(v["albedo"])
        rows["ok"].append(ok)
        rows["features"].append(info["features"])
        rows["leaf"].append(
            v["leaf"] & np.all(np.isfinite(conv), 1) & np.all(np.isfinite(rc.spectra), 1)
        )
        corrected.append(rc)
        conventional.append(type(rc)(**{**rc.__dict__, "spectra": conv}))
        use.append(ok)
    cat = {k: np.concatenate(v) for k, v in rows.items()}
    ok, leaf = cat["ok"], cat["leaf"]
    ok &= np.all(np.isfinite(cat["ideal"]), 1) & np.all(np.isfinite(cat["search"]), 1)
    e = {
        m: _rmse_per_point(cat[m][ok], cat["truth"][ok]).mean()
        for m in ("conv", "ann", "search", "ideal")
    }
    supported = _supported(model, ds, cat["features"][ok])
    e_sup = {
        m: _rmse_per_point(cat[m][ok][supported], cat["truth"][ok][supported]).mean()
        for m in ("conv", "ann")
    }
    ref_err = np.abs(cat["ideal"][ok] / cat["ann"][ok] - 1.0)  # |predicted / ideal reference - 1|
    e_all = {
        m: _rmse_per_point(cat[m][leaf], cat["truth"][leaf]).mean()
        for m in ("conv", "ann", "search")
    }
    figs += [
        Figure("leaf_points_evaluated", float(ok.sum())),
        Figure("leaf_points_flagged_pct", 100.0 * (1 - ok.sum() / max(leaf.sum(), 1)), "%"),
        Figure("reflectance_rmse_uncorrected", float(e["conv"])),
        Figure("reflectance_rmse_ann", float(e["ann"])),
        Figure("reflectance_rmse_search", float(e["search"])),
        Figure("reflectance_rmse_ideal_reference", float(e["ideal"])),
        Figure(
            "reference_prediction_error_on_leaves_median_pct",
            100.0 * float(np.median(ref_err)),
            "%",
        ),
        Figure("reflectance_rmse_reduction_pct", 100.0 * (1 - e["ann"] / e["conv"]), "%"),
        Figure("reflectance_rmse_reduction_search_pct", 100.0 * (1 - e["search"] / e["conv"]), "%"),
        Figure("reflectance_rmse_all_leaf_uncorrected", float(e_all["conv"])),
        Figure("reflectance_rmse_all_leaf_ann", float(e_all["ann"])),
        Figure(
            "reflectance_rmse_all_leaf_reduction_pct",
            100.0 * (1 - e_all["ann"] / e_all["conv"]),
            "%",
        ),
        Figure("leaf_points_outside_support_pct", 100.0 * float(1 - supported.mean()), "%"),
        Figure("reflectance_rmse_supported_ann", float(e_sup["ann"])),
        Figure(
            "reflectance_rmse_supported_reduction_pct",
            100.0 * (1 - e_sup["ann"] / e_sup["conv"]),
            "%",
        ),
    ]

    axis = np.asarray(geo.holder_axis.position_mm, float)
    direction = np.asarray(geo.holder_axis.direction, float)
    mv_c = merge_views(corrected, angles, axis, direction, voxel_mm=3.0, use=use)
    mv_u = merge_views(conventional, angles, axis, direction, voxel_mm=3.0, use=use)
    du, dc = mv_u.spread["mean_distance"], mv_c.spread["mean_distance"]
    figs += [
        Figure("multiview_voxels", float(mv_c.spread["voxels_multi_view"])),
        Figure("multiview_distance_uncorrected", du),
        Figure("multiview_distance_corrected", dc),
        Figure("multiview_distance_reduction_pct", 100.0 * (1 - dc / du), "%"),
        Figure("multiview_icp_rmse_mm", float(np.nanmean(mv_c.icp_rmse_mm)), "mm"),
    ]

    # normals of the evaluated leaf points against the sim's true normals: ray fit (used) and SVD
    errs = {"ray": [], "svd": []}
    for v, ok_v in zip(views, use):
        c = v["cloud"]
        truth = v["normal_true"][ok_v]
        for name, cc in (("ray", c), ("svd", replace(c, depth_origin_mm=None))):
            n = cloud_normals_for_speed(cc)[ok_v]
            errs[name].append(
                np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", n, truth)), 0, 1)))
            )
    figs += [
        Figure(f"leaf_normal_error_median_deg_{k}", float(np.median(np.concatenate(e))), "deg")
        for k, e in errs.items()
    ]
    if not speed:
        return figs

    # speed on a 911,120-point image: features + prediction + reflectance and flags
    rng = np.random.default_rng(0)
    c0 = views[0]["cloud"]
    n0 = cloud_normals_for_speed(c0)
    image_points = 20_000 if smoke else PAPER_IMAGE_POINTS
    idx = rng.integers(0, len(c0), image_points)
    pts = c0.points_mm[idx] + rng.normal(0, 0.5, (image_points, 3))
    nrm = n0[idx]
    dn = c0.spectra[idx]

    def correct_with(pred) -> None:
        # as processing.correction.correct_cloud: float32 rates
        lf = light_field_features(pts, nrm, c0.view_origin_mm, lamps)
        r = pred.predict(lf.features)
        plant = (np.asarray(dn, np.float32) - np.asarray(dark, np.float32)) / np.float32(
            c0.integration_ms
        )
        reflectance_from_rates(plant, r, rho, bounds, ref_max)

    def correct_ann_one_pass() -> None:
        # processing.correction_image.correct_image: the same numbers, in one blockwise pass on
        # every core (benchmarks correction_speed times both forms against each other)
        correct_image(
            pts,
            nrm,
            c0.view_origin_mm,
            lamps,
            ann,
            dn,
            dark,
            c0.integration_ms,
            rho,
            bounds,
            ref_max,
        )

    ann_s, ann_cpu = best_of_cpu(correct_ann_one_pass, 1 if smoke else 2)
    search_s, search_cpu = best_of_cpu(lambda: correct_with(search), 1)
    figs += [
        Figure("ann_seconds_per_image", ann_s, "s"),
        Figure("ann_cpu_seconds_per_image", ann_cpu, "s"),
        Figure("search_seconds_per_image", search_s, "s"),
        Figure("search_cpu_seconds_per_image", search_cpu, "s"),
        Figure("image_points", float(image_points)),
    ]
    h, w = (180, 320) if smoke else (720, 1280)  # the figures' names keep the full size's
    cols, rows_ = np.meshgrid(np.arange(float(w)), np.arange(float(h)))
    grid = np.dstack([rows_, cols, np.zeros((h, w))])
    grid[..., 2] = 800 + 20 * np.sin(grid[..., 0] / 40) + rng.normal(0, 0.5, (h, w))
    figs += [
        Figure(
            "normals_ray7_seconds_720x1280",
            best_of(lambda: normals_ray(grid, np.array([h / 2, w / 2, 0]), 7), 1),
            "s",
        ),
        Figure("normals_svd3_seconds_720x1280", best_of(lambda: normals_svd(grid, 3), 1), "s"),
        Figure("normals_svd7_seconds_720x1280", best_of(lambda: normals_svd(grid, 7), 1), "s"),
        Figure("normals_cross_seconds_720x1280", best_of(lambda: normals_cross(grid), 1), "s"),
        Figure(
            "normals_literal_svd3_seconds_720x1280",
            best_of(lambda: normals_svd_reference(grid[: h // 4]), 1) * 4,
            "s",
        ),
    ]
    return figs


def _with_stored_camera(cfg, geo):
    """``geo`` with the snapshot camera placed by the calibration's camera model (in the RGB-D
    frame, composed with the geometry file's depth pose) and its calibrated lens, where present."""
    from benchmarks.correction_inputs import SwappedGeometry
    from plantfuse_station.commands.calibrate_reference import _snapshot_camera_from_data

    spectral_in_depth, lens = _snapshot_camera_from_data(cfg)
    if spectral_in_depth is None:
        return geo
    return SwappedGeometry(
        geo, spectral_pose=geo.depth_pose().compose(spectral_in_depth), spectral_intr=lens
    )


def _supported(model, ds: ReferenceDataset, features: np.ndarray) -> np.ndarray:
    """True for feature rows within the reach of the model's reference samples (module doc)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(model.database_features, float))
    test = np.isin(np.asarray(ds.groups), model.metrics.get("test_positions", []))
    tf = np.asarray(ds.features, float)[test]
    tf = tf[np.all(np.isfinite(tf), 1)]
    reach = np.quantile(tree.query(model.normalise(tf), k=1, workers=-1)[0], 0.99)
    return tree.query(model.normalise(features), k=1, workers=-1)[0] <= reach


def cloud_normals_for_speed(cloud) -> np.ndarray:
    from processing.correction import cloud_normals

    return cloud_normals(cloud)
