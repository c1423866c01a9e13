"""How many more captures fit on the disk where they go: one answer for ``plantfuse status``,
the status page and its JSON API.

A capture is admitted only when its recording, its processing (products beside it and the
scratch of the replayed cube, :func:`~plantfuse_station.acquisition.sequence.estimate_processing_bytes`)
and ``storage.min_free_mb`` fit, so the count divides what is free beyond the reserve and one
capture's scratch by a capture with its products. Without processing only the recording counts.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from plantfuse_station.acquisition.preflight import (
    estimate_capture_bytes,
    estimate_processing_bytes,
)
from plantfuse_station.config import StationConfig


@dataclass(frozen=True)
class DiskCapacity:
    """Free space where the captures go and the captures that still fit there."""

    probe: str  #: the folder measured (the output folder, or its nearest existing parent)
    free_bytes: int
    total_bytes: int
    capture_bytes: int  #: one capture on disk, with its products when it is processed
    scratch_bytes: int  #: processing scratch needed once, while a capture is processed
    reserve_bytes: int  #: ``storage.min_free_mb``
    captures_fit: int
    with_processing: bool

    def to_dict(self) -> dict[str, Any]:
        """The status document's ``disk`` entry (GB and MB rounded for the page)."""
        return {
            **asdict(self),
            "free_gb": round(self.free_bytes / 1e9, 2),
            "total_gb": round(self.total_bytes / 1e9, 2),
            "capture_mb": round(self.capture_bytes / 1e6, 1),
            "reserve_mb": round(self.reserve_bytes / 1e6, 1),
        }


def existing_parent(path: Path) -> Path:
    """``path`` or its nearest parent that exists (an output folder not yet made)."""
    probe = Path(path)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def disk_capacity(cfg: StationConfig, out_dir: Path, *, process: bool = True) -> DiskCapacity:
    """Measure the disk of ``out_dir`` (raises OSError when it cannot be read)."""
    probe = existing_parent(out_dir)
    usage = shutil.disk_usage(probe)
    capture = int(estimate_capture_bytes(cfg))
    products, scratch = estimate_processing_bytes(cfg) if process else (0, 0)
    per_capture = capture + int(products)
    reserve = int(cfg.storage.min_free_mb * 1e6)
    fit = max(0, (usage.free - reserve - int(scratch)) // per_capture) if per_capture > 0 else 0
    return DiskCapacity(
        str(probe),
        int(usage.free),
        int(usage.total),
        per_capture,
        int(scratch),
        reserve,
        int(fit),
        process,
    )
