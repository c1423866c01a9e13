"""End to end, from only what a real station knows (issue 16).

For each station family, on the realistic sim defaults (hidden mounting errors and sensor
imperfections, ``simulation`` section; drivers/sim/truth.py) and again on the ideal sim (figures
with the ``_ideal`` suffix):

1. a fresh station folder (benchmarks/endtoend_station.py) with an empty calibration folder;
2. calibration with the commands a user runs, each in its own process, from sim captures of the
   targets: ``plantfuse calibrate gauge`` (pushbroom, the gauge on the platform),
   ``calibrate spectral`` and ``calibrate white`` where the installed CLI has them (issue 15's
   radiometric calibrations),
   ``calibrate intrinsics --camera snapshot`` and ``calibrate registration --target`` (snapshot:
   the snapshot lens, then the camera pair's pose from the chessboard seen by both cameras),
   ``calibrate reference`` (the hemisphere rig);
3. a white-board capture (pushbroom), the conventional flat-white reference the figures compare
   the correction with;
4. ``Sizes.plants`` generated plants (``simulation.plants: per_id``: each id its own shape,
   biochemistry and noise; drivers/sim/plants.py), each captured by the daemon's capture sequence
   (:func:`plantfuse_station.acquisition.capture.run_capture`) and processed by its processing workers
   (:class:`~plantfuse_station.recordings.processing_queue.ProcessingQueue`, worker processes), as
   ``plantfuse run`` does;
5. the products on disk scored against the truth by benchmarks/endtoend_score.py, the only
   module of this benchmark that reads the truth (tests/test_truth_apart.py checks it).

Timings (``calibration_seconds``, ``capture_seconds`` and ``processing_seconds`` per capture) are
wall clock on the sim (virtual time: the stage's travel is not waited for, rendering is), on a
machine shared with other work: the load is recorded with the run (benchmarks/results/*.run.json).

Running it: ``python -m benchmarks endtoend`` (both families, each in its own process, realistic
then ideal; ``PLANTFUSE_ENDTOEND_PARALLEL=0`` runs them one after the other). One family:
``PLANTFUSE_ENDTOEND_FAMILIES=snapshot python -m benchmarks endtoend`` keeps the other family's
committed figures. ``PLANTFUSE_ENDTOEND_KEEP=/some/dir`` keeps the work folder (stations,
calibrations, captures, products); with ``PLANTFUSE_ENDTOEND_RESUME=1`` as well, a rerun reuses
the calibrations and captures found there and only scores again (after a scorer change).

Sizes (:class:`benchmarks.endtoend_station.Sizes`), reduced to fit 30 minutes on two shared cores
where the figures do not depend on them: 60 bands (10 nm, the red edge and NDVI bands are
there), 4 snapshot views per capture (the multiview figure is a mean over view pairs), 16 target
poses for the snapshot lens and 10 for ``calibrate registration --target``; for ``calibrate
reference`` every 14th of the 70 reference-rig positions and 40 epochs on the pushbroom (each
position is a scan), every 2nd and 80 epochs on the snapshot (the correction figures do depend on
the reference model: on the same captures, 5 positions / 40 epochs gave 71.0 % RMSE reduction,
35 / 80 gave 79.1 %). ``--quick``: 2 plants, every 35th rig position, 20 epochs. ``smoke``: the
realistic stations only, 2 plants (an R2 across plants needs two), 2 views, 8 target views, 6 target poses, every 35th rig
position, 3 epochs; its log and run records stay in the work folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from benchmarks.endtoend_station import ROOT, Sizes, StationFiles, write_station
from benchmarks.figures import ROWS

PLANT_IDS = tuple(f"e2e-plant-{k:02d}" for k in range(1, 13))


def _cli(*args: str, log: list[str]) -> float:
    """Run one ``plantfuse`` command (this checkout's) and return its wall time; raise on failure."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    dt = time.perf_counter() - t0
    log.append(
        f"$ plantfuse {' '.join(args)}  ({dt:.1f} s, exit {proc.returncode})\n{proc.stdout[-2000:]}"
        f"{proc.stderr[-2000:]}"
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"plantfuse {' '.join(args)} failed (exit {proc.returncode}):\n"
            f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    return dt


def _has_subcommand(name: str) -> bool:
    from plantfuse_station.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    cal = sub.choices["calibrate"]
    csub = next(a for a in cal._actions if a.__class__.__name__ == "_SubParsersAction")
    return name in csub.choices


def calibrate(files: StationFiles, sizes: Sizes, log: list[str]) -> dict[str, float]:
    """The station's calibrations, by the user's commands, into the fresh folder."""
    out: dict[str, float] = {}
    cal = str(files.calibration)
    if files.family == "pushbroom":
        out["gauge"] = _cli(
            "calibrate", "gauge", "--config", str(files.gauge), "--out", cal, log=log
        )
        if _has_subcommand("spectral"):
            out["spectral"] = _cli("calibrate", "spectral", "--config", str(files.station), log=log)
        if _has_subcommand(
            "white"
        ):  # the flat field (white PTFE panel), after the spectral calibration
            out["white"] = _cli("calibrate", "white", "--config", str(files.station), log=log)
    else:
        # the snapshot lens first (the registration target's corners are undistorted with it), then
        # the camera pair's pose from the same chessboard seen by both cameras
        out["snapshot_intrinsics"] = _cli(
            "calibrate",
            "intrinsics",
            "--config",
            str(files.station),
            "--camera",
            "snapshot",
            "--views",
            str(sizes.intrinsics_views),
            log=log,
        )
        out["registration"] = _cli(
            "calibrate",
            "registration",
            "--config",
            str(files.station),
            "--target",
            "--views",
            str(sizes.registration_target_poses),
            "--out",
            cal,
            log=log,
        )
    stride, epochs = sizes.reference(files.family)
    out["reference"] = _cli(
        "calibrate",
        "reference",
        "--config",
        str(files.station),
        "--stride",
        str(stride),
        "--epochs",
        str(epochs),
        log=log,
    )
    return out


async def _white_board(station, out_dir: Path) -> np.ndarray:
    """The operator puts a flat white (PTFE) board on the platform at the plants' mid height and
    captures it like a plant: the conventional flat-white reference, DN per (pixel, band)."""
    from drivers.sim.scene import TEFLON, Scene, SceneObject, plane_mesh
    from plantfuse_station.acquisition.capture import run_capture
    from plantfuse_station.recordings.replay import load_capture

    world = station.world
    before = world.scene
    world.set_scene(
        Scene([SceneObject("white_board", *plane_mesh(-400, -400, 700, 700, 100.0), TEFLON)])
    )
    try:
        result, _ = await run_capture(station, "white-board", out_dir, process=False)
    finally:
        world.set_scene(before)
    inputs = load_capture(result.mcap_path)
    if inputs.family == "snapshot":  # the board is uniform: one view's frame serves every view
        return np.asarray(inputs.views[0].spectral.cube, float)
    cube = np.asarray(inputs.cube, float)
    n = len(cube)
    return np.median(cube[n // 4 : 3 * n // 4], axis=0)


async def capture_plants(files: StationFiles, plant_ids: list[str], out_dir: Path) -> dict:
    """Capture and process each plant as the daemon does: one station, one processing queue."""
    from plantfuse_station.acquisition.capture import run_capture
    from plantfuse_station.config import load_station
    from plantfuse_station.recordings.processing_queue import ProcessingQueue
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(files.station)
    station = build_station(cfg)
    queue = ProcessingQueue(cfg.processing.workers)
    out: dict = {"captures": [], "white_dn": None}
    await station.connect()
    try:
        out["white_dn"] = await _white_board(station, out_dir)
        for plant_id in plant_ids:
            t0 = time.perf_counter()
            result, fut = await run_capture(
                station, plant_id, out_dir, queue=queue, wait_processing=False
            )
            t_capture = time.perf_counter() - t0
            if not result.ok or fut is None:
                raise RuntimeError(
                    f"capture of {plant_id} {result.outcome.outcome}: {result.outcome.reason}"
                )
            proc = await fut
            if proc.errors:
                raise RuntimeError(f"processing of {plant_id} failed: {proc.errors}")
            out["captures"].append(
                {
                    "plant_id": plant_id,
                    "mcap": result.mcap_path,
                    "products": proc.products_dir,
                    "capture_seconds": t_capture,
                    "processing_seconds": proc.seconds,
                    "metrics": proc.metrics,
                    "warnings": proc.warnings,
                }
            )
    finally:
        await station.make_safe()
        await station.close()
        await queue.aclose()
    return out


def _station_id(path: Path) -> str:
    import yaml

    return yaml.safe_load(path.read_text())["station_id"]


def run_family(
    family: str, ideal: bool, work: Path, sizes: Sizes, log: list[str]
) -> dict[str, float]:
    from drivers.sim.timeloop import run as run_loop

    from benchmarks import endtoend_score as score

    resume = os.environ.get("PLANTFUSE_ENDTOEND_RESUME") == "1"
    folder = work / (family + ("_ideal" if ideal else ""))
    done_cal, done_cap = folder / "calibration_seconds.json", folder / "captures.json"
    if not (resume and done_cal.exists()):
        files = write_station(family, ideal, work, sizes)
        t0 = time.perf_counter()
        cal_times = calibrate(files, sizes, log)
        done_cal.write_text(json.dumps({"total": time.perf_counter() - t0, **cal_times}))
    files = StationFiles(
        family,
        ideal,
        folder,
        folder / "station.yaml",
        folder / "station.gauge.yaml",
        folder / "station.registration.yaml",
        folder / "calibration" / f"{_station_id(folder / 'station.yaml')}.json",
    )
    cal_times = json.loads(done_cal.read_text())
    t_cal = cal_times.pop("total")
    if not (resume and done_cap.exists()):
        ids = list(PLANT_IDS[: sizes.plants])
        run = run_loop(capture_plants(files, ids, files.folder / "captures"), virtual=True)
        # kept with the captures, so the scorer can be rerun on them (PLANTFUSE_ENDTOEND_RESUME=1)
        np.save(files.folder / "white_dn.npy", run["white_dn"])
        done_cap.write_text(
            json.dumps(
                [
                    {k: (str(v) if isinstance(v, Path) else v) for k, v in c.items()}
                    for c in run["captures"]
                ],
                default=str,
            )
        )
    run = {
        "captures": json.loads(done_cap.read_text()),
        "white_dn": np.load(files.folder / "white_dn.npy"),
    }
    caps = run["captures"]
    figs: dict[str, float] = {
        "calibration_seconds": t_cal,
        **{f"calibration_{k}_seconds": v for k, v in cal_times.items()},
        "capture_seconds": float(np.mean([c["capture_seconds"] for c in caps])),
        "processing_seconds": float(np.mean([c["processing_seconds"] for c in caps])),
    }
    if family == "pushbroom":
        from plantfuse_station.config import load_station

        cfg = load_station(files.station)
        scores = [
            score.score_pushbroom(
                files.station,
                c["plant_id"],
                Path(c["mcap"]),
                Path(c["products"]),
                run["white_dn"],
                float(cfg.devices.line_camera.dark_dn),
            )
            for c in caps
        ]
        figs.update(score.pushbroom_figures(scores))
    else:
        from plantfuse_station.config import load_station

        cfg = load_station(files.station)
        scores = [
            score.score_snapshot(
                files.station,
                c["plant_id"],
                Path(c["mcap"]),
                Path(c["products"]),
                c["metrics"],
                run["white_dn"],
                float(cfg.devices.snapshot_camera.dark_dn),
            )
            for c in caps
        ]
        figs.update(score.snapshot_figures(scores))
    suffix = "_ideal" if ideal else ""
    return {f"{family}_{k}{suffix}": v for k, v in figs.items()}


FAMILIES = ("pushbroom", "snapshot")
# the smoke form runs the realistic stations only: README's ideal-sim figures are not in it
SMOKE_OMITS = tuple(
    k for row in ROWS if row.bench == "endtoend" for k in row.keys if k.endswith("_ideal")
)


def _family_job(
    family: str,
    work: Path,
    sizes: Sizes,
    quick: bool,
    source: tuple[str, bool],
    smoke: bool = False,
) -> None:
    """One family, realistic then ideal, with a run record each; writes
    ``work/<family>.part.json`` (figures, records, log) even when it fails part way."""
    from benchmarks.__main__ import run_record

    figs: dict[str, float] = {}
    records: dict[str, dict] = {}
    log: list[str] = []
    try:
        for ideal in (False,) if smoke else (False, True):
            t0 = time.perf_counter()
            load0 = os.getloadavg()[0]
            figs.update(run_family(family, ideal, work, sizes, log))
            tag = family + ("_ideal" if ideal else "")
            records[tag] = run_record(
                f"endtoend {tag}", quick, load0, time.perf_counter() - t0, source
            )
            print(
                f"  ({tag}: {time.perf_counter() - t0:.0f} s, load {load0:.1f} at its start)",
                flush=True,
            )
    except Exception as e:
        log.append(f"{family} failed: {type(e).__name__}: {e}")
        raise
    finally:
        (Path(work) / f"{family}.part.json").write_text(
            json.dumps({"figures": figs, "records": records, "log": log}, default=float)
        )


def run(
    quick: bool = False, families: tuple[str, ...] | None = None, smoke: bool = False
) -> list[Figure]:
    """Both families; ``PLANTFUSE_ENDTOEND_FAMILIES=pushbroom`` (or snapshot) runs one and keeps
    the other's figures from benchmarks/results/endtoend.json (each family's own run record is in
    endtoend.families.json)."""
    import json

    if smoke:
        sizes = Sizes(
            plants=2,
            snapshot_views=2,
            intrinsics_views=8,
            registration_target_poses=6,
            reference_stride=35,
            reference_epochs=3,
            snapshot_reference_stride=35,
            snapshot_reference_epochs=3,
        )
    elif quick:
        sizes = Sizes(
            plants=2,
            reference_stride=35,
            reference_epochs=20,
            snapshot_reference_stride=35,
            snapshot_reference_epochs=20,
        )
    else:
        sizes = Sizes()
    env = os.environ.get("PLANTFUSE_ENDTOEND_FAMILIES")
    families = families or (tuple(env.split(",")) if env else FAMILIES)
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise ValueError(
            f"PLANTFUSE_ENDTOEND_FAMILIES: unknown families {sorted(unknown)} (known: {FAMILIES})"
        )
    figs: dict[str, float] = {}
    records: dict[str, dict] = {}
    log: list[str] = []
    from benchmarks.__main__ import source_state

    source = source_state()
    keep = os.environ.get("PLANTFUSE_ENDTOEND_KEEP")
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="plantfuse-endtoend-"))
    results = work if smoke else ROOT / "benchmarks" / "results"  # a smoke run's log is no result
    parallel = len(families) > 1 and os.environ.get("PLANTFUSE_ENDTOEND_PARALLEL", "1") == "1"
    try:
        if parallel:  # one process per family (the machine has two cores); each writes its part
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")
            procs = [
                ctx.Process(
                    target=_family_job,
                    args=(f, work, sizes, quick, source, smoke),
                    name=f"endtoend-{f}",
                )
                for f in families
            ]
            for proc in procs:
                proc.start()
            for proc in procs:
                proc.join()
            failed = [f for f, proc in zip(families, procs) if proc.exitcode != 0]
        else:
            failed = []
            for family in families:
                try:
                    _family_job(family, work, sizes, quick, source, smoke)
                except Exception:  # noqa: BLE001 - the other family still runs; reported below
                    failed.append(family)
        for family in families:
            part = work / f"{family}.part.json"
            if part.exists():
                doc = json.loads(part.read_text())
                figs.update(doc["figures"])
                records.update(doc["records"])
                log += doc["log"]
        if failed:
            raise RuntimeError(
                f"endtoend: the {', '.join(failed)} family failed; see "
                f"benchmarks/results/endtoend.{'-'.join(families)}.log and the traceback above"
            )
        results.mkdir(exist_ok=True)
        if (
            set(families) != set(FAMILIES) and not smoke
        ):  # keep the other family's figures and records (read now, at the end)
            if (results / "endtoend.json").exists():
                old = json.loads((results / "endtoend.json").read_text())
                figs.update(
                    {
                        k: v
                        for k, v in old.items()
                        if not k.startswith(tuple(f + "_" for f in families)) and k not in figs
                    }
                )
            if (results / "endtoend.families.json").exists():
                old_records = json.loads((results / "endtoend.families.json").read_text())
                records = {
                    **{k: v for k, v in old_records.items() if k.split("_")[0] not in families},
                    **records,
                }
        (results / "endtoend.families.json").write_text(json.dumps(records, indent=2) + "\n")
    finally:
        results.mkdir(exist_ok=True)
        (results / f"endtoend.{'-'.join(families)}.log").write_text("\n".join(log) + "\n")
        if not keep:
            import shutil

            shutil.rmtree(work, ignore_errors=True)
    figs["sizes_plants"] = float(sizes.plants)
    figs["sizes_pushbroom_bands"] = float(sizes.pushbroom_bands)
    figs["sizes_snapshot_views"] = float(sizes.snapshot_views)
    return [Figure(k, v) for k, v in figs.items()]
