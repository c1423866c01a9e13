"""What ``devices check`` makes of the figures it measures: each is ok, WARN or FAIL with the reason.

- A line camera delivering less than ``MIN_RATE_FRACTION`` of its configured line rate samples
  the platform more coarsely than the scan plan assumes (the stage moves at ``scan_speed``): FAIL.
- Any line lost (the camera's own count, or a gap in the line indices) is a hole in the cube: FAIL.
- A timestamp that is the host's arrival time rather than the exposure (a camera without a device
  clock, a RealSense frame stamped in ``system_time``) carries the transfer latency and its jitter
  into every measured stage position: WARN.
- A temperature outside the datasheet range the station file gives (``temperature_range_c``): FAIL;
  without a range the reading is shown, not judged.

Figures are shown rounded, with their units; a value a device does not report says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

Status = Literal["ok", "warn", "fail"]

MIN_RATE_FRACTION = 0.98

# timestamp sources (driver ``describe()``: pylon ``timestamp_source``, RealSense ``timestamp_domain``)
TRUSTED_TIMESTAMPS = {"device", "host_software_trigger", "hardware_clock", "global_time"}
UNTRUSTED_TIMESTAMPS = {
    "host_arrival_minus_exposure": "the camera has no device clock: frames are stamped on arrival minus the "
    "exposure, so transfer latency and its jitter shift every stamp (and the stage "
    "position matched to it)",
    "system_time": "frames are stamped with the host's arrival time, not the sensor's clock (transfer latency "
    "and jitter in every stamp)",
}


@dataclass
class Verdict:
    """A check's detail line and what is wrong with it."""

    detail: str
    warnings: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    @property
    def status(self) -> Status:
        return "fail" if self.failures else "warn" if self.warnings else "ok"

    def text(self) -> str:
        """The detail followed by the reasons (``FAIL: ...; WARN: ...``)."""
        parts = (
            [self.detail]
            + [f"FAIL: {r}" for r in self.failures]
            + [f"WARN: {r}" for r in self.warnings]
        )
        return "; ".join(p for p in parts if p)

    def add(self, other: Verdict) -> Verdict:
        """This verdict with another's detail appended and its reasons added."""
        self.detail = ", ".join(d for d in (self.detail, other.detail) if d)
        self.warnings += other.warnings
        self.failures += other.failures
        return self


def judge_line_rate(rate_hz: float, configured_hz: float, lost: int, lines: int) -> Verdict:
    """Line rate against the configured one, and lines lost (section comment of the module)."""
    v = Verdict("")
    if lines < 2:
        v.failures.append(f"only {lines} line(s) arrived: no rate")
    elif rate_hz < MIN_RATE_FRACTION * configured_hz:
        v.failures.append(
            f"{rate_hz:.1f} lines/s is {rate_hz / configured_hz:.0%} of the configured "
            f"{configured_hz:g} (below {MIN_RATE_FRACTION:.0%})"
        )
    if lost > 0:
        v.failures.append(f"{lost} line(s) lost of {lines + lost}")
    return v


def judge_timestamp_source(source: str | None) -> Verdict:
    """Whether a device's timestamps are the exposure's (module docstring)."""
    if not source:
        return Verdict("timestamps: source not reported")
    v = Verdict(f"timestamps: {source}")
    if source in UNTRUSTED_TIMESTAMPS:
        v.warnings.append(f"timestamps {source}: {UNTRUSTED_TIMESTAMPS[source]}")
    elif source not in TRUSTED_TIMESTAMPS:
        v.warnings.append(f"timestamps from an unknown source {source!r}: cannot be judged")
    return v


def judge_temperatures(values: dict[str, Any], range_c: tuple[float, float] | None) -> Verdict:
    """Every ``*temperature_c`` health value against the datasheet range."""
    v = Verdict("")
    if range_c is not None and not range_c[0] < range_c[1]:
        v.failures.append(
            f"temperature_range_c {list(range_c)} is empty: give [low, high] from the datasheet"
        )
        return v
    for key, value in values.items():
        if not key.endswith("temperature_c"):
            continue
        name = key[: -len("_c")].replace("_", " ")
        if value is None:
            continue  # shown as "not reported" by format_values
        t = float(value)
        if range_c is None:
            continue
        lo, hi = range_c
        if not lo <= t <= hi:
            v.failures.append(f"{name} {t:.1f} °C outside the datasheet range {lo:g}..{hi:g} °C")
    return v


def format_value(key: str, value: Any) -> str:
    """A health value rounded, with its unit (from the key's suffix), in words where it is missing."""
    if value is None:
        return "not reported"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (list, tuple)):
        return ", ".join(str(x) for x in value) if value else "none"
    if isinstance(value, float) and not math.isfinite(value):
        return "not measured"
    if isinstance(value, (int, float)):
        x = float(value)
        if key.endswith("_c"):
            return f"{x:.1f} °C"
        if key.endswith("_s"):
            return f"{x * 1000:.1f} ms" if abs(x) < 1 else f"{x:.2f} s"
        if key.endswith("_ms"):
            return f"{x:.1f} ms"
        if key.endswith("_mm"):
            return f"{x:.3f} mm"
        if isinstance(value, int):
            return str(value)
        return f"{x:.4g}"
    return str(value)


def value_name(key: str) -> str:
    """``round_trip_s`` -> ``round trip`` (the unit goes with the value)."""
    for suffix in ("_c", "_s", "_ms", "_mm"):
        if key.endswith(suffix):
            key = key[: -len(suffix)]
            break
    return key.replace("_", " ")


def format_values(values: dict[str, Any]) -> str:
    return ", ".join(f"{value_name(k)} {format_value(k, v)}" for k, v in values.items())
