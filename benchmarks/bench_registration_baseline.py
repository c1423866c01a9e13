"""How the distance between the two cameras affects the registration (001_..., "Multimodal
image registration"; an experiment on the simulated station, not a paper figure).

The simulated snapshot station (configs/snapshot.sim.yaml) mounts the snapshot camera 55 mm
beside the RGB-D sensor's colour camera. Here the same station is rendered with the snapshot
camera ``b`` mm beside it (its convergence yaw scaled to aim at the same plant), for b = 55, 35
and 20 mm, and each is registered with the stage's default (``sift-demons-depth-joint``, one
camera model over the views). For each baseline: the SSIM of the true mapping itself (what a
perfect registration scores), the default's SSIM and end-point error.

Why: an earlier version of the registration explained the true mapping's low SSIM (0.79) by the
viewpoint difference; the causes were elsewhere (silhouette pixels whose depth is the floor's, and
a scorer that let background into the windows; see
:func:`processing.registration.preprocessing.behind_neighbours` and
:func:`processing.registration.register.registered_ssim`). This benchmark measures what the
viewpoint itself costs: on the simulated station the truth's SSIM goes 0.961 / 0.962 / 0.965
and the default's end-point error 0.20 / 0.19 / 0.17 px for 55 / 35 / 20 mm (8 views each).
"""

from __future__ import annotations

import os

import numpy as np

from benchmarks.bench_registration import CONFIG, truth_registration
from benchmarks.common import Figure
from drivers.sim.pairs import simulate_pair
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from processing.registration import register_view
from processing.registration.metrics import end_point_error
from processing.registration.register import consolidate_views, registered_ssim

BASELINES_MM = (55.0, 35.0, 20.0)


def station_with_baseline(cfg, baseline_mm: float):
    """``cfg`` with the snapshot camera ``baseline_mm`` beside the RGB-D camera along the station's
    x axis (the shipped station's direction), its yaw scaled to converge on the same plant."""
    d = cfg.devices
    s = d.snapshot_camera
    ref = float(s.pose.position_mm[0] - d.depth.pose.position_mm[0])
    pos = list(d.depth.pose.position_mm)
    pos[0] += baseline_mm
    rot = list(s.pose.rotation_deg)
    rot[2] *= baseline_mm / ref if ref else 0.0
    pose = s.pose.model_copy(update={"position_mm": tuple(pos), "rotation_deg": tuple(rot)})
    snap = s.model_copy(update={"pose": pose})
    return cfg.model_copy(update={"devices": d.model_copy(update={"snapshot_camera": snap})})


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 views at each of 2 baselines."""
    cfg = load_station(CONFIG)
    n = 2 if smoke else 3 if quick else 8
    angles = np.arange(n) * 360.0 / n
    figs = []
    print(f"{'baseline mm':>11s} {'SSIM truth':>10s} {'SSIM default':>12s} {'EPE px':>7s}")
    for b in BASELINES_MM[:2] if smoke else BASELINES_MM:
        world = SimWorld.from_config(station_with_baseline(cfg, b))
        pairs, views, truth = [], [], []
        for k, a in enumerate(angles):
            p = simulate_pair(world, float(a), seed=k)
            vr = register_view(
                p.rgbd.color,
                p.rgbd.depth_mm,
                p.spectral.cube,
                p.spectral.wavelengths_nm,
                p.rgbd.intrinsics,
                p.spectral.intrinsics,
            )
            pr = vr.prepared
            truth.append(
                registered_ssim(
                    truth_registration(p), pr.fixed, pr.moving, pr.fixed_mask, pr.moving_mask
                )
            )
            pairs.append(p)
            views.append(vr)
        regs, _ = consolidate_views(views)
        ssim = [r.ssim for r in regs]
        epe = [
            float(np.mean(end_point_error(r.mapping(), p.true_mapping, p.plant_mask)))
            for r, p in zip(regs, pairs)
        ]
        key = f"{b:.0f}mm"
        print(
            f"{b:11.0f} {np.mean(truth):10.3f} {np.mean(ssim):12.3f} {np.mean(epe):7.3f}",
            flush=True,
        )
        figs += [
            Figure(f"ssim_truth_mean_{key}", float(np.mean(truth))),
            Figure(f"ssim_mean_{key}", float(np.mean(ssim))),
            Figure(f"end_point_error_px_{key}", float(np.mean(epe)), "px"),
        ]
    figs += [
        Figure("views_per_baseline", float(n)),
        Figure("load_average_1min", os.getloadavg()[0]),
    ]
    return figs
