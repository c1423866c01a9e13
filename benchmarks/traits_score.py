"""The traits benchmark's scorer: the only module of benchmarks/bench_traits.py that reads the
simulation's truth.

It is handed the station file, the plant id, the capture's MCAP and its products folder, builds
its own simulated world for the plant id (drivers/sim/plants.py is deterministic in it) and
compares the products' ``traits.json`` leaves with the true leaves:

* pushbroom: the true plant in the station frame with the stage where it was at the depth frame
  (benchmarks/endtoend_score.py :func:`truth_for`); each leaf's share the depth sensor sees (rays
  from its true pose, the leaf alone against the whole plant);
* snapshot: the true plant in the holder frame (the platform at holder angle 0, the frame of the
  station's merged traits);
* leaves matched one-to-one by centroid (:func:`benchmarks.endtoend_score.match_leaves`).

Statistics (:func:`agreement`): bias (mean measured - true), mean |error|, the 95 % limits of
agreement of Bland & Altman (Lancet 1986; bias +- 1.96 SD of the differences), RMSE and R2 as the
coefficient of determination of the measurements about the identity line (1 - SS_res / SS_tot),
which, unlike a squared correlation, counts a bias against the instrument.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.endtoend_score import VISIBLE_WHOLE, match_leaves, truth_for

FOUND_VISIBLE = 0.8  # leaves the depth sensor sees at least this share of must be found


@dataclass
class PlantScore:
    family: str
    plant_id: str
    leaves: list[dict] = field(default_factory=list)  # per true leaf
    true_area_cm2: float = 0.0
    area_cm2: float = 0.0
    true_count: int = 0
    count: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def agreement(measured: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Bias, SD of the differences, 95 % limits of agreement, RMSE, R2 (about identity), n."""
    m, t = np.asarray(measured, float), np.asarray(true, float)
    ok = np.isfinite(m) & np.isfinite(t)
    m, t = m[ok], t[ok]
    if not len(m):
        nan = float("nan")
        return {
            "bias": nan,
            "sd": nan,
            "loa_low": nan,
            "loa_high": nan,
            "rmse": nan,
            "r2": nan,
            "n": 0.0,
        }
    d = m - t
    sd = float(np.std(d, ddof=1)) if len(d) > 1 else float("nan")
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    return {
        "bias": float(d.mean()),
        "sd": sd,
        "loa_low": float(d.mean() - 1.96 * sd),
        "loa_high": float(d.mean() + 1.96 * sd),
        "rmse": float(np.sqrt(np.mean(d**2))),
        "r2": float(1.0 - np.sum(d**2) / ss_tot) if ss_tot > 0 else float("nan"),
        "n": float(len(d)),
    }


def _found_leaves(products: Path) -> list[dict]:
    import json

    return json.loads((products / "traits.json").read_text())["leaves"]


def score_capture(
    family: str, station_yaml: Path, plant_id: str, mcap: Path, products: Path
) -> PlantScore:
    found = _found_leaves(products)
    if family == "pushbroom":
        from plantfuse_station.recordings.replay import load_capture

        inputs = load_capture(mcap)
        truth = truth_for(
            station_yaml, plant_id, np.array([0.0, -float(inputs.depth_stage_position_mm), 0.0])
        )
        true_leaves = truth.leaves()
        visible = truth.visible_fraction(
            truth.world.truth.depth_pose, truth.world.truth.depth_intrinsics
        )
    else:
        truth = truth_for(station_yaml, plant_id, np.zeros(3))  # holder frame = platform at angle 0
        true_leaves = truth.leaves()
        visible = {t["leaf_id"]: float("nan") for t in true_leaves}
    return _scored(
        family,
        plant_id,
        true_leaves,
        found,
        lambda leaf_id: {"visible_fraction": float(visible.get(leaf_id, float("nan")))},
    )


def _area_error_pct(leaf: dict) -> float:
    if leaf["area_cm2"] is None:
        return 100.0
    return 100.0 * abs(leaf["area_cm2"] - leaf["area_true_cm2"]) / leaf["area_true_cm2"]


