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

``--quick`` and ``--smoke`` (the smoke form, :data:`QUICK`): 2 plants per family, 20 pushbroom
bands, 5 pushbroom depth frames and lines at 15 Hz (0.94 mm apart), 2 snapshot views, the
shipped calibrations copied in place of the CLI calibrations, and both families in one process
one after the other on one processing worker (the imports paid twice, not four times); the
same capture sequence, processing queue, stages, scoring, keys and plots as the full form. Its
figures say nothing about accuracy.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from benchmarks.common import Figure
from benchmarks.endtoend_station import ROOT, Sizes, StationFiles, write_station

if TYPE_CHECKING:
    from plantfuse_station.recordings.processing_queue import ProcessingQueue

PLANTS = 12
PLANT_IDS = tuple(f"traits-plant-{k:02d}" for k in range(1, 25))
STAGES = {"pushbroom": ["fusion", "traits"], "snapshot": ["registration", "multiview", "traits"]}
RESULTS = ROOT / "benchmarks" / "results"


@dataclass(frozen=True)
class TraitsSizes:
    plants: int = PLANTS
    station: Sizes = Sizes()
    cli_calibration: bool = True  # False: the shipped calibrations (the smoke form)
    # None: the shipped station's. The pushbroom's depth frames averaged (taken with the stage at
    # rest) and line rate (Hz): the stage speed stays, so fewer lines over the same scan (fusion
    # places each line at its recorded stage position)
    pushbroom_depth_frames: int | None = None
    line_rate_hz: float | None = None
    # True: the families one after the other in this process on one processing worker
    # (:func:`run_shared`); False: each in its own process with its own worker
    shared_process: bool = False


