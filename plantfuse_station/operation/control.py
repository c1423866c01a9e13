"""Where a station's daemon listens and reports: control socket and status file paths.

The control socket is a Unix socket in a per-user runtime directory (``$XDG_RUNTIME_DIR`` or
``/tmp/plantfuse-<uid>``, mode 0700) with mode 0600: only the owner can talk to the daemon, and
there is no network listener. The status file is JSON beside the captures, written atomically.
"""

from __future__ import annotations

import asyncio
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from drivers.aio import wait_for

from plantfuse_station import messages as msg
from plantfuse_station.config import StationConfig
from plantfuse_station.runtime import SERVICE_RUNTIME_DIR, runtime_dir

__all__ = ["SERVICE_RUNTIME_DIR", "runtime_dir"]


def config_digest(cfg: StationConfig) -> str:
    """What a station file says (not where it is): a request carries it, and a daemon that runs
    a different configuration of the same station refuses the request."""
    import hashlib

    return hashlib.sha256(cfg.model_dump_json().encode()).hexdigest()[:16]


def runtime_status_path(cfg: StationConfig) -> Path:
    """A copy of the daemon's status in the runtime dir: ``status`` finds it from the config
    alone, whatever ``--out`` the daemon was given."""
    return runtime_dir() / f"{cfg.station_id}.status.json"


def socket_path(cfg: StationConfig, override: str | Path | None = None) -> Path:
    """The station's control socket: this user's runtime dir, unless the service's daemon
    already has one in ``/run/plantfuse`` (one owner per station: clients find it there)."""
    if override:
        return Path(override)
    mine = runtime_dir() / f"{cfg.station_id}.sock"
    service = SERVICE_RUNTIME_DIR / f"{cfg.station_id}.sock"
    if not mine.exists() and service != mine and service.exists():
        return service
    return mine


def output_dir(cfg: StationConfig, override: str | Path | None = None) -> Path:
    if override:
        return Path(override)
    p = cfg.resolve(cfg.storage.output_dir)
    assert p is not None
    return p


def status_path(cfg: StationConfig, out_dir: str | Path | None = None) -> Path:
    return output_dir(cfg, out_dir) / f"{cfg.station_id}.status.json"


def write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=str)
        f.write("\n")
    os.replace(tmp, path)


def _line(obj: dict[str, Any] | msg.Message, **extra: Any) -> bytes:
    wire = obj.to_wire() if isinstance(obj, msg.Message) else dict(obj)
    return json.dumps({**wire, **extra}, default=str).encode() + b"\n"


async def request(
    path: Path, obj: dict[str, Any] | msg.Message, timeout: float | None = None
) -> dict[str, Any]:
    """One JSON request line to the daemon, one JSON reply line back (as its JSON object)."""
    reader, writer = await wait_for(asyncio.open_unix_connection(str(path), limit=1 << 24), 5.0)
    try:
        writer.write(_line(obj))
        await writer.drain()
        line = await wait_for(reader.readline(), timeout)
        if not line:
            raise ConnectionError(f"{path}: daemon closed the connection without a reply")
        return json.loads(line)
    finally:
        writer.close()


async def request_streaming(
    path: Path,
    obj: dict[str, Any] | msg.Message,
    on_progress: Callable[[str, float, str], None] | None,
    timeout: float | None = None,
) -> dict[str, Any]:
    """``request`` with ``stream: true``: the daemon's
    :class:`~plantfuse_station.messages.ProgressLine` lines go to ``on_progress`` until the
    reply line."""
    reader, writer = await wait_for(asyncio.open_unix_connection(str(path), limit=1 << 24), 5.0)
    try:
        writer.write(_line(obj, stream=True))
        await writer.drain()
        while True:
            line = await wait_for(reader.readline(), timeout)
            if not line:
                raise ConnectionError(f"{path}: daemon closed the connection without a reply")
            reply = json.loads(line)
            if isinstance(reply, dict) and "progress" in reply and "ok" not in reply:
                if on_progress is not None:
                    on_progress(*msg.ProgressLine.model_validate(reply).progress)
                continue
            return reply
    finally:
        writer.close()


async def ask(
    path: Path,
    req: msg.StatusRequest
    | msg.StopRequest
    | msg.CancelRequest
    | msg.QueueRequest
    | msg.CaptureRequest,
    timeout: float | None = None,
    on_progress: Callable[[str, float, str], None] | None = None,
) -> msg.Message:
    """Send a request model, read its reply model (:func:`plantfuse_station.messages.parse_reply`:
    the command's reply or an :class:`~plantfuse_station.messages.ErrorReply`); with
    ``on_progress`` a capture streams its progress there. ValueError when the reply does not fit."""
    if on_progress is not None:
        obj = await request_streaming(path, req, on_progress, timeout)
    else:
        obj = await request(path, req, timeout)
    return msg.parse_reply(req.cmd, obj)


def daemon_listening(path: Path) -> bool:
    """True if a daemon accepts connections on ``path`` (a stale socket file is not one)."""
    import socket

    if not path.exists():
        return False
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()
