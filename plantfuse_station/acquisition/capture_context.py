"""What every capture phase shares: the station, the recording, the outcome, events, lamps,
the watchdog and the timing constants.

The phase modules (:mod:`plantfuse_station.acquisition.phases`) import this module, never the
plans that compose them (:mod:`plantfuse_station.acquisition.plans`), so a phase can be read and
changed on its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Awaitable, Callable, TypeVar

from drivers.clock import now_ns
from drivers.errors import DeviceFault

from plantfuse_station.acquisition.outcome import CaptureOutcome
from plantfuse_station.acquisition.recorder import Recorder
from plantfuse_station.acquisition.station import Station
from plantfuse_station.acquisition.viewer_records import record_event
from plantfuse_station.config import StationConfig
from plantfuse_station.recordings import schemas

log = logging.getLogger("plantfuse_station.acquisition.sequence")
T = TypeVar("T")

SATURATED_LINE_FRACTION = (
    0.01  # a line with more samples than this at full scale counts as saturated
)
LATE_LINE_S = 0.25  # a line delivered later than this after its exposure ended counts as late
POSITION_TOLERANCE_MM = 0.5  # a positioner that stops farther from its target failed the move
WATCHDOG_SLACK_S = 30.0  # added to every phase's limit: longer than a device call's own timeout and its retries, so the typed device error comes first
RUNAWAY_MARGIN = 0.05  # a scan may record 5 % more lines than its run (run-up to run-out) plans
DARK_LINES = 10  # lines averaged for the lamps-off dark check
SNAPSHOT_DARK_PERCENTILE = (
    99.0  # the snapshot dark check judges this percentile of the dark frames' mean
)
SNAPSHOT_DARK_FULL_SCALE = (
    0.10  # its limit without a configured dark level: this fraction of full scale
)
BACKLASH_APPROACH_MM = 1.0  # the depth / scan-start position is approached from this far below it
LAMP_OFF_SETTLE_S = 0.3  # a halogen filament's glow after switching off (~0.1-0.3 s)

Progress = Callable[[str, float, str], None]


class LampsNotDark(DeviceFault):
    """The lamps read back off, but the camera sees light (docs/hardware.md, "Lamps")."""


class PreflightError(RuntimeError):
    """The station is not fit to capture; the message names the device, file or figure."""


class WatchdogAbort(RuntimeError):
    """A phase overran its planned duration by the plan's ``watchdog_factor``."""

    def __init__(self, phase: str, planned_s: float, limit_s: float) -> None:
        super().__init__(
            f"watchdog: phase {phase} ran over {limit_s:.1f} s (planned {planned_s:.1f} s)"
        )
        self.phase = phase


class RunawayScan(DeviceFault):
    """The line stream went on past the lines the scan plans (a camera that does not stop)."""


def move_s(distance_mm: float, speed_mm_s: float, accel_mm_s2: float) -> float:
    """Planned duration of a move: cruise plus acceleration and deceleration."""
    return abs(distance_mm) / speed_mm_s + speed_mm_s / accel_mm_s2


def move_timeout(distance: float, speed: float) -> float:
    """A device timeout for a move of ``distance`` at ``speed``: twice its cruise plus 10 s."""
    return 10.0 + 2.0 * distance / speed