def family_figures(family: str, plants: list[PlantScore]) -> dict[str, float]:
    leaves = [leaf for p in plants for leaf in p.leaves]
    matched = [leaf for leaf in leaves if leaf["area_cm2"] is not None]
    out: dict[str, float] = {
        f"{family}_plants": float(len(plants)),
        f"{family}_leaves_true": float(len(leaves)),
        f"{family}_leaves_matched": float(len(matched)),
    }
    la = agreement(
        np.array([leaf["area_cm2"] for leaf in matched]),
        np.array([leaf["area_true_cm2"] for leaf in matched]),
    )
    for k, v in la.items():
        out[f"{family}_leaf_area_{k}{'' if k in ('r2', 'n') else '_cm2'}"] = v
    out[f"{family}_leaf_area_error_pct"] = (
        float(np.mean([_area_error_pct(leaf) for leaf in leaves])) if leaves else float("nan")
    )
    incl = [
        abs(leaf["inclination_deg"] - leaf["inclination_true_deg"])
        for leaf in matched
        if leaf["inclination_deg"] is not None and np.isfinite(leaf["inclination_deg"])
    ]
    out[f"{family}_leaf_inclination_error_deg"] = float(np.mean(incl)) if incl else float("nan")
    ia = agreement(
        np.array([leaf["inclination_deg"] for leaf in matched], float),
        np.array([leaf["inclination_true_deg"] for leaf in matched]),
    )
    out[f"{family}_leaf_inclination_bias_deg"] = ia["bias"]
    (
        out[f"{family}_leaf_inclination_loa_low_deg"],
        out[f"{family}_leaf_inclination_loa_high_deg"],
    ) = ia["loa_low"], ia["loa_high"]
    true_area = np.array([p.true_area_cm2 for p in plants])
    area = np.array([p.area_cm2 for p in plants])
    err_pct = 100.0 * (area - true_area) / true_area
    pa = agreement(area, true_area)
    out.update(
        {
            f"{family}_plant_area_error_pct_p95": float(np.percentile(np.abs(err_pct), 95)),
            f"{family}_plant_area_error_pct_mean": float(np.mean(np.abs(err_pct))),
            f"{family}_plant_area_bias_pct": float(np.mean(err_pct)),
            f"{family}_plant_area_loa_low_pct": float(
                np.mean(err_pct) - 1.96 * np.std(err_pct, ddof=1)
            )
            if len(plants) > 1
            else float("nan"),
            f"{family}_plant_area_loa_high_pct": float(
                np.mean(err_pct) + 1.96 * np.std(err_pct, ddof=1)
            )
            if len(plants) > 1
            else float("nan"),
            f"{family}_plant_area_r2": pa["r2"],
            f"{family}_plant_area_rmse_cm2": pa["rmse"],
            f"{family}_leaf_count_correct_fraction": float(
                np.mean([p.count == p.true_count for p in plants])
            ),
            f"{family}_leaf_count_error_mean": float(
                np.mean([p.count - p.true_count for p in plants])
            ),
        }
    )
    if family == "pushbroom":
        must = [leaf for leaf in leaves if leaf["visible_fraction"] >= FOUND_VISIBLE]
        whole = [leaf for leaf in leaves if leaf["visible_fraction"] >= VISIBLE_WHOLE]
        out["pushbroom_leaves_found_fraction"] = (
            float(np.mean([leaf["area_cm2"] is not None for leaf in must]))
            if must
            else float("nan")
        )
        out["pushbroom_leaf_area_visible_error_pct"] = (
            float(np.mean([_area_error_pct(leaf) for leaf in whole])) if whole else float("nan")
        )
        out["pushbroom_leaves_whole_visible"] = float(len(whole))
    else:
        out["snapshot_leaves_found_fraction"] = (
            float(len(matched) / len(leaves)) if leaves else float("nan")
        )
    return out


def pooled_figures(scored: dict[str, list[PlantScore]]) -> dict[str, float]:
    """Figures over both families' matched leaves."""
    matched = [
        leaf
        for plants in scored.values()
        for p in plants
        for leaf in p.leaves
        if leaf["area_cm2"] is not None
    ]
    la = agreement(
        np.array([leaf["area_cm2"] for leaf in matched]),
        np.array([leaf["area_true_cm2"] for leaf in matched]),
    )
    incl = [
        abs(leaf["inclination_deg"] - leaf["inclination_true_deg"])
        for leaf in matched
        if leaf["inclination_deg"] is not None and np.isfinite(leaf["inclination_deg"])
    ]
    return {
        "leaf_area_r2": la["r2"],
        "leaf_inclination_error_deg": float(np.mean(incl)) if incl else float("nan"),
    }


