"""Every head's spectra in reflectance (issue 25, item 3), before and after, on the same captures.

The shipped two-head station (``configs/pushbroom-two-heads.sim.yaml``, top + side at 45 deg,
benchmarks/endtoend_station.py :func:`write_heads_station`) with its shipped calibrations: the
gauge calibration, the top head's reference model, and every head's white reference and spectral
calibration (full size, 582 bands; a smaller band count records its own white references with
``plantfuse calibrate white`` and has no reference model, so both heads are flat-white there).
Plants ``traits-plant-NN`` (``simulation.plants: per_id``), captured by the capture sequence; each
capture then processed twice in this process, stages ``fusion, correction, traits, model``:

* ``after``: as shipped (the top head light-field corrected, the side head flat-white reflectance);
* ``before``: main's behaviour before this work (no ``model`` stage, see below), the heads' white and spectral calibration files
  moved aside (the top head light-field corrected from unflat-fielded DN, the side head DN above
  dark).

Scored (the truth only here): the side-only leaf points (the side head's leaf points the traits
stage counted: surface the top head did not see, what the plant model meshes as its ``head`` 1
vertices; taken from the head clouds, since this code's model stage refuses main's DN beside
reflectance, so ``before`` runs without it) against the true leaf reflectance of the leaf under them (nearest true surface
within 3 mm is a leaf; PROSPECT-D at the bands), median |R - R_true| and median R / R_true at a
red (670 nm) and a NIR (800 nm) band; the same for the top head's vertices beside them; and the
head-to-head disagreement on shared surface: leaf points of the two heads' clouds
(``products.data.head_clouds``, the stage at one position) within 2 mm of each other, median
|R_top - R_side| at the two bands (no truth: what a user sees when the heads disagree).

Sizes: ``PLANTFUSE_HEADSPEC_PLANTS`` (default 2), ``PLANTFUSE_HEADSPEC_BANDS`` (default 582);
the smoke form 1 plant, 20 bands, 5 depth frames, lines at 15 Hz.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure

PLANTS = 2
BANDS = 582
RED_NM, NIR_NM = 670.0, 800.0
LEAF_MM = 3.0  # a vertex farther than this from every true leaf is not scored
PAIR_MM = 2.0
STAGES = ["fusion", "correction", "traits", "model"]
ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"


def _station(work: Path, bands: int, small: bool):
    """The station folder with its calibrations (see the module docstring)."""
    from benchmarks.endtoend_station import write_heads_station
    from plantfuse_station.cli import main

    files = write_heads_station(
        work,
        bands,
        depth_frames=5 if small else None,
        line_rate_hz=15.0 if small else None,
        stages=[],  # processed below, twice
    )
    cal_dir = files.calibration.parent
    sid = json.loads(files.calibration.read_text())["station_id"]
    if bands == BANDS:
        for p in sorted((ROOT / "calibrations").glob(f"{sid}.*")):
            if p.name.endswith((".white.npz", ".spectral.json")) or ".reference." in p.name:
                shutil.copy(p, cal_dir / p.name)
    else:
        if main(["calibrate", "white", "--config", str(files.station), "--lines", "16"]) != 0:
            raise RuntimeError("plantfuse calibrate white failed on the benchmark station")
    return files, cal_dir, sid


def _process(mcap: Path, out: Path, stages: list[str]):
    from plantfuse_station.recordings.replay import load_capture
    from plantfuse_station.stages.pipeline import run_pipeline

    inputs = load_capture(mcap)
    products = run_pipeline(
        inputs, out, [s for s in stages if s != "correction" or _has_ref(inputs)]
    )
    return inputs, products


def _has_ref(inputs) -> bool:
    from plantfuse_station.geometry import reference_model_path

    return reference_model_path(inputs.station).exists()


def _band(wl: np.ndarray, nm: float) -> int:
    return int(np.argmin(np.abs(np.asarray(wl, float) - nm)))


def _leaf_points(products, names: list[str], stage: dict[str, float]):
    """(points (N, 3) at the primary head's stage position, spectra, head index) of what the plant
    model meshes: the primary head's leaf points and each other head's leaf points the traits
    stage counted (surface no earlier head saw: the model's ``head`` > 0 vertices,
    plantfuse_station/stages/model.py :func:`heads_model_clouds`), from the head clouds, so that
    main's behaviour (whose model mixed DN in) is scored the same way."""
    clouds = products.data.head_clouds or {}
    pts, spec, head = [], [], []
    for k, n in enumerate(names):
        # the primary head: its leaf ids on clouds[0] (traits), its reflectance in head_clouds
        # (light-field corrected, or flat-white without a correction; the same points)
        c = products.data.clouds[0] if k == 0 else clouds[n]
        spectra = np.asarray(clouds.get(n, c).spectra, float)
        leaf = np.asarray(c.attributes.get("leaf_id", np.full(len(c), -1)), int) >= 0
        if k > 0:
            leaf &= np.asarray(c.attributes.get("leaf_area_counted", np.zeros(len(c))), bool)
        shift = (stage[n] - stage[names[0]]) * np.array([0.0, 1.0, 0.0])
        pts.append(np.asarray(c.points_mm, float)[leaf] + shift)
        spec.append(spectra[leaf])
        head.append(np.full(int(leaf.sum()), k))
    return np.concatenate(pts), np.concatenate(spec), np.concatenate(head)


def _vertex_scores(pts, spectra, head, truth, wl: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Per head index: (R, R_true) at the red and NIR bands of the leaf points."""
    from drivers.sim.leaf_optics import parse_name, reflectance

    dist, obj = truth.closest(pts)
    objects = truth.objects
    out: dict[str, dict[str, np.ndarray]] = {}
    bands = {"red": _band(wl, RED_NM), "nir": _band(wl, NIR_NM)}
    true = {
        i: reflectance(parse_name(o.material.spectrum), wl)
        for i, o in enumerate(objects)
        if o.leaf_id >= 0
    }
    on_leaf = np.array([i in true for i in obj]) & (dist < LEAF_MM)
    for h in np.unique(head):
        sel = np.flatnonzero(on_leaf & (head == h))
        rows: dict[str, np.ndarray] = {"n": np.array([len(sel)])}
        for name, b in bands.items():
            rows[f"{name}_r"] = np.asarray(spectra[sel, b], float)
            rows[f"{name}_true"] = np.array([true[int(obj[i])][b] for i in sel], float)
        out[str(int(h))] = rows
    return out


def _disagreement(inputs, products, wl: np.ndarray) -> dict[str, np.ndarray]:
    """|R_top - R_side| at the red and NIR bands of leaf points of the two heads within 2 mm."""
    from scipy.spatial import cKDTree

    from plantfuse_station.stages.heads_traits import head_stage_positions

    names = inputs.station.head_names()
    stage = head_stage_positions(inputs)
    clouds = products.data.head_clouds or {}
    top, side = clouds[names[0]], clouds[names[1]]
    ids = products.data.clouds[0].attributes  # the primary head's leaf ids (traits)
    a = np.asarray(top.points_mm, float)
    b = np.asarray(side.points_mm, float) + (stage[names[1]] - stage[names[0]]) * np.array(
        [0.0, 1.0, 0.0]
    )
    la = np.asarray(ids.get("leaf_id", np.zeros(len(a))), int) >= 0
    lb = np.asarray(side.attributes.get("leaf_id", np.zeros(len(b))), int) >= 0
    ia = np.flatnonzero(la)
    ib = np.flatnonzero(lb)
    if not len(ia) or not len(ib):
        return {"red": np.zeros(0), "nir": np.zeros(0)}
    d, j = cKDTree(b[ib]).query(a[ia], distance_upper_bound=PAIR_MM)
    ok = np.isfinite(d)
    i, j = ia[ok], ib[j[ok]]
    out = {}
    for name, nm in (("red", RED_NM), ("nir", NIR_NM)):
        k = _band(wl, nm)
        diff = np.abs(np.asarray(top.spectra[i, k], float) - np.asarray(side.spectra[j, k], float))
        out[name] = diff[np.isfinite(diff)]
    return out


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if len(x) else float("nan")


def run(quick: bool = False, results_dir: Path | None = None, smoke: bool = False) -> list[Figure]:
    from benchmarks.bench_traits import PLANT_IDS, capture_plants
    from benchmarks.endtoend_score import truth_for
    from drivers.sim.timeloop import run as run_loop
    from plantfuse_station.stages.heads_traits import head_stage_positions

    from benchmarks.common import result_and_work_folders

    small = quick or smoke
    plants = int(os.environ.get("PLANTFUSE_HEADSPEC_PLANTS", 1 if small else PLANTS))
    bands = int(os.environ.get("PLANTFUSE_HEADSPEC_BANDS", 20 if small else BANDS))
    results, work = result_and_work_folders(
        smoke, results_dir, RESULTS, "PLANTFUSE_HEADSPEC_KEEP", "heads-reflectance"
    )
    t0 = time.perf_counter()
    pooled: dict[str, dict[str, list[np.ndarray]]] = {"after": {}, "before": {}}
    per_plant: list[dict] = []
    try:
        files, cal_dir, sid = _station(work, bands, small)
        caps = run_loop(
            capture_plants(files, list(PLANT_IDS[:plants]), files.folder / "captures"),
            virtual=True,
        )
        aside = cal_dir / "aside"
        for c in caps:
            mcap = Path(c["mcap"])
            row: dict = {"plant_id": c["plant_id"]}
            for variant in ("after", "before"):
                moved = []
                if variant == "before":  # main: no white reference, no spectral calibration
                    aside.mkdir(exist_ok=True)
                    for p in list(cal_dir.glob(f"{sid}*.white.npz")) + list(
                        cal_dir.glob(f"{sid}*.spectral.json")
                    ):
                        moved.append(shutil.move(str(p), str(aside / p.name)))
                # before: no model stage (this code refuses main's DN-beside-reflectance model)
                stages = STAGES if variant == "after" else STAGES[:-1]
                try:
                    inputs, products = _process(mcap, work / f"{mcap.stem}-{variant}", stages)
                finally:
                    for p in moved:
                        shutil.move(p, str(cal_dir / Path(p).name))
                if variant == "after" and products.data.model is None:
                    raise RuntimeError(f"{c['plant_id']} {variant}: no model ({products.errors})")
                wl = np.asarray(products.data.clouds[0].wavelengths_nm, float)
                truth = truth_for(
                    files.station,
                    c["plant_id"],
                    np.array([0.0, -float(inputs.depth_stage_position_mm), 0.0]),
                )
                names = inputs.station.head_names()
                stage = head_stage_positions(inputs)
                scores = _vertex_scores(*_leaf_points(products, names, stage), truth, wl)
                dis = _disagreement(inputs, products, wl)
                if variant == "after":  # the model's own side-only vertices: no DN scale
                    m = products.data.model
                    v = np.asarray(m.spectra[m.head > 0], float)
                    v = v[np.isfinite(v)]
                    acc0 = pooled[variant]
                    acc0.setdefault("model_side_values", []).append(v)
                acc = pooled[variant]
                for h, rows in scores.items():
                    for k, v in rows.items():
                        acc.setdefault(f"{h}_{k}", []).append(v)
                for k, v in dis.items():
                    acc.setdefault(f"dis_{k}", []).append(v)
                row[variant] = {
                    "model_quantity": None
                    if products.data.model is None
                    else products.data.model.quantity,
                    "side_only_points": int(scores.get("1", {}).get("n", [0])[0]),
                    "heads_reflectance": products.metrics.get("fusion_heads_reflectance"),
                    "disagreement_pairs": int(len(dis["nir"])),
                }
                del inputs, products
            per_plant.append(row)
    finally:
        if not os.environ.get("PLANTFUSE_HEADSPEC_KEEP"):
            shutil.rmtree(work, ignore_errors=True)
    figs: dict[str, float] = {}
    for variant, acc in pooled.items():
        cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in acc.items()}
        for h, who in (("1", "side_only"), ("0", "top")):
            figs[f"{variant}_{who}_points"] = float(cat.get(f"{h}_n", np.zeros(0)).sum())
            for band in ("red", "nir"):
                r = cat.get(f"{h}_{band}_r", np.zeros(0))
                t = cat.get(f"{h}_{band}_true", np.zeros(0))
                ok = np.isfinite(r) & np.isfinite(t) & (t > 0)
                figs[f"{variant}_{who}_{band}_abs_error_median"] = _median(np.abs(r[ok] - t[ok]))
                figs[f"{variant}_{who}_{band}_ratio_median"] = _median(r[ok] / t[ok])
            r_all = np.concatenate([cat.get(f"{h}_{b}_r", np.zeros(0)) for b in ("red", "nir")])
            r_all = r_all[np.isfinite(r_all)]
            figs[f"{variant}_{who}_in_0_1p5_fraction"] = (
                float(np.mean((r_all >= 0) & (r_all <= 1.5))) if len(r_all) else float("nan")
            )
        for band in ("red", "nir"):
            figs[f"{variant}_head_disagreement_{band}_median"] = _median(
                cat.get(f"dis_{band}", np.zeros(0))
            )
    mv = pooled["after"].get("model_side_values", [])
    mv_all = np.concatenate(mv) if mv else np.zeros(0)
    figs["after_model_side_vertex_values"] = float(len(mv_all))
    figs["after_model_side_vertex_in_0_1p5_fraction"] = (
        float(np.mean((mv_all >= 0) & (mv_all <= 1.5))) if len(mv_all) else float("nan")
    )
    figs["after_model_side_vertex_max"] = float(mv_all.max()) if len(mv_all) else float("nan")
    for band in ("red", "nir"):
        b = figs[f"before_side_only_{band}_abs_error_median"]
        a = figs[f"after_side_only_{band}_abs_error_median"]
        figs[f"side_only_{band}_abs_error_after_over_before"] = a / b if b else float("nan")
    figs.update(
        {
            "seconds": time.perf_counter() - t0,
            "sizes_plants": float(plants),
            "sizes_bands": float(bands),
        }
    )
    (results / "heads_reflectance.plants.json").write_text(
        json.dumps(per_plant, indent=1, default=str) + "\n"
    )
    return [Figure(k, float(v)) for k, v in sorted(figs.items())]
