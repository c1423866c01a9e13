"""Provenance of a stored calibration: which command made it, from which station file (its
digest), when, with which software version and from which recording.

A calibration without it (files made before) reads with ``created_utc`` only; its age is still
known where that is.
"""

from __future__ import annotations

import hashlib
from datetime import datetime, timezone
from typing import Any


def config_digest(config_json: str) -> str:
    """``sha256:<hex>`` of a station config's canonical JSON (``StationConfig.model_dump_json()``)."""
    return "sha256:" + hashlib.sha256(config_json.encode()).hexdigest()


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def make_provenance(
    command: str,
    config_json: str,
    software: str,
    source_capture: str = "",
    created_utc: str | None = None,
) -> dict[str, Any]:
    return {
        "command": command,
        "config_digest": config_digest(config_json),
        "created_utc": created_utc or utc_now(),
        "software": software,
        "source_capture": source_capture,
    }


def age_days(created_utc: str, now: datetime | None = None) -> float:
    """Days since ``created_utc`` (ISO 8601); infinite when it is missing or not a date."""
    now = now or datetime.now(timezone.utc)
    try:
        made = datetime.fromisoformat(created_utc)
    except (TypeError, ValueError):
        return float("inf")
    if made.tzinfo is None:
        made = made.replace(tzinfo=timezone.utc)
    return (now - made).total_seconds() / 86400.0
