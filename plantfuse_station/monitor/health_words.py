"""A device's health in words an operator acts on: what a controller flag means and whether it
needs anyone.

Zaber controllers answer every reply with a two-letter warning flag (ASCII protocol manual,
"Warning Flags"): ``F*`` faults stop the axis, ``W*`` warnings need a look, ``N*`` notices are
information. The health poll reports the flags it read (``DeviceHealth.values["warnings"]``);
here each becomes a sentence and the device a level: ``ok``, ``note``, ``warning`` or
``problem``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from drivers.zaber.protocol import WARNING_FLAGS, flag_severity

#: What the operator should know or do, for the flags a station meets in practice.
FLAG_ADVICE: dict[str, str] = {
    "WR": "the stage lost its reference position (powered up or reconnected); the positions it reports "
    "are not referenced until it is homed",
    "WH": "the stage has not been homed; positions are not yet referenced",
    "NI": "a move was interrupted by a newer command (normal after a stop or a cancelled capture)",
    "NC": "the stage is under manual control (knob or joystick)",
    "ND": "a streamed motion was discontinuous",
    "NU": "a setting change waits for the stage to stop",
    "WL": "a limit switch triggered unexpectedly: check the travel for an obstacle",
    "WM": "the stage was pushed while standing still",
    "WV": "the supply voltage is out of range",
    "WT": "the controller runs hot",
    "FS": "the stage stalled and stopped: check for an obstacle or a too heavy load",
    "FQ": "the encoder reports an error",
    "FD": "the motor driver is disabled",
    "FF": "the controller reports a critical system error: power-cycle it",
}

LEVEL_OF_SEVERITY = {"fault": "problem", "warning": "warning", "notice": "note", "none": "ok"}
LEVEL_ORDER = ("ok", "note", "warning", "problem")


@dataclass
class HealthWords:
    """One device's row on the page."""

    level: str  #: ok, note, warning or problem
    summary: str  #: a few words: "ok", "ok, 1 note", "PROBLEM: no reply"
    explained: list[str] = field(default_factory=list)  #: one sentence per flag or finding

    def to_dict(self) -> dict[str, Any]:
        return {"level": self.level, "summary": self.summary, "explained": list(self.explained)}


def flag_sentence(flag: str) -> str:
    """``"no reference position: the stage has ... (Zaber flag WR)"``."""
    name = WARNING_FLAGS.get(flag, "unknown flag")
    advice = FLAG_ADVICE.get(flag)
    return f"{name}: {advice} (Zaber flag {flag})" if advice else f"{name} (Zaber flag {flag})"


def explain_health(ok: bool, detail: str, values: dict[str, Any] | None = None) -> HealthWords:
    """The page's words for a health reply: controller flags as sentences (their severity sets the
    level), any other detail as it is; a device that is not ok is a problem whatever its flags."""
    flags = [str(f) for f in (values or {}).get("warnings") or [] if str(f) not in ("", "--")]
    if flags:
        items = [flag_sentence(f) for f in flags]
        levels = [LEVEL_OF_SEVERITY[flag_severity(f)] for f in flags]
    else:
        items = [detail] if detail else []
        levels = ["ok"]
    level = max(levels, key=LEVEL_ORDER.index)
    if not ok:
        level = "problem"
    summary = {"problem": "PROBLEM", "warning": "WARNING", "ok": "ok"}.get(level)
    if summary is None:
        n = levels.count("note")
        summary = f"ok, {n} note{'s' if n != 1 else ''}"
    return HealthWords(level, summary, items)
