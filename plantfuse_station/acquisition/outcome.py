"""What happened to one capture: the outcome record written into its MCAP (metadata ``outcome``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class HeadLines:
    """The line accounting of one of a several-head station's other heads (the primary head's is
    in the :class:`CaptureOutcome` itself, as for a one-head station)."""

    capture_id: str
    head: str
    lines_expected: int = 0
    lines_recorded: int = 0
    lines_lost: int = 0
    lines_in_scan: int = 0
    lines_saturated: int = 0
    lines_late: int = 0
    index_gap_lines: int = 0
    device_dropped_lines: int = 0
    undelivered_lines: int = 0
    lines_max: int = 0
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        del d["capture_id"], d["head"], d["warnings"]
        return d


@dataclass
class CaptureOutcome:
    """What happened to one capture; written into the MCAP as metadata ``outcome``."""

    capture_id: str
    plant_id: str
    family: str
    outcome: str = "running"  # completed | incomplete | failed | aborted | refused
    reason: str = ""
    started_ns: int = 0
    ended_ns: int = 0
    lines_expected: int = 0
    lines_recorded: int = 0
    lines_lost: int = 0
    lines_in_scan: int = 0  # lines whose measured position lies in [scan_start_mm, scan_end_mm]
    lines_saturated: int = (
        0  # lines with more than SATURATED_LINE_FRACTION of their samples at full scale
    )
    lines_late: int = 0
    index_gap_lines: int = 0
    device_dropped_lines: int = 0
    undelivered_lines: int = 0  # exposed before the scan end, still undelivered when it had to stop
    views_expected: int = 0
    views_recorded: int = 0
    dark_frames: int = (
        0  # snapshot: spectral frames recorded with the lamps off (the capture's dark)
    )
    depth_frames: int = 0
    depth_stage_position_mm: float | None = None
    calibration: str = ""  # path used, or ""
    calibration_problem: str = ""
    recorder: dict[str, Any] = field(default_factory=dict)
    safe_errors: list[str] = field(default_factory=list)
    device_retries: int = (
        0  # device calls that failed and were repeated (plantfuse_station.acquisition.retry)
    )
    device_retries_recovered: int = 0  # of those, calls a later attempt completed
    fault_device: str = ""  # the device whose error ended the capture, if any
    warnings: list[str] = field(default_factory=list)
    position: str = ""  # the positioner position the capture was taken at ("" without one)
    position_mm: float | None = None  # its measured position there
    phase: str = ""  # the phase the capture was in when it ended other than completed
    signal: str = ""  # the signal that aborted it (SIGINT, SIGTERM, SIGHUP), if one did
    lines_max: int = 0  # the runaway guard: a scan stops with a fault beyond this many lines
    devices_unavailable: dict[str, str] = field(
        default_factory=dict
    )  # refused at connect: device -> reason
    disk_full: bool = False  # the recording ran out of disk space; what was recorded before is kept
    # a several-head station: each head's line accounting by head name (the primary head's
    # figures are also the fields above)
    heads: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.outcome == "completed"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CaptureOutcome:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})
