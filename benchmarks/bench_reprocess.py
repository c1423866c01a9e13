"""Reprocessing throughput: captures per minute with 1 and 2 local worker processes.

The benchmark's station (``benchmarks/reprocess_station.yaml``: a quarter of the real line, 32
bands, a 40 mm scan) is calibrated once per run into a temporary folder, through the user's own
commands, before anything is timed (never into the repository's ``calibrations/``):

* the station calibration is the simulator's truth (``tests.sim_truth.truth_calibration``: the
  figure is a throughput, not an accuracy);
* the geometry file from the station file's mounting (``python -m plantfuse_station.geometry``);
* the reference model by ``plantfuse calibrate reference`` (001_..., "ANN modeling"), with the
  rig scanned over a stage range that covers the hemispheres (the station's own 40 mm scan sees
  a slice of them); its wall and CPU time and held-out R2 are reported
  (``reprocess_reference_*``).

A small season of simulated captures (made once per run with ``capture_once``; not timed) is then
reprocessed with ``force=True`` (nothing skipped) through every registered stage of ``fusion,
correction, traits, preview``. The wall time includes starting the worker processes, as a real run
does. The figure that matters is ``reprocess_scaling_ratio_2_to_1_workers`` (ideal 2 on an
otherwise idle 2-core machine; on a shared machine it is bounded by the CPU share the run gets, so
the load average is reported too, and the worker-side CPU seconds per capture show what each extra
worker costs to start).

Memory (not with ``--quick``): one capture with the real camera's full line (782 px x 582 bands)
over a 40 mm scan is reprocessed on one worker (every stage; correction with the shipped
reference model of ``configs/pushbroom.sim.yaml``, ``calibrations/pushbroom-sim-01.reference.json``);
``reprocess_large_extra_rss_ratio_to_cube`` is the worker's peak resident set above an idle
worker's (same imports, no capture), over the raw cube size. Replay memory-maps the cube, so pages
a stage reads count as resident while it runs.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from benchmarks.common import Figure
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "benchmarks" / "reprocess_station.yaml"
LARGE_REFERENCE = ROOT / "calibrations" / "pushbroom-sim-01.reference.json"
STAGE_CANDIDATES = ("fusion", "correction", "traits", "preview")


# the reference rig's hemispheres (100 mm) sit around platform y = 120 mm; a scan from 60 to 190 mm
# sees all of them (the station's own 95-135 mm scan sees a 40 mm slice)
REFERENCE_SCAN_MM = (60.0, 190.0)


@dataclass(frozen=True)
class BenchStation:
    """The benchmark's station, calibrated in a temporary folder."""

    config: Path  # the station file the season is captured with
    calibration: Path  # station calibration (the simulator's truth)
    reference_model: Path  # trained by ``plantfuse calibrate reference``
    figures: list[Figure]


def _cli(args: list[str], what: str) -> tuple[str, float, float]:
    """Run ``args`` (a user's command) in a child process; its stdout, wall and CPU seconds."""
    t0 = time.perf_counter()
    c0 = os.times()
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True)
    c1 = os.times()
    if proc.returncode != 0:
        raise RuntimeError(
            f"{what} failed (exit {proc.returncode}): {' '.join(args)}\n"
            f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        )
    cpu = (c1.children_user + c1.children_system) - (c0.children_user + c0.children_system)
    return proc.stdout, time.perf_counter() - t0, cpu


