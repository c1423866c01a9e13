"""What crosses a process or socket boundary, as pydantic models: one set for every side.

The daemon's control socket speaks newline-delimited JSON: a client sends one
:data:`ControlRequest` line (a union discriminated on ``cmd``), may receive
:class:`ProgressLine` lines while a streamed capture runs, then one reply line (a
:class:`ErrorReply` or the ``Ok`` reply of its command). The status the daemon writes to its
status file and answers on ``status`` is a :class:`DaemonStatus`; the page's ``/api/status`` is
the same with the page's own figures (:class:`PageStatus`). A processing worker hands its
:class:`ProcessingSummary` back to the daemon, and ``products.json`` holds the same document.

The daemon builds these models, the CLI (``plantfuse status``, ``queue``, ``cancel``, ``stop``,
``capture`` through a daemon), the web page and the Foxglove bridge read them; the page serves
their JSON Schema at ``/api/schema``. The JSON keys are those of the wire format, so a client in
another language needs nothing but that schema.

This module imports only the plant-id rule and the trait products' completeness model (both
leaves of the import graph): every room may use it.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, TypeAlias, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    JsonValue,
    RootModel,
    TypeAdapter,
    ValidationError,
    field_validator,
)

from plantfuse_station.plant_ids import plant_id_problem
from processing.trait_schema import Completeness


class Message(BaseModel):
    """Base of the wire models: unknown keys are refused (a misspelt field is an error, not
    silently ignored)."""

    model_config = ConfigDict(extra="forbid")

    def to_wire(self) -> dict[str, Any]:
        """The JSON object of this message (``None`` fields kept: the keys are the contract)."""
        return self.model_dump(mode="json")

    def to_line(self) -> bytes:
        """One newline-terminated JSON line of this message."""
        return json.dumps(self.to_wire(), default=str).encode() + b"\n"


# ------------------------------------------------------------------------------ requests
class _Request(Message):
    pass


class StatusRequest(_Request):
    """Ask for the daemon's :class:`DaemonStatus` (reply :class:`StatusReply`)."""

    cmd: Literal["status"]


class StopRequest(_Request):
    """Stop the daemon after its running capture (reply :class:`OkReply`)."""

    cmd: Literal["stop"]
    reason: str = Field(
        default="stop requested on the control socket", description="why, for the log and status"
    )


class CancelRequest(_Request):
    """Abort the running capture safely; the daemon goes on (reply :class:`CancelReply`)."""

    cmd: Literal["cancel"]
    reason: str = Field(
        default="cancelled on the control socket (plantfuse cancel)",
        description="why, recorded as the capture's abort reason",
    )


class QueueRequest(_Request):
    """The running capture, the pending requests and the next slots (reply :class:`QueueReply`)."""

    cmd: Literal["queue"]


class CaptureRequest(_Request):
    """Queue a manual capture, first in the queue; the reply (:class:`CaptureReply`) comes when
    the capture and its processing are done."""

    cmd: Literal["capture"]
    plant_id: str = Field(
        description="the plant captured (letters, digits, '.', '_', '-'; at most 64)"
    )
    position: str | None = Field(
        default=None,
        min_length=1,
        description="positioner position to capture at (devices.positions)",
    )
    out_dir: str | None = Field(
        default=None,
        description="where the client expects the capture: must be the "
        "daemon's output root when given",
    )
    process: bool = Field(default=True, description="run the processing stages after the capture")
    stream: bool = Field(default=False, description="send ProgressLine lines ahead of the reply")
    config_digest: str | None = Field(
        default=None,
        description="the client's station file digest: a daemon "
        "running another configuration refuses",
    )
    config_path: str | None = Field(
        default=None, description="the client's station file (for the refusal)"
    )

    @field_validator("plant_id")
    @classmethod
    def _plant_id(cls, v: str) -> str:
        problem = plant_id_problem(v)
        if problem:
            raise ValueError(problem)
        return v


ControlRequest: TypeAlias = Annotated[
    Union[StatusRequest, StopRequest, CancelRequest, QueueRequest, CaptureRequest],
    Field(discriminator="cmd"),
]
_REQUEST: TypeAdapter[
    StatusRequest | StopRequest | CancelRequest | QueueRequest | CaptureRequest
] = TypeAdapter(ControlRequest)
COMMANDS: tuple[str, ...] = ("status", "capture", "cancel", "queue", "stop")


