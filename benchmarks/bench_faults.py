"""Fault tolerance (issue 8): a long soak with random faults, SIGKILL recovery, salvage speed.

* ``soak_*``: the daemon on virtual time for 200 scheduled captures (``--quick``: 50) on the
  small faults station, a random fault from ``tests/fakes/soak.py:FAULTS`` before most of them
  (:func:`tests.fakes.soak.run_soak`). ``soak_lines_lost`` (lines the recorder had flushed
  that cannot be read back) and ``soak_lamps_left_on`` must be 0.
* ``soak_serial_*``: the same with the stage on the serial line (real Zaber driver, simulated
  controller, :class:`tests.fakes.serial.SerialTap` between them) and byte-level faults added.
* ``sigkill_recovery_ratio``: a real-time capture in a child process is SIGKILLed mid-scan at
  several points; lines readable / lines flushed before the kill, the minimum over the kills
  (:func:`tests.fakes.kill.kill_mid_scan`). Must be 1.0.
* ``salvage_speed_ratio``: MB/s of the salvage reader over a truncated recording versus
  python-mcap's own ``StreamReader`` over the intact file, measured in the same run.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.common import Figure, best_of, cpu_seconds

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "tests" / "configs" / "faults_pushbroom.yaml"
KILL_CFG = ROOT / "tests" / "configs" / "faults_kill.yaml"
SERIAL_CFG = ROOT / "tests" / "configs" / "faults_serial.yaml"


def _soak(captures: int, tmp: Path, serial: bool = False) -> list[Figure]:
    from tests.fakes.soak import run_soak

    quiet = logging.getLogger("plantfuse_station")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # every injected fault logs its traceback
    t0, c0 = time.perf_counter(), cpu_seconds()
    try:
        s = run_soak(
            SERIAL_CFG if serial else CFG,
            tmp / ("soak_serial" if serial else "soak"),
            captures=captures,
            seed=2026,
            serial=serial,
        )
    finally:
        quiet.setLevel(level)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    print(s.summary())
    disk = [c for c in s.captures if c.fault == "disk fills up"]
    if serial:
        return [
            Figure("soak_serial_captures", len(s.captures)),
            Figure("soak_serial_completed", s.completed),
            Figure("soak_serial_faulted", s.faulted),
            Figure("soak_serial_recovered", s.recovered),
            Figure("soak_serial_lines_lost", s.lines_lost, "lines"),
            Figure("soak_serial_lamps_left_on", s.lamps_left_on),
            Figure("soak_serial_stage_left_moving", s.stage_left_moving),
            Figure("soak_serial_wall_s_per_capture", wall / max(1, len(s.captures)), "s"),
            Figure("soak_serial_cpu_s_per_capture", cpu / max(1, len(s.captures)), "s"),
        ]
    return [
        Figure("soak_captures", len(s.captures)),
        Figure("soak_completed", s.completed),
        Figure("soak_faulted", s.faulted),
        Figure("soak_recovered", s.recovered),
        Figure("soak_lines_lost", s.lines_lost, "lines"),
        Figure("soak_lamps_left_on", s.lamps_left_on),
        Figure("soak_stage_left_moving", s.stage_left_moving),
        Figure(
            "soak_disk_full_lines_flushed_mean",
            sum(c.lines_flushed for c in disk) / max(1, len(disk)),
            "lines",
        ),
        Figure("soak_virtual_hours", s.virtual_s / 3600, "h"),
        Figure("soak_wall_s_per_capture", wall / max(1, len(s.captures)), "s"),
        Figure("soak_cpu_s_per_capture", cpu / max(1, len(s.captures)), "s"),
    ]


def _kills(n: int, tmp: Path) -> list[Figure]:
    from tests.fakes.kill import kill_mid_scan

    ratios, flushed, extra = [], [], []
    for k in range(n):
        r = kill_mid_scan(
            KILL_CFG, tmp / f"kill{k}", kill_after_lines=5 + 12 * k, delay_s=0.007 * (k + 1)
        )
        print(
            f"kill {k}: flushed {r.flushed_lines} lines in {r.flushes} flushes, readable {r.readable_lines}, "
            f"file {'complete' if r.report.complete else 'truncated at ' + str(r.report.truncated_at)}"
        )
        ratios.append(r.ratio)
        flushed.append(r.flushed_lines)
        extra.append(r.readable_lines - r.flushed_lines)
    return [
        Figure("sigkill_recovery_ratio", min(ratios)),
        Figure("sigkill_kills", n),
        Figure("sigkill_lines_flushed_mean", sum(flushed) / n, "lines"),
        Figure("sigkill_lines_beyond_last_flush_mean", sum(extra) / n, "lines"),
    ]


def _salvage_speed(tmp: Path, quick: bool, lines: int | None = None) -> list[Figure]:
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType

    from plantfuse_station.recordings.salvage import scan
    from tests.fakes.mcap_damage import write_sample

    intact = tmp / "big.mcap"
    write_sample(
        intact,
        lines=lines or (3000 if quick else 20000),
        compression=CompressionType.LZ4,
        chunk_size=1 << 20,
        flush_every=200,
    )
    data = intact.read_bytes()
    cut = tmp / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.9)])
    mb = len(data) / 1e6

    def stock() -> None:
        with open(intact, "rb") as f:
            for _ in StreamReader(f).records:
                pass

    t_stock = best_of(stock, 2)
    t_salvage = best_of(lambda: scan(cut), 2)
    return [
        Figure("stock_stream_reader_mb_s", mb / t_stock, "MB/s"),
        Figure("salvage_truncated_mb_s", 0.9 * mb / t_salvage, "MB/s"),
        Figure("salvage_speed_ratio", (0.9 * mb / t_salvage) / (mb / t_stock), "x"),
    ]


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 6 + 4 soak captures, one kill, a 500-line file to salvage."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_faults_"))
    try:
        figs = _soak(6 if smoke else 50 if quick else 200, tmp)
        figs += _soak(4 if smoke else 19 if quick else 76, tmp, serial=True)
        figs += _kills(1 if smoke else 2 if quick else 5, tmp)
        figs += _salvage_speed(tmp, quick, 500 if smoke else None)
        return figs
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
