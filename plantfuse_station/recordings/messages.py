"""The JSON messages of a capture MCAP, as pydantic models.

Each JSON channel of a capture file (``recordings/schemas.py``) carries the JSON Schema of its
model, so a reader (Foxglove's message panels, ``jsonschema``, a script in another language) knows
every field, its type and unit without reading this code. The writers build plain dicts (the
recorder's queue stays cheap); these models are the contract those dicts follow, and the tests
validate recorded messages against the schemas the file carries.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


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


#: the fields each capture event carries besides ``event`` and ``time_ns``
EVENT_FIELDS: dict[str, tuple[str, ...]] = {
    "started": ("plant_id", "family", "position"),
    "positioning": ("position", "target_mm"),
    "positioned": ("position", "target_mm", "measured_mm"),
    "lights_on": ("warmup_s",),
    "dark_check": ("mean_dn", "dark_level_dn", "limit_dn", "lines"),
    "dark_lines": ("lines", "saturated", "how", "mean_dn", "integration_ms", "device"),
    "dark_frames": ("frames", "how", "integration_ms", "median_dn", "p99_dn", "limit_dn"),
    "depth_start": ("frames",),
    "depth_done": ("stage_position_mm", "frames"),
    "scan_start": (
        "start_mm",
        "end_mm",
        "speed_mm_s",
        "run_from_mm",
        "run_to_mm",
        "direction",
        "trigger",
    ),
    "saturation": ("device", "lines"),
    "scan_done": (
        "lines_recorded",
        "lines_lost",
        "lines_late",
        "index_gap_lines",
        "device_dropped_lines",
        "polls",
        "device",
    ),
    "return_start": (),
    "lights_off": (),
    "view_start": ("view", "angle_deg", "commanded_deg"),
    "done": (),
    "outcome": ("outcome", "reason"),
    "watchdog": ("phase", "message"),
    "fault": ("device", "error", "message", "phase"),
    "safe_state": ("problems",),
    "device_retry": ("device", "call", "attempt", "error", "recovered", "at_ns"),
}


def _per_event_fields(schema: dict[str, Any]) -> None:
    """The JSON Schema says which fields each event may carry (``if event == E then only
    these``), as the model's validator does."""
    schema["allOf"] = [
        {
            "if": {"properties": {"event": {"const": name}}, "required": ["event"]},
            "then": {"propertyNames": {"enum": ["event", "time_ns", *fields]}},
        }
        for name, fields in EVENT_FIELDS.items()
    ]