def _pairs(plants: list[PlantScore]) -> tuple[np.ndarray, np.ndarray]:
    m = [
        (leaf["area_cm2"], leaf["area_true_cm2"])
        for p in plants
        for leaf in p.leaves
        if leaf["area_cm2"] is not None
    ]
    a = np.array(m, float).reshape(-1, 2)
    return a[:, 0], a[:, 1]


def bland_altman_png(scored: dict[str, list[PlantScore]], path: Path) -> Path:
    """Leaf area, measured - true against their mean, per family, with bias and 95 % limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, max(1, len(scored)), figsize=(5.5 * max(1, len(scored)), 4.2), squeeze=False
    )
    for ax, (family, plants) in zip(axes[0], scored.items()):
        m, t = _pairs(plants)
        a = agreement(m, t)
        ax.scatter((m + t) / 2, m - t, s=14, alpha=0.8)
        for y, style, label in (
            (a["bias"], "-", f"bias {a['bias']:+.2f}"),
            (a["loa_low"], "--", f"-1.96 SD {a['loa_low']:+.2f}"),
            (a["loa_high"], "--", f"+1.96 SD {a['loa_high']:+.2f}"),
        ):
            if np.isfinite(y):
                ax.axhline(y, ls=style, color="k", lw=1, label=label)
        ax.axhline(0, color="0.7", lw=0.8)
        ax.set(
            title=f"{family}: leaf area ({len(m)} leaves, {len(plants)} plants)",
            xlabel="mean of measured and true (cm²)",
            ylabel="measured - true (cm²)",
        )
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def measured_vs_true_png(scored: dict[str, list[PlantScore]], path: Path) -> Path:
    """Measured against true: leaf areas and plant areas per family, with the identity line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for family, plants in scored.items():
        m, t = _pairs(plants)
        axes[0].scatter(t, m, s=14, alpha=0.8, label=f"{family} (R² {agreement(m, t)['r2']:.3f})")
        pt = np.array([p.true_area_cm2 for p in plants])
        pm = np.array([p.area_cm2 for p in plants])
        axes[1].scatter(
            pt, pm, s=22, alpha=0.8, label=f"{family} (R² {agreement(pm, pt)['r2']:.3f})"
        )
    for ax, what in zip(axes, ("leaf area", "plant area")):
        lim = [
            0,
            max(
                [1.0]
                + [float(x) for c in ax.collections for x in np.asarray(c.get_offsets()).ravel()]
            )
            * 1.05,
        ]
        ax.plot(lim, lim, color="k", lw=0.8)
        ax.set(
            xlim=lim,
            ylim=lim,
            xlabel=f"true {what} (cm²)",
            ylabel=f"measured {what} (cm²)",
            title=what,
        )
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _scored(
    family: str, plant_id: str, true_leaves: list[dict], found: list[dict], vis
) -> PlantScore:
    """One plant's leaves matched and scored; ``vis(leaf_id)``: the leaf's visible-fraction
    columns."""
    rows = []
    for t, f in match_leaves(true_leaves, found):
        rows.append(
            {
                "leaf_id": t["leaf_id"],
                "area_true_cm2": float(t["area_cm2"]),
                "inclination_true_deg": float(t["inclination_deg"]),
                **vis(t["leaf_id"]),
                "area_cm2": None if f is None else float(f["area_cm2"]),
                "inclination_deg": None if f is None else float(f["inclination_deg"]),
            }
        )
    return PlantScore(
        family,
        plant_id,
        rows,
        float(sum(t["area_cm2"] for t in true_leaves)),
        float(sum(float(f["area_cm2"]) for f in found)),
        len(true_leaves),
        len(found),
    )


