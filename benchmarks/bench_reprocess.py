"""Reprocessing throughput: captures per minute with 1 and 2 local worker processes.

A small season of simulated captures (``benchmarks/reprocess_station.yaml``, made once per run
with ``capture_once``; not timed) is reprocessed with ``force=True`` (nothing skipped) through
every registered stage of ``fusion, correction, traits, preview``, with the sim-truth calibration.
The wall time includes starting the worker processes, as a real run does. The figure that matters
is ``reprocess_scaling_ratio_2_to_1_workers`` (ideal 2 on an otherwise idle 2-core machine; on a
shared machine it is bounded by the CPU share the run gets, so the load average is reported too,
and the worker-side CPU seconds per capture show what each extra worker costs to start).

Memory (not with ``--quick``): one capture with the real camera's full line (782 px x 582 bands)
over a 40 mm scan is reprocessed on one worker; ``reprocess_large_extra_rss_ratio_to_cube`` is the
worker's peak resident set above an idle worker's (same imports, no capture), over the raw cube
size. Replay memory-maps the cube, so pages a stage reads count as resident while it runs.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.common import Figure
from plantfuse_station.config import load_station

CONFIG = Path(__file__).resolve().parent / "reprocess_station.yaml"
STAGE_CANDIDATES = ("fusion", "correction", "traits", "preview")


def make_season(root: Path, n: int) -> tuple[list[Path], Path]:
    from plantfuse_station.acquisition.capture import capture_once
    from tests.sim_truth import truth_calibration

    cfg = load_station(CONFIG)
    captures = []
    for k in range(n):
        sim = cfg.simulation.model_copy(update={"seed": 100 + k})
        res = capture_once(
            cfg.model_copy(update={"simulation": sim}),
            f"bench-{k:03d}",
            root / "captures",
            process=False,
            virtual=True,
        )
        captures.append(Path(res.mcap_path))
    cal = root / "calibration.json"
    truth_calibration(cfg).save(cal)
    return captures, cal


def idle_worker_rss_mb() -> float:
    """Peak RSS of a fresh process that imports what a reprocess worker imports."""
    import subprocess
    import sys

    code = (
        "from plantfuse_station import reprocess, replay; "
        "from plantfuse_station.stages.pipeline import available_stages; available_stages(); "
        "print(reprocess.peak_rss_mb())"
    )
    root = Path(__file__).resolve().parents[1]
    return float(
        subprocess.run(
            [sys.executable, "-c", code], cwd=root, check=True, capture_output=True, text=True
        ).stdout.split()[-1]
    )


def large_capture_memory(root: Path, stages: list[str]) -> list[Figure]:
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.recordings.reprocess import reprocess

    cfg = load_station(Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml")
    plan = cfg.capture.model_copy(update={"scan_end_mm": cfg.capture.scan_start_mm + 40.0})
    cfg = cfg.model_copy(
        update={
            "capture": plan,
            "processing": cfg.processing.model_copy(update={"calibration": None}),
        }
    )
    res = capture_once(cfg, "bench-large", root / "large", process=False, virtual=True)
    lc = cfg.devices.line_camera
    from tests.sim_truth import truth_calibration

    cal = truth_calibration(cfg).save(root / "calibration-large.json")
    report = reprocess(
        root / "large", root / "out-large", stages=stages, calibration=cal, workers=1, force=True
    )
    r = report.results[0]
    if r.outcome != "done":
        raise RuntimeError(f"large capture not done: {r.reason}")
    from plantfuse_station.recordings import schemas
    from plantfuse_station.recordings.replay import scan_capture

    lines = scan_capture(res.mcap_path).counts.get(schemas.TOPIC_LINE, 0)
    cube_mb = lines * lc.pixels * lc.bands.count * 2 / 1e6 if lines else float("nan")
    idle = idle_worker_rss_mb()
    return [
        Figure("reprocess_large_cube_mb", cube_mb, "MB"),
        Figure("reprocess_large_file_mb", Path(res.mcap_path).stat().st_size / 1e6, "MB"),
        Figure("reprocess_large_seconds", r.seconds, "s"),
        Figure("reprocess_large_worker_peak_rss_mb", r.peak_rss_mb, "MB"),
        Figure("reprocess_idle_worker_rss_mb", idle, "MB"),
        Figure("reprocess_large_extra_rss_ratio_to_cube", (r.peak_rss_mb - idle) / cube_mb, "x"),
    ]


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 captures, no memory run."""
    from plantfuse_station.stages.pipeline import available_stages
    from plantfuse_station.recordings.reprocess import reprocess

    n = 2 if smoke else 4 if quick else 16
    quick = quick or smoke
    registry = available_stages()
    stages = [s for s in STAGE_CANDIDATES if s in registry]
    if "correction" in stages:  # fail before the season is made, not after each capture's stages
        from plantfuse_station.geometry import reference_model_path

        ref = reference_model_path(load_station(CONFIG))
        if not ref.exists():
            raise RuntimeError(
                f"{CONFIG.name}: the correction stage needs the station's reference model, "
                f"{ref}: no such file (plantfuse calibrate reference)"
            )
    root = Path(tempfile.mkdtemp(prefix="bench-reprocess-"))
    try:
        captures, cal = make_season(root, n)
        mb = sum(c.stat().st_size for c in captures) / 1e6
        figures = [
            Figure("reprocess_captures", n),
            Figure("reprocess_stages_count", len(stages)),
            Figure("reprocess_capture_file_mb", mb / n, "MB"),
        ]
        rates = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            report = reprocess(
                root / "captures",
                root / f"out{workers}",
                stages=stages,
                calibration=cal,
                workers=workers,
                force=True,
            )
            seconds = time.perf_counter() - t0
            failed = [r for r in report.results if r.outcome != "done"]
            if failed:
                raise RuntimeError(
                    f"{len(failed)} capture(s) not done: {failed[0].capture}: {failed[0].reason}"
                )
            rates[workers] = n / seconds * 60
            figures.append(
                Figure(
                    f"reprocess_captures_per_min_{workers}_workers", rates[workers], "captures/min"
                )
            )
            per_capture = sorted(r.seconds for r in report.results)
            figures.append(
                Figure(f"reprocess_task_seconds_median_{workers}_workers", per_capture[n // 2], "s")
            )
            # CPU per capture (worker side, first job of each worker included): what the wall-clock
            # scaling cannot show on a machine shared with other work
            cpu = sum(r.cpu_seconds for r in report.results) / n
            figures.append(Figure(f"reprocess_task_cpu_seconds_mean_{workers}_workers", cpu, "s"))
        figures.append(Figure("reprocess_scaling_ratio_2_to_1_workers", rates[2] / rates[1], "x"))
        figures.append(Figure("reprocess_cpus_available", len(os.sched_getaffinity(0))))
        if not quick:
            figures += large_capture_memory(root, stages)
        figures.append(
            Figure("reprocess_load_average_1min", os.getloadavg()[0])
        )  # a shared machine: context
        return figures
    finally:
        shutil.rmtree(root, ignore_errors=True)
