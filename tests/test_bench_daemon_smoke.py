"""Smoke form of ``python -m benchmarks daemon``'s writer figures: each writer it times writes
a file python-mcap reads back whole, and the --load helpers start and end their processes."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader

from benchmarks import bench_daemon
from plantfuse_station.config import load_station
from plantfuse_station.recordings import schemas


def test_each_timed_writer_writes_a_readable_file(tmp_path):
    cfg = load_station(bench_daemon.CONFIG)
    rng = np.random.default_rng(0)
    lines = [rng.integers(0, 4096, (16, 8), dtype=np.uint16) for _ in range(3)]
    writers = {
        "rec": lambda p: bench_daemon._recorder_mb_s(p, lines, 12, cfg, "lz4"),
        "bare": lambda p: bench_daemon._bare_mb_s(p, lines, 12, "lz4"),
        "py": lambda p: bench_daemon._python_mcap_mb_s(p, lines, 12, "lz4"),
        "fox": lambda p: bench_daemon._foxglove_mb_s(p, lines, 12, "lz4"),
    }
    for name, write in writers.items():
        path = tmp_path / f"{name}.mcap"
        assert write(path) > 0
        with open(path, "rb") as f:
            msgs = [m for _s, _c, m in make_reader(f, validate_crcs=True).iter_messages()]
        assert len(msgs) == 12, name
        np.testing.assert_array_equal(
            schemas.decode_raw_image(schemas.RawImage.FromString(msgs[4].data)), lines[4 % 3]
        )


def test_load_processes_start_and_end():
    procs = bench_daemon._burners(2)
    assert all(p.poll() is None for p in procs)
    bench_daemon._stop(procs)
    assert all(p.returncode is not None for p in procs)
