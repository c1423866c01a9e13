"""The JSON messages of a capture MCAP, as pydantic models.

Each JSON channel of a capture file (``recordings/schemas.py``) carries the JSON Schema of its
model, so a reader (Foxglove's message panels, ``jsonschema``, a script in another language) knows
every field, its type and unit without reading this code. The writers build plain dicts (the
recorder's queue stays cheap); these models are the contract those dicts follow, and the tests
validate recorded messages against the schemas the file carries.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LineMeta(_Message):
    """One pushbroom line's timing and where the stage was when it was exposed."""

    model_config = ConfigDict(extra="forbid", title="plantfuse.LineMeta")
    index: int = Field(
        ge=0, description="line index as the camera counted it (the message's sequence too)"
    )
    timestamp_ns: int = Field(description="device timestamp of the line, UTC ns")
    mid_exposure_ns: int = Field(description="middle of the exposure, UTC ns (host clock)")
    stage_position_mm: float = Field(
        description="measured stage position at mid-exposure, mm (position reports interpolated)"
    )
    exposure_ms: float = Field(ge=0, description="exposure time, ms")
    saturated_fraction: float = Field(
        ge=0, le=1, description="share of the line's samples at full scale"
    )


class SnapshotMeta(_Message):
    """One snapshot view: where the holder was, and the cube's layout on ``/snapshot/cube``."""

    model_config = ConfigDict(extra="forbid", title="plantfuse.SnapshotMeta")
    view: int = Field(ge=0, description="view index (the cube message's sequence)")
    angle_deg: float = Field(description="measured holder angle, degrees")
    commanded_deg: float = Field(description="commanded holder angle, degrees")
    bands: int = Field(ge=1, description="spectral bands of the cube")
    rows: int = Field(ge=1, description="image rows of one band")
    cols: int = Field(ge=1, description="image columns")
    wavelengths_nm: list[float] = Field(description="band centres, nm, one per band")
    exposure_ms: float = Field(ge=0, description="exposure time, ms")
    timestamp_ns: int = Field(description="device timestamp of the frame, UTC ns")
    sequence: int = Field(ge=0, description="frame counter of the camera")


class LampState(_Message):
    """A lamp switched (or, with ``safe``, confirmed off when the capture ended)."""

    model_config = ConfigDict(extra="forbid", title="plantfuse.LampState")
    name: str = Field(description="lamp name from the station file (its frame is lamp/<name>)")
    on: bool = Field(description="true: switched on; false: switched off")
    safe: bool = Field(
        default=False,
        description="true on the record written when the station was made "
        "safe at the end of the capture",
    )


class CaptureEvent(_Message):
    """A step of the capture sequence. ``event`` names it; the other fields depend on the event
    (``started``: plant_id, family; ``scan_done``: lines_recorded, lines_lost, ...;
    ``outcome``: outcome, reason), so further fields are allowed."""

    model_config = ConfigDict(extra="allow", title="plantfuse.CaptureEvent")
    event: str = Field(
        min_length=1, description="what happened: started, lights_on, depth_start, ..., outcome"
    )
    time_ns: int = Field(description="host time of the event, UTC ns")
    outcome: str | None = Field(
        default=None, description="on the outcome event: completed, partial, aborted or failed"
    )
    reason: str | None = Field(
        default=None, description="on the outcome event: why it was not completed"
    )


#: every JSON channel model of a capture file
MODELS: tuple[type[BaseModel], ...] = (LineMeta, SnapshotMeta, LampState, CaptureEvent)


def json_schema_of(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message model."""
    return model.model_json_schema()


def json_schema_bytes(model: type[BaseModel]) -> bytes:
    """The schema as the bytes an MCAP ``jsonschema`` schema record holds."""
    return json.dumps(json_schema_of(model), separators=(",", ":"), sort_keys=True).encode()
