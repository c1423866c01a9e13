"""Where the pushbroom plant area's error comes from, per cause, on plants nobody tuned on.

Scorer only (it reads the simulation's per-pixel truth; processing never does). Each plant is a
``simulation.plants: per_id`` plant with a held-out id (``holdout-plant-NN``: neither
``bench_leaf_geometry`` nor ``bench_traits`` uses these ids) captured on the small pushbroom
test station in the ``ship`` and ``real`` variants of :mod:`benchmarks.bench_leaf_geometry`
(the realistic sim; ``ship`` with the shipped 512 x 424 ToF), fused with the sim's exact
calibration and segmented and measured as the traits stage does.

The plant total (sum of every label's ``area_cm2``, as ``plant_area_cm2``) less the true total
(sum of the true leaves' one-sided areas) is split into causes that add up to it exactly:

* ``missed_visible`` / ``missed_hidden``: true leaves without a label holding > 50 % of their
  points, seen >= 80 % / < 80 % by the depth sensor (minus their true area);
* ``merged``: true leaves whose majority label is another leaf's (minus their true area; the
  host's extra points show in its ``impure``);
* ``split`` and ``non_leaf``: labels whose majority true leaf already has its own label (a
  fragment), or whose points are mostly not on a leaf (stem, pot, soil): plus their area;
* per found leaf, with ``a`` its measured area per labelled point: ``unlabelled`` (minus ``a``
  times its points left without its label), ``impure`` (plus ``a`` times the label's points off
  the leaf), and the rest of ``measured - visible x true`` as ``rule_whole`` (leaves >= 99.5 %
  visible) or ``rule_hidden``; ``completion`` = ``estimate - measured - (1 - visible) x true``.

Figures are the causes' mean over plants as % of the true plant area, the plant area error's
bias and p95 of |error|, and the segmentation and whole-leaf figures of the issue.

Measured (results/plant_area.json, % of the true plant, mean of 8; ``ship`` variant): before
this benchmark's fixes (main 629bce7) missed_hidden -0.8, merged -1.2, unlabelled -1.6, impure
+0.7, rule_whole -0.7, rule_hidden -2.9, completion +2.0 (whole leaves over-completed by up to
+137 % behind the ToF's dropout ring, cancelling the under-completed hidden ones), bias -4.4 %,
p95 15.6 %; after (gap look-through, depth image, nearest-outline completion, mixed rims
claimed) unlabelled -0.9, rule_hidden -1.8, completion -2.0, bias -6.5 %, p95 15.1 %. What
limits p95: leaves 3-18 % visible (missed or merged, -6 and -10 % of their plants) and the
ellipse under-completing leaves 40-75 % visible (-27 to -58 %). Tried and not kept: the step
rule loosened (max_kink 0.9 / 1.2: real leaves found 0.97 -> 0.93 / 0.90, merges), and small
step-cut pieces joined across jump-free edges (p95 -> 14.0 / 13.7 %, but whole-leaf |error|
3.1 -> 4.3 % and 6.1 -> 7.7 %: rim pieces became leaves of their own).

With the step rule's local noise floor, the surface-sized size filter and the neck split
(processing/segmentation.py, d5477c7; main 85c790a measured in the same run, load 9-14 on 2
cores), ``ship`` / ``real``: leaves found 1.0 -> 0.966 / 0.966 -> 0.931 (more merges: merged
-1.2 -> -3.2 / -1.5 -> -4.7 % of the plant), labelled >= 98 % 0.897 -> 0.897 / 0.793 -> 0.862,
whole-leaf |error| mean 3.1 -> 3.6 / 6.1 -> 4.0 %, max 6.6 -> 9.5 / 31.9 -> 10.4 %, plant area
p95 15.1 -> 12.5 / 15.9 -> 13.2 %. On the development plants (traits-plant-01..16,
e2e-plant-01..06, seg-plant-15/40, both variants) leaves found went 0.944 -> 0.981 and labelled
>= 98 % 0.764 -> 0.826: the held-out merges are what the local floor costs. With the local
floor off by default (neck split and surface-sized filter kept; 6567914, load 3-8) every figure
here is main's again, to the last digit (neither the split nor the filter fires on these
plants: ``ship`` per-plant figures equal main's): leaves found 1.0 / 0.966, plant p95 15.1 / 15.9 %, whole-leaf max 6.6 / 31.9 %.
With the smooth-boundary join of the parts of one blade the step rule cut apart
(processing/seg_join.py, on by default; 6dcf5d7, full form, load 10.5-15.1): leaves found
1.0 / 0.966 and merged -1.2 / -1.5 % of the plant as before; labelled >= 98 % 0.897 -> 0.931 /
0.793 -> 0.828, split 0 / 0.97 -> 0 %, whole-leaf |error| mean 3.1 -> 3.3 / 6.1 -> 4.0 %, max
6.6 -> 6.6 / 31.9 -> 8.1 %, plant area p95 15.1 -> 14.8 / 15.9 -> 15.8 %.

    python -m benchmarks plant_area            # 8 plants x 2 variants (~2-3 min on 2 cores)
    python -m benchmarks plant_area --quick    # 3 plants
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

PLANTS = [f"holdout-plant-{k:02d}" for k in range(1, 9)]
CAUSES = (
    "missed_visible",
    "missed_hidden",
    "merged",
    "split",
    "non_leaf",
    "unlabelled",
    "impure",
    "rule_whole",
    "rule_hidden",
    "completion",
)
WHOLE = 0.995
# the traits stage's default (StageOptions.claim_mixed_rims: on); PLANTFUSE_CLAIM_MIXED_RIMS=0: off
CLAIM_MIXED_RIMS = os.environ.get("PLANTFUSE_CLAIM_MIXED_RIMS", "") != "0"


def measure(cfg, plant_id: str, **label_options: Any):
    """(capture, cloud, labels, traits by label, true leaf per point) as the traits stage;
    ``label_options``: keywords for :func:`processing.segmentation.label_leaves` (default: the
    stage's), e.g. ``local_window=9`` to score an option off by default."""
    from benchmarks.bench_leaf_geometry import fused_sim_capture
    from processing.segmentation import claim_mixed_rims, label_leaves, plant_mask
    from processing.traits import leaf_traits

    cap, cloud = fused_sim_capture(cfg, plant_id)
    i = cap.inputs
    plant = plant_mask(cloud, 0.5)
    labels, mixed = label_leaves(cloud, plant, **label_options), None
    if CLAIM_MIXED_RIMS:
        labels, mixed = claim_mixed_rims(cloud, labels)
    traits = {
        t.leaf_id: t
        for t in leaf_traits(cloud, labels, plant=plant, mixed=mixed, depth_mm=i.depth.depth_mm)
    }
    r, c = cloud.grid_index.T
    return cap, labels, traits, cap.clean_depth["leaf_id"][r, c]


def decompose(cap, labels, traits, true_leaf) -> dict:
    """One plant's error causes (cm2, summing to measured - true) and per-leaf rows."""
    from fusion_sim import leaf_visible_fraction

    visible = leaf_visible_fraction(cap)
    true_area = {int(t["leaf_id"]): float(t["area_cm2"]) for t in cap.leaf_truth}
    owner: dict[int, int] = {}  # label -> its majority true leaf (-1: not a leaf)
    for lab in traits:
        ids, n = np.unique(true_leaf[labels == lab], return_counts=True)
        owner[lab] = int(ids[np.argmax(n)])
    causes = dict.fromkeys(CAUSES, 0.0)
    rows = []
    primary: dict[int, int] = {}
    for leaf, true in true_area.items():
        sel = true_leaf == leaf
        ids, n = np.unique(labels[sel], return_counts=True)
        ok = ids >= 0
        row = {"leaf": leaf, "visible": float(visible.get(leaf, 0.0)), "true_cm2": true}
        best = int(ids[ok][np.argmax(n[ok])]) if ok.any() else -1
        share = float(n[ids == best][0] / sel.sum()) if best >= 0 else 0.0
        if best < 0 or share <= 0.5:
            key = "missed_visible" if row["visible"] >= 0.8 else "missed_hidden"
            causes[key] -= true
            row["cause"] = key
        elif owner[best] != leaf:
            causes["merged"] -= true
            row["cause"] = "merged"
        else:
            primary[leaf] = best
            t = traits[best]
            per_point = t.area_measured_cm2 / max(1, t.points)
            lost = float((labels[sel] != best).sum()) * per_point
            impure = float((true_leaf[labels == best] != leaf).sum()) * per_point
            rule = t.area_measured_cm2 + lost - impure - row["visible"] * true
            comp = t.area_cm2 - t.area_measured_cm2 - (1.0 - row["visible"]) * true
            causes["unlabelled"] -= lost
            causes["impure"] += impure
            causes["rule_whole" if row["visible"] >= WHOLE else "rule_hidden"] += rule
            causes["completion"] += comp
            row.update(
                cause="found",
                labelled=share,
                measured_cm2=t.area_measured_cm2,
                estimate_cm2=t.area_cm2,
                visible_est=t.visible_fraction,
            )
        rows.append(row)
    for lab, t in traits.items():
        if owner[lab] < 0:
            causes["non_leaf"] += t.area_cm2
        elif primary.get(owner[lab]) != lab and owner[lab] in primary:
            causes["split"] += t.area_cm2
        elif owner[lab] not in primary:  # the host of a merged leaf whose own leaf is merged too
            causes["split"] += t.area_cm2
    total_true = sum(true_area.values())
    total = sum(t.area_cm2 for t in traits.values())
    assert abs(sum(causes.values()) - (total - total_true)) < 1e-6 * max(1.0, total_true)
    return {"true_cm2": total_true, "area_cm2": total, "causes": causes, "leaves": rows}


def figures(plants: list[dict], prefix: str) -> list[Figure]:
    true = np.array([p["true_cm2"] for p in plants])
    err = 100.0 * (np.array([p["area_cm2"] for p in plants]) - true) / true
    out = [
        Figure(f"{prefix}_plants", float(len(plants)), "plants"),
        Figure(f"{prefix}_plant_area_bias_pct", float(err.mean()), "%"),
        Figure(f"{prefix}_plant_area_error_pct_p95", float(np.percentile(np.abs(err), 95)), "%"),
    ]
    for cause in CAUSES:
        pct = [100.0 * p["causes"][cause] / p["true_cm2"] for p in plants]
        out.append(Figure(f"{prefix}_cause_{cause}_pct", float(np.mean(pct)), "% of plant"))
    leaves = [row for p in plants for row in p["leaves"]]
    seen = [r for r in leaves if r["visible"] >= 0.8]
    found = [r for r in seen if r["cause"] == "found"]
    whole = [r for r in leaves if r["visible"] >= WHOLE and r["cause"] == "found"]
    w = np.array([100.0 * (r["measured_cm2"] - r["true_cm2"]) / r["true_cm2"] for r in whole])
    out += [
        Figure(f"{prefix}_leaves_found_fraction", len(found) / max(1, len(seen))),
        Figure(
            f"{prefix}_leaves_labelled_98pct_fraction",
            sum(r["labelled"] >= 0.98 for r in found) / max(1, len(seen)),
        ),
        Figure(f"{prefix}_whole_leaves", float(len(whole)), "leaves"),
        Figure(
            f"{prefix}_whole_leaf_area_error_mean_abs_pct",
            float(np.mean(np.abs(w))) if len(w) else float("nan"),
            "%",
        ),
        Figure(
            f"{prefix}_whole_leaf_area_error_max_abs_pct",
            float(np.max(np.abs(w))) if len(w) else float("nan"),
            "%",
        ),
    ]
    return out


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: one plant of the ``ship`` variant; ``quick``: three plants per variant."""
    from benchmarks.bench_leaf_geometry import station

    out: list[Figure] = []
    detail: dict[str, list] = {}
    for variant in ("ship",) if smoke else ("ship", "real"):
        cfg = station(variant)
        count = 1 if smoke else 3 if quick else len(PLANTS)
        plants = []
        for pid in PLANTS[:count]:
            p = decompose(*measure(cfg, pid))
            p["plant"] = pid
            plants.append(p)
        detail[variant] = plants
        out += figures(plants, variant)
    target = os.environ.get("PLANTFUSE_PLANT_AREA_DETAIL")
    if target:
        Path(target).write_text(json.dumps(detail, indent=1, default=float) + "\n")
    return out
