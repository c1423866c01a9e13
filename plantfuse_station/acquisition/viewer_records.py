"""What a capture records for viewers beside its data: the station's frame tree and its events as
Foxglove log lines. The capture sequence calls these two functions; the message layouts live in
``recordings/schemas.py`` and ``recordings/frames.py``.
"""

from __future__ import annotations

from typing import Any

from plantfuse_station.acquisition.recorder import Recorder
from plantfuse_station.config import StationConfig
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.frames import station_frame_transforms


def record_frame_tree(rec: Recorder, cfg: StationConfig, timestamp_ns: int) -> None:
    """Every sensor and lamp frame attached to the station root, once, at the capture's start."""
    rec.proto(
        schemas.TOPIC_FRAMES,
        station_frame_transforms(cfg, timestamp_ns),
        timestamp_ns,
        timestamp_ns,
    )


def record_event(rec: Recorder, capture_id: str, event: dict[str, Any], timestamp_ns: int) -> None:
    """A capture event on ``/capture/events`` (JSON) and as a ``foxglove.Log`` line on ``/capture/log``."""
    rec.json(schemas.TOPIC_EVENTS, event, timestamp_ns)
    rec.proto(
        schemas.TOPIC_LOG,
        schemas.event_log(event, timestamp_ns, capture_id),
        timestamp_ns,
        timestamp_ns,
    )
