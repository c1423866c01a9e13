"""Greenhouse schedules: when to capture which plants.

A schedule file (YAML, validated by pydantic) lists entries, each with either a ``cron``
expression (croniter syntax, evaluated in the schedule's ``timezone``) or an ``every``
interval (``90s``, ``15min``, ``2h``, ``1d``; slots at ``anchor + k * every`` in elapsed time,
so across a daylight-saving change their local clock times move by the hour, as systemd's
monotonic timers do; a slot at a wall-clock time is a ``cron`` entry's job), an optional
daily ``window`` (slots outside it do not fire) and the ``plants`` to image at each slot, one
capture per plant in order.

Policies:

* ``overlap`` -- a slot that comes while a capture is running or queued: ``wait`` queues it
  (it starts when the hardware is free, unless it has waited longer than ``max_wait_s``, then it
  is skipped), ``skip`` drops it.
* downtime -- slots missed while the daemon was down (or the host suspended) are not fired all
  at once: only the most recent missed slot fires, and only if it is at most ``missed_grace_s``
  old (``catch_up: none`` fires none); the others are logged as missed.
* ``retry`` -- a failed capture is retried ``attempts`` times with exponential back-off
  (``backoff_s * factor^k``, capped by ``max_backoff_s``); the schedule goes on meanwhile.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import datetime, time as dtime, timezone
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from croniter import croniter
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from plantfuse_station.config import ConfigError, problems_of, load_yaml
from plantfuse_station.plant_ids import check_plant_id
from plantfuse_station.acquisition.retry import RetryPolicy as DeviceRetryPolicy

_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(ms|s|sec|min|m|h|d)?\s*$")
_UNITS = {
    "ms": 1e-3,
    "s": 1.0,
    "sec": 1.0,
    None: 1.0,
    "min": 60.0,
    "m": 60.0,
    "h": 3600.0,
    "d": 86400.0,
}


def parse_duration_s(value: Any) -> float:
    """Seconds from a number or ``'90s'``, ``'15min'``, ``'2h'``, ``'1d'``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    m = _DURATION.match(str(value))
    if not m:
        raise ValueError(f"not a duration: {value!r} (use e.g. 90s, 15min, 2h, 1d)")
    return float(m.group(1)) * _UNITS[m.group(2)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Window(_Strict):
    """A daily time window ``[start, end)`` in the schedule's timezone (may wrap midnight)."""

    start: dtime
    end: dtime

    def contains(self, t: dtime) -> bool:
        if self.start <= self.end:
            return self.start <= t < self.end
        return t >= self.start or t < self.end


class RetryPolicy(_Strict):
    attempts: int = Field(default=2, ge=0, le=20, description="retries after the first failure")
    backoff_s: float = Field(default=60.0, gt=0)
    factor: float = Field(default=2.0, ge=1.0)
    max_backoff_s: float = Field(default=1800.0, gt=0)

    @field_validator("backoff_s", "max_backoff_s", mode="before")
    @classmethod
    def _dur(cls, v: Any) -> float:
        return parse_duration_s(v)

    def policy(self) -> DeviceRetryPolicy:
        """The station's one retry policy (:class:`plantfuse_station.acquisition.retry.RetryPolicy`) with
        these values: ``attempts`` here counts the retries, there every attempt."""
        return DeviceRetryPolicy(
            attempts=self.attempts + 1,
            first_backoff_s=self.backoff_s,
            factor=self.factor,
            max_backoff_s=self.max_backoff_s,
        )

    def delay_s(self, retry: int) -> float:
        """Delay before retry number ``retry`` (1-based)."""
        return self.policy().delay_s(retry)


class Entry(_Strict):
    name: str = Field(min_length=1)
    cron: str | None = None
    every: float | None = Field(default=None, gt=0, description="interval (s, or '15min', '2h')")
    anchor: datetime | None = Field(default=None, description="interval slots are anchor + k*every")
    window: Window | None = None
    plants: list[str] = Field(default_factory=list)
    # or: named positioner positions (the station's devices.positions), one capture at each, the
    # position's name standing for the plant there
    positions: list[str] = Field(default_factory=list)

    @field_validator("every", mode="before")
    @classmethod
    def _every(cls, v: Any) -> Any:
        return None if v is None else parse_duration_s(v)

    @field_validator("plants", "positions")
    @classmethod
    def _plant_ids(cls, v: list[str]) -> list[str]:
        for plant in v:  # a position's name stands for the plant there
            check_plant_id(plant)
        return v

    @field_validator("cron")
    @classmethod
    def _cron(cls, v: str | None) -> str | None:
        if v is not None and not croniter.is_valid(v):
            raise ValueError(f"not a valid cron expression: {v!r}")
        return v

    @model_validator(mode="after")
    def _one_rule(self) -> Entry:
        if (self.cron is None) == (self.every is None):
            raise ValueError(f"entry {self.name!r}: give exactly one of cron or every")
        if bool(self.plants) == bool(self.positions):
            raise ValueError(
                f"entry {self.name!r}: give exactly one of plants or positions (a non-empty list)"
            )
        return self

    @property
    def targets(self) -> list[tuple[str, str | None]]:
        """(plant id, positioner position or None) of each capture of a slot, in order."""
        return [(p, None) for p in self.plants] or [(p, p) for p in self.positions]


class Schedule(_Strict):
    timezone: str = "UTC"
    overlap: Literal["wait", "skip"] = "wait"
    max_wait_s: float = Field(default=3600.0, gt=0)
    catch_up: Literal["latest", "none"] = "latest"
    missed_grace_s: float = Field(default=900.0, ge=0)
    retry: RetryPolicy = RetryPolicy()
    entries: list[Entry] = Field(min_length=1)
    source_path: str | None = Field(default=None, exclude=True)

    @field_validator("max_wait_s", "missed_grace_s", mode="before")
    @classmethod
    def _dur(cls, v: Any) -> float:
        return parse_duration_s(v)

    @field_validator("timezone")
    @classmethod
    def _tz(cls, v: str) -> str:
        try:
            ZoneInfo(v)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown timezone {v!r}") from None
        return v

    @field_validator("entries")
    @classmethod
    def _unique(cls, v: list[Entry]) -> list[Entry]:
        names = [e.name for e in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"entry names must be unique; repeated: {dup}")
        return v

    @property
    def tz(self) -> ZoneInfo:
        return ZoneInfo(self.timezone)


def check_positions(schedule: Schedule, devices, source: str = "schedule") -> None:
    """Raise :class:`ConfigError` naming every entry position the station (``devices``, its
    :class:`~plantfuse_station.config.DevicesConfig`) cannot capture at."""
    problems = [
        (f"entries.{k}.positions", devices.position_problem(p), p)
        for k, e in enumerate(schedule.entries)
        for p in e.positions
        if devices.position_problem(p)
    ]
    if problems:
        raise ConfigError(schedule.source_path or source, problems)


def load_schedule(path: str | Path) -> Schedule:
    data = load_yaml(path)
    src = str(Path(path).resolve())
    if not isinstance(data, dict):
        raise ConfigError(src, [("(top level)", "expected a mapping of settings", data)])
    try:
        return Schedule.model_validate({**data, "source_path": src})
    except ValidationError as e:
        raise ConfigError(src, problems_of(e)) from None


# ------------------------------------------------------------------------------ slot arithmetic
def _dt(ns: int, tz: ZoneInfo) -> datetime:
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).astimezone(tz)