class CaptureEvent(_Message):
    """A step of the capture sequence. ``event`` names it; the other fields depend on the event
    (:data:`EVENT_FIELDS`): each is optional here, and an event carrying a field that is not
    its own is refused (by the model and by its JSON Schema)."""

    model_config = ConfigDict(
        extra="forbid", title="plantfuse.CaptureEvent", json_schema_extra=_per_event_fields
    )
    event: Literal[tuple(EVENT_FIELDS)] = Field(  # type: ignore[valid-type]
        description="what happened: " + ", ".join(EVENT_FIELDS)
    )
    time_ns: int = Field(description="host time of the event, UTC ns")
    # started
    plant_id: str | None = Field(default=None, description="started: the plant captured")
    family: str | None = Field(default=None, description="started: pushbroom or snapshot")
    position: str | None = Field(
        default=None, description="started, positioning, positioned: positioner position name"
    )
    # positioning
    target_mm: float | None = Field(default=None, description="positioner target, mm")
    measured_mm: float | None = Field(default=None, description="positioned: where it is, mm")
    # lamps, dark references
    warmup_s: float | None = Field(default=None, description="lights_on: warm-up waited, s")
    mean_dn: float | None = Field(
        default=None, description="dark_check, dark_lines: mean (median) dark level, DN"
    )
    dark_level_dn: float | None = Field(
        default=None, description="dark_check: the camera's configured dark level, DN"
    )
    limit_dn: float | None = Field(
        default=None, description="dark_check, dark_frames: the level above which lamps shine, DN"
    )
    lines: int | None = Field(
        default=None, description="dark_check, dark_lines: dark lines; saturation: saturated lines"
    )
    saturated: int | None = Field(default=None, description="dark_lines: saturated dark lines")
    how: str | None = Field(
        default=None, description="dark_lines, dark_frames: how they were taken"
    )
    integration_ms: float | None = Field(default=None, description="dark exposure, ms")
    frames: int | None = Field(
        default=None, description="dark_frames, depth_start, depth_done: frames taken"
    )
    median_dn: float | None = Field(default=None, description="dark_frames: median level, DN")
    p99_dn: float | None = Field(default=None, description="dark_frames: 99th percentile, DN")
    # depth
    stage_position_mm: float | None = Field(
        default=None, description="depth_done: stage position of the depth frames, mm"
    )
    # scan
    start_mm: float | None = Field(default=None, description="scan_start: scan start, mm")
    end_mm: float | None = Field(default=None, description="scan_start: scan end, mm")
    speed_mm_s: float | None = Field(default=None, description="scan_start: stage speed, mm/s")
    run_from_mm: float | None = Field(default=None, description="scan_start: run-up start, mm")
    run_to_mm: float | None = Field(default=None, description="scan_start: run-out end, mm")
    direction: str | None = Field(default=None, description="scan_start: forward or backward")
    trigger: str | None = Field(default=None, description="scan_start: the line trigger")
    lines_recorded: int | None = Field(default=None, description="scan_done: lines recorded")
    lines_lost: int | None = Field(default=None, description="scan_done: lines lost")
    lines_late: int | None = Field(default=None, description="scan_done: lines positioned late")
    index_gap_lines: int | None = Field(
        default=None, description="scan_done: lines missing from the camera's index"
    )
    device_dropped_lines: int | None = Field(
        default=None, description="scan_done: lines the camera reported dropped"
    )
    polls: int | None = Field(default=None, description="scan_done: stage position polls")
    # views
    view: int | None = Field(default=None, description="view_start: view index")
    angle_deg: float | None = Field(default=None, description="view_start: measured angle, deg")
    commanded_deg: float | None = Field(
        default=None, description="view_start: commanded angle, deg"
    )
    # outcome and failures
    outcome: str | None = Field(
        default=None, description="outcome: completed, incomplete, aborted or failed"
    )
    reason: str | None = Field(default=None, description="outcome: why it was not completed")
    phase: str | None = Field(default=None, description="watchdog, fault: the phase it stopped in")
    message: str | None = Field(default=None, description="watchdog, fault: what went wrong")
    device: str | None = Field(
        default=None,
        description="saturation, fault, device_retry: the device; scan_done, dark_lines: a "
        "several-head station's other head's line camera",
    )
    error: str | None = Field(
        default=None, description="fault, device_retry: the exception's type or text"
    )
    problems: list[str] | None = Field(
        default=None, description="safe_state: what could not be made safe"
    )
    call: str | None = Field(default=None, description="device_retry: the device call retried")
    attempt: int | None = Field(default=None, description="device_retry: attempt number")
    recovered: bool | None = Field(
        default=None, description="device_retry: true recovered, false gave up, null retrying"
    )
    at_ns: int | None = Field(default=None, description="device_retry: when it failed, UTC ns")

    @model_validator(mode="after")
    def _own_fields(self) -> CaptureEvent:
        allowed = {"event", "time_ns", *EVENT_FIELDS[self.event]}
        stray = sorted(self.model_fields_set - allowed)
        if stray:
            raise ValueError(f"event {self.event!r} carries no {', '.join(stray)}")
        return self


#: every JSON channel model of a capture file
MODELS: tuple[type[BaseModel], ...] = (LineMeta, SnapshotMeta, LampState, CaptureEvent)


def json_schema_of(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message model."""
    return model.model_json_schema()


def json_schema_bytes(model: type[BaseModel]) -> bytes:
    """The schema as the bytes an MCAP ``jsonschema`` schema record holds."""
    return json.dumps(json_schema_of(model), separators=(",", ":"), sort_keys=True).encode()