def score_heads_capture(
    station_yaml: Path, plant_id: str, mcap: Path, products: Path
) -> tuple[PlantScore, PlantScore]:
    """A several-head capture scored twice on the same plant: the plant's traits of all heads
    (``traits.json``) and the primary head's alone (``diagnostics/traits_head_<top>.json``, what
    the one-head traits stage gives on the same cloud). Each true leaf carries the share each
    head's depth sensor sees (``visible_<head>``); ``visible_fraction`` is the primary head's
    (partly hidden = hidden from the top) and ``visible_any`` the best head's."""
    import json

    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(mcap)
    names = inputs.station.head_names()
    stage = {names[0]: float(inputs.depth_stage_position_mm)}
    stage.update({n: float(h.depth_stage_position_mm) for n, h in inputs.heads.items()})
    truth = truth_for(station_yaml, plant_id, np.array([0.0, -stage[names[0]], 0.0]))
    true_leaves = truth.leaves()
    visible: dict[str, dict[int, float]] = {}
    for n in names:
        head = truth.world.truth.head(n)
        scene = (
            truth
            if stage[n] == stage[names[0]]
            else truth_for(station_yaml, plant_id, np.array([0.0, -stage[n], 0.0]))
        )
        visible[n] = scene.visible_fraction(head.depth_pose, head.depth_intrinsics)

    def vis(leaf_id: int) -> dict[str, float]:
        per = {f"visible_{n}": float(visible[n].get(leaf_id, float("nan"))) for n in names}
        return {
            **per,
            "visible_fraction": per[f"visible_{names[0]}"],
            "visible_any": float(np.nanmax(list(per.values()))),
        }

    both = _found_leaves(products)
    one = json.loads((products / "diagnostics" / f"traits_head_{names[0]}.json").read_text())
    return (
        _scored("two_heads", plant_id, true_leaves, both, vis),
        _scored("top_only", plant_id, true_leaves, one["leaves"], vis),
    )


@dataclass
class ModelScore:
    """One several-head capture's merged model against the true plant surface."""

    plant_id: str
    errors_mm: dict[str, np.ndarray]  # "all" and per head: distance of plant points to the plant
    disagreement_mm: dict[str, float]  # per pair of heads: the fusion's median on shared surface


def score_heads_model(station_yaml: Path, plant_id: str, mcap: Path, products: Path) -> ModelScore:
    """The merged model's point error (issue 25's goal: <= 1.0 mm mean): every point of
    ``merged_cloud.ply`` (station frame, the stage at the primary head's depth frame) whose
    nearest true surface is a plant part, its distance to that surface (the rule of
    benchmarks/endtoend_score.py :func:`score_pushbroom` for one head's cloud), over all points
    and per head (the ``head`` scalar: whose point it is); and the head-to-head disagreement on
    shared surface that the fusion stage measured (``fusion_head_disagreement_mm`` in
    ``products.json``, median distance along the normal between paired points), beside the
    surfaces' own (:func:`surface_disagreement_mm` between the primary head's ``cloud.ply`` and
    each other head's ``cloud_<name>.ply``, the whole shared surface, the platform's too)."""
    import json

    from benchmarks.endtoend_score import read_ply
    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(mcap)
    names = inputs.station.head_names()
    truth = truth_for(
        station_yaml, plant_id, np.array([0.0, -float(inputs.depth_stage_position_mm), 0.0])
    )
    pts, _, extra = read_ply(products / "merged_cloud.ply")
    dist, obj = truth.closest(pts)
    plant = np.array([o.is_plant for o in truth.objects])[obj]
    head = np.asarray(extra.get("head", np.zeros(len(pts))), int)
    errors = {"all": dist[plant]}
    errors.update({n: dist[plant & (head == k)] for k, n in enumerate(names)})
    disagreement: dict[str, float] = {}
    stage = {names[0]: float(inputs.depth_stage_position_mm)}
    stage.update({n: float(h.depth_stage_position_mm) for n, h in inputs.heads.items()})
    first, _, _ = read_ply(products / "cloud.ply")
    for n in names[1:]:  # the surfaces, each head's noise averaged out
        other, _, _ = read_ply(products / f"cloud_{n}.ply")
        other = other + np.array([0.0, stage[n] - stage[names[0]], 0.0])
        d = surface_disagreement_mm(first, other)
        disagreement[f"surface_{names[0]}/{n}"] = float(np.median(d)) if len(d) else float("nan")
    summary = products / "products.json"
    if summary.exists():
        metrics = json.loads(summary.read_text()).get("metrics", {})
        for pair, d in (metrics.get("fusion_head_disagreement_mm") or {}).items():
            disagreement[pair] = float(d.get("median_mm", float("nan")))
    return ModelScore(plant_id, errors, disagreement)


