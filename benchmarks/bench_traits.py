"""Plant traits validated like an instrument: measured leaves and plants against the simulator's truth.

For each station family, a fresh station folder (benchmarks/endtoend_station.py: the shipped sim
station, an empty calibration folder, ``simulation.plants: per_id`` so every plant id is its own
generated plant - leaf count, size, inclination, cupping, crowding drawn per plant,
drivers/sim/plants.py - on the realistic sim defaults), calibrated with the user's commands
(``plantfuse calibrate gauge`` for the pushbroom; ``calibrate intrinsics --camera snapshot`` then
``calibrate registration --target`` for the snapshot), then :data:`PLANTS` plants each captured
by the capture sequence and processed by the processing workers, as ``plantfuse run`` does. The
processing is the station's geometry (pushbroom ``fusion, traits``; snapshot ``registration,
multiview, traits``): the reflectance correction, whose reference model takes the longest
calibration, does not change a leaf's geometry and is left out to fit the time budget, so this
benchmark scores areas, counts and inclinations, not spectral indices.

Scoring (benchmarks/traits_score.py, the only module here that reads the truth): each product
leaf is matched one-to-one to a true leaf by centroid (benchmarks/endtoend_score.py
:func:`match_leaves`); per leaf and per plant, the bias, mean |error|, 95 % limits of agreement
(Bland & Altman 1986: bias +- 1.96 SD of the differences), R2 (coefficient of determination of
measured against true, about the identity line, not a fitted one) and RMSE, and the share of
leaves found (pushbroom: of the leaves the depth sensor sees >= 80 % of; snapshot: of all).
Writes ``benchmarks/results/traits_bland_altman.png`` and ``traits_measured_vs_true.png``.

Each family runs in its own process, and within it the next plant is captured while the
processing workers measure the last.

``--quick`` (the smoke form): 2 plants per family, 20 pushbroom bands, 2 snapshot views and the
shipped calibrations copied in place of the CLI calibrations; its figures say nothing about
accuracy.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from benchmarks.common import Figure
from benchmarks.endtoend_station import ROOT, Sizes, StationFiles, write_station

PLANTS = 12
PLANT_IDS = tuple(f"traits-plant-{k:02d}" for k in range(1, 25))
STAGES = {"pushbroom": ["fusion", "traits"], "snapshot": ["registration", "multiview", "traits"]}
RESULTS = ROOT / "benchmarks" / "results"


@dataclass(frozen=True)
class TraitsSizes:
    plants: int = PLANTS
    station: Sizes = Sizes()
    cli_calibration: bool = True  # False: the shipped calibrations (the smoke form)


QUICK = TraitsSizes(
    plants=2, station=replace(Sizes(), pushbroom_bands=20, snapshot_views=2), cli_calibration=False
)


def prepare_station(
    family: str, work: Path, sizes: TraitsSizes, log: list[str]
) -> tuple[StationFiles, float]:
    """The fresh station folder, its processing set to the geometry stages, calibrated."""
    from benchmarks.bench_endtoend import _cli

    files = write_station(family, False, work, sizes.station)
    for path in (files.station, files.gauge):
        data = yaml.safe_load(path.read_text())
        data["processing"]["stages"] = STAGES[family]
        path.write_text(yaml.safe_dump(data, sort_keys=False))
    t0 = time.perf_counter()
    station_id = yaml.safe_load(files.station.read_text())["station_id"]
    if not sizes.cli_calibration:
        shutil.copy(ROOT / "calibrations" / f"{station_id}.json", files.calibration)
        intr = ROOT / "calibrations" / f"{station_id}.intrinsics.json"
        if intr.exists():
            shutil.copy(intr, files.calibration.parent / intr.name)
    elif family == "pushbroom":
        _cli(
            "calibrate",
            "gauge",
            "--config",
            str(files.gauge),
            "--out",
            str(files.calibration),
            log=log,
        )
    else:
        _cli(
            "calibrate",
            "intrinsics",
            "--config",
            str(files.station),
            "--camera",
            "snapshot",
            "--views",
            str(sizes.station.intrinsics_views),
            log=log,
        )
        _cli(
            "calibrate",
            "registration",
            "--config",
            str(files.station),
            "--target",
            "--views",
            str(sizes.station.registration_target_poses),
            "--out",
            str(files.calibration),
            log=log,
        )
    return files, time.perf_counter() - t0


async def capture_plants(files: StationFiles, plant_ids: list[str], out_dir: Path) -> list[dict]:
    """Capture and process each plant as the daemon does: one station, one processing queue."""
    from plantfuse_station.acquisition.capture import run_capture
    from plantfuse_station.acquisition.station import build_station
    from plantfuse_station.config import load_station
    from plantfuse_station.recordings.processing_queue import ProcessingQueue

    cfg = load_station(files.station)
    station = build_station(cfg)
    queue = ProcessingQueue(cfg.processing.workers)
    out: list[dict] = []
    pending = []
    await station.connect()
    try:
        for plant_id in plant_ids:  # the next plant is captured while the workers process the last
            t0 = time.perf_counter()
            result, fut = await run_capture(
                station, plant_id, out_dir, queue=queue, wait_processing=False
            )
            if not result.ok or fut is None:
                raise RuntimeError(
                    f"capture of {plant_id} {result.outcome.outcome}: {result.outcome.reason}"
                )
            pending.append((plant_id, result, fut, time.perf_counter() - t0))
        for plant_id, result, fut, t_capture in pending:
            proc = await fut
            if proc.errors:
                raise RuntimeError(f"processing of {plant_id} failed: {proc.errors}")
            out.append(
                {
                    "plant_id": plant_id,
                    "mcap": str(result.mcap_path),
                    "products": str(proc.products_dir),
                    "capture_seconds": t_capture,
                    "processing_seconds": proc.seconds,
                }
            )
    finally:
        await station.make_safe()
        await station.close()
        await queue.aclose()
    return out


def run_family(
    family: str, work: Path, sizes: TraitsSizes, log: list[str]
) -> tuple[dict[str, float], list]:
    from drivers.sim.timeloop import run as run_loop

    from benchmarks import traits_score as score

    files, t_cal = prepare_station(family, work, sizes, log)
    caps = run_loop(
        capture_plants(files, list(PLANT_IDS[: sizes.plants]), files.folder / "captures"),
        virtual=True,
    )
    plants = [
        score.score_capture(
            family, files.station, c["plant_id"], Path(c["mcap"]), Path(c["products"])
        )
        for c in caps
    ]
    figs = score.family_figures(family, plants)
    figs.update(
        {
            f"{family}_calibration_seconds": t_cal,
            f"{family}_capture_seconds": float(np.mean([c["capture_seconds"] for c in caps])),
            f"{family}_processing_seconds": float(np.mean([c["processing_seconds"] for c in caps])),
        }
    )
    return figs, plants


def _family_job(family: str, work: Path, sizes: TraitsSizes, part: Path) -> None:
    """One family in its own process; writes its figures, scored plants and log to ``part``."""
    log: list[str] = []
    doc: dict = {"figures": {}, "plants": [], "log": log}
    t0 = time.perf_counter()
    try:
        figs, plants = run_family(family, work, sizes, log)
        figs[f"{family}_seconds"] = time.perf_counter() - t0
        doc.update(figures=figs, plants=[p.to_dict() for p in plants])
        print(f"  ({family}: {time.perf_counter() - t0:.0f} s)", flush=True)
    except Exception as e:
        log.append(f"{family} failed: {type(e).__name__}: {e}")
        raise
    finally:
        part.write_text(json.dumps(doc, default=float))


def run(
    quick: bool = False,
    results_dir: Path | None = None,
    families: tuple[str, ...] = ("pushbroom", "snapshot"),
    smoke: bool = False,
) -> list[Figure]:
    """The families, each in its own process (two cores), figures returned; ``traits.leaves.json``
    (every scored leaf and plant), ``traits.log`` (the CLI calibrations' output) and the two PNGs
    in ``results_dir`` (default benchmarks/results). ``PLANTFUSE_TRAITS_PLANTS`` sets the plant
    count (default :data:`PLANTS`; the smoke form 2)."""
    import multiprocessing

    from benchmarks import traits_score as score

    sizes = QUICK if quick or smoke else TraitsSizes()
    if smoke and results_dir is None:  # never over the committed results
        results_dir = Path(tempfile.mkdtemp(prefix="traits-smoke-"))
    if os.environ.get("PLANTFUSE_TRAITS_PLANTS"):
        sizes = replace(sizes, plants=int(os.environ["PLANTFUSE_TRAITS_PLANTS"]))
    results = Path(results_dir) if results_dir is not None else RESULTS
    results.mkdir(parents=True, exist_ok=True)
    keep = os.environ.get("PLANTFUSE_TRAITS_KEEP")
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="plantfuse-traits-"))
    figs: dict[str, float] = {}
    scored: dict[str, list] = {}
    log: list[str] = []
    try:
        ctx = multiprocessing.get_context("spawn")
        procs = [
            ctx.Process(
                target=_family_job,
                args=(f, work, sizes, work / f"{f}.part.json"),
                name=f"traits-{f}",
            )
            for f in families
        ]
        for proc in procs:
            proc.start()
        for proc in procs:
            proc.join()
        for family in families:
            part = work / f"{family}.part.json"
            if part.exists():
                doc = json.loads(part.read_text())
                figs.update(doc["figures"])
                scored[family] = [score.PlantScore(**p) for p in doc["plants"]]
                log += doc["log"]
        (results / "traits.log").write_text("\n".join(log) + "\n")
        failed = [f for f, proc in zip(families, procs) if proc.exitcode != 0]
        if failed:
            raise RuntimeError(
                f"traits: the {', '.join(failed)} family failed; see {results / 'traits.log'}"
            )
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    figs.update(score.pooled_figures(scored))
    figs["sizes_plants"] = float(sizes.plants)
    figs["sizes_pushbroom_bands"] = float(sizes.station.pushbroom_bands)
    figs["sizes_snapshot_views"] = float(sizes.station.snapshot_views)
    (results / "traits.leaves.json").write_text(
        json.dumps(
            {fam: [p.to_dict() for p in plants] for fam, plants in scored.items()},
            indent=1,
            default=float,
        )
        + "\n"
    )
    score.bland_altman_png(scored, results / "traits_bland_altman.png")
    score.measured_vs_true_png(scored, results / "traits_measured_vs_true.png")
    return [Figure(k, float(v)) for k, v in sorted(figs.items())]
