"""Light-field reflectance correction on the simulated pushbroom station (issue 7 applied to 000_...).

A full-size simulated capture (the quick start's station) is recorded, replayed and fused with
the shipped calibration; the fused cloud is corrected with the shipped reference model
(``calibrations/pushbroom-sim-01.reference.json``, made by ``plantfuse calibrate reference``).
Reflectance of the plant's unflagged points is compared with the sim's true leaf reflectance
(:func:`drivers.sim.spectra.leaf_reflectance`, the spectrum every plant surface is rendered with)
two ways: conventional flat white (DN over the DN of a flat Teflon board at the plant's mean
height seen by the same pixel, x its reflectance) and corrected. Figures: RMSE (000_... has no
such figure; 001_... reports 78 % reduction on its station) and the correction's flag rate.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure, cpu_seconds
from drivers.sim.devices import SimLineCamera
from drivers.sim.scene import TEFLON, Scene, SceneObject, plane_mesh
from drivers.sim.spectra import leaf_reflectance, ptfe
from drivers.sim.world import SimWorld
from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import run_pipeline
from plantfuse_station.recordings.replay import load_capture
from processing.segmentation import plant_mask

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pushbroom.sim.yaml"


def flat_white_line(cfg, height_mm: float) -> np.ndarray:
    """Expected DN above dark (pixels, bands) of a flat Teflon board at ``height_mm`` under the
    station's lamps (the conventional white reference; the board is uniform, so one line serves)."""
    world = SimWorld.from_config(cfg)
    board = Scene(
        [SceneObject("white_board", *plane_mesh(-400, -400, 700, 700, height_mm), TEFLON)]
    )
    world.set_scene(board)
    for lamp in world.lamps.values():
        lamp.on = True
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    dn, _ = cam.render_line(0.0)
    return np.asarray(dn, float)


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: the middle third of the scan only (the plant's centre)."""
    cfg = load_station(CONFIG)
    if smoke:
        c = cfg.capture
        third = (c.scan_end_mm - c.scan_start_mm) / 3
        cfg = cfg.model_copy(
            update={
                "capture": c.model_copy(
                    update={
                        "scan_start_mm": c.scan_start_mm + third,
                        "scan_end_mm": c.scan_end_mm - third,
                    }
                )
            }
        )
    with tempfile.TemporaryDirectory() as tmp:
        result = capture_once(cfg, "bench-correction", Path(tmp), process=False)
        inputs = load_capture(result.mcap_path)
        t0, c0 = time.perf_counter(), cpu_seconds()
        products_c = run_pipeline(inputs, Path(tmp) / "products", ["fusion", "correction"])
        t_pipeline, cpu_pipeline = time.perf_counter() - t0, cpu_seconds() - c0
        if products_c.errors:
            raise RuntimeError(f"pipeline failed: {products_c.errors}")
        assert products_c.data.clouds_dn and products_c.data.clouds
        dn_cloud = products_c.data.clouds_dn[0]
        refl_cloud = products_c.data.clouds[0]
    wl = np.asarray(dn_cloud.wavelengths_nm, float)
    plant = plant_mask(dn_cloud, 0.5, offset=float(cfg.devices.line_camera.dark_dn))
    flags = np.asarray(refl_cloud.reflectance_flags)
    flags_any = flags != 0 if flags.ndim == 1 else np.any(flags != 0, axis=1)
    good = plant & ~flags_any & np.all(np.isfinite(refl_cloud.spectra), axis=1)
    truth = leaf_reflectance(wl)
    dark = float(cfg.devices.line_camera.dark_dn)  # benchmark only: the sim's dark offset
    z_mean = float(np.mean(dn_cloud.points_mm[plant, 2]))
    white = flat_white_line(cfg, z_mean)
    v = np.clip(np.rint(dn_cloud.attributes["v"]).astype(int), 0, white.shape[0] - 1)
    flat = (np.asarray(dn_cloud.spectra, float) - dark) / np.maximum(white[v], 1e-6) * ptfe(wl)
    corrected = np.asarray(refl_cloud.spectra, float)

    def rmse(x: np.ndarray) -> float:  # 001_... Eq. 4: per-point spectral RMSE, averaged
        return float(np.mean(np.sqrt(np.mean((x[good] - truth) ** 2, axis=1))))

    r_flat, r_corr = rmse(flat), rmse(corrected)
    return [
        Figure("pushbroom_plant_points", float(plant.sum()), "points"),
        Figure("pushbroom_evaluated_points", float(good.sum()), "points"),
        Figure(
            "pushbroom_flagged_plant_fraction",
            float((plant & flags_any).sum() / max(1, plant.sum())),
        ),
        Figure("pushbroom_reflectance_rmse_flat_white", r_flat),
        Figure("pushbroom_reflectance_rmse_corrected", r_corr),
        Figure("pushbroom_reflectance_rmse_reduction_pct", 100.0 * (1.0 - r_corr / r_flat), "%"),
        Figure("pushbroom_fusion_and_correction_seconds", t_pipeline, "s"),
        Figure("pushbroom_fusion_and_correction_cpu_seconds", cpu_pipeline, "s"),
    ]
