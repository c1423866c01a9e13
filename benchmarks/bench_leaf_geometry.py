"""Leaf segmentation, leaf area and the hidden part, on generated plants against the sim's truth.

Scorer only (it reads the simulation's per-pixel truth; processing never does). Each plant is a
``simulation.plants: per_id`` plant (drivers/sim/plants.py) captured on the small pushbroom test
station (tests/configs/fusion_small.yaml: the shipped geometry, a 160-px line camera) in three
variants: ``ideal`` (no imperfections), ``real`` (the sim's default imperfections: ToF noise,
mixed pixels, multipath, spectrograph optics) and ``ship`` (``real`` with the shipped station's
full 512 x 424 ToF image). Fused with the sim's exact calibration, so what is scored is the
segmentation and the traits.

Per true leaf: its visible fraction (depth pixels on it in the scene over those with the leaf
alone), the share of its fused points (by the true leaf under each point's pixel) that carry
its majority label and that label's purity. A leaf is *found* when its label holds > 50 % of its
points and > 90 % of that label's points are on it. Figures: leaves found and labelled >= 98 %
among those >= 80 % visible; leaf area error (measured) on leaves >= 99.5 % visible; on the
partly hidden found leaves, the measured and the estimated (completed) area's mean |error| and
the visible-fraction estimate's mean |error|.

    python -m benchmarks leaf_geometry            # 6 plants per variant (~5 min on 2 cores)
    python -m benchmarks leaf_geometry --quick    # 2 plants per variant
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the sim-capture helper lives with the tests

PLANTS = [f"e2e-plant-{k:02d}" for k in range(1, 7)]
# the traits stage's default (StageOptions.claim_mixed_rims: on); PLANTFUSE_CLAIM_MIXED_RIMS=0: off
CLAIM_MIXED_RIMS = os.environ.get("PLANTFUSE_CLAIM_MIXED_RIMS", "") != "0"


def station(variant: str):
    from fusion_sim import CONFIGS
    from plantfuse_station.config import load_station

    cfg = load_station(CONFIGS / "fusion_small.yaml")
    if variant != "ideal":
        cfg = cfg.model_copy(
            update={"simulation": cfg.simulation.model_copy(update={"ideal": False})}
        )
    if variant == "ship":
        ship = load_station(ROOT / "configs" / "pushbroom.sim.yaml")
        depth = cfg.devices.depth.model_copy(update={"intrinsics": ship.devices.depth.intrinsics})
        cfg = cfg.model_copy(update={"devices": cfg.devices.model_copy(update={"depth": depth})})
    return cfg


def fused_sim_capture(cfg, plant_id: str):
    """(capture, cloud): the simulated capture of ``plant_id`` on ``cfg`` fused as the fusion stage
    does with the benchmark's calibration (``tests/fusion_sim.build_capture``)."""
    from fusion_sim import build_capture
    from processing.fusion import FusionOptions, fuse_pushbroom

    cap = build_capture(cfg, plant_id=plant_id)
    i = cap.inputs
    cloud = fuse_pushbroom(
        i.depth.depth_mm,
        i.depth.intrinsics,
        i.calibration.pushbroom("bench"),
        i.depth_stage_position_mm,
        i.cube,
        i.line_positions_mm,
        i.wavelengths_nm,
        FusionOptions(),
    )
    return cap, cloud


