"""Leaf and plant areas of the two-head pushbroom station (issue 25, item 4) beside the top head
alone, on the same generated plants, scored against the simulator's truth.

The shipped two-head station (``configs/pushbroom-two-heads.sim.yaml``: a top head and a side
head at 45 deg, benchmarks/endtoend_station.py :func:`write_heads_station`) with its shipped
calibration, ``simulation.plants: per_id`` (every plant id its own generated plant on the
realistic sim defaults), the plants of benchmarks/bench_traits.py (``traits-plant-NN``, which the
two-head traits were not developed on), each captured by the capture sequence and processed by
the processing workers (``fusion, traits``) as ``plantfuse run`` does. Each capture is scored
twice (benchmarks/traits_score.py :func:`score_heads_capture`, the only module here that reads
the truth): ``two_heads_*`` the plant's traits from all heads (``traits.json``), ``top_only_*``
the primary head's alone (``diagnostics/traits_head_top.json``: what the one-head traits stage
measures on the same fused cloud), so the baseline is measured in the same run on the same
captures. ``*_hidden_leaf_area_error_pct``: the leaves the top's depth sensor sees < 99.5 % of;
leaves found: two heads of those any head sees >= 80 % of, the top alone of those it sees
>= 80 % of. ``two_heads_*_ratio``: two heads over the top alone.

The merged model (``merged_cloud.ply``, issue 25's goals: point error <= 1.0 mm mean, the heads'
disagreement on shared surface <= 0.5 mm median): ``two_heads_model_point_error[_<head>]_{mean,
p95}_mm``, the distance of the merged cloud's plant points (all, and each head's) to the true
plant surface (benchmarks/traits_score.py :func:`score_heads_model`), pooled over the plants;
``two_heads_model_disagreement_top_side_median_mm``, the median over the plants of the fusion
stage's own figure (median distance along the normal between paired points of the two heads,
so both heads' depth noise is in it), and ``..._surface_top_side_median_mm`` the two surfaces'
distance with each head's noise averaged out over 4 mm (benchmarks/traits_score.py
:func:`surface_disagreement_mm`).

Sizes (``PLANTFUSE_TRAITS_PLANTS``, default 6; ``PLANTFUSE_TRAITS_BANDS``, default 60): the
smoke form 2 plants, 20 bands, 5 depth frames, lines at 15 Hz.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure

PLANTS = 6
RESULTS = Path(__file__).resolve().parent / "results"


def run(quick: bool = False, results_dir: Path | None = None, smoke: bool = False) -> list[Figure]:
    from benchmarks import traits_score as score
    from benchmarks.bench_traits import PLANT_IDS, capture_plants
    from benchmarks.endtoend_station import write_heads_station
    from drivers.sim.timeloop import run as run_loop

    from benchmarks.common import result_and_work_folders

    small = quick or smoke
    # the smoke form: 2 plants, the fewest with limits of agreement (every figure finite)
    plants = int(os.environ.get("PLANTFUSE_TRAITS_PLANTS", 2 if small else PLANTS))
    bands = int(os.environ.get("PLANTFUSE_TRAITS_BANDS", 20 if small else 60))
    results, work = result_and_work_folders(
        smoke, results_dir, RESULTS, "PLANTFUSE_TRAITS_KEEP", "traits-heads"
    )
    t0 = time.perf_counter()
    try:
        files = write_heads_station(
            work,
            bands,
            depth_frames=5 if small else None,
            line_rate_hz=15.0 if small else None,
            stages=["fusion", "traits"],
        )
        caps = run_loop(
            capture_plants(files, list(PLANT_IDS[:plants]), files.folder / "captures"),
            virtual=True,
        )
        scored = [
            score.score_heads_capture(
                files.station, c["plant_id"], Path(c["mcap"]), Path(c["products"])
            )
            for c in caps
        ]
        models = [
            score.score_heads_model(
                files.station, c["plant_id"], Path(c["mcap"]), Path(c["products"])
            )
            for c in caps
        ]
    finally:
        if not os.environ.get("PLANTFUSE_TRAITS_KEEP"):
            shutil.rmtree(work, ignore_errors=True)
    two = [s[0] for s in scored]
    one = [s[1] for s in scored]
    figs = {
        **score.layout_figures("two_heads", two, "visible_any"),
        **score.layout_figures("top_only", one, "visible_fraction"),
        **score.model_figures("two_heads", models),
    }
    for key in ("leaf_area_error_pct", "hidden_leaf_area_error_pct", "plant_area_error_pct_p95"):
        base = figs[f"top_only_{key}"]
        figs[f"two_heads_{key}_ratio"] = figs[f"two_heads_{key}"] / base if base else float("nan")
    figs.update(
        {
            "two_heads_capture_seconds": float(np.mean([c["capture_seconds"] for c in caps])),
            "two_heads_processing_seconds": float(np.mean([c["processing_seconds"] for c in caps])),
            "two_heads_seconds": time.perf_counter() - t0,
            "sizes_plants": float(plants),
            "sizes_bands": float(bands),
        }
    )
    (results / "traits_heads.leaves.json").write_text(
        json.dumps(
            {"two_heads": [p.to_dict() for p in two], "top_only": [p.to_dict() for p in one]},
            indent=1,
            default=float,
        )
        + "\n"
    )
    return [Figure(k, float(v)) for k, v in sorted(figs.items())]
