"""The recorder's MCAP writer (ChunkedWriter): what python-mcap's readers and the salvage reader
see in its files, its CRCs, and a killed writer's file through ``recover``."""

from __future__ import annotations

import io
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from plantfuse_station.acquisition.mcap_writer import ChunkedWriter, McapWriteError
from plantfuse_station.acquisition.recorder import Recorder
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.recover import recover
from plantfuse_station.recordings.salvage import scan

ROOT = Path(__file__).resolve().parents[1]


def _record(
    path: Path, compression: str, rng: np.random.Generator
) -> tuple[list[np.ndarray], np.ndarray]:
    """Lines with sequence = 1000 + index and a device clock 93 ns before the host's, a snapshot
    cube, JSON, metadata and an attachment between chunks (small chunks, frequent flushes)."""
    rec = Recorder(path, compression=compression, chunk_size=1 << 15, flush_interval_s=0.01).open()
    lines = [rng.integers(0, 4096, (50, 40), dtype=np.uint16) for _ in range(60)]
    for k, a in enumerate(lines):
        rec.image(schemas.TOPIC_LINE, a, "mono16", 1_000 + k, 1_093 + k, "line_camera", 1000 + k)
        if k == 20:
            rec.metadata("station", {"id": "st-1", "bands": 40})
            rec.attachment("calibration.json", "application/json", b'{"a": 1}', 1_050)
        if k % 15 == 0:
            time.sleep(0.03)  # let a flush interval pass
    cube = rng.integers(0, 1024, (4, 5, 3), dtype=np.uint16)
    rec.snapshot(schemas.TOPIC_SNAPSHOT, cube, 2_000, 2_001, sequence=7)
    rec.json(schemas.TOPIC_EVENTS, {"event": "done"}, 3_000)
    rec.close()
    return lines, cube


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_round_trip_through_python_mcap_with_crcs(tmp_path, compression):
    path = tmp_path / f"{compression}.mcap"
    lines, cube = _record(path, compression, np.random.default_rng(3))
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "plantfuse"
        got = [
            (m.sequence, m.log_time, m.publish_time, m.data)
            for _s, _c, m in reader.iter_messages(topics=[schemas.TOPIC_LINE])
        ]
        assert [g[0] for g in got] == [1000 + k for k in range(60)]
        assert all(pub == log - 93 for _s, log, pub, _d in got)
        for (_s, _l, _p, data), a in zip(got, lines, strict=True):
            np.testing.assert_array_equal(
                schemas.decode_raw_image(schemas.RawImage.FromString(data)), a
            )
        [(_s, _c, snap)] = list(reader.iter_messages(topics=[schemas.TOPIC_SNAPSHOT]))
        assert snap.sequence == 7 and snap.publish_time == 2_000
        np.testing.assert_array_equal(
            schemas.decode_snapshot(schemas.RawImage.FromString(snap.data), 3), cube
        )
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        st = summary.statistics
        assert st.message_count == 62 and st.metadata_count == 1 and st.attachment_count == 1
        assert st.chunk_count == len(summary.chunk_indexes) > 3  # flushed and size-closed chunks
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("station", {"id": "st-1", "bands": "40"})
        ]
        [att] = list(reader.iter_attachments())
        assert (att.name, att.media_type, att.data) == (
            "calibration.json",
            "application/json",
            b'{"a": 1}',
        )
    # every record, the chunks' CRCs checked, through the stream reader too
    with open(path, "rb") as f:
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 62
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    rep = scan(path)
    assert rep.clean and rep.messages[schemas.TOPIC_LINE] == 60, rep.describe()


def test_a_flipped_byte_fails_the_chunk_crc(tmp_path):
    path = tmp_path / "a.mcap"
    _record(path, "none", np.random.default_rng(4))
    data = bytearray(path.read_bytes())
    first = next(
        r
        for r in StreamReader(io.BytesIO(bytes(data)), emit_chunks=True).records
        if isinstance(r, Chunk)
    )
    at = bytes(data).index(first.data[100:140]) + 5  # inside the first chunk's records
    data[at] ^= 0x40
    with pytest.raises(CRCValidationError):
        list(StreamReader(io.BytesIO(bytes(data)), validate_crcs=True).records)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = scan(bad)
    assert [d.kind for d in rep.chunks_dropped] == ["crc_mismatch"]