class BadRequest(ValueError):
    """A control request that is not one of :data:`ControlRequest`: the message names the field
    and the value."""


def _error_text(e: ValidationError) -> str:
    """Pydantic's errors as one line: ``field: problem (got value)`` for each."""
    parts = []
    for err in e.errors(include_url=False):
        loc = [str(x) for x in err.get("loc", ())]
        if err.get("type") == "union_tag_invalid":
            tag = (err.get("ctx") or {}).get("tag")
            parts.append(f"cmd: unknown command {tag!r} (one of {', '.join(COMMANDS)})")
            continue
        if err.get("type") == "union_tag_not_found":
            parts.append(f"cmd: missing (one of {', '.join(COMMANDS)})")
            continue
        field = ".".join(loc[1:] if len(loc) > 1 else loc) or "request"
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        got = err.get("input")
        parts.append(
            f"{field}: {msg}" + ("" if err.get("type") == "missing" else f" (got {got!r})")
        )
    return "; ".join(parts)


def validation_text(e: Exception) -> str:
    """A validation error as one line naming each field and value (other errors as they say)."""
    return _error_text(e) if isinstance(e, ValidationError) else str(e)


def parse_request(
    data: bytes | str | dict[str, Any],
) -> StatusRequest | StopRequest | CancelRequest | QueueRequest | CaptureRequest:
    """One control request from its JSON line (or the decoded object); :class:`BadRequest`
    naming the field and value when it is not one."""
    if isinstance(data, (bytes, str)):
        try:
            obj = json.loads(data)
        except ValueError as e:
            raise BadRequest(f"not JSON: {e}") from None
    else:
        obj = data
    if not isinstance(obj, dict):
        raise BadRequest(f"a request is a JSON object with a 'cmd', got {type(obj).__name__}")
    try:
        return _REQUEST.validate_python(obj)
    except ValidationError as e:
        raise BadRequest(_error_text(e)) from None


# ------------------------------------------------------------------------------ jobs, slots, records
class JobInfo(Message):
    """A capture job: queued, running or recorded."""

    plant_id: str = ""
    source: str = Field(default="", description="manual, schedule or retry")
    entry: str = Field(
        default="", description="schedule entry name ('manual' for a manual request)"
    )
    attempt: int = Field(default=0, ge=0, description="retry number (0: first attempt)")
    due_utc: str = ""
    due_ns: int = 0
    position: str = Field(default="", description="positioner position ('' without one)")


class SlotInfo(Message):
    """A schedule slot to come."""

    entry: str = ""
    due_ns: int = 0
    due_utc: str = ""
    plants: list[str] = Field(default_factory=list)


class SkippedSlot(Message):
    """A slot not captured: skipped (the hardware was busy too long, overlap) or missed (downtime)."""

    entry: str = ""
    due_ns: int = 0
    due_utc: str = ""
    reason: str = ""
    plant_id: str = ""
    source: str = ""
    attempt: int = 0
    position: str = ""
    at_utc: str | None = Field(
        default=None, description="when it was skipped (None for a missed slot)"
    )


class CaptureRecord(JobInfo):
    """A capture the daemon ran (its history entry): the job, the outcome, the processing."""

    capture_id: str = ""
    outcome: str = Field(
        default="", description="completed, incomplete, failed, refused or aborted"
    )
    reason: str = ""
    started_utc: str | None = None
    ended_utc: str | None = None
    mcap: str | None = Field(default=None, description="the capture file")
    lines_recorded: int = 0
    lines_lost: int = 0
    views_recorded: int = 0
    safe_errors: list[str] = Field(default_factory=list)
    processing: str = Field(default="none", description="none, queued, ok, errors or 'failed: ...'")
    processing_errors: dict[str, str] = Field(default_factory=dict)
    processing_warnings: dict[str, list[str]] = Field(default_factory=dict)
    products_dir: str | None = None


class DaemonStats(Message):
    """Counts since the daemon started."""

    captures: int = 0
    completed: int = 0
    incomplete: int = 0
    failed: int = 0
    refused: int = 0
    aborted: int = 0
    skipped: int = 0
    missed: int = 0
    retries: int = 0
    scheduled: int = Field(default=0, description="captures of schedule slots and their retries")


