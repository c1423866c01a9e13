"""Chunked MCAP writer whose message path never copies a payload in Python.

The file layout is the one python-mcap's ``Writer`` produces (MCAP spec v0: magic, Header,
chunks holding the schemas, channels and messages, each chunk followed by its MessageIndex
records, Metadata and Attachment records between chunks, DataEnd, a summary with the repeated
schemas and channels, Statistics, ChunkIndex, AttachmentIndex and MetadataIndex records,
SummaryOffsets, Footer with the summary CRC, magic), and the small records are serialised by
python-mcap's own record classes. What differs is the message path, where the bytes are:

* a message's payload may be given as several buffers (e.g. a protobuf head and the image
  array itself, :func:`plantfuse_station.recordings.schemas.raw_image_parts`); they are kept as
  references, never joined, until the chunk is written;
* the chunk's CRC32 (zlib) and its compression (lz4 frame or zstd, the C libraries python-mcap
  uses too) run over those buffers incrementally, with the source size in the frame header;
* the chunk record goes to the file as a gathered write (``os.writev``) of its head and the
  compressed pieces, at a file offset the writer counts itself (no ``tell``).

Every byte-heavy step (CRC, compression, the write) is native code that releases the GIL, so a
writer thread does not hold up the event loop that feeds it. Why not foxglove-sdk's MCAP
writer: its channels number messages themselves (sequence 1, 2, ... per channel) and set the
publish time to the log time, while a capture file keeps the camera's line index and the view
index in ``sequence`` and the device clock in ``publish_time``.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections import OrderedDict, defaultdict
from typing import Any, BinaryIO, Sequence

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("none", "lz4", "zstd")
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start, end, uncompressed size, crc
_IOV_MAX = 512

Buffer = bytes | bytearray | memoryview


class McapWriteError(RuntimeError):
    """The writer was used out of order (e.g. a message on a channel it never registered)."""


class ChunkedWriter:
    """Write an MCAP file to an open binary file (``open(path, "xb", buffering=0)`` is best:
    the writer does its own batching).

    ``chunk_size``: a chunk is closed once its uncompressed records exceed it. ``compression``:
    ``"none"``, ``"lz4"`` or ``"zstd"`` (level 3, as python-mcap). ``data_crc``: also compute the
    data section CRC for the DataEnd record (off by default, as in python-mcap)."""

    def __init__(
        self,
        stream: BinaryIO,
        *,
        chunk_size: int = 4 << 20,
        compression: str = "lz4",
        data_crc: bool = False,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r} not one of {list(COMPRESSIONS)}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size {chunk_size} must be > 0")
        self._stream = stream
        # gathered writes straight to the descriptor of an unbuffered file; any other stream
        # (buffered, in memory, wrapped) gets its own write() calls
        self._fd: int | None = stream.fileno() if isinstance(stream, io.FileIO) else None
        self.chunk_size = chunk_size
        self.compression = compression
        self._data_crc_on = data_crc
        self._data_crc = 0
        self._pos = 0
        self._schemas: OrderedDict[int, Schema] = OrderedDict()
        self._channels: OrderedDict[int, Channel] = OrderedDict()
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(
            attachment_count=0,
            channel_count=0,
            channel_message_counts=defaultdict(int),
            chunk_count=0,
            message_count=0,
            metadata_count=0,
            message_start_time=0,
            message_end_time=0,
            schema_count=0,
        )
        self._finished = False
        self._reset_chunk()

    # ------------------------------------------------------------------ output
    def _write(self, pieces: Sequence[Buffer]) -> None:
        """Append ``pieces`` to the file, in order, all of them (short writes are resumed)."""
        if self._data_crc_on:
            for p in pieces:
                self._data_crc = zlib.crc32(p, self._data_crc)
        if self._fd is None:
            write_record = getattr(self._stream, "write_record", None)
            if (
                write_record is not None
            ):  # a stream that keeps whole records (disk_reserve.ReservedFile)
                write_record(pieces)
                self._pos += sum(memoryview(p).nbytes for p in pieces)
                return
            for p in pieces:
                self._stream.write(p)
                self._pos += memoryview(p).nbytes
            return
        views = [memoryview(p).cast("B") for p in pieces if len(p)]
        while views:
            batch = views[:_IOV_MAX]
            n = os.writev(self._fd, batch)
            self._pos += n
            done = 0
            while done < len(batch) and n >= batch[done].nbytes:
                n -= batch[done].nbytes
                done += 1
            views = views[done:]
            if n:
                views[0] = views[0][n:]

    def _write_records(self, builder: RecordBuilder) -> tuple[int, int]:
        """Write what ``builder`` holds; returns (offset, length) in the file."""
        data = builder.end()
        offset = self._pos
        self._write([data])
        return offset, len(data)

    # ------------------------------------------------------------------ chunk in progress
    def _reset_chunk(self) -> None:
        self._pieces: list[Buffer] = []
        self._chunk_len = 0
        self._chunk_crc = 0
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}

    def _add_to_chunk(self, pieces: Sequence[Buffer]) -> None:
        for p in pieces:
            self._chunk_crc = zlib.crc32(p, self._chunk_crc)
            self._chunk_len += memoryview(p).nbytes
            self._pieces.append(p)

    def _compressed(self) -> list[Buffer]:
        if self.compression == "lz4":
            import lz4.frame

            c = lz4.frame.LZ4FrameCompressor(block_linked=False, return_bytearray=False)
            out: list[Buffer] = [c.begin(source_size=self._chunk_len)]
            out += [b for b in (c.compress(p) for p in self._pieces) if b]
            out.append(c.flush())
            return out
        if self.compression == "zstd":
            import zstandard

            z = zstandard.ZstdCompressor(level=3).compressobj(size=self._chunk_len)
            out = [b for b in (z.compress(p) for p in self._pieces) if b]
            out.append(z.flush())
            return out
        return self._pieces

    def _finish_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        data = self._compressed()
        size = sum(memoryview(p).nbytes for p in data)
        name = b"" if self.compression == "none" else self.compression.encode()
        body = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + size
        head = (
            _CHUNK_HEAD.pack(
                Opcode.CHUNK,
                body,
                self._chunk_start,
                self._chunk_end,
                self._chunk_len,
                self._chunk_crc,
            )
            + struct.pack("<I", len(name))
            + name
            + struct.pack("<Q", size)
        )
        start = self._pos
        self._write([head, *data])
        index = ChunkIndex(
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            chunk_start_offset=start,
            chunk_length=1 + 8 + body,
            message_index_offsets={},
            message_index_length=0,
            compression=name.decode(),
            compressed_size=size,
            uncompressed_size=self._chunk_len,
        )
        builder = RecordBuilder()
        first = self._pos
        for channel_id, records in self._chunk_index.items():
            index.message_index_offsets[channel_id] = first + builder.count
            MessageIndex(channel_id=channel_id, records=records).write(builder)
        _, index.message_index_length = self._write_records(builder)
        self._chunk_indexes.append(index)
        self._stats.chunk_count += 1
        self._reset_chunk()

    # ------------------------------------------------------------------ python-mcap's Writer API
    def start(self, profile: str = "", library: str = "") -> None:
        builder = RecordBuilder()
        Header(profile=profile, library=library).write(builder)
        self._write([MAGIC, builder.end()])

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._stats.schema_count += 1
        builder = RecordBuilder()
        schema.write(builder)
        self._add_to_chunk([builder.end()])
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        if schema_id != 0 and schema_id not in self._schemas:
            raise McapWriteError(f"channel {topic!r}: schema id {schema_id} was never registered")
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels[channel.id] = channel
        self._stats.channel_count += 1
        builder = RecordBuilder()
        channel.write(builder)
        self._add_to_chunk([builder.end()])
        return channel.id

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: Buffer | Sequence[Buffer],
        publish_time: int,
        sequence: int = 0,
    ) -> None:
        """Add one message; ``data`` is its payload, or a sequence of buffers that make it up in
        order (each referenced, not copied, until the chunk is written: do not modify them)."""
        if channel_id not in self._channels:
            raise McapWriteError(f"message on channel id {channel_id}, which was never registered")
        parts: Sequence[Buffer] = (
            (data,) if isinstance(data, (bytes, bytearray, memoryview)) else data
        )
        size = sum(memoryview(p).nbytes for p in parts)
        head = _MESSAGE_HEAD.pack(
            Opcode.MESSAGE, 2 + 4 + 8 + 8 + size, channel_id, sequence, log_time, publish_time
        )
        st = self._stats
        st.message_start_time = (
            log_time if st.message_count == 0 else min(log_time, st.message_start_time)
        )
        st.message_end_time = max(log_time, st.message_end_time)
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        else:
            self._chunk_start = min(self._chunk_start, log_time)
            self._chunk_end = max(self._chunk_end, log_time)
        self._chunk_index.setdefault(channel_id, []).append((log_time, self._chunk_len))
        self._chunk_messages += 1
        self._add_to_chunk([head, *parts])
        if self._chunk_len > self.chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        builder = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(builder)
        offset, length = self._write_records(builder)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._stats.metadata_count += 1

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        builder = RecordBuilder()
        Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        ).write(builder)
        offset, length = self._write_records(builder)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._stats.attachment_count += 1

    def flush(self) -> None:
        """Write the chunk in progress (with its message indexes) to the file now; a reader of
        a file cut after this point gets every message added so far."""
        self._finish_chunk()
        try:
            self._stream.flush()
        except (AttributeError, OSError, ValueError):
            pass

    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary, Footer and closing magic (the stream stays open)."""
        if self._finished:
            return
        self._finish_chunk()
        end = RecordBuilder()
        DataEnd(data_section_crc=self._data_crc if self._data_crc_on else 0).write(end)
        self._write_records(end)
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: Sequence[Any]) -> None:
            begin = builder.count
            for r in records:
                r.write(builder)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + begin,
                    group_length=builder.count - begin,
                )
            )

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [self._stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc
        )
        footer = RecordBuilder()
        Footer(
            summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc
        ).write(footer)
        self._write([summary, footer.end(), MAGIC])
        self._finished = True
        try:
            self._stream.flush()
        except (AttributeError, OSError, ValueError):
            pass

    @property
    def bytes_written(self) -> int:
        return self._pos