def test_same_content_as_python_mcap_writer():
    """The same calls through python-mcap's Writer and ours read back as the same records."""

    def feed(w) -> None:
        w.start(profile="p", library="l")
        s = w.register_schema("s", "jsonschema", b"{}")
        a = w.register_channel("/a", "json", s)
        b = w.register_channel("/b", "json", s, {"k": "v"})
        for k in range(200):
            w.add_message(a if k % 3 else b, 10 * k, b'{"k": %d}' % k, 5 * k, k)
            if k == 100:
                w.add_metadata("m", {"x": "1"})
        w.add_attachment(1, 2, "f.bin", "application/octet-stream", b"\x00\x01")
        w.finish()

    def read(buf: bytes) -> tuple:
        r = make_reader(io.BytesIO(buf), validate_crcs=True)
        msgs = [
            (c.topic, c.metadata, m.sequence, m.log_time, m.publish_time, m.data)
            for _s, c, m in r.iter_messages()
        ]
        st = r.get_summary().statistics
        return (
            msgs,
            [(m.name, m.metadata) for m in r.iter_metadata()],
            [(a.name, a.data, a.create_time, a.log_time) for a in r.iter_attachments()],
            (
                st.message_count,
                st.channel_count,
                st.schema_count,
                dict(st.channel_message_counts),
                st.message_start_time,
                st.message_end_time,
            ),
        )

    theirs, ours = io.BytesIO(), io.BytesIO()
    feed(Writer(theirs, chunk_size=512, compression=CompressionType.LZ4))
    feed(ChunkedWriter(ours, chunk_size=512, compression="lz4"))
    assert read(ours.getvalue()) == read(theirs.getvalue())


def test_raw_image_parts_parse_as_raw_image():
    rng = np.random.default_rng(5)
    for arr, enc in (
        (rng.integers(0, 4096, (7, 9), dtype=np.uint16), "mono16"),
        (rng.normal(size=(3, 4)).astype(np.float32), "32FC1"),
        (rng.integers(0, 256, (2, 3, 3), dtype=np.uint8), "rgb8"),
    ):
        head, view = schemas.raw_image_parts(arr, enc, 1_234_567_890_123, "f")
        assert view.nbytes == arr.nbytes
        assert schemas.RawImage.FromString(head + bytes(view)) == schemas.raw_image(
            arr, enc, 1_234_567_890_123, "f"
        )
    with pytest.raises(schemas.SchemaError, match="needs shape"):
        schemas.raw_image_parts(np.zeros(3, np.uint16), "mono16", 0, "f")


def test_bad_use_is_named():
    w = ChunkedWriter(io.BytesIO())
    with pytest.raises(McapWriteError, match="channel id 3"):
        w.add_message(3, 0, b"", 0)
    with pytest.raises(McapWriteError, match="schema id 9"):
        w.register_channel("/x", "json", 9)
    with pytest.raises(ValueError, match="compression 'gzip'"):
        ChunkedWriter(io.BytesIO(), compression="gzip")


def test_killed_writer_is_recovered(tmp_path):
    """SIGKILL-like exit after some flushes: ``recover`` writes a whole file, python-mcap reads
    it with its CRCs, and it holds every line flushed before the kill, in order."""
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np
        from plantfuse_station.acquisition.recorder import Recorder
        from plantfuse_station.recordings import schemas
        rec = Recorder({str(path)!r}, compression="lz4", flush_interval_s=0.05, fsync=True).open()
        rng = np.random.default_rng(6)
        for k in range(50):
            rec.image(schemas.TOPIC_LINE, rng.integers(0, 4096, (64, 32), dtype=np.uint16), "mono16", k, k,
                      "line_camera", k)
        rec.metadata("station", {{"id": "st-1"}})
        time.sleep(0.4)                      # several flush intervals: all 50 lines in the file
        for k in range(50, 70):
            rec.image(schemas.TOPIC_LINE, np.zeros((64, 32), np.uint16), "mono16", k, k, "line_camera", k)
        os._exit(9)
    """)
    subprocess.run([sys.executable, "-c", script], check=False, timeout=60)
    rep = scan(path)
    assert not rep.complete
    res = recover(path)
    with open(res.output, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        seqs = [m.sequence for _s, _c, m in reader.iter_messages(topics=[schemas.TOPIC_LINE])]
        assert [m.name for m in reader.iter_metadata()][:1] == ["station"]
    assert seqs[:50] == list(range(50)) and seqs == list(range(len(seqs)))
    rng = np.random.default_rng(6)
    first = rng.integers(0, 4096, (64, 32), dtype=np.uint16)
    with open(res.output, "rb") as f:
        _s, _c, m = next(make_reader(f).iter_messages(topics=[schemas.TOPIC_LINE]))
    np.testing.assert_array_equal(
        schemas.decode_raw_image(schemas.RawImage.FromString(m.data)), first
    )