def _ns(dt: datetime) -> int:
    return int(round(dt.timestamp() * 1e9))


def next_slot_ns(entry: Entry, after_ns: int, tz: ZoneInfo) -> int:
    """First slot of ``entry`` strictly after ``after_ns`` that lies in its window."""
    t = after_ns
    for _ in range(100_000):
        t = _raw_next(entry, t, tz)
        if entry.window is None or entry.window.contains(_dt(t, tz).timetz().replace(tzinfo=None)):
            return t
    raise ValueError(f"entry {entry.name!r}: no slot inside its window")


def _raw_next(entry: Entry, after_ns: int, tz: ZoneInfo) -> int:
    if entry.cron is not None:
        it = croniter(entry.cron, _dt(after_ns, tz))
        nxt = it.get_next(datetime)
        return _ns(nxt)
    assert entry.every is not None
    anchor = entry.anchor or datetime(2000, 1, 1, tzinfo=tz)
    if anchor.tzinfo is None:
        anchor = anchor.replace(tzinfo=tz)
    a = _ns(anchor)
    step = int(round(entry.every * 1e9))
    k = (after_ns - a) // step + 1
    return a + k * step


def slots_between(
    entry: Entry, start_ns: int, end_ns: int, tz: ZoneInfo, limit: int = 10_000
) -> list[int]:
    """Slots in ``(start_ns, end_ns]`` (at most ``limit``)."""
    out: list[int] = []
    t = start_ns
    while len(out) < limit:
        t = next_slot_ns(entry, t, tz)
        if t > end_ns:
            break
        out.append(t)
    return out