def surface_disagreement_mm(
    a_pts: np.ndarray, b_pts: np.ndarray, radius_mm: float = 4.0, min_neighbours: int = 6
) -> np.ndarray:
    """Distance between two heads' surfaces where both saw the same surface, with each head's
    depth noise averaged out: at every point of ``a`` with at least ``min_neighbours`` points of
    each cloud within ``radius_mm``, the two neighbourhoods' centroids' distance along the
    normal of their pooled plane (PCA), for normals of the two neighbourhoods within 30 deg. The
    fusion's own figure pairs single points, so it holds both heads' noise (two ToF points of
    sigma s differ by a median of 0.95 s along the normal)."""
    from scipy.spatial import cKDTree

    ta, tb = cKDTree(a_pts), cKDTree(b_pts)
    out = []
    for i, (na, nb) in enumerate(
        zip(
            ta.query_ball_point(a_pts, radius_mm),
            tb.query_ball_point(a_pts, radius_mm),
        )
    ):
        if len(na) < min_neighbours or len(nb) < min_neighbours:
            continue
        pa, pb = a_pts[na], b_pts[nb]
        ca, cb = pa.mean(0), pb.mean(0)
        normals = []
        for p, c in ((pa, ca), (pb, cb)):
            normals.append(np.linalg.svd(p - c, full_matrices=False)[2][2])
        if abs(float(normals[0] @ normals[1])) < np.cos(np.radians(30.0)):
            continue
        both = np.concatenate([pa - ca, pb - cb])
        n = np.linalg.svd(both, full_matrices=False)[2][2]
        out.append(abs(float((cb - ca) @ n)))
    return np.asarray(out)


def model_figures(layout: str, scores: list[ModelScore]) -> dict[str, float]:
    """Mean and p95 point error of the merged models (all points and per head, pooled over the
    plants) and the median over plants of the head-to-head disagreement, ``<layout>_model_*``."""
    out: dict[str, float] = {}
    keys = sorted({k for s in scores for k in s.errors_mm}, key=lambda k: (k != "all", k))
    for k in keys:
        e = np.concatenate([s.errors_mm[k] for s in scores if k in s.errors_mm])
        tag = "" if k == "all" else f"_{k}"
        out[f"{layout}_model_point_error{tag}_mean_mm"] = (
            float(e.mean()) if len(e) else float("nan")
        )
        out[f"{layout}_model_point_error{tag}_p95_mm"] = (
            float(np.percentile(e, 95)) if len(e) else float("nan")
        )
        out[f"{layout}_model_points{tag}"] = float(len(e))
    pairs = sorted({p for s in scores for p in s.disagreement_mm})
    for pair in pairs:
        v = [s.disagreement_mm[pair] for s in scores if pair in s.disagreement_mm]
        out[f"{layout}_model_disagreement_{pair.replace('/', '_')}_median_mm"] = float(
            np.nanmedian(v)
        )
    return out


def layout_figures(layout: str, plants: list[PlantScore], found_key: str) -> dict[str, float]:
    """The pushbroom family's figures (:func:`family_figures`) of one station layout, named
    ``<layout>_...``; leaves found of those ``found_key`` (``visible_fraction``: the top's,
    ``visible_any``: any head's) sees >= :data:`FOUND_VISIBLE` of; and the partly hidden
    leaves' area error (hidden from the top: ``visible_fraction`` < VISIBLE_WHOLE)."""
    figs = family_figures("pushbroom", plants)
    out = {layout + k[len("pushbroom") :]: v for k, v in figs.items()}
    leaves = [leaf for p in plants for leaf in p.leaves]
    must = [leaf for leaf in leaves if leaf[found_key] >= FOUND_VISIBLE]
    out[f"{layout}_leaves_found_fraction"] = (
        float(np.mean([leaf["area_cm2"] is not None for leaf in must])) if must else float("nan")
    )
    out[f"{layout}_leaves_must_find"] = float(len(must))
    hidden = [leaf for leaf in leaves if leaf["visible_fraction"] < VISIBLE_WHOLE]
    out[f"{layout}_hidden_leaf_area_error_pct"] = (
        float(np.mean([_area_error_pct(leaf) for leaf in hidden])) if hidden else float("nan")
    )
    out[f"{layout}_hidden_leaves"] = float(len(hidden))
    return out
