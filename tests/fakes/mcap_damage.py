"""Damage MCAP files the way a card or a crash does, and know the truth of what was in them."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass

from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.records import Chunk, Message
from mcap.writer import CompressionType, Writer


@dataclass(frozen=True)
class ChunkSpan:
    offset: int  # first byte of the chunk record (its opcode)
    end: int  # one past its last byte
    messages: tuple[tuple[int, int], ...]  # (channel id, sequence) of each message inside


def chunk_layout(data: bytes) -> list[ChunkSpan]:
    """Where every chunk of an intact file is and which messages it holds (via python-mcap's
    own stream reader, independent of the salvage code under test)."""
    stream = io.BytesIO(data)
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
    spans = []
    pos = 8
    for rec in reader.records:
        end = stream.tell()
        if isinstance(rec, Chunk):
            msgs = tuple(
                (r.channel_id, r.sequence) for r in breakup_chunk(rec) if isinstance(r, Message)
            )
            spans.append(ChunkSpan(pos, end, msgs))
        pos = end
    return spans


def write_sample(
    path: str | os.PathLike,
    *,
    lines: int = 300,
    compression: CompressionType = CompressionType.ZSTD,
    chunk_size: int = 16_000,
    chunked: bool = True,
    flush_every: int = 40,
    seed: int = 0,
    attachment: bool = True,
) -> dict[tuple[str, int], bytes]:
    """A small recording shaped like the station's (a line topic, an event topic, metadata,
    an attachment); returns {(topic, sequence): payload} for every message written."""
    import numpy as np

    rng = np.random.default_rng(seed)
    truth: dict[tuple[str, int], bytes] = {}
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression, use_chunking=chunked)
        w.start("plantfuse", "tests.fakes.mcap_damage")
        sch = w.register_schema("plantfuse.Line", "jsonschema", b'{"type": "object"}')
        line = w.register_channel("/line_camera/line", "raw", sch, {"pixels": "16"})
        ev = w.register_channel("/events", "json", 0)
        w.add_metadata("station", {"station_id": "faults-test"})
        for i in range(lines):
            # noisy 12-bit DN: compresses about as badly as real lines do
            payload = rng.integers(0, 4096, 96, dtype=np.uint16).tobytes()
            w.add_message(line, 1_000_000 * i, payload, 1_000_000 * i, i)
            truth[("/line_camera/line", i)] = payload
            if i % 20 == 0:
                e = b'{"event": "tick", "line": %d}' % i
                w.add_message(ev, 1_000_000 * i, e, 1_000_000 * i, i)
                truth[("/events", i)] = e
            if flush_every and i % flush_every == flush_every - 1:
                w.flush()
        if attachment:
            w.add_attachment(1, 2, "calibration.json", "application/json", b'{"rms": 0.4}')
        w.finish()
    return truth


def truncated(data: bytes, at: int) -> bytes:
    return data[:at]


def flipped(data: bytes, offset: int, mask: int = 0x10) -> bytes:
    b = bytearray(data)
    b[offset] ^= mask
    return bytes(b)


def topic_of(channel_id: int) -> str:
    return {1: "/line_camera/line", 2: "/events"}[channel_id]