@dataclass
class Slot:
    entry: str
    due_ns: int
    targets: list[tuple[str, str | None]]  # (plant id, position or None), see Entry.targets

    @property
    def plants(self) -> list[str]:
        return [plant for plant, _ in self.targets]


@dataclass
class SlotPlanner:
    """Decides which slots fire, given the last time the schedule was looked at.

    ``due(now_ns)`` returns the slots to fire now and records the missed ones; it never returns
    more than one slot per entry, so downtime does not cause a burst.
    """

    schedule: Schedule
    last_seen_ns: int
    missed: list[dict[str, Any]] = field(default_factory=list)

    def next_due(self) -> tuple[int, Entry]:
        tz = self.schedule.tz
        best = min(
            (
                (next_slot_ns(e, self.last_seen_ns, tz), k)
                for k, e in enumerate(self.schedule.entries)
            )
        )
        return best[0], self.schedule.entries[best[1]]

    def upcoming(self, now_ns: int, n: int = 5) -> list[dict[str, Any]]:
        tz = self.schedule.tz
        out: list[dict[str, Any]] = []
        for e in self.schedule.entries:
            t = now_ns
            for _ in range(n):
                t = next_slot_ns(e, t, tz)
                out.append(
                    {
                        "entry": e.name,
                        "due_ns": t,
                        "due_utc": iso_utc(t),
                        "plants": [p for p, _ in e.targets],
                    }
                )
        return sorted(out, key=lambda d: d["due_ns"])[:n]

    def due(self, now_ns: int, count_limit: int = 1000) -> list[Slot]:
        tz = self.schedule.tz
        fire: list[Slot] = []
        grace_ns = int(self.schedule.missed_grace_s * 1e9)
        on_time_ns = min(grace_ns, int(60e9))  # a wake-up this late is still "on time"
        for e in self.schedule.entries:
            latest = prev_slot_ns(e, now_ns, tz, floor_ns=self.last_seen_ns)
            if latest is None:
                continue
            late = now_ns - latest
            keep = late <= on_time_ns or (self.schedule.catch_up == "latest" and late <= grace_ns)
            older = slots_between(e, self.last_seen_ns, latest - 1, tz, limit=count_limit)
            missed = older if keep else older + [latest]
            for s in missed:
                self.missed.append(
                    {
                        "entry": e.name,
                        "due_ns": s,
                        "due_utc": iso_utc(s),
                        "reason": "missed (downtime)",
                    }
                )
            if len(older) >= count_limit:
                self.missed.append(
                    {
                        "entry": e.name,
                        "due_ns": latest,
                        "due_utc": iso_utc(latest),
                        "reason": f"more than {count_limit} slots missed; not all listed",
                    }
                )
            if keep:
                fire.append(Slot(e.name, latest, e.targets))
        self.last_seen_ns = max(self.last_seen_ns, now_ns)
        return sorted(fire, key=lambda s: s.due_ns)


def prev_slot_ns(entry: Entry, at_or_before_ns: int, tz: ZoneInfo, floor_ns: int) -> int | None:
    """Latest slot of ``entry`` in ``(floor_ns, at_or_before_ns]`` inside its window, or None."""
    if entry.cron is not None:
        it = croniter(entry.cron, _dt(at_or_before_ns + 1, tz))
        for _ in range(100_000):
            t = _ns(it.get_prev(datetime))
            if t <= floor_ns:
                return None
            if entry.window is None or entry.window.contains(
                _dt(t, tz).timetz().replace(tzinfo=None)
            ):
                return t
        return None
    assert entry.every is not None
    anchor = entry.anchor or datetime(2000, 1, 1, tzinfo=tz)
    a = _ns(anchor if anchor.tzinfo else anchor.replace(tzinfo=tz))
    step = int(round(entry.every * 1e9))
    t = a + ((at_or_before_ns - a) // step) * step
    for _ in range(100_000):
        if t <= floor_ns:
            return None
        if entry.window is None or entry.window.contains(_dt(t, tz).timetz().replace(tzinfo=None)):
            return t
        t -= step
    return None


def iso_utc(ns: int) -> str:
    """A nanosecond timestamp as an ISO 8601 UTC string (seconds)."""
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).isoformat(timespec="seconds")
