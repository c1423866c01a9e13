"""Recorder and message layouts: lossless round trips, back-pressure, crash recovery."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics
from plantfuse_station.recordings import schemas
from plantfuse_station.acquisition.recorder import Recorder, capture_file_name
from plantfuse_station.recordings.replay import CaptureFileError, iter_messages, scan_capture

ROOT = Path(__file__).resolve().parents[1]


def test_raw_image_round_trips():
    rng = np.random.default_rng(1)
    line = rng.integers(0, 4096, (37, 11), dtype=np.uint16)
    depth = rng.normal(700, 5, (9, 13)).astype(np.float32)
    depth[2, 3] = np.nan
    color = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    for arr, enc in ((line, "mono16"), (depth, "32FC1"), (color, "rgb8")):
        msg = schemas.RawImage.FromString(schemas.raw_image(arr, enc, 123, "f").SerializeToString())
        back = schemas.decode_raw_image(msg)
        np.testing.assert_array_equal(back, arr)
        assert back.dtype == arr.dtype and schemas.stamp_ns(msg.timestamp) == 123
    cube = rng.integers(0, 1024, (6, 8, 25), dtype=np.uint16)
    msg = schemas.snapshot_image(cube, 5)
    assert (msg.width, msg.height) == (8, 6 * 25)
    np.testing.assert_array_equal(
        schemas.decode_raw_image(msg)[6 * 3 : 6 * 4], cube[:, :, 3]
    )  # band-sequential
    np.testing.assert_array_equal(schemas.decode_snapshot(msg, 25), cube)
    with pytest.raises(schemas.SchemaError, match="not a multiple of 7 bands"):
        schemas.decode_snapshot(msg, 7)


def test_bad_raw_image_is_refused_with_its_sizes():
    msg = schemas.raw_image(np.zeros((4, 4), np.uint16), "mono16", 0, "f")
    msg.data = msg.data[:-2]
    with pytest.raises(
        schemas.SchemaError, match="4x4 mono16 with step 8 does not match its 30 data bytes"
    ):
        schemas.decode_raw_image(msg, "here")


def test_calibration_and_poses_round_trip():
    intr = PinholeIntrinsics(64, 48, 50.0, 51.0, 31.5, 23.0)
    assert schemas.decode_camera_calibration(schemas.camera_calibration(intr, 0, "d")) == intr
    assert schemas.stage_position_of(schemas.stage_transform(123.456, 0)) == pytest.approx(123.456)
    assert schemas.holder_angle_of(schemas.holder_transform(72.0, 0, (0, 0, 0))) == pytest.approx(
        72.0
    )


def test_file_name_is_station_plant_utc():
    assert (
        capture_file_name("st-1", "bench A/03", 1_700_000_000 * 10**9)
        == "st-1_bench-A-03_20231114T221320Z.mcap"
    )
    # a stamp on the simulator's virtual clock says so (issue 14, item 6)
    assert (
        capture_file_name("st-1", "p", 1_700_000_000 * 10**9, simulated=True)
        == "st-1_p_20231114T221320Z-sim.mcap"
    )


def test_small_queue_blocks_but_loses_nothing(tmp_path):
    rec = Recorder(tmp_path / "a.mcap", queue_messages=8, flush_interval_s=0.05, fsync=False).open()
    rng = np.random.default_rng(0)
    lines = [rng.integers(0, 4096, (64, 32), dtype=np.uint16) for _ in range(300)]
    for k, a in enumerate(lines):
        rec.image(schemas.TOPIC_LINE, a, "mono16", k, k, "line_camera", k)
    rec.json(schemas.TOPIC_EVENTS, {"event": "x"}, 1000)
    rec.close()
    assert rec.stats.messages == 301
    got = [
        (m.sequence, schemas.decode_raw_image(schemas.RawImage.FromString(m.data)))
        for _, m in iter_messages(tmp_path / "a.mcap", {schemas.TOPIC_LINE})
    ]
    assert [s for s, _ in got] == list(range(300))
    for (_, a), b in zip(got, lines):
        np.testing.assert_array_equal(a, b)


def test_crashed_recording_is_readable_up_to_last_flush(tmp_path):
    """A writer process killed without closing the file: everything flushed before the kill
    reads back (the file has no summary or footer, the last chunk may be torn)."""
    path = tmp_path / "crash.mcap"
    script = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np
        from plantfuse_station.acquisition.recorder import Recorder
        from plantfuse_station.recordings import schemas
        rec = Recorder({str(path)!r}, flush_interval_s=0.1, fsync=True).open()
        a = np.full((64, 32), 7, np.uint16)
        for k in range(40):
            rec.image(schemas.TOPIC_LINE, a, "mono16", k, k, "line_camera", k)
        time.sleep(0.5)                      # >= one flush interval: 40 lines on disk
        for k in range(40, 60):
            rec.image(schemas.TOPIC_LINE, a, "mono16", k, k, "line_camera", k)
        os._exit(9)                          # crash: no close, no footer
    """)
    subprocess.run([sys.executable, "-c", script], check=False, timeout=60)
    lg = scan_capture(path)
    assert not lg.complete and lg.truncated
    assert 40 <= lg.counts[schemas.TOPIC_LINE] <= 60
    # tear the file in the middle of its last record too
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[:-7])
    lg2 = scan_capture(torn)
    assert lg2.truncated and lg2.counts.get(schemas.TOPIC_LINE, 0) >= 40 - 1


def test_not_an_mcap_file_is_named(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap at all")
    with pytest.raises(CaptureFileError, match="not an MCAP file"):
        scan_capture(p)


def test_flushes_on_interval(tmp_path):
    rec = Recorder(tmp_path / "f.mcap", flush_interval_s=0.05, fsync=False).open()
    rec.json(schemas.TOPIC_EVENTS, {"event": "a"}, 1)
    time.sleep(0.2)
    size_mid = (tmp_path / "f.mcap").stat().st_size
    rec.close()
    assert rec.stats.flushes >= 1 and size_mid > 100  # the message was on disk before close
