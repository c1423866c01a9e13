"""Read what is intact in a truncated or damaged MCAP file.

A recording cut by SIGKILL or a full disk has no summary, no footer and usually a partial last
chunk; a flipped bit on the card shows up as a chunk whose CRC (or zstd frame) no longer checks.
The stock readers stop at the first such problem (``mcap.stream_reader.StreamReader`` raises
``EndOfFile`` or ``CRCValidationError``; the seeking reader needs the footer). This module reads
the intact stretches with python-mcap's stream reader, as the spec frames records (extra bytes
after a record's known fields are padding from a newer writer and are skipped; the suite reads
the MCAP project's 416 conformance inputs exactly, ``tests/test_mcap_conformance.py``), and where
that reader stops, takes the damaged record itself (over an ``mmap``) and hands back to it:

* every top-level record is framed by ``opcode (1 byte) + length (8 bytes LE)``; a record that
  runs past the end of the file is the *truncation point*;
* a chunk is kept only if it decompresses and its ``uncompressed_crc`` matches (CRC 0 = not
  written: kept, unverified); otherwise it is dropped whole and its byte offset is reported.
  Schema and channel records inside a dropped chunk are still parsed (best effort) so that the
  messages of *later*, intact chunks do not lose their channel: the writer puts each channel
  definition only in the chunk where it was first used;
* when the framing itself is broken (a flipped length or opcode byte), the reader resynchronises
  on the next record that verifies (a CRC-checked chunk or attachment, or a run of records that
  frame exactly) and reports the skipped byte range;
* attachments with a CRC are verified the same way; the summary section (if the file is
  complete) supplies channel definitions and the expected per-channel message counts, and its
  chunk index shows a chunk that read as another record and was skipped whole (a flipped opcode
  byte: python-mcap would take a chunk turned message index for a padded index);
* an opcode the spec does not define is reported and skipped (or resynchronised over when its
  length spans records that frame), rather than skipped without a word.

Nothing here raises for damage inside the file; only a file that is not MCAP at all (bad magic)
or cannot be opened raises :class:`McapFormatError`, whose message names the offset.

Typical use (``replay``/``inspect``)::

    from plantfuse_station.recordings.salvage import open_mcap
    src = open_mcap(path)                          # McapFormatError if not MCAP
    for schema, channel, message in src.iter_messages(topics={"/line"}):
        ...
    if not src.report.clean:                       # filled in as iteration goes
        print(src.report.describe())               # "truncated at byte 123456: no summary ..."

``src.report`` is complete once iteration finished; :func:`scan` runs the whole pass and
returns it (counts only), which is what ``inspect`` wants.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap's zstd extra is a dependency
    zstandard = None  # type: ignore[assignment]
try:
    import lz4.frame as lz4frame
except ImportError:  # pragma: no cover
    lz4frame = None

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_KNOWN = {int(op) for op in Opcode}
# records that may appear at top level in a file we write; used to judge resync candidates
_RESYNC_OPS = _KNOWN - {int(Opcode.HEADER)}


class McapFormatError(ValueError):
    """The file is not an MCAP file at all, or cannot be read; the message names the offset."""

    def __init__(self, path: str | os.PathLike, offset: int, message: str) -> None:
        super().__init__(f"{path}: at byte {offset}: {message}")
        self.path = str(path)
        self.offset = offset


@dataclass
class Damage:
    """One problem found in the file: where (byte offset of the record), what, how many bytes."""

    offset: int
    kind: str  # truncated | crc_mismatch | decompress_error | bad_record | unreadable_bytes | unknown_record
    # | count_mismatch
    detail: str
    length: int = 0
    messages_lost: int | None = None  # known when the chunk could still be parsed

    def describe(self) -> str:
        lost = "" if self.messages_lost is None else f", {self.messages_lost} message(s) lost"
        return f"byte {self.offset}: {self.kind}: {self.detail} ({self.length} bytes{lost})"


@dataclass
class SalvageReport:
    """What a pass over the file found. ``clean`` is True for an intact, complete file."""

    path: str
    size: int
    profile: str = ""
    library: str = ""
    complete: bool = False  # footer and closing magic present
    has_summary: bool = False
    truncated_at: int | None = None  # offset of the first incomplete record
    intact_until: int = 0  # end offset of the last intact record
    messages: dict[str, int] = field(default_factory=dict)  # topic -> messages read
    expected: dict[str, int] | None = None  # topic -> count in the summary statistics, if any
    chunks_ok: int = 0
    chunks_dropped: list[Damage] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)  # everything else
    schemas: int = 0
    channels: int = 0
    channels_from_damaged_chunks: list[str] = field(default_factory=list)
    metadata: int = 0
    attachments: int = 0
    orphan_messages: int = 0  # messages whose channel was never found
    unverified_messages: int = (
        0  # read from a torn last chunk (SalvageReader(partial=True)); no CRC
    )
    finished: bool = False

    @property
    def clean(self) -> bool:
        return (
            self.complete
            and not self.chunks_dropped
            and not self.damage
            and self.orphan_messages == 0
        )

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    def problems(self) -> list[Damage]:
        return sorted(self.chunks_dropped + self.damage, key=lambda d: d.offset)

    def describe(self) -> str:
        """A few lines for a human: state of the file, then every problem with its offset."""
        if self.clean:
            state = "complete and intact"
        elif self.truncated_at is not None:
            state = (
                f"truncated at byte {self.truncated_at} of {self.size}: no "
                f"{'footer' if self.has_summary else 'summary or footer'}; read up to byte {self.intact_until}"
            )
        elif not self.complete:
            state = "incomplete: no footer"
        else:
            state = "complete, but damaged"
        lines = [
            f"{self.path}: {state}",
            f"  {self.total_messages} message(s) in {self.chunks_ok} intact chunk(s); "
            f"{len(self.chunks_dropped)} chunk(s) dropped; {self.schemas} schema(s), {self.channels} channel(s), "
            f"{self.metadata} metadata, {self.attachments} attachment(s)",
        ]
        for topic, n in sorted(self.messages.items()):
            exp = (
                "" if self.expected is None else f" of {self.expected.get(topic, 0)} in the summary"
            )
            lines.append(f"  {topic}: {n}{exp}")
        for d in self.problems():
            lines.append(f"  {d.describe()}")
        if self.channels_from_damaged_chunks:
            lines.append(
                f"  channel definitions taken from damaged chunks: {self.channels_from_damaged_chunks}"
            )
        if self.orphan_messages:
            lines.append(
                f"  {self.orphan_messages} message(s) dropped: their channel definition was lost"
            )
        if self.unverified_messages:
            lines.append(
                f"  {self.unverified_messages} message(s) read from the torn last chunk (no CRC to check)"
            )
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "size": self.size,
            "complete": self.complete,
            "clean": self.clean,
            "has_summary": self.has_summary,
            "truncated_at": self.truncated_at,
            "intact_until": self.intact_until,
            "messages": dict(self.messages),
            "expected": self.expected,
            "chunks_ok": self.chunks_ok,
            "chunks_dropped": [vars(d) for d in self.chunks_dropped],
            "damage": [vars(d) for d in self.damage],
            "schemas": self.schemas,
            "channels": self.channels,
            "channels_from_damaged_chunks": list(self.channels_from_damaged_chunks),
            "metadata": self.metadata,
            "attachments": self.attachments,
            "orphan_messages": self.orphan_messages,
            "unverified_messages": self.unverified_messages,
        }


# ------------------------------------------------------------------------------ record parsing
class _BadRecord(Exception):
    pass


def _parse(opcode: int, body: bytes | memoryview, exact: bool = False):
    """Parse one record body with python-mcap's record readers. ``exact``: the known fields
    must fill the body. The spec lets later versions append fields, and intact stretches are
    read that way (python-mcap's stream reader); ``exact`` is for the salvage step and the
    resynchronisation only, which judge bytes python-mcap could not read: there a record with
    unexplained bytes is far more likely damaged than newer."""
    stream = ReadDataStream(io.BytesIO(body))
    n = len(body)
    try:
        if opcode == Opcode.MESSAGE:
            if n < 22:
                raise _BadRecord(f"message record of {n} bytes is shorter than its 22-byte header")
            return Message.read(stream, n)
        reader = _READERS.get(opcode)
        if reader is None:
            return None
        rec = reader(stream)
    except _BadRecord:
        raise
    except (
        Exception
    ) as e:  # EndOfFile, UnicodeDecodeError, struct.error: the bytes are not this record
        raise _BadRecord(
            f"{Opcode(opcode).name.lower()} record does not parse ({type(e).__name__})"
        ) from None
    if exact and stream.count != n:
        raise _BadRecord(
            f"{Opcode(opcode).name.lower()} record has {n - stream.count} unexplained byte(s)"
        )
    return rec


_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.METADATA: Metadata.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}
# indexes and summary offsets are parsed only to check that they are what they claim to be
# (a chunk whose opcode byte flipped to MESSAGE_INDEX must not be skipped silently); any
# writer rebuilds them


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "":
        return bytes(chunk.data)
    if chunk.compression == "zstd":
        if zstandard is None:
            raise _BadRecord("zstd chunk but the zstandard module is missing")
        try:
            return zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        except zstandard.ZstdError as e:
            raise _BadRecord(f"zstd frame does not decompress: {e}") from None
    if chunk.compression == "lz4":
        if lz4frame is None:
            raise _BadRecord("lz4 chunk but the lz4 module is missing")
        try:
            return lz4frame.decompress(chunk.data)
        except RuntimeError as e:
            raise _BadRecord(f"lz4 frame does not decompress: {e}") from None
    raise _BadRecord(f"unknown chunk compression {chunk.compression!r}")


def _chunk_records(data: bytes) -> tuple[list, str | None]:
    """Records inside an uncompressed chunk; stops at the first that does not frame or parse
    and returns the reason (None when the whole chunk parsed)."""
    out: list[Schema | Channel | Message] = []
    pos, n = 0, len(data)
    while pos < n:
        if n - pos < 9:
            return out, f"{n - pos} stray byte(s) at chunk offset {pos}"
        op, length = _HEAD.unpack_from(data, pos)
        if length > n - pos - 9:
            return out, f"record at chunk offset {pos} runs past the chunk"
        body = memoryview(data)[pos + 9 : pos + 9 + length]
        if op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                out.append(_parse(op, body))
            except _BadRecord as e:
                return out, f"at chunk offset {pos}: {e}"
        pos += 9 + length
    return out, None


def _attachment_crc_ok(body: memoryview) -> bool:
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    return crc == 0 or zlib.crc32(body[:-4]) == crc


class _UnknownOpcode(Exception):
    pass


class _SpecReader(StreamReader):
    """python-mcap's stream reader, stopping at an opcode the spec does not define instead of
    skipping it: the spec lets readers skip those, but in our recordings one is a damaged byte
    (a chunk whose opcode flipped would be lost without a word), so the salvage step decides."""

    def _read_record(self, opcode: int, length: int):
        if opcode not in _KNOWN:
            raise _UnknownOpcode(opcode)
        return super()._read_record(opcode, length)


# ------------------------------------------------------------------------------ the reader
class SalvageReader:
    """One linear pass over an MCAP file that yields every intact record (see module doc)."""

    def __init__(self, path: str | os.PathLike, *, partial: bool = False) -> None:
        """``partial``: also read the complete records at the start of a torn last chunk (see
        :meth:`_partial_chunk`); off by default, because no CRC can vouch for them."""
        self.path = Path(path)
        self.partial = partial
        try:
            self._file = open(self.path, "rb")
        except OSError as e:
            raise McapFormatError(self.path, 0, f"cannot open: {e.strerror}") from None
        size = os.fstat(self._file.fileno()).st_size
        if size < len(MAGIC):
            self._file.close()
            raise McapFormatError(
                self.path,
                0,
                f"not an MCAP file: it has {size} byte(s), fewer than the 8-byte MCAP magic",
            )
        self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        if self._mm[: len(MAGIC)] != MAGIC:
            head = bytes(self._mm[: len(MAGIC)])
            self.close()
            raise McapFormatError(
                self.path, 0, f"not an MCAP file: magic is {head!r}, expected {MAGIC!r}"
            )
        self.size = size
        self.report = SalvageReport(str(self.path), size)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._summary_channels: dict[int, Channel] = {}
        self._summary_schemas: dict[int, Schema] = {}
        self._chunked = False
        self._no_sync_from: int | None = None
        self._from_damaged: set[int] = set()
        self._summary_stats: Statistics | None = None
        self._summary_chunks: dict[
            int, int
        ] = {}  # chunk offset -> length, from the summary's chunk index
        self._chunks_seen: set[int] = set()
        self._read_summary()

    def close(self) -> None:
        try:
            self._mm.close()
        except (AttributeError, ValueError, BufferError):
            pass
        self._file.close()

    def __enter__(self) -> SalvageReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- summary (complete files)
    def _read_summary(self) -> None:
        """If the file ends with a footer and magic, read the summary section's channels,
        schemas and statistics (never trusted blindly: only used to fill gaps and to compare)."""
        mm, size = self._mm, self.size
        foot_len = 9 + 20
        if size < len(MAGIC) * 2 + foot_len or mm[size - len(MAGIC) :] != MAGIC:
            return
        start = size - len(MAGIC) - foot_len
        op, length = _HEAD.unpack_from(mm, start)
        if op != Opcode.FOOTER or length != 20:
            return
        footer = Footer.read(ReadDataStream(io.BytesIO(mm[start + 9 : start + 9 + 20])))
        if not 0 < footer.summary_start < start:
            return
        if footer.summary_crc != 0:
            crc = zlib.crc32(mm[footer.summary_start : start])
            crc = zlib.crc32(
                struct.pack(
                    "<BQQQ", Opcode.FOOTER, 20, footer.summary_start, footer.summary_offset_start
                ),
                crc,
            )
            if crc != footer.summary_crc:
                self.report.damage.append(
                    Damage(
                        footer.summary_start,
                        "crc_mismatch",
                        "summary section CRC does not match; summary ignored",
                        start - footer.summary_start,
                    )
                )
                return
        pos = footer.summary_start
        stats = None
        while pos + 9 <= start:
            op, length = _HEAD.unpack_from(mm, pos)
            if pos + 9 + length > start:
                return  # summary does not frame: ignore it
            if op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.CHUNK_INDEX):
                try:
                    rec = _parse(op, mm[pos + 9 : pos + 9 + length])
                except _BadRecord:
                    return
                if isinstance(rec, Schema):
                    self._summary_schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    self._summary_channels[rec.id] = rec
                elif isinstance(rec, ChunkIndex):
                    self._summary_chunks[rec.chunk_start_offset] = rec.chunk_length
                else:
                    stats = rec
            pos += 9 + length
        self.report.has_summary = True
        self._summary_stats = stats
        self._expected_counts(self._summary_channels)

    def _expected_counts(self, channels: dict[int, Channel]) -> None:
        """``report.expected`` from the summary statistics, by topic: with the summary's own
        channel definitions, or (a summary without them) the data section's, after the pass."""
        stats = self._summary_stats
        if stats is not None and channels and self.report.expected is None:
            self.report.expected = {}
            for cid, n in stats.channel_message_counts.items():
                if cid in channels:
                    topic = channels[cid].topic
                    self.report.expected[topic] = self.report.expected.get(topic, 0) + n

    # ---------------------------------------------------------------- framing
    def _frame(self, pos: int) -> tuple[int, int] | None:
        """(opcode, length) of a record at ``pos`` if it fits in the file, else None."""
        if pos + 9 > self.size:
            return None
        op, length = _HEAD.unpack_from(self._mm, pos)
        if length > self.size - pos - 9:
            return None
        return op, length

    def _verified_at(self, pos: int, depth: int = 2) -> bool:
        """Is ``pos`` the start of a record we can trust (for resynchronising)?"""
        fr = self._frame(pos)
        if fr is None or fr[0] not in _RESYNC_OPS:
            return False
        op, length = fr
        body = self._mm[pos + 9 : pos + 9 + length]
        try:
            rec = _parse(op, body, exact=True)
        except _BadRecord:
            return False
        if isinstance(rec, Chunk) and rec.uncompressed_crc != 0:
            try:
                return zlib.crc32(_decompress(rec)) == rec.uncompressed_crc
            except _BadRecord:
                return False
        if op == Opcode.ATTACHMENT:
            if struct.unpack_from("<I", body, len(body) - 4)[0] != 0:
                return _attachment_crc_ok(memoryview(body))
        nxt = pos + 9 + length
        if nxt == self.size or (nxt == self.size - len(MAGIC) and self._mm[nxt:] == MAGIC):
            return op == Opcode.FOOTER
        return depth > 0 and self._verified_at(nxt, depth - 1)

    def _resync(self, start: int) -> int | None:
        """The first offset after ``start`` where a trustworthy record begins.

        Candidates are found vectorised (a known opcode followed by a length that fits in the
        file, i.e. top length bytes zero), then checked one by one with :meth:`_verified_at`.
        In a chunked file, bare message/schema/channel records are not candidates: they would
        be the unverified insides of a damaged uncompressed chunk."""
        import numpy as np

        if self._no_sync_from is not None and start >= self._no_sync_from:
            return None  # already searched: nothing trustworthy after here
        ops = sorted(
            _RESYNC_OPS
            - (
                {int(Opcode.MESSAGE), int(Opcode.SCHEMA), int(Opcode.CHANNEL)}
                if self._chunked
                else set()
            )
        )
        block = 1 << 24
        pos = start
        while pos < self.size - 9:
            stop = min(self.size, pos + block + 9)
            b = np.frombuffer(self._mm, np.uint8, count=stop - pos, offset=pos)
            n = len(b) - 8
            if n <= 0:
                break
            cand = (
                np.isin(b[:n], ops)
                & (b[5 : n + 5] == 0)
                & (b[6 : n + 6] == 0)
                & (b[7 : n + 7] == 0)
                & (b[8 : n + 8] == 0)
            )
            for i in np.flatnonzero(cand):
                p = pos + int(i)
                length = int.from_bytes(self._mm[p + 1 : p + 9], "little")
                if length <= self.size - p - 9 and self._verified_at(p):
                    return p
            pos += n
        self._no_sync_from = start if self._no_sync_from is None else min(start, self._no_sync_from)
        return None

    # ---------------------------------------------------------------- the pass
    def records(
        self,
    ) -> Iterator[Schema | Channel | tuple[Channel, Message] | Metadata | Attachment]:
        """Every intact record in file order: schemas and channels as they are defined (before
        the first message that uses them), messages as ``(channel, message)``, metadata and
        attachments. Fills :attr:`report` as it goes.

        Intact stretches are read by python-mcap's :class:`mcap.stream_reader.StreamReader`
        (:meth:`_spec_run`: records as the spec frames them, padding after the known fields
        allowed, CRCs checked); where it stops on a damaged record, :meth:`_salvage_step` takes
        that one record (drops a bad chunk, resynchronises, reports a torn tail) and python-mcap
        reads on from the next record."""
        pending: list[Message] = []  # messages whose channel is not known yet
        self._in_summary = False
        pos: int | None = len(MAGIC)
        while pos is not None and pos < self.size:
            pos = yield from self._spec_run(pos, pending)
            if pos is not None and pos < self.size:
                pos = yield from self._salvage_step(pos, pending)
        # the summary may define channels whose defining chunk was lost
        if pending:
            for sch in self._summary_schemas.values():
                if sch.id not in self.schemas:
                    yield from self._define(sch, None, pending)
            for ch in self._summary_channels.values():
                if ch.id not in self.channels:
                    yield from self._define(None, ch, pending)
        rep = self.report
        rep.orphan_messages += len(pending)
        rep.schemas, rep.channels = len(self.schemas), len(self.channels)
        self._expected_counts(self.channels)
        self._check_against_summary()
        rep.finished = True

    def _check_against_summary(self) -> None:
        """A record can read as another kind and be skipped whole, as the spec lets readers skip
        what follows the fields they know (a chunk whose opcode byte flipped to a message
        index's, a length that grew over the next chunk): the summary's chunk index and
        statistics show what went missing that way."""
        rep = self.report
        for off, length in sorted(self._summary_chunks.items()):
            if off not in self._chunks_seen and not any(d.offset == off for d in rep.problems()):
                rep.chunks_dropped.append(
                    Damage(
                        off,
                        "bad_record",
                        "the summary indexes a chunk here that did not "
                        "read as one (its opcode or length is damaged)",
                        length,
                    )
                )
        if rep.expected is not None and not rep.problems():
            short = {
                t: (n, rep.messages.get(t, 0))
                for t, n in rep.expected.items()
                if rep.messages.get(t, 0) != n
            }
            if short:
                rep.damage.append(
                    Damage(
                        rep.intact_until,
                        "count_mismatch",
                        "messages read differ from the "
                        f"summary statistics (topic: expected, read): {short}",
                    )
                )

    def _spec_run(self, start: int, pending: list[Message]):
        """Read records from ``start`` with python-mcap's stream reader until the file ends
        (returns None) or a record does not read (returns its offset, for the salvage step).
        From the file's start the data section CRC is checked too."""
        f = self._file
        at = start
        f.seek(0 if start == len(MAGIC) else start)
        reader = _SpecReader(
            f, skip_magic=start != len(MAGIC), emit_chunks=True, validate_crcs=True
        )
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except CRCValidationError as e:
                if isinstance(
                    e.record, DataEnd
                ):  # bytes outside the chunks changed: say so, read on
                    self.report.damage.append(
                        Damage(
                            at,
                            "crc_mismatch",
                            f"data section CRC 0x{e.actual:08x} != recorded 0x{e.expected:08x}",
                            9 + 4,
                        )
                    )
                return at
            except Exception:  # noqa: BLE001 - EndOfFile, a field that does not parse, an unknown opcode
                return at
            end = f.tell()
            fr = self._frame(at)
            if fr is None or at + 9 + fr[1] != end:  # its length runs past the end of the file
                return at
            if isinstance(rec, Footer):
                return self._footer(at, end)
            yield from self._take(at, end, rec, pending)
            self.report.intact_until = end
            at = end

    def _salvage_step(self, pos: int, pending: list[Message]):
        """One record at ``pos`` that python-mcap could not read: returns where to go on
        (None: nothing trustworthy follows)."""
        rep, mm = self.report, self._mm
        fr = self._frame(pos)
        if fr is None:
            nxt = self._resync(pos + 1)
            if nxt is None:
                rep.truncated_at = pos
                self._damage(self._truncation(pos))
                if self.partial:
                    yield from self._partial_chunk(pos, pending)
                return None
            self._damage(
                Damage(pos, "unreadable_bytes", "record framing broken; resynchronised", nxt - pos)
            )
            return nxt
        op, length = fr
        end = pos + 9 + length
        if op not in _KNOWN:
            nxt = self._resync(pos + 1)
            if nxt is None:
                # nothing trustworthy follows: garbage to the end (often the zero-filled
                # blocks a filesystem leaves after a crash)
                rep.truncated_at = pos
                zeros = not any(mm[pos : self.size])
                self._damage(
                    Damage(
                        pos,
                        "unreadable_bytes",
                        f"no MCAP record in the last {self.size - pos} "
                        f"bytes{' (all zero: space allocated but never written)' if zeros else ''}",
                        self.size - pos,
                    )
                )
                return None
            if nxt < end:
                rep.damage.append(
                    Damage(
                        pos,
                        "unreadable_bytes",
                        f"opcode 0x{op:02x} is not MCAP; resynchronised",
                        nxt - pos,
                    )
                )
                return nxt
            rep.damage.append(
                Damage(pos, "unknown_record", f"opcode 0x{op:02x} skipped", 9 + length)
            )
            return end
        try:
            rec = _parse(op, mm[pos + 9 : end], exact=True)
        except _BadRecord as e:
            nxt = self._resync(pos + 1)
            stop = nxt if nxt is not None else end
            self._damage(Damage(pos, "bad_record", str(e), stop - pos))
            return stop
        if isinstance(rec, Footer):
            return self._footer(pos, end)
        yield from self._take(pos, end, rec, pending)
        rep.intact_until = end
        return end

    def _take(self, pos: int, end: int, rec, pending: list[Message]):
        """Use one top-level record read whole from ``[pos, end)``."""
        rep = self.report
        if isinstance(rec, Chunk):
            self._chunked = True
            yield from self._chunk(pos, end - pos, rec, pending)
        elif isinstance(rec, DataEnd):
            self._in_summary = True
        elif isinstance(rec, (Schema, Channel)) and self._in_summary:
            pass  # summary copies: read (CRC-checked) up front, used for lost definitions
        elif isinstance(rec, Schema):
            yield from self._define(rec, None, pending)
        elif isinstance(rec, Channel):
            yield from self._define(None, rec, pending)
        elif isinstance(rec, Message):
            yield from self._message(rec, pending)
        elif isinstance(rec, Header):
            rep.profile, rep.library = rec.profile, rec.library
        elif isinstance(rec, Metadata):
            rep.metadata += 1
            yield rec
        elif isinstance(rec, Attachment):
            if self._attachment_crc_ok(pos, rec):
                rep.attachments += 1
                yield rec
            else:
                rep.damage.append(
                    Damage(
                        pos,
                        "crc_mismatch",
                        f"attachment {rec.name!r}: CRC does not match",
                        end - pos,
                    )
                )

    def _footer(self, pos: int, end: int) -> None:
        rep = self.report
        rep.intact_until = end
        if self._mm[end : end + len(MAGIC)] == MAGIC and end + len(MAGIC) == self.size:
            rep.complete = True
        else:
            rep.damage.append(
                Damage(
                    end, "bad_record", "footer not followed by the closing magic", self.size - end
                )
            )
        return None

    def _attachment_crc_ok(self, pos: int, rec: Attachment) -> bool:
        """The attachment's CRC (0: not written) over its fields up to the data; it follows the
        data, so any padding a newer writer appends comes after it."""
        at = (
            pos
            + 9
            + 16
            + 4
            + len(rec.name.encode())
            + 4
            + len(rec.media_type.encode())
            + 8
            + len(rec.data)
        )
        if at + 4 > self.size:
            return False
        (crc,) = struct.unpack_from("<I", self._mm, at)
        return crc == 0 or zlib.crc32(self._mm[pos + 9 : at]) == crc

    def _damage(self, dmg: Damage) -> None:
        """File a problem: a skipped range that starts with a chunk opcode is a dropped chunk."""
        is_chunk = self._mm[dmg.offset] == Opcode.CHUNK and dmg.kind != "unknown_record"
        (self.report.chunks_dropped if is_chunk else self.report.damage).append(dmg)

    def _truncation(self, pos: int) -> Damage:
        have = self.size - pos
        if have >= 9:
            op, length = _HEAD.unpack_from(self._mm, pos)
            name = Opcode(op).name.lower() if op in _KNOWN else f"opcode 0x{op:02x}"
            return Damage(
                pos,
                "truncated",
                f"{name} record of {9 + length} bytes has only {have} "
                "bytes before the end of the file",
                have,
            )
        return Damage(
            pos, "truncated", f"{have} byte(s) of an incomplete record header at the end", have
        )

    def _partial_chunk(self, pos: int, pending: list[Message]):
        """Messages from the start of a chunk whose end is missing (the process died while the
        chunk was being written). Decompression is streamed (lz4 frames and zstd frames both
        yield the blocks that are complete) and records are taken up to the first incomplete
        one. There is no CRC to check them against, so they are counted apart
        (``report.unverified_messages``) and only read when asked for (``partial=True``)."""
        mm, rep = self._mm, self.report
        if self.size - pos < 9 or mm[pos] != Opcode.CHUNK:
            return
        head = pos + 9
        try:
            # chunk header: start, end, uncompressed size (8 each), crc (4), compression string, data length (8)
            (clen,) = struct.unpack_from("<I", mm, head + 28)
            compression = bytes(mm[head + 32 : head + 32 + clen]).decode()
            data_at = head + 32 + clen + 8
        except (struct.error, UnicodeDecodeError):
            return
        raw = bytes(mm[data_at : self.size])
        try:
            if compression == "":
                data = raw
            elif compression == "lz4" and lz4frame is not None:
                data = lz4frame.LZ4FrameDecompressor().decompress(raw)
            elif compression == "zstd" and zstandard is not None:
                data = zstandard.ZstdDecompressor().decompressobj().decompress(raw)
            else:
                return
        except Exception:  # noqa: BLE001 - a frame damaged inside: nothing usable
            return
        recs, _ = _chunk_records(data)  # stops at the first record the cut left incomplete
        before = rep.total_messages
        yield from self._records(recs, pending)
        rep.unverified_messages += rep.total_messages - before

    def _chunk(self, pos: int, size: int, chunk: Chunk, pending: list[Message]):
        rep = self.report
        self._chunks_seen.add(pos)
        try:
            recs = breakup_chunk(chunk, validate_crc=True)  # python-mcap: decompress, CRC, records
        except Exception:  # noqa: BLE001 - damaged: find out what and keep what can be kept, below
            pass
        else:
            yield from self._chunk_ok(recs, pending)
            return
        try:
            data = _decompress(chunk)
        except _BadRecord as e:
            rep.chunks_dropped.append(Damage(pos, "decompress_error", str(e), size))
            return
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            recs, _ = _chunk_records(data)
            self._salvage_definitions(recs)
            n_msgs = sum(isinstance(r, Message) for r in recs)
            rep.chunks_dropped.append(
                Damage(
                    pos,
                    "crc_mismatch",
                    f"chunk CRC 0x{zlib.crc32(data):08x} != recorded "
                    f"0x{chunk.uncompressed_crc:08x}",
                    size,
                    messages_lost=n_msgs or None,
                )
            )
            return
        recs, problem = _chunk_records(data)
        if problem is not None:
            # CRC matched (or was not written) but the content does not parse: drop it whole
            self._salvage_definitions(recs)
            rep.chunks_dropped.append(Damage(pos, "bad_record", f"chunk content: {problem}", size))
            return
        yield from self._chunk_ok(recs, pending)

    def _chunk_ok(self, recs: list, pending: list[Message]):
        """The records of a chunk that read whole, in order."""
        self.report.chunks_ok += 1
        yield from self._records(recs, pending)

    def _records(self, recs: list, pending: list[Message]):
        """Schema, channel and message records of a chunk, in order (others are skipped)."""
        for r in recs:
            if isinstance(r, Schema):
                yield from self._define(r, None, pending)
            elif isinstance(r, Channel):
                yield from self._define(None, r, pending)
            elif isinstance(r, Message):
                yield from self._message(r, pending)

    def _salvage_definitions(self, recs: list) -> None:
        """Schema/channel records that parsed out of a damaged chunk: kept as a last resort for
        channels no intact record defines (recorded in the report)."""
        for r in recs:
            if isinstance(r, Schema):
                self._summary_schemas.setdefault(r.id, r)
            elif isinstance(r, Channel):
                if r.id not in self._summary_channels:
                    self._summary_channels[r.id] = r
                    self._from_damaged.add(r.id)

    def _define(self, schema: Schema | None, channel: Channel | None, pending: list[Message]):
        if schema is not None:
            if schema.id not in self.schemas:
                self.schemas[schema.id] = schema
                yield schema
            return
        assert channel is not None
        if channel.id in self.channels:
            return
        if channel.schema_id and channel.schema_id not in self.schemas:
            sch = self._summary_schemas.get(channel.schema_id)
            if sch is None:
                return  # its schema is lost too; messages stay orphaned
            self.schemas[sch.id] = sch
            yield sch
        self.channels[channel.id] = channel
        if channel.id in self._from_damaged:
            self.report.channels_from_damaged_chunks.append(channel.topic)
        yield channel
        if pending:
            waiting = [m for m in pending if m.channel_id == channel.id]
            pending[:] = [m for m in pending if m.channel_id != channel.id]
            for m in waiting:
                yield from self._message(m, pending)

    def _message(self, msg: Message, pending: list[Message]):
        ch = self.channels.get(msg.channel_id)
        if ch is None:
            # a channel defined only in a damaged chunk or the summary: define it now if we can
            if msg.channel_id in self._summary_channels:
                yield from self._define(None, self._summary_channels[msg.channel_id], [])
                ch = self.channels.get(msg.channel_id)
        if ch is None:
            pending.append(msg)
            return
        self.report.messages[ch.topic] = self.report.messages.get(ch.topic, 0) + 1
        yield ch, msg

    # ---------------------------------------------------------------- conveniences
    def iter_messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """``(schema, channel, message)`` like ``mcap.reader``'s ``iter_messages``, in file order,
        for every intact message (optionally only on ``topics``)."""
        want = None if topics is None else set(topics)
        for rec in self.records():
            if isinstance(rec, tuple):
                ch, msg = rec
                if want is None or ch.topic in want:
                    yield self.schemas.get(ch.schema_id), ch, msg


def open_mcap(path: str | os.PathLike, *, partial: bool = False) -> SalvageReader:
    """A :class:`SalvageReader` on ``path``; raises :class:`McapFormatError` if it is not MCAP."""
    return SalvageReader(path, partial=partial)


def scan(path: str | os.PathLike) -> SalvageReport:
    """Read the whole file once and return what is intact (counts, damage with offsets)."""
    with SalvageReader(path) as r:
        for _ in r.records():
            pass
        return r.report


def is_complete(path: str | os.PathLike) -> bool:
    """Cheap check: does the file end with a footer and the closing magic?"""
    p = Path(path)
    size = p.stat().st_size
    if size < 2 * len(MAGIC) + 29:
        return False
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
        f.seek(size - len(MAGIC) - 29)
        tail = f.read()
    return head == MAGIC and tail[-len(MAGIC) :] == MAGIC and tail[0] == Opcode.FOOTER


__all__ = [
    "McapFormatError",
    "Damage",
    "SalvageReport",
    "SalvageReader",
    "open_mcap",
    "scan",
    "is_complete",
    "MAGIC",
]
