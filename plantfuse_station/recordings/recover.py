"""Rewrite a truncated or damaged MCAP file as a complete, indexed one.

Everything :mod:`plantfuse_station.recordings.salvage` reads as intact (schemas, channels, messages,
metadata, attachments) is written through python-mcap's :class:`mcap.writer.Writer`, which adds
chunk and message indexes, statistics and the summary, so any MCAP reader (and Foxglove) can
seek in the result. Schema and channel ids are renumbered by the writer; topics, encodings,
metadata, timestamps, sequence numbers and payloads are copied byte for byte. A metadata record
``plantfuse.recovery`` records where the file came from and what was lost.

The source is never modified; the output is written to a temporary file and renamed into place
only when complete, so a crash during recovery leaves no half-written output behind.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType, IndexType, Writer

from plantfuse_station.recordings.salvage import SalvageReader, SalvageReport

RECOVERY_METADATA = "plantfuse.recovery"


@dataclass
class RecoveryResult:
    source: Path
    output: Path
    report: SalvageReport
    messages_written: int

    def describe(self) -> str:
        return (
            f"{self.report.describe()}\n"
            f"wrote {self.output}: {self.messages_written} message(s), complete and indexed"
        )


def default_output(src: str | os.PathLike) -> Path:
    src = Path(src)
    stem = src.name[: -len(".mcap")] if src.name.endswith(".mcap") else src.name
    return src.with_name(f"{stem}.recovered.mcap")


def recover(
    src: str | os.PathLike,
    dst: str | os.PathLike | None = None,
    *,
    partial: bool = False,
    chunk_size: int = 4 << 20,
    compression: CompressionType = CompressionType.ZSTD,
) -> RecoveryResult:
    """Read ``src`` with the salvage reader and write every intact record to ``dst``
    (default ``NAME.recovered.mcap`` beside it); ``partial``: also the complete records at the
    start of a torn last chunk (unverified: no CRC covers them). Raises
    :class:`plantfuse_station.recordings.salvage.McapFormatError` if ``src`` is not MCAP."""
    src = Path(src)
    dst = Path(dst) if dst is not None else default_output(src)
    if dst.resolve() == src.resolve():
        raise ValueError(f"{dst}: refusing to overwrite the file being recovered")
    tmp = dst.with_name(dst.name + ".partial")
    written = 0
    with SalvageReader(src, partial=partial) as reader, open(tmp, "wb") as out:
        writer = Writer(
            out, chunk_size=chunk_size, compression=compression, index_types=IndexType.ALL
        )
        started = False
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for rec in reader.records():
            if not started:  # the header has been read by now (it is the first record)
                writer.start(
                    profile=reader.report.profile, library=reader.report.library or "unknown"
                )
                started = True
            if isinstance(rec, tuple):
                ch, msg = rec
                writer.add_message(
                    channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence
                )
                written += 1
            elif isinstance(rec, Schema):
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic,
                    rec.message_encoding,
                    schema_ids.get(rec.schema_id, 0),
                    dict(rec.metadata),
                )
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                writer.add_attachment(
                    rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                )
        if not started:
            writer.start(profile=reader.report.profile, library=reader.report.library or "unknown")
        rep = reader.report
        writer.add_metadata(
            RECOVERY_METADATA,
            {
                "source": str(src),
                "source_bytes": str(rep.size),
                "source_complete": str(rep.complete).lower(),
                "truncated_at": "" if rep.truncated_at is None else str(rep.truncated_at),
                "messages": str(written),
                "chunks_dropped": str(len(rep.chunks_dropped)),
                "dropped_offsets": ",".join(str(d.offset) for d in rep.chunks_dropped),
                "other_damage": str(len(rep.damage)),
                "orphan_messages": str(rep.orphan_messages),
                "unverified_messages": str(rep.unverified_messages),
            },
        )
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    tmp.replace(dst)
    return RecoveryResult(src, dst, rep, written)


__all__ = ["recover", "RecoveryResult", "default_output", "RECOVERY_METADATA"]