def score_plant(cfg, plant_id: str) -> list[dict]:
    from fusion_sim import leaf_visible_fraction
    from processing.segmentation import claim_mixed_rims, label_leaves, plant_mask
    from processing.traits import leaf_traits

    cap, cloud = fused_sim_capture(cfg, plant_id)
    visible = leaf_visible_fraction(cap)
    r, c = cloud.grid_index.T
    true_leaf = cap.clean_depth["leaf_id"][r, c]
    plant = plant_mask(cloud, 0.5)
    labels, mixed = label_leaves(cloud, plant), None  # as the traits stage
    if CLAIM_MIXED_RIMS:
        labels, mixed = claim_mixed_rims(cloud, labels)
    by_id = {  # the depth image too, as the traits stage gives it (outline classes, unfused pixels)
        t.leaf_id: t
        for t in leaf_traits(
            cloud, labels, plant=plant, mixed=mixed, depth_mm=cap.inputs.depth.depth_mm
        )
    }
    rows = []
    for truth in cap.leaf_truth:
        leaf = truth["leaf_id"]
        sel = true_leaf == leaf
        if not sel.any():
            continue
        ids, counts = np.unique(labels[sel], return_counts=True)
        ok = ids >= 0
        row = {
            "plant": plant_id,
            "leaf": leaf,
            "visible": visible[leaf],
            "true_cm2": truth["area_cm2"],
            "inclination_deg": truth["inclination_deg"],
            "labelled": 0.0,
            "purity": 0.0,
        }
        if ok.any():
            best = int(ids[ok][np.argmax(counts[ok])])
            t = by_id[best]
            row.update(
                labelled=float(counts[ids == best][0] / sel.sum()),
                purity=float((true_leaf[labels == best] == leaf).mean()),
                measured_cm2=t.area_measured_cm2,
                estimate_cm2=t.area_cm2,
                low_cm2=t.area_cm2_low,
                high_cm2=t.area_cm2_high,
                visible_est=t.visible_fraction,
                quality=t.quality,
            )
        rows.append(row)
    return rows


def figures(rows: list[dict], prefix: str) -> list[Figure]:
    seen = [r for r in rows if r["visible"] >= 0.8]
    found = [r for r in seen if r["labelled"] > 0.5 and r["purity"] > 0.9]
    whole = [r for r in rows if r["visible"] >= 0.995 and r["labelled"] > 0.5 and r["purity"] > 0.9]
    hidden = [r for r in rows if r["visible"] < 0.995 and r["labelled"] > 0.5 and r["purity"] > 0.9]

    def err(r: dict, key: str) -> float:
        return 100.0 * (r[key] - r["true_cm2"]) / r["true_cm2"]

    w = np.array([err(r, "measured_cm2") for r in whole]) if whole else np.full(1, np.nan)
    hm = np.array([err(r, "measured_cm2") for r in hidden]) if hidden else np.full(1, np.nan)
    he = np.array([err(r, "estimate_cm2") for r in hidden]) if hidden else np.full(1, np.nan)
    hv = (
        np.array([r["visible_est"] - r["visible"] for r in hidden])
        if hidden
        else np.full(1, np.nan)
    )
    inside = [r["low_cm2"] <= r["true_cm2"] <= r["high_cm2"] for r in hidden]
    return [
        Figure(f"{prefix}_leaves_80pct_visible", float(len(seen)), "leaves"),
        Figure(f"{prefix}_leaves_found_fraction", len(found) / max(1, len(seen))),
        Figure(
            f"{prefix}_leaves_labelled_98pct_fraction",
            sum(r["labelled"] >= 0.98 for r in found) / max(1, len(seen)),
        ),
        Figure(
            f"{prefix}_leaf_points_labelled_mean",
            float(np.mean([r["labelled"] for r in found])) if found else float("nan"),
        ),
        Figure(f"{prefix}_whole_leaves", float(len(whole)), "leaves"),
        Figure(f"{prefix}_whole_leaf_area_error_mean_abs_pct", float(np.mean(np.abs(w))), "%"),
        Figure(f"{prefix}_whole_leaf_area_error_max_abs_pct", float(np.max(np.abs(w))), "%"),
        Figure(f"{prefix}_whole_leaf_area_bias_pct", float(np.mean(w)), "%"),
        Figure(f"{prefix}_hidden_leaves", float(len(hidden)), "leaves"),
        Figure(f"{prefix}_hidden_measured_error_mean_abs_pct", float(np.mean(np.abs(hm))), "%"),
        Figure(f"{prefix}_hidden_estimate_error_mean_abs_pct", float(np.mean(np.abs(he))), "%"),
        Figure(f"{prefix}_hidden_visible_fraction_error_mean_abs", float(np.mean(np.abs(hv)))),
        Figure(
            f"{prefix}_hidden_truth_within_bounds_fraction",
            float(np.mean(inside)) if inside else float("nan"),
        ),
    ]


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: one plant per station variant, ``quick``: two."""
    out: list[Figure] = []
    for variant in ("ideal", "real", "ship"):
        cfg = station(variant)
        count = 1 if smoke else 2 if quick else len(PLANTS)
        rows = [row for pid in PLANTS[:count] for row in score_plant(cfg, pid)]
        out += figures(rows, variant)
    return out