# the smoke form: 2 plants (the fewest with limits of agreement), 5 pushbroom depth frames (the
# snapshot keeps its 20: with 2 or 5 its leaves found fell from 0.8 to 0.4 or 0.5 and its leaf
# area error rose from 39 to 211 or 184 %), a quarter of the pushbroom lines (0.94 mm apart instead of 0.23: still two lines over each
# ToF pixel's ~1.9 mm footprint at 0.7 m, and the leaves' geometry is the ToF's), 20 bands,
# 2 snapshot views (the fewest the multiview merge takes)
QUICK = TraitsSizes(
    plants=2,
    station=replace(Sizes(), pushbroom_bands=20, snapshot_views=2),
    cli_calibration=False,
    pushbroom_depth_frames=5,
    line_rate_hz=15.0,
    shared_process=True,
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
        if family == "pushbroom" and sizes.pushbroom_depth_frames is not None:
            data["capture"]["depth_frames"] = sizes.pushbroom_depth_frames
        if family == "pushbroom" and sizes.line_rate_hz is not None:
            data["devices"]["line_camera"]["frame_rate_hz"] = sizes.line_rate_hz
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


async def _capture(
    files: StationFiles, plant_ids: list[str], out_dir: Path, queue: ProcessingQueue
) -> list[tuple]:
    """Capture each plant on one station as the daemon does, its processing queued on ``queue``
    (the next plant is captured while the workers process the last); the pending results."""
    from plantfuse_station.acquisition.capture import run_capture
    from plantfuse_station.acquisition.station import build_station
    from plantfuse_station.config import load_station

    station = build_station(load_station(files.station))
    pending = []
    await station.connect()
    try:
        for plant_id in plant_ids:
            t0 = time.perf_counter()
            result, fut = await run_capture(
                station, plant_id, out_dir, queue=queue, wait_processing=False
            )
            if not result.ok or fut is None:
                raise RuntimeError(
                    f"capture of {plant_id} {result.outcome.outcome}: {result.outcome.reason}"
                )
            pending.append((plant_id, result, fut, time.perf_counter() - t0))
    finally:
        await station.make_safe()
        await station.close()
    return pending


async def _collect(pending: list[tuple]) -> list[dict]:
    out: list[dict] = []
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
    return out


async def capture_plants(files: StationFiles, plant_ids: list[str], out_dir: Path) -> list[dict]:
    """Capture and process each plant as the daemon does: one station, one processing queue."""
    from plantfuse_station.config import load_station
    from plantfuse_station.recordings.processing_queue import ProcessingQueue

    queue = ProcessingQueue(load_station(files.station).processing.workers)
    try:
        return await _collect(await _capture(files, plant_ids, out_dir, queue))
    finally:
        await queue.aclose()


async def capture_families(
    stations: dict[str, StationFiles], plant_ids: list[str]
) -> dict[str, list[dict]]:
    """Every family's plants captured one station after the other on one processing queue (one
    worker: a worker reads the station from each capture's MCAP alone), so that one process
    captures while one processes and the imports are paid by two processes, not by four."""
    from plantfuse_station.recordings.processing_queue import ProcessingQueue

    queue = ProcessingQueue(1)
    try:
        pending = {
            f: await _capture(files, plant_ids, files.folder / "captures", queue)
            for f, files in stations.items()
        }
        return {f: await _collect(p) for f, p in pending.items()}
    finally:
        await queue.aclose()


def _score_family(
    family: str, files: StationFiles, caps: list[dict], t_cal: float
) -> tuple[dict[str, float], list]:
    from benchmarks import traits_score as score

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


def run_family(
    family: str, work: Path, sizes: TraitsSizes, log: list[str]
) -> tuple[dict[str, float], list]:
    from drivers.sim.timeloop import run as run_loop

    files, t_cal = prepare_station(family, work, sizes, log)
    caps = run_loop(
        capture_plants(files, list(PLANT_IDS[: sizes.plants]), files.folder / "captures"),
        virtual=True,
    )
    return _score_family(family, files, caps, t_cal)


def run_shared(
    families: tuple[str, ...], work: Path, sizes: TraitsSizes, log: list[str]
) -> tuple[dict[str, float], dict[str, list]]:
    """The smoke form's structure: the families in this process one after the other, one
    processing worker for both (:func:`capture_families`); ``<family>_seconds`` is then the
    family's calibration, capture and processing seconds summed (they overlap in wall time)."""
    from drivers.sim.timeloop import run as run_loop

    prepared = {f: prepare_station(f, work, sizes, log) for f in families}
    # the snapshot first: its processing is the longer, so the pushbroom's is the run's tail
    order = sorted(families, key=lambda f: f != "snapshot")
    caps = run_loop(
        capture_families({f: prepared[f][0] for f in order}, list(PLANT_IDS[: sizes.plants])),
        virtual=True,
    )
    figs: dict[str, float] = {}
    scored: dict[str, list] = {}
    for f in families:
        files, t_cal = prepared[f]
        ff, scored[f] = _score_family(f, files, caps[f], t_cal)
        ff[f"{f}_seconds"] = t_cal + sum(
            c["capture_seconds"] + c["processing_seconds"] for c in caps[f]
        )
        figs.update(ff)
    return figs, scored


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


def _run_processes(
    families: tuple[str, ...],
    work: Path,
    sizes: TraitsSizes,
    results: Path,
    figs: dict[str, float],
    scored: dict[str, list],
    log: list[str],
) -> None:
    """The full form's structure: each family in its own process (two cores), each with its own
    processing worker; fills ``figs``, ``scored`` and ``log``."""
    import multiprocessing

    from benchmarks import traits_score as score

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


def run(
    quick: bool = False,
    results_dir: Path | None = None,
    families: tuple[str, ...] = ("pushbroom", "snapshot"),
    smoke: bool = False,
) -> list[Figure]:
    """The families (each in its own process, or the smoke form's one process:
    :attr:`TraitsSizes.shared_process`), figures returned; ``traits.leaves.json``
    (every scored leaf and plant), ``traits.log`` (the CLI calibrations' output) and the two PNGs
    in ``results_dir`` (default benchmarks/results). ``PLANTFUSE_TRAITS_PLANTS`` sets the plant
    count (default :data:`PLANTS`; the smoke form 2)."""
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
        if sizes.shared_process:
            try:
                figs, scored = run_shared(families, work, sizes, log)
            finally:
                (results / "traits.log").write_text("\n".join(log) + "\n")
        else:
            _run_processes(families, work, sizes, results, figs, scored, log)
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
