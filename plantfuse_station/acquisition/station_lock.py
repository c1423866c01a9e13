"""One owner per station: an OS lock (``flock``) on ``<runtime dir>/<station_id>.lock``.

The daemon holds it while it runs; a capture, a calibration or a device check without a daemon
holds it while it runs. It is taken before any device is opened, so a second owner refuses at
once, touching no device, with one line naming the holder's pid and command
(:class:`StationBusy`, exit code ``STATION_BUSY``). The lock is per station id (the hardware a
station file describes): two station files of one station share it. The kernel releases it
when its holder exits, however it exits, so a crashed owner leaves no stale lock. Within one
process it is re-entrant (a calibration that runs a capture holds it once).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import threading
from pathlib import Path
from typing import Iterator

from plantfuse_station.runtime import runtime_dir

_held: dict[str, tuple[int, int]] = {}  # lock path -> (fd, depth), this process
_guard = threading.Lock()


class StationBusy(RuntimeError):
    """Another process owns the station: ``holder`` is its ``pid command`` line."""

    def __init__(self, station_id: str, path: Path, holder: str) -> None:
        pid, _, command = holder.partition(" ")
        who = f"pid {pid} ({command})" if pid.isdigit() else "another process (holder unknown)"
        super().__init__(
            f"station {station_id} is in use by {who}; lock {path}. Wait for it, or stop it "
            f"(`plantfuse stop --config ...` for a daemon)"
        )
        self.station_id, self.path, self.holder = station_id, path, holder
        self.pid = int(pid) if pid.isdigit() else None


def lock_path(station_id: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "._-" else "-" for c in station_id) or "station"
    return runtime_dir() / f"{safe}.lock"


def _command() -> str:
    return (
        " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv))
        or "python"
    )


def _take(path: Path, station_id: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        finally:
            os.close(fd)
        raise StationBusy(station_id, path, holder) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {_command()}\n".encode(), 0)
    return fd


@contextlib.contextmanager
def station_lock(station_id: str) -> Iterator[Path]:
    """Own station ``station_id`` while the block runs; :class:`StationBusy` at once if another
    process owns it. Re-entrant within this process."""
    path = lock_path(station_id)
    key = str(path)
    with _guard:
        fd, depth = _held.get(key, (-1, 0))
        if depth == 0:
            fd = _take(path, station_id)
        _held[key] = (fd, depth + 1)
    try:
        yield path
    finally:
        with _guard:
            fd, depth = _held[key]
            if depth == 1:
                del _held[key]
                os.ftruncate(fd, 0)
                os.close(fd)  # releases the flock
            else:
                _held[key] = (fd, depth - 1)
