"""Disk full, at any moment: a reserve held back for the end of a recording.

While a capture records, :class:`DiskReserve` holds ``reserve_bytes`` of the recording's disk
in a preallocated file beside it. When a write hits ``ENOSPC`` (the disk filled, by this
capture or by anything else), :class:`ReservedFile` puts the file back to the end of its last
whole write (the MCAP writer hands over whole records), releases the reserve and writes again:
nothing already handed to the file is lost, and the room released holds what a capture must
still write -- the chunk in progress, the lamps-off record, the outcome, the summary and the
footer -- so the file stays a complete, readable MCAP that says ``disk full``.

From then on :attr:`DiskReserve.full` is set: the recorder refuses new bulk data (images and
snapshot frames, :class:`DiskFull`), which stops the capture safely in whatever phase it is,
and drops the bulk data still queued, counted per topic (:attr:`DiskReserve.dropped`), so the
outcome counts only what the file holds. Small records (events, lamps, outcome) go on.
"""

from __future__ import annotations

import collections
import errno
import itertools
import os
import threading
from pathlib import Path
from collections.abc import Sequence
from typing import Any

RECORDER_CHUNK_BYTES = 4 << 20  # the recorder's MCAP chunk (Recorder's default chunk_size)
RESERVE_SLACK_BYTES = (
    16 << 20
)  # the tail beyond the chunk in progress: events, lamps, outcome, summary, footer
BULK_KINDS = frozenset(
    {"image", "snapshot"}
)  # queue items refused and dropped once the disk is full

_serial = itertools.count()


class DiskFull(OSError):
    """The recording's disk is full; what was recorded before is kept."""

    def __init__(self, message: str) -> None:
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return str(self.strerror)


def reserve_bytes(chunk_size: int = RECORDER_CHUNK_BYTES) -> int:
    """What the end of a recording may still need: two chunks (the one in progress and the next
    whole record handed over) plus ``RESERVE_SLACK_BYTES``."""
    return 2 * chunk_size + RESERVE_SLACK_BYTES


class DiskReserve:
    """``size`` bytes held on the disk of ``folder`` until released (``release``, ``close``)."""

    def __init__(self, folder: Path, size: int) -> None:
        self.path = Path(folder) / f".plantfuse-reserve-{os.getpid()}-{next(_serial)}"
        self.size = int(size)
        self.full = threading.Event()
        self.dropped: collections.Counter[str] = (
            collections.Counter()
        )  # topic -> bulk messages not written
        self._held = False

    def hold(self) -> DiskReserve:
        """Allocate the reserve; :class:`DiskFull` if the disk has not even that much room."""
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        try:
            try:
                os.posix_fallocate(fd, 0, self.size)
            except OSError as e:
                if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                    raise
                _write_zeros(fd, self.size)  # a file system without fallocate
        except OSError as e:
            os.close(fd)
            self.path.unlink(missing_ok=True)
            if e.errno == errno.ENOSPC:
                raise DiskFull(
                    f"{self.path.parent}: no room for the recording's reserve "
                    f"({self.size / 1e6:.0f} MB)"
                ) from None
            raise
        os.close(fd)
        self._held = True
        return self

    def release(self) -> None:
        """Give the reserve back to the disk and mark the recording ``full``."""
        self.full.set()
        self.close()

    def close(self) -> None:
        """Give the reserve back (the recording ended)."""
        if self._held:
            self._held = False
            self.path.unlink(missing_ok=True)

    def drop(self, topic: str) -> None:
        self.dropped[topic] += 1


def _write_zeros(fd: int, size: int) -> None:
    block = bytes(1 << 20)
    left = size
    while left > 0:
        left -= os.write(fd, block[: min(left, len(block))])


class ReservedFile:
    """A binary file for the MCAP writer whose writes survive one ``ENOSPC`` (see the module).

    ``raw`` is an unbuffered binary file (``open(path, "xb", buffering=0)``). This is not an
    ``io.RawIOBase``: the writer hands it whole records (``write_record``, ``write``), so the
    file can be put back to the end of the last one."""

    def __init__(self, raw: Any, reserve: DiskReserve) -> None:
        self.reserve = reserve
        self._raw = raw
        self._fd = raw.fileno()
        self._offset = 0
        self.closed = False

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write one whole record."""
        self.write_record([data])
        return memoryview(data).nbytes

    def write_record(self, pieces: Sequence[bytes | bytearray | memoryview]) -> None:
        """Write one record handed over in ``pieces`` (the MCAP writer's gathered chunk: head and
        compressed blocks): all of it, or, after the disk filled twice, none of it."""
        start = self._offset
        try:
            for p in pieces:
                self._write_all(p)
        except OSError as e:
            if e.errno != errno.ENOSPC or self.reserve.full.is_set():
                self._rewind(start)
                raise
            self._rewind(start)  # the partial record goes; the file ends on a whole one
            self.reserve.release()
            for p in pieces:
                self._write_all(p)

    def _write_all(self, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data).cast("B")
        while view:
            n = self._raw.write(view)
            n = len(view) if n is None else n
            self._offset += n
            view = view[n:]

    def _rewind(self, offset: int) -> None:
        self._offset = offset
        try:
            os.ftruncate(self._fd, offset)
            os.lseek(self._fd, offset, os.SEEK_SET)
        except OSError:
            pass

    def tell(self) -> int:
        return self._offset

    def flush(self) -> None:
        """Writes go straight to the file (no buffer to flush)."""

    def fileno(self) -> int:
        return self._fd

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._raw.close()
