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
``stage_*``: the station's correction stage call on a full-size snapshot view (the RGB-D
lattice, 911,120 valid points, cast shadows from its depth image), one-pass against three-step
core in the same run (:func:`stage_figures`).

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


def lattice_image(shape: tuple[int, int] = (720, 1280), n_points: int | None = None, seed: int = 0):
    """A full-size snapshot view as the registration stage hands it to the correction stage: an
    organised cloud on the RGB-D lattice (``shape``; the shipped station's depth intrinsics
    scaled to it) of ``n_points`` valid pixels (default: all), a wavy surface ~1.1 m from the
    depth camera with raised discs on it (leaves over a background: edges and cast shadows),
    25-band DN, the station's geometry-file poses. Returns ``(cloud, kwargs)``: the
    :func:`processing.correction.correct_cloud` arguments the stage passes, shadow test
    included."""
    from drivers.geometry import PinholeIntrinsics
    from processing.cloud import SpectralCloud

    cfg = load_station(CONFIG)
    geo = load_geometry(geometry_path(cfg), cfg.station_id)
    _, lamps = geo.lamp_positions(cfg)
    model = load_reference_model(MODEL, cfg.station_id)
    h, w = shape
    full = cfg.devices.depth.intrinsics.to_intrinsics()
    sx, sy = w / full.width, h / full.height
    intr = PinholeIntrinsics(
        w, h, full.fx * sx, full.fy * sy, (full.cx + 0.5) * sx - 0.5, (full.cy + 0.5) * sy - 0.5
    )
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    depth = 1080.0 + 60.0 * np.sin(6 * np.pi * c) * np.cos(4 * np.pi * r)
    for cy, cx, rad in rng.uniform([0.2, 0.2, 0.04], [0.8, 0.8, 0.1], (6, 3)):
        depth[(r - cy) ** 2 + ((c - cx) * w / h) ** 2 < rad**2] -= 150.0
    depth += rng.normal(0.0, 1.0, depth.shape)
    n_valid = h * w if n_points is None else n_points
    if not 0 < n_valid <= h * w:
        raise ValueError(f"n_points must be in 1..{h * w}, got {n_points}")
    drop = rng.choice(h * w, h * w - n_valid, replace=False)
    depth.reshape(-1)[drop] = np.nan
    pose = geo.depth_pose()
    rows, cols = np.nonzero(np.isfinite(depth))
    pts = pose.apply(intr.unproject(depth)[rows, cols])
    dark = np.asarray(model.dark_dn, float)
    n_b = len(model.wavelengths_nm)
    spectra = rng.uniform(dark, 4000.0, (len(rows), n_b)).astype(np.float32)
    cloud = SpectralCloud(
        pts,
        spectra,
        np.asarray(model.wavelengths_nm, float),
        np.column_stack([rows, cols]),
        (h, w),
        np.asarray(geo.spectral_pose().translation, float).reshape(3),
        frame="station",
        depth_pose_station=pose,
        depth_intrinsics=intr,
    )
    assert model.reference_reflectance is not None
    kwargs = {
        "predictor": AnnReference(model),
        "lamps_mm": lamps,
        "integration_ms": float(cfg.devices.snapshot_camera.integration_ms),
        "dark_dn": dark,
        "reference_reflectance": model.reference_reflectance,
        "max_dn": 4095,
        "bounds": CorrectionBounds(),
        "reference_max": model.y_max,
        "shadow_depth": (depth.astype(np.float32), intr, pose),
    }
    return cloud, kwargs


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
    return core_figures(n, repeat) + stage_figures(n, 2 if repeat > 1 else 1)


def core_figures(n: int, repeat: int) -> list[Figure]:
    """The correction core alone on :func:`synthetic_image` (see the module's docstring)."""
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


def stage_figures(n: int, repeat: int) -> list[Figure]:
    """The correction stage's own call (:func:`processing.correction.correct_cloud`, as
    ``plantfuse_station/stages/correction.py`` makes it, ``keep=("plant_rate",)``) on a
    full-size snapshot view of ``n`` points (:func:`lattice_image`; smoke: a 120 x 200 lattice):
    normals by the ray fit, features -> rate -> reflectance, edges, normal-fit and cast-shadow
    flags; the one-pass core against the three-step core (``one_pass=False``, the stage at
    85c790a) in the same run."""
    from processing.correction import correct_cloud

    shape = (120, 200) if n < 100_000 else (720, 1280)
    cloud, kw = lattice_image(shape, min(n, shape[0] * shape[1]))
    slow, _ = correct_cloud(cloud, **kw, keep=("plant_rate",), one_pass=False)
    fast, _ = correct_cloud(cloud, **kw, keep=("plant_rate",))
    same = np.array_equal(slow.reflectance_flags, fast.reflectance_flags)
    del slow, fast
    walls, cpus = {}, {}
    for name, one in (("three_step", False), ("one_pass", True)):
        walls[name], cpus[name] = best_of_cpu(
            lambda one=one: correct_cloud(cloud, **kw, keep=("plant_rate",), one_pass=one), repeat
        )
    return [
        Figure("stage_image_points", float(len(cloud))),
        Figure("stage_flags_equal", float(same)),
        Figure("stage_three_step_seconds_per_image", walls["three_step"], "s"),
        Figure("stage_three_step_cpu_seconds_per_image", cpus["three_step"], "s"),
        Figure("stage_one_pass_seconds_per_image", walls["one_pass"], "s"),
        Figure("stage_one_pass_cpu_seconds_per_image", cpus["one_pass"], "s"),
        Figure("stage_one_pass_speedup", walls["three_step"] / walls["one_pass"], "x"),
        Figure("stage_one_pass_cpu_ratio", cpus["one_pass"] / cpus["three_step"], "x"),
    ]
