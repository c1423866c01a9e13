"""Correction speed on a 911,120-point image (001_..., "Model comparison": the paper's data set
size; issue 27 item 4, goal <= 0.3 s with the ANN), in seconds rather than ``benchmarks
correction``'s twenty minutes.

The image is synthetic, built from what the shipped snapshot station knows (no capture): the
lamp and spectral camera positions of its geometry file, points spread uniformly over the box of
x, y, z its reference model (``calibrations/snapshot-sim-01.reference.*``) was trained on, unit
normals tilted at random toward the camera, DN uniform between the model's dark level and 4,000
at the station's integration time. Features -> reference rate -> reflectance and flags:

* ``three_step_*``: the path ``benchmarks correction`` times (and
  :func:`processing.correction.correct_cloud` runs): :func:`light_field_features` over the whole
  image, then ``predict``, then :func:`reflectance_from_rates` (as at 6a02073): the baseline, measured in the
  same run;
* ``ann_*``: :func:`processing.correction_image.correct_image`, blocks in the CPU cache on every
  core (``workers``), the same numbers to float32 rounding (``max_reflectance_diff_rel``);
* ``ann_one_worker_*``: the same on one thread (what a loaded machine leaves);
* ``matmul_*``: one float32 (N, 20) x (20, 25) product, the ANN's output layer alone: the memory
  and arithmetic floor that no correction of this image with this net goes under on this machine.

CPU time (process, all threads) beside every wall time; best of ``repeat`` runs each.

What limits it (cProfile of one thread, 56 blocks of 16,384 points, load ~3 on 2 cores, at
5abaf4e): features ~0.27 s (three arccos and four square roots a point in float64), the net
~0.26 s (torch's ``tanh_`` 0.11 s, the two ``addmm`` 0.11 s: the output layer alone is the
``matmul`` row), reflectance and flags ~0.16 s, plant rate ~0.05 s: ~0.56 s of CPU, so <= 0.3 s
needs both cores (measured at 36c4a18 when both were free, load 1.5: 0.342 s wall, 0.64 s CPU;
under load 2.6-4.8 one core is left and the two workers are no faster than one). Not kept: the layers as numpy (OpenBLAS) matmuls with the biases folded in
(1.3x faster single-threaded in isolation, but 2x slower in the pipeline with OpenBLAS's own
threads under load, and 1.4e-5 relative from the reference path, beyond the 1e-5 held).
``smoke``: 20,000 points, one run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from benchmarks.common import Figure, best_of_cpu
from calibration.reference_model import load_reference_model
from plantfuse_station.config import load_station
from plantfuse_station.geometry import geometry_path, load_geometry
from processing.correction import FLAG_NO_REFERENCE, AnnReference, CorrectionBounds
from processing.correction_image import correct_image, default_workers
from processing.lightfield import light_field_features

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "snapshot.sim.yaml"
MODEL = ROOT / "calibrations" / "snapshot-sim-01.reference.json"
PAPER_IMAGE_POINTS = 911_120


def synthetic_image(n_points: int, seed: int = 0) -> dict:
    """Points, normals, DN and the station's lamps, camera centre, model and integration time."""
    cfg = load_station(CONFIG)
    geo = load_geometry(geometry_path(cfg), cfg.station_id)
    _, lamps = geo.lamp_positions(cfg)
    model = load_reference_model(MODEL, cfg.station_id)
    view = np.asarray(geo.spectral_pose().translation, float).reshape(3)
    rng = np.random.default_rng(seed)
    xyz = [model.names.index(c) for c in ("x", "y", "z")]
    pts = rng.uniform(model.x_min[xyz], model.x_max[xyz], (n_points, 3))
    to_cam = view - pts
    to_cam /= np.linalg.norm(to_cam, axis=1)[:, None]
    nrm = to_cam + rng.normal(0, 0.6, (n_points, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    assert model.dark_dn is not None and model.reference_reflectance is not None
    n_b = len(model.wavelengths_nm)
    dark = np.asarray(model.dark_dn, float)
    dn = rng.uniform(dark, 4000.0, (n_points, n_b)).astype(np.uint16)
    return {
        "points": pts,
        "normals": nrm,
        "view": view,
        "lamps": lamps,
        "model": model,
        "dn": dn,
        "dark": dark,
        "integration_ms": float(cfg.devices.snapshot_camera.integration_ms),
    }


def three_step(im: dict) -> tuple[np.ndarray, np.ndarray]:
    """The path as ``benchmarks correction`` times it: whole-image steps one after the other."""
    m = im["model"]
    lf = light_field_features(im["points"], im["normals"], im["view"], im["lamps"])
    r = m.predict(lf.features)
    plant = (np.asarray(im["dn"], np.float32) - np.asarray(im["dark"], np.float32)) / np.float32(
        im["integration_ms"]
    )
    return _reflectance_as_on_main(plant, r, m.reference_reflectance, CorrectionBounds(), m.y_max)


def _reflectance_as_on_main(
    pr: np.ndarray,
    rr: np.ndarray,
    reference_reflectance: np.ndarray,
    bounds: CorrectionBounds,
    reference_max: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`processing.correction.reflectance_from_rates` as it was at 6a02073 (kept here so
    that speeding up the shared block code does not move the baseline)."""
    rho = np.asarray(reference_reflectance, np.float32)
    floor = bounds.min_reference_fraction * np.asarray(reference_max, np.float32)
    no_ref = ~(rr > np.maximum(floor, np.float32(1e-12)))
    with np.errstate(divide="ignore", invalid="ignore"):
        refl = np.divide(pr, rr)
    refl *= rho
    refl[no_ref] = np.nan
    flags = no_ref.view(np.uint8) * np.uint8(FLAG_NO_REFERENCE)
    with np.errstate(invalid="ignore"):
        flags |= (refl < 0).view(np.uint8)
        near = refl < np.float32(bounds.near_zero)
        near &= refl >= 0
        flags |= near.view(np.uint8) << np.uint8(1)
        flags |= (refl > np.float32(bounds.upper)).view(np.uint8) << np.uint8(2)
    return refl, flags


def one_pass(im: dict, workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    m = im["model"]
    c = correct_image(
        im["points"],
        im["normals"],
        im["view"],
        im["lamps"],
        AnnReference(m),
        im["dn"],
        im["dark"],
        im["integration_ms"],
        m.reference_reflectance,
        CorrectionBounds(),
        m.y_max,
        workers=workers,
    )
    return c.reflectance, c.flags


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    n = 20_000 if smoke else PAPER_IMAGE_POINTS
    repeat = 1 if smoke else 3
    im = synthetic_image(n)
    ref, ref_flags = three_step(im)
    fast, fast_flags = one_pass(im)
    both = np.isfinite(ref) & np.isfinite(fast)
    diff = float(np.max(np.abs(fast[both] - ref[both]) / np.maximum(np.abs(ref[both]), 1e-3)))
    figs = [
        Figure("image_points", float(n)),
        Figure("workers", float(default_workers())),
        Figure("max_reflectance_diff_rel", diff),
        Figure("nan_mismatch", float(np.sum(np.isnan(ref) != np.isnan(fast)))),
        Figure("flags_mismatch_pct", 100.0 * float(np.mean(ref_flags != fast_flags)), "%"),
    ]
    del ref, fast, ref_flags, fast_flags
    timings = {
        "three_step": lambda: three_step(im),
        "ann": lambda: one_pass(im),
        "ann_one_worker": lambda: one_pass(im, workers=1),
    }
    h = torch.from_numpy(np.random.default_rng(1).normal(size=(n, 20)).astype(np.float32))
    w = torch.from_numpy(np.random.default_rng(2).normal(size=(20, 25)).astype(np.float32))

    def matmul() -> None:
        with torch.inference_mode():
            torch.mm(h, w)

    timings["matmul"] = matmul
    walls = {}
    for name, fn in timings.items():
        wall, cpu = best_of_cpu(fn, repeat)
        walls[name] = wall
        figs += [
            Figure(f"{name}_seconds_per_image", wall, "s"),
            Figure(f"{name}_cpu_seconds_per_image", cpu, "s"),
        ]
    figs += [
        Figure("ann_speedup_vs_three_step", walls["three_step"] / walls["ann"], "x"),
        Figure("ann_ratio_to_matmul", walls["ann"] / walls["matmul"], "x"),
    ]
    return figs
