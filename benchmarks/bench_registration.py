"""Snapshot-to-RGB-D registration on simulated pairs (001_..., "Multimodal image registration",
Fig. 4 and Table 1), versus the classic baselines, in one table.

Pairs come from the full-size simulated snapshot station (configs/snapshot.sim.yaml: colour
1280 x 720, snapshot 409 x 216, 25 bands), the holder turned to evenly spaced angles; the
simulation's camera truth gives the true fixed -> moving mapping (never used by the methods).

Methods: ``sift-demons-depth-joint`` (the stage's default: the paper's pipeline, the depth-aware
camera model, one model for all views of the capture), ``sift-demons-depth`` (the same, each
pair on its own), ``sift-demons`` (the paper's pipeline as published: 2-D models + Demons),
``feature-only`` (SIFT + RANSAC affine) and ``intensity`` (Mattes MI affine);
``sift-demons-depth-calibrated``: each view alone through the station's stored camera model
(:mod:`processing.registration.camera_model`), fitted as ``plantfuse calibrate registration``
does from a capture of *another* simulated plant: what a capture of one view gets. ``truth``
scores the true mapping itself: the SSIM a perfect registration gets.

Figures: ``ssim_mean`` (SSIM inside the fixed plant mask, both images restricted to it, same
scorer for every method; ``*_own_masks``: the moving image keeps its own NDVI mask, see
:func:`processing.registration.register.registered_ssim`),
``end_point_error_px_single_view_calibrated`` (the stored-model row),
``end_point_error_px`` (mean over plant pixels visible to both cameras, snapshot pixels),
``seconds_per_pair`` (median wall time of one registration incl. preprocessing; paper 1.93 s),
``cpu_seconds_per_pair`` (its process CPU time, all threads: what a loaded machine does not
stretch; the joint row adds the consolidation's CPU time over the views),
``speedup_vs_intensity_baseline`` (intensity seconds / proposed seconds, same run),
``ssim_truth_mean_same_viewpoint`` (the truth's SSIM with both cameras at one viewpoint, 3 views:
the wavelengths' share of the SSIM ceiling; see :func:`truth_ssim_same_viewpoint`), per-method
variants, and the machine's load average (the machine is shared: timings scale with it).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from drivers.sim.pairs import simulate_pair
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from processing.registration import RegistrationParams, baselines, register_view
from processing.registration.metrics import end_point_error
from processing.registration.preprocessing import prepare_pair
from processing.registration.camera_model import CameraModel
from processing.registration.register import apply_camera_model, consolidate_views, registered_ssim
from processing.registration.result import Registration, WorkGrid

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "snapshot.sim.yaml"
JOINT = "sift-demons-depth-joint"
CALIBRATED = "sift-demons-depth-calibrated"

METHODS = {
    "sift-demons-depth": {},
    "sift-demons": {"params": RegistrationParams(depth_model=False, depth_refine=False)},
    "feature-only": {"method": baselines.feature_only},
    "intensity": {"method": baselines.intensity},
}


def truth_registration(pair) -> Registration:
    h, w = pair.rgbd.depth_mm.shape
    return Registration(
        "truth",
        np.eye(3),
        WorkGrid((1.0, 1.0), (0, 0), (h, w)),
        (h, w),
        pair.spectral.cube.shape[:2],
        coarse_map=pair.projected_mapping,
    )


def truth_ssim_same_viewpoint(cfg, angles) -> float:
    """The SSIM the true mapping scores when the snapshot camera sits where the RGB-D camera
    is (same scorer, same scene, same intrinsics): what the two wavelengths alone allow, so the
    gap to ``ssim_truth_mean`` is what the 55 mm viewpoint difference (occlusions, view-dependent
    highlights) costs (0.003 on the simulated station once silhouette pixels with background
    depth leave the plant mask; 0.14 before, when those pixels were mapped with the floor's
    parallax; see ``benchmarks/bench_registration_baseline.py``)."""
    d = cfg.devices
    snap = d.snapshot_camera.model_copy(update={"pose": d.depth.pose})
    same = cfg.model_copy(update={"devices": d.model_copy(update={"snapshot_camera": snap})})
    world = SimWorld.from_config(same)
    scores = []
    for k, angle in enumerate(angles):
        pair = simulate_pair(world, float(angle), seed=k)
        prep = prepare_pair(
            pair.rgbd.color,
            pair.rgbd.depth_mm,
            pair.spectral.cube,
            pair.spectral.wavelengths_nm,
            RegistrationParams().moving_nm,
            RegistrationParams().masks,
        )
        scores.append(
            registered_ssim(
                truth_registration(pair), prep.fixed, prep.moving, prep.fixed_mask, prep.moving_mask
            )
        )
    return float(np.mean(scores))


def calibration_model(cfg, views: int) -> CameraModel:
    """The station's stored camera model as ``plantfuse calibrate registration`` fits it, from a
    ``views``-view capture of *another* plant (simulation seed + 1000), so the single-view figure
    does not reuse the evaluated views."""
    from plantfuse_station.commands.calibrate_registration import fit_camera_model
    from plantfuse_station.stages.pipeline import SnapshotView

    other = cfg.model_copy(
        update={
            "simulation": cfg.simulation.model_copy(update={"seed": cfg.simulation.seed + 1000})
        }
    )
    world = SimWorld.from_config(other)
    pairs = [
        simulate_pair(world, float(a), seed=100 + k)
        for k, a in enumerate(np.arange(views) * 360.0 / views)
    ]
    model, report = fit_camera_model([SnapshotView(p.angle_deg, p.rgbd, p.spectral) for p in pairs])
    if model is None:
        raise RuntimeError(f"calibration capture: {report['reason']}")
    return dataclasses.replace(model, info={"views": report["registered"]})


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 views (the fewest the joint camera model takes), the default method and the
    intensity baseline only."""
    methods = {
        m: kw for m, kw in METHODS.items() if not smoke or m in ("sift-demons-depth", "intensity")
    }
    cfg = load_station(CONFIG)
    world = SimWorld.from_config(cfg)
    n = 2 if smoke else 3 if quick else cfg.capture.views
    angles = np.arange(n) * 360.0 / n
    names = [*methods, JOINT, CALIBRATED, "truth"]
    rows: dict[str, dict[str, list[float]]] = {
        m: {"ssim": [], "ssim_own": [], "epe": [], "p90": [], "s": [], "cpu": []} for m in names
    }

    def score(name: str, reg, prep) -> None:
        for key, masks in (("ssim", "fixed"), ("ssim_own", "own")):
            rows[name][key].append(
                registered_ssim(
                    reg, prep.fixed, prep.moving, prep.fixed_mask, prep.moving_mask, masks=masks
                )
            )

    render_s = []
    kept = []  # (pair, ViewRegistration of the default method) for the joint consolidation
    kept_cpu: list[float] = []  # its CPU seconds (process time, all threads) per view
    for k, angle in enumerate(angles):
        t0 = time.perf_counter()
        pair = simulate_pair(world, float(angle), seed=k)
        render_s.append(time.perf_counter() - t0)
        rgbd, spec = pair.rgbd, pair.spectral
        prep = None
        for name, kw in methods.items():
            c0 = time.process_time()
            try:
                vr = register_view(
                    rgbd.color,
                    rgbd.depth_mm,
                    spec.cube,
                    spec.wavelengths_nm,
                    rgbd.intrinsics,
                    spec.intrinsics,
                    **kw,
                )
            except Exception as e:  # noqa: BLE001 - a failed pair counts as a failure, not a crash
                print(f"view {k} ({angle:.0f} deg) {name}: failed: {e}")
                for key in ("ssim", "ssim_own", "epe"):
                    rows[name][key].append(np.nan)
                continue
            cpu = time.process_time() - c0
            reg, prep = vr.registration, vr.prepared
            if name == "sift-demons-depth":
                kept.append((pair, vr))
                kept_cpu.append(cpu)
            e = end_point_error(reg.mapping(), pair.true_mapping, pair.plant_mask)
            score(name, reg, prep)
            rows[name]["epe"].append(float(np.mean(e)))
            rows[name]["p90"].append(float(np.percentile(e, 90)))
            rows[name]["s"].append(reg.seconds)
            rows[name]["cpu"].append(cpu)
        if prep is not None:
            score("truth", truth_registration(pair), prep)
        print(
            f"view {k:2d} {angle:5.1f} deg: "
            + "  ".join(
                f"{m} ssim {rows[m]['ssim'][-1]:.3f} epe {rows[m]['epe'][-1]:.3f}" for m in methods
            ),
            flush=True,
        )

    def record(name: str, regs, extra_cpu: float = 0.0) -> None:
        for (pair, vr), reg, cpu in zip(kept, regs, kept_cpu):
            e = end_point_error(reg.mapping(), pair.true_mapping, pair.plant_mask)
            score(name, reg, vr.prepared)
            rows[name]["epe"].append(float(np.mean(e)))
            rows[name]["p90"].append(float(np.percentile(e, 90)))
            rows[name]["s"].append(reg.seconds)
            rows[name]["cpu"].append(cpu + extra_cpu)

    # the stage's default: one camera model for all views of the capture
    if len(kept) >= 2:
        c0 = time.process_time()
        joint_regs, summary = consolidate_views([vr for _, vr in kept])
        record(JOINT, joint_regs, (time.process_time() - c0) / len(kept))
        print(
            f"joint camera model over {summary.get('views')} views: tvec_mm "
            f"{np.round(summary.get('moving_pose', {}).get('tvec_mm', []), 1)}"
        )
        # captures of one view: the station's stored camera model, calibrated on another plant
        t0 = time.perf_counter()
        model = calibration_model(cfg, n)
        cal_s = time.perf_counter() - t0
        record(CALIBRATED, apply_camera_model([vr for _, vr in kept], model))
        print(
            f"stored camera model from {model.info['views']} views of another plant ({cal_s:.0f} s): tvec_mm "
            f"{np.round(model.tvec_mm, 1)}"
        )

    def mean(m: str, key: str) -> float:
        v = np.asarray(rows[m][key], float)
        return float(np.nanmean(v)) if v.size and np.isfinite(v).any() else float("nan")

    def med(m: str, key: str) -> float:
        v = np.asarray(rows[m][key], float)
        return float(np.nanmedian(v)) if v.size else float("nan")

    print(
        f"\n{'method':28s} {'SSIM':>7s} {'SSIM own':>8s} {'EPE px':>8s} {'EPE p90':>8s} {'s/pair':>8s} {'failed':>6s}"
    )
    for m in [*methods, JOINT, CALIBRATED]:
        failed = int(np.sum(~np.isfinite(np.asarray(rows[m]["epe"], float))))
        print(
            f"{m:28s} {mean(m, 'ssim'):7.3f} {mean(m, 'ssim_own'):8.3f} {mean(m, 'epe'):8.3f} {mean(m, 'p90'):8.3f} "
            f"{med(m, 's'):8.3f} {failed:6d}"
        )
    print(
        f"{'truth':28s} {mean('truth', 'ssim'):7.3f} {mean('truth', 'ssim_own'):8.3f} {0.0:8.3f}\n"
    )
    print(
        "SSIM: both images inside the fixed plant mask; SSIM own: the moving image with its own (NDVI) mask "
        "(processing/registration/register.py, registered_ssim)\n"
    )
    main = JOINT
    figs = [
        Figure("ssim_mean", mean(main, "ssim")),
        Figure("end_point_error_px", mean(main, "epe"), "px"),
        Figure("end_point_error_p90_px", mean(main, "p90"), "px"),
        Figure("seconds_per_pair", med(main, "s"), "s"),
        Figure("cpu_seconds_per_pair", med(main, "cpu"), "s"),
        Figure("speedup_vs_intensity_baseline", med("intensity", "s") / med(main, "s"), "x"),
        Figure("ssim_truth_mean", mean("truth", "ssim")),
        Figure("ssim_mean_own_masks", mean(main, "ssim_own")),
        Figure("ssim_truth_mean_own_masks", mean("truth", "ssim_own")),
        Figure("end_point_error_px_single_view_calibrated", mean(CALIBRATED, "epe"), "px"),
        Figure(
            "ssim_truth_mean_same_viewpoint",
            truth_ssim_same_viewpoint(cfg, angles[:: max(1, n // 3)][:3]),
        ),
    ]
    for m in methods:
        if m == main:
            continue
        key = m.replace("-", "_")
        figs += [
            Figure(f"ssim_mean_{key}", mean(m, "ssim")),
            Figure(f"ssim_mean_own_masks_{key}", mean(m, "ssim_own")),
            Figure(f"end_point_error_px_{key}", mean(m, "epe"), "px"),
            Figure(f"seconds_per_pair_{key}", med(m, "s"), "s"),
            Figure(f"cpu_seconds_per_pair_{key}", med(m, "cpu"), "s"),
        ]
    figs += [
        Figure("pairs", float(n)),
        Figure("sim_render_seconds_per_pair", float(np.median(render_s)), "s"),
        Figure("load_average_1min", os.getloadavg()[0]),
    ]
    return figs