@dataclass
class CaptureContext:
    """One capture's shared state: the phases read the station and the configuration, write
    the recording and the outcome, and say which phase runs (``phase``)."""

    station: Station
    plant_id: str
    out_dir: Path
    outcome: CaptureOutcome
    position: str | None = None
    progress_cb: Progress | None = None
    rec: Recorder | None = None
    phase: str = "start"
    poll_t: list[int] = field(default_factory=list)  # stage polls of the scan: time (ns) ...
    poll_x: list[float] = field(default_factory=list)  # ... and measured position (mm)
    not_the_scene: dict[str, str] = field(
        default_factory=dict
    )  # device -> why its images are not of the scene

    @property
    def cfg(self) -> StationConfig:
        return self.station.config

    @property
    def recorder(self) -> Recorder:
        """The open recording (phases after the header only)."""
        assert self.rec is not None, "no recording open"
        return self.rec

    @contextlib.asynccontextmanager
    async def watch(self, phase: str, planned_s: float) -> AsyncIterator[None]:
        """Run a phase under the watchdog: longer than ``watchdog_factor`` x ``planned_s`` +
        ``WATCHDOG_SLACK_S`` raises :class:`WatchdogAbort` (the caller's cleanup makes safe)."""
        self.phase = phase
        limit = planned_s * self.cfg.capture.watchdog_factor + WATCHDOG_SLACK_S
        timer = asyncio.timeout(limit)
        try:
            async with timer:
                yield
        except TimeoutError:
            if timer.expired():
                raise WatchdogAbort(phase, planned_s, limit) from None
            raise

    def progress(self, phase: str, fraction: float, detail: str = "") -> None:
        if self.progress_cb is not None:
            try:
                self.progress_cb(phase, fraction, detail)
            except Exception:  # noqa: BLE001 - a broken progress bar must not break a capture
                log.exception("progress callback failed")

    def event(self, event: str, **fields: Any) -> None:
        """Log the event and record it on ``TOPIC_EVENTS`` and as a ``foxglove.Log`` line."""
        t = now_ns()
        log.info(
            "capture %s: %s %s",
            self.outcome.capture_id,
            event,
            fields or "",
            extra={
                "station": self.cfg.station_id,
                "capture_id": self.outcome.capture_id,
                "phase": self.phase,
            },
        )
        if self.rec is not None and self.rec.is_open:
            record_event(
                self.rec, self.outcome.capture_id, {"event": event, "time_ns": t, **fields}, t
            )

    def event_quiet(self, event: str, **fields: Any) -> None:
        """``event`` for the failure path: a failed recorder must not hide the first error."""
        try:
            self.event(event, **fields)
        except Exception as e:  # noqa: BLE001
            log.warning(
                "capture %s: could not record event %s: %s", self.outcome.capture_id, event, e
            )

    async def lights(self, on: bool) -> None:
        """Every lamp on or off, each switch recorded on ``TOPIC_LIGHTS``."""
        for light in self.station.lights:
            await light.set_on(on, timeout=self.light_timeout(light.name))
            if self.rec is not None and self.rec.is_open:
                self.rec.json(schemas.TOPIC_LIGHTS, {"name": light.name, "on": on}, now_ns())

    def light_timeout(self, name: str) -> float:
        for lc in self.cfg.devices.lights:
            if lc.name == name:
                return lc.timeout_s
        return 2.0

    def warmup_s(self) -> float:
        """The longest lamp warm-up of the station (0 without lamps)."""
        return max((lc.warmup_s for lc in self.cfg.devices.lights), default=0.0)

    def stage_timeout(self) -> float:
        s = self.cfg.devices.stage
        return s.timeout_s if s is not None else 5.0

    def record_pose(self, x: float, t: int) -> None:
        """A measured stage position: kept for the lines' interpolation and recorded."""
        self.poll_t.append(t)
        self.poll_x.append(x)
        self.recorder.proto(schemas.TOPIC_STAGE, schemas.stage_transform(x, t), now_ns(), t)

    async def poll_stage(self) -> tuple[float, int]:
        assert self.station.stage is not None
        x, t = await self.station.stage.position(timeout=self.stage_timeout())
        self.record_pose(x, t)
        return x, t


SIDE_TASK_STOP_S = 5.0  # a side task cancelled with its main awaitable is waited for this long


async def alongside(main: Awaitable[T], side: Awaitable[Any]) -> T:
    """``main`` awaited with ``side`` running beside it (the dark lines during the stage's return),
    both to their end; ``main``'s result. When ``main`` fails or is cancelled (an interrupt, the
    watchdog), ``side`` is cancelled and waited for (bounded by ``SIDE_TASK_STOP_S``, so its own
    ``finally`` stops its device) before ``main``'s exception goes on unchanged -- not wrapped in
    an exception group, so the caller's handlers see the typed device error. An error of
    ``side`` after ``main`` ended goes on too."""
    task = asyncio.ensure_future(side)
    try:
        result = await main
    except BaseException:
        task.cancel()
        _, stuck = await asyncio.wait({task}, timeout=SIDE_TASK_STOP_S)
        if stuck:
            log.error("task %s did not end when cancelled", task.get_name())
        elif not task.cancelled() and task.exception() is not None:
            log.warning("beside a failed step: %r", task.exception())
        raise
    await task  # to its end (cancelled with the caller: its ``finally`` runs before this ends)
    return result


async def complete_despite_cancel(aw: Any) -> Any:
    """Await ``aw`` to its end even when the awaiting task is cancelled (again) meanwhile: the
    cancellation is re-raised once it is done. For the make-safe path, which a second Ctrl-C
    must never cut short."""
    task = asyncio.ensure_future(aw)
    cancelled: asyncio.CancelledError | None = None
    while True:
        try:
            result = await asyncio.shield(task)
            break
        except asyncio.CancelledError as e:
            if task.done():
                if task.cancelled():
                    raise
                result = task.result()
                break
            cancelled = e
    if cancelled is not None:
        raise cancelled
    return result
