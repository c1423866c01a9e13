"""A disk that fills up: a file object that raises ``OSError(ENOSPC)`` once N bytes are written.

Like a real full filesystem, the write that crosses the limit writes what still fits and then
fails, and every later write fails too, until ``capacity`` is raised (space freed). Inject it
wherever a file is opened for writing, e.g. into the recorder::

    with disk_fills_after(monkeypatch, plantfuse_station.acquisition.recorder, 200_000) as disks: ...

which replaces the module's ``open`` so that files it opens for writing are wrapped.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import os
from typing import Any, BinaryIO


class DiskFullFile:
    """Wraps a binary file opened for writing; ``capacity`` bytes may be written in total."""

    def __init__(self, inner: BinaryIO, capacity: int) -> None:
        self.inner = inner
        self.capacity = capacity
        self.written = 0
        self.failures = 0

    def _full(self) -> OSError:
        self.failures += 1
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), getattr(self.inner, "name", None))

    def write(self, data: Any) -> int:
        mv = memoryview(data).cast("B")
        room = self.capacity - self.written
        if len(mv) <= room:
            n = self.inner.write(mv)
            self.written += len(mv)
            return n
        if room > 0:
            self.inner.write(mv[:room])
            self.written += room
        raise self._full()

    def flush(self) -> None:
        self.inner.flush()

    def tell(self) -> int:
        return self.inner.tell()

    def fileno(self) -> int:
        return self.inner.fileno()

    def close(self) -> None:
        self.inner.close()

    @property
    def closed(self) -> bool:
        return self.inner.closed

    @property
    def name(self) -> str:
        return self.inner.name

    def __enter__(self) -> DiskFullFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def disk_fills_after(monkeypatch, module, capacity: int):
    """Within the block, files that ``module`` opens for writing hold ``capacity`` bytes each;
    yields the list of wrapped files (for their ``written``/``failures``)."""
    files: list[DiskFullFile] = []

    def fake_open(path, mode="r", *args, **kwargs):
        f = builtins.open(path, mode, *args, **kwargs)
        if any(c in mode for c in "wxa") and "b" in mode:
            f = DiskFullFile(f, capacity)
            files.append(f)
        return f

    with monkeypatch.context() as m:
        m.setattr(module, "open", fake_open, raising=False)
        yield files
