"""The per-user runtime folder: control sockets, status copies and station locks live there."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

SERVICE_RUNTIME_DIR = Path("/run/plantfuse")  # the systemd service's RuntimeDirectory=plantfuse


def runtime_dir() -> Path:
    """Per user: ``$XDG_RUNTIME_DIR/plantfuse``; else the service's ``/run/plantfuse`` when this
    user may write there; else ``/tmp/plantfuse-<uid>`` (mode 0700)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base:
        d = Path(base) / "plantfuse"
    elif SERVICE_RUNTIME_DIR.is_dir() and os.access(SERVICE_RUNTIME_DIR, os.W_OK | os.X_OK):
        d = SERVICE_RUNTIME_DIR
    else:
        d = Path(tempfile.gettempdir()) / f"plantfuse-{os.getuid()}"
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d