class DaemonStatus(Message):
    """The daemon's status: the status file, the ``status`` reply, the page's base. Every field
    has a default so that a status file of a daemon that stopped early still reads."""

    station_id: str = ""
    pid: int | None = None
    state: str = Field(
        default="starting",
        description="starting, waiting for devices, idle, paused, capturing, stopping, stopped",
    )
    updated_ns: int = 0
    updated_utc: str | None = None
    started_utc: str | None = None
    socket: str = ""
    output_dir: str = ""
    current: JobInfo | None = None
    queued: int = 0
    processing_pending: int = 0
    last: list[CaptureRecord] = Field(
        default_factory=list, description="the last captures, oldest first"
    )
    next: list[SlotInfo] = Field(default_factory=list)
    skipped: list[SkippedSlot] = Field(default_factory=list)
    stats: DaemonStats = Field(default_factory=DaemonStats)
    schedule_last_seen_ns: int | None = None
    schedule: str | None = Field(default=None, description="the schedule file")
    stop_reason: str = ""
    config_path: str = ""
    config_digest: str = ""
    user: str = ""
    stopped_utc: str | None = None
    simulated_time: bool = False
    devices_waiting: dict[str, str] = Field(
        default_factory=dict, description="device -> why it is awaited"
    )
    clock: Literal["simulated", "wall"] | None = None
    paused: str | None = Field(default=None, description="why the schedule is paused (a full disk)")
    status_file: str | None = Field(
        default=None, description="on the runtime copy: the status file it copies"
    )


# ------------------------------------------------------------------------------ progress
class ProgressLine(Message):
    """A streamed capture's progress line ahead of the reply: ``[phase, fraction, detail]``."""

    progress: tuple[str, float, str]


class ProgressEvent(Message):
    """The running capture's progress as the page shows it."""

    plant_id: str
    phase: str
    fraction: float = Field(ge=0.0, le=1.0)
    detail: str = ""
    wall_ns: int = Field(description="wall-clock time the page received it, ns")