def calibrate_station(root: Path, stride: int, epochs: int) -> BenchStation:
    """Calibrate the benchmark's station into ``root/calibrations`` (see the module's docstring):
    the truth calibration, the geometry file and the reference model, through the CLI."""
    from tests.sim_truth import truth_calibration

    cal_dir = root / "calibrations"
    cal_dir.mkdir(parents=True)
    data = yaml.safe_load(CONFIG.read_text())
    station_id = data["station_id"]
    cal = cal_dir / f"{station_id}.json"
    data.setdefault("processing", {})["calibration"] = str(cal)
    station = root / "station" / CONFIG.name
    station.parent.mkdir(parents=True)
    station.write_text(yaml.safe_dump(data, sort_keys=False))
    # the same station, its stage scanning the whole reference rig
    rig = dict(data, capture={**data["capture"]})
    rig["capture"]["scan_start_mm"], rig["capture"]["scan_end_mm"] = REFERENCE_SCAN_MM
    rig_station = root / "station" / f"{CONFIG.stem}.reference-rig.yaml"
    rig_station.write_text(yaml.safe_dump(rig, sort_keys=False))
    truth_calibration(load_station(station)).save(cal)
    geo = cal_dir / f"{station_id}.geometry.yaml"
    _cli(
        [sys.executable, "-m", "plantfuse_station.geometry", str(station), "--out", str(geo)],
        "geometry",
    )
    ref = cal_dir / f"{station_id}.reference.json"
    cmd = [sys.executable, "-m", "plantfuse_station.cli", "calibrate", "reference"]
    cmd += ["--config", str(rig_station), "--out", str(ref), "--stride", str(stride)]
    cmd += ["--epochs", str(epochs), "--seed", "0"]
    out, wall, cpu = _cli(cmd, "plantfuse calibrate reference")
    summary = json.loads(out.strip().splitlines()[-1])
    samples = re.search(r"captured (\d+) reference samples at (\d+) rig positions", out)
    if samples is None:
        raise RuntimeError(f"plantfuse calibrate reference: no sample count in its output:\n{out}")
    return BenchStation(
        station,
        cal,
        ref,
        [
            Figure("reprocess_reference_rig_positions", int(samples.group(2))),
            Figure("reprocess_reference_samples", int(samples.group(1))),
            Figure("reprocess_reference_test_r2_mean", float(summary["test_r2_mean"])),
            Figure("reprocess_reference_calibration_seconds", wall, "s"),
            Figure("reprocess_reference_calibration_cpu_seconds", cpu, "s"),
        ],
    )


def make_season(station: Path, root: Path, n: int) -> list[Path]:
    """``n`` captures of ``station`` (plant seeds 100, 101, ...) in ``root/captures``."""
    from plantfuse_station.acquisition.capture import capture_once

    cfg = load_station(station)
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
    return captures


def idle_worker_rss_mb() -> float:
    """Peak RSS of a fresh process that imports what a reprocess worker imports."""
    import subprocess
    import sys

    code = (
        "from plantfuse_station.recordings import reprocess, replay; "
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
        root / "large",
        root / "out-large",
        stages=stages,
        calibration=cal,
        reference_model=LARGE_REFERENCE,
        workers=1,
        force=True,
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
        Figure("reprocess_large_cpu_seconds", r.cpu_seconds, "s"),
        Figure("reprocess_large_worker_peak_rss_mb", r.peak_rss_mb, "MB"),
        Figure("reprocess_idle_worker_rss_mb", idle, "MB"),
        Figure("reprocess_large_extra_rss_ratio_to_cube", (r.peak_rss_mb - idle) / cube_mb, "x"),
    ]


def _cpu_now() -> float:
    """CPU seconds of this process and its waited-for children (the reprocess workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 captures, a reference model from 4 rig positions and 20 epochs, no memory run
    but the idle worker's RSS;
    ``quick``: 4 captures, 10 rig positions; full: 16 captures, 35 rig positions (every other one)."""
    from plantfuse_station.stages.pipeline import available_stages
    from plantfuse_station.recordings.reprocess import reprocess

    n = 2 if smoke else 4 if quick else 16
    stride, epochs = (23, 20) if smoke else (7, 200) if quick else (2, 400)
    quick = quick or smoke
    registry = available_stages()
    stages = [s for s in STAGE_CANDIDATES if s in registry]
    root = Path(tempfile.mkdtemp(prefix="bench-reprocess-"))
    try:
        bench = calibrate_station(root, stride, epochs)
        captures = make_season(bench.config, root, n)
        mb = sum(c.stat().st_size for c in captures) / 1e6
        figures = [
            Figure("reprocess_captures", n),
            Figure("reprocess_stages_count", len(stages)),
            Figure("reprocess_capture_file_mb", mb / n, "MB"),
            *bench.figures,
        ]
        rates = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            c0 = _cpu_now()
            report = reprocess(
                root / "captures",
                root / f"out{workers}",
                stages=stages,
                calibration=bench.calibration,
                reference_model=bench.reference_model,
                workers=workers,
                force=True,
            )
            seconds = time.perf_counter() - t0
            cpu_run = _cpu_now() - c0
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
            figures.append(Figure(f"reprocess_seconds_{workers}_workers", seconds, "s"))
            # the run's CPU time beside its wall time (this process and the workers it waited for)
            figures.append(Figure(f"reprocess_cpu_seconds_{workers}_workers", cpu_run, "s"))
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
        else:  # the idle worker's imports still checked (a subprocess, ~3 s)
            figures.append(Figure("reprocess_idle_worker_rss_mb", idle_worker_rss_mb(), "MB"))
        figures.append(
            Figure("reprocess_load_average_1min", os.getloadavg()[0])
        )  # a shared machine: context
        return figures
    finally:
        shutil.rmtree(root, ignore_errors=True)