# ------------------------------------------------------------------------------ capture results
class OutcomeInfo(BaseModel):
    """A capture's outcome record (``acquisition.outcome.CaptureOutcome``, also the MCAP's
    ``outcome`` metadata). Further keys are kept (a newer recorder's fields)."""

    model_config = ConfigDict(extra="allow")
    capture_id: str
    plant_id: str
    family: str
    outcome: str = "running"
    reason: str = ""
    started_ns: int = 0
    ended_ns: int = 0
    lines_expected: int = 0
    lines_recorded: int = 0
    lines_lost: int = 0
    lines_in_scan: int = 0
    lines_saturated: int = 0
    lines_late: int = 0
    index_gap_lines: int = 0
    device_dropped_lines: int = 0
    undelivered_lines: int = 0
    views_expected: int = 0
    views_recorded: int = 0
    dark_frames: int = 0
    depth_frames: int = 0
    depth_stage_position_mm: float | None = None
    calibration: str = ""
    calibration_problem: str = ""
    recorder: dict[str, JsonValue] = Field(default_factory=dict)
    safe_errors: list[str] = Field(default_factory=list)
    device_retries: int = 0
    device_retries_recovered: int = 0
    fault_device: str = ""
    warnings: list[str] = Field(default_factory=list)
    position: str = ""
    position_mm: float | None = None
    phase: str = ""
    signal: str = ""
    lines_max: int = 0
    devices_unavailable: dict[str, str] = Field(default_factory=dict)
    disk_full: bool = False
    heads: dict[str, dict[str, int]] = Field(
        default_factory=dict,
        description="a several-head station: each head's line accounting (lines_expected, "
        "lines_recorded, lines_lost, lines_in_scan, ...) by head name, the primary head first",
    )

    def to_wire(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class CaptureResultInfo(Message):
    """What a capture gave: its file, outcome and products (``acquisition.capture.CaptureResult``)."""

    mcap_path: str | None = None
    outcome: OutcomeInfo
    products_dir: str | None = None
    product_files: dict[str, str] = Field(default_factory=dict)
    products_mcap: str | None = None
    processing_errors: dict[str, str] = Field(default_factory=dict)
    processing_warnings: dict[str, list[str]] = Field(default_factory=dict)
    processing_outcome: str = Field(
        default="not requested", description="not requested, not run, aborted, failed or completed"
    )
    processing_aborted: str = ""


# ------------------------------------------------------------------------------ products
class InputsInfo(Message):
    """What replay noticed about the capture file the products were made from."""

    truncated: str = Field(
        default="", description="where and why the file was cut short; '' when whole"
    )
    outcome: str = Field(default="", description="the recorded acquisition outcome")
    calibration_source: str = Field(default="", description="'recorded', an override's path, or ''")


class ProcessingSummary(Message):
    """A processing worker's result, handed to the daemon across the process boundary; also the
    ``products.json`` manifest (there with the paths inside the folder relative to it)."""

    mcap_path: str
    products_dir: str
    files: dict[str, str] = Field(default_factory=dict, description="product name -> file path")
    metrics: dict[str, JsonValue] = Field(
        default_factory=dict, description="the stages' figures by name"
    )
    errors: dict[str, str] = Field(default_factory=dict, description="stage -> why it failed")
    warnings: dict[str, list[str]] = Field(default_factory=dict)
    stages_run: list[str] = Field(default_factory=list)
    products_mcap: str | None = None
    manifest: str | None = None
    seconds: float = 0.0
    inputs: InputsInfo | None = None
    completeness: Completeness | None = Field(
        default=None, description="lines or views planned against recorded"
    )
    partial: bool = Field(
        default=False, description="lines or views missing: every product is partial"
    )


# ------------------------------------------------------------------------------ replies
class ErrorReply(Message):
    """A refused or failed request: ``error`` says why; ``code`` names the refusals a client acts
    on (``bad_request``, ``config_mismatch``, ``out_mismatch``, ``waiting_for_devices``)."""

    ok: Literal[False] = False
    error: str
    code: str | None = None


class OkReply(Message):
    """``stop`` accepted."""

    ok: Literal[True] = True


class StatusReply(Message):
    ok: Literal[True] = True
    status: DaemonStatus


class CancelReply(Message):
    ok: Literal[True] = True
    cancelled: JobInfo | None = Field(description="the capture cancelled, None when none ran")


class QueueReply(Message):
    ok: Literal[True] = True
    current: JobInfo | None = None
    pending: list[JobInfo] = Field(default_factory=list)
    next: list[SlotInfo] = Field(default_factory=list)


class CaptureReply(Message):
    ok: Literal[True] = True
    result: CaptureResultInfo


class CaptureQueued(Message):
    """The page's answer to a capture request: queued (the capture's own reply goes to the log)."""

    ok: Literal[True] = True
    queued: str = Field(description="the plant whose capture was queued")


Reply: TypeAlias = Union[ErrorReply, OkReply, StatusReply, CancelReply, QueueReply, CaptureReply]
#: the reply model of each command (an ErrorReply may answer any)
REPLIES: dict[str, type[Message]] = {
    "status": StatusReply,
    "stop": OkReply,
    "cancel": CancelReply,
    "queue": QueueReply,
    "capture": CaptureReply,
}


def parse_reply(cmd: str, obj: Any) -> Message:
    """The reply of ``cmd`` (or an :class:`ErrorReply`) from its decoded JSON; ValueError naming
    what does not fit."""
    if isinstance(obj, dict) and obj.get("ok") is False:
        return ErrorReply.model_validate(obj)
    try:
        return REPLIES[cmd].model_validate(obj)
    except ValidationError as e:
        raise ValueError(
            f"reply to {cmd!r} does not fit {REPLIES[cmd].__name__}: {_error_text(e)}"
        ) from None


# ------------------------------------------------------------------------------ page
class DiskInfo(Message):
    """Free disk where the captures go and the captures that still fit (None: unknown)."""

    probe: str | None = None
    free_bytes: int | None = None
    total_bytes: int | None = None
    capture_bytes: int | None = None
    scratch_bytes: int | None = None
    reserve_bytes: int | None = None
    captures_fit: int | None = None
    with_processing: bool | None = None
    free_gb: float | None = None
    total_gb: float | None = None
    capture_mb: float | None = None
    reserve_mb: float | None = None


class DeviceHealth(Message):
    """A device's last health reply and the page's words for it."""

    ok: bool
    detail: str = ""
    values: dict[str, JsonValue] = Field(default_factory=dict)
    level: str = Field(default="ok", description="ok, warning or problem")
    summary: str = ""
    explained: list[str] = Field(default_factory=list)


class LampCard(Message):
    """A lamp's last known state and where it was read."""

    on: bool | None
    state: Literal["on", "off", "unknown"]
    source: str
    wall_ns: int


class PageStatus(DaemonStatus):
    """``/api/status``: the daemon's status with the page's own figures."""

    progress: ProgressEvent | None = None
    disk: DiskInfo = Field(default_factory=DiskInfo)
    devices: dict[str, DeviceHealth] = Field(default_factory=dict)
    lamps: dict[str, LampCard] = Field(default_factory=dict)
    warnings: list[str] = Field(default_factory=list)


# ------------------------------------------------------------------------------ captures
class LeafInfo(Message):
    """A leaf of a capture's traits table (``None``: the figure could not be computed)."""

    leaf_id: int
    area_cm2: float | None = None
    inclination_deg: float | None = None
    ndvi: float | None = None
    pri: float | None = None
    ci_red_edge: float | None = None
    rep_nm: float | None = None


class CaptureSummary(Message):
    """A recorded capture as the page's catalogue reads it (``/api/captures`` lists them,
    ``/api/captures/{id}`` answers one). Paths are relative to the output folder."""

    capture_id: str
    plant_id: str
    mcap: str = Field(description="the capture file")
    started_ns: int = 0
    ended_ns: int = 0
    started_utc: str | None = None
    ended_utc: str | None = None
    duration_s: float | None = None
    outcome: str = Field(
        default="unknown", description="completed, incomplete, failed, refused, aborted or unknown"
    )
    reason: str = ""
    warnings: list[str] = Field(default_factory=list)
    safe_errors: list[str] = Field(default_factory=list)
    lines_recorded: int = 0
    lines_lost: int = 0
    products: str | None = Field(default=None, description="the products folder")
    processing_errors: dict[str, str] = Field(default_factory=dict)
    processing_warnings: dict[str, list[str]] = Field(default_factory=dict)
    images: list[str] = Field(default_factory=list)
    thumbnail: str | None = None
    downloads: list[tuple[str, str]] = Field(
        default_factory=list, description="(kind, path) of each downloadable product"
    )
    quantity: str = Field(default="", description="of the traits' spectra: reflectance or dn")
    leaves: list[LeafInfo] = Field(default_factory=list)
    plant: dict[str, float | None] = Field(
        default_factory=dict, description="plant-level figures (None: not computable, partial)"
    )
    metrics: dict[str, JsonValue] = Field(
        default_factory=dict, description="the stages' figures (products.json)"
    )
    wavelengths_nm: list[float] = Field(default_factory=list)
    partial: str = Field(default="", description="why the products are partial; '' when whole")


class CaptureList(RootModel[list[CaptureSummary]]):
    """``/api/captures``: the last captures, newest first."""


#: every model of this module, by name (``/api/schema`` adds the MCAP channels' models)
MODELS: tuple[type[BaseModel], ...] = (
    StatusRequest,
    StopRequest,
    CancelRequest,
    QueueRequest,
    CaptureRequest,
    ErrorReply,
    OkReply,
    StatusReply,
    CancelReply,
    QueueReply,
    CaptureReply,
    CaptureQueued,
    ProgressLine,
    JobInfo,
    SlotInfo,
    SkippedSlot,
    CaptureRecord,
    DaemonStats,
    DaemonStatus,
    ProgressEvent,
    OutcomeInfo,
    CaptureResultInfo,
    InputsInfo,
    ProcessingSummary,
    DiskInfo,
    DeviceHealth,
    LampCard,
    PageStatus,
    LeafInfo,
    CaptureSummary,
    CaptureList,
)


def schema_document(
    models: tuple[type[BaseModel], ...] | list[type[BaseModel]] = MODELS,
) -> dict[str, Any]:
    """One JSON document: each model's JSON Schema (draft 2020-12) keyed by its name, plus
    ``ControlRequest``, the request union discriminated on ``cmd``."""
    doc: dict[str, Any] = {m.__name__: m.model_json_schema() for m in models}
    doc["ControlRequest"] = _REQUEST.json_schema()
    return doc
